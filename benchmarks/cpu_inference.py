"""CPU inference side by side: our jitted forward as a plain jax.jit compiles it, the same
under XLA's CPU library fusions, and the ONNX export in onnxruntime, on the same inputs,
against the Hugging Face PyTorch SegFormer of the `model` section measured in the same
run; then the CPU default that the numbers choose.

    python benchmarks/cpu_inference.py            # tiny and base at 64x512 and 64x2048
    python benchmarks/cpu_inference.py --quick    # 64x512 only, one round of one call
    python benchmarks/cpu_inference.py --variants tiny --sizes 64x256 --quick  # smoke run

Backends (`models/options.py` CPU_FUSIONS = the Predictor's `inference.cpu_fusion`, and
`inference.backend`):

  xla          the forward as a plain jax.jit compiles it (the default before this script)
  xnnpack      + XNNPACK fusions of dots, elementwise and reduce ops, greedy graph fusion
  ynnpack      + YNNPACK fusions of dots, elementwise and reduce ops
  onednn       + oneDNN fusions of dots, elementwise and reduce ops
  onnxruntime  the float32 ONNX export (export.onnx_model, dynamic batch) in onnxruntime's
               CPU provider (inference.backend = "onnxruntime"; the onnx extra)
  peer         transformers' SegformerForSemanticSegmentation with the `base`
               configuration (benchmarks/model.py: HFPeer), torch on the CPU: base only

Each backend runs in its own process (`--worker NAME`), one after the other, so a crash
(oneDNN's dies with SIGILL on CPUs without AVX-512) is reported, not fatal, and no
backend's threads or caches touch another's timings; that sequence runs `--rounds` times,
every other round in reverse order, so that a drift of the host's speed over the minutes
of a run (a VM's neighbours: this host's own load average does not show them) does not
favour the backends that happen to run early. Every process builds the same
inputs: the shared real scan sequences/00/velodyne/000000.bin rasterized at 64xW as the
Predictor does (one view, batch 1), random weights from seed 0, float32 compute (what
`cpu_auto` is on a CPU without bfloat16 dot instructions; the bf16 policy is the `model`
section's). Ours is the whole network (REM + encoder + head) on the 6-channel image; the
peer is encoder + head on a 128-channel embedding (it has no REM, about 0.5% of the
FLOPs), so the ratio against it is conservative for us. Times are medians of all the
calls of every round (`--reps` per round, each process after a warm-up call: the rule of
benchmarks/common.py); "compile s" is jit compilation, or ONNX
conversion plus session creation. Outputs are the logits against xla's, as
`export.onnx_difference` measures them (max |diff| / max(1, max |xla|)); "same program"
says whether the compiled HLO equals xla's.

The CPU default: the fastest backend (geometric mean over every measured variant and
size of its speed-up over xla) whose outputs stay within 1e-5 of xla's everywhere, if it
beats xla by more than this run's noise: the largest time difference between xla and a
backend that compiled the very same program (xnnpack, on this jaxlib); else xla.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import time

import numpy as np

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/cpu_inference.py`
    import common

XLA_BACKENDS = ("xla", "xnnpack", "ynnpack", "onednn")
BACKENDS = (*XLA_BACKENDS, "onnxruntime")
PEER = "peer"
CLASSES = 20
SCAN = ("sequences", "00", "velodyne", "000000.bin")
OUT = common.OUT_DIR / "cpu_inference"
TOLERANCE = 1e-5  # outputs a CPU default may differ from xla's by
TARGET_SIZES = ((64, 512), (64, 2048))  # the target's sizes, as the issue of the peer sets


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variants", default="tiny,base")
    ap.add_argument("--sizes", default=None, help="HxW,... (default 64x512,64x2048)")
    ap.add_argument("--reps", type=int, default=None, help="timed calls a round (default 2)")
    ap.add_argument("--rounds", type=int, default=None, help="runs of every backend (default 2)")
    ap.add_argument("--quick", action="store_true", help="64x512 only, 1 round of 1 call")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--no-peer", action="store_true", help="skip the PyTorch peer")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="CPU threads (all)")
    ap.add_argument("--data", default=str(common.kitti_root()))
    ap.add_argument("--timeout", type=int, default=3000, help="seconds per backend process")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    sizes = args.sizes or ("64x512" if args.quick else "64x512,64x2048")
    args.size_list = [tuple(int(v) for v in s.split("x")) for s in sizes.split(",")]
    args.variant_list = args.variants.split(",")
    args.backend_list = args.backends.split(",")
    args.reps = args.reps or (1 if args.quick else 2)
    args.rounds = args.rounds or (1 if args.quick else 2)
    bad = sorted(set(args.backend_list) - set(BACKENDS))
    if bad:
        ap.error(f"unknown backend(s) {bad}; choose from {BACKENDS}")
    return args


# ----------------------------------------------------------------------------- workers


def _emit(record: dict) -> None:
    print("RESULT " + json.dumps(record), flush=True)


def _setup(variant: str, size, data: str):
    """(model, variables, images [1, H, W, 6]) every process builds identically."""
    import jax

    from configs import kitti
    from rangeformer_jax import inference, models
    from rangeformer_jax.data import semantic_kitti

    cfg = kitti.get_config(f"variant={variant}")
    cfg.model.dtype = "float32"
    cfg.data.height, cfg.data.width, cfg.data.str_views = *size, 1
    model = models.build(cfg.model)
    # Parameter shapes do not depend on the image size: initialise at a small one.
    v = models.init_variables(model, jax.random.PRNGKey(0), jax.random.PRNGKey(1), (1, 64, 64, 6))
    points = semantic_kitti.read_scan(pathlib.Path(data).joinpath(*SCAN))
    pred = inference.Predictor(model, None, None, cfg, num_sub=1, tta_votes=1, fit_check="off")
    images = np.asarray(pred.rasterize(points, pred.options())[0].range_image, np.float32)
    return model, v, images


def program_digest(compiled) -> str:
    """The compiled HLO with names, numbering and source metadata taken out: equal for
    two compilations of the same program."""
    import hashlib

    text = re.sub(
        r"metadata=\{[^}]*\}|, stack_frame_id=\d+|stack_frame_id=\d+", "", compiled.as_text()
    )
    lines = [ln for ln in text.splitlines() if not re.match(r"^\d+ [{\"]", ln)]
    text = re.sub(r"(%[\w-]+)(\.\d+)+", r"\1", "\n".join(lines))
    return hashlib.sha1(re.sub(r"\.\d+ = ", " = ", text).encode()).hexdigest()[:12]


def _save(name: str, variant: str, size, logits) -> str:
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{name}_{variant}_{size[0]}x{size[1]}.npy"
    np.save(path, np.asarray(logits, np.float32))
    return str(path)


def _calls(fn, args) -> tuple[list[float], object]:
    """(ms of each of `args.reps` timed calls of `fn` after a warm-up one, the last call's
    result): common.timed's calls, kept one by one so that rounds pool them."""
    fn()  # warm-up: allocator, caches, lazy initialisation
    times, result = [], None
    for _ in range(args.reps):
        t = common.timed(fn, 1, warmup=0)
        times.append(t.wall * 1e3)
        result = t.result
    return times, result


