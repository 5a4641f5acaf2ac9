"""What every benchmark script shares: the repository on `sys.path`, one timing rule, and
where the real data and the script outputs live.

A script imports it first, before anything from the repository:

    try:
        from benchmarks import common
    except ModuleNotFoundError:  # run as `python benchmarks/<script>.py`
        import common

Importing it puts the repository root on `sys.path` (so `rangeformer_jax`, `configs` and
`benchmarks.*` import from a script run by path, from any working directory).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
import time
from collections.abc import Callable
from typing import Any

REPO = pathlib.Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
# One module whether it was imported as `common` (script run by path) or `benchmarks.common`.
sys.modules.setdefault("benchmarks.common", sys.modules[__name__])
# Before any script starts jax: off a TPU, libtpu is not started as a runtime (the
# package's import does it, rangeformer_jax/platforms.py), so it prints no errors.
import rangeformer_jax  # noqa: E402, F401

# Files a script writes (plots, JSON): ignored by git.
OUT_DIR = REPO / "benchmarks" / "out"


# The networks the demo-scale benchmarks (ablation, robustness) train, by the name their
# tables show: the model settings over configs/demo.py:tiny. Each takes its smallest
# variant (the classics have one size each; DarkNet53 is left out: 50M parameters without
# downsampling the rows trains for hours on 2 CPU cores at the demo's 32x256).
DEMO_NETWORKS: dict[str, dict[str, Any]] = {
    "rangeformer": {},
    "fidnet": {"name": "fidnet", "activation": "leaky_relu"},
    "cenet": {"name": "cenet"},
    "darknet21": {"name": "rangenet", "variant": "darknet21"},
    "squeezeseg": {"name": "squeezeseg", "variant": "squeezeseg"},
    "squeezesegV2": {"name": "squeezeseg", "variant": "squeezesegV2"},
    "salsanext": {"name": "salsanext", "variant": "base"},
}


def demo_network(c, network: str):
    """The demo config `c` with the network of :data:`DEMO_NETWORKS` named `network`; FIDNet
    and CENet train their 3 auxiliary heads as their recipes do. Returns `c`."""
    c.model.update(DEMO_NETWORKS[network])
    if c.model.name in ("fidnet", "cenet"):
        c.loss.head_weights = (1.0, 1.0, 1.0, 1.0)  # main + 3 auxiliary heads
    return c


def shared_data_root() -> pathlib.Path:
    """The folder of the real sample data: `$RANGEFORMER_SHARED_DATA`, else
    `<repo>/../shared/data` (holds `semantickitti/` and `nuscenes/`)."""
    return pathlib.Path(os.environ.get("RANGEFORMER_SHARED_DATA", REPO.parent / "shared" / "data"))


def kitti_root() -> pathlib.Path:
    """The real SemanticKITTI sample (sequence 00) under `shared_data_root()`."""
    return shared_data_root() / "semantickitti"


def short_run(c, steps: int, root: pathlib.Path | None = None):
    """`c` set up as the benchmarks' training runs are: `steps` steps with the loss logged
    four times, one checkpoint at the end, no progress bar or TensorBoard, one device,
    the data under `root` when given (else the config's own). Returns `c`."""
    c.train.num_steps = steps
    c.train.log_every = max(steps // 4, 1)
    c.train.progress_bar = False
    c.train.tensorboard = False
    c.ckpt.every_steps = steps
    c.mesh.data = 1
    if root is not None:
        c.data.root = str(root)
    return c


def train_quietly(c, workdir: pathlib.Path) -> float:
    """Seconds of `train.train_and_evaluate(c, workdir)`, its own printout (the final
    validation table) kept out of the benchmark's report."""
    import contextlib
    import io

    from rangeformer_jax import train

    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        train.train_and_evaluate(c, workdir)
    return time.perf_counter() - t0


def shown(path: str | os.PathLike) -> str:
    """`path` as a script prints it into a record: relative to the repository when inside
    it, so that BENCHMARKS.md holds no machine-specific absolute paths."""
    p = pathlib.Path(os.path.abspath(path))  # not resolve(): a venv's python is a link
    try:
        return str(p.relative_to(REPO))
    except ValueError:
        return str(path)


@dataclasses.dataclass(frozen=True)
class Timing:
    """Seconds per call: the median over the timed repeats."""

    wall: float  # wall-clock
    cpu: float  # this process's CPU time (all threads)
    repeats: int
    result: Any = None  # what the last timed call returned


def timed(fn: Callable[[], Any], repeats: int, *, warmup: int = 1) -> Timing:
    """Time `fn()`: `warmup` untimed calls (compilation, allocator, caches), then the
    median of `repeats` timed calls, wall-clock and process CPU time each.

    The one statistic of every benchmark here. The median, because the hosts are shared:
    a stall in one call moves a mean, and a minimum rewards a lucky call; the median is
    the typical call. `fn` must finish its work before returning (block on jax arrays:
    `jax.block_until_ready`).
    """
    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
    walls, cpus, result = [], [], None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return Timing(_median(walls), _median(cpus), repeats, result)


def _median(xs: list[float]) -> float:
    s = sorted(xs)
    n = len(s)
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def verdict(ok: bool) -> str:
    """How a `target:` line reports a target."""
    return "met" if ok else "NOT met"
