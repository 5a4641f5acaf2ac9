"""Tests for rangeformer_jax.models (numeric kernels, network modules, full model)."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from rangeformer_jax.models import cpu_kernels
from rangeformer_jax.models import numerics as N
from rangeformer_jax.models.rangeformer import (
    VARIANTS,
    Block,
    DepthwiseConv,
    DropPath,
    EfficientAttention,
    Encoder,
    PatchifyConv,
    RangeEmbedding,
    RangeFormer,
    SemanticHead,
    count_params,
    drop_path_rates,
    get_model,
    model_from_config,
)

RNGS = {"params": jax.random.key(0), "dropout": jax.random.key(1)}
NUM_CLASSES = 20


def _rand(key, shape, dtype=jnp.float32):
    return jax.random.normal(jax.random.key(key), shape, dtype)


def test_gelu_is_exact_and_its_derivative_matches_autodiff():
    x = jnp.linspace(-8.0, 8.0, 1001)
    np.testing.assert_allclose(N.gelu(x), jax.nn.gelu(x, approximate=False), atol=1e-7)
    got = jax.vmap(jax.grad(N.gelu))(x)
    want = jax.vmap(jax.grad(lambda t: jax.nn.gelu(t, approximate=False)))(x)
    np.testing.assert_allclose(got, want, atol=2e-6)
    assert float(jax.grad(N.gelu)(0.0)) == pytest.approx(0.5)  # Phi(0) + 0
    xb = x.astype(jnp.bfloat16)
    assert jax.grad(lambda t: jnp.sum(N.gelu(t)))(xb).dtype == jnp.bfloat16


# --------------------------------------------------------------------------- conv primitives
@pytest.mark.parametrize("k", [3, 5])
def test_depthwise_conv_equals_lax_conv(k):
    x = _rand(0, (2, 7, 9, 12))
    kernel, bias = _rand(1, (k, k, 1, 12)), _rand(2, (12,))
    np.testing.assert_allclose(
        N.depthwise_conv(x, kernel, bias), N.reference_depthwise_conv(x, kernel, bias), atol=1e-5
    )


@pytest.mark.parametrize("k", [3, 5])
@pytest.mark.parametrize("path", ["cpu_kernel", "rows", "rows_of_one", "whole"])
def test_depthwise_conv_gradients_equal_lax_conv(k, path, monkeypatch):
    # depthwise_conv has a hand-written backward pass: check it against autodiff of lax.conv,
    # for each way of computing the kernel gradient (the C++ kernel and the row chunks on CPU,
    # whole-array reductions elsewhere). 40 channels: two 16-lane blocks and a tail.
    if path == "cpu_kernel" and not cpu_kernels.available():
        pytest.skip(f"CPU kernels unavailable: {cpu_kernels.why_unavailable()}")
    if path != "cpu_kernel":
        monkeypatch.setattr(cpu_kernels, "available", lambda: False)
    if path == "rows_of_one":
        monkeypatch.setattr(N, "CPU_DKERNEL_CHUNK", 9 * 40)  # one row of w*c per chunk
    if path == "whole":  # the GPU form, run on this CPU
        monkeypatch.setattr(
            N, "_dwconv_dkernel_rows", lambda xp, dy, k: N._dwconv_dkernel_sums(xp, dy)
        )
    x = _rand(3, (2, 7, 9, 40))
    kernel, bias, dy = _rand(4, (k, k, 1, 40)), _rand(5, (40,)), _rand(6, (2, 7, 9, 40))
    loss = lambda f: lambda *a: jnp.sum(f(*a) * dy)
    got = jax.grad(loss(N.depthwise_conv), argnums=(0, 1, 2))(x, kernel, bias)
    want = jax.grad(loss(N.reference_depthwise_conv), argnums=(0, 1, 2))(x, kernel, bias)
    for g, w_ in zip(got, want, strict=True):
        assert g.shape == w_.shape
        np.testing.assert_allclose(g, w_, rtol=1e-4, atol=1e-4)


def test_cpu_kernels_build_where_a_compiler_exists():
    # CI has g++: a build failure there must not silently fall back to the slow form.
    if cpu_kernels._compiler() is None:
        pytest.skip("no C++ compiler on this machine")
    if os.environ.get(cpu_kernels.ENV_DISABLE):
        pytest.skip(f"{cpu_kernels.ENV_DISABLE} is set")
    assert cpu_kernels.available(), cpu_kernels.why_unavailable()


def test_cpu_kernels_not_built_on_gpu_hosts(monkeypatch, recwarn):
    # The CPU branch of platform_dependent is traced on GPU hosts as well: no build there.
    monkeypatch.setattr(cpu_kernels, "_state", {})
    monkeypatch.setattr(cpu_kernels, "_build", lambda: pytest.fail("must not build"))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert not cpu_kernels.available()
    assert "gpu" in cpu_kernels.why_unavailable()
    assert not [w for w in recwarn if "CPU kernels" in str(w.message)]


def test_cpu_dkernel_split_over_threads_equals_rows():
    # Large enough (9.4M multiply-adds) to be split into parts on the intra-op threads.
    if not cpu_kernels.available():
        pytest.skip(f"CPU kernels unavailable: {cpu_kernels.why_unavailable()}")
    x, dy = _rand(7, (2, 32, 64, 256)), _rand(8, (2, 32, 64, 256))
    got = jax.jit(lambda a, b: cpu_kernels.dwconv_dkernel(a, b, 3))(x, dy)
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    want = jax.jit(lambda a, b: N._dwconv_dkernel_rows(a, b, 3))(xp, dy)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError, match="must be equal rank-4"):
        cpu_kernels.dwconv_dkernel(x, dy[:1], 3)


def test_depthwise_conv_kernel_gradient_form_follows_the_lowering_platform():
    # The C++ kernel (else the row scan) is the CPU form; a CUDA lowering (from this CPU
    # host) must get the whole-array form, chosen per platform when lowering, not by the host.
    x, kernel = _rand(0, (1, 8, 16, 4)), _rand(1, (3, 3, 1, 4))
    g = jax.jit(jax.grad(lambda k_: jnp.sum(N.depthwise_conv(x, k_) ** 2)))
    cpu = g.trace(kernel).lower(lowering_platforms=("cpu",)).as_text()
    cuda = g.trace(kernel).lower(lowering_platforms=("cuda",)).as_text()
    cpu_form = cpu_kernels.DKERNEL_TARGET if cpu_kernels.available() else "stablehlo.while"
    assert cpu_form in cpu
    assert "stablehlo.while" not in cuda and cpu_kernels.DKERNEL_TARGET not in cuda


def test_attention_form_follows_the_lowering_platform():
    # implementation=None: the chunked head loop (a while loop) on CPU, the library's
    # attention for CUDA, chosen when lowering even though this host is a CPU.
    q, k = _rand(0, (1, 64, 2, 8)), _rand(1, (1, 16, 2, 8))
    f = jax.jit(lambda q_, k_: N.attention(q_, k_, k_))
    cpu = f.trace(q, k).lower(lowering_platforms=("cpu",)).as_text()
    cuda = f.trace(q, k).lower(lowering_platforms=("cuda",)).as_text()
    assert "stablehlo.while" in cpu
    assert "stablehlo.while" not in cuda
    want = jax.nn.dot_product_attention(q, k, k, implementation="xla")
    np.testing.assert_allclose(f(q, k), want, atol=1e-5)


def test_patchify_conv_equals_lax_conv():
    for r, (h, w) in [(1, (4, 6)), (2, (8, 10)), (4, (10, 13)), (8, (16, 64))]:
        x = _rand(r, (2, h, w, 5))
        kernel, bias = _rand(10 + r, (r, r, 5, 7)), _rand(20 + r, (7,))
        got = N.patchify_conv(x, kernel, bias)
        want = N.reference_patchify_conv(x, kernel, bias)
        assert got.shape == want.shape == (2, h // r, w // r, 7)
        np.testing.assert_allclose(got, want, atol=1e-4, rtol=1e-5)


def test_conv_modules_use_nn_conv_param_layout():
    """DepthwiseConv / PatchifyConv with nn.Conv's params compute nn.Conv's function."""
    import flax.linen as nn

    x = _rand(0, (1, 8, 8, 6))
    ref = nn.Conv(6, (3, 3), padding=((1, 1), (1, 1)), feature_group_count=6)
    v = ref.init(jax.random.key(0), x)
    v = jax.tree.map(lambda a: a + 0.1, v)  # non-zero bias
    np.testing.assert_allclose(DepthwiseConv(6).apply(v, x), ref.apply(v, x), atol=1e-5)
    ref = nn.Conv(4, (4, 4), strides=(4, 4), padding="VALID")
    v = jax.tree.map(lambda a: a + 0.1, ref.init(jax.random.key(1), x))
    np.testing.assert_allclose(PatchifyConv(4, 4).apply(v, x), ref.apply(v, x), atol=1e-5)


@pytest.mark.parametrize("size", [(16, 64), (12, 20)])  # integer factors; generic fallback
def test_upsample_bilinear_matches_image_resize(size):
    x = _rand(3, (2, 4, 8, 3))
    want = jax.image.resize(x, (2, *size, 3), method="bilinear")
    np.testing.assert_allclose(N.upsample_bilinear(x, size), want, atol=1e-5)


@pytest.mark.parametrize(
    "shape, size", [((2, 4, 8, 3), (16, 64)), ((1, 1, 2, 2), (3, 10)), ((1, 2, 1, 2), (8, 5))]
)
def test_upsample_bilinear_gradient_is_the_adjoint(shape, size):
    """The hand-written backward equals autodiff of jax.image.resize (factors 1-8, n = 1, 2)."""
    x = _rand(4, shape)
    g = _rand(5, (shape[0], *size, shape[3]))
    ours = jax.grad(lambda x: jnp.sum(N.upsample_bilinear(x, size) * g))(x)
    want = jax.grad(
        lambda x: jnp.sum(jax.image.resize(x, (shape[0], *size, shape[3]), "bilinear") * g)
    )(x)
    np.testing.assert_allclose(ours, want, atol=1e-5)


def test_upsample_bilinear_half_pixel_values():
    """Independent check of the align_corners=False convention on a 1-D ramp, factor 4."""
    x = jnp.array([0.0, 4.0])[None, None, :, None]
    got = np.asarray(N.upsample_bilinear(x, (1, 8)))[0, 0, :, 0]
    # source coordinate of output i is (i + 0.5) / 4 - 0.5, clamped to [0, 1]
    src = np.clip((np.arange(8) + 0.5) / 4 - 0.5, 0, 1)
    np.testing.assert_allclose(got, 4.0 * src, atol=1e-6)


@pytest.mark.parametrize("k,stride,size", [(3, 1, (8, 12)), (3, 2, (9, 14)), (5, 2, (8, 10))])
def test_overlap_conv_matches_lax_conv_and_its_gradients(k, stride, size):
    """The hand-written kernel gradient against autodiff of ``lax.conv`` (odd sizes too)."""
    x, kernel = _rand(0, (2, *size, 6)), _rand(1, (k, k, 6, 5))
    p = k // 2

    def ref(x, w):
        return jax.lax.conv_general_dilated(
            x, w, (stride, stride), ((p, p), (p, p)), dimension_numbers=("NHWC", "HWIO", "NHWC")
        )

    out = N.overlap_conv(x, kernel, stride)
    np.testing.assert_allclose(out, ref(x, kernel), atol=1e-5)
    g = _rand(2, out.shape)
    got = jax.jit(lambda x, w: jax.vjp(lambda a, b: N.overlap_conv(a, b, stride), x, w)[1](g))(
        x, kernel
    )
    want = jax.vjp(ref, x, kernel)[1](g)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_semantic_head_matches_concat_at_full_resolution():
    """Eq. 4 computed literally (per-stage Linear, resize, concat, fuse; aux = Linear on H_i)
    from the params: the folded per-stage matmuls compute the same function."""
    feats = [
        _rand(i, (2, 16 // s, 32 // s, c))
        for i, (s, c) in enumerate(zip([1, 2, 4, 8], [8, 8, 12, 16], strict=True))
    ]
    head = SemanticHead(5, embed_dim=6)
    variables = jax.jit(lambda f: head.init(jax.random.key(0), f, with_aux=True))(feats)
    p = jax.tree.map(lambda a: a + 0.1 * _rand(3, a.shape), variables["params"])
    apply = jax.jit(lambda v, f: head.apply(v, f, with_aux=True))
    logits, fused, aux = apply({**variables, "params": p}, feats)
    lin = lambda x, q: x @ np.asarray(q["kernel"], np.float64) + np.asarray(q["bias"], np.float64)
    up = lambda z: np.asarray(jax.image.resize(z, (2, 16, 32, z.shape[-1]), "bilinear"), np.float64)
    hs = [
        up(jnp.asarray(lin(np.asarray(f, np.float64), p[f"linear_c_{i}"]), jnp.float32))
        for i, f in enumerate(feats)
    ]
    pre = np.concatenate(hs, -1) @ np.asarray(p["linear_fuse"], np.float64)
    bn = p["bn"]
    want = np.maximum(pre / np.sqrt(1 + 1e-5) * np.asarray(bn["scale"]) + np.asarray(bn["bias"]), 0)
    np.testing.assert_allclose(fused, want, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(logits, lin(want, p["classifier"]), rtol=1e-4, atol=1e-4)
    for i, a in enumerate(aux):
        np.testing.assert_allclose(a, lin(hs[i], p[f"aux_{i}"]), rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------- attention
def _naive_attention(p, x, heads, r):
    """Plain-numpy efficient attention from the module's params (independent of the module)."""
    x = np.asarray(x, np.float64)
    b, h, w, c = x.shape
    lin = lambda t, q: t @ np.asarray(q["kernel"]) + np.asarray(q["bias"])
    q = lin(x.reshape(b, h * w, c), p["query"])
    kv = x
    if r > 1:
        k = np.asarray(p["sr"]["kernel"])  # [r, r, c, c]
        kv = np.einsum("bhrwsc,rscd->bhwd", x.reshape(b, h // r, r, w // r, r, c), k)
        kv = kv + np.asarray(p["sr"]["bias"])
        mu, var = kv.mean(-1, keepdims=True), kv.var(-1, keepdims=True)
        kv = (kv - mu) / np.sqrt(var + 1e-5) * np.asarray(p["sr_norm"]["scale"]) + np.asarray(
            p["sr_norm"]["bias"]
        )
    kv = kv.reshape(b, -1, c)
    k, v = lin(kv, p["key"]), lin(kv, p["value"])
    d = c // heads
    split = lambda t: t.reshape(b, -1, heads, d).transpose(0, 2, 1, 3)
    logits = split(q) @ split(k).transpose(0, 1, 3, 2) / np.sqrt(d)
    a = np.exp(logits - logits.max(-1, keepdims=True))
    a /= a.sum(-1, keepdims=True)
    o = (a @ split(v)).transpose(0, 2, 1, 3).reshape(b, h * w, c)
    return lin(o, p["proj"]).reshape(b, h, w, c)


@pytest.mark.parametrize("impl", [None, "heads", "xla"])
def test_efficient_attention_matches_naive_and_chunking_is_exact(impl):
    x = _rand(4, (2, 8, 12, 16))
    mod = EfficientAttention(16, 2, sr_ratio=2, implementation=impl)
    params = jax.jit(mod.init)(jax.random.key(0), x)["params"]
    params = jax.tree.map(lambda a: a + 0.05 * _rand(7, a.shape), params)
    got = jax.jit(mod.apply)({"params": params}, x)
    np.testing.assert_allclose(got, _naive_attention(params, x, 2, 2), atol=1e-4)
    # query chunking (24 tokens per chunk, 4 chunks) computes the same function and gradient
    chunked = EfficientAttention(16, 2, sr_ratio=2, query_chunk=24, implementation=impl)
    np.testing.assert_allclose(jax.jit(chunked.apply)({"params": params}, x), got, atol=1e-5)
    g1 = jax.jit(jax.grad(lambda p: (mod.apply({"params": p}, x) ** 2).sum()))(params)
    g2 = jax.jit(jax.grad(lambda p: (chunked.apply({"params": p}, x) ** 2).sum()))(params)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4), g1, g2)


