"""Deviceless compiles for TPUs and GPUs: memory per chip, flops, and roofline bounds.

    python benchmarks/aot.py                              # the matrix, within --budget-s
    python benchmarks/aot.py --targets v5e --chips 1,4    # a part of it
    python benchmarks/aot.py --quick                      # the `test` variant, small images

XLA compiles for an accelerator without one ("deviceless" ahead-of-time compilation):
`libtpu` (PyPI `libtpu`, the version jax's `tpu` extra pins) describes TPU slices through
`jax.experimental.topologies`, and the CUDA PJRT plugin an H100 (benchmarks/gpu_memory.py,
whose docstring has the install command for its environment `.venv-gpu-aot`). On such a
slice this script lowers, with the shardings of a real run, and compiles:

* ``train``: the real train step (`train.make_train_step`: the config's losses, AdamW with
  its schedules, bfloat16 + remat as configured) of configs/kitti.py (full width, 64x2048)
  and configs/kitti_str.py (STR, 64x384 views), global batch 32 split over a data-parallel
  mesh of 1, 4 or 8 chips (the paper's batch; on one chip it may not fit: that is a result);
* ``infer``: the inference forward of one scan as `inference.Predictor` runs it
  (`models.make_forward`): V = num_sub x str_views RangePost images stacked on the batch
  axis, on one chip;
* ``scan``: the whole path of one scan from points to labels, the `Predictor`'s device
  program (`inference_device.build_program`: Eq. 1 projection into the V views, the
  forward, kNN, the per-point gather) for a bucket of :data:`SCAN_POINTS` points, one
  TTA vote, the config's inference settings, on one chip;

for RangeFormer and for every other network in `models.NETWORKS` (FIDNet, CENet), each
compile in its own process (the CUDA one in the plugin's environment). Per compile:
`memory_analysis()` per chip (arguments, temporaries, total = arguments + temporaries +
outputs - donated) against the chip's HBM, and `cost_analysis()` per chip (flops, bytes
accessed: XLA's estimate for the partitioned per-chip program, after fusion).

The roofline bound of a step is max(flops / peak, bytes / bandwidth) with the chip's
published bf16 peak and HBM bandwidth (:data:`CHIPS`, sources there); 60 epochs of the
paper's schedule are 60 x 19,130 SemanticKITTI training scans at batch 32. It is a LOWER
BOUND, not a measurement: it assumes every flop at peak, every byte at full bandwidth,
no overlap cost, no communication and no input pipeline. The A100 has no compile target
here: its bound uses the H100 compile's flops and bytes with the A100's peaks.

Compiles are slow (the base model at 64x2048: minutes each on two CPU cores), so the jobs
run in priority order and none starts after ``--budget-s``; what did not run is listed.
Each result is also appended to ``benchmarks/aot_results.jsonl`` (kept in the repository:
a compile costs minutes to an hour, so the table is rebuilt from every result recorded so
far with ``--from-results benchmarks/aot_results.jsonl``).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import pathlib
import re
import subprocess
import sys
import time

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/aot.py`
    import common

GiB = 2**30


@dataclasses.dataclass(frozen=True)
class Chip:
    """One accelerator chip: its HBM, bf16 peak and HBM bandwidth, and where they come from."""

    name: str
    hbm_bytes: float
    peak_flops: float  # dense bf16, per chip
    hbm_bandwidth: float  # bytes/s
    source: str
    platform: str = "tpu"  # compile target: "tpu" (libtpu), "cuda" (plugin), "" (none)


# Published per-chip figures (dense bf16; no sparsity).
CHIPS = {
    "v4": Chip(
        "TPU v4", 32 * GiB, 275e12, 1200e9,
        "cloud.google.com/tpu/docs/v4: 275 TFLOPs bf16, 32 GiB HBM2, 1200 GBps per chip",
    ),
    "v5e": Chip(
        "TPU v5e", 16 * GiB, 197e12, 819e9,
        "cloud.google.com/tpu/docs/v5e: 197 TFLOPs bf16, 16 GB HBM2 at 819 GBps per chip",
    ),
    "v5p": Chip(
        "TPU v5p", 95 * GiB, 459e12, 2765e9,
        "cloud.google.com/tpu/docs/v5p: 459 TFLOPs bf16, 95 GB HBM2e at 2765 GBps per chip",
    ),
    "h100": Chip(
        "H100 SXM", 80e9, 989e12, 3.35e12,
        "NVIDIA H100 datasheet (SXM): 989 TFLOPS bf16 dense (1979 with sparsity), 80 GB "
        "HBM3 at 3.35 TB/s",
        platform="cuda",
    ),
    "a100": Chip(
        "A100 SXM 80GB", 80e9, 312e12, 2.039e12,
        "NVIDIA A100 datasheet: 312 TFLOPS bf16 dense, 80 GB HBM2e at 2,039 GB/s (SXM)",
        platform="",
    ),
}  # fmt: skip
TARGETS = ("v5e", "h100", "v4", "v5p")  # the compile targets, in priority order
CHIP_COUNTS = (4, 8, 1)  # priority order
# TPU slices by chip count: (topology name, chips_per_host_bounds = the whole slice, so
# that one process holds every device). v4 / v5p chips join their two TensorCores
# ("megacore", one jax device per chip, as on a real v4 / v5p VM).
TOPOLOGIES = {
    "v5e": {1: ("v5e:1x1", (1, 1, 1)), 4: ("v5e:2x2", (2, 2, 1)), 8: ("v5e:2x4", (2, 4, 1))},
    "v4": {1: ("v4:1x1x1", (1, 1, 1)), 4: ("v4:2x2x1", (2, 2, 1)), 8: ("v4:2x2x2", (2, 2, 2))},
    "v5p": {1: ("v5p:1x1x1", (1, 1, 1)), 4: ("v5p:2x2x1", (2, 2, 1)), 8: ("v5p:2x2x2", (2, 2, 2))},
}
# libtpu looks these up when it loads (for a real TPU VM); set, it loads quietly.
TPU_ENV = {
    "TPU_ACCELERATOR_TYPE": {"v5e": "v5litepod-4", "v4": "v4-8", "v5p": "v5p-8"},
    "TPU_WORKER_HOSTNAMES": "localhost",
    "TPU_SKIP_MDS_QUERY": "1",
    # Compiles only, no chip to share: let concurrent compiles load it (--jobs).
    "ALLOW_MULTIPLE_LIBTPU_LOAD": "1",
}
# The paper's schedule (§4: 60 epochs at batch 32; SemanticKITTI's training split has
# 19,130 scans) and its claim ("All models can be trained on single NVIDIA A100/V100 GPUs
# for around 32 hours").
EPOCHS, TRAIN_SCANS, PAPER_BATCH, PAPER_HOURS = 60, 19130, 32, 32.0
PAPER_MS_PER_SCAN = {"full": 37.0, "STR": 32.0}  # paper: inference per scan on a GPU
# The point bucket of a SemanticKITTI scan (about 124k points) at inference.point_bucket.
SCAN_POINTS = 131072
ONE_CHIP_MODES = ("infer", "scan")
# Custom calls that run on the host CPU only; none may appear in a TPU or GPU program.
CPU_ONLY_CALLS = re.compile(r"rangeformer_|cpu_callback|xla_python_cpu|host_callback")
OUT = common.OUT_DIR / "aot"
RESULTS = common.REPO / "benchmarks" / "aot_results.jsonl"


@dataclasses.dataclass(frozen=True)
class Job:
    target: str
    chips: int
    network: str  # models.NETWORKS entry
    setting: str  # "full" (configs/kitti.py) | "STR" (configs/kitti_str.py)
    mode: str  # "train" | "infer" | "scan"
    quick: bool = False
    preset: str = "base"  # of configs/kitti.py (test: the CPU-scale loss and float32)

    def key(self) -> str:
        return f"{self.target}/{self.chips}/{self.network}/{self.setting}/{self.mode}"


JOB_KEYS = ("target", "chips", "network", "setting", "mode")


def _key(r: dict) -> str:
    return "/".join(str(r[k]) for k in JOB_KEYS)


def steps_for_schedule() -> int:
    """Optimizer steps of the paper's schedule (whole batches per epoch, as the loader)."""
    return EPOCHS * (TRAIN_SCANS // PAPER_BATCH)


def roofline_s(flops: float, nbytes: float, chip: Chip) -> float:
    """The lower bound of one program's time on ``chip``: compute- or memory-bound."""
    return max(flops / chip.peak_flops, nbytes / chip.hbm_bandwidth)


# ----------------------------------------------------------------------------- worker


def config_for(job: Job):
    """configs/kitti.py:base (full) or configs/kitti_str.py:base (STR) for ``job``."""
    from configs import kitti, kitti_str

    c = (kitti if job.setting == "full" else kitti_str).get_config(job.preset)
    c.model.name = job.network
    c.optim.batch_size = PAPER_BATCH
    c.mesh.data = job.chips
    if job.quick:  # the test variant on small images, global batch 4
        c.model.variant = "test"
        c.data.height, c.optim.batch_size = 16, 4
        c.data.width = 256 if job.setting == "full" else 320
    return c


def devices(job: Job):
    """The ``job.chips`` devices of the target slice (to compile for, not to run on)."""
    if job.target == "h100":
        try:
            from benchmarks import gpu_memory
        except ModuleNotFoundError:
            import gpu_memory
        if job.chips != 1:
            raise ValueError("the H100 target is one GPU")
        return [gpu_memory.gpu_device()]
    from jax.experimental import topologies

    name, bounds = TOPOLOGIES[job.target][job.chips]
    kw = {"chip_config_name": "megacore"} if job.target in ("v4", "v5p") else {}
    topo = topologies.get_topology_desc(
        topology_name=name, platform="tpu", chips_per_host_bounds=bounds, **kw
    )
    return list(topo.devices)


def lower(job: Job, c, mesh):
    """The lowered train step or inference forward of ``job`` on ``mesh``."""
    import jax
    import numpy as np
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    from rangeformer_jax import models, train

    model = models.build(c.model)
    tx = train.make_optimizer(c, steps_for_schedule())
    init = lambda rng: train.init_state(model, tx, rng, models.input_shape(c.data))
    abstract = jax.eval_shape(init, jax.random.PRNGKey(0))
    replicated = NamedSharding(mesh, P())
    shardings = jax.tree.map(lambda _: replicated, abstract)
    spec = lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s)
    h, w = c.data.height, c.data.width // c.data.str_views
    params = jax.tree.map(lambda a: spec(a, replicated), abstract.params)
    stats = jax.tree.map(lambda a: spec(a, replicated), abstract.batch_stats)
    if job.mode == "infer":  # one scan's V = num_sub x str_views stacked views
        views = int(c.inference.num_sub) * int(c.data.str_views)
        images = jax.ShapeDtypeStruct((views, h, w, 6), np.float32, sharding=replicated)
        return models.make_forward(model).lower(params, stats, images), views
    if job.mode == "scan":
        program, args = scan_program(c, model, replicated)
        return program.lower(params, stats, *args), 1
    state = jax.tree.map(spec, abstract, shardings)
    step = train.make_train_step(c, model, tx, mesh, shardings)
    per_batch = NamedSharding(mesh, P(train.DATA_AXIS))
    b = int(c.optim.batch_size)
    batch = {
        "range_image": jax.ShapeDtypeStruct((b, h, w, 6), np.float32, sharding=per_batch),
        "label": jax.ShapeDtypeStruct((b, h, w), np.int32, sharding=per_batch),
    }
    return step.lower(state, batch), b