def _time_xla(name: str, variant: str, size, args) -> dict:
    import jax

    from rangeformer_jax import models

    model, v, images = _setup(variant, size, args.data)
    p, bs = v["params"], v["batch_stats"]
    t0 = time.perf_counter()
    compiled = models.make_forward(model, name).lower(p, bs, images).compile()
    compile_s = time.perf_counter() - t0
    times, out = _calls(lambda: jax.block_until_ready(compiled(p, bs, images)["logits"]), args)
    return {"times_ms": times, "compile_s": compile_s, "program": program_digest(compiled),
            "logits": _save(name, variant, size, out)}  # fmt: skip


def _time_onnx(name: str, variant: str, size, args) -> dict:
    from rangeformer_jax import export

    model, v, images = _setup(variant, size, args.data)
    t0 = time.perf_counter()
    proto = export.onnx_model(model, v["params"], v["batch_stats"], images.shape[1:])
    session = export.onnx_session(proto, args.threads)
    compile_s = time.perf_counter() - t0
    times, out = _calls(lambda: export.run_onnx(session, images)["logits"], args)
    return {"times_ms": times, "compile_s": compile_s,
            "logits": _save(name, variant, size, out)}  # fmt: skip


def model_worker(args) -> None:
    """Every variant and size under backend `args.worker`, one RESULT line each."""
    timer = _time_onnx if args.worker == "onnxruntime" else _time_xla
    for variant in args.variant_list:
        for size in args.size_list:
            r = timer(args.worker, variant, size, args)
            _emit({"backend": args.worker, "variant": variant, "size": size, **r})


def peer_worker(args) -> None:
    try:
        from benchmarks import model as bench_model
    except ModuleNotFoundError:
        import model as bench_model

    hf = bench_model.HFPeer(CLASSES, args.threads)
    for size in args.size_list:
        e = np.asarray(bench_model.embedding(size))
        times, _ = _calls(hf.forward_fn(e), args)
        _emit({"backend": PEER, "variant": "base", "size": size, "times_ms": times})


# ----------------------------------------------------------------------------- the run