@pytest.mark.parametrize("query_chunk", [None, 8])
def test_cpu_attention_gradient_matches_autodiff(query_chunk):
    """The hand-written (flash) backward of the CPU path against autodiff of plain softmax
    attention; batch 2 and several chunks exercise the per-image dk/dv accumulation."""
    q, k, v = 2.0 * _rand(1, (2, 24, 3, 8)), 2.0 * _rand(2, (2, 6, 3, 8)), _rand(3, (2, 6, 3, 8))
    g = _rand(9, q.shape)

    def plain(q, k, v):
        logits = jnp.einsum("btnd,bsnd->bnts", q, k) / np.sqrt(q.shape[-1])
        return jnp.einsum("bnts,bsnd->btnd", jax.nn.softmax(logits, axis=-1), v)

    heads = lambda q, k, v: N.attention(q, k, v, "heads", query_chunk)
    np.testing.assert_allclose(heads(q, k, v), plain(q, k, v), atol=1e-5)
    got = jax.jit(lambda *a: jax.vjp(heads, *a)[1](g))(q, k, v)
    want = jax.vjp(plain, q, k, v)[1](g)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert N.cpu_query_chunk(24, 6, query_chunk) == (8 if query_chunk else 24)
    assert N.cpu_query_chunk(131072, 2048) == N.CPU_LOGITS_BLOCK // 2048