def scan_program(c, model, sharding):
    """(the jitted device program, its abstract point inputs) of one scan of config `c`:
    a bucket of SCAN_POINTS points, one vote, `c.inference`'s views and kNN settings."""
    import jax
    import numpy as np

    from rangeformer_jax import inference_device as device
    from rangeformer_jax.data import datasets

    d, inf = c.data, c.inference
    mean, std = datasets.normalization(d)
    spec = device.Spec(
        height=int(d.height), width=int(d.width), fov_up=float(d.fov_up),
        fov_down=float(d.fov_down), rows_by_ring=datasets.rows(d) == "ring",
        mean=tuple(map(float, mean)), std=tuple(map(float, std)),
        num_classes=int(c.model.num_classes), num_sub=int(inf.num_sub),
        str_views=int(d.str_views), postprocess=str(inf.postprocess), knn_k=int(inf.knn_k),
        knn_window=int(inf.knn_window), knn_sigma=float(inf.knn_sigma),
        knn_cutoff=float(inf.knn_cutoff), knn_rule=str(inf.knn_rule),
    )  # fmt: skip
    a = lambda shape, dtype: jax.ShapeDtypeStruct(shape, dtype, sharding=sharding)  # noqa: E731
    n = SCAN_POINTS
    args = (a((n, 4), np.float32), a((), np.int32), a((n,), np.int32),
            a((1, 3, 3), np.float32), a((1, 3), np.float32), a((1,), np.bool_))  # fmt: skip
    return device.build_program(model, spec), args


