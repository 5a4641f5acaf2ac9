"""Train-step throughput and memory of the base model (full 64x2048 vs STR 64x384), and
the training loop's overhead over its compiled step.

    python benchmarks/train_throughput.py [--variant base] [--batch 1] [--steps 3]
    python benchmarks/train_throughput.py --only loop [--loop-steps 50] [--rounds 2]

Step: the real jitted train step (AdamW, all losses, main + aux heads) on whatever device
is present: scans/s and the compiled step's memory (XLA memory analysis: arguments +
temporaries, per sample). On a CPU the figures are for orientation only; on a GPU run it
with --batch 8 or more. scans/s is the batch over the median step time after a warm-up
step (`benchmarks/common.py`).

Loop: `train.run_steps`, the loop `train_and_evaluate` runs (data pipeline, sharding and
transfer, metrics read one step late, logging, checkpoints on the config's cadence),
against the same compiled step called back to back on one batch already on the device,
both over the same number of steps in one process, alternated `--rounds` times; at demo
(configs/demo.py) and SemanticKITTI sample (configs/kitti.py:test, the shared scans)
scale. Target: the loop within 3% of the step alone.

Floor: where the data pipeline shares the CPU with XLA's compute (a CPU-only host), the
loop cannot beat the step alone by less than the pipeline's own CPU time per batch spread
over every core: 1 + loader / (cores x step alone). The table prints that bound, the
loader's time measured on the same run with the step idle.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import tempfile
import time

import jax
import numpy as np

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/train_throughput.py`
    import common

from configs import demo, kitti
from rangeformer_jax import models, train


def step_config(variant, width, views, batch, dtype, remat, height=64):
    """configs/kitti.py:base with the model and image settings of one measurement."""
    c = kitti.get_config("base")
    c.data.height = height
    c.model.variant = variant
    c.model.dtype = dtype
    c.model.remat = remat
    c.data.width = width
    c.data.str_views = views
    c.optim.batch_size = batch
    c.mesh.data = 1
    return c


def total_bytes(mem) -> int:
    """A compiled step's footprint from its memory analysis: arguments + temporaries +
    outputs, less the donated (aliased) part."""
    return (
        mem.argument_size_in_bytes
        + mem.temp_size_in_bytes
        + mem.output_size_in_bytes
        - mem.alias_size_in_bytes
    )


STEP_SCHEDULE_STEPS = 1000  # the measured step's schedule length (never reached)


def measure(variant, width, views, batch, steps, dtype, remat, height=64):
    """(scans/s, the step's total bytes or None, the compiled step that was timed)."""
    c = step_config(variant, width, views, batch, dtype, remat, height)
    mesh = train.make_mesh(c)
    model = models.build(c.model)
    tx = train.make_optimizer(c, STEP_SCHEDULE_STEPS)
    state, shardings = train.create_train_state(c, model, tx, mesh)
    step = train.make_train_step(c, model, tx, mesh, shardings)
    h, w = c.data.height, width // views
    rng = np.random.default_rng(0)
    batch_np = {
        "range_image": rng.standard_normal((batch, h, w, 6)).astype(np.float32),
        "label": rng.integers(0, 20, (batch, h, w)).astype(np.int32),
    }
    b = train.shard_batch(batch_np, mesh)
    compiled = step.lower(state, b).compile()
    mem = compiled.memory_analysis()
    total = None if mem is None else total_bytes(mem)
    carry = {"state": state}

    def one_step():  # the compiled program itself: calling `step` would compile it again
        carry["state"], m = compiled(carry["state"], b)  # donated: keep the new state
        jax.block_until_ready(m["loss"])

    return batch / common.timed(one_step, steps).wall, total, compiled


LOOP_TARGET_RATIO = 1.03  # the loop's time per step over the step alone's, at most


def loop_configs(loop_steps: int):
    """(name, config) of the loop measurements: the demo as launched, and the kitti `test`
    preset on the shared sample scans at the demo's batch and cadences, so the two differ
    in data (synthetic vs real scans at 64x256) and model size only."""
    d = demo.get_config()
    k = kitti.get_config("test")
    k.data.root = str(common.kitti_root())
    k.optim.batch_size = d.optim.batch_size
    for c in (d, k):
        c.mesh.data = 1  # one device, as the demo runs on a CPU or one GPU
        c.train.progress_bar = False
        c.eval.every_steps = 0
        # a checkpoint every `loop_steps` (the demo's cadence is every 50 steps)
        c.ckpt.every_steps = loop_steps
        c.train.log_every = d.train.log_every
        c.train.num_steps = 100 * loop_steps  # the schedule's length; never reached
    b = d.optim.batch_size
    return [(f"demo (tiny, 32x256, batch {b})", d), (f"kitti:test (test, 64x256, batch {b})", k)]


def loop_overhead(config, loop_steps: int, rounds: int, workdir: pathlib.Path) -> dict:
    """Seconds per step of the compiled step alone and of the whole loop, `rounds` times
    each, alternated (the host's speed drifts: each ratio compares neighbours in time)."""
    run = train.setup(config, workdir)
    try:
        batch = train.shard_batch(next(run.loader), run.mesh)
        run.state, m = run.step_fn(run.state, batch)  # compiles; step 1
        jax.block_until_ready(m)
        loader_s = loader_seconds(run.loader)
        alone, loop = [], []
        for _ in range(rounds):
            t0 = time.perf_counter()
            for _ in range(loop_steps):
                run.state, m = run.step_fn(run.state, batch)
            jax.block_until_ready(m)
            alone.append((time.perf_counter() - t0) / loop_steps)
            # The loop from the state's step to the next multiple of loop_steps: one
            # checkpoint at its end, as the cadence has it.
            start = int(jax.device_get(run.state.step))
            run.config.train.stop_at_step = (start // loop_steps + 1) * loop_steps
            t0 = time.perf_counter()
            train.run_steps(run, validate=None)
            run.ckpt.wait()
            loop.append((time.perf_counter() - t0) / (run.config.train.stop_at_step - start))
    finally:
        run.close()
    ratios = [b / a for a, b in zip(alone, loop, strict=True)]
    floor = 1 + loader_s / ((os.cpu_count() or 1) * float(np.median(alone)))
    out = {"alone_s": alone, "loop_s": loop, "ratio": float(np.median(ratios))}
    return {**out, "loader_s": loader_s, "floor": floor}


def loader_seconds(loader, batches: int = 20) -> float:
    """Seconds per batch of the data pipeline alone (nothing else running): the CPU time
    it takes from the step when both share the host's cores."""
    next(loader)  # a batch the prefetch buffer may hold already
    t0 = time.perf_counter()
    for _ in range(batches):
        next(loader)
    return (time.perf_counter() - t0) / batches


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="base")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--dtype", default="bfloat16" if jax.default_backend() == "gpu" else "float32")
    p.add_argument("--remat", action="store_true")
    p.add_argument("--only", choices=("step", "loop"), default=None)
    p.add_argument("--loop-steps", type=int, default=50)
    p.add_argument("--rounds", type=int, default=2)
    a = p.parse_args(argv)
    if a.only != "loop":
        step_table(a)
    if a.only != "step":
        loop_table(a.loop_steps, a.rounds)


def step_table(a):
    print(
        f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), variant {a.variant}, "
        f"batch {a.batch}, {a.dtype}, remat={a.remat}"
    )
    print("| setting | image | scans/s | step memory (GB) | per sample (GB) |")
    print("|---|---|---|---|---|")
    rows = {}
    for name, width, views in (("full width", 2048, 1), ("STR Z=5", 1920, 5)):
        rate, mem, _ = measure(a.variant, width, views, a.batch, a.steps, a.dtype, a.remat)
        gb = mem / 1e9 if mem else float("nan")
        rows[name] = (rate, gb)
        print(f"| {name} | 64x{width // views} | {rate:.2f} | {gb:.2f} | {gb / a.batch:.2f} |")
    ratio = rows["STR Z=5"][1] / rows["full width"][1]
    print(f"\nSTR step memory / full-width step memory: {ratio:.1%}\n")