def test_cpu_attention_keeps_bf16_logits_in_float32():
    """bf16 inputs: the CPU path's logits are accumulated in float32 (not rounded to bf16
    before the softmax), so it is no less accurate than XLA's dot_product_attention."""
    q, k, v = (3.0 * _rand(i, (1, 256, 1, 64)).astype(jnp.bfloat16) for i in (11, 12, 13))
    f64 = lambda a: np.asarray(a.astype(jnp.float32), np.float64)[0, :, 0]
    logits = f64(q) @ f64(k).T / 8.0
    a = np.exp(logits - logits.max(-1, keepdims=True))
    want = (a / a.sum(-1, keepdims=True)) @ f64(v)
    err = {i: np.abs(f64(N.attention(q, k, v, i)) - want).max() for i in ("heads", "xla")}
    assert err["heads"] <= 1.25 * err["xla"], err
    # the backward's dk / dv are summed over query chunks in float32 as well
    gout = _rand(14, q.shape)
    ref = {}
    for name, dt in (("f32", jnp.float32), ("heads", jnp.bfloat16), ("xla", jnp.bfloat16)):
        impl = "xla" if name == "f32" else name
        f = lambda k, v, impl=impl, dt=dt: N.attention(q.astype(dt), k, v, impl, query_chunk=64)
        _, vjp = jax.vjp(f, k.astype(dt), v.astype(dt))
        ref[name] = [np.asarray(g, np.float64) for g in vjp(gout.astype(dt))]
    for i in (0, 1):  # dk, dv
        e_heads = np.abs(ref["heads"][i] - ref["f32"][i]).max()
        e_xla = np.abs(ref["xla"][i] - ref["f32"][i]).max()
        assert e_heads <= 1.25 * e_xla, (i, e_heads, e_xla)


