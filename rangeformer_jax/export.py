"""Deployment: the inference forward as an ONNX model (onnxruntime, TensorRT) or as a
serialized StableHLO program (`jax.export`).

    path = export.export_onnx(model, params, batch_stats, (64, 2048, 6), "rf.onnx",
                              data_config=config.data)
    session = onnxruntime.InferenceSession(str(path))        # no JAX needed
    logits = session.run(["logits"], {"images": images})[0]  # [B, 64, 2048, C]

    path = export.export_forward(model, params, batch_stats, (3, 64, 2048, 6), "rf.jaxexport",
                                 data_config=config.data)
    fn = export.load_exported("rf.jaxexport")       # no model code needed
    out = fn(images)                                 # {"logits": [3, 64, 2048, C], ...}

    path = export.export_scan_program(predictor, "scan.jaxexport", num_points=131072)
    scan = export.load_exported("scan.jaxexport")    # no model code needed
    labels = scan(points)                            # (N, 4) points -> (N,) labels

The first two hold the network's forward from range images to per-pixel outputs, in
float32, with the weights inside the file: the projection of a scan into range images and
the post-processing (RangePost's sub-clouds, kNN / NLA, TTA, panoptic grouping) are then
the deployment's host code, as in the range-view deployments (RangeNet++'s, FRNet's). The
third is the whole path of the `Predictor`'s device program (`inference_device.py`), from
a scan's points, padded to a fixed bucket, to its semantic labels, everything but panoptic
grouping inside, as a jax.export program (`export_scan_program`) or an ONNX model
(`export_scan_onnx`). A JSON sidecar `<path>.json` records the input shape, the output
names, the class names, that class 0 is the ignore class (mask its logit before the
argmax, as `inference.Predictor` does) and, given the data config, how to build the input
(projection, channel order, mean/std).

ONNX (`export_onnx`, the `onnx` extra: jax2onnx and onnxruntime): the forward is traced
with the plain forms of `models.numerics` (`numerics.plain_forms`: unchunked MatMul-Softmax
attention, grouped Conv, Resize), which every ONNX runtime has kernels for; the forms our
XLA forward uses do not convert or do not load (the attention's per-platform choice
`lax.platform_dependent` has no ONNX form, the CPU attention's chunk loop becomes a Loop
that onnxruntime's type inference rejects, and the upsampling's edge padding a Concat its
shape inference rejects). The batch axis is dynamic (input ``images [B, H, W, 6]``), H and
W are fixed at export (the attention's key/value grids and the upsampling factors are
built from them); opset :data:`ONNX_OPSET` unless asked otherwise. `export_onnx` runs the
written file in onnxruntime against the jitted forward before it returns
(:data:`ONNX_TOLERANCE`).

StableHLO (`export_forward`): the parameters are baked into the program as constants by
default, so the file is self-contained (about 4 bytes per parameter: ~115 MB for the base
model); with `bake_params=False` the program takes `(params, batch_stats, images)` and the
weights travel separately. The shape (batch, H, W, 6) is fixed at export. It runs with
JAX alone (`load_exported`).
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import logging
import os
import pathlib
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rangeformer_jax import inference_device as device
from rangeformer_jax.data import storage
from rangeformer_jax.data.labels import IGNORE_ID
from rangeformer_jax.models import cpu_kernels, numerics

FORMAT = "rangeformer-jax-export/1"
SCAN_FORMAT = "rangeformer-jax-scan/1"
SCAN_ONNX_FORMAT = "rangeformer-jax-scan-onnx/1"
# ScatterElements' reduction "min" (closest point wins) is opset 18's.
SCAN_ONNX_OPSET = 18
# Points onnxruntime may label differently from the jitted program on the check scan: its
# Atan / Asin / Exp are not XLA's, so a point at a row's edge or a tie may move (a
# fraction, not a count: the check scan grows with the bucket).
SCAN_ONNX_MISMATCH = 1e-3
# The `Predictor` options a scan program is compiled with (its sidecar's "settings").
SCAN_SETTINGS = ("num_sub", "str_views", "postprocess", "knn_k", "knn_window", "knn_sigma",
                 "knn_cutoff", "knn_rule", "nla_window", "tta_votes", "tta_seed",
                 "tta_jitter_std", "tta_jitter_clip", "votes_per_batch", "point_bucket",
                 "dtype")  # fmt: skip
ONNX_FORMAT = "rangeformer-jax-onnx/1"
# Opset 17 (LayerNormalization's): read by TensorRT 8.6 and later and onnxruntime 1.14 and
# later; nothing in the networks needs a newer operator.
ONNX_OPSET = 17
# |onnxruntime - jitted forward| allowed, relative to max(1, max |output|): float32
# rounding of different but equivalent operator orders.
ONNX_TOLERANCE = 1e-4
ONNX_INPUT = "images"
# How to install what export_onnx needs. jax2onnx 0.17.1 pins orbax-checkpoint < 0.11.37
# for its examples alone (nothing it imports needs orbax), which would downgrade ours.
ONNX_INSTALL = "pip install -e '.[onnx]' && pip install --no-deps jax2onnx==0.17.1"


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


def _write_metadata(path: pathlib.Path, meta: dict, class_names, data_config) -> None:
    """`<path>.json`: `meta` plus what every export records (class names, the ignore
    class, how to build the input)."""
    meta = {
        **meta,
        "class_names": list(class_names) if class_names is not None else None,
        "ignore_class_id": IGNORE_ID,
    }
    if data_config is not None:
        meta["preprocessing"] = preprocessing_metadata(data_config)
    storage.write_text(f"{path}.json", json.dumps(meta, indent=2))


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
    path = storage.path(path)
    storage.write_bytes(path, exported.serialize())
    out_shapes = {
        k: list(v.shape) for k, v in exported.out_tree.unflatten(exported.out_avals).items()
    }
    meta = {
        "format": FORMAT,
        "input_shape": list(shape),
        "baked_params": bool(bake_params),
        "outputs": out_shapes,
        "platforms": list(exported.platforms),
    }
    _write_metadata(path, meta, class_names, data_config)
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


def load_exported(path: str | os.PathLike) -> Callable[..., Any]:
    """Reload a file written by `export_forward` or `export_scan_program` (needs only jax,
    not this package's model code): an `ExportedForward` callable, or an `ExportedScan`
    when its sidecar says it is the whole scan path."""
    path = storage.path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: exported model not found")
    try:
        exported = jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception as e:  # noqa: BLE001 - any failure means a bad file
        raise ValueError(
            f"{path}: not a jax.export serialization ({type(e).__name__}: {e})"
        ) from None
    meta_path = storage.path(f"{path}.json")
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else None
    if meta is not None and meta.get("format") == SCAN_FORMAT:
        return ExportedScan(exported, meta)
    return ExportedForward(exported, meta)


# ------------------------------------------------------------------ the whole scan path


def _scan_function(predictor, num_points: int | None, overrides: dict, model=None):
    """(scan(points, n, ring) -> labels, the bucket N_max, the sidecar's entries) of the
    `Predictor`'s device program with its weights and TTA transforms as constants;
    `model`: the network to trace (default: the predictor's under `opts.dtype`)."""
    opts = predictor.options(**{**overrides, "path": "device"})
    n_max = device.bucket_size(num_points or opts.point_bucket, opts.point_bucket)
    spec = predictor.device_spec(opts)
    model = predictor.model_under(opts.dtype) if model is None else model
    variables = {"params": jax.device_get(predictor.params),
                 "batch_stats": jax.device_get(predictor.batch_stats)}  # fmt: skip
    mats, shifts, moved = predictor.device_transforms(opts)

    def forward(params, batch_stats, images):
        return model.apply(variables, images, train=False)

    def scan(points, n, ring):
        return device.scan_to_labels(
            forward, None, None, points, n, ring, mats, shifts, moved, spec
        )

    settings = opts.settings()
    meta = {
        "bucket": n_max,
        "inputs": {"points": [n_max, 4], "n": [], "ring": [n_max]},
        "outputs": {"labels": [n_max]},
        "rows": predictor.rows,
        "settings": {k: settings[k] for k in SCAN_SETTINGS},
    }
    return scan, n_max, meta


def _scan_args(n_max: int) -> tuple:
    return (
        jax.ShapeDtypeStruct((n_max, 4), jnp.float32),
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((n_max,), jnp.int32),
    )


def export_scan_program(
    predictor,
    path: str | os.PathLike,
    num_points: int | None = None,
    *,
    platforms: Sequence[str] | None = None,
    **overrides,
) -> pathlib.Path:
    """Serialize the whole path from a scan's points to its labels (the `Predictor`'s
    device program, `inference_device.py`: projection, STR views and RangePost sub-clouds,
    TTA votes, the forward, kNN / NLA, the votes' merge, the per-point gather) for scans of
    up to `num_points` points (default: one `inference.point_bucket`; rounded up to a
    multiple of it: the bucket N_max). The weights and the TTA transforms are constants
    inside; the program is ``(points [N_max, 4] float32, n [] int32, ring [N_max] int32)
    -> labels [N_max] int32`` (rows >= n padding, labelled 0; `ring` read only when the
    model's rows are by ring). `overrides`: `Predictor` options (num_sub, postprocess,
    tta_votes, ...). `<path>.json` records the bucket, the inputs, the settings and how
    the points are projected. Returns the path written.

    The file holds the semantic labels; the device program's panoptic grouping (a
    `Predictor` option there) is not exported.
    """
    scan, n_max, meta = _scan_function(predictor, num_points, overrides)
    kw = {} if platforms is None else {"platforms": tuple(platforms)}
    # Traced here with the pure-JAX forms, as every exported file must be (export_forward).
    with cpu_kernels.disabled():
        exported = jax.export.export(jax.jit(scan), **kw)(*_scan_args(n_max))
    path = storage.path(path)
    storage.write_bytes(path, exported.serialize())
    meta = {"format": SCAN_FORMAT, **meta, "platforms": list(exported.platforms)}
    _write_metadata(path, meta, predictor.label_set.class_names, predictor.config.data)
    return path


def check_scan(n_max: int, data, seed: int = 0) -> tuple[np.ndarray, int]:
    """(points [n_max, 4], n): a deterministic check scan of 0.9 n_max points spread over
    the sensor's field of view (`data`: a config's data group), 1 to 60 m away."""
    rng = np.random.default_rng(seed)
    n = max(int(0.9 * n_max), 1)
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.radians(rng.uniform(float(data.fov_down), float(data.fov_up), n))
    r = rng.uniform(1.0, 60.0, n)
    pts = np.zeros((n_max, 4), np.float32)
    pts[:n, 0], pts[:n, 1] = r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az)
    pts[:n, 2], pts[:n, 3] = r * np.sin(el), rng.uniform(0.0, 1.0, n)
    return pts, n


def export_scan_onnx(
    predictor,
    path: str | os.PathLike,
    num_points: int | None = None,
    *,
    opset: int = SCAN_ONNX_OPSET,
    check: bool = True,
    **overrides,
) -> pathlib.Path:
    """The whole scan path of :func:`export_scan_program` as an ONNX model (inputs
    ``points [N_max, 4]`` float32, ``n []`` int32, ``ring [N_max]`` int32; output
    ``labels [N_max]`` int32), the network in float32 with the plain forms
    (:func:`deployable`, as :func:`export_onnx`). Every operator of the path converts:
    Atan / Asin for Eq. 1, ScatterElements with reduction "min" for closest-point-wins
    (hence opset 18), TopK for kNN, Gather, ArgMax. `check`: onnxruntime labels
    :func:`check_scan` as the jitted program of the same float32 network does, at most
    :data:`SCAN_ONNX_MISMATCH` of the points differing (ExportError otherwise; the
    fraction goes into the sidecar). Returns the path written."""

    _require_onnx()
    model = deployable(predictor.model_under(None))
    scan, n_max, meta = _scan_function(predictor, num_points, overrides, model)
    proto = _traced_onnx(scan, _scan_args(n_max), ("points", "n", "ring"), ("labels",),
                         opset, "rangeformer_jax_scan")  # fmt: skip
    path = storage.path(path)
    storage.write_bytes(path, proto.SerializeToString())
    meta = {"format": SCAN_ONNX_FORMAT, **meta, "opset": int(opset), "producer": _producer()}
    if check:
        pts, n = check_scan(n_max, predictor.config.data)
        ring = np.zeros(n_max, np.int32)
        with cpu_kernels.disabled():
            want = np.asarray(jax.jit(scan)(pts, np.int32(n), ring))[:n]
        session = onnx_session(path)
        feed = {"points": pts, "n": np.asarray(n, np.int32), "ring": ring}
        got = session.run(["labels"], feed)[0][:n]
        mismatch = float(np.mean(got != want))
        meta["check"] = {"points": n, "mismatch": mismatch, "tolerance": SCAN_ONNX_MISMATCH,
                         "runtime": _ort_version()}  # fmt: skip
        if not mismatch <= SCAN_ONNX_MISMATCH:
            raise ExportError(
                f"{path}: onnxruntime labels {mismatch:.2e} of the check scan's points "
                f"differently from the jitted program (> {SCAN_ONNX_MISMATCH:g})"
            )
    _check_onnx_file(path)
    _write_metadata(path, meta, predictor.label_set.class_names, predictor.config.data)
    return path


class ExportedScan:
    """A reloaded scan program: `fn(points [N, >=4], ring=None) -> labels [N]` for any
    N up to the bucket (padded here, as the `Predictor` pads)."""

    def __init__(self, exported: jax.export.Exported, metadata: dict[str, Any]):
        self.exported = exported
        self.metadata = metadata
        self.bucket = int(metadata["bucket"])
        self._call = jax.jit(exported.call)

    def __call__(self, points, ring=None) -> np.ndarray:
        points = np.asarray(points, np.float32)
        if points.ndim != 2 or points.shape[1] < 4:
            raise ValueError(f"exported scan program: points must be (N, >=4), got {points.shape}")
        n = points.shape[0]
        if n > self.bucket:
            raise ValueError(
                f"exported scan program: {n} points, more than its bucket of {self.bucket} "
                "(export again with a larger num_points)"
            )
        if self.metadata.get("rows") == "ring" and ring is None:
            raise ValueError("exported scan program: its rows are by ring; pass each point's ring")
        pts, rg = device.pad_inputs(points, ring, self.bucket)
        return np.asarray(self._call(pts, np.int32(n), rg))[:n]


# ----------------------------------------------------------------------------- ONNX


class ExportError(ValueError):
    """An export that cannot be made here (a missing package), or whose file does not
    compute what the model does."""


def onnx_missing() -> str | None:
    """Why `export_onnx` cannot run here (a missing package and how to install it), or
    None when it can."""
    for module in ("jax2onnx", "onnx", "onnxruntime"):
        if importlib.util.find_spec(module) is None:
            return f"{module} is not installed ({ONNX_INSTALL})"
    return None


def _require_onnx() -> None:
    why = onnx_missing()
    if why is not None:
        raise ExportError(f"ONNX export: {why}")


def deployable(model):
    """`model` as it is exported: float32 compute (the bfloat16 policies are this
    package's CPU and accelerator settings; a runtime makes its own reduced-precision
    engine from the float32 graph), without remat or query chunks (training-memory
    settings). Same parameters."""
    fields = model.__dataclass_fields__
    changes = {"dtype": jnp.float32, "matmul_dtype": None, "remat": False, "query_chunk": None}
    return model.clone(**{k: v for k, v in changes.items() if k in fields})


def output_names(model) -> tuple[str, ...]:
    """The exported outputs, in order: logits, and heatmap and offset for a panoptic model."""
    return ("logits", "heatmap", "offset") if getattr(model, "panoptic", False) else ("logits",)


def function_to_onnx(
    fn: Callable, input_shape: Sequence[int | None], names: Sequence[str], *,
    opset: int = ONNX_OPSET, model_name: str = "rangeformer_jax",
):  # fmt: skip
    """`onnx.ModelProto` of ``fn(images) -> tuple of arrays`` (one float32 input
    :data:`ONNX_INPUT` of `input_shape`, None for the dynamic batch axis "B"; outputs
    named `names`), traced by jax2onnx with the plain forms of `models.numerics` and
    without this package's CPU kernels."""
    spec = tuple("B" if d is None else int(d) for d in input_shape)
    return _traced_onnx(fn, [spec], [ONNX_INPUT], names, opset, model_name)


def _traced_onnx(fn, inputs, input_names, output_names, opset: int, model_name: str):
    """jax2onnx's `onnx.ModelProto` of `fn(*inputs)` (shapes, or ShapeDtypeStructs for
    other dtypes than float32), traced with the plain forms and without our CPU kernels."""
    _require_onnx()
    from jax2onnx import to_onnx

    # onnx_ir warns once per shape operand of a Reshape whose dtype it leaves unset (the
    # file is valid and runs, as export_onnx checks); quiet only while converting.
    serde = logging.getLogger("onnx_ir.serde")
    level = serde.level
    serde.setLevel(logging.ERROR)
    try:
        with cpu_kernels.disabled(), numerics.plain_forms():
            return to_onnx(
                fn, list(inputs), model_name=model_name, opset=int(opset),
                input_names=list(input_names), output_names=list(output_names),
            )  # fmt: skip
    except NotImplementedError as e:  # a JAX primitive without an ONNX conversion: name it
        raise ExportError(f"ONNX export: {e}") from e
    finally:
        serde.setLevel(level)


def onnx_model(
    model, params, batch_stats, image_shape: Sequence[int], *, batch: int | None = None,
    opset: int = ONNX_OPSET,
):  # fmt: skip
    """`onnx.ModelProto` of the inference forward (eval mode, weights as initializers) for
    images ``[batch, H, W, C]``, ``image_shape = (H, W, C)``; ``batch=None``: dynamic."""
    if len(image_shape) != 3 or min(image_shape) < 1:
        raise ValueError(f"ONNX export: image_shape must be (H, W, C) > 0, got {image_shape}")
    m = deployable(model)
    variables = {
        "params": jax.device_get(params),
        "batch_stats": jax.device_get(batch_stats if batch_stats is not None else {}),
    }
    names = output_names(model)

    def fn(images):
        out = m.apply(variables, images, train=False)
        return tuple(out[k] for k in names)

    return function_to_onnx(
        fn, (batch, *image_shape), names, opset=opset, model_name=type(model).__name__
    )


def onnx_session(model_or_path, threads: int | None = None):
    """An onnxruntime CPU `InferenceSession` of an `onnx.ModelProto` or a file;
    `threads`: its intra-op threads (default: onnxruntime's, one per core)."""
    _require_onnx()
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = int(threads)
    src = model_or_path
    if hasattr(src, "SerializeToString"):
        src = src.SerializeToString()
    elif storage.is_url(src):
        src = storage.path(src).read_bytes()
    else:
        src = str(src)
    return ort.InferenceSession(src, opts, providers=["CPUExecutionProvider"])


def run_onnx(session, images) -> dict[str, np.ndarray]:
    """{output name: array} of an onnxruntime session on float32 images [B, H, W, C]."""
    images = np.ascontiguousarray(images, np.float32)
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(names, {ONNX_INPUT: images}), strict=True))


