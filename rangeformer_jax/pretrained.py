"""Weights from outside a run: pretrained and released checkpoints, read safely and mapped
onto a model's variables (`model.init_from`).

A source is one of
  * a Hugging Face SegFormer / MiT checkpoint for RangeFormer (the paper's image
    pretraining, Table 5): a directory holding ``model.safetensors`` or
    ``pytorch_model.bin``, or one ``.safetensors`` / ``.bin`` / ``.pth`` file
    (``convert.convert_segformer``);
  * a FIDNet / CENet checkpoint for those networks: CENet's trainer file
    ``{"epoch", "state_dict", "optimizer", "info", "scheduler"}`` or a bare state dict
    (``convert.convert_peer``);
  * another workdir of ours: its model's parameters and BatchNorm statistics (the best
    checkpoint, else the latest), never its optimizer or step.

PyTorch files are read with ``torch.load(weights_only=True)``: tensors and plain Python
containers only, plus an allow-list of numpy scalar and dtype types (a trainer's `info`
holds numpy floats). Nothing else is ever unpickled. Every failure a person can cause (no
such file, a pickle that needs another global, a truncated file, another network's
tensors) raises :class:`WeightsError`, one line naming the file and the reason.
"""

from __future__ import annotations

import dataclasses
import pathlib
import pickle
import zipfile
from collections.abc import Mapping
from typing import Any

import numpy as np

from rangeformer_jax import checkpoint
from rangeformer_jax import config as config_lib
from rangeformer_jax.data import storage
from rangeformer_jax.models import convert

REPORT_FILE = "init_from.txt"
# Networks whose weights convert.convert_classic maps (lidar-bonnetal's and SalsaNext's).
CLASSICS = ("rangenet", "squeezeseg", "salsanext")
_HF_FILES = ("model.safetensors", "pytorch_model.bin")


class WeightsError(ValueError):
    """A weights file that cannot be used; the message names the file and the reason."""


def numpy_allow_list() -> list:
    """(object, pickled name) pairs of the numpy types a trainer's `info` pickles: scalars are
    rebuilt by `multiarray.scalar(dtype, bytes)`, under numpy 1's and 2's module names."""
    from numpy._core import multiarray

    kinds = (np.float64, np.float32, np.float16, np.int64, np.int32, np.int16, np.int8, np.uint8)
    dtypes = [type(np.dtype(t)) for t in (*kinds, np.bool_)]
    pairs = [(multiarray.scalar, f"{m}.multiarray.scalar") for m in ("numpy.core", "numpy._core")]
    pairs.append((np.dtype, "numpy.dtype"))
    pairs += [(t, f"numpy.dtypes.{t.__name__}") for t in dtypes]
    return pairs