def test_attention_rejects_unknown_implementation():
    q = _rand(0, (1, 4, 2, 8))
    with pytest.raises(ValueError, match="implementation"):
        N.attention(q, q, q, implementation="flash")


def test_chunk_size_divides():
    for n, t in [(131072, 16384), (96, 24), (97, 10), (48, 100)]:
        c = N._chunk_size(n, t)
        assert n % c == 0 and c <= t
        assert not any(n % d == 0 for d in range(c + 1, min(t, n) + 1))


def test_drop_path_statistics():
    x = jnp.ones((4000, 2, 3))
    mod = DropPath(0.25)
    np.testing.assert_array_equal(mod.apply({}, x, False), x)
    y = np.asarray(mod.apply({}, x, True, rngs={"dropout": jax.random.key(0)}))
    per_sample = y.reshape(4000, -1)
    # a whole sample is either dropped or scaled by 1 / keep
    np.testing.assert_allclose(np.unique(per_sample.round(5)), [0.0, 1 / 0.75], rtol=1e-5)
    assert np.all(per_sample.min(1) == per_sample.max(1))
    assert abs((per_sample[:, 0] == 0).mean() - 0.25) < 0.03
    assert drop_path_rates([1, 2], 0.1) == pytest.approx([0.0, 0.05, 0.1])


