"""All-MLP semantic head and auxiliary heads (paper §3.2 "Semantic Head", Eq. 4).

Per stage: ``H_i = Upsample(Linear_i(F_i))`` (channel then spatial unification to 256 x H x W);
``logits = Linear(ReLU(BN(Linear(concat(H_1..H_4)))))`` (SegFormer's decode head, so its
weights can be imported); auxiliary head ``i`` = one Linear on ``H_i``, training only.

Both Linear maps commute with bilinear upsampling (upsampling is linear with weights summing to
one), so they are applied at each stage's own resolution and only their 256-channel (main) or
C-channel (aux) results are upsampled. This computes exactly the same function as
concatenating at full resolution, without the full-resolution 1024 -> 256 matmul. And since
``H_i`` itself is only ever multiplied by a matrix (its ``linear_fuse`` block, the aux
classifier), each stage's two maps are folded into one, ``F_i @ (W_i @ W_fuse_i)``: at stage 1
(full resolution, 128 channels) that is one 128 -> 256 matmul instead of 128 -> 256 -> 256.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from rangeformer_jax.models.layers import upsample_bilinear

Dtype = Any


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
    """feats (list of ``[B, H_i, W_i, C_i]``, stage 1 at full resolution) ->
    ``(logits [B,H,W,K], fused [B,H,W,embed_dim], aux tuple of [B,H,W,K])``.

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
            y = upsample_bilinear(f @ (w @ wf) + b @ wf, size)
            fused = y if fused is None else fused + y
            if with_aux:
                wa, ba = _DenseParams(self.num_classes, name=f"aux_{i}", **kw)(self.embed_dim)
                a = f @ (w @ wa) + (b @ wa + ba)
                aux.append(upsample_bilinear(a, size).astype(jnp.float32))
        fused = nn.BatchNorm(
            use_running_average=not train,
            momentum=self.bn_momentum,
            epsilon=1e-5,
            axis_name=self.axis_name,
            name="bn",
            **kw,
        )(fused)
        fused = nn.relu(fused)
        h = nn.Dropout(self.dropout, deterministic=not train)(fused)
        logits = nn.Dense(self.num_classes, name="classifier", **kw)(h)
        return logits.astype(jnp.float32), fused, tuple(aux)