def custom_calls(hlo_text: str) -> list[str]:
    """The custom-call targets a lowered (StableHLO) or compiled (HLO) program names."""
    pat = r'custom_call @([\w.$-]+)|custom_call_target="([^"]+)"|call_target_name = "([^"]+)"'
    return sorted({next(g for g in m.groups() if g) for m in re.finditer(pat, hlo_text)})


def compile_job(job: Job) -> dict:
    """Compile ``job`` in this process; its figures as a JSON-able dict."""
    import jax
    import numpy as np
    from jax.sharding import Mesh

    from benchmarks.train_throughput import total_bytes
    from rangeformer_jax import train

    c = config_for(job)
    devs = devices(job)
    one = job.mode in ONE_CHIP_MODES
    mesh = Mesh(np.asarray(devs[: 1 if one else job.chips]), (train.DATA_AXIS,))
    t0 = time.perf_counter()
    lowered, batch = lower(job, c, mesh)
    calls = custom_calls(lowered.as_text())
    try:
        compiled, options = lowered.compile(), {}
    except Exception as e:  # noqa: BLE001 - retried once, below
        # Deviceless GPU compiles skip autotuning; XLA's Triton GEMM emitter then finds no
        # tiling for some small dots (the test variant's 48 channels): use cuBLAS for them.
        if job.target != "h100" or "output tile sizes" not in str(e):
            raise
        options = {"xla_gpu_enable_triton_gemm": False}
        compiled = lowered.compile(compiler_options=options)
    seconds = time.perf_counter() - t0
    calls = sorted(set(calls) | set(custom_calls(compiled.as_text() or "")))
    mem = compiled.memory_analysis()
    # The compiled program's analysis (after fusion); where the backend has none (the
    # deviceless GPU compile), the lowered program's (before optimisation).
    cost, cost_of = _cost(compiled), "compiled"
    if not cost.get("flops"):
        cost, cost_of = _cost(lowered), "lowered"
    if not cost.get("flops") and one:
        cost, cost_of = host_cost(job, c), "host CPU compile"
    h, w = c.data.height, c.data.width // c.data.str_views
    return {
        **dataclasses.asdict(job),
        "device_kind": devs[0].device_kind,
        "image": f"{h}x{w}",
        "variant": c.model.variant,
        "batch": batch,  # global batch (train), stacked views (infer) or 1 scan (scan)
        "batch_per_chip": batch // len(mesh.devices.flat),
        "dtype": c.model.dtype,
        "remat": bool(c.model.remat),
        "argument_bytes": mem.argument_size_in_bytes,
        "temp_bytes": mem.temp_size_in_bytes,
        "output_bytes": mem.output_size_in_bytes,
        "alias_bytes": mem.alias_size_in_bytes,
        "total_bytes": total_bytes(mem),
        "flops": float(cost.get("flops", 0.0)),
        "bytes_accessed": float(cost.get("bytes accessed", 0.0)),
        "cost_of": cost_of,
        "xla_optimal_seconds": cost.get("optimal_seconds"),  # the TPU compiler's estimate
        "custom_calls": calls,
        "cpu_only_calls": [x for x in calls if CPU_ONLY_CALLS.search(x)],
        "compile_s": seconds,
        "compiler_options": options,
        "jax": jax.__version__,
    }


