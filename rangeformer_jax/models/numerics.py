"""Numeric kernels of RangeFormer: pure functions, several with hand-written gradients.

The network (:mod:`rangeformer_jax.models.rangeformer`) calls these; they hold no
parameters. Tensors are channels-last (``[B, H, W, C]``, attention ``[B, T, heads, D]``).
Every function here computes the same values as its textbook form (the ``reference_*``
functions, ``jax.nn.gelu``, ``jax.nn.dot_product_attention``, ``jax.image.resize``; the
tests check that); what differs is how XLA is asked to compute them, and why:

* :func:`gelu`: the exact (erf) GELU of SegFormer / MiT, so imported weights compute the
  same function. Its custom gradient writes out ``Phi(x) + x phi(x)``: autodiff of
  ``jax.nn.gelu``'s erfc form does more elementwise work, and only ``x`` needs keeping.
* :func:`depthwise_conv` (Mix-FFN, paper §3.2): k*k shifted multiply-adds instead of a
  grouped ``lax.conv``, which XLA's CPU backend runs poorly, while the shifted adds fuse
  into one loop. Its custom gradient exists because autodiff of the shifted adds keeps all
  k*k shifted copies of the input alive at once; the hand-written one recomputes them
  one at a time. Its kernel gradient is chosen per lowering platform: the C++ FFI kernel
  of :mod:`~rangeformer_jax.models.cpu_kernels` on CPU (a row-chunked scan where it cannot
  be built), one fused reduction per tap elsewhere (a scan would serialise small GPU
  kernels).
* :func:`patchify_conv` (the kernel = stride = R key/value reduction of the attention):
  patchify + one matmul; plain autodiff, no custom gradient needed.
* :func:`overlap_conv` (overlapping patch embedding): XLA's convolution forward and input
  gradient, but a hand-written kernel gradient as k*k ``window^T @ dy`` matmuls, because
  XLA's CPU weight-gradient convolution is much slower than those matmuls.
* :func:`upsample_bilinear` (semantic head, paper Eq. 4): a separable per-phase formula,
  since ``jax.image.resize`` builds dense ``[out, in]`` weight matrices. Its custom
  gradient is the explicit adjoint: autodiff of the edge padding and shifted slices
  produces full-resolution scatter-adds, which dominated the head's backward.
* :func:`attention` (reduced-KV self-attention, paper Eq. 2): per lowering platform,
  ``jax.nn.dot_product_attention`` (fused kernels where the backend has them) off CPU and
  :func:`_cpu_attention` on CPU, which loops over heads with plain 2-D matmuls because
  XLA's CPU batched dots over strided head slices are slow. That one has a custom,
  flash-attention style gradient: it keeps only q, k, v, the output and the per-query
  log-sum-exp (never the ``[heads, T, S]`` probabilities), recomputes each chunk's
  probabilities once, and reads every large operand untransposed (XLA's CPU dot copies
  a transposed operand). ``query_chunk`` bounds the logits' memory on every path.
* :func:`matmul`, :func:`dense_dot_general`, :func:`operand_conv` (the ``bfloat16_matmul``
  compute policy of :mod:`~rangeformer_jax.models.options`): bfloat16 operands, float32
  accumulation and result, for CPUs with bfloat16 dot instructions. Written out because
  autodiff of ``matmul(x.astype(bf16), w.astype(bf16), preferred_element_type=f32)``
  multiplies the float32 cotangent with a bfloat16 operand (which XLA upcasts: a float32
  product) and rounds both gradients to bfloat16; the hand-written backward rounds the
  cotangent once and keeps both products in the fast bf16 x bf16 -> f32 form.

Inside :func:`plain_forms` (for the ONNX export, ``rangeformer_jax.export``) the forward
uses the textbook form of each instead, one ONNX operator each, where a deployment
runtime has its own kernel: the attention unchunked (``jax.nn.dot_product_attention``'s
XLA form: MatMul, Softmax, MatMul; no ``platform_dependent`` choice and no chunk loop) and
the depthwise and patchify convolutions as grouped / strided ``lax.conv`` (Conv). Same
values, within float32 rounding. (The upsampling's phase formula converts as it is:
slices, multiply-adds and a reshape, for any batch size; ONNX's Resize would need a
fixed one.)
"""

from __future__ import annotations

import contextlib
import functools
import math
import threading

import jax
import jax.numpy as jnp
import numpy as np

from rangeformer_jax.models import cpu_kernels

# ------------------------------------------------------------ plain forms (export)
_plain_lock = threading.Lock()
_plain_depth = 0


