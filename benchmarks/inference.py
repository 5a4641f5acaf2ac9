"""Inference latency per scan at 64×2048 with RangePost (3 sub-clouds) + kNN, on CPU,
split into rasterize / forward / post-processing, for the base and tiny models; then kNN
against the peers' unfold-based method (reused from benchmarks/postprocess.py).

    python benchmarks/inference.py [--data DIR] [--repeats 1] [--scans 1]
        [--variants tiny,base] [--width 2048] [--tta 1]

`--data` defaults to `$RANGEFORMER_SHARED_DATA/semantickitti` (`../shared/data` without it).

On a 2-core CPU one 3x64x2048 forward of the tiny model takes about a minute and the
base model several: the defaults time one scan once per model (after a warm-up call).

Weights are random (latency does not depend on them). "forward" is the jitted forward
of the V = 3 stacked sub-cloud images [3, 64, 2048, 6] (compiled once, before timing);
"rasterize" builds the three images and per-point lookups; "post-processing" is the
kNN of the occluded points inside each sub-cloud's image plus the per-point gather.
Each stage's figure is the median over the timed calls (the Predictor's own per-stage
timings), like `benchmarks/common.py`'s timing rule.

Then the same scans on both paths in the same process (`Predictor(path=...)`): the numpy
path's host ms (rasterize + post-processing) and forward ms, against the device path's
host ms (pad, transfer, read back: everything outside the program) and program ms (the
one jitted program, points to labels, on inputs already on the device), each with and
without TTA (`--tta`, votes); and the sequence throughput, scans/s over `--stream` passes
of the scans, with the numpy path one scan after the other and the device path through
`Predictor.stream` (read and transfer of scan k+1 overlapped with scan k), against
1 / program time. Targets: device host ms <= 2 at 64x2048; stream >= 0.95 x 1/program.
The CPU default of `inference.path` is the faster total.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/inference.py`
    import common

import jax

from benchmarks import postprocess as bench_pp  # scan loading and the kNN timing
from configs import kitti
from rangeformer_jax import inference, models
from rangeformer_jax.models import rangeformer


def compute_dtype() -> str:
    """The CPU configs' cpu_auto on CPU (float32, with bfloat16 matmul operands where the CPU has
    bfloat16 dot instructions; XLA's CPU backend upcasts full bfloat16 arithmetic),
    the configs' bfloat16 on an accelerator."""
    return "cpu_auto" if jax.default_backend() == "cpu" else "bfloat16"


def _init(model, h: int, w: int) -> dict:
    # models.init_variables: the one init program per network (its least-optimised compile),
    # shared with every other caller of an equal network; key(0) draws PRNGKey(0)'s values.
    return models.init_variables(model, jax.random.key(0), jax.random.key(1), (1, h, w, 6))


def latency(variant: str, scans, width: int, repeats: int) -> dict:
    cfg = kitti.get_config(variant)
    cfg.model.dtype = compute_dtype()
    cfg.data.width = width
    model = models.build(cfg.model)
    variables = _init(model, cfg.data.height, width)
    pred = inference.Predictor(
        model, variables["params"], variables.get("batch_stats", {}), cfg,
        num_sub=3, postprocess="knn", tta_votes=1,
    )  # fmt: skip
    t = time.perf_counter()
    pred(scans[0][0])  # compile
    compile_s = time.perf_counter() - t
    stages = {"rasterize": [], "forward": [], "postprocess": []}
    for _ in range(repeats):
        for pts, _, _ in scans:
            pred(pts)
            for k, v in pred.last_timing.items():
                stages[k].append(v)
    out = {k: 1e3 * float(np.median(v)) for k, v in stages.items()}
    out["total"] = sum(out.values())
    out["params"] = rangeformer.count_params(variables["params"])
    out["compile_s"] = compile_s
    return out