def host_cost(job: Job, c) -> dict:
    """XLA's cost analysis of ``job``'s one-chip program compiled for this host's CPU, with
    the plain forms (no CPU kernels, unchunked attention, so that no loop hides its
    iterations): the stand-in where the deviceless GPU compile reports none. It counts the
    CPU's fusion, not the GPU's: a projection, not the GPU program's own figures."""
    import jax
    import numpy as np
    from jax.sharding import Mesh

    from rangeformer_jax import train
    from rangeformer_jax.models import cpu_kernels, numerics

    mesh = Mesh(np.asarray(jax.devices("cpu")[:1]), (train.DATA_AXIS,))
    with cpu_kernels.disabled(), numerics.plain_forms():
        return _cost(lower(job, c, mesh)[0].compile())


def batch_per_chip(job: Job) -> int:
    if job.mode == "scan":
        return 1
    if job.mode == "infer":
        return 3 * (5 if job.setting == "STR" else 1)  # inference.num_sub x str_views
    return (4 if job.quick else PAPER_BATCH) // job.chips


def _cost(program) -> dict:
    cost = program.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) and cost else cost
    return dict(cost or {})


def worker(spec: str) -> int:
    job = Job(**json.loads(spec))
    try:
        res = compile_job(job)
    except Exception as e:  # noqa: BLE001 - a failed compile is a result
        res = {
            **dataclasses.asdict(job),
            "batch_per_chip": batch_per_chip(job),
            "error": f"{type(e).__name__}: {str(e)[:600]}",
        }
        # The TPU compiler refuses a program whose temporaries exceed the chip's HBM.
        m = re.search(r"HLO temporaries \(([\d.]+)G\) exceeds available HBM \(([\d.]+)G\)", str(e))
        if m:
            res["oom"] = {"temp_gib": float(m[1]), "available_gib": float(m[2])}
    print("AOT_RESULT " + json.dumps(res), flush=True)
    return 0


