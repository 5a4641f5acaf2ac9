"""Deployment: `jax.export` of the jitted inference forward to a serialized StableHLO file
(what users ask for instead of ONNX / TensorRT from PyTorch).

    path = export.export_forward(model, params, batch_stats, (3, 64, 2048, 6), "rf.jaxexport",
                                 data_config=config.data)
    fn = export.load_exported("rf.jaxexport")       # no model code needed
    out = fn(images)                                 # {"logits": [3, 64, 2048, C], ...}

The parameters are baked into the program as constants by default, so the file is
self-contained (about 4 bytes per parameter: ~115 MB for the base model); with
`bake_params=False` the program takes `(params, batch_stats, images)` and the weights
travel separately. The shape (batch, H, W, 6) is fixed at export. A JSON sidecar
`<path>.json` records the input shape, the output names, the class names, that class 0
is the ignore class (mask its logit before the argmax, as `inference.Predictor` does)
and, given the data config, how to build the input (projection, channel order, mean/std).
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rangeformer_jax.data.labels import IGNORE_ID
from rangeformer_jax.models import cpu_kernels

FORMAT = "rangeformer-jax-export/1"


def _forward_fn(model, params=None, batch_stats=None):
    def outputs(variables, images):
        out = model.apply(variables, images, train=False)
        return {k: v for k, v in out.items() if k != "aux_logits"}

    if params is None:

        def fn(params, batch_stats, images):
            return outputs({"params": params, "batch_stats": batch_stats}, images)

        return fn
    variables = {"params": params, "batch_stats": batch_stats if batch_stats is not None else {}}
    return lambda images: outputs(variables, images)


def preprocessing_metadata(data) -> dict[str, Any]:
    """How the model's input images are made (paper Eq. 1; `data.projection`), from a
    config's `data` group: JSON-ready."""
    import ml_collections

    from rangeformer_jax.data import datasets, projection

    if not isinstance(data, ml_collections.ConfigDict):
        data = ml_collections.ConfigDict(dict(data))
    mean, std = datasets.normalization(data)
    return {
        "dataset": str(data.dataset),
        "height": int(data.height),
        "width": int(data.width),
        "fov_up_deg": float(data.fov_up),
        "fov_down_deg": float(data.fov_down),
        "str_views": int(data.get("str_views") or 1),
        "channels": list(projection.CHANNELS),
        "closest_point_wins": True,
        "normalise": "(c - mean) / std on channels 0-4; existence 0/1 kept; empty pixels 0",
        "mean": [float(x) for x in mean],
        "std": [float(x) for x in std],
    }


def export_forward(
    model,
    params,
    batch_stats,
    input_shape: Sequence[int],
    path: str | os.PathLike,
    *,
    bake_params: bool = True,
    platforms: Sequence[str] | None = None,
    class_names: Sequence[str] | None = None,
    data_config=None,
) -> pathlib.Path:
    """Serialize the model's inference forward for images of `input_shape` (B, H, W, 6).

    Args:
      model, params, batch_stats: the flax module and its variables.
      input_shape: fixed (batch, H, W, channels) float32 input.
      path: output file (the `jax.export` serialization); `<path>.json` gets the metadata.
      bake_params: True: weights as constants (self-contained); False: they are inputs.
      platforms: lowering platforms (default: the current backend), e.g. ("cpu", "cuda").
      class_names: stored in the metadata.
      data_config: the training config's `data` group: its projection (H, W, field of
        view, STR views), the channel order and the normalisation go into the metadata,
        so that a user without this package can build the input images.
    Returns:
      the path written.
    """
    shape = tuple(int(s) for s in input_shape)
    if len(shape) != 4 or min(shape) < 1:
        raise ValueError(f"export_forward: input_shape must be (B, H, W, C) > 0, got {input_shape}")
    images = jax.ShapeDtypeStruct(shape, jnp.float32)
    bs = batch_stats if batch_stats is not None else {}
    if bake_params:
        fn = _forward_fn(model, jax.device_get(params), jax.device_get(bs))
        args = (images,)
    else:
        fn = _forward_fn(model)
        abstract = lambda t: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), t)  # noqa: E731
        args = (abstract(params), abstract(bs), images)
    kw = {} if platforms is None else {"platforms": tuple(platforms)}
    # The file must run with jax alone: trace with the pure-JAX forms, not this package's
    # CPU kernels (custom calls that a loading process would not have registered).
    with cpu_kernels.disabled():
        exported = jax.export.export(jax.jit(fn), **kw)(*args)
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(exported.serialize())
    os.replace(tmp, path)
    out_shapes = {
        k: list(v.shape) for k, v in exported.out_tree.unflatten(exported.out_avals).items()
    }
    meta = {
        "format": FORMAT,
        "input_shape": list(shape),
        "baked_params": bool(bake_params),
        "outputs": out_shapes,
        "platforms": list(exported.platforms),
        "class_names": list(class_names) if class_names is not None else None,
        "ignore_class_id": IGNORE_ID,
    }
    if data_config is not None:
        meta["preprocessing"] = preprocessing_metadata(data_config)
    pathlib.Path(str(path) + ".json").write_text(json.dumps(meta, indent=2))
    return path


class ExportedForward:
    """A reloaded forward: `fn(images)` (baked) or `fn(params, batch_stats, images)`."""

    def __init__(self, exported: jax.export.Exported, metadata: dict[str, Any] | None):
        self.exported = exported
        self.metadata = metadata or {}
        self._call = jax.jit(exported.call)

    @property
    def input_shape(self) -> tuple[int, ...]:
        return tuple(self.exported.in_avals[-1].shape)

    def __call__(self, *args) -> dict[str, jax.Array]:
        images = (
            np.asarray(args[-1], np.float32) if not isinstance(args[-1], jax.Array) else args[-1]
        )
        if tuple(images.shape) != self.input_shape:
            raise ValueError(
                f"exported forward: images must have shape {self.input_shape} (fixed at export), "
                f"got {tuple(images.shape)}"
            )
        return self._call(*args[:-1], images)


def load_exported(path: str | os.PathLike) -> Callable[..., dict[str, jax.Array]]:
    """Reload a file written by `export_forward` (needs only jax, not this package's
    model code): returns an `ExportedForward` callable."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: exported model not found")
    try:
        exported = jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception as e:  # noqa: BLE001 - any failure means a bad file
        raise ValueError(
            f"{path}: not a jax.export serialization ({type(e).__name__}: {e})"
        ) from None
    meta_path = pathlib.Path(str(path) + ".json")
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else None
    return ExportedForward(exported, meta)