def paths(variant: str, scans, width: int, repeats: int, votes: int, stream: int) -> list:
    """[(path, host ms, program / forward ms, total ms, scans/s, scans/s x program s,
    compile s, points whose labels differ from the numpy path's (the most of one scan))]
    of both paths on the same predictor and scans."""
    cfg = kitti.get_config(variant)
    cfg.model.dtype = compute_dtype()
    cfg.data.width = width
    model = models.build(cfg.model)
    variables = _init(model, 64, width)
    pred = inference.Predictor(
        model, variables["params"], variables.get("batch_stats", {}), cfg,
        num_sub=3, postprocess="knn", tta_votes=votes, fit_check="off",
    )  # fmt: skip
    pts_list = [s[0] for s in scans]
    both = ("numpy", "device")
    compile_s, first = {}, {}
    for path in both:
        t = time.perf_counter()
        first[path] = pred(pts_list[0], path=path)
        compile_s[path] = time.perf_counter() - t
    differ = int(np.sum(first["numpy"] != first["device"]))
    host, prog, total = ({p: [] for p in both} for _ in range(3))
    # the paths alternate scan by scan, so that both see the same load on the machine
    for _ in range(repeats):
        for pts in pts_list:
            got = {}
            for path in both:
                t = time.perf_counter()
                got[path] = pred(pts, path=path)
                total[path].append(time.perf_counter() - t)
                tm = pred.last_timing
                if path == "numpy":
                    host[path].append(tm["rasterize"] + tm["postprocess"])
                    prog[path].append(tm["forward"])
                else:
                    host[path].append(tm["host"])
                    prog[path].append(program_s(pred, pts))
            differ = max(differ, int(np.sum(got["numpy"] != got["device"])))
    rate = {}
    seq = pts_list * stream
    for path in both:
        t = time.perf_counter()
        if path == "numpy":
            for pts in seq:
                pred(pts, path="numpy")
        else:
            for _ in pred.stream(seq):
                pass
        rate[path] = len(seq) / (time.perf_counter() - t)
    med = lambda v: 1e3 * float(np.median(v))  # noqa: E731
    return [
        (p, med(host[p]), med(prog[p]), med(total[p]), rate[p], rate[p] * med(prog[p]) / 1e3,
         compile_s[p], differ)
        for p in both
    ]  # fmt: skip


def program_s(pred, pts) -> float:
    """Seconds of the device program alone on one scan whose inputs are on the device."""
    opts = pred.options(path="device")
    program = pred.device_program(opts)
    n, padded, ring = pred.device_inputs(pts, None, opts)
    args = jax.device_put((padded, np.int32(n), ring, *pred.device_transforms(opts)))
    jax.block_until_ready(args)
    t = time.perf_counter()
    jax.block_until_ready(program(pred.params, pred.batch_stats, *args))
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(common.kitti_root()))
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--scans", type=int, default=1, help="scans timed per repeat")
    ap.add_argument("--variants", default="tiny,base")
    ap.add_argument("--width", type=int, default=2048)
    ap.add_argument("--knn-repeats", type=int, default=5)
    ap.add_argument("--tta", default="1", help="TTA votes of the path comparison, e.g. 1,11")
    ap.add_argument("--stream", type=int, default=2, help="passes of the scans streamed")
    args = ap.parse_args()
    scans = bench_pp.load_scans(pathlib.Path(args.data))
    n_pts = np.mean([len(s[0]) for s in scans])
    print(
        f"jax {jax.__version__}, {jax.devices()[0].platform}, {len(scans)} scans "
        f"({n_pts:.0f} points), 64x{args.width}, {compute_dtype()}, RangePost 3 + kNN, "
        f"median of {args.repeats * min(args.scans, len(scans))} runs\n"
    )
    print(
        "| model | params | rasterize ms | forward ms | post-processing ms | total ms | compile s |"
    )
    print("|---|---|---|---|---|---|---|")
    for v in args.variants.split(","):
        r = latency(v, scans[: args.scans], args.width, args.repeats)
        cells = [f"{r['params'] / 1e6:.2f}M"] + [
            f"{r[k]:.1f}" for k in ("rasterize", "forward", "postprocess", "total", "compile_s")
        ]
        print(f"| {v} | " + " | ".join(cells) + " |", flush=True)
    print(
        f"\nScan to labels, numpy path against the device program (one jitted program "
        f"from points to labels), RangePost 3 + kNN, 64x{args.width}, "
        f"{len(scans[: args.scans])} scans, stream over {args.stream} passes:\n"
    )
    print(
        "| model | TTA votes | path | host ms | program / forward ms | total ms | "
        "scans/s | scans/s x program s | compile s | points whose labels differ |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for v in args.variants.split(","):
        for votes in (int(x) for x in args.tta.split(",")):
            rows = paths(v, scans[: args.scans], args.width, args.repeats, votes, args.stream)
            for path, host, prog, total, rate, ratio, comp, differ in rows:
                print(
                    f"| {v} | {votes} | {path} | {host:.1f} | {prog:.1f} | {total:.1f} | "
                    f"{rate:.3f} | {ratio:.2f} | {comp:.1f} | {differ} |",
                    flush=True,
                )
            best = min(rows, key=lambda r: r[3])[0]
            print(f"faster total ({v}, {votes} vote(s)): {best} path")
    print()
    # kNN against the peers' unfold method: the existing benchmark's code, same process
    print()
    print(bench_pp.timing(scans, args.knn_repeats))


if __name__ == "__main__":
    main()