# ----------------------------------------------------------------------------- parent


def tpu_python() -> str | None:
    """An interpreter with libtpu: $RANGEFORMER_TPU_AOT_PYTHON, else this one if it has it."""
    env = os.environ.get("RANGEFORMER_TPU_AOT_PYTHON")
    if env:
        return env if pathlib.Path(env).is_file() else None
    return sys.executable if importlib.util.find_spec("libtpu") else None


def gpu_python() -> str | None:
    env = os.environ.get("RANGEFORMER_GPU_AOT_PYTHON")
    path = env or str(common.REPO / ".venv-gpu-aot" / "bin" / "python")
    return path if pathlib.Path(path).is_file() else None


def job_env(job: Job) -> dict:
    """The subprocess environment of a job: jax's runtime on the CPU, libtpu quiet; a
    quick (smoke) compile at XLA's least optimisation effort (about 20% faster)."""
    env = dict(os.environ)
    if job.quick:
        env.setdefault("JAX_EXEC_TIME_OPTIMIZATION_EFFORT", "-1")
    if job.target == "h100":
        env.pop("JAX_PLATFORMS", None)  # the CUDA plugin must load (gpu_memory.py)
        return env
    env["JAX_PLATFORMS"] = "cpu"  # libtpu still loads for the topology, not as a backend
    for k, v in TPU_ENV.items():
        env.setdefault(k, v[job.target] if isinstance(v, dict) else v)
    return env


def run_job(job: Job, python: str, timeout: float) -> dict:
    """Compile ``job`` in a fresh process of ``python``; its result dict."""
    spec = json.dumps(dataclasses.asdict(job))
    cmd = [python, str(pathlib.Path(__file__).resolve()), "--worker", spec]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(
            cmd, cwd=common.REPO, env=job_env(job), capture_output=True, text=True,
            timeout=timeout,
        )  # fmt: skip
    except subprocess.TimeoutExpired:
        return {**dataclasses.asdict(job), "error": f"compile over {timeout:.0f} s (timeout)"}
    for line in proc.stdout.splitlines():
        if line.startswith("AOT_RESULT "):
            return json.loads(line.removeprefix("AOT_RESULT "))
    tail = [ln for ln in proc.stderr.splitlines() if ln.strip()][-3:]
    return {
        **dataclasses.asdict(job),
        "error": f"worker exited {proc.returncode} after {time.perf_counter() - t0:.0f} s: "
        + " | ".join(tail)[-600:],
    }


def plan(targets, chips, networks, settings, modes, quick) -> list[Job]:
    """The jobs in priority order: RangeFormer first, training before inference, full width
    before STR, then by chip count and target (:data:`CHIP_COUNTS`, :data:`TARGETS`); the
    one-chip jobs (H100, inference) with the first chip count."""
    rank = sorted(chips, key=lambda n: (CHIP_COUNTS + (n,)).index(n))
    jobs = []
    for network in networks:
        for mode in modes:
            for setting in settings:
                for n in sorted(chips, key=lambda n: (CHIP_COUNTS + (n,)).index(n)):
                    for target in targets:
                        one = mode in ONE_CHIP_MODES or target == "h100"
                        if one and n != rank[0]:
                            continue  # inference: one scan on one chip; one H100
                        jobs.append(Job(target, 1 if one else n, network, setting, mode, quick))
    return jobs


