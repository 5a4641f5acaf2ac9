r"""Input-pipeline throughput on the real SemanticKITTI scans (issue 3).

    .venv/bin/python benchmarks/pipeline.py [--root ../shared/data/semantickitti] [--reps 30]

One worker's training records/s (read scans A and B, CommonAug both, rasterize both,
RangeAug, normalise) at 64x2048 and with STR at 64x384 (W=1920, Z=5), through grain
(num_workers=0, batch 1) and as the bare per-record function; evaluation stacking
records/s (all views, with and without RangePost num_sub=3). The peer measured in the
same run is one bare `projection.rasterize` of a full scan at the same size: a training
record costs at least two of them. Target: >= 40 training records/s at 64x2048.
Wall time and this process's CPU time are both printed (the machine may be shared).
The loader tunes the allocator in every process that builds records
(rangeformer_jax.data.allocator); `--allocator default` undoes that for comparison
(set before anything runs, so the peer is measured under the same allocator).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import numpy as np

from rangeformer_jax.data import allocator
from rangeformer_jax.data import pipeline as PL
from rangeformer_jax.data import projection as P
from rangeformer_jax.data import semantic_kitti as sk

ROOT = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data" / "semantickitti"


def _timed(fn, reps: int) -> tuple[float, float]:
    """(wall s, cpu s) per call, after one warm-up call."""
    fn(0)
    w0, c0 = time.perf_counter(), time.process_time()
    for i in range(reps):
        fn(i + 1)
    return (time.perf_counter() - w0) / reps, (time.process_time() - c0) / reps


def _config(root, width, views, num_sub=1):
    d = PL.default_data_config()
    d.root = str(root)
    d.train_split = d.val_split = ("00",)
    d.height, d.width, d.str_views, d.num_sub = 64, width, views, num_sub
    return d


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", default=str(ROOT))
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--allocator", choices=("tuned", "default"), default="tuned")
    args = ap.parse_args()
    if args.allocator == "default":
        os.environ["RANGEFORMER_MALLOC"] = "default"
    tuned = allocator.tune_allocator()
    print(f"allocator: {'tuned (mmap/trim thresholds raised)' if tuned else 'glibc default'}")
    records = sk.scan_index(args.root, ("00",), require_labels=True)
    scans = [sk.load_record(r) for r in records]
    print(f"{len(records)} scans, {[len(s['points']) for s in scans]} points, reps={args.reps}")
    print(f"{'case':58s} {'wall ms':>8s} {'cpu ms':>8s} {'rec/s':>7s} {'x peer':>7s}")

    def row(name, wall, cpu, peer=None):
        ratio = f"{wall / peer:7.2f}" if peer else f"{'':7s}"
        print(f"{name:58s} {wall * 1e3:8.2f} {cpu * 1e3:8.2f} {1 / wall:7.1f} {ratio}")

    for width, views, label in ((2048, 1, "64x2048"), (1920, 5, "STR 64x384 (W=1920, Z=5)")):
        d = _config(args.root, width, views)
        pw, pc = _timed(
            lambda i, w=width: P.rasterize(
                scans[i % 3]["points"], 64, w, labels=scans[i % 3]["semantic"]
            ),
            args.reps,
        )
        row(f"peer: rasterize one scan 64x{width}", pw, pc)
        tr = PL.TrainTransform(d, records, seed=0)
        w, c = _timed(lambda i, tr=tr: tr.example(i % len(records), i // len(records)), args.reps)
        row(f"train record {label} (function)", w, c, pw)
        loader = PL.make_train_loader(d, 1, seed=0, num_workers=0, process=(0, 1))
        w, c = _timed(lambda i, it=loader: next(it), args.reps)
        row(f"train record {label} (grain, 0 workers)", w, c, pw)
        loader = PL.make_train_loader(d, 1, seed=0, num_workers=1, process=(0, 1))
        try:
            for _ in range(3):  # worker start-up and its prefetch buffer
                next(loader)
            w, c = _timed(lambda i, it=loader: next(it), 2 * args.reps)
        finally:
            loader.close()
        row(f"train record {label} (grain, 1 worker process)", w, c, pw)
        if width == 2048:
            worker_rate = 1 / w
        d.augment = False
        tr = PL.TrainTransform(d, records, seed=0)
        w, c = _timed(lambda i, tr=tr: tr.example(i % len(records), 0), args.reps)
        row(f"train record {label} no aug (function)", w, c, pw)

    verdict = "met" if worker_rate >= 40 else "NOT met"
    print(
        f"target: >= 40 training records/s per worker at 64x2048: {verdict} "
        f"({worker_rate:.1f}/s through a grain worker process)"
    )

    for width, views, num_sub in ((2048, 1, 1), (1920, 5, 1), (1920, 5, 3)):
        d = _config(args.root, width, views, num_sub)
        pw, pc = _timed(lambda i, w=width: P.rasterize(scans[i % 3]["points"], 64, w), args.reps)
        ev = PL.EvalTransform(d, records)
        w, c = _timed(lambda i, ev=ev: ev(i % len(records)), max(5, args.reps // 3))
        row(f"eval record W={width} Z={views} num_sub={num_sub}", w, c, pw)
        rec = ev(0)
        pred = np.zeros(rec["label"].shape, np.int32)
        w, c = _timed(lambda i, p=pred, r=rec: PL.points_from_views(p, r), args.reps)
        row(f"  points_from_views V={pred.shape[0]}", w, c)


if __name__ == "__main__":
    main()