def run_backend(name: str, args) -> tuple[list[dict], str | None]:
    """One backend's process: (its records, None) or (what it got, why it failed)."""
    cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), "--worker", name,
           "--variants", ",".join(args.variant_list), "--reps", str(args.reps),
           "--sizes", ",".join(f"{h}x{w}" for h, w in args.size_list),
           "--threads", str(args.threads), "--data", args.data]  # fmt: skip
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")  # a CPU benchmark: no accelerator plugin probing
    # XLA's intra-op threads as benchmarks/model.py sets them (before jax starts there).
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=true "
                        f"intra_op_parallelism_threads={args.threads}").strip()  # fmt: skip
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout, env=env)
        out, err, rc = proc.stdout, proc.stderr, proc.returncode
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        err, rc = "", f"timeout after {args.timeout} s"
    records = [json.loads(ln[7:]) for ln in out.splitlines() if ln.startswith("RESULT ")]
    for r in records:
        r["size"] = tuple(r["size"])
    if rc == 0:
        return records, None
    if isinstance(rc, int) and rc < 0:
        why = f"killed by {signal.Signals(-rc).name}"
    else:
        why = rc if isinstance(rc, str) else f"exit status {rc}"
    # Where a crash was (the "PC:" line of XLA's crash report), else the last line of its
    # own (not an XLA log line, a traceback's indented one or a symbolizer address).
    lines = [ln.strip() for ln in err.splitlines() if ln.strip() and not ln[:1].isspace()]
    pc = [ln for ln in lines if ln.startswith("PC: ")]
    noise = r"^[EWI]\d{4} |^\*\*\*|^Fatal Python|^https?://"
    last = pc or [ln for ln in lines if not re.match(noise, ln)]
    return records, why + (f" at: {last[-1][:160]}" if last else "")


def _cells(args):
    return [(v, s) for v in args.variant_list for s in args.size_list]


def time_table(res: dict, failed: dict, args) -> None:
    names = [b for b in args.backend_list if b in res or b in failed]
    print(f"\n== forward ms, batch 1 (speed-up over xla); {args.threads} threads ==")
    head = f"{'model':>5} {'size':>8} | " + " | ".join(f"{n:>17}" for n in names)
    print(head + (f" | {'HF peer':>8} {'peer/xla':>9}" if PEER in res else ""))
    for variant, size in _cells(args):
        base = res.get("xla", {}).get((variant, size))
        cells = []
        for n in names:
            r = res.get(n, {}).get((variant, size))
            if r is None:
                cells.append(f"{'failed' if n in failed else '-':>17}")
            else:
                x = f"({base['ms'] / r['ms']:.2f}x)" if base else ""
                cells.append(f"{r['ms']:9.0f} {x:>7}")
        line = f"{variant:>5} {size[0]}x{size[1]:<5} | " + " | ".join(cells)
        peer = res.get(PEER, {}).get(("base", size)) if variant == "base" else None
        if PEER in res:
            line += (
                f" | {peer['ms']:8.0f} {peer['ms'] / base['ms']:8.2f}x" if peer and base else " |"
            )
        print(line)
    for n, why in failed.items():
        print(f"{n}: failed ({why})")


def detail_table(res: dict, args) -> dict:
    """Outputs against xla's, same program, compile times; {backend: worst difference}."""
    from rangeformer_jax import export

    print("\n== outputs against xla (max |diff| / max(1, max |xla|)); same program; compile s ==")
    worst = {}
    for n in [b for b in args.backend_list if b in res]:
        diffs, same, comp = [], [], []
        for cell in _cells(args):
            r, base = res[n].get(cell), res.get("xla", {}).get(cell)
            if r is None or base is None:
                continue
            got, want = np.load(r["logits"]), np.load(base["logits"])
            diffs.append(export.onnx_difference({"logits": got}, {"logits": want}))
            same.append(r.get("program") == base.get("program") if "program" in r else None)
            comp.append(r["compile_s"])
        if not diffs:
            continue
        worst[n] = max(diffs)
        prog = "n/a" if same[0] is None else ("yes" if all(same) else "no")
        print(f"{n:>12}: outputs {worst[n]:.1e}, same program as xla: {prog:>3}, "
              f"compile {min(comp):.1f}-{max(comp):.1f} s")  # fmt: skip
    return worst


def _same_program(res: dict, name: str, cells) -> bool:
    """Whether `name` compiled xla's program at every cell (then any time difference
    between them is this run's noise)."""
    progs = [(res[name].get(c, {}).get("program"), res["xla"].get(c, {}).get("program"))
             for c in cells]  # fmt: skip
    return all(a is not None and a == b for a, b in progs)