def loop_table(loop_steps: int, rounds: int) -> list[dict]:
    print(
        f"training loop against its compiled step alone, {jax.default_backend()}, "
        f"{loop_steps} steps per round, {rounds} rounds alternated (per-step seconds)"
    )
    print("| scale | step alone s | loop s | loop / step alone | loader s/batch | floor |")
    print("|---|---|---|---|---|---|")
    out = []
    for name, config in loop_configs(loop_steps):
        with tempfile.TemporaryDirectory() as tmp:
            r = loop_overhead(config, loop_steps, rounds, pathlib.Path(tmp))
        fmt = lambda xs: " / ".join(f"{x:.3f}" for x in xs)
        print(
            f"| {name} | {fmt(r['alone_s'])} | {fmt(r['loop_s'])} | {r['ratio']:.3f} "
            f"| {r['loader_s']:.3f} | {r['floor']:.3f} |"
        )
        out.append({"scale": name, **r})
    worst = max(r["ratio"] for r in out)
    verdict = "met" if worst <= LOOP_TARGET_RATIO else "NOT met"
    print(f"target: the loop within 3% of the step alone: {verdict} (worst {worst - 1:+.1%})")
    floor = max(r["floor"] for r in out)
    print(
        f"floor on this host (loader CPU shared with the step's {os.cpu_count()} cores): "
        f"worst {floor - 1:+.1%}" + (" (above the target)" if floor > LOOP_TARGET_RATIO else "")
    )
    return out


if __name__ == "__main__":
    main()