@contextlib.contextmanager
def plain_forms():
    """Within this block the functions here trace their textbook forms (module docstring):
    what a converter to another runtime (ONNX) can express, one operator each. A trace
    made inside must not be reused outside: jit the function inside the block."""
    global _plain_depth
    with _plain_lock:
        _plain_depth += 1
    try:
        yield
    finally:
        with _plain_lock:
            _plain_depth -= 1


def plain_forms_active() -> bool:
    """Whether :func:`plain_forms` is in force."""
    return _plain_depth > 0


# ------------------------------------------------------------ GELU
# Exact (erf) GELU, as in SegFormer/MiT, so that imported weights compute the same function.
@jax.custom_vjp
def gelu(x: jax.Array) -> jax.Array:
    """x * Phi(x), Phi the standard normal CDF. The derivative Phi(x) + x * phi(x) is written
    out (`_gelu_bwd`): autodiff of ``jax.nn.gelu``'s erfc form does more elementwise work;
    only x is kept for it."""
    return jax.nn.gelu(x, approximate=False)


def _gelu_fwd(x):
    return gelu(x), x


def _gelu_bwd(x, g):
    cdf = 0.5 * (1.0 + jax.lax.erf(x * (1.0 / math.sqrt(2.0))))
    pdf = jnp.exp(-0.5 * x * x) * (1.0 / math.sqrt(2.0 * math.pi))
    return (g * (cdf + x * pdf),)


gelu.defvjp(_gelu_fwd, _gelu_bwd)


# ------------------------------------------------------------ bfloat16 matmul operands
@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _operand_matmul(x: jax.Array, w: jax.Array, operand_dtype) -> jax.Array:
    return _operand_matmul_fwd(x, w, operand_dtype)[0]


def _operand_matmul_fwd(x, w, operand_dtype):
    xo, wo = x.astype(operand_dtype), w.astype(operand_dtype)
    return _dot32(xo, wo), (xo, wo)


def _operand_matmul_bwd(operand_dtype, res, g):
    xo, wo = res
    go = g.astype(operand_dtype)
    f32 = jnp.float32
    dx = jax.lax.dot_general(go, wo, (((g.ndim - 1,), (1,)), ((), ())), preferred_element_type=f32)
    k, n = wo.shape
    dw = jax.lax.dot_general(
        xo.reshape(-1, k), go.reshape(-1, n), (((0,), (0,)), ((), ())), preferred_element_type=f32
    )
    return dx, dw


_operand_matmul.defvjp(_operand_matmul_fwd, _operand_matmul_bwd)


def matmul(x: jax.Array, w: jax.Array, operand_dtype=None) -> jax.Array:
    """``x [..., K] @ w [K, N]``; with ``operand_dtype`` (bfloat16) both operands, and in the
    backward the cotangent, are rounded to it and every product is accumulated and returned
    in float32 (the float32 gradients of the rounded forward, up to the cotangent's
    rounding). ``operand_dtype=None`` is the plain ``x @ w``."""
    if operand_dtype is None:
        return x @ w
    if w.ndim != 2:
        raise ValueError(f"matmul: w must be [K, N], got shape {w.shape}")
    f32 = jnp.float32
    return _operand_matmul(x.astype(f32), w.astype(f32), operand_dtype)


@functools.cache
def dense_dot_general(operand_dtype):
    """``nn.Dense(dot_general=...)`` for :func:`matmul` with ``operand_dtype`` (None: flax's
    own ``lax.dot_general``)."""
    if operand_dtype is None:
        return None

    def dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None):
        (lc, rc), (lb, rb) = dimension_numbers
        if tuple(lc) != (lhs.ndim - 1,) or tuple(rc) != (0,) or lb or rb or rhs.ndim != 2:
            raise ValueError(f"dense_dot_general: not a Dense contraction {dimension_numbers}")
        return matmul(lhs, rhs, operand_dtype)

    return dot_general


def _frozen(v):
    # Lists (flax's padding) -> tuples, so the options can be a custom_vjp static argument;
    # named tuples (ConvDimensionNumbers) stay as they are.
    return tuple(_frozen(e) for e in v) if type(v) in (list, tuple) else v


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _operand_conv(x: jax.Array, k: jax.Array, operand_dtype, options: tuple) -> jax.Array:
    return _operand_conv_fwd(x, k, operand_dtype, options)[0]


def _operand_conv_fwd(x, k, operand_dtype, options):
    xo, ko = x.astype(operand_dtype), k.astype(operand_dtype)
    y = jax.lax.conv_general_dilated(xo, ko, **dict(options), preferred_element_type=jnp.float32)
    return y, (xo, ko)


