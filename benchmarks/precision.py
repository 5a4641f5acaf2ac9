"""The bfloat16_matmul compute policy against float32: whole training runs, and a trained
model's logits on the real scans.

    python benchmarks/precision.py            # the demo under both policies (~20 min, 2 cores)
    python benchmarks/precision.py --real     # and configs/kitti.py:tiny under both (~45 min more)

Each run is `train.train_and_evaluate` of one config, seed and step count with
`model.dtype` = float32 and = bfloat16_matmul (rangeformer_jax/models/options.py), in
fresh workdirs under benchmarks/out/precision/: its wall time (data generation, compile,
training, final validation) and its final validation point mIoU (the evaluator's, what
--mode=eval prints). Then the float32-trained demo model's logits on the shared
SemanticKITTI sample scans under both policies (the Predictor's `dtype` option): max
|difference| over max |logit| per scan, and the share of pixels whose class agrees.

Targets: logits within 2e-2 relative; mIoU within 1 point of float32; the demo's wall time
down by >= 25%. The speed depends on the CPU: without bfloat16 dot instructions XLA
emulates bf16 products, and the policy is slower (`cpu_auto` then picks float32).
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import time

import jax
import numpy as np

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/precision.py`
    import common

from configs import demo, kitti
from rangeformer_jax import inference, train
from rangeformer_jax.data import semantic_kitti
from rangeformer_jax.models import options

POLICIES = ("float32", "bfloat16_matmul")
OUT = common.OUT_DIR / "precision"


def run(name: str, config, policy: str) -> dict:
    """Train `config` under `policy` in a fresh workdir; wall time and final mIoU."""
    workdir = OUT / f"{name}_{policy}"
    shutil.rmtree(workdir, ignore_errors=True)
    config.model.dtype = policy
    config.train.progress_bar = False
    workdir.mkdir(parents=True)
    t0 = time.perf_counter()
    # The run's own printout (its validation table) goes to its workdir, not this report.
    with open(workdir / "stdout.txt", "w") as f, contextlib.redirect_stdout(f):
        final = train.train_and_evaluate(config, workdir)
    return {"wall": time.perf_counter() - t0, "miou": final["point_miou"], "workdir": workdir}


def compare_runs(key: str, name: str, get_config, wall_target: float | None) -> dict:
    """Both policies of one config (workdirs OUT/<key>_<policy>); prints the rows and the
    targets."""
    runs = {p: run(key, get_config(), p) for p in POLICIES}
    a, b = runs["float32"], runs["bfloat16_matmul"]
    print(f"\n== {name}: same config, seed and steps ==")
    print("| model.dtype | wall time | final point mIoU |\n|---|---|---|")
    for p, r in runs.items():
        print(f"| {p} | {r['wall'] / 60:.1f} min | {100 * r['miou']:.1f}% |")
    gap = 100 * abs(b["miou"] - a["miou"])
    print(f"target: mIoU within 1 point of float32: {common.verdict(gap <= 1)} ({gap:.2f} points)")
    if wall_target is not None:
        cut = 1 - b["wall"] / a["wall"]
        ok = common.verdict(cut >= wall_target)
        print(f"target: wall time down by >= {wall_target:.0%}: {ok} ({cut:+.0%})")
    return runs


def logits_check(workdir) -> None:
    """The float32-trained model's logits on the real sample scans under both policies."""
    predictor = inference.Predictor.from_workdir(workdir, num_sub=1, postprocess="none")
    root = common.kitti_root() / "sequences" / "00" / "velodyne"
    scans = sorted(root.glob("*.bin"))
    print(f"\n== logits of the float32-trained demo model on {len(scans)} real scans ==")
    print("| scan | max abs diff / max abs logit | pixels whose class agrees |\n|---|---|---|")
    worst = 0.0
    for path in scans:
        record = predictor.rasterize(semantic_kitti.read_scan(path), predictor.options())[0]
        images = np.asarray(record.range_image)
        a, b = (predictor.forward(images, images.shape[0], p)["logits"] for p in POLICIES)
        valid = np.asarray(record.range_image)[..., 5] > 0  # pixels holding a point
        rel = float(np.max(np.abs(a - b)) / np.max(np.abs(a)))
        agree = float(np.mean((a.argmax(-1) == b.argmax(-1))[valid]))
        worst = max(worst, rel)
        print(f"| {path.name} | {rel:.4f} | {agree:.2%} |")
    ok = common.verdict(worst <= 2e-2)
    print(f"target: logits within 2e-2 relative of float32: {ok} (worst {worst:.4f})")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real", action="store_true", help="also configs/kitti.py:tiny, twice")
    a = ap.parse_args(argv)
    print(
        f"jax {jax.__version__}, {jax.devices()[0].platform}; bf16 dot instructions in "
        f"/proc/cpuinfo: {'yes' if options.cpu_has_bf16_dot() else 'no'}"
        f" (cpu_auto = {options.resolve_policy('cpu_auto')})"
    )
    runs = compare_runs("demo", "demo (configs/demo.py)", demo.get_config, 0.25)
    logits_check(runs["float32"]["workdir"])
    if a.real:
        tiny = lambda: kitti.get_config("tiny")
        compare_runs("kitti_tiny", "real scans (configs/kitti.py:tiny)", tiny, None)


if __name__ == "__main__":
    main()
