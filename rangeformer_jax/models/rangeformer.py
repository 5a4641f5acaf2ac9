"""RangeFormer and Panoptic-RangeFormer, top to bottom (Kong et al., "Rethinking Range View
Representation for LiDAR Segmentation", ICCV 2023, §3.2 and appendix "Model Configuration").

Shapes, for a batch of B range images of H x W pixels and K classes (channels-last
throughout; token grids stay images, so the patch embeddings, the key/value reduction and
the Mix-FFN's depthwise conv need no reshapes)::

    x       [B, H, W, 6]         range, x, y, z, intensity, mask (paper Eq. 1)
    REM     [B, H, W, 128]       Range Embedding Module: per-pixel MLP 6 -> 64 -> 128 -> 128
    stage i [B, H/s, W/s, C_i]   s = 1, 2, 4, 8: OverlapPatchEmbed (3x3 conv, stride 1 then 2)
                                 -> depths[i] x Block -> LayerNorm
      Block                      x + DropPath(EfficientAttention(LN(x)))   reduced-KV, Eq. 2
                                 x + DropPath(MixFFN(LN(x)))
    head    [B, H, W, K]         all-MLP semantic head (Eq. 4) + 4 auxiliary heads (training)
    panoptic [B, H, W, 1], [B, H, W, 2]   instance-centre heatmap and XY offset

H and W must be multiples of :data:`STRIDE` (three stride-2
stages; the KV reduction ratios R divide the stage sizes).

Usage::

    model = get_model("base", num_classes=20)            # or model_from_config(cfg.model)
    variables = model.init({"params": rng, "dropout": rng}, x, train=False)   # x [B,H,W,6]
    out, updates = model.apply(variables, x, train=True, rngs={"dropout": rng},
                               mutable=["batch_stats"])
    out["logits"]      # [B, H, W, K] float32
    out["aux_logits"]  # tuple of 4 x [B, H, W, K] (train=True only, else ())
    out["heatmap"], out["offset"]   # [B,H,W,1], [B,H,W,2] when panoptic

Variants (:data:`VARIANTS`):

* ``base``: the paper's configuration: channels [128, 128, 320, 512], depths [3, 4, 6, 3]
  (MiT-B2; the paper's "heads [3, 4, 6, 3]" cannot divide 128 channels), heads [2, 2, 5, 8]
  (head dim 64), R [8, 4, 2, 1], MLP ratio 4, decoder 256.
* ``tiny``: CPU demo scale (MiT-B0-like widths).
* ``test``: unit tests (a few hundred thousand parameters).

Parameters are float32 (``param_dtype``); ``dtype`` is the compute dtype (e.g. bfloat16).
Parameter names follow SegFormer's so that its weights import (``convert.py``); every conv
stores its kernel in ``flax.linen.Conv`` layout. The numeric kernels (custom-gradient
GELU, depthwise conv, attention, upsampling) are in :mod:`~rangeformer_jax.models.numerics`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from rangeformer_jax.models.batchnorm import BatchNorm
from rangeformer_jax.models.numerics import (
    attention,
    dense_dot_general,
    depthwise_conv,
    gelu,
    matmul,
    overlap_conv,
    patchify_conv,
    upsample_bilinear,
)
from rangeformer_jax.models.options import check_build_args

Dtype = Any

# The network's total downsampling: three stride-2 stages after the stride-1 overlapping
# patch embedding (paper §3.2). H and W (W / Z with STR) must be multiples of it.
STRIDE = 8

VARIANTS: dict[str, dict[str, Any]] = {
    "base": dict(
        rem_features=(64, 128, 128),
        hidden_sizes=(128, 128, 320, 512),
        depths=(3, 4, 6, 3),
        num_heads=(2, 2, 5, 8),
        sr_ratios=(8, 4, 2, 1),
        mlp_ratios=(4, 4, 4, 4),
        decoder_dim=256,
        panoptic_hidden=128,
        drop_path_rate=0.1,
    ),
    "tiny": dict(
        rem_features=(32, 64, 64),
        hidden_sizes=(32, 64, 160, 256),
        depths=(2, 2, 2, 2),
        num_heads=(1, 2, 5, 8),
        sr_ratios=(8, 4, 2, 1),
        mlp_ratios=(4, 4, 4, 4),
        decoder_dim=128,
        panoptic_hidden=64,
        drop_path_rate=0.1,
    ),
    "test": dict(
        rem_features=(8, 16, 16),
        hidden_sizes=(16, 32, 48, 64),
        depths=(1, 1, 1, 1),
        num_heads=(1, 2, 2, 4),
        sr_ratios=(8, 4, 2, 1),
        mlp_ratios=(4, 4, 4, 4),
        decoder_dim=32,
        panoptic_hidden=16,
        drop_path_rate=0.1,
    ),
}

# Query chunk used for the attention when remat is on. Remat keeps only block inputs, so
# the [heads, T, S] logits of stage 1 become the largest live buffer of the backward
# pass; chunking the queries bounds them (benchmarks/gpu_memory.py measures the choice).
DEFAULT_REMAT_QUERY_CHUNK = 4096


# ------------------------------------------------------------- Range Embedding Module (§3.2 "REM")
class RangeEmbedding(nn.Module):
    """REM: per-pixel MLP 6 -> 64 -> 128 -> 128, each Linear -> BatchNorm -> GELU (appendix).

    x ``[B, H, W, Cin]`` -> ``[B, H, W, features[-1]]``. BatchNorm statistics live in the
    ``batch_stats`` collection; ``axis_name`` averages them over a pmap/shard_map axis.
    The Linear layers have no bias because the BatchNorm that follows cancels it.
    """

    features: Sequence[int] = (64, 128, 128)
    momentum: float = 0.9  # = 1 - PyTorch's 0.1
    epsilon: float = 1e-5
    axis_name: str | None = None
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    matmul_dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        for i, f in enumerate(self.features):
            x = nn.Dense(
                f,
                use_bias=False,
                dtype=self.dtype,
                param_dtype=self.param_dtype,
                dot_general=dense_dot_general(self.matmul_dtype),
                name=f"fc{i}",
            )(x)
            x = BatchNorm(
                use_running_average=not train,
                momentum=self.momentum,
                epsilon=self.epsilon,
                axis_name=self.axis_name,
                dtype=self.dtype,
                param_dtype=self.param_dtype,
                name=f"bn{i}",
            )(x)
            x = gelu(x)
        return x


# -------------------------------------------------------------- overlapping patch embedding (§3.2)
class OverlapConv(nn.Module):
    """:func:`overlap_conv` with ``nn.Conv``'s params (``kernel [k, k, Cin, features]``,
    ``bias``), initialisers and names, so checkpoints and weight import are unchanged."""

    features: int
    kernel_size: int = 3
    stride: int = 1
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    matmul_dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k = self.kernel_size
        if k % 2 != 1:
            raise ValueError(f"OverlapConv: kernel_size must be odd, got {k}")
        kernel = self.param(
            "kernel",
            nn.initializers.lecun_normal(),
            (k, k, x.shape[-1], self.features),
            self.param_dtype,
        )
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype)
        x, kernel = x.astype(self.dtype), kernel.astype(self.dtype)
        return overlap_conv(x, kernel, self.stride, self.matmul_dtype) + bias.astype(self.dtype)


class OverlapPatchEmbed(nn.Module):
    """Overlap patch embedding: k x k conv (padding k//2, stride s) then LayerNorm.

    ``[B, H, W, Cin]`` -> ``[B, ceil(H/s), ceil(W/s), features]`` (= H/s for even H, s=2).
    """

    features: int
    patch_size: int = 3
    stride: int = 1
    epsilon: float = 1e-5
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    matmul_dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = OverlapConv(
            self.features,
            self.patch_size,
            self.stride,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            matmul_dtype=self.matmul_dtype,
            name="proj",
        )(x)
        return nn.LayerNorm(
            epsilon=self.epsilon, dtype=self.dtype, param_dtype=self.param_dtype, name="norm"
        )(x)


# --------------------------------------------------------- reduced-KV self-attention (§3.2, Eq. 2)
class PatchifyConv(nn.Module):
    """Kernel = stride = r conv (no padding) with ``nn.Conv``-layout params, as patchify +
    matmul (:func:`~rangeformer_jax.models.numerics.patchify_conv`)."""

    features: int
    ratio: int
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    matmul_dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        r = self.ratio
        kernel = self.param(
            "kernel",
            nn.initializers.lecun_normal(),
            (r, r, x.shape[-1], self.features),
            self.param_dtype,
        )
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype)
        return patchify_conv(x.astype(self.dtype), kernel, bias, self.matmul_dtype)


class EfficientAttention(nn.Module):
    """Multi-head self-attention with keys/values reduced by R (PVT/SegFormer, paper Eq. 2).

    q = Linear(x); kv input = LayerNorm(Conv_{k=s=R}(x)) when R > 1; softmax(q k^T / sqrt(d)) v;
    output Linear. x ``[B, H, W, C]`` -> ``[B, H, W, C]``. The softmax attention is
    :func:`attention`: ``jax.nn.dot_product_attention`` (fused kernels where the backend has
    them) off CPU, a head-by-head chunked version on CPU; ``query_chunk`` bounds the logits'
    memory (see there).
    """

    dim: int
    num_heads: int
    sr_ratio: int = 1
    query_chunk: int | None = None
    implementation: str | None = None
    epsilon: float = 1e-5
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    matmul_dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.dim % self.num_heads:
            raise ValueError(
                f"EfficientAttention: dim {self.dim} not divisible by heads {self.num_heads}"
            )
        b, h, w, c = x.shape
        hd = self.dim // self.num_heads
        mm = dict(dtype=self.dtype, param_dtype=self.param_dtype, matmul_dtype=self.matmul_dtype)
        dense = lambda name: nn.Dense(
            self.dim,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            dot_general=dense_dot_general(self.matmul_dtype),
            name=name,
        )
        q = dense("query")(x).reshape(b, h * w, self.num_heads, hd)
        kv = x
        if self.sr_ratio > 1:
            kv = PatchifyConv(self.dim, self.sr_ratio, name="sr", **mm)(x)
            kv = nn.LayerNorm(
                epsilon=self.epsilon, dtype=self.dtype, param_dtype=self.param_dtype, name="sr_norm"
            )(kv)
        s = kv.shape[1] * kv.shape[2]
        k = dense("key")(kv).reshape(b, s, self.num_heads, hd)
        v = dense("value")(kv).reshape(b, s, self.num_heads, hd)
        if self.matmul_dtype is not None:
            # Operands of both attention products; the logits and the softmax stay float32
            # (numerics.attention accumulates both products in float32).
            q, k, v = (a.astype(self.matmul_dtype) for a in (q, k, v))
        out = attention(q, k, v, self.implementation, self.query_chunk).astype(self.dtype)
        return dense("proj")(out.reshape(b, h, w, self.dim))


# --------------------------------------------------------------------------- Mix-FFN (§3.2)
class DepthwiseConv(nn.Module):
    """3x3 depthwise conv (zero padding) with ``nn.Conv``-layout params, via shifted adds
    (:func:`~rangeformer_jax.models.numerics.depthwise_conv` says why)."""

    features: int
    kernel_size: int = 3
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k = self.kernel_size
        # Same init as nn.Conv(feature_group_count=C): fan_in = k*k.
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (k, k, 1, self.features), self.param_dtype
        )
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype)
        return depthwise_conv(x.astype(self.dtype), kernel, bias)


class MixFFN(nn.Module):
    """Mix-FFN: Linear(C -> hidden) -> 3x3 depthwise conv -> GELU -> Linear(hidden -> C).

    The zero-padded depthwise conv is the implicit position encoding (no position embedding).
    """

    dim: int
    hidden: int
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    matmul_dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        dot = dense_dot_general(self.matmul_dtype)
        x = nn.Dense(self.hidden, dot_general=dot, name="fc1", **kw)(x)
        # The depthwise conv is shifted multiply-adds, not a matmul: float32 in every policy.
        x = DepthwiseConv(self.hidden, name="dwconv", **kw)(x)
        x = gelu(x)
        return nn.Dense(self.dim, dot_general=dot, name="fc2", **kw)(x)


# ------------------------------------------------------------ transformer block and encoder (§3.2)
class DropPath(nn.Module):
    """Stochastic depth: drops the whole residual branch per sample (rng stream 'dropout')."""

    rate: float

    @nn.compact
    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        if not train or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        rng = self.make_rng("dropout")
        mask = jax.random.bernoulli(rng, keep, (x.shape[0],) + (1,) * (x.ndim - 1))
        return jnp.where(mask, x / keep, jnp.zeros_like(x))


class Block(nn.Module):
    """Pre-norm transformer block: x + DropPath(Attn(LN(x))), then x + DropPath(MixFFN(LN(x))).

    x ``[B, H, W, C]`` -> same shape.
    """

    dim: int
    num_heads: int
    sr_ratio: int = 1
    mlp_ratio: float = 4.0
    drop_path: float = 0.0
    epsilon: float = 1e-6
    query_chunk: int | None = None
    attn_implementation: str | None = None
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    matmul_dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        y = nn.LayerNorm(epsilon=self.epsilon, name="norm1", **kw)(x)
        y = EfficientAttention(
            self.dim,
            self.num_heads,
            self.sr_ratio,
            query_chunk=self.query_chunk,
            implementation=self.attn_implementation,
            matmul_dtype=self.matmul_dtype,
            name="attn",
            **kw,
        )(y)
        x = x + DropPath(self.drop_path, name="drop_path1")(y, train)
        y = nn.LayerNorm(epsilon=self.epsilon, name="norm2", **kw)(x)
        hidden = int(self.dim * self.mlp_ratio)
        y = MixFFN(self.dim, hidden, matmul_dtype=self.matmul_dtype, name="mlp", **kw)(y)
        return x + DropPath(self.drop_path, name="drop_path2")(y, train)


def drop_path_rates(depths: Sequence[int], rate: float) -> list[float]:
    """Linearly increasing stochastic-depth rates 0 .. ``rate`` over all blocks (SegFormer)."""
    n = sum(depths)
    return [rate * i / max(n - 1, 1) for i in range(n)]


class Encoder(nn.Module):
    """Hierarchical MiT-style encoder (paper §3.2 "Architecture"): 4 features
    ``[B, H/s_i, W/s_i, hidden_sizes[i]]`` from x ``[B, H, W, Cin]``, s_i = 1, 2, 4, 8.

    Stage i = :class:`OverlapPatchEmbed` (3x3, stride 1 for stage 1 and 2 after) ->
    ``depths[i]`` :class:`Block` s -> LayerNorm. Stochastic depth grows linearly over all
    blocks (:func:`drop_path_rates`).
    Param names: ``patch_embed_{i}``, ``block_{i}_{j}``, ``norm_{i}`` (see ``convert.py``).
    ``remat`` wraps each block in ``nn.remat`` (only block inputs are kept for backward).
    """

    hidden_sizes: Sequence[int] = (128, 128, 320, 512)
    depths: Sequence[int] = (3, 4, 6, 3)
    num_heads: Sequence[int] = (2, 2, 5, 8)
    sr_ratios: Sequence[int] = (8, 4, 2, 1)
    mlp_ratios: Sequence[float] = (4, 4, 4, 4)
    patch_sizes: Sequence[int] = (3, 3, 3, 3)
    strides: Sequence[int] = (1, 2, 2, 2)
    drop_path_rate: float = 0.1
    block_epsilon: float = 1e-6
    embed_epsilon: float = 1e-5
    remat: bool = False
    query_chunk: int | None = None
    attn_implementation: str | None = None
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    matmul_dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: jax.Array, train: bool = False) -> list[jax.Array]:
        n = len(self.hidden_sizes)
        for name, seq in (
            ("depths", self.depths),
            ("num_heads", self.num_heads),
            ("sr_ratios", self.sr_ratios),
            ("mlp_ratios", self.mlp_ratios),
            ("patch_sizes", self.patch_sizes),
            ("strides", self.strides),
        ):
            if len(seq) != n:
                raise ValueError(f"Encoder: {name} has {len(seq)} entries, hidden_sizes has {n}")
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        # static_argnums counts self as 0: `train` (arg 2) must be a Python bool inside remat.
        block_cls = nn.remat(Block, static_argnums=(2,)) if self.remat else Block
        dpr = drop_path_rates(self.depths, self.drop_path_rate)
        feats, k = [], 0
        for i in range(n):
            x = OverlapPatchEmbed(
                self.hidden_sizes[i],
                self.patch_sizes[i],
                self.strides[i],
                epsilon=self.embed_epsilon,
                matmul_dtype=self.matmul_dtype,
                name=f"patch_embed_{i}",
                **kw,
            )(x)
            for j in range(self.depths[i]):
                x = block_cls(
                    self.hidden_sizes[i],
                    self.num_heads[i],
                    self.sr_ratios[i],
                    self.mlp_ratios[i],
                    dpr[k],
                    epsilon=self.block_epsilon,
                    query_chunk=self.query_chunk,
                    attn_implementation=self.attn_implementation,
                    matmul_dtype=self.matmul_dtype,
                    name=f"block_{i}_{j}",
                    **kw,
                )(x, train)
                k += 1
            x = nn.LayerNorm(epsilon=self.block_epsilon, name=f"norm_{i}", **kw)(x)
            feats.append(x)
        return feats


# ---------------------------------------- all-MLP semantic head with auxiliary heads (§3.2, Eq. 4)
class _DenseParams(nn.Module):
    """The ``kernel [in, features]`` and ``bias [features]`` of an ``nn.Dense`` (same names,
    initialisers and RNG streams), returned in the compute dtype for folding."""

    features: int
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, in_features: int) -> tuple[jax.Array, jax.Array]:
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (in_features, self.features), self.param_dtype
        )
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype)
        return kernel.astype(self.dtype), bias.astype(self.dtype)


class SemanticHead(nn.Module):
    """All-MLP semantic head and auxiliary heads (paper §3.2 "Semantic Head", Eq. 4).

    feats (list of ``[B, H_i, W_i, C_i]``, stage 1 at full resolution) ->
    ``(logits [B,H,W,K], fused [B,H,W,embed_dim], aux tuple of [B,H,W,K])``.

    Per stage ``H_i = Upsample(Linear_i(F_i))`` (channel then spatial unification to
    embed_dim x H x W); ``logits = Linear(ReLU(BN(Linear(concat(H_1..H_4)))))``, SegFormer's
    decode head so that its weights import; auxiliary head i = one Linear on ``H_i``,
    training only.

    Both Linear maps commute with bilinear upsampling (it is linear, with weights summing
    to one), so they run at each stage's own resolution and only their embed_dim (main) or
    K-channel (aux) results are upsampled: the same function as concatenating at full
    resolution, without the full-resolution ``n*embed_dim -> embed_dim`` matmul. And since
    ``H_i`` is only ever multiplied by a matrix (its block of ``linear_fuse``, the aux
    classifier), each stage's two maps are folded into one, ``F_i @ (W_i @ W_fuse_i)``:
    at full resolution one ``C_1 -> embed_dim`` matmul instead of two.

    ``linear_fuse/kernel`` is ``[n*embed_dim, embed_dim]`` with input rows in stage order
    1..n (SegFormer concatenates in reverse order; ``convert.py`` permutes).
    ``aux`` is empty unless ``with_aux``.
    """

    num_classes: int
    embed_dim: int = 256
    dropout: float = 0.1
    bn_momentum: float = 0.9
    axis_name: str | None = None
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    matmul_dtype: Dtype | None = None

    @nn.compact
    def __call__(
        self, feats: Sequence[jax.Array], train: bool = False, with_aux: bool = False
    ) -> tuple[jax.Array, jax.Array, tuple[jax.Array, ...]]:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        n = len(feats)
        size = feats[0].shape[1:3]
        fuse_kernel = self.param(
            "linear_fuse",
            nn.initializers.lecun_normal(),
            (n * self.embed_dim, self.embed_dim),
            self.param_dtype,
        ).astype(self.dtype)
        fused, aux = None, []
        for i, f in enumerate(feats):
            w, b = _DenseParams(self.embed_dim, name=f"linear_c_{i}", **kw)(f.shape[-1])
            wf = fuse_kernel[i * self.embed_dim : (i + 1) * self.embed_dim]
            y = upsample_bilinear(matmul(f, w @ wf, self.matmul_dtype) + b @ wf, size)
            fused = y if fused is None else fused + y
            if with_aux:
                wa, ba = _DenseParams(self.num_classes, name=f"aux_{i}", **kw)(self.embed_dim)
                a = matmul(f, w @ wa, self.matmul_dtype) + (b @ wa + ba)
                aux.append(upsample_bilinear(a, size).astype(jnp.float32))
        fused = BatchNorm(
            use_running_average=not train,
            momentum=self.bn_momentum,
            epsilon=1e-5,
            axis_name=self.axis_name,
            name="bn",
            **kw,
        )(fused)
        fused = nn.relu(fused)
        h = nn.Dropout(self.dropout, deterministic=not train)(fused)
        dot = dense_dot_general(self.matmul_dtype)
        logits = nn.Dense(self.num_classes, dot_general=dot, name="classifier", **kw)(h)
        return logits.astype(jnp.float32), fused, tuple(aux)


# ------------------------------------------------------------ panoptic head (§3.2 "Panoptic Head")
class PanopticHead(nn.Module):
    """Panoptic head (paper §3.2 "Panoptic Head"; bottom-up, Panoptic-PolarNet style):
    fused decoder features ``[B, H, W, D]`` -> ``(heatmap [B,H,W,1], offset [B,H,W,2])``.

    Class-agnostic: per pixel an instance-centre heatmap value and the XY offset to its
    instance centre. Grouping (NMS on the heatmap, offsets -> centres, majority vote of
    semantic labels) happens in ``postprocess.py``, not here.

    Two per-pixel MLP branches ``Linear(D -> hidden) -> GELU -> Linear(hidden -> k)``.
    Outputs are raw (no activation), float32: the heatmap regresses a Gaussian target in [0, 1]
    with MSE and the offset is an L1-regressed XY vector in metres, as in Panoptic-PolarNet.
    """

    hidden: int = 128
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    matmul_dtype: Dtype | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        outs = []
        kw["dot_general"] = dense_dot_general(self.matmul_dtype)
        for name, k in (("heatmap", 1), ("offset", 2)):
            y = nn.Dense(self.hidden, name=f"{name}_fc0", **kw)(x)
            y = nn.Dense(k, name=f"{name}_fc1", **kw)(gelu(y))
            outs.append(y.astype(jnp.float32))
        return outs[0], outs[1]


# ------------------------------------------------------------------------------------- the network
class RangeFormer(nn.Module):
    """RangeFormer: x ``[B, H, W, in_channels]`` -> dict of outputs (see the module docstring).

    REM -> :class:`Encoder` -> :class:`SemanticHead` (+ aux heads in training)
    [-> :class:`PanopticHead` on the head's fused features when ``panoptic``]. Submodule
    names ``rem``, ``encoder``, ``decoder``, ``panoptic_head`` are the param tree's top level.
    """

    num_classes: int
    in_channels: int = 6
    rem_features: Sequence[int] = (64, 128, 128)
    hidden_sizes: Sequence[int] = (128, 128, 320, 512)
    depths: Sequence[int] = (3, 4, 6, 3)
    num_heads: Sequence[int] = (2, 2, 5, 8)
    sr_ratios: Sequence[int] = (8, 4, 2, 1)
    mlp_ratios: Sequence[float] = (4, 4, 4, 4)
    decoder_dim: int = 256
    head_dropout: float = 0.1
    drop_path_rate: float = 0.1
    block_epsilon: float = 1e-6
    panoptic: bool = False
    panoptic_hidden: int = 128
    remat: bool = False
    query_chunk: int | None = None
    attn_implementation: str | None = None
    axis_name: str | None = None
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    matmul_dtype: Dtype | None = None

    def setup(self):
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype, matmul_dtype=self.matmul_dtype)
        self.rem = RangeEmbedding(tuple(self.rem_features), axis_name=self.axis_name, **kw)
        self.encoder = Encoder(
            hidden_sizes=tuple(self.hidden_sizes),
            depths=tuple(self.depths),
            num_heads=tuple(self.num_heads),
            sr_ratios=tuple(self.sr_ratios),
            mlp_ratios=tuple(self.mlp_ratios),
            drop_path_rate=self.drop_path_rate,
            block_epsilon=self.block_epsilon,
            remat=self.remat,
            query_chunk=self.query_chunk,
            attn_implementation=self.attn_implementation,
            **kw,
        )
        self.decoder = SemanticHead(
            self.num_classes,
            self.decoder_dim,
            dropout=self.head_dropout,
            axis_name=self.axis_name,
            **kw,
        )
        if self.panoptic:
            self.panoptic_head = PanopticHead(self.panoptic_hidden, **kw)

    def __call__(self, x: jax.Array, train: bool = False) -> dict[str, Any]:
        if x.ndim != 4 or x.shape[-1] != self.in_channels:
            raise ValueError(
                f"RangeFormer: x must be [B, H, W, {self.in_channels}], got shape {x.shape}"
            )
        h, w = x.shape[1], x.shape[2]
        if h % STRIDE or w % STRIDE:
            raise ValueError(
                f"RangeFormer: H and W of x must be multiples of {STRIDE}, got {h}x{w}"
            )
        x = x.astype(self.dtype)
        feats = self.encoder(self.rem(x, train), train)
        # Aux heads are built at init so that their params exist for training.
        with_aux = train or self.is_initializing()
        logits, fused, aux = self.decoder(feats, train, with_aux)
        out: dict[str, Any] = {"logits": logits, "aux_logits": aux if train else ()}
        if self.panoptic:
            out["heatmap"], out["offset"] = self.panoptic_head(fused)
        return out

    def forward_features(self, e: jax.Array, train: bool = False) -> dict[str, Any]:
        """Encoder + semantic head on an already embedded input ``e [B, H, W, rem_features[-1]]``
        (bypasses REM; used for the SegFormer parity test). Returns ``features`` (the 4 stage
        outputs) and ``logits``."""
        feats = self.encoder(e.astype(self.dtype), train)
        logits, _, _ = self.decoder(feats, train, False)
        return {"features": feats, "logits": logits}


# ------------------------------------------------------------------------------------ construction
def get_model(
    variant: str,
    num_classes: int,
    panoptic: bool = False,
    dtype: Dtype | str = jnp.float32,
    remat: bool = False,
    **overrides,
) -> RangeFormer:
    """Build a :class:`RangeFormer` from a :data:`VARIANTS` entry.

    ``dtype`` is the compute dtype (a jnp dtype) or a policy name of
    :mod:`~rangeformer_jax.models.options` ("float32", "bfloat16", "bfloat16_matmul",
    "cpu_auto"); params stay float32.
    ``remat=True`` also sets ``query_chunk`` to :data:`DEFAULT_REMAT_QUERY_CHUNK` unless given.
    ``overrides`` replace any other :class:`RangeFormer` attribute (e.g. ``axis_name``,
    ``drop_path_rate``, ``sr_ratios``).
    """
    dtype, matmul_dtype = check_build_args(
        "get_model", RangeFormer, VARIANTS, variant, num_classes, dtype, overrides
    )
    kwargs = dict(VARIANTS[variant])
    if remat:
        kwargs["query_chunk"] = DEFAULT_REMAT_QUERY_CHUNK
    kwargs.update(overrides)
    kwargs.setdefault("matmul_dtype", matmul_dtype)
    return RangeFormer(
        num_classes=num_classes, panoptic=panoptic, dtype=dtype, remat=remat, **kwargs
    )


def model_from_config(cfg: Mapping[str, Any]) -> RangeFormer:
    """Build from a ``model`` config group (ml_collections ConfigDict or dict) with keys
    ``variant`` (str), ``num_classes`` (int), optional ``panoptic`` (bool), ``dtype`` (str),
    ``remat`` (bool) and ``overrides`` (mapping of extra :class:`RangeFormer` attributes)."""
    cfg = dict(cfg)
    for key in ("variant", "num_classes"):
        if key not in cfg:
            raise ValueError(f"model config: missing key {key!r}")
    known = {"variant", "num_classes", "panoptic", "dtype", "remat", "overrides"}
    bad = sorted(set(cfg) - known)
    if bad:
        raise ValueError(f"model config: unknown key(s) {bad}; allowed {sorted(known)}")
    overrides = dict(cfg.get("overrides") or {})
    for k, v in overrides.items():
        if isinstance(v, list):
            overrides[k] = tuple(v)
    return get_model(
        cfg["variant"],
        int(cfg["num_classes"]),
        panoptic=bool(cfg.get("panoptic", False)),
        dtype=cfg.get("dtype", "float32"),
        remat=bool(cfg.get("remat", False)),
        **overrides,
    )


def count_params(params) -> int:
    """Total number of parameter scalars in a params pytree."""
    return int(sum(p.size for p in jax.tree_util.tree_leaves(params)))