def test_rem_batchnorm_statistics_are_averaged_over_axis_name():
    """pmap over 8 devices with axis_name gives the single-device full-batch BN statistics."""
    n = jax.local_device_count()
    assert n == 8, "conftest sets 8 fake CPU devices"
    x = _rand(5, (n * 2, 4, 8, 6)) * 3.0 + 1.0
    single = RangeEmbedding((8, 8))
    v = single.init(jax.random.key(0), x, False)
    y1, s1 = single.apply(v, x, True, mutable=["batch_stats"])
    multi = RangeEmbedding((8, 8), axis_name="d")
    f = jax.pmap(
        lambda v, xs: multi.apply(v, xs, True, mutable=["batch_stats"]),
        axis_name="d",
        in_axes=(None, 0),
    )
    y2, s2 = f(v, x.reshape(n, 2, 4, 8, 6))
    np.testing.assert_allclose(y2.reshape(y1.shape), y1, atol=1e-4)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a[0], b, rtol=1e-4, atol=1e-5), s2, s1)
    # and the stats really moved away from their init (mean 0 / var 1)
    assert np.abs(np.asarray(s1["batch_stats"]["bn0"]["mean"])).max() > 1e-3


# --------------------------------------------------------------------------- param counts
def _analytic_count(v: dict, num_classes: int, in_ch: int = 6, panoptic: bool = False) -> int:
    """Parameter count from the architecture description (independent of the modules)."""
    n = 0
    c_in = in_ch
    for f in v["rem_features"]:
        n += c_in * f + 2 * f  # Linear (no bias) + BN scale/bias
        c_in = f
    for c, d, r, m in zip(
        v["hidden_sizes"], v["depths"], v["sr_ratios"], v["mlp_ratios"], strict=True
    ):
        n += 9 * c_in * c + c + 2 * c  # 3x3 patch embedding + LN
        hid = int(c * m)
        blk = 4 * c + 4 * (c * c + c)  # two LNs, q k v proj
        if r > 1:
            blk += r * r * c * c + c + 2 * c  # reduction conv + LN
        blk += c * hid + hid + 9 * hid + hid + hid * c + c  # fc1, dwconv, fc2
        n += d * blk + 2 * c  # blocks + stage LN
        c_in = c
    e = v["decoder_dim"]
    n += sum(c * e + e for c in v["hidden_sizes"])  # channel unification
    n += 4 * e * e + 2 * e + e * num_classes + num_classes  # fuse (no bias), BN, classifier
    n += 4 * (e * num_classes + num_classes)  # aux heads
    if panoptic:
        ph = v["panoptic_hidden"]
        n += 2 * (e * ph + ph) + ph * 1 + 1 + ph * 2 + 2
    return n


