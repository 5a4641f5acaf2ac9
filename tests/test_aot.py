"""benchmarks/aot.py: deviceless TPU compiles, the CPU-only-call check, the roofline bound."""

from __future__ import annotations

import importlib.util
import sys

import jax
import jax.numpy as jnp
import pytest

from benchmarks import aot
from rangeformer_jax.models import cpu_kernels, numerics

NO_LIBTPU = importlib.util.find_spec("libtpu") is None


@pytest.mark.slow  # one TPU compile: about a minute of one CPU core
@pytest.mark.skipif(
    NO_LIBTPU,
    reason='libtpu is not installed (pip install -e ".[aot]")',
)
def test_the_test_variant_train_step_compiles_for_a_tpu():
    # In its own process: libtpu describes a v5e chip there (JAX_PLATFORMS=cpu keeps jax's
    # runtime on the CPU), the real train step is lowered for it and compiled.
    job = aot.Job("v5e", 1, "rangeformer", "STR", "train", quick=True, preset="test")
    r = aot.run_job(job, sys.executable, timeout=600)
    assert "error" not in r, r["error"]
    assert r["device_kind"].startswith("TPU v5")
    assert r["variant"] == "test" and r["batch_per_chip"] == 4
    assert r["flops"] > 0 and r["bytes_accessed"] > 0
    # (the TPU compiler reports no HBM temporaries for a program this small: >= 0)
    assert r["temp_bytes"] >= 0 and r["argument_bytes"] > 0 and r["output_bytes"] > 0
    assert 0 < r["total_bytes"] < aot.CHIPS["v5e"].hbm_bytes
    # The depthwise conv's FFI kernel gradient is the CPU branch of `platform_dependent`:
    # it must not reach a TPU program, nor any other host-only call.
    assert r["cpu_only_calls"] == [], r["custom_calls"]


def test_the_cpu_only_call_check_sees_the_ffi_kernel_in_a_cpu_program():
    """The check is not vacuous: the CPU lowering of the conv's gradient names the kernel."""
    if not cpu_kernels.available():
        pytest.skip(f"CPU kernels unavailable: {cpu_kernels.why_unavailable()}")
    x = jnp.ones((1, 8, 8, 4))
    k = jnp.ones((3, 3, 1, 4))
    grad = jax.jit(jax.grad(lambda k: numerics.depthwise_conv(x, k).sum()))
    calls = aot.custom_calls(grad.lower(k).as_text())
    assert [c for c in calls if aot.CPU_ONLY_CALLS.search(c)] == [cpu_kernels.DKERNEL_TARGET]


def test_roofline_bound_and_the_paper_schedule():
    v5e = aot.CHIPS["v5e"]
    assert aot.roofline_s(197e12, 0, v5e) == pytest.approx(1.0)  # compute-bound
    assert aot.roofline_s(0, 819e9, v5e) == pytest.approx(1.0)  # memory-bound
    assert aot.roofline_s(197e12, 2 * 819e9, v5e) == pytest.approx(2.0)  # the larger
    assert aot.steps_for_schedule() == 60 * (19130 // 32)
    for chip in aot.CHIPS.values():
        assert chip.peak_flops > 1e14 and chip.hbm_bandwidth > 5e11 and chip.source


def test_the_plan_puts_the_paper_setting_first():
    jobs = aot.plan(["v5e", "h100", "v4"], [1, 4, 8], ["rangeformer", "fidnet"],
                    ["full", "STR"], ["train", "infer"], quick=False)  # fmt: skip
    keys = [j.key() for j in jobs]
    assert keys[:4] == [
        "v5e/4/rangeformer/full/train",
        "h100/1/rangeformer/full/train",
        "v4/4/rangeformer/full/train",
        "v5e/8/rangeformer/full/train",
    ]
    assert len(keys) == len(set(keys))
    # inference: one scan on one chip; the H100 is one GPU
    assert all(j.chips == 1 for j in jobs if j.mode == "infer" or j.target == "h100")
    assert keys.index("v4/1/fidnet/STR/infer") == len(keys) - 1


def test_custom_calls_are_read_from_stablehlo_and_hlo_text():
    text = (
        "stablehlo.custom_call @rangeformer_dwconv_dkernel(%0) {x}\n"
        '%c = f32[] custom-call(f32[] %a), custom_call_target="AllocateBuffer"\n'
        '"stablehlo.custom_call"(%1) {call_target_name = "xla_ffi_python_cpu_callback"}'
    )
    calls = aot.custom_calls(text)
    assert calls == ["AllocateBuffer", "rangeformer_dwconv_dkernel", "xla_ffi_python_cpu_callback"]
    assert [c for c in calls if aot.CPU_ONLY_CALLS.search(c)] == [
        "rangeformer_dwconv_dkernel",
        "xla_ffi_python_cpu_callback",
    ]


def test_the_gpu_bound_prefers_a_one_chip_compile_of_the_whole_batch():
    base = {"network": "rangeformer", "setting": "STR", "mode": "train", "image": "64x384"}
    v4x4 = {**base, "target": "v4", "chips": 4, "flops": 3e12, "bytes_accessed": 160e9}
    v4x1 = {**base, "target": "v4", "chips": 1, "flops": 11e12, "bytes_accessed": 480e9}
    r, scale, via = aot._costed([v4x4], "h100", 1, "rangeformer", "STR")
    assert (r, scale) == (v4x4, 4) and "x 4" in via
    r, scale, via = aot._costed([v4x4, v4x1], "h100", 1, "rangeformer", "STR")
    assert (r, scale) == (v4x1, 1) and "one chip" in via
    assert aot._costed([v4x1], "v5e", 8, "rangeformer", "STR")[0] is None  # no stand-in
    (line,) = [x for x in aot.schedule_bounds([v4x4, v4x1]) if "STR (64x384), one H100" in x]
    assert ">= 143 ms/step (memory-bound)" in line  # 480 GB / 3.35 TB/s