# ----------------------------------------------------------------------------- report


def _gb(x) -> str:
    return f"{x / 1e9:.2f}"


def row(r: dict) -> str:
    """One result as a markdown table row."""
    head = f"| {r['target']} | {r['chips']} | {r['network']} | {r['setting']} | {r['mode']} |"
    if "oom" in r:  # the compiler's own verdict: does not fit
        o = r["oom"]
        return (
            f"{head} {r['batch_per_chip']} | - | {o['temp_gib'] * GiB / 1e9:.2f} (needed) | - | "
            f"{o['available_gib'] * GiB / 1e9:.1f} (usable) | **no** |" + " - |" * 5
        )
    if "error" in r:
        return f"{head} - | failed: {r['error'][:200]} |" + " |" * 9
    chip = CHIPS[r["target"]]
    fits = "yes" if r["total_bytes"] <= chip.hbm_bytes else "**no**"
    if not r["flops"]:  # the deviceless CUDA compile reports no cost analysis
        return (
            f"{head} {r['batch_per_chip']} | {_gb(r['argument_bytes'])} | "
            f"{_gb(r['temp_bytes'])} | {_gb(r['total_bytes'])} | {chip.hbm_bytes / 1e9:.1f} | "
            f"{fits} | n/a | n/a | - | - | {r['compile_s']:.0f} |"
        )
    bound = roofline_s(r["flops"], r["bytes_accessed"], chip)
    if r["mode"] == "train":
        whole = f"{bound * steps_for_schedule() / 3600:.1f} h"
    else:
        whole = f"paper {PAPER_MS_PER_SCAN[r['setting']]:.0f} ms"
    return (
        f"{head} {r['batch_per_chip']} | {_gb(r['argument_bytes'])} | {_gb(r['temp_bytes'])} | "
        f"{_gb(r['total_bytes'])} | {chip.hbm_bytes / 1e9:.1f} | {fits} | "
        f"{r['flops'] / 1e12:.3g} | {r['bytes_accessed'] / 1e9:.3g} | {bound * 1e3:.3g} | "
        f"{whole} | {r['compile_s']:.0f} |"
    )


TABLE_HEAD = (
    "| target | chips | network | setting | mode | batch/chip | args GB | temp GB | total GB "
    "| HBM GB | fits | TFLOP/chip | GB accessed/chip | bound ms | bound, 60 epochs | compile s |"
)


def schedule_bounds(results: list[dict]) -> list[str]:
    """The paper's schedule (60 epochs at batch 32) as a lower bound on four machines."""
    steps = steps_for_schedule()
    lines = [
        f"Lower bound for the paper's schedule, {EPOCHS} epochs x {TRAIN_SCANS:,} scans / "
        f"batch {PAPER_BATCH} = {steps:,} steps (a BOUND from the roofline, not a measurement; "
        f"paper: about {PAPER_HOURS:.0f} hours on one A100):",
    ]
    machines = (
        ("one A100 (the H100 row's program, A100 peaks)", "h100", 1, "a100"),
        ("one H100", "h100", 1, "h100"),
        ("v5e-8 (8 chips)", "v5e", 8, "v5e"),
        ("v4-8 (4 chips, 8 TensorCores)", "v4", 4, "v4"),
    )
    for network in sorted({r["network"] for r in results}):
        for setting in ("full", "STR"):
            for label, target, n, chip in machines:
                r, scale, via = _costed(results, target, n, network, setting)
                if r is None:
                    lines.append(f"  {network} {setting}, {label}: not compiled in this run")
                    continue
                if via:
                    label += f", {via}"
                s = roofline_s(scale * r["flops"], scale * r["bytes_accessed"], CHIPS[chip])
                kind = "compute" if r["flops"] / CHIPS[chip].peak_flops >= s else "memory"
                lines.append(
                    f"  {network} {setting} ({r['image']}), {label}: >= {s * 1e3:.0f} ms/step "
                    f"({kind}-bound), >= {s * steps / 3600:.1f} h "
                    f"({s * steps / 3600 / PAPER_HOURS:.0%} of the paper's {PAPER_HOURS:.0f} h)"
                )
    return lines


