"""Train-step throughput and memory of the base model: full 64x2048 vs STR 64x384.

    python benchmarks/train_throughput.py [--variant base] [--batch 1] [--steps 3]

Runs the real jitted train step (AdamW, all losses, main + aux heads) on whatever device
is present and prints scans/s and the compiled step's memory (XLA memory analysis:
arguments + temporaries, per sample). On a CPU the figures are for orientation only; on a
GPU run it with --batch 8 or more. scans/s is the batch over the median step time after a
warm-up step (`benchmarks/common.py`).
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/train_throughput.py`
    import common

from configs import kitti
from rangeformer_jax import models, train


def step_config(variant, width, views, batch, dtype, remat):
    """configs/kitti.py:base with the model and image settings of one measurement."""
    c = kitti.get_config("base")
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


def measure(variant, width, views, batch, steps, dtype, remat):
    """(scans/s, the step's total bytes or None, the compiled step that was timed)."""
    c = step_config(variant, width, views, batch, dtype, remat)
    mesh = train.make_mesh(c)
    model = models.build(c.model)
    tx = train.make_optimizer(c, 1000)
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


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="base")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--dtype", default="bfloat16" if jax.default_backend() == "gpu" else "float32")
    p.add_argument("--remat", action="store_true")
    a = p.parse_args(argv)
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
    print(f"\nSTR step memory / full-width step memory: {ratio:.1%}")


if __name__ == "__main__":
    main()