def choose_default(res: dict, worst: dict, args) -> str | None:
    """The fastest backend within TOLERANCE of xla everywhere (geomean speed-up over xla
    across the cells), when it beats xla by more than this run's noise: the largest time
    difference between xla and a backend that compiled the same program; else xla."""
    cells = _cells(args)
    if "xla" not in worst or not all(c in res["xla"] for c in cells):
        print("chosen CPU default: none (xla did not run everywhere)")
        return None
    scores, same = {}, []
    for n, d in worst.items():
        if d <= TOLERANCE and all(c in res[n] for c in cells):
            ratios = [res["xla"][c]["ms"] / res[n][c]["ms"] for c in cells]
            if n != "xla" and _same_program(res, n, cells):
                same.append(n)
                off = np.expm1(max(abs(np.log(r)) for r in ratios))
                print(f"{n} compiled xla's program everywhere: its times differ from xla's "
                      f"by noise alone (up to {off:.0%}); not a candidate")  # fmt: skip
                continue
            scores[n] = float(np.exp(np.mean(np.log(ratios))))
    noise = max([0.0] + [abs(np.log(res["xla"][c]["ms"] / res[n][c]["ms"]))
                         for n in same for c in cells])  # fmt: skip
    ranked = ", ".join(f"{n} {s:.2f}x" for n, s in sorted(scores.items(), key=lambda kv: -kv[1]))
    print(f"\ngeomean speed-up over xla, outputs within {TOLERANCE:g}: {ranked}")
    fast = {n: sc for n, sc in scores.items() if n == "xla" or np.log(sc) > noise}
    best = max(fast, key=lambda n: (fast[n], n == "xla"))
    if noise > 0:
        print(f"this run's noise (same program, different times): {np.expm1(noise):.0%}; "
              f"a backend must beat xla by more to be chosen")  # fmt: skip
    from rangeformer_jax.models import options

    now = options.CPU_FUSION_DEFAULT
    if best == now:
        how = "the default already"
    elif best == "onnxruntime":
        how = "to apply: inference.backend = 'onnxruntime' on CPUs (rangeformer_jax/config.py)"
    else:
        how = f"to apply: CPU_FUSION_DEFAULT = {best!r} (rangeformer_jax/models/options.py)"
    print(f"chosen CPU default: {best}; default now: backend xla, cpu_fusion {now!r}; {how}")
    return best


def target_line(res: dict, best: str | None, args) -> None:
    what = "target: the chosen CPU default's base forward >= 2x the HF peer at 64x512 and 64x2048"
    ratios = {}
    for size in TARGET_SIZES:
        ours = res.get(best, {}).get(("base", size)) if best else None
        peer = res.get(PEER, {}).get(("base", size))
        if ours and peer:
            ratios[size] = peer["ms"] / ours["ms"]
    missing = [f"{h}x{w}" for h, w in TARGET_SIZES if (h, w) not in ratios]
    got = ", ".join(f"{h}x{w} {r:.2f}x" for (h, w), r in ratios.items())
    if missing:
        print(f"{what}: not measured at {', '.join(missing)}" + (f" ({got})" if got else ""))
    else:
        print(f"{what}: {common.verdict(min(ratios.values()) >= 2)} ({got}; {best})")


def run_rounds(args) -> tuple[dict, dict]:
    """Every backend (and the peer) `args.rounds` times, every other round in reverse
    order: ({backend: {(variant, size): record with the pooled calls' median "ms"}},
    {backend: why it failed})."""
    res, failed = {}, {}
    peer = not args.no_peer and "base" in args.variant_list
    order = [*args.backend_list, *([PEER] if peer else [])]
    for r in range(args.rounds):
        for name in order if r % 2 == 0 else order[::-1]:
            t0 = time.time()
            records, why = run_backend(name, args)
            for rec in records:
                cell = res.setdefault(name, {}).setdefault((rec["variant"], rec["size"]), rec)
                if cell is not rec:  # a later round: pool its calls
                    cell["times_ms"] += rec["times_ms"]
            if why is not None:
                failed[name] = why
            note = f"; failed: {why}" if why else ""
            print(f"round {r + 1}, {name}: {len(records)} measurement(s) in "
                  f"{time.time() - t0:.0f} s{note}", flush=True)  # fmt: skip
    for cells in res.values():
        for rec in cells.values():
            rec["ms"] = float(np.median(rec["times_ms"]))
    return res, failed


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.worker is not None:
        (peer_worker if args.worker == PEER else model_worker)(args)
        return 0
    sizes = ", ".join(f"{h}x{w}" for h, w in args.size_list)
    print(f"inputs: {'/'.join(SCAN)} rasterized at {sizes}, batch 1, float32, random "
          f"weights; median of {args.rounds} round(s) x {args.reps} call(s)")  # fmt: skip
    res, failed = run_rounds(args)
    time_table(res, failed, args)
    worst = detail_table(res, args)
    best = choose_default(res, worst, args)
    target_line(res, best, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
