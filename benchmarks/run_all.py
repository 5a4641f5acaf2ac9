"""Run every benchmark script and regenerate BENCHMARKS.md.

    python -m benchmarks                       # all of them (~30-40 min on 2 CPU cores)
    python -m benchmarks --only projection,pipeline
    python -m benchmarks --quick               # smaller settings, for a smoke run
    python -m benchmarks --list

Each script runs in its own process (so that one's allocator, thread or XLA settings do
not leak into another) and prints its figures with the peer measured in the same run and
the ratio, plus a `target:` line where the project sets one. This file collects that
output, verbatim, into one section per script, together with the machine, the command, the
wall time, the load average and a machine-speed reference, and the paper's figures where
they apply. `--only` replaces just the named sections and keeps the others as they were
(each section says when it ran). Text after the `<!-- manual ... -->` marker (training
runs recorded by hand) is kept verbatim.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import pathlib
import platform
import re
import shlex
import subprocess
import sys
import time

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/run_all.py`
    import common

REPO = common.REPO
OUT = REPO / "BENCHMARKS.md"
# This process only asks jax which backend is present; on a GPU host jax would otherwise
# reserve 75% of the GPU's memory here, for as long as the scripts it starts run.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


@dataclasses.dataclass(frozen=True)
class Bench:
    name: str
    title: str
    args: tuple[str, ...]
    quick_args: tuple[str, ...]
    about: str
    paper: str = ""
    # Another interpreter for this script: (environment variable, default path under the
    # repo). Without either the section is kept as it was and the script is not run.
    python: tuple[str, str] | None = None
    # The jax backend the script is for ("cpu" / "gpu"): elsewhere it is not run and its
    # section is kept as it was. None: any.
    backend: str | None = None


def interpreter(bench: Bench) -> str | None:
    """The Python that runs ``bench``: this one, or its own (None when that is absent)."""
    if bench.python is None:
        return sys.executable
    env, default = bench.python
    path = os.environ.get(env) or str(REPO / default)
    return path if pathlib.Path(path).is_file() else None


BENCHES = (
    Bench(
        "projection",
        "Rasterization and the occupancy trade-off",
        ("--repeats", "20"),
        ("--repeats", "3", "--plot", ""),
        "Peers (RangeNet++/CENet/FIDNet) argsort by descending depth, then fancy-index assign; "
        "ours is one scatter-min over packed (depth bits, index) keys. The script asserts both "
        "pick the same winners. Target: ours >= 3x faster at 64x2048 and 64x512. The default "
        "run uses the allocator setting of the data loader (`--allocator tuned`); the second "
        "run shows glibc's default allocator.",
        "Paper Fig. 2: occupancy falls and kept points rise with W (qualitative).",
    ),
    Bench(
        "projection_default_malloc",
        "Rasterization with glibc's default allocator (for comparison)",
        ("--repeats", "20", "--allocator", "default", "--plot", ""),
        ("--repeats", "3", "--allocator", "default", "--plot", ""),
        "Same as above without `rangeformer_jax.data.allocator`: every multi-MB temporary is "
        "a fresh mmap, so page faults slow both methods down (64x2048 in the 2026-12-12 "
        "run: ours +8 ms, the peers' +5 ms per scan).",
    ),
    Bench(
        "pipeline",
        "Input pipeline",
        ("--reps", "20"),
        ("--reps", "3"),
        "One process builds training records (read A and B, CommonAug both, rasterize both, "
        "RangeAug, normalise) and evaluation records. Peer: one bare rasterization at the same "
        "size. Target: >= 40 training records/s per worker at 64x2048.",
    ),
    Bench(
        "postprocess",
        "Post-processing, model-free",
        ("--repeats", "10"),
        ("--repeats", "2"),
        "An oracle model returns the rasterized ground truth of whatever it is fed, so the "
        "mIoU table isolates what each post-processing recovers of the many-to-one loss (the "
        "paper's post-processing ablation without a model). Then kNN time against the "
        "RangeNet++ unfold-based kNN written in torch inside the script.",
        "Paper (post-processing figure): RangePost > NLA > kNN > none, RangePost + kNN best.",
    ),
    Bench(
        "rows",
        "nuScenes rows: by ring or by elevation (counts, model-free)",
        ("--scans", "8"),
        ("--scans", "2", "--widths", "1920"),
        "Counts, not timings. nuScenes files carry each point's ring (beam) index; "
        '`data.rows = "ring"` puts ring r in row H-1-r, "elevation" uses Eq. 1 (the config\'s '
        "field of view, +10 to -30 degrees, and the HDL-32E preset's, +10.67 to -30.67). On "
        "the real nuScenes scan and on synthetic nuScenes-mode scans: points clamped into the "
        "edge rows, points that keep their own pixel, occupancy; on the synthetic scans also "
        "the oracle post-processing table of the postprocess section. The nuScenes default "
        "(data/datasets.py: rows) is checked against these numbers (target line).",
    ),
    Bench(
        "model",
        "Model speed and train-step memory",
        (),
        ("--quick",),
        "Ours: encoder + semantic head of `base` on a 128-channel input, jitted; peer: Hugging "
        "Face `SegformerForSemanticSegmentation` with the same configuration, torch CPU, same "
        "threads. Targets: forward >= 2x the peer and >= 70% of the float32 matmul rate; "
        "forward+backward >= the peer; STR step memory <= 25% of full width. Then ours under the "
        "`bfloat16_matmul` policy (bf16 matmul operands, f32 accumulation) against ours in float32 "
        'and the peer under `torch.autocast("cpu", bfloat16)` and in float32, same run; targets: '
        "forward >= 1.3x our float32 and >= 1.5x the peer's autocast at every size, "
        "forward+backward >= 1.3x our float32. Memory comes from "
        "XLA's analysis of the step compiled for the device present (on CPU, bf16 compute is "
        "upcast to f32 and remat saves nothing, so its figures overstate a GPU's; the GPU "
        "figures are in the gpu_memory section).",
        "Paper: 24.3M parameters.",
        backend="cpu",  # the peer runs on torch's CPU; on a GPU see device_check
    ),
    Bench(
        "precision",
        "bfloat16 matmul operands against float32: training runs and real-scan logits",
        (),
        (),
        "The demo trained twice from the same seed and steps, `model.dtype` float32 and "
        "`bfloat16_matmul`: wall time and final validation mIoU; then the float32-trained "
        "model's logits on the real sample scans under both policies (the Predictor's `dtype` "
        "option). Targets: logits within 2e-2 relative, mIoU within 1 point, the demo's wall "
        "time down by >= 25% (on a CPU with bf16 dot instructions).",
        backend="cpu",
    ),
    Bench(
        "gpu_memory",
        "Train-step memory compiled for an H100, without a GPU",
        (),
        ("--quick",),
        "The real train step of configs/kitti.py:base compiled by XLA's GPU compiler for an "
        "H100 target (deviceless ahead-of-time compilation through the CUDA PJRT plugin; no "
        "GPU or driver needed) and its `memory_analysis()`. Needs the plugin in its own "
        "environment, `.venv-gpu-aot` (install command in the script's docstring). Targets: "
        "bf16 + remat <= 2.5 GB per 64x2048 sample (batch 32 on one 80 GB GPU); STR step "
        "memory <= 25% of full width.",
        python=("RANGEFORMER_GPU_AOT_PYTHON", ".venv-gpu-aot/bin/python"),
    ),
    Bench(
        "aot",
        "Compiled for TPUs and an H100 without one: memory per chip, flops, roofline bounds",
        ("--jobs", "2"),
        ("--quick", "--chips", "1,4", "--networks", "rangeformer"),
        "The real train step (configs/kitti.py full width, configs/kitti_str.py STR: every "
        "loss, AdamW, bf16 + remat; global batch 32 over 1, 4 or 8 chips, data parallel) and "
        "one scan's inference forward (V = num_sub x str_views RangePost views, one chip), "
        "and the whole scan path (the device program: points to labels, 131072 points), "
        "compiled ahead of time for TPU v5e / v4 / v5p slices (libtpu) and an H100 (the CUDA "
        "plugin's environment, as gpu_memory), each compile in its own process: memory per "
        "chip against its HBM, XLA's flops and bytes per chip, and the roofline lower bound "
        "max(flops / peak, bytes / bandwidth) per step and for the paper's 60 epochs. Bounds, "
        "not measurements. The deviceless H100 compile reports no cost analysis: its one-chip "
        "rows take the flops and bytes of the same program compiled for this host's CPU "
        "(with the CPU's fusion, which moves more bytes than a GPU's: those bounds can exceed "
        "the paper's measured GPU time, as they do here; the infer and scan rows compare "
        "with each other, not with the paper). A target whose compiler is not installed is "
        "listed as not run; jobs run in priority order until `--budget-s` (default 3000 s).",
        "Paper §4: 60 epochs at batch 32, about 32 hours on a single A100/V100.",
    ),
    Bench(
        "inference",
        "Inference latency",
        ("--variants", "tiny,base"),
        ("--variants", "tiny", "--width", "512"),
        "Per scan at 64x2048 with RangePost (3 sub-clouds) + kNN, split into rasterize / "
        "forward / post-processing, random weights; then the numpy path against the device "
        "path (one jitted program, points to labels) on the same scans: host ms, program "
        "ms, total, sequence throughput (the device path through `Predictor.stream`).",
        "Paper: 37 ms per scan at 64x2048 (STR: 32 ms) on a GPU.",
    ),
    Bench(
        "cpu_inference",
        "CPU inference: XLA's library fusions and onnxruntime against the PyTorch peer",
        (),
        ("--quick",),
        "The whole network's forward (batch 1, float32, random weights) on the shared real "
        "scan rasterized at 64x512 and 64x2048, tiny and base, each backend in its own "
        "process on the same inputs, in two rounds (the second in reverse order, against "
        "the host's drift): the jitted forward as a plain jax.jit compiles it "
        "(xla), the same with XLA's CPU library fusions as per-compilation options "
        "(xnnpack, ynnpack, onednn: models/options.py CPU_FUSIONS, the Predictor's "
        "`inference.cpu_fusion`), and the ONNX export in onnxruntime (`inference.backend`); "
        "the Hugging Face SegFormer of the model section (encoder + head, torch CPU, same "
        "threads) measured in the same run. Outputs against xla's, whether the compiled "
        "program differs from xla's, and the CPU default: the fastest backend within 1e-5 "
        "of xla's outputs everywhere. Target: that default's base forward >= 2x the peer at "
        "64x512 and 64x2048.",
        backend="cpu",
    ),
    Bench(
        "device_check",
        "The prepared run on a GPU: parity with the CPU, speed, train-step memory",
        ("--out", "benchmarks/out/device_check"),
        ("--quick", "--out", "benchmarks/out/device_check"),
        "`base` logits on the GPU (float32, bfloat16) against the same parameters on the "
        "host CPU; cuDNN vs XLA attention; `tiny` gradients GPU vs CPU; forward at 64x2048 "
        "and 64x384 against the Hugging Face PyTorch SegFormer on the same GPU; the bf16 + "
        "remat train step of configs/kitti.py:base at batch 32, STR then full width, with "
        "its memory per sample (target <= 2.5 GB at 64x2048).",
        "Paper: 37 ms per scan at 64x2048 on a GPU.",
        backend="gpu",
    ),
    Bench(
        "train_throughput",
        "Train-step throughput and the training loop's overhead",
        (),
        ("--variant", "tiny", "--steps", "2", "--loop-steps", "2", "--rounds", "1"),
        "The real jitted train step (AdamW, all losses, main + aux heads) on the device "
        "present: scans/s and the compiled step's memory per sample, full 64x2048 vs STR "
        "64x384. Then `train.run_steps` (data, transfer, metrics, logging, checkpoints on "
        "their cadence) against the same compiled step alone, at demo and kitti:test scale. "
        "Target: the loop within 3% of the step alone.",
    ),
    Bench(
        "peers",
        "FIDNet and CENet against their PyTorch originals (CPU)",
        (),
        ("--sizes", "64x512", "--reps", "1"),
        "Our Flax FIDNet / CENet with the originals' weights (convert.convert_peer) against "
        "CENet's unmodified Fid.py / ResNet.py in torch, same threads: forward (eval) and "
        "forward+backward (train mode, CE of the main and auxiliary heads). Target: ours >= "
        "the original.",
        "Paper Table 1: FIDNet 6.1M, CENet 6.8M parameters.",
        backend="cpu",
    ),
    Bench(
        "training_parity",
        "Training parity: our step against CENet's trainer, step for step (CPU)",
        (),
        ("--networks", "cenet"),
        "Where an original trainer exists, CENet's own trainer.py (its network, class weights, "
        "every head's loss, SGD and "
        "schedule from senet-512.yml, float32 on the CPU) against our jitted train step "
        "(configs/kitti_cenet.py / kitti_fidnet.py) for 10 steps from the trainer's random "
        "initialisation, on 32x32 crops of the shared real scans, batch 2: the worst "
        "relative difference of a step's loss, of a head's term, of a parameter tensor and "
        "of a BatchNorm statistic after the last step, beside the same trainer's own spread "
        "when its start changes by 1e-6 (its trajectory is chaotic at senet-512.yml's rates, "
        "so both run them x 1/1000), and the time per training step of each. The worst "
        "parameter tensors are BatchNorm shifts, whose gradient is mostly cancellation (a "
        "shift followed by a convolution and another BatchNorm): the trainer's own spread "
        "is as large there. RangeFormer's encoder + semantic head (test variant) against "
        "Hugging Face's SegFormer of the same configuration trained by our recipe in "
        "PyTorch (AdamW, OneCycleLR, clipping, weighted CE + 1.5 x Berman's Lovász) at "
        "configs/kitti.py's rates; parameters the trained function does not see (key "
        "biases, the head's linear biases before its BatchNorm) left out. Where no original "
        "exists (REM, dice and boundary on five heads, panoptic losses), "
        "tests/test_training_parity.py checks the whole loss's gradient against float64 "
        "central differences. The classics' recipes the same way: configs/kitti_rangenet.py "
        "against lidar-bonnetal's trainer.py (one trainer for its four arch configs, run on "
        "SqueezeSeg, which has no BatchNorm) and configs/kitti_salsanext.py against "
        "SalsaNext's (weighted CE + Lovász, its BatchNorms), unmodified, loaded from "
        "../shared/reference/peers (benchmarks/classics_parity.py), with dropout 0 on both "
        "sides, learning rates x 1/1000, warmupLR over 3-step epochs; their class weights, "
        "computed from semantic-kitti.yaml's content by the trainer and by us, compared "
        "bit for bit. It cannot show full-length training or its final mIoU.",
        "Paper Table 1 (full training): CENet w/ STR 65.8, FIDNet w/ STR 60.1 test mIoU.",
        backend="cpu",
    ),
    Bench(
        "released_parity",
        "Released CENet / FIDNet models against CENet's inference (CPU)",
        (),
        ("--networks", "fidnet"),
        "A checkpoint written by CENet's trainer.py (random weights, BatchNorm statistics "
        "calibrated on the scans, numpy scalars in its info) made a workdir by "
        "`launch.py --mode=import` (configs/released.py) and labelled by our predict mode, "
        "against CENet's unmodified user.py (parser.py, laserscan.py, ResNet.py / Fid.py, "
        "KNN.py) on the three shared scans at 64x512: points whose labels differ, under "
        "the peers' kNN rule (`inference.knn_rule = \"peer\"`, the workdir's) and ours. "
        '"fixed": CENet\'s laserscan.py with its mask `proj_idx > 0` read as `>= 0`; as is, '
        "it zeroes the input pixel won by a scan's first point (tests/test_released.py). "
        "Our eval's mIoU is printed beside CENet's labels scored by the same metric. Our rule "
        "differs by design (postprocess.py): a point that won its pixel keeps the pixel's "
        "label, the pixel argmax never picks the ignore class, and a vote that ties or is "
        "empty keeps the point's own pixel label; with a random network's many tied votes "
        "that changes 12% of points.",
        backend="cpu",
    ),
    Bench(
        "classics_parity",
        "RangeNet++, SqueezeSeg / V2 and SalsaNext against their originals (CPU)",
        (),
        ("--networks", "squeezeseg", "--released"),
        "Our Flax networks (models/rangenet.py, squeezeseg.py, salsanext.py) against "
        "lidar-bonnetal's and SalsaNext's unmodified PyTorch modules on crops of the shared "
        "scans (random weights, BatchNorm calibrated on the inputs): the largest difference "
        "of the class probabilities in eval and train mode. Then released-model directories "
        "written by their own save code, imported by `launch.py --mode=import` "
        "(configs/released.py) and labelled by our predict mode, against their unmodified "
        "user.py with kNN: points whose labels differ (their laserscan.py's `proj_idx > 0` "
        "mask read as `>= 0`, as for CENet).",
        "Robo3D's SemanticKITTI-C table ranks these range-view networks; no framework before "
        "ran them with CENet, FIDNet and RangeFormer through one evaluator.",
        backend="cpu",
    ),
    Bench(
        "ablation",
        "RangeAug and RangePost on every network, demo scale",
        (),
        ("--steps", "5", "--networks", "fidnet,squeezeseg"),
        "A small-scale reproduction of the paper's augmentation and post-processing "
        "ablations, labelled as such: the tiny RangeFormer, FIDNet and CENet and the classics "
        "(RangeNet++'s DarkNet21, SqueezeSeg, SqueezeSegV2, SalsaNext; DarkNet53 left out "
        "for its cost on this machine) trained on the synthetic demo scenes with and without "
        "RangeAug, each scored with and without RangePost (3 sub-clouds), kNN in all, by the "
        "one evaluator. The plot: ![ablation](docs/ablation.png)",
        "Paper (ablations, SemanticKITTI val): RangeAug and RangePost each help all three "
        "networks.",
    ),
    Bench(
        "robustness",
        "Robustness: RangeAug and corruption augmentation under Robo3D's corruptions, demo scale",
        ("--steps", "80"),
        ("--seeds", "0", "--steps", "5", "--networks", "squeezeseg"),
        "The paper's claim that RangeAug increases robustness (§3.2), at demo scale and "
        "labelled as such: the tiny RangeFormer on the synthetic demo scenes trained without "
        "RangeAug, with it, and with it plus Robo3D corruptions as augmentation "
        "(data.corruptions), 3 seeds each, then scored by --mode=robustness's evaluation "
        "(all 8 corruptions generated on the fly); then every other network trained the "
        "RangeAug way once, scored the same way (Robo3D's table of range-view networks, at "
        "demo scale). The recorded run is reduced to 80 steps for this shared 2-core "
        "machine; the full run is `python benchmarks/robustness.py` (270 steps). The "
        "paper-scale check needs SemanticKITTI-C and a GPU. `train s` is wall time and "
        "includes the time the run's processes were paused by other work on this shared "
        "machine: not a speed figure.",
        "Paper: RangeAug increases accuracy and robustness (§3.2; robustness not measured). "
        "Robo3D (SemanticKITTI-C): MinkUNet-18 mCE 100 %, mRR 81.9 %.",
    ),
    Bench(
        "loader",
        "The training loader from a bucket with a remote store's latency",
        (),
        ("--batches", "3", "--settings", "0x1,1x1", "--no-loop"),
        "The training pipeline of configs/kitti.py:test (read, CommonAug + RangeAug, "
        "projection, batch 2) on the shared real scans, from local disk and from a GCS "
        "emulator and moto's S3 server on 127.0.0.1 behind a proxy that holds every request "
        "20 ms (a cloud store's latency): scans/s with 0, 1 and 2 grain worker processes and "
        "1 or 4 reading threads each; then the train loop against its compiled step alone "
        "with the data on local disk and in the delayed bucket (data.read_threads' default "
        "-1: 1 thread locally, 4 for a bucket). On this 2-core machine the workers share "
        "the cores with the main process.",
        "",
    ),
    Bench(
        "storage",
        "Reading scans through the path layer: local disk and object stores on loopback",
        ("--reps", "30"),
        ("--reps", "3"),
        "The scan reader (`semantic_kitti.read_scan`, through `data/storage.py`) against a "
        "bare np.fromfile of the same real scans; then the same scans read from a GCS "
        "emulator and moto's S3 server on 127.0.0.1 (no injected latency: the loopback "
        "servers' own cost). Target: local reads within 5% of np.fromfile in CPU time "
        "(the wall time of a shared machine counts the waits for a core).",
    ),
)
BY_NAME = {b.name: b for b in BENCHES}


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(re.search(r"MemTotal:\s+(\d+)", pathlib.Path("/proc/meminfo").read_text())[1])
        mem = f", {kb / 2**20:.0f} GiB RAM"
    except (OSError, TypeError):
        pass
    try:
        import jax

        d = jax.devices()
        dev = f"jax {jax.__version__}, devices: {d[0].device_kind} x{len(d)}"
    except Exception as e:  # noqa: BLE001 - report, do not fail the report
        dev = f"jax unavailable ({e})"
    return f"{cpu}, {os.cpu_count()} cores{mem}; Python {platform.python_version()}; {dev}"


def _backend() -> str:
    try:
        import jax

        return jax.default_backend()
    except Exception as e:  # noqa: BLE001 - no jax: no GPU section
        return f"unavailable ({e})"


def reference_ms() -> float:
    """A fixed numpy workload (sort 4M float32 + 1024^3 matmul), median of 3 after a
    warm-up run, in ms: the machine's speed when a section ran (shared hosts vary by 2x or
    more)."""
    import numpy as np

    rng = np.random.default_rng(0)
    a = rng.random(4_000_000, dtype=np.float32)
    m = rng.random((1024, 1024), dtype=np.float32)

    def workload():
        np.sort(a)
        return m @ m

    return common.timed(workload, 3).wall * 1e3


def _load() -> str:
    try:
        return " ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


_NOISE = re.compile(r"^(W\d{4} |I\d{4} |WARNING:|.*Warning: |\s+warnings\.warn)")


def run(bench: Bench, quick: bool, timeout: int, args=None) -> tuple[str, bool]:
    """Run one script (with ``args`` instead of its registered ones when given); (its
    BENCHMARKS.md section, whether it succeeded)."""
    if args is None:
        args = bench.quick_args if quick else bench.args
    script = bench.name.removesuffix("_default_malloc")
    python = interpreter(bench)
    assert python is not None, f"{bench.name}: no interpreter (checked by main)"
    cmd = [python, f"benchmarks/{script}.py", *args]
    shown = shlex.join(
        ["python" if python == sys.executable else os.path.relpath(python, REPO), *cmd[1:]]
    )
    print(f"== {bench.name}: {shown}", flush=True)
    ref0 = reference_ms()
    load0, t0 = _load(), time.time()
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
        out, err, status = proc.stdout, proc.stderr, proc.returncode
    except subprocess.TimeoutExpired as e:
        decode = lambda b: b.decode() if isinstance(b, bytes) else (b or "")
        out, err, status = decode(e.stdout), decode(e.stderr), f"timeout after {timeout} s"
    wall = time.time() - t0
    ok = status == 0
    # Records name files relative to the repository, never by this machine's paths.
    out, err = (s.replace(str(REPO) + os.sep, "") for s in (out, err))
    lines = [ln for ln in out.splitlines() if not _NOISE.match(ln)]
    print("\n".join(lines[-12:]), flush=True)
    body = [
        f"<!-- bench:{bench.name} -->",
        f"## {bench.title}",
        "",
        bench.about,
        "",
        f"`{shown}`: {'ok' if ok else f'FAILED ({status})'}; ran "
        f"{datetime.datetime.now():%Y-%m-%d %H:%M}, {wall:.0f} s, load average before "
        f"{load0}, after {_load()}; machine reference {ref0:.0f} ms before, "
        f"{reference_ms():.0f} ms after (numpy sort of 4M + 1024^3 matmul; lower is faster).",
        "",
    ]
    if bench.paper:
        body += [bench.paper, ""]
    body += ["```text", *lines, "```"]
    if not ok:
        tail = [ln for ln in err.splitlines() if not _NOISE.match(ln)][-15:]
        body += ["", "stderr (last lines):", "", "```text", *tail, "```"]
    body += [f"<!-- /bench:{bench.name} -->", ""]
    return "\n".join(body), ok


HEADER = """# Benchmarks

