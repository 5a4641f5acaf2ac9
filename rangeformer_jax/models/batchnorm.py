"""BatchNorm as PyTorch's ``nn.BatchNorm2d`` / ``BatchNorm1d`` computes it, channels-last.

Shapes: x ``[..., C]`` -> ``[..., C]``; statistics over every axis but the last (and over
``axis_name`` when mapped). Variables are flax's ``nn.BatchNorm``'s (``params/scale``,
``params/bias``, ``batch_stats/mean``, ``batch_stats/var``), so checkpoints and weight
conversions read the same names.

One difference from ``flax.linen.BatchNorm``, and the reason this module exists: in
training the running variance is updated with the *unbiased* batch variance,
``var_run <- m var_run + (1 - m) var_b n / (n - 1)`` over the n reduced elements, as
PyTorch does (its normalisation uses the biased ``var_b``, as flax's does). Flax updates it
with ``var_b``: on a deep stage of a small crop (n = 2 x 4 x 32 = 256 elements) the two
differ by 0.4% per step, which a trainer-for-trainer comparison, or a converted model
fine-tuned and evaluated, would see. The normalisation's arithmetic is flax's (fast
variance ``E[x^2] - E[x]^2`` in float32, ``(x - mean) * (rsqrt(var + eps) * scale) +
bias``), so forward outputs are those of ``nn.BatchNorm``.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any


class BatchNorm(nn.Module):
    """``momentum`` is flax's (the running statistics' decay: PyTorch's 0.1 is 0.9 here)."""

    use_running_average: bool
    momentum: float = 0.9
    epsilon: float = 1e-5
    axis_name: str | None = None
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        axes = tuple(range(x.ndim - 1))
        scale = self.param("scale", nn.initializers.ones, (c,), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (c,), self.param_dtype)
        ra_mean = self.variable("batch_stats", "mean", jnp.zeros, (c,), jnp.float32)
        ra_var = self.variable("batch_stats", "var", jnp.ones, (c,), jnp.float32)
        if self.use_running_average:
            mean, var = ra_mean.value, ra_var.value
        else:
            xf = x.astype(jnp.promote_types(x.dtype, jnp.float32))
            mean, mean2 = xf.mean(axes), jnp.square(xf).mean(axes)
            n = math.prod(x.shape[:-1])
            if self.axis_name is not None and not self.is_initializing():
                mean, mean2 = jax.lax.pmean((mean, mean2), self.axis_name)
                n = n * jax.lax.psum(1, self.axis_name)
            var = jnp.maximum(0.0, mean2 - jnp.square(mean))
            if not self.is_initializing():
                m = self.momentum
                ra_mean.value = m * ra_mean.value + (1 - m) * mean
                ra_var.value = m * ra_var.value + (1 - m) * var * (n / jnp.maximum(n - 1, 1))
        mul = jax.lax.rsqrt(var + self.epsilon) * scale
        y = (x - mean) * mul + bias
        return jnp.asarray(y, self.dtype)