def _operand_conv_bwd(operand_dtype, options, res, g):
    # Both gradients are convolutions of bf16 operands (XLA accumulates them in float32),
    # rounded to bf16 once; asking for float32 results here would make JAX's transpose
    # rules multiply a float32 operand, which XLA upcasts to a float32 convolution.
    xo, ko = res
    _, vjp = jax.vjp(lambda a, b: jax.lax.conv_general_dilated(a, b, **dict(options)), xo, ko)
    dx, dk = vjp(g.astype(operand_dtype))
    return dx.astype(jnp.float32), dk.astype(jnp.float32)


_operand_conv.defvjp(_operand_conv_fwd, _operand_conv_bwd)


@functools.cache
def operand_conv(operand_dtype):
    """``nn.Conv(conv_general_dilated=...)``: ``lax.conv_general_dilated`` with bf16
    operands and a float32 result (None: flax's own)."""
    if operand_dtype is None:
        return None

    def conv_general_dilated(lhs, rhs, window_strides, padding, *args, **kwargs):
        # flax passes lax.conv_general_dilated's arguments, positionally or by name.
        names = ("lhs_dilation", "rhs_dilation", "dimension_numbers", "feature_group_count")
        options = {**dict(zip(names, args, strict=False)), **kwargs}
        options["window_strides"] = window_strides
        options["padding"] = padding
        options.pop("preferred_element_type", None)
        frozen = tuple((key, _frozen(v)) for key, v in sorted(options.items()))
        f32 = jnp.float32
        return _operand_conv(lhs.astype(f32), rhs.astype(f32), operand_dtype, frozen)

    return conv_general_dilated


# ------------------------------------------------------------ depthwise conv
def depthwise_conv(x: jax.Array, kernel: jax.Array, bias: jax.Array | None = None) -> jax.Array:
    """Stride-1 depthwise conv with zero 'same' padding as k*k shifted multiply-adds.

    x: ``[B, H, W, C]``; kernel: ``[k, k, 1, C]`` (``nn.Conv`` layout with
    ``feature_group_count=C``), k odd; bias: ``[C]``. Returns ``[B, H, W, C]``.
    Grouped convolutions are slow on CPU; shifted adds fuse into one loop. The backward
    pass is written by hand (`_dwconv`) so that the k*k shifted copies of the input are
    never materialised at once (autodiff of the shifted adds keeps all of them alive).
    """
    k = kernel.shape[0]
    if kernel.shape[0] != kernel.shape[1] or k % 2 != 1 or kernel.shape[2] != 1:
        raise ValueError(
            f"depthwise_conv: kernel must be [k, k, 1, C] with odd k, got {kernel.shape}"
        )
    if kernel.shape[3] != x.shape[-1]:
        raise ValueError(
            f"depthwise_conv: kernel has {kernel.shape[3]} channels, x has {x.shape[-1]}"
        )
    if plain_forms_active():
        return reference_depthwise_conv(x, kernel, bias)
    out = _dwconv(x, kernel.astype(x.dtype)[:, :, 0, :])
    if bias is not None:
        out = out + bias.astype(x.dtype)
    return out


def _shifted_sum(xp: jax.Array, kernel: jax.Array, h: int, w: int, flip: bool) -> jax.Array:
    """sum_ij xp[:, i:i+h, j:j+w] * kernel[i, j] (kernel [k, k, C]; flipped: k-1-i, k-1-j)."""
    k = kernel.shape[0]
    out = None
    for i in range(k):
        for j in range(k):
            kij = kernel[k - 1 - i, k - 1 - j] if flip else kernel[i, j]
            term = xp[:, i : i + h, j : j + w, :] * kij
            out = term if out is None else out + term
    return out


@jax.custom_vjp
def _dwconv(x: jax.Array, kernel: jax.Array) -> jax.Array:
    p = kernel.shape[0] // 2
    xp = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
    return _shifted_sum(xp, kernel, x.shape[1], x.shape[2], flip=False)


def _dwconv_fwd(x, kernel):
    return _dwconv(x, kernel), (x, kernel)


def _dwconv_bwd(res, dy):
    x, kernel = res
    k = kernel.shape[0]
    p = k // 2
    h, w = x.shape[1], x.shape[2]
    pad = ((0, 0), (p, p), (p, p), (0, 0))
    # dx is the correlation of dy with the flipped kernel.
    dx = _shifted_sum(jnp.pad(dy, pad), kernel, h, w, flip=True).astype(x.dtype)
    # Chosen when lowering, per target platform (a CUDA compile from a CPU host, deviceless or
    # exported, gets the GPU form).
    dk = jax.lax.platform_dependent(
        x,
        dy,
        cpu=lambda a, b: _dwconv_dkernel_cpu(a, b, k, pad),
        default=lambda a, b: _dwconv_dkernel_sums(jnp.pad(a, pad), b),
    )
    return dx, dk.astype(kernel.dtype)