# Pinned totals (num_classes=20); also checked against the analytic count above.
PINNED = {
    ("base", False): 27_814_308,
    ("base", True): 27_880_487,
    ("tiny", False): 3_484_516,
    ("test", False): 205_316,
    ("test", True): 206_423,
}


@pytest.mark.parametrize("variant,panoptic", sorted(PINNED))
def test_param_counts_pinned(variant, panoptic):
    model = get_model(variant, NUM_CLASSES, panoptic=panoptic)
    shapes = jax.eval_shape(lambda: model.init(RNGS, jnp.zeros((1, 16, 64, 6)), train=False))
    got = count_params(shapes["params"])
    assert got == _analytic_count(VARIANTS[variant], NUM_CLASSES, panoptic=panoptic)
    assert got == PINNED[(variant, panoptic)]
    assert all(a.dtype == jnp.float32 for a in jax.tree.leaves(shapes["params"]))


@pytest.mark.parametrize("hw", [(8, 8), (16, 64), (32, 48), (64, 384)])
def test_output_shapes_any_multiple_of_8(hw):
    model = get_model("test", NUM_CLASSES, panoptic=True)
    x = jnp.zeros((2, *hw, 6))
    v = jax.eval_shape(lambda: model.init(RNGS, x, train=False))
    out, _ = jax.eval_shape(
        lambda v: model.apply(v, x, train=True, rngs=RNGS, mutable=["batch_stats"]), v
    )
    assert out["logits"].shape == (2, *hw, NUM_CLASSES)
    assert len(out["aux_logits"]) == 4
    assert all(a.shape == (2, *hw, NUM_CLASSES) for a in out["aux_logits"])
    assert out["heatmap"].shape == (2, *hw, 1) and out["offset"].shape == (2, *hw, 2)


