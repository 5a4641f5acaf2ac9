"""The construction checks every network's `get_model` shares: variant, class count,
compute-dtype policy and attribute overrides, each rejected with a message naming it.

Compute-dtype policies (``model.dtype``), as (compute dtype, matmul operand dtype):

* ``float32``, ``bfloat16``, ``float16``: everything computed in that dtype (params stay
  float32). ``bfloat16`` with remat is the accelerators' setting (BENCHMARKS.md, aot).
* ``bfloat16_matmul``: every matmul and convolution takes bfloat16 operands and
  accumulates and returns float32 (:func:`~rangeformer_jax.models.numerics.matmul`);
  normalisation, softmax, GELU, residuals, the depthwise conv's shifted adds, the
  upsampling and the losses stay float32. For CPUs with bfloat16 dot instructions, where
  XLA runs bf16 x bf16 -> f32 products faster than float32 ones; XLA's CPU backend
  upcasts full bfloat16 arithmetic, so ``bfloat16`` is slower there.
* ``cpu_auto``: ``bfloat16_matmul`` on a CPU that has bfloat16 dot instructions
  (:func:`cpu_has_bf16_dot`), ``float32`` elsewhere; the CPU configs' default.

XLA CPU library fusions (:data:`CPU_FUSIONS`, ``inference.cpu_fusion``): which of XLA's
CPU library back ends (XNNPACK, YNNPACK, oneDNN) may take over fused dots, elementwise
and reduce ops of a forward compiled for the CPU. They are per-compilation options of
that one jitted function (:func:`compiler_options`), the same fields as the
``--xla_cpu_experimental_*`` entries of ``XLA_FLAGS``: they apply in a process whose jax
has already started (a notebook), leave every other program (the train step) as it is,
and a user's own ``XLA_FLAGS`` still set what they do not name.
:data:`CPU_FUSION_DEFAULT` is the setting the ``cpu_inference`` benchmark chose
(BENCHMARKS.md).
"""

from __future__ import annotations

import functools
import pathlib
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp

POLICIES = {
    "float32": (jnp.float32, None),
    "bfloat16": (jnp.bfloat16, None),
    "float16": (jnp.float16, None),
    "bfloat16_matmul": (jnp.float32, jnp.bfloat16),
}
AUTO = "cpu_auto"

# /proc/cpuinfo flags of bfloat16 dot instructions: AVX512-BF16 and AMX-BF16 on x86-64
# (AMD Zen 4 and later, Intel Cooper Lake / Sapphire Rapids and later), BF16 (FEAT_BF16)
# on Arm. Without them XLA emulates bf16 products and bfloat16_matmul is slower.
BF16_DOT_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})


@functools.lru_cache(maxsize=1)
def cpu_has_bf16_dot(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this host's CPU has bfloat16 dot instructions (:data:`BF16_DOT_FLAGS` in the
    ``flags`` / ``Features`` lines of ``cpuinfo``); False where it cannot be read."""
    try:
        text = pathlib.Path(cpuinfo).read_text()
    except OSError:
        return False
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features") and BF16_DOT_FLAGS & set(value.split()):
            return True
    return False


def resolve_policy(name: str) -> str:
    """The policy ``name`` stands for on this host (``cpu_auto`` resolved); ValueError for
    an unknown name."""
    if name == AUTO:
        return "bfloat16_matmul" if cpu_has_bf16_dot() else "float32"
    if name not in POLICIES:
        raise ValueError(f"unknown dtype {name!r}; choose from {sorted(POLICIES) + [AUTO]}")
    return name


def policy_dtypes(dtype) -> tuple[Any, Any]:
    """(compute dtype, matmul operand dtype or None) of a policy name or a jnp dtype."""
    if isinstance(dtype, str):
        return POLICIES[resolve_policy(dtype)]
    return jnp.dtype(dtype).type, None


def check_build_args(
    who: str, cls, variants: Mapping[str, Any], variant: str, num_classes, dtype, overrides
):
    """(compute dtype, matmul operand dtype) of `dtype` (a policy name or a jnp dtype),
    after checking that `variant` is in `variants`, `num_classes` a positive int and every
    key of `overrides` an attribute of the flax module `cls`; `who` starts each message."""
    if variant not in variants:
        raise ValueError(f"{who}: unknown variant {variant!r}; choose from {sorted(variants)}")
    if not isinstance(num_classes, int) or num_classes < 1:
        raise ValueError(f"{who}: num_classes must be a positive int, got {num_classes!r}")
    try:
        dtypes = policy_dtypes(dtype)
    except ValueError as e:
        raise ValueError(f"{who}: {e}") from None
    fields = set(cls.__dataclass_fields__) - {"parent", "name"}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(f"{who}: unknown {cls.__name__} attribute(s) {bad}")
    return dtypes


# ----------------------------------------------------------------------------- XLA CPU fusions
_DOT_ELTWISE_REDUCE = ",".join(f"LIBRARY_FUSION_TYPE_{t}" for t in ("DOT", "ELTWISE", "REDUCE"))
# name -> per-compilation XLA debug options. XLA_FLAGS spells the fusion types "dot,eltwise,
# reduce"; as compile options they are the proto's enum names.
CPU_FUSIONS: dict[str, dict[str, str | bool]] = {
    "xla": {},  # XLA's own choice (what a plain jax.jit gets)
    "xnnpack": {
        "xla_cpu_experimental_xnn_fusion_type": _DOT_ELTWISE_REDUCE,
        "xla_cpu_experimental_xnn_graph_fusion_mode": "XNN_GRAPH_FUSION_MODE_GREEDY",
    },
    "ynnpack": {"xla_cpu_experimental_ynn_fusion_type": _DOT_ELTWISE_REDUCE},
    # jaxlib 0.10.2 dies with SIGILL compiling this (dnnl::graph::partition::compile_) on
    # CPUs without AVX-512, such as the AMD EPYC of BENCHMARKS.md; each alone changes nothing.
    "onednn": {
        "xla_cpu_use_onednn": True,
        "xla_cpu_experimental_onednn_fusion_type": _DOT_ELTWISE_REDUCE,
    },
}
# The CPU default of `inference.cpu_fusion` (None there means this).
CPU_FUSION_DEFAULT = "xla"


def check_cpu_fusion(name: str | None) -> str:
    """The :data:`CPU_FUSIONS` entry `name` stands for (None: the default); ValueError for
    an unknown one."""
    name = CPU_FUSION_DEFAULT if name is None else name
    if name not in CPU_FUSIONS:
        raise ValueError(f"cpu_fusion={name!r}: choose from {sorted(CPU_FUSIONS)}")
    return name


def compiler_options(cpu_fusion: str | None, backend: str) -> dict[str, str | bool]:
    """``jax.jit(compiler_options=...)`` of a forward compiled for `backend` ("cpu",
    "gpu", ...): the CPU fusion setting's options on the CPU, nothing elsewhere."""
    name = check_cpu_fusion(cpu_fusion)
    return dict(CPU_FUSIONS[name]) if backend == "cpu" else {}