def _costed(results, target, n, network, setting):
    """(result with flops, factor, note) for a machine's bound: the train compile of
    ``target`` on ``n`` chips; for the H100 (whose deviceless compile reports no cost
    analysis) a TPU compile's: preferably one chip's at the whole batch 32 (the program a
    single GPU runs), else a slice's per-chip figures times its chip count (which counts
    the replicated parameter and optimizer traffic once per chip: a looser bound); the
    note says which."""
    train = [r for r in results if "error" not in r and r["mode"] == "train" and r["flops"]]
    train = [r for r in train if (r["network"], r["setting"]) == (network, setting)]
    for r in train:
        if (r["target"], r["chips"]) == (target, n):
            return r, 1, ""
    if target != "h100":
        return None, 1, ""
    for t, c in (("v4", 1), ("v5p", 1), ("v5e", 1), ("v4", 4), ("v5p", 4), ("v5e", 8)):
        for r in train:
            if (r["target"], r["chips"]) == (t, c):
                if c == 1:
                    return r, 1, f"flops and bytes of the {t} x1 compile (batch 32 on one chip)"
                return r, c, f"flops and bytes of the {t} x{c} compile x {c} (batch 32)"
    return None, 1, ""


def report(results: list[dict], skipped: list[Job], notes: list[str]) -> str:
    train = [r for r in results if r["mode"] == "train"]
    infer = [r for r in results if r["mode"] == "infer"]
    scan = [r for r in results if r["mode"] == "scan"]
    lines = [*notes, ""]
    if train:
        lines += ["Train step (global batch split over the chips):", "", TABLE_HEAD]
        lines += [_sep()]
        lines += [row(r) for r in train] + [""]
    if infer:
        lines += ["Inference forward of one scan (V stacked RangePost views, one chip):", ""]
        lines += [TABLE_HEAD.replace("batch/chip", "views"), _sep()]
        lines += [row(r) for r in infer] + [""]
    if scan:
        lines += ["The whole scan path, points to labels (projection, views, forward, kNN, "
                  f"gather), one scan of {SCAN_POINTS} points, one chip:", ""]  # fmt: skip
        lines += [TABLE_HEAD.replace("batch/chip", "scans"), _sep()]
        lines += [row(r) for r in scan] + [""]
    leaks = [
        f"{Job(*(r[k] for k in JOB_KEYS)).key()}: {r['cpu_only_calls']}"
        for r in results
        if r.get("cpu_only_calls")
    ]
    ok = [r for r in results if "error" not in r]
    lines.append(
        f"CPU-only custom calls in accelerator programs: {leaks or 'none'} (checked in "
        f"{len(ok)} compiled programs; custom calls present: "
        f"{sorted({c for r in ok for c in r['custom_calls']}) or 'none'})"
    )
    lines += ["", *schedule_bounds(results), ""]
    if skipped:
        lines.append(f"Not run (budget spent or target unavailable): {len(skipped)} job(s):")
        lines += [f"  {j.key()}" for j in skipped]
    return "\n".join(lines)


def _sep() -> str:
    return "|---" * (TABLE_HEAD.count("|") - 1) + "|"


def available(targets) -> tuple[dict, list[str]]:
    """target -> interpreter for the targets that can compile here; notes on the others."""
    pythons, notes = {}, []
    tpu, gpu = tpu_python(), gpu_python()
    for t in targets:
        py = gpu if t == "h100" else tpu
        if py is None:
            why = (
                "no CUDA plugin environment (.venv-gpu-aot or $RANGEFORMER_GPU_AOT_PYTHON; "
                "install command in benchmarks/gpu_memory.py)"
                if t == "h100"
                else 'libtpu is not installed (pip install "libtpu==0.0.42.*", or set '
                "$RANGEFORMER_TPU_AOT_PYTHON)"
            )
            notes.append(f"target {t}: skipped, {why}")
        else:
            pythons[t] = py
    return pythons, notes


def _csv(text: str, choices, cast=str) -> list:
    out = [cast(x) for x in text.split(",") if x]
    bad = [x for x in out if x not in choices]
    if bad:
        raise argparse.ArgumentTypeError(f"{bad}: choose from {list(choices)}")
    return out