def test_bad_inputs_raise_clear_errors():
    model = get_model("test", NUM_CLASSES)
    with pytest.raises(ValueError, match="multiples of 8"):
        jax.eval_shape(lambda: model.init(RNGS, jnp.zeros((1, 20, 64, 6))))
    with pytest.raises(ValueError, match=r"\[B, H, W, 6\]"):
        jax.eval_shape(lambda: model.init(RNGS, jnp.zeros((1, 16, 64, 5))))
    with pytest.raises(ValueError, match="unknown variant"):
        get_model("huge", 20)
    with pytest.raises(ValueError, match="unknown RangeFormer attribute"):
        get_model("test", 20, depth=3)
    with pytest.raises(ValueError, match="num_classes"):
        get_model("test", 0)
    with pytest.raises(ValueError, match="missing key 'num_classes'"):
        model_from_config({"variant": "test"})


def test_model_from_config():
    cfg = ml_collections.ConfigDict(
        dict(
            variant="test",
            num_classes=7,
            panoptic=True,
            dtype="bfloat16",
            remat=True,
            overrides=dict(axis_name="batch", sr_ratios=[4, 2, 1, 1]),
        )
    )
    m = model_from_config(cfg)
    assert isinstance(m, RangeFormer)
    assert (m.num_classes, m.panoptic, m.dtype, m.remat) == (7, True, jnp.bfloat16, True)
    assert m.axis_name == "batch" and m.sr_ratios == (4, 2, 1, 1)
    assert m.query_chunk is not None and m.hidden_sizes == VARIANTS["test"]["hidden_sizes"]


# --------------------------------------------------------------------------- full model (compiled)
@pytest.fixture(scope="module")
def built():
    model = get_model("test", NUM_CLASSES, panoptic=True)
    x = _rand(6, (2, 16, 64, 6))
    variables = jax.jit(lambda x: model.init(RNGS, x, train=False))(x)
    evaluate = jax.jit(lambda v, x: model.apply(v, x, train=False))
    return model, variables, x, evaluate


def test_full_model_contract(built):
    model, variables, x, evaluate = built
    assert set(variables) == {"params", "batch_stats"}
    ev = evaluate(variables, x)
    assert ev["aux_logits"] == ()
    assert ev["logits"].dtype == jnp.float32 and ev["logits"].shape == (2, 16, 64, NUM_CLASSES)
    assert np.isfinite(np.asarray(ev["logits"])).all()
    # eval is per-sample (BN uses running stats): changing sample 1 leaves sample 0 unchanged
    ev2 = evaluate(variables, x.at[1].set(0.0))
    np.testing.assert_allclose(ev2["logits"][0], ev["logits"][0], atol=1e-5)
    assert not np.allclose(ev2["logits"][1], ev["logits"][1])

    train = jax.jit(
        lambda v, x, r: model.apply(v, x, train=True, rngs={"dropout": r}, mutable=["batch_stats"])
    )
    out1, upd = train(variables, x, jax.random.key(3))
    out2, _ = train(variables, x, jax.random.key(4))
    assert len(out1["aux_logits"]) == 4
    assert all(a.dtype == jnp.float32 and a.shape == ev["logits"].shape for a in out1["aux_logits"])
    # dropout / drop path are active in training and keyed by the rng
    assert not np.allclose(out1["logits"], out2["logits"])
    # BN running stats (REM + decoder) were updated
    old = jax.tree.leaves(variables["batch_stats"])
    new = jax.tree.leaves(upd["batch_stats"])
    assert len(old) == len(new) == 8 and all(
        not np.allclose(a, b) for a, b in zip(old, new, strict=True)
    )