def _dwconv_dkernel_cpu(x: jax.Array, dy: jax.Array, k: int, pad) -> jax.Array:
    """The kernel gradient on CPU: the C++ kernel (:mod:`cpu_kernels`, one pass over x and
    dy on the intra-op threads) where it could be built, else the row scan of
    ``jnp.pad(x, pad)``."""
    if k in cpu_kernels.DKERNEL_SIZES and cpu_kernels.available():
        return cpu_kernels.dwconv_dkernel(x, dy, k)
    return _dwconv_dkernel_rows(jnp.pad(x, pad), dy, k)


def _dwconv_dkernel_sums(xp: jax.Array, dy: jax.Array) -> jax.Array:
    """The kernel gradient [k, k, C] (float32): dkernel[i, j] = sum over (b, h, w) of
    xp[:, i:i+h, j:j+w] * dy, one fused reduction each (the form for GPUs)."""
    h, w = dy.shape[1], dy.shape[2]
    k = xp.shape[1] - h + 1
    rows = [
        jnp.stack(
            [
                jnp.sum(xp[:, i : i + h, j : j + w, :] * dy, (0, 1, 2), dtype=jnp.float32)
                for j in range(k)
            ]
        )
        for i in range(k)
    ]
    return jnp.stack(rows)


# Elements of dy per row chunk in `_dwconv_dkernel_rows` (a cache-sized block of float32).
CPU_DKERNEL_CHUNK = 2**18