def parse(argv):
    from rangeformer_jax import models

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", default=",".join(TARGETS), help=f"subset of {TARGETS}")
    ap.add_argument("--chips", default="1,4,8", help="data-parallel mesh sizes")
    # the Table 1 networks (configs/kitti.py's base and test variants); the classics
    # (rangenet, squeezeseg, salsanext) have their own variant names
    ap.add_argument("--networks", default="rangeformer,fidnet,cenet")
    ap.add_argument("--settings", default="full,STR", help="full (kitti.py), STR (kitti_str.py)")
    ap.add_argument("--modes", default="train,infer,scan")
    ap.add_argument("--quick", action="store_true", help="test variant, 16x256 images, batch 4")
    ap.add_argument("--budget-s", type=float, default=3000.0, help="start no compile after")
    ap.add_argument("--timeout-s", type=float, default=1800.0, help="per compile")
    ap.add_argument("--jobs", type=int, default=1, help="compiles at a time")
    ap.add_argument(
        "--from-results",
        metavar="JSONL",
        help="compile nothing: report the latest recorded result of every job of the plan "
        "from this file (benchmarks/aot_results.jsonl)",
    )
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        return a
    try:
        a.targets = _csv(a.targets, TARGETS)
        a.chips = _csv(a.chips, (1, 4, 8), int)
        a.networks = _csv(a.networks, models.NETWORKS)
        a.settings = _csv(a.settings, ("full", "STR"))
        a.modes = _csv(a.modes, ("train", "infer", "scan"))
    except argparse.ArgumentTypeError as e:
        ap.error(str(e))
    return a


def execute(jobs, pythons, a) -> tuple[list[dict], list[Job]]:
    """Run ``jobs`` (``a.jobs`` at a time) until the budget is spent; results and skipped."""
    from concurrent.futures import ThreadPoolExecutor

    OUT.mkdir(parents=True, exist_ok=True)
    deadline = time.monotonic() + a.budget_s
    results, skipped = [], []

    def one(job):
        if time.monotonic() > deadline:
            skipped.append(job)
            return
        r = run_job(job, pythons[job.target], a.timeout_s)
        results.append(r)
        with open(RESULTS, "a") as f:
            f.write(json.dumps({**r, "when": time.strftime("%Y-%m-%d %H:%M")}) + "\n")
        print(f"  [{job.key()}] " + (r.get("error") or f"{r['compile_s']:.0f} s"), flush=True)

    with ThreadPoolExecutor(max(a.jobs, 1)) as pool:
        list(pool.map(one, jobs))
    order = {j.key(): i for i, j in enumerate(jobs)}
    results.sort(key=lambda r: order[_key(r)])
    return results, sorted(skipped, key=lambda j: order[j.key()])


def recorded(path: pathlib.Path, jobs: list[Job]) -> tuple[list[dict], list[Job]]:
    """The latest result per job of ``jobs`` in ``path``, and the jobs it has none for."""
    latest = {}
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            latest[_key(r) + f"/{r.get('quick', False)}"] = r
    results, missing = [], []
    for j in jobs:
        r = latest.get(j.key() + f"/{j.quick}")
        (results.append(r) if r else missing.append(j))
    return results, missing


def main(argv=None) -> int:
    a = parse(argv)
    if a.worker:
        return worker(a.worker)
    import jax

    pythons, notes = available(a.targets)
    jobs = plan(list(pythons), a.chips, a.networks, a.settings, a.modes, a.quick)
    unavailable = plan(
        [t for t in a.targets if t not in pythons], a.chips, a.networks, a.settings, a.modes,
        a.quick,
    )  # fmt: skip
    print(
        f"jax {jax.__version__}; deviceless compiles of the "
        f"{'test variant (quick)' if a.quick else 'base variant'}, {len(jobs)} job(s), budget "
        f"{a.budget_s:.0f} s, {a.jobs} at a time; per chip:",
        flush=True,
    )
    for t in a.targets:
        c = CHIPS[t]
        print(f"  {t}: {c.source}")
    print(f"  a100 (no compile target; bounds from the H100 compile): {CHIPS['a100'].source}")
    if a.from_results:
        results, skipped = recorded(pathlib.Path(a.from_results), jobs + unavailable)
        unavailable = []
        print(f"  results recorded in {common.shown(a.from_results)} (nothing compiled now)")
    else:
        results, skipped = execute(jobs, pythons, a)
    print()
    print(report(results, skipped + unavailable, notes))
    failed = [r for r in results if "error" in r]
    leaks = [r for r in results if r.get("cpu_only_calls")]
    return 1 if leaks or (failed and len(failed) == len(results)) else 0


if __name__ == "__main__":
    sys.exit(main())
