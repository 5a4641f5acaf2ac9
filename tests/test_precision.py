"""The bfloat16_matmul compute policy (models/options.py): bfloat16 operands, float32
accumulation, float32 everywhere else; its gradients against float32 with bounds derived
from bfloat16's 8-bit significand, and where the policy is chosen."""

from __future__ import annotations

import jax
import jax.extend.core as jcore
import jax.numpy as jnp
import ml_collections
import ml_dtypes
import numpy as np
import pytest

from rangeformer_jax import config as config_lib
from rangeformer_jax import models
from rangeformer_jax.models import cenet, fidnet, options, rangeformer
from rangeformer_jax.models import numerics as N

BF16 = jnp.bfloat16
# Unit roundoff of bfloat16 (8 significant bits, round to nearest): |rnd(a) - a| <= U |a|,
# so a product of two rounded operands is off by at most (2U + U^2) |a b|, and a sum of
# such products by at most (2U + U^2) sum |a b| (float32 accumulation adds ~1e-7 of it).
U = 2.0**-8
PRODUCT = 2 * U + U * U
F32_SLACK = 1e-5


def _rand(seed, shape, scale=1.0):
    return scale * jax.random.normal(jax.random.key(seed), shape, jnp.float32)


def _rounded64(a):
    """a rounded to bfloat16, as float64 (the independent reference's operands)."""
    return np.asarray(a, np.float32).astype(ml_dtypes.bfloat16).astype(np.float64)


def _within(got, exact, bound, what):
    err = np.abs(np.asarray(got, np.float64) - np.asarray(exact, np.float64))
    worst = float(np.max(err - bound))
    assert worst <= 0, f"{what}: error exceeds the bf16 bound by {worst:.3g}"
    # and the rounding did happen (a float32 path would be far inside the bound)
    assert float(np.max(err)) > 1e-4 * float(np.max(bound)), f"{what}: no rounding seen"


