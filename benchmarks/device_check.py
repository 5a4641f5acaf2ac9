"""A GPU check in one run: parity with the host CPU, then speed and memory.

    python benchmarks/device_check.py --out DIR [--budget-s 480]    # ~8 min on an H100
    python benchmarks/device_check.py --quick --out DIR             # CPU smoke run (tests)

Runs on any machine where jax sees a GPU: install the project with a CUDA build of the
pinned jax and the parity extra (torch, transformers; the peer runs on the same GPU), e.g.

    pip install -e ".[parity]" "jax[cuda12]==$(python -c 'import jax; print(jax.__version__)')"

then run the first command from the repository root. `python -m benchmarks --only
device_check` runs it too (only where jax's default backend is the GPU) and records what
it prints in BENCHMARKS.md. Sections, each timed, each failure recorded without stopping
the others, the rest skipped once ``--budget-s`` is spent:

1. ``parity``: the ``base`` encoder + semantic head's logits at 64x512 on the GPU (float32
   at default and at "highest" matmul precision, bfloat16; the forward section's
   functions, so on a CPU the two share their programs) against the same parameters on
   the host's CPU in float32 (relative L2 error, argmax agreement); the REM stem before
   them is in the grad section's model. cuDNN against XLA attention at the
   stage-1 shape of 64x2048.
2. ``train``: the real train step of ``configs/kitti.py:base`` in bfloat16 with remat
   (``--quick``: float32, no remat) at batch 32, STR 64x384 (Z = 5) then full 64x2048:
   scans/s, the compiled step's memory per sample and the allocator's peak (target:
   <= 2.5 GB per 64x2048 sample).
3. ``forward``: ``base`` encoder + semantic head (the model benchmark's function) at
   64x2048 and 64x384, batch 1, float32 and bfloat16, with XLA and with cuDNN attention,
   against the Hugging Face PyTorch SegFormer of the same configuration on the same GPU
   (float32; bfloat16 weights and input). The paper reports 37 ms per 64x2048 scan.
4. ``grad``: parameter gradients of the ``tiny`` model at 64x512, GPU ("highest") vs CPU.
5. ``peers``: FIDNet and CENet (ours) against their PyTorch originals on the same GPU at
   64x2048, batch 1: forward and forward+backward (benchmarks/peers.py; ``--quick``:
   FIDNet alone).
6. ``loop``: the training loop (``train.run_steps``: data, transfer, metrics, logging,
   checkpoints) against its compiled step alone, the demo's config, 50 steps x 3 rounds
   alternated (target: within 3%).
7. ``scan``: the three shared real scans on both inference paths (benchmarks/inference.py):
   the numpy path's host rasterize + post-processing around the jitted forward against the
   device program from points to labels (``base``, 64x2048, RangePost 3 + kNN; ``--quick``:
   ``test`` at 64x256, one scan cut to 16000 points): host ms (target 2), program ms
   against the paper's 37 ms, points whose labels differ, and the stream's scans/s
   against 1 / program time (target 0.95).

Writes ``DIR/device_check.json`` (every figure, written again after each section, so a
run that is cut off keeps what it measured) and ``DIR/device_check.md`` (the summary that
is also printed). Times are medians after a warm-up call (``benchmarks/common.py``). With a
jax newer than the pinned one, a failure that comes from that is recorded like any other,
per section.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import pathlib
import sys
import time
import traceback

# torch shares the GPU in section 3: let jax allocate on demand instead of taking 75% first.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/device_check.py`
    import common

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import aot
from rangeformer_jax import models
from rangeformer_jax.models import convert, numerics
from rangeformer_jax.models.rangeformer import VARIANTS, RangeFormer, get_model

K = 20  # SemanticKITTI classes incl. ignore


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def _precision(name: str | None):
    return contextlib.nullcontext() if name is None else jax.default_matmul_precision(name)


def _init(model, h, w, channels=6):
    # (one init program per model for every section: models.reused)
    key = jax.random.key
    return models.init_variables(model, key(0), key(1), (1, h, w, channels))


def _model(a, dtype: str, attention: str):
    return get_model(a.variant, K, dtype=dtype, block_epsilon=1e-5, attn_implementation=attention)


def _logits(model):
    """The encoder + semantic head from REM's features [B, H, W, C] to logits (jitted; the
    same program for equal models, `models.reused`)."""
    return models.reused(_logits_program, model)


def _logits_program(model):
    return jax.jit(lambda v, e: model.apply(v, e, method=RangeFormer.forward_features)["logits"])


def parity(a) -> dict:
    h, w = a.parity_size
    gpu, cpu = jax.devices()[0], jax.devices("cpu")[0]
    m32, m16 = (_model(a, dtype, "xla") for dtype in ("float32", "bfloat16"))
    # Committed to the CPU (device_put), so the reference runs there.
    variables = jax.device_put(_init(m32, 16, 64), cpu)
    features = VARIANTS[a.variant]["rem_features"][-1]
    x = jax.device_put(jax.random.normal(jax.random.key(2), (1, h, w, features)), cpu)
    logits = {m: _logits(m) for m in (m32, m16)}  # each compiles once per device, precision
    ref = np.asarray(logits[m32](variables, x))
    vg, xg = jax.device_put(variables, gpu), jax.device_put(x, gpu)
    out = {"size": f"{h}x{w}", "device": gpu.device_kind}
    runs = {"float32": (m32, None), "float32_highest": (m32, "highest"), "bfloat16": (m16, None)}
    for name, (m, precision) in runs.items():
        with _precision(precision):
            y = np.asarray(logits[m](vg, xg).astype(jnp.float32))
        out[name] = {
            "rel_l2": _rel(y, ref),
            "argmax_agree": float((y.argmax(-1) == ref.argmax(-1)).mean()),
        }
    out["attention"] = _attention_parity(a)
    return out


def _attention_parity(a) -> dict:
    """cuDNN vs XLA softmax attention at the stage-1 shape (queries H*W, keys H*W/R^2)."""
    if jax.default_backend() != "gpu":
        return {"skipped": f"cuDNN needs a GPU (backend {jax.default_backend()})"}
    h, w = a.speed_sizes[0]
    t, s = h * w, (h // 8) * (w // 8)
    ks = jax.random.split(jax.random.key(3), 3)
    q, k, v = (
        jax.random.normal(kk, (1, n, 2, 64), jnp.bfloat16)
        for kk, n in zip(ks, (t, s, s), strict=True)
    )
    ref = jax.jit(
        lambda q, k, v: numerics.attention(
            q.astype(jnp.float32), k.astype(jnp.float32), v.astype(jnp.float32), "xla"
        )
    )(q, k, v)
    out = {"shape": f"q {t}x2x64, kv {s}x2x64, bf16"}
    for impl in ("xla", "cudnn"):
        f = jax.jit(lambda q, k, v, impl=impl: numerics.attention(q, k, v, impl))
        try:
            y = f(q, k, v)
            out[impl] = {
                "rel_l2_vs_f32": _rel(y.astype(jnp.float32), ref),
                "ms": 1e3 * common.timed(lambda f=f: f(q, k, v).block_until_ready(), a.reps).wall,
            }
        except Exception as e:  # noqa: BLE001 - cuDNN may refuse a shape; record why
            out[impl] = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
    return out


def grad(a) -> dict:
    h, w = a.parity_size
    gpu, cpu = jax.devices()[0], jax.devices("cpu")[0]
    m = get_model(a.grad_variant, K, block_epsilon=1e-5)
    variables = jax.device_put(_init(m, 16, 64), cpu)
    x = jax.device_put(jax.random.normal(jax.random.key(4), (1, h, w, 6)), cpu)

    def loss(params, bs, x):
        out = m.apply({"params": params, "batch_stats": bs}, x, train=False)
        return jnp.mean(out["logits"] ** 2) + sum(jnp.mean(z**2) for z in out["aux_logits"])

    g = jax.jit(jax.grad(loss))
    vg, xg = jax.device_put(variables, gpu), jax.device_put(x, gpu)
    # Both at "highest" (a CPU computes float32 matmuls in full either way): where the
    # device is the CPU itself, the reference and the checked run are one program.
    with _precision("highest"):
        ref = g(variables["params"], variables["batch_stats"], x)
        got = g(vg["params"], vg["batch_stats"], xg)
    flat_ref = dict(jax.tree_util.tree_leaves_with_path(ref))
    errs = {
        jax.tree_util.keystr(p): _rel(v, flat_ref[p])
        for p, v in jax.tree_util.tree_leaves_with_path(got)
    }
    worst = max(errs, key=errs.get)
    return {
        "variant": a.grad_variant,
        "size": f"{h}x{w}",
        "leaves": len(errs),
        "max_rel_l2": errs[worst],
        "worst_leaf": worst,
        "median_rel_l2": float(np.median(list(errs.values()))),
    }


def forward(a) -> dict:
    """Ours in float32 at jax's default matmul precision (TF32 on recent NVIDIA GPUs) and at
    "highest", and in bfloat16 (XLA and cuDNN attention); the peer in float32 with TF32 off
    (torch's default) and on, and in bfloat16."""
    rows = []
    runs = [("float32", "xla", None), ("float32", "xla", "highest"), ("bfloat16", "xla", None)]
    if jax.default_backend() == "gpu":
        runs.append(("bfloat16", "cudnn", None))
    nets = {(dt, impl): _model(a, dt, impl) for dt, impl, _ in runs}
    # Committed to the device as the parity section's inputs are: jit keys its programs on
    # that too, and at the parity size the two sections then share them.
    dev = jax.devices()[0]
    variables = jax.device_put(_init(nets[("float32", "xla")], 16, 64, 6), dev)
    hf = _hf_peer(a)
    for h, w in a.speed_sizes:
        e = jax.random.normal(jax.random.key(1), (1, h, w, VARIANTS[a.variant]["rem_features"][-1]))
        e = jax.device_put(e, dev)
        for dtype, impl, precision in runs:
            m = nets[(dtype, impl)]
            f = _logits(m)
            row = {
                "size": f"{h}x{w}", "who": "ours", "dtype": jnp.dtype(m.dtype).name,
                "attention": impl, "matmul": precision or "default",
            }  # fmt: skip
            try:
                with _precision(precision):
                    row["ms"] = (
                        1e3
                        * common.timed(
                            lambda f=f, e=e: f(variables, e).block_until_ready(), a.reps
                        ).wall
                    )
                    if chip() is not None:  # the compile is cached: no second one
                        row.update(bound_ms(f.lower(variables, e).compile(), row["ms"]))
            except Exception as err:  # noqa: BLE001
                row["error"] = f"{type(err).__name__}: {str(err)[:300]}"
            rows.append(row)
        if hf is not None:
            rows += hf(np.asarray(e))
    if hf is not None:
        hf.close()
    return {
        "rows": rows,
        "peer": "HF SegformerForSemanticSegmentation" if hf else "none (no torch)",
    }


class _HFPeer:
    """The Hugging Face SegFormer with our configuration, timed on the same device."""

    def __init__(self, a, torch, cls):
        self.torch, self.a = torch, a
        self.dev = "cuda" if torch.cuda.is_available() else "cpu"
        cfg = convert.segformer_config_kwargs(a.variant, K)
        self.model = cls(cls.config_class(**cfg)).eval().to(self.dev)

    def _sync(self):
        if self.dev == "cuda":
            self.torch.cuda.synchronize()

    def __call__(self, e: np.ndarray) -> list[dict]:
        torch = self.torch
        x = torch.from_numpy(e.transpose(0, 3, 1, 2).copy()).to(self.dev)
        rows = []
        cuda = torch.backends.cuda.matmul
        tf32_before = (cuda.allow_tf32, torch.backends.cudnn.allow_tf32)
        for dtype, tdt, tf32 in (
            ("float32", torch.float32, False),  # torch's default for matmuls
            ("float32", torch.float32, True),  # jax's default on recent NVIDIA GPUs
            ("bfloat16", torch.bfloat16, False),
        ):
            cuda.allow_tf32 = torch.backends.cudnn.allow_tf32 = tf32
            model = self.model.to(tdt)
            xt = x.to(tdt)

            def run(model=model, xt=xt):
                with torch.no_grad():
                    model(pixel_values=xt)
                self._sync()

            row = {
                "size": f"{e.shape[1]}x{e.shape[2]}",
                "who": "HF torch",
                "dtype": dtype,
                "attention": getattr(model.config, "_attn_implementation", "?"),
                "matmul": "tf32" if tf32 else "full",
            }
            try:
                row["ms"] = 1e3 * common.timed(run, self.a.reps).wall
            except Exception as err:  # noqa: BLE001 - e.g. out of memory: record it
                row["error"] = f"{type(err).__name__}: {str(err)[:300]}"
            rows.append(row)
        cuda.allow_tf32, torch.backends.cudnn.allow_tf32 = tf32_before
        self.model.to(torch.float32)
        return rows

    def close(self):
        del self.model
        gc.collect()
        if self.dev == "cuda":
            self.torch.cuda.empty_cache()  # give the memory back before the train step


def _hf_peer(a):
    try:
        import torch
        from transformers import SegformerForSemanticSegmentation
    except ImportError:
        return None
    return _HFPeer(a, torch, SegformerForSemanticSegmentation)


def chip():
    """The roofline figures (benchmarks/aot.py: CHIPS) of the device present; None when
    it is none of those (the CPU)."""
    kind = jax.devices()[0].device_kind
    for key, pattern in (("h100", "H100"), ("a100", "A100"), ("v5e", "TPU v5 lite"),
                         ("v5e", "TPU v5e"), ("v5p", "TPU v5"), ("v4", "TPU v4")):  # fmt: skip
        if pattern in kind:
            return aot.CHIPS[key]
    return None


def bound_ms(compiled, measured_ms, peak=None) -> dict:
    """The roofline lower bound of a compiled program on the device's chip, beside the
    measured time: {"bound_ms", "x_bound"} (empty where the chip is not known)."""
    peak = peak or chip()
    if peak is None:
        return {}
    cost = aot._cost(compiled)
    b = 1e3 * aot.roofline_s(cost.get("flops", 0.0), cost.get("bytes accessed", 0.0), peak)
    return {"bound_ms": b, "x_bound": measured_ms / b if b > 0 and measured_ms else None}


def train_step(a) -> dict:
    from benchmarks.train_throughput import measure

    rows = []
    dev = jax.devices()[0]
    for name, width, views in a.train_settings:
        rate, total, compiled = measure(
            a.variant, width, views, a.batch, a.steps, *a.train_policy, a.train_height
        )
        step_ms = 1e3 * a.batch / rate
        try:
            stats = dev.memory_stats() or {}
        except Exception:  # noqa: BLE001 - not every backend keeps allocator statistics
            stats = {}
        rows.append(
            {
                "setting": name,
                "image": f"{a.train_height}x{width // views}",
                "batch": a.batch,
                "dtype": a.train_policy[0],
                "remat": a.train_policy[1],
                "scans_per_s": rate,
                "step_gb_per_sample": None if total is None else total / 1e9 / a.batch,
                "peak_gb_so_far": stats.get("peak_bytes_in_use", 0) / 1e9 or None,
                "step_ms": step_ms,
                **bound_ms(compiled, step_ms),  # of the program just timed
            }
        )
        gc.collect()
    return {"rows": rows, "target_gb_per_sample": 2.5}


def loop(a) -> dict:
    """The training loop (`train.run_steps`) against its compiled step alone on this device:
    the demo's config (synthetic scenes, generated into a temporary folder)."""
    import tempfile

    from benchmarks.train_throughput import (
        LOOP_TARGET_RATIO,
        STEP_SCHEDULE_STEPS,
        loop_configs,
        loop_overhead,
        step_config,
    )

    _, config = loop_configs(a.loop_steps)[0]
    if a.quick:
        # The train section's step (model, recipe, shapes) on synthetic scans: the loop
        # reuses its compiled program, so the smoke run compiles one train step, not two.
        _, width, views = a.train_settings[0]
        loop_cfg = config
        config = step_config(a.variant, width, views, a.batch, *a.train_policy, a.train_height)
        config.train = loop_cfg.train
        config.train.num_steps = STEP_SCHEDULE_STEPS
        config.ckpt, config.eval = loop_cfg.ckpt, loop_cfg.eval
        config.data.dataset, config.data.root = "synthetic", ""
        config.data.synthetic_scans, config.data.train_split = (4, 1), ("00",)
        config.data.val_split = ("01",)
    with tempfile.TemporaryDirectory() as tmp:
        r = loop_overhead(config, a.loop_steps, a.loop_rounds, pathlib.Path(tmp))
    return {**r, "loop_steps": a.loop_steps, "target_ratio": LOOP_TARGET_RATIO}


def peer_networks(a) -> dict:
    """FIDNet and CENet (ours, jax's device) against the PyTorch originals on the same
    device (torch's CUDA when jax is on a GPU), forward and forward+backward."""
    import torch

    try:
        from benchmarks import peers
    except ModuleNotFoundError:  # run as `python benchmarks/device_check.py`
        import peers

    device = "cuda" if jax.default_backend() == "gpu" and torch.cuda.is_available() else "cpu"
    h, w = a.peer_size
    rows = [r for net in a.peer_networks for r in peers.bench(net, h, w, a.reps, device)]
    return {"device": device, "rows": rows}


def scan_paths(a) -> dict:
    """The shared real scans labelled on both inference paths (benchmarks/inference.py's
    `paths`: the numpy path's host stages around the jitted forward, against the device
    program from points to labels), RangePost 3 + kNN, one TTA vote: per scan host ms,
    program / forward ms, total, and the stream's scans/s against 1 / program time."""
    try:
        from benchmarks import inference as bench_inference
        from benchmarks import postprocess as bench_pp
    except ModuleNotFoundError:  # run as `python benchmarks/device_check.py`
        import inference as bench_inference
        import postprocess as bench_pp

    from benchmarks import common

    scans = bench_pp.load_scans(common.kitti_root())[: a.scan_scans]
    scans = [(s[0][: a.scan_points],) for s in scans]
    rows = bench_inference.paths(a.scan_variant, scans, a.scan_width, 1, 1, a.scan_stream)
    keys = ("path", "host_ms", "program_ms", "total_ms", "scans_per_s", "x_program",
            "compile_s", "points_differ")  # fmt: skip
    return {"variant": a.scan_variant, "size": f"64x{a.scan_width}",
            "points": int(np.mean([len(s[0]) for s in scans])),
            "rows": [dict(zip(keys, row, strict=True)) for row in rows]}  # fmt: skip


SECTIONS = {
    "parity": parity,
    "train": train_step,
    "forward": forward,
    "grad": grad,
    "peers": peer_networks,
    "loop": loop,
    "scan": scan_paths,
}


def _table(columns, rows) -> list[str]:
    """A markdown table's lines."""
    line = lambda cells: "| " + " | ".join(str(c) for c in cells) + " |"
    return [line(columns), line(["---"] * len(columns)), *(line(r) for r in rows)]


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def summary(res: dict) -> str:
    env = res["env"]
    lines = [
        f"device check: {env['device']} x{env['count']} ({env['backend']}), jax {env['jax']}, "
        f"{env['when']}, {res['wall_s']:.0f} s",
        "",
    ]
    for name, sec in res["sections"].items():
        head = f"## {name} ({sec.get('seconds', 0):.0f} s)"
        if "error" in sec or "skipped" in sec:
            lines += [head, sec.get("error") or f"skipped: {sec['skipped']}", ""]
            continue
        r = sec["result"]
        lines.append(head)
        if name == "parity":
            for k in ("float32", "float32_highest", "bfloat16"):
                lines.append(
                    f"logits {r['size']} {k:16s} vs CPU f32: rel L2 {r[k]['rel_l2']:.2e}, "
                    f"argmax agree {r[k]['argmax_agree']:.4f}"
                )
            att = r["attention"]
            lines.append(f"attention: {json.dumps(att)}")
        elif name == "grad":
            lines.append(
                f"grads {r['variant']} {r['size']}: max rel L2 {r['max_rel_l2']:.2e} "
                f"({r['worst_leaf']}), median {r['median_rel_l2']:.2e} over {r['leaves']} leaves"
            )
        elif name == "peers":
            lines += _table(
                ("network", "size", "step", "ours ms", "original ms", "original / ours"),
                [(x["network"], x["size"], x["step"], f"{x['ours_ms']:.1f}",
                  f"{x['original_ms']:.1f}", f"{x['ratio']:.2f}x") for x in r["rows"]],
            )  # fmt: skip
            lines.append(f"the originals ran on torch's {r['device']}")
        elif name == "forward":
            lines += _table(
                ("size", "who", "dtype", "matmul", "attention", "ms", "bound ms", "x bound"),
                [
                    (*(row[k] for k in ("size", "who", "dtype", "matmul", "attention")),
                     _fmt(row["ms"], ".1f") if row.get("ms") else row.get("error", "-"),
                     _fmt(row.get("bound_ms"), ".2f"), _fmt(row.get("x_bound"), ".1f"))
                    for row in r["rows"]
                ],
            )  # fmt: skip
        elif name == "loop":
            lines.append(
                f"loop / step alone over {r['loop_steps']} steps: {r['ratio']:.3f} (target <= "
                f"{r['target_ratio']}); step alone "
                + ", ".join(f"{1e3 * x:.1f}" for x in r["alone_s"])
                + " ms; loop "
                + ", ".join(f"{1e3 * x:.1f}" for x in r["loop_s"])
                + " ms"
            )
        elif name == "scan":
            lines.append(f"{r['variant']} {r['size']}, {r['points']} points a scan:")
            lines += _table(
                ("path", "host ms", "program / forward ms", "total ms", "scans/s",
                 "scans/s x program s", "compile s", "points whose labels differ"),
                [(x["path"], f"{x['host_ms']:.1f}", f"{x['program_ms']:.1f}",
                  f"{x['total_ms']:.1f}", f"{x['scans_per_s']:.2f}", f"{x['x_program']:.2f}",
                  f"{x['compile_s']:.1f}", str(x["points_differ"]))
                 for x in r["rows"]],
            )  # fmt: skip
        elif name == "train":
            lines += _table(
                ("setting", "image", "batch", "scans/s", "step GB/sample", "peak GB so far",
                 "step ms", "bound ms", "x bound", "dtype, remat"),
                [
                    (row["setting"], row["image"], row["batch"], f"{row['scans_per_s']:.2f}",
                     _fmt(row["step_gb_per_sample"], ".2f"), _fmt(row["peak_gb_so_far"], ".1f"),
                     _fmt(row.get("step_ms"), ".0f"), _fmt(row.get("bound_ms"), ".0f"),
                     _fmt(row.get("x_bound"), ".1f"), f"{row['dtype']}, {row['remat']}")
                    for row in r["rows"]
                ],
            )  # fmt: skip
            lines.append(
                "bound: the roofline lower bound max(flops / peak, bytes / bandwidth) of the "
                "compiled program on this chip (benchmarks/aot.py: CHIPS); x bound = measured "
                "/ bound (1.0 would be the chip's peak)."
            )
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="folder for device_check.json / .md")
    p.add_argument("--quick", action="store_true", help="tiny settings (CPU smoke run)")
    p.add_argument(
        "--budget-s",
        type=float,
        default=480.0,
        help="start no section after this (the first always runs)",
    )
    p.add_argument("--only", default="", help=f"comma-separated subset of {list(SECTIONS)}")
    a = p.parse_args(argv)
    if a.quick:
        a.variant, a.grad_variant, a.parity_size = "test", "test", (16, 64)
        a.speed_sizes, a.reps, a.batch, a.steps = [(16, 64)], 2, 2, 1
        a.train_settings, a.train_height = [("STR Z=2", 128, 2)], 16
        # float32 without remat: on a CPU the bf16 + remat step compiles three times longer
        a.train_policy = ("float32", False)
        a.peer_size = (16, 64)
        a.peer_networks = ("fidnet",)  # the same harness runs CENet: one network shows it
        a.loop_steps, a.loop_rounds = 2, 1
        a.scan_variant, a.scan_width, a.scan_scans, a.scan_points = "test", 256, 1, 16000
        a.scan_stream = 1
    else:
        a.variant, a.grad_variant, a.parity_size = "base", "tiny", (64, 512)
        a.speed_sizes, a.reps, a.batch, a.steps = [(64, 2048), (64, 384)], 10, 32, 3
        a.train_settings, a.train_height = [("STR Z=5", 1920, 5), ("full width", 2048, 1)], 64
        a.train_policy = ("bfloat16", True)  # the paper-scale configs' dtype and remat
        a.peer_size = (64, 2048)
        a.peer_networks = ("fidnet", "cenet")
        a.loop_steps, a.loop_rounds = 50, 3
        a.scan_variant, a.scan_width, a.scan_scans, a.scan_points = "base", 2048, 3, None
        a.scan_stream = 3
    names = [n for n in a.only.split(",") if n] or list(SECTIONS)
    bad = [n for n in names if n not in SECTIONS]
    if bad:
        p.error(f"unknown section(s) {bad}; known: {list(SECTIONS)}")
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    d = jax.devices()
    res = {
        "env": {
            "device": d[0].device_kind,
            "count": len(d),
            "backend": jax.default_backend(),
            "jax": jax.__version__,
            "when": time.strftime("%Y-%m-%d %H:%M"),
            "quick": a.quick,
        },
        "sections": {},
    }
    t_start = time.perf_counter()
    for i, name in enumerate(names):
        if i and time.perf_counter() - t_start > a.budget_s:
            res["sections"][name] = {"skipped": f"budget of {a.budget_s:.0f} s spent"}
            continue
        t0 = time.perf_counter()
        try:
            sec = {"result": SECTIONS[name](a)}
        except Exception as e:  # noqa: BLE001 - record it, run the next section
            sec = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()[-3000:]}
        sec["seconds"] = time.perf_counter() - t0
        res["sections"][name] = sec
        res["wall_s"] = time.perf_counter() - t_start
        # Written after every section, so a run cut off at its limit keeps what it measured.
        (out / "device_check.json").write_text(json.dumps(res, indent=2, default=str))
        print(
            f"[{name}] {sec['seconds']:.0f} s {'ok' if 'result' in sec else 'FAILED'}", flush=True
        )
    res["wall_s"] = time.perf_counter() - t_start
    (out / "device_check.json").write_text(json.dumps(res, indent=2, default=str))
    text = summary(res)
    (out / "device_check.md").write_text(text + "\n")
    print(text)
    return 1 if any("error" in s for s in res["sections"].values()) else 0


if __name__ == "__main__":
    sys.exit(main())