def read_torch_file(path: str | pathlib.Path) -> Any:
    """The object of a PyTorch file, read with ``weights_only=True`` and the numpy allow-list."""
    import torch

    path = pathlib.Path(path)
    allowed = numpy_allow_list()
    try:
        with torch.serialization.safe_globals(allowed):
            return torch.load(str(path), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if "weights_only" in str(e) or "global" in str(e).lower():
            glob = _unsupported_global(str(e))
            why = f"it needs {glob}, which is not on the allow-list" if glob else first
            raise WeightsError(f"{path}: cannot be read safely (weights_only): {why}") from None
        raise WeightsError(f"{path}: truncated or not a PyTorch file ({first})") from None
    except (EOFError, RuntimeError, zipfile.BadZipFile, OSError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise WeightsError(f"{path}: truncated or not a PyTorch file ({first})") from None


def _unsupported_global(message: str) -> str | None:
    for line in message.splitlines():
        if "Unsupported global" in line:
            return line.split("GLOBAL", 1)[-1].split("was not")[0].strip() or None
    return None


def tensors_of(obj: Any, path: pathlib.Path) -> dict[str, np.ndarray]:
    """name -> numpy array of a state dict, unwrapping ``{"state_dict": ...}`` / ``{"model":
    ...}``; non-tensor entries of a bare state dict are dropped."""
    if not isinstance(obj, Mapping):
        raise WeightsError(f"{path}: not a state dict (the file holds a {type(obj).__name__})")
    for wrapper in ("state_dict", "model"):
        if wrapper in obj and isinstance(obj[wrapper], Mapping):
            obj = obj[wrapper]
    out = {str(k): convert._to_numpy(v) for k, v in obj.items() if hasattr(v, "shape")}
    if not out:
        raise WeightsError(f"{path}: holds no tensors")
    return out


def read_state_dict(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """The tensors of a checkpoint file or Hugging Face directory as numpy arrays."""
    path = pathlib.Path(path)
    if path.is_dir():
        found = [path / f for f in _HF_FILES if (path / f).is_file()]
        found = found or sorted(path.glob("*.safetensors"))
        if not found:
            raise WeightsError(
                f"{path}: no {' or '.join(_HF_FILES)} in this directory (nor a workdir's "
                f"{checkpoint.CONFIG_FILE})"
            )
        path = found[0]
    if not path.is_file():
        raise WeightsError(f"{path}: no such file or directory")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        try:
            return dict(load_file(str(path)))
        except (SafetensorError, OSError, ValueError) as e:
            raise WeightsError(f"{path}: truncated or not a safetensors file ({e})") from None
    return tensors_of(read_torch_file(path), path)


def is_workdir(path) -> bool:
    p = storage.path(path)
    return (p / checkpoint.CONFIG_FILE).is_file() and (p / checkpoint.CHECKPOINT_DIR).is_dir()


def load_variables(
    path, model_config, variables: Mapping, state_dict: Mapping | None = None,
    strict: bool = False,
) -> tuple[dict, str]:  # fmt: skip
    """`variables` ({"params", "batch_stats"}: arrays or their shapes) with every tensor of
    the source at `path` that maps onto the model; returns (new variables as nested numpy
    dicts, a report: what was matched, skipped, mismatched). `state_dict`: the file's
    tensors when the caller has read them already. Raises WeightsError when the source fits
    another network (nothing maps, or tensors of the wrong shape; with `strict`, also keys
    the network does not have)."""
    loaded = load(path, model_config, variables, state_dict, strict)
    return loaded.variables, loaded.report


@dataclasses.dataclass(frozen=True)
class Loaded:
    """What `load` made of a source: `variables` as `load_variables` returns them, its
    `report`, the `missing` leaves (ours that no tensor wrote: as given in `variables`,
    zeros where those were shapes) and the source's tensors (None for a workdir)."""

    variables: dict
    report: str
    missing: tuple[str, ...]
    state_dict: Mapping | None


def load(
    path, model_config, variables: Mapping, state_dict: Mapping | None = None,
    strict: bool = False,
) -> Loaded:  # fmt: skip
    """`load_variables`, saying also which of our leaves the source did not hold."""
    path = storage.path(path)
    name = str(model_config.name)
    if is_workdir(path):  # every variable or an error
        return Loaded(*_from_workdir(path, model_config, variables), (), None)
    if state_dict is None and storage.is_url(path):
        with storage.local_copy(path) as local:  # torch / safetensors read files
            try:
                state_dict = read_state_dict(local)
            except WeightsError as e:
                raise WeightsError(str(e).replace(str(local), str(path))) from None
    if state_dict is None:
        state_dict = read_state_dict(path)
    try:
        if name == "rangeformer":
            new, report = convert.convert_segformer(state_dict, variables)
        elif name in CLASSICS:
            new, report = convert.convert_classic(state_dict, variables)
        else:
            new, report = convert.convert_peer(state_dict, variables)
    except ValueError as e:
        raise WeightsError(f"{path}: not a {name} checkpoint: {str(e).splitlines()[0]}") from None
    if report.mismatched:
        k, _, src, ours = report.mismatched[0]
        raise WeightsError(
            f"{path}: {len(report.mismatched)} tensors of another shape than our {name} "
            f"(variant {model_config.variant}?), e.g. {k}: {src} vs ours {ours}"
        )
    summary = f"init_from {path} ({name}, {len(state_dict)} tensors)\n" + report.summary()
    if strict and report.unexpected:
        raise WeightsError(f"{path}: keys that are not {name}'s:\n{summary}")
    return Loaded(new, summary, tuple(report.missing), state_dict)


def _from_workdir(path: pathlib.Path, model_config, variables: Mapping) -> tuple[dict, str]:
    import jax

    other = checkpoint.load_config(path)
    mine, theirs = config_lib.model_identity(model_config), config_lib.model_identity(other.model)
    diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
    try:
        loaded, _, step = checkpoint.restore_variables(path, "best", config=other)
    except FileNotFoundError as e:
        raise WeightsError(f"{path}: {e}") from None
    ours = jax.tree_util.tree_flatten_with_path(dict(variables))[0]
    got = dict(jax.tree_util.tree_flatten_with_path(dict(loaded))[0])
    bad = [
        jax.tree_util.keystr(k)
        for k, v in ours
        if k not in got or tuple(got[k].shape) != tuple(v.shape)
    ]
    if bad:
        raise WeightsError(
            f"{path}: its model ({', '.join(f'{k}={theirs.get(k)}' for k in diff) or 'same keys'}) "
            f"does not fit ours: {len(bad)} variables differ, e.g. {bad[0]}"
        )
    new = jax.tree.map(np.asarray, {k: loaded[k] for k in variables})
    n = len(ours)
    note = f" (model keys that differ: {', '.join(diff)})" if diff else ""
    return new, f"init_from {path} (workdir, step {step}): {n} variables loaded{note}"
