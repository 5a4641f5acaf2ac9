"""Defaults shared by every config, and the helpers the config files use.

Every key is declared, with its meaning, in `rangeformer_jax/config.py`; the files here
start from `get_config()` and override. Not meant to be launched directly; see
configs/kitti.py. Config arguments follow big_vision: `configs/kitti.py:variant=tiny,
sample=True` (comma-separated key=value pairs; a bare word is a file's preset).
"""

import os
import pathlib

import ml_collections

from rangeformer_jax.config import get_config  # noqa: F401 (re-exported for config files)

REPO = pathlib.Path(__file__).resolve().parents[1]


def parse_arg(
    arg: str | None, presets: dict | None = None, **defaults
) -> ml_collections.ConfigDict:
    """`key=value,key=value` (values: ints, floats, True/False or strings) over `defaults`;
    a bare word names one of `presets` (a dict of such defaults). Unknown keys are errors."""
    out = dict(defaults)
    for item in filter(None, (arg or "").split(",")):
        if "=" not in item:
            if not presets or item not in presets:
                raise ValueError(f"config argument {item!r}: choose from {sorted(presets or {})}")
            out.update(presets[item])
            continue
        key, value = item.split("=", 1)
        if key not in defaults:
            raise ValueError(f"config argument {key!r}: choose from {sorted(defaults)}")
        out[key] = _value(value, defaults[key])
    return ml_collections.ConfigDict(out)


def _value(text: str, default):
    if isinstance(default, bool):
        if text not in ("True", "False", "true", "false", "1", "0"):
            raise ValueError(f"config argument: {text!r} is not a boolean")
        return text in ("True", "true", "1")
    return type(default)(text) if default is not None else text


def shared_data(name: str) -> str:
    """The shared sample data of `name` (semantickitti, nuscenes): $RANGEFORMER_SHARED_DATA,
    else ../shared/data beside the repository (not the current directory)."""
    root = os.environ.get("RANGEFORMER_SHARED_DATA") or str(REPO.parent / "shared" / "data")
    return str(pathlib.Path(root) / name)


def cpu_scale(c: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """A run sized for a CPU: float32 without remat (XLA's CPU backend upcasts bfloat16
    arithmetic, and remat only costs time there) with bfloat16 matmul operands where the CPU
    has bfloat16 dot instructions (model.dtype "cpu_auto", rangeformer_jax/models/options.py),
    data in the main process, and the loss
    without the terms that cost most on a CPU for little gain in a short run (the
    boundary loss's max-pool gradients and dice; the Lovász sort on the main head only)."""
    c.model.dtype = "cpu_auto"
    c.model.remat = False
    c.data.num_workers = 0
    c.loss.dice_weight = 0.0
    c.loss.boundary_weight = 0.0
    c.loss.aux_terms = ("ce",)
    c.eval.every_steps = 0
    return c