def onnx_difference(got: dict, want: dict) -> float:
    """Largest |got - want| over the outputs `got` has, relative to max(1, max |want|)
    (the measure :data:`ONNX_TOLERANCE` bounds)."""
    worst = 0.0
    for k, g in got.items():
        w = np.asarray(want[k], np.float32)
        scale = max(1.0, float(np.max(np.abs(w))))
        worst = max(worst, float(np.max(np.abs(np.asarray(g) - w))) / scale)
    return worst


def check_images(shape: Sequence[int], seed: int = 0) -> np.ndarray:
    """Deterministic check input [B, H, W, 6]: standard normal channels, the existence
    channel 0/1 (a real scan's images give the same check; the tests use one)."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(tuple(shape)).astype(np.float32)
    x[..., -1] = x[..., -1] > 0
    return x


def export_onnx(
    model, params, batch_stats, image_shape: Sequence[int], path: str | os.PathLike, *,
    batch: int | None = None, opset: int = ONNX_OPSET, class_names=None, data_config=None,
    check: bool = True,
) -> pathlib.Path:  # fmt: skip
    """Write the inference forward as an ONNX model and its `<path>.json` sidecar.

    Args:
      model, params, batch_stats: the flax module and its variables.
      image_shape: (H, W, C) of one input image (fixed; the batch axis is dynamic unless
        `batch` is given).
      path: the .onnx file written (weights inside: about 4 bytes per parameter).
      opset: the ONNX opset (default :data:`ONNX_OPSET`), recorded in the file and the
        sidecar.
      class_names, data_config: as in :func:`export_forward`.
      check: run the written file in onnxruntime on :func:`check_images` (batch 2 when
        dynamic, so the dynamic axis is exercised) against the jitted forward of
        :func:`deployable` (`model` in float32, our XLA forms); ExportError
        when they differ by more than :data:`ONNX_TOLERANCE` (the difference goes into the
        sidecar).
    Returns:
      the path written.
    """

    from rangeformer_jax import models

    proto = onnx_model(model, params, batch_stats, image_shape, batch=batch, opset=opset)
    path = storage.path(path)
    storage.write_bytes(path, proto.SerializeToString())
    names = output_names(model)
    shapes = {o.name: [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim]
              for o in proto.graph.output}  # fmt: skip
    meta = {
        "format": ONNX_FORMAT,
        "input": ONNX_INPUT,
        "input_shape": ["B" if batch is None else int(batch), *map(int, image_shape)],
        "dynamic_axes": {ONNX_INPUT: {"0": "B"}} if batch is None else {},
        "outputs": {k: shapes[k] for k in names},
        "opset": int(opset),
        "producer": _producer(),
        "onnx_ir_version": int(proto.ir_version),
    }
    if check:
        images = check_images((2 if batch is None else batch, *image_shape))
        want = models.make_forward(deployable(model))(params, batch_stats or {}, images)
        got = run_onnx(onnx_session(path), images)
        diff = onnx_difference(got, want)
        meta["check"] = {"images": list(images.shape), "max_difference": diff,
                         "tolerance": ONNX_TOLERANCE, "runtime": _ort_version()}  # fmt: skip
        if not diff <= ONNX_TOLERANCE:
            raise ExportError(
                f"{path}: onnxruntime's outputs differ from the jitted forward by {diff:.2e} "
                f"(> {ONNX_TOLERANCE:g})"
            )
    _check_onnx_file(path)
    _write_metadata(path, meta, class_names, data_config)
    return path


def _check_onnx_file(path) -> None:
    """onnx's checker on the written file (a bucket's object read back)."""
    import onnx

    if storage.is_url(path):
        onnx.checker.check_model(onnx.load_from_string(storage.path(path).read_bytes()))
    else:
        onnx.checker.check_model(str(path))


def _producer() -> str:
    return f"jax2onnx {importlib.metadata.version('jax2onnx')}, jax {jax.__version__}"


def _ort_version() -> str:
    import onnxruntime

    return f"onnxruntime {onnxruntime.__version__}"


# ----------------------------------------------------------------------------- workdirs

FORMATS = ("onnx", "stablehlo")
SCAN_FORMATS = ("stablehlo_scan", "onnx_scan")


def export_scan(predictor, output_dir, fmt: str, *, num_points: int | None = None,
                opset: int | None = None) -> pathlib.Path:  # fmt: skip
    """OUTPUT_DIR/scan.jaxexport (`fmt` "stablehlo_scan": `export_scan_program`) or
    OUTPUT_DIR/scan.onnx ("onnx_scan": `export_scan_onnx`, `opset` default
    :data:`SCAN_ONNX_OPSET`) of a `Predictor` with its own settings, for scans of up to
    `num_points` points. Returns the file written."""
    if fmt not in SCAN_FORMATS:
        raise ValueError(f"scan export format {fmt!r}: choose one of {SCAN_FORMATS}")
    if num_points is not None and num_points < 1:
        raise ValueError(f"export num_points must be >= 1, got {num_points}")
    out = storage.path(output_dir)
    if fmt == "onnx_scan":
        opset = SCAN_ONNX_OPSET if opset is None else opset
        return export_scan_onnx(predictor, out / "scan.onnx", num_points, opset=opset)
    return export_scan_program(predictor, out / "scan.jaxexport", num_points)


def export_workdir(
    workdir, output_dir, fmt: str = "onnx", *, step: str | int = "best",
    batch: int | None = None, opset: int | None = None,
) -> pathlib.Path:  # fmt: skip
    """Export a training workdir's model (`step` as `checkpoint.restore_variables` takes
    it) to OUTPUT_DIR/model.onnx (`fmt` "onnx": dynamic batch unless `batch`, `opset`
    default :data:`ONNX_OPSET`), OUTPUT_DIR/model.jaxexport ("stablehlo": batch `batch`,
    default 1), each with its `.json` sidecar (the scan path: `export_scan`). The input
    images are those the model was trained on (the workdir's data group: H x W / STR
    views, its normalisation). Returns the file written."""
    from rangeformer_jax import checkpoint, models
    from rangeformer_jax.data import datasets

    if fmt not in FORMATS:
        raise ValueError(f"export format {fmt!r}: choose one of {FORMATS}")
    if batch is not None and batch < 1:
        raise ValueError(f"export batch must be >= 1, got {batch}")
    if fmt in SCAN_FORMATS:
        raise ValueError(f"export format {fmt!r} is the scan path's: use export_scan")
    variables, cfg, _ = checkpoint.restore_variables(workdir, step)
    model = models.build(cfg.model)
    image = models.input_shape(cfg.data)[1:]
    kw = dict(class_names=datasets.get(cfg.data.dataset).label_set.class_names,
              data_config=cfg.data)  # fmt: skip
    out = storage.path(output_dir)
    params, stats = variables["params"], variables["batch_stats"]
    if fmt == "onnx":
        opset = ONNX_OPSET if opset is None else opset
        return export_onnx(model, params, stats, image, out / "model.onnx", batch=batch,
                           opset=opset, **kw)  # fmt: skip
    return export_forward(model, params, stats, (batch or 1, *image), out / "model.jaxexport", **kw)


def describe(path: str | os.PathLike) -> str:
    """One line about an export, from its sidecar: format, input and outputs, and for ONNX
    the opset and onnxruntime's check."""
    meta = json.loads(storage.path(f"{path}.json").read_text())
    dims = lambda shape: "x".join(str(d) for d in shape)  # noqa: E731
    if meta["format"] in (SCAN_FORMAT, SCAN_ONNX_FORMAT):
        st = meta["settings"]
        kind = "jax.export" if meta["format"] == SCAN_FORMAT else f"ONNX opset {meta['opset']}"
        line = (f"{kind} scan program: up to {meta['bucket']} points (x, y, z, intensity) "
                f"in, labels out; rows by {meta['rows']}, {st['num_sub']} sub-cloud(s), "
                f"{st['str_views']} STR view(s), {st['tta_votes']} vote(s), "
                f"{st['postprocess']} post-processing")  # fmt: skip
        if "check" in meta:
            c = meta["check"]
            line += (f"; {c['runtime']} on a {c['points']}-point check scan: "
                     f"{c['mismatch']:.1e} of its labels not the jitted program's")  # fmt: skip
        return line
    outs = ", ".join(f"{k} {dims(v)}" for k, v in meta["outputs"].items())
    if meta["format"] != ONNX_FORMAT:
        return f"jax.export, input {dims(meta['input_shape'])}, outputs {outs}"
    line = f"ONNX opset {meta['opset']}, input {meta['input']} {dims(meta['input_shape'])}, "
    line += f"outputs {outs}"
    if "check" in meta:
        c = meta["check"]
        line += (f"; {c['runtime']} on {dims(c['images'])} images: {c['max_difference']:.1e} "
                 f"from the jitted forward (tolerance {c['tolerance']:g})")  # fmt: skip
    return line