def test_matmul_forward_and_gradients_against_float32_and_a_float64_reference():
    x, w, g = _rand(0, (3, 64, 96)), _rand(1, (96, 80), 0.1), _rand(2, (3, 64, 80))
    y, vjp = jax.vjp(lambda a, b: N.matmul(a, b, BF16), x, w)
    dx, dw = vjp(g)
    assert y.dtype == dx.dtype == dw.dtype == jnp.float32
    # exactly the float32-accumulated products of the rounded operands (and cotangent)
    xr, wr, gr = _rounded64(x), _rounded64(w), _rounded64(g)
    np.testing.assert_allclose(y, xr @ wr, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(dx, gr @ wr.T, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(dw, np.einsum("bik,bin->kn", xr, gr), rtol=1e-5, atol=1e-4)
    # and within the bf16 bound of the float32 results
    ax, aw, ag = (np.abs(np.asarray(a, np.float64)) for a in (x, w, g))
    x64, w64, g64 = (np.asarray(a, np.float64) for a in (x, w, g))
    _within(y, x64 @ w64, PRODUCT * (ax @ aw) + F32_SLACK, "forward")
    _within(dx, g64 @ w64.T, PRODUCT * (ag @ aw.T) + F32_SLACK, "dx")
    dw_exact = np.einsum("bik,bin->kn", x64, g64)
    _within(dw, dw_exact, PRODUCT * np.einsum("bik,bin->kn", ax, ag) + F32_SLACK, "dw")
    # None is the plain float32 matmul, bit for bit
    np.testing.assert_array_equal(N.matmul(x, w), x @ w)


def _conv(x, k, stride, pad):
    return jax.lax.conv_general_dilated(
        x, k, (stride, stride), ((pad, pad), (pad, pad)), dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def _conv_bounds(x, k, g, stride, pad):
    """Exact float32 (y, dx, dk) of the conv and sum|a b| bounds of each, via the same conv
    on absolute values (the forward and its transposes are sums of products)."""
    y, vjp = jax.vjp(lambda a, b: _conv(a, b, stride, pad), x, k)
    ya, vjp_abs = jax.vjp(lambda a, b: _conv(a, b, stride, pad), jnp.abs(x), jnp.abs(k))
    dxa, dka = vjp_abs(jnp.abs(g))
    return (y, *vjp(g)), (ya, dxa, dka)


@pytest.mark.parametrize("stride", [1, 2])
def test_operand_conv_and_overlap_conv_within_the_bf16_bound(stride):
    x, k = _rand(3, (2, 12, 20, 16)), _rand(4, (3, 3, 16, 24), 0.2)
    ho, wo = -(-12 // stride), -(-20 // stride)
    g = _rand(5, (2, ho, wo, 24))
    exact, bound = _conv_bounds(x, k, g, stride, 1)
    conv = N.operand_conv(BF16)
    layout = jax.lax.conv_dimension_numbers(x.shape, k.shape, ("NHWC", "HWIO", "NHWC"))
    # called as flax's nn.Conv calls it: strides, a padding list, dilations, layout
    flax_style = lambda a, b: conv(a, b, (stride, stride), [(1, 1), (1, 1)], None, None, layout)
    for name, f in (
        ("operand_conv", flax_style),
        ("overlap_conv", lambda a, b: N.overlap_conv(a, b, stride, BF16)),
    ):
        y, vjp = jax.vjp(f, x, k)
        dx, dk = vjp(g)
        assert y.dtype == dx.dtype == dk.dtype == jnp.float32, name
        _within(y, exact[0], PRODUCT * np.asarray(bound[0]) + F32_SLACK, f"{name} forward")
        # dx of both, and dk of operand_conv, are rounded to bf16 once more: + U |exact|
        for what, got, ex, b in (("dx", dx, exact[1], bound[1]), ("dk", dk, exact[2], bound[2])):
            extra = U * np.abs(np.asarray(ex)) if (what == "dx" or name == "operand_conv") else 0
            _within(got, ex, PRODUCT * np.asarray(b) + extra + F32_SLACK, f"{name} {what}")


def _matmul_flops(jaxpr, mult=1, acc=None):
    """{"bf16": flops of dots/convs with two bf16 operands, "other": the rest}, sub-jaxprs
    included (scan bodies times their length; both branches of platform_dependent)."""
    acc = acc if acc is not None else {"bf16": 0, "other": 0}
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name in ("dot_general", "conv_general_dilated"):
            a, b = (v.aval for v in eqn.invars[:2])
            if name == "dot_general":
                (lc, _), _ = eqn.params["dimension_numbers"]
                inner = np.prod([a.shape[i] for i in lc])
            else:
                spec = eqn.params["dimension_numbers"].rhs_spec
                inner = np.prod([b.shape[i] for i in spec[1:]])
            flops = 2 * np.prod(eqn.outvars[0].aval.shape) * inner * mult
            acc["bf16" if a.dtype == b.dtype == BF16 else "other"] += flops
        m = mult * (eqn.params.get("length", 1) if name == "scan" else 1)
        for sub in jcore.jaxprs_in_params(eqn.params):
            _matmul_flops(sub, m, acc)
    return acc


NETWORKS = [(rangeformer, 0.99, 0.97), (fidnet, 1.0, 1.0), (cenet, 1.0, 1.0)]


@pytest.mark.parametrize(
    "module,fwd_share,grad_share", NETWORKS, ids=[m.__name__.split(".")[-1] for m, *_ in NETWORKS]
)
def test_every_network_runs_its_matmuls_on_bf16_operands_and_returns_float32(
    module, fwd_share, grad_share
):
    # RangeFormer's remainder: the semantic head's weight-only folds (W_i @ W_fuse, tiny).
    x = _rand(6, (2, 16, 64, 6))
    f32, mixed = (module.get_model("test", 20, dtype=d) for d in ("float32", "bfloat16_matmul"))
    assert (mixed.dtype, mixed.matmul_dtype) == (jnp.float32, BF16)
    v = models.init_variables(f32, jax.random.key(1), jax.random.key(2), x.shape)

    def loss(params, m):
        out, _ = m.apply(
            {"params": params, "batch_stats": v["batch_stats"]}, x, train=True,
            rngs={"dropout": jax.random.key(3)}, mutable=["batch_stats"],
        )  # fmt: skip
        return jnp.mean(out["logits"] ** 2) + sum(jnp.mean(a**2) for a in out["aux_logits"])

    for m, want_fwd, want_grad in ((f32, 0.0, 0.0), (mixed, fwd_share, grad_share)):
        fwd_jaxpr = jax.make_jaxpr(lambda v_, x_, m=m: m.apply(v_, x_)["logits"])(v, x)
        grad_jaxpr = jax.make_jaxpr(jax.grad(lambda p, m=m: loss(p, m)))(v["params"])
        fwd, grad = _matmul_flops(fwd_jaxpr.jaxpr), _matmul_flops(grad_jaxpr.jaxpr)
        for what, acc, want in (("forward", fwd, want_fwd), ("gradient", grad, want_grad)):
            share = acc["bf16"] / (acc["bf16"] + acc["other"])
            assert share >= want and (want > 0 or share == 0), (module.__name__, what, share)
    # (the mixed policy's jaxprs, last in the loop: float32 logits and float32 gradients)
    assert [a.dtype for a in fwd_jaxpr.out_avals] == [jnp.dtype(jnp.float32)]
    assert {a.dtype for a in grad_jaxpr.out_avals} == {jnp.dtype(jnp.float32)}


@pytest.mark.slow  # trains or compiles a real-size program: out of the fast subset
def test_rangeformer_gradient_within_a_few_roundings_of_float32():
    # Whole-network: the policy's parameter gradient differs from float32's by the
    # propagated operand roundings, a few U in relative norm for the LayerNorm-ed
    # transformer (measured 4.8 U); 8 U leaves room, a wrong backward would be O(1).
    x = _rand(7, (2, 16, 64, 6))
    f32 = rangeformer.get_model("test", 20)
    mixed = rangeformer.get_model("test", 20, dtype="bfloat16_matmul")
    v = models.init_variables(f32, jax.random.key(1), jax.random.key(2), x.shape)

    def grads(m):
        def loss(params):
            out, _ = m.apply(
                {"params": params, "batch_stats": v["batch_stats"]}, x, train=True,
                rngs={"dropout": jax.random.key(3)}, mutable=["batch_stats"],
            )  # fmt: skip
            return jnp.mean(out["logits"] ** 2)

        leaves = jax.tree_util.tree_leaves(jax.jit(jax.grad(loss))(v["params"]))
        return np.concatenate([np.asarray(g, np.float64).ravel() for g in leaves])

    a, b = grads(f32), grads(mixed)
    rel = float(np.linalg.norm(a - b) / np.linalg.norm(a))
    assert 0.1 * U < rel < 8 * U, rel
    logits = [jax.jit(m.apply)(v, x)["logits"] for m in (f32, mixed)]
    assert float(jnp.max(jnp.abs(logits[0] - logits[1])) / jnp.max(jnp.abs(logits[0]))) < 2e-2


def test_cpu_auto_follows_the_cpus_bf16_dot_flags(tmp_path):
    with_bf16 = tmp_path / "zen4"
    with_bf16.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16\n")
    without = tmp_path / "zen3"
    without.write_text("processor\t: 0\nflags\t\t: fpu avx2 fma vaes\n")
    arm = tmp_path / "graviton3"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd sve bf16 i8mm\n")
    assert options.cpu_has_bf16_dot.__wrapped__(str(with_bf16))
    assert not options.cpu_has_bf16_dot.__wrapped__(str(without))
    assert options.cpu_has_bf16_dot.__wrapped__(str(arm))
    assert not options.cpu_has_bf16_dot.__wrapped__(str(tmp_path / "missing"))
    want = "bfloat16_matmul" if options.cpu_has_bf16_dot() else "float32"
    assert options.resolve_policy("cpu_auto") == want
    m = rangeformer.get_model("test", 20, dtype="cpu_auto")
    assert m.matmul_dtype == (BF16 if want == "bfloat16_matmul" else None)


def test_policy_names_are_checked_and_the_cpu_configs_use_cpu_auto():
    from configs import demo, kitti

    for cfg in (demo.get_config(), kitti.get_config("tiny")):
        assert cfg.model.dtype == "cpu_auto"
    cfg = demo.get_config()
    cfg.model.dtype = "bf16"
    with pytest.raises(config_lib.ConfigError, match="config.model.dtype: unknown dtype 'bf16'"):
        config_lib.validate_config(cfg, num_devices=1)
    with pytest.raises(ValueError, match="unknown dtype 'half'"):
        fidnet.get_model("test", 20, dtype="half")
    assert isinstance(cfg, ml_collections.ConfigDict)