def _dwconv_dkernel_rows(xp: jax.Array, dy: jax.Array, k: int) -> jax.Array:
    """The kernel gradient [k, k, C] (float32) accumulated over chunks of rows under a scan
    (the CPU form where the C++ kernel cannot be built; on a GPU the scan would serialise
    small kernels).

    XLA's CPU backend copies each shifted window out before its column reduction, so k*k
    whole-array reductions stream the input from memory k*k times; cache-sized row chunks
    keep it resident.
    """
    b, h, w, c = dy.shape
    rows = _chunk_size(h, max(1, CPU_DKERNEL_CHUNK // (w * c)))
    per_image = h // rows

    def body(acc, index):
        i0 = (index // per_image, (index % per_image) * rows, 0, 0)
        xs = jax.lax.dynamic_slice(xp, i0, (1, rows + k - 1, w + k - 1, c))
        ds = jax.lax.dynamic_slice(dy, i0, (1, rows, w, c))
        terms = [
            jnp.sum(xs[:, i : i + rows, j : j + w] * ds, (0, 1, 2), dtype=jnp.float32)
            for i in range(k)
            for j in range(k)
        ]
        return acc + jnp.stack(terms), None

    init = jnp.zeros((k * k, c), jnp.float32)
    acc, _ = jax.lax.scan(body, init, jnp.arange(b * per_image))
    return acc.reshape(k, k, c)


_dwconv.defvjp(_dwconv_fwd, _dwconv_bwd)


def reference_depthwise_conv(x: jax.Array, kernel: jax.Array, bias: jax.Array | None = None):
    """``lax.conv_general_dilated`` version of :func:`depthwise_conv` (test reference)."""
    p = kernel.shape[0] // 2
    out = jax.lax.conv_general_dilated(
        x,
        kernel.astype(x.dtype),
        window_strides=(1, 1),
        padding=((p, p), (p, p)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=x.shape[-1],
    )
    return out if bias is None else out + bias.astype(x.dtype)


# ------------------------------------------------------------ patchify conv
def patchify(x: jax.Array, r: int) -> jax.Array:
    """``[B, H, W, C]`` -> ``[B, H//r, W//r, r*r*C]``, features ordered (row, col, channel).

    Rows/columns beyond the last full patch are dropped, as a kernel = stride = r conv does.
    """
    b, h, w, c = x.shape
    ho, wo = h // r, w // r
    x = x[:, : ho * r, : wo * r, :]
    x = x.reshape(b, ho, r, wo, r, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, ho, wo, r * r * c)


def patchify_conv(
    x: jax.Array, kernel: jax.Array, bias: jax.Array | None = None, operand_dtype=None
) -> jax.Array:
    """Conv with kernel = stride = r and no padding, as patchify + matmul.

    x: ``[B, H, W, Cin]``; kernel: ``[r, r, Cin, Cout]`` (``nn.Conv`` layout); bias ``[Cout]``.
    Returns ``[B, H//r, W//r, Cout]``. ``operand_dtype``: that of the matmul's operands
    (:func:`matmul`).
    """
    r = kernel.shape[0]
    if kernel.shape[1] != r or kernel.shape[2] != x.shape[-1]:
        raise ValueError(
            f"patchify_conv: kernel must be [r, r, {x.shape[-1]}, Cout], got {kernel.shape}"
        )
    if plain_forms_active() and operand_dtype is None:
        return reference_patchify_conv(x, kernel, bias)
    w = kernel.reshape(r * r * kernel.shape[2], kernel.shape[3]).astype(x.dtype)
    out = matmul(patchify(x, r), w, operand_dtype)
    return out if bias is None else out + bias.astype(x.dtype)


def reference_patchify_conv(x: jax.Array, kernel: jax.Array, bias: jax.Array | None = None):
    """``lax.conv_general_dilated`` version of :func:`patchify_conv` (test reference)."""
    r = kernel.shape[0]
    out = jax.lax.conv_general_dilated(
        x,
        kernel.astype(x.dtype),
        window_strides=(r, r),
        padding="VALID",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )
    return out if bias is None else out + bias.astype(x.dtype)


# ------------------------------------------------------------ overlap conv
def _conv_same(x: jax.Array, kernel: jax.Array, stride: int, out_dtype=None) -> jax.Array:
    p = kernel.shape[0] // 2
    return jax.lax.conv_general_dilated(
        x,
        kernel,
        window_strides=(stride, stride),
        padding=((p, p), (p, p)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        preferred_element_type=out_dtype,
    )


def overlap_conv(x: jax.Array, kernel: jax.Array, stride: int, operand_dtype=None) -> jax.Array:
    """k x k conv, zero padding k//2, stride s: ``[B, H, W, Cin]`` -> ``[B, Ho, Wo, Cout]``.

    kernel ``[k, k, Cin, Cout]`` (``nn.Conv`` layout), k odd. The forward and the input
    gradient are XLA's convolutions; the kernel gradient is written as k*k matmuls
    ``window_ij^T @ dy`` (`_overlap_conv_bwd`), because XLA's CPU weight-gradient
    convolution is much slower than those matmuls. With ``operand_dtype`` (bfloat16, the
    ``bfloat16_matmul`` policy) x, kernel and the cotangent are rounded to it and the
    forward and the kernel gradient accumulate and return float32 (the input gradient is
    rounded once, as in :func:`operand_conv`).
    """
    if operand_dtype is None:
        return _overlap_conv(x, kernel, stride, None)
    f32 = jnp.float32
    return _overlap_conv(x.astype(f32), kernel.astype(f32), stride, operand_dtype)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _overlap_conv(x, kernel, stride, operand_dtype):
    return _overlap_conv_fwd(x, kernel, stride, operand_dtype)[0]


def _overlap_conv_fwd(x, kernel, stride, operand_dtype):
    if operand_dtype is None:
        return _conv_same(x, kernel, stride), (x, kernel)
    xo, ko = x.astype(operand_dtype), kernel.astype(operand_dtype)
    return _conv_same(xo, ko, stride, jnp.float32), (xo, ko)


def _overlap_conv_bwd(stride, operand_dtype, res, dy):
    x, kernel = res
    out_dtype = kernel.dtype if operand_dtype is None else jnp.float32
    if operand_dtype is not None:
        dy = dy.astype(operand_dtype)
    k, cin, cout = kernel.shape[0], kernel.shape[2], kernel.shape[3]
    _, vjp_x = jax.vjp(lambda x_: _conv_same(x_, kernel, stride), x)
    (dx,) = vjp_x(dy)
    p = k // 2
    xp = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
    ho, wo = dy.shape[1], dy.shape[2]
    d2 = dy.reshape(-1, cout)
    window = lambda i, j: jax.lax.slice(
        xp,
        (0, i, j, 0),
        (xp.shape[0], i + stride * (ho - 1) + 1, j + stride * (wo - 1) + 1, cin),
        (1, stride, stride, 1),
    ).reshape(-1, cin)
    dk = jnp.stack(
        [
            jnp.stack(
                [
                    jnp.matmul(window(i, j).T, d2, preferred_element_type=jnp.float32)
                    for j in range(k)
                ]
            )
            for i in range(k)
        ]
    )
    return dx.astype(x.dtype if operand_dtype is None else out_dtype), dk.astype(out_dtype)


_overlap_conv.defvjp(_overlap_conv_fwd, _overlap_conv_bwd)


# ------------------------------------------------------------ bilinear upsampling
def _phase_offsets(factor: int) -> list[float]:
    # Offset of output phase p from its source pixel, in (-0.5, 0.5) (half-pixel centres).
    return [(p + 0.5) / factor - 0.5 for p in range(factor)]


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _upsample_axis(x: jax.Array, factor: int, axis: int) -> jax.Array:
    """Bilinear (half-pixel centres, edge clamp) upsampling of one axis by an integer factor.

    Output sample p of source pixel i mixes x[i] with x[i-1] (d < 0) or x[i+1] (d >= 0),
    indices clamped at the edges. The backward pass is the explicit adjoint
    (`_upsample_axis_bwd`): autodiff of the edge padding and the shifted slices costs
    several full-resolution scatter-adds, the largest part of the decoder's backward.
    """
    if factor == 1:
        return x
    n = x.shape[axis]
    # xp[i + 1] = x[clamp(i)]. Written out rather than jnp.pad(mode="edge"), which also
    # concatenates empty pads on every other axis: XLA drops those, but ONNX converters
    # emit Concats whose declared shapes onnxruntime rejects.
    edge = lambda i: jax.lax.slice_in_dim(x, i, i + 1, axis=axis)
    xp = jnp.concatenate([edge(0), x, edge(n - 1)], axis=axis)

    def sl(start):
        return jax.lax.slice_in_dim(xp, start, start + n, axis=axis)

    prev, cur, nxt = sl(0), sl(1), sl(2)
    phases = []
    for d in _phase_offsets(factor):
        if d >= 0:
            phases.append(cur * (1.0 - d) + nxt * d)
        else:
            phases.append(prev * (-d) + cur * (1.0 + d))
    out = jnp.stack(phases, axis=axis + 1)
    shape = list(x.shape)
    shape[axis] = n * factor
    return out.reshape(shape)


def _upsample_axis_fwd(x, factor, axis):
    return _upsample_axis(x, factor, axis), None


def _upsample_axis_bwd(factor, axis, _, g):
    if factor == 1:
        return (g,)
    n = g.shape[axis] // factor
    gr = g.reshape(g.shape[:axis] + (n, factor) + g.shape[axis + 1 :])
    phase = lambda p: jax.lax.index_in_dim(gr, p, axis + 1, keepdims=False)
    # Per source pixel i: the weight its output phases put on x[i] (to_cur), on x[i-1]
    # (to_prev) and on x[i+1] (to_next).
    to_cur = to_prev = to_next = None
    add = lambda acc, t: t if acc is None else acc + t
    for p, d in enumerate(_phase_offsets(factor)):
        gp = phase(p)
        if d >= 0:
            to_cur = add(to_cur, gp * (1.0 - d))
            if d > 0:
                to_next = add(to_next, gp * d)
        else:
            to_prev = add(to_prev, gp * (-d))
            to_cur = add(to_cur, gp * (1.0 + d))
    dx = to_cur
    sl = lambda a, start, stop: jax.lax.slice_in_dim(a, start, stop, axis=axis)
    zero = jnp.zeros_like(sl(dx, 0, 1))
    if n == 1:  # every neighbour clamps onto the single pixel
        for t in (to_prev, to_next):
            if t is not None:
                dx = dx + t
        return (dx,)
    if to_prev is not None:  # x[i-1] for i >= 1; pixel 0's left neighbour clamps to 0
        head = sl(to_prev, 0, 1) + sl(to_prev, 1, 2)
        dx = dx + jnp.concatenate([head, sl(to_prev, 2, n), zero], axis=axis)
    if to_next is not None:  # x[i+1] for i <= n-2; the last pixel's right one clamps to n-1
        tail = sl(to_next, n - 2, n - 1) + sl(to_next, n - 1, n)
        dx = dx + jnp.concatenate([zero, sl(to_next, 0, n - 2), tail], axis=axis)
    return (dx,)


_upsample_axis.defvjp(_upsample_axis_fwd, _upsample_axis_bwd)


def upsample_bilinear(x: jax.Array, size: tuple[int, int]) -> jax.Array:
    """Resize ``[B, h, w, C]`` to ``[B, H, W, C]``, as torch bilinear with align_corners=False.

    Integer factors use an O(N) separable phase formula (``jax.image.resize`` builds dense
    ``[out, in]`` weight matrices, which at full LiDAR width cost more than the head's
    matmuls);
    other sizes fall back to ``jax.image.resize``.
    """
    h, w = x.shape[1], x.shape[2]
    H, W = size
    if H % h == 0 and W % w == 0:
        return _upsample_axis(_upsample_axis(x, H // h, 1), W // w, 2)
    return jax.image.resize(x, (x.shape[0], H, W, x.shape[3]), method="bilinear")


# ------------------------------------------------------------ attention
def _chunk_size(n: int, target: int) -> int:
    """Largest divisor of n that is <= target."""
    best = 1
    for d in range(1, int(np.sqrt(n)) + 1):
        if n % d == 0:
            for c in (d, n // d):
                if c <= target:
                    best = max(best, c)
    return best


# Elements of one head's [query chunk, S] logits block on the CPU attention path: small
# enough for the block to stay cache-resident between its matmul, softmax and second
# matmul (benchmarks/model.py measures the choice).
CPU_LOGITS_BLOCK = 2**21


def cpu_query_chunk(t: int, s: int, query_chunk: int | None = None) -> int:
    """Queries per chunk of the CPU path: the largest divisor of ``t`` with at most
    :data:`CPU_LOGITS_BLOCK` logits per head (and at most ``query_chunk`` queries)."""
    target = max(1, CPU_LOGITS_BLOCK // s)
    if query_chunk:
        target = min(target, query_chunk)
    return _chunk_size(t, target)


def _chunk_views(q: jax.Array, cs: int):
    """Index helpers over the ``B * T/cs`` query chunks of ``q [B, T, N, D]``, batch-major."""
    per_image = q.shape[1] // cs

    def take(a, index, per_query=True):
        a = jax.lax.dynamic_index_in_dim(a, index // per_image, 0, keepdims=False)
        if not per_query:
            return a
        return jax.lax.dynamic_slice_in_dim(a, (index % per_image) * cs, cs, 0)

    return per_image, take


def _dot32(a: jax.Array, b: jax.Array) -> jax.Array:
    """a @ b accumulated and returned in float32 (bf16 logits rounded before the softmax
    would double its error, as jax.nn.dot_product_attention avoids too)."""
    return jnp.matmul(a, b, preferred_element_type=jnp.float32)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _cpu_attention(q: jax.Array, k: jax.Array, v: jax.Array, cs: int) -> jax.Array:
    """Softmax attention over query chunks of ``cs``, head by head with plain 2-D matmuls.

    q ``[B, T, N, D]``, k/v ``[B, S, N, D]`` -> ``[B, T, N, D]``. On CPU this is much faster
    than ``jax.nn.dot_product_attention``'s XLA lowering, whose batched [B, N] dot_generals
    run on strided head slices. The backward (`_cpu_attention_bwd`) is the flash-attention
    one: it keeps only q, k, v, the output and the per-query log-sum-exp, recomputes each
    chunk's probabilities once and uses five matmuls per chunk and head (autodiff of a
    checkpointed chunk needs six and more elementwise passes), with every large operand
    untransposed.
    """
    return _cpu_attention_fwd(q, k, v, cs)[0]


def _cpu_attention_fwd(q, k, v, cs):
    b, t, nh, d = q.shape
    scale = jnp.asarray(d**-0.5, q.dtype)
    per_image, take = _chunk_views(q, cs)

    def chunk(index):
        qc, kb, vb = take(q, index), take(k, index, False), take(v, index, False)
        outs, lses = [], []
        for n in range(nh):
            logits = _dot32(qc[:, n], (kb[:, n] * scale).T)
            m = jnp.max(logits, axis=-1, keepdims=True)
            p = jnp.exp(logits - m)
            denom = jnp.sum(p, axis=-1, keepdims=True)
            outs.append((_dot32(p.astype(v.dtype), vb[:, n]) / denom).astype(v.dtype))
            lses.append((m + jnp.log(denom))[:, 0])
        return jnp.stack(outs, axis=1), jnp.stack(lses, axis=1)

    out, lse = jax.lax.map(chunk, jnp.arange(b * per_image))
    out, lse = out.reshape(q.shape), lse.reshape(b, t, nh)
    return out, (q, k, v, out, lse)


def _cpu_attention_bwd(cs, res, dout):
    q, k, v, out, lse = res
    b, t, nh, d = q.shape
    scale = jnp.asarray(d**-0.5, q.dtype)
    per_image, take = _chunk_views(q, cs)

    # rowsum(dout * out) [B, T, N] as a contraction: written as multiply + sum, XLA's CPU
    # (YNNPACK) reduce fusion is far slower, also when fused into the chunk loop's
    # products.
    delta = jnp.einsum("btnd,btnd->btn", dout, out, preferred_element_type=jnp.float32)

    def body(carry, index):
        dk, dv = carry
        qc, doc, lc, dcs = (take(a, index) for a in (q, dout, lse, delta))
        kb, vb = take(k, index, False) * scale, take(v, index, False)
        dqs, dks, dvs = [], [], []
        for n in range(nh):
            dc = dcs[:, n]
            # Keys-major [S, cs] blocks: XLA's CPU dot copies a transposed [cs, S] operand,
            # so every product below reads the large block as stored.
            p = jnp.exp(_dot32(kb[:, n], qc[:, n].T) - lc[None, :, n])
            dvs.append(_dot32(p.astype(v.dtype), doc[:, n]))  # summed over chunks in f32
            dp = _dot32(vb[:, n], doc[:, n].T)
            ds = (p * (dp - dc[None, :])).astype(q.dtype)
            dqs.append(_dot32(kb[:, n].T, ds).T)
            dks.append(_dot32(ds, qc[:, n]) * scale)
        bi = index // per_image
        add = lambda acc, x: jax.lax.dynamic_update_index_in_dim(
            acc, jax.lax.dynamic_index_in_dim(acc, bi, 0, keepdims=False) + x, bi, 0
        )
        dk = add(dk, jnp.stack(dks, axis=1).astype(dk.dtype))
        dv = add(dv, jnp.stack(dvs, axis=1).astype(dv.dtype))
        return (dk, dv), jnp.stack(dqs, axis=1).astype(q.dtype)

    zeros = lambda a: jnp.zeros(a.shape, jnp.float32)
    (dk, dv), dq = jax.lax.scan(body, (zeros(k), zeros(v)), jnp.arange(b * per_image))
    return dq.reshape(q.shape).astype(q.dtype), dk.astype(k.dtype), dv.astype(v.dtype)


_cpu_attention.defvjp(_cpu_attention_fwd, _cpu_attention_bwd)


def attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    implementation: str | None = None,
    query_chunk: int | None = None,
) -> jax.Array:
    """softmax(q k^T / sqrt(D)) v for q ``[B, T, N, D]``, k/v ``[B, S, N, D]`` -> ``[B, T, N, D]``.

    ``implementation``: None picks, per lowering platform, ``"heads"`` on CPU and
    ``jax.nn.dot_product_attention``'s default (XLA) elsewhere; "xla" / "cudnn" are
    passed to ``dot_product_attention``; "heads" is :func:`_cpu_attention`, always chunked
    (:func:`cpu_query_chunk`). ``query_chunk``: process at most that many queries at a time
    (under ``lax.map`` + ``jax.checkpoint`` off the "heads" path), so the [N, T, S] logits
    never exist whole (at stage 1 of a full-width scan they would dwarf the activations)
    and the backward recomputes them chunk by chunk.
    """
    if plain_forms_active():
        return _library_attention(q, k, v, "xla", None)
    if implementation is None:
        # Chosen per lowering platform, not by the host that traces: an export for
        # ("cpu", "cuda") or a CUDA compile from a CPU host gets the fused/XLA form on CUDA.
        return jax.lax.platform_dependent(
            q,
            k,
            v,
            cpu=lambda *a: attention(*a, "heads", query_chunk),
            default=lambda *a: _library_attention(*a, None, query_chunk),
        )
    if implementation == "heads":
        return _cpu_attention(q, k, v, cpu_query_chunk(q.shape[1], k.shape[1], query_chunk))
    if implementation not in ("xla", "cudnn"):
        raise ValueError(
            f"attention implementation: expected None, 'heads', 'xla' or 'cudnn', "
            f"got {implementation!r}"
        )
    return _library_attention(q, k, v, implementation, query_chunk)


def _library_attention(q, k, v, implementation: str | None, query_chunk: int | None):
    """``jax.nn.dot_product_attention`` (its ``implementation``), over query chunks of at
    most ``query_chunk`` under ``lax.map`` + ``jax.checkpoint``."""
    b, t = q.shape[0], q.shape[1]
    attend = lambda q_: jax.nn.dot_product_attention(q_, k, v, implementation=implementation)
    if query_chunk is None or t <= query_chunk:
        return attend(q)
    cs = _chunk_size(t, query_chunk)
    qc = q.reshape(b, t // cs, cs, *q.shape[2:]).swapaxes(0, 1)
    out = jax.lax.map(jax.checkpoint(attend), qc)
    return out.swapaxes(0, 1).reshape(q.shape)