def test_bfloat16_compute_float32_outputs():
    """bf16 compute: outputs stay float32 (full model), params float32, values close (block)."""
    bf = get_model("test", NUM_CLASSES, panoptic=True, dtype="bfloat16")
    x = jnp.zeros((1, 16, 64, 6))
    v = jax.eval_shape(lambda: bf.init(RNGS, x, train=False))
    assert all(a.dtype == jnp.float32 for a in jax.tree.leaves(v["params"]))
    out, _ = jax.eval_shape(
        lambda v: bf.apply(v, x, train=True, rngs=RNGS, mutable=["batch_stats"]), v
    )
    assert all(a.dtype == jnp.float32 for a in jax.tree.leaves(out))

    blk32 = Block(16, 2, sr_ratio=2)
    blk16 = Block(16, 2, sr_ratio=2, dtype=jnp.bfloat16)
    xb = _rand(11, (1, 8, 8, 16))
    pv = jax.jit(lambda x: blk32.init(RNGS, x))(xb)
    ref = jax.jit(blk32.apply)(pv, xb)
    got = jax.jit(blk16.apply)(pv, xb.astype(jnp.bfloat16))
    assert got.dtype == jnp.bfloat16
    err = np.abs(np.asarray(got, np.float32) - np.asarray(ref)).max()
    assert 0 < err < 0.05 * np.abs(np.asarray(ref)).max()


def test_remat_and_chunking_do_not_change_gradients():
    """Per-block nn.remat + chunked attention: same loss and gradients (incl. drop path)."""
    cfg = dict(
        hidden_sizes=(8,),
        depths=(2,),
        num_heads=(1,),
        sr_ratios=(2,),
        mlp_ratios=(2,),
        patch_sizes=(3,),
        strides=(1,),
        drop_path_rate=0.3,
    )
    plain = Encoder(**cfg)
    alt = Encoder(**cfg, remat=True, query_chunk=32)
    x = _rand(8, (2, 8, 16, 3))
    params = jax.jit(lambda x: plain.init(RNGS, x))(x)["params"]

    def grad_fn(m):
        def f(p):
            feats = m.apply({"params": p}, x, train=True, rngs={"dropout": jax.random.key(5)})
            return sum((jnp.sin(f) * (i + 1)).mean() for i, f in enumerate(feats))

        return jax.jit(jax.value_and_grad(f))

    l1, g1 = grad_fn(plain)(params)
    l2, g2 = grad_fn(alt)(params)
    np.testing.assert_allclose(l1, l2, rtol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-6), g1, g2)
    assert all(np.abs(np.asarray(g)).max() > 0 for g in jax.tree.leaves(g1))
    # the remat version really contains rematerialised (checkpoint) regions, the plain one not
    fwd = lambda m: str(jax.make_jaxpr(lambda p: m.apply({"params": p}, x))(params))
    assert "checkpoint" in fwd(alt) or "remat" in fwd(alt)
    assert "checkpoint" not in fwd(plain) and "remat" not in fwd(plain)
    # and only block-level inputs/stats are kept for backward: far fewer residuals
    import contextlib
    import io

    from jax.ad_checkpoint import print_saved_residuals

    def n_residuals(m):
        buf = io.StringIO()
        f = lambda p: sum(a.sum() for a in m.apply({"params": p}, x))
        with contextlib.redirect_stdout(buf):
            print_saved_residuals(f, params)
        return sum("from the argument" not in line for line in buf.getvalue().splitlines())

    assert 3 * n_residuals(alt) < n_residuals(plain)


def test_encoder_stage_shapes_and_strides():
    enc = Encoder(hidden_sizes=(8, 8, 16, 16), depths=(1, 1, 1, 1), num_heads=(1, 1, 2, 2))
    x = jnp.zeros((1, 16, 32, 4))
    v = jax.eval_shape(lambda: enc.init(RNGS, x))
    feats = jax.eval_shape(lambda v: enc.apply(v, x), v)
    assert [f.shape for f in feats] == [(1, 16, 32, 8), (1, 8, 16, 8), (1, 4, 8, 16), (1, 2, 4, 16)]
    with pytest.raises(ValueError, match="depths has 3 entries"):
        Encoder(depths=(1, 1, 1)).init(RNGS, x)