Regenerated by `python -m benchmarks` (benchmarks/run_all.py); do not edit by hand: each
section is the verbatim output of one script, with the peer measured in the same run.
Machine: {machine}.
Absolute times depend on the machine's load (shown per section); ratios are measured in
the same process and are the meaningful part. GPU figures appear here only when the
scripts ran on a GPU, except `gpu_memory`, which compiles for one without it.
"""


MANUAL = "<!-- manual: kept as is by run_all -->"


def _manual(text: str) -> str:
    """The hand-written tail of BENCHMARKS.md (runs that are not scripts), kept verbatim."""
    i = text.find(MANUAL)
    return text[i:] if i >= 0 else ""


def _sections(text: str) -> dict[str, str]:
    pat = re.compile(r"<!-- bench:(\w+) -->.*?<!-- /bench:\1 -->\n?", re.S)
    return {m[1]: m[0].rstrip("\n") + "\n" for m in pat.finditer(text)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="comma-separated names (see --list)")
    ap.add_argument("--quick", action="store_true", help="smaller settings (smoke run)")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument("--timeout", type=int, default=3600, help="seconds per script")
    ap.add_argument(
        "--script-args",
        default=None,
        help="arguments for the one script of --only instead of its registered ones",
    )
    args = ap.parse_args(argv)
    if args.list:
        for b in BENCHES:
            print(f"{b.name:28s} {b.title}")
        return 0
    names = [n for n in args.only.split(",") if n] or [b.name for b in BENCHES]
    unknown = [n for n in names if n not in BY_NAME]
    if unknown:
        ap.error(f"unknown benchmark(s) {unknown}; known: {list(BY_NAME)}")
    script_args = None if args.script_args is None else tuple(shlex.split(args.script_args))
    if script_args is not None and len(names) != 1:
        ap.error("--script-args needs exactly one benchmark in --only")
    out = pathlib.Path(args.out)
    new, failed = {}, []
    for n in names:
        want = BY_NAME[n].backend
        if want is not None and _backend() != want:
            print(f"== {n}: skipped, section kept: runs on {want} (jax: {_backend()})", flush=True)
            continue
        if interpreter(BY_NAME[n]) is None:
            env, default = BY_NAME[n].python
            print(f"== {n}: skipped, section kept: no {default} and ${env} is unset", flush=True)
            continue
        new[n], ok = run(BY_NAME[n], args.quick, args.timeout, script_args)
        if not ok:
            failed.append(n)
    # Read only now: a run takes up to an hour, and the report may have changed meanwhile
    # (another section regenerated, the manual part edited); only our sections replace.
    previous = out.read_text() if out.exists() else ""
    old = _sections(previous)
    merged = [new.get(b.name) or old.get(b.name) for b in BENCHES]
    text = HEADER.format(machine=machine()) + "\n" + "\n".join(s for s in merged if s)
    if _manual(previous):
        text += "\n" + _manual(previous)
    tmp = out.with_suffix(".md.tmp")
    tmp.write_text(text)
    tmp.replace(out)  # never leave a half-written report
    print(f"wrote {out} ({len(new)} section(s) regenerated; failed: {failed or 'none'})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
