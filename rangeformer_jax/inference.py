"""Inference: a jitted `Predictor`, RangePost, STR inference, kNN / NLA, TTA, panoptic
grouping (paper §3.2 "RangePost", §3.3 STR, appendix "Post-Processing Configuration").
The commands around it live apart: `predict.py` (--mode=predict: files, workdirs,
submissions), `evaluation.py` (--mode=eval), `commands.py` (what they share).

    predictor = Predictor.from_workdir("/tmp/demo")         # best, else latest checkpoint
    labels = predictor(points)                              # (N, 4) -> (N,) int32 train ids
    labels = predictor(points, ring=ring)                   # rows by ring (data.rows)
    labels = predictor(points, postprocess="nla", tta_votes=11)
    semantic, instance = predictor.predict_panoptic(points)  # panoptic models
    labels = predictor(points, path="device")               # one device program (below)
    for labels in predictor.stream(scans): ...              # device path, overlapped I/O

One scan runs as: (for each TTA vote: transform the points) -> split into `num_sub`
RangePost sub-clouds (points i::num_sub) -> rasterize each into `str_views` STR azimuth
views (`data.pipeline.eval_record`; with rows by ring, each point's ring follows it into
every vote and sub-cloud and places its row) -> all V = num_sub * str_views images of
all votes stacked along the batch axis and run through the jitted forward in chunks of a fixed
size (one compilation per chunk shape, whatever N is) -> each point takes its pixel's
prediction in its own sub-cloud / view (every point is placed exactly once) -> kNN or
NLA inside each image for the points that lost their pixel -> per-point probabilities
averaged over the votes. The options are the config's `inference` group
(rangeformer_jax/config.py), overridable per call. The forward is the jitted JAX one
(`backend="xla"`, compiled with XLA's CPU library fusions `cpu_fusion` on a CPU:
models/options.py) or its float32 ONNX export run by onnxruntime (`backend="onnxruntime"`:
export.onnx_model, the onnx extra), equal within 1e-4 (tests/test_onnx.py).

With path="device" (`inference_device.py`) the whole of the above, from the padded points
to the labels, is one jitted program compiled once per point bucket, equal to this
module's numpy stages label for label, panoptic grouping included (that module's
docstring says how); it has no record and no onnxruntime backend.

Decisions where the paper is silent:
  * The ignore class 0 is never predicted (its logit is masked). Points no view holds
    (non-finite, at the origin) take the scan's most frequent predicted class.
  * TTA: vote 0 is the identity; the others rotate about z (uniform angle), flip
    (none / x / y / both) and jitter (N(0, 0.1 m) clipped to ±0.3 m, smaller than the
    training jitter) with a fixed seed, so predictions are reproducible. A transform
    moves the points, and the probabilities are per point, so nothing is inverted.
  * With kNN / NLA and several votes, each vote contributes, per point, its pixel's
    softmax where the post-processing kept the pixel's label, and a one-hot vote for the
    label it chose otherwise (kNN is a hard vote). With one vote this is exactly the
    post-processed label.
  * Panoptic: instances come from the identity vote (`postprocess.panoptic_from_views`,
    centre heatmap + offsets); a point with an instance takes its instance's majority
    class, the others keep the semantic pipeline's label (with post-processing / TTA).

"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax
import ml_collections
import numpy as np

from rangeformer_jax import checkpoint, models
from rangeformer_jax import config as config_lib
from rangeformer_jax import inference_device as device
from rangeformer_jax import postprocess as pp
from rangeformer_jax.data import datasets, pipeline, projection
from rangeformer_jax.data.labels import IGNORE_ID
from rangeformer_jax.models import options as model_options

log = logging.getLogger("rangeformer_jax")

POSTPROCESS = ("none", "knn", "nla")
FIT_CHECKS = ("warn", "strict", "off")
BACKENDS = ("xla", "onnxruntime")
PATHS = ("numpy", "device")  # where rasterization and post-processing run (module docstring)


class SensorFitError(Exception):
    """A scan that does not fit the model's projection, with inference.fit_check="strict"."""


@dataclasses.dataclass(frozen=True)
class Options:
    """Resolved per-call inference options (the `inference` config group)."""

    num_sub: int
    str_views: int
    postprocess: str
    knn_k: int
    knn_window: int
    knn_sigma: float
    knn_cutoff: float
    knn_rule: str
    nla_window: int
    tta_votes: int
    tta_seed: int
    tta_jitter_std: float
    tta_jitter_clip: float
    votes_per_batch: int
    point_bucket: int
    fit_check: str = "warn"
    dtype: str | None = None  # compute-dtype policy of the forward; None = model.dtype
    backend: str = "xla"  # xla | onnxruntime (BACKENDS)
    cpu_fusion: str | None = None  # XLA CPU library fusions; None = the default
    tta_transforms: tuple | None = None  # explicit [(mat 3x3, shift 3)] list (tests)
    path: str = "numpy"  # numpy | device (PATHS): host numpy stages, or one device program

    def settings(self) -> dict:
        """The options that decide a score, for records (JSON-able)."""
        d = dataclasses.asdict(self)
        d.pop("tta_transforms")
        if self.tta_transforms is not None:
            d["tta_transforms"] = "explicit"
        return d


def resolve_options(config, overrides: Mapping[str, Any] | None = None) -> Options:
    """The config's `inference` group (defaults from rangeformer_jax.config) with
    `overrides` applied, validated; str_views None means data.str_views."""
    d = config_lib.inference_config().to_dict()
    if "inference" in config and config.inference is not None:
        d.update({k: v for k, v in dict(config.inference).items() if k in d})
    fields = {f.name for f in dataclasses.fields(Options)}
    overrides = dict(overrides or {})
    bad = sorted(set(overrides) - fields)
    if bad:
        raise TypeError(f"Predictor: unknown option(s) {bad}; allowed {sorted(fields)}")
    d.update({k: v for k, v in overrides.items() if v is not None or k == "tta_transforms"})
    if d["str_views"] is None:
        d["str_views"] = int(config.data.str_views)
    if d["tta_votes"] is None:
        d["tta_votes"] = 1
    o = Options(**{k: v for k, v in d.items() if k in fields})
    _check_options(o, int(config.data.width))
    return o


def _check_options(o: Options, width: int) -> None:
    if o.postprocess not in POSTPROCESS:
        raise ValueError(f"postprocess={o.postprocess!r}: choose one of {POSTPROCESS}")
    if o.fit_check not in FIT_CHECKS:
        raise ValueError(f"fit_check={o.fit_check!r}: choose one of {FIT_CHECKS}")
    if o.knn_rule not in pp.KNN_RULES:
        raise ValueError(f"knn_rule={o.knn_rule!r}: choose one of {pp.KNN_RULES}")
    if o.backend not in BACKENDS:
        raise ValueError(f"backend={o.backend!r}: choose one of {BACKENDS}")
    if o.path not in PATHS:
        raise ValueError(f"path={o.path!r}: choose one of {PATHS}")
    if o.path == "device" and o.backend != "xla":
        raise ValueError(f"path='device' runs the xla backend's forward, not {o.backend!r}")
    if o.dtype is not None:
        model_options.resolve_policy(o.dtype)
        if o.backend == "onnxruntime" and model_options.resolve_policy(o.dtype) != "float32":
            raise ValueError(f"dtype={o.dtype!r}: the onnxruntime backend runs float32")
    model_options.check_cpu_fusion(o.cpu_fusion)
    for name in ("num_sub", "str_views", "tta_votes", "votes_per_batch", "point_bucket"):
        v = getattr(o, name)
        if not (isinstance(v, (int, np.integer)) and v >= 1):
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    if width % o.str_views or (width // o.str_views) % models.STRIDE:
        raise ValueError(
            f"str_views={o.str_views}: data.width={width} must split into views whose width "
            f"is a multiple of {models.STRIDE}"
        )
    if o.tta_transforms is not None and len(o.tta_transforms) != o.tta_votes:
        raise ValueError(
            f"tta_transforms has {len(o.tta_transforms)} entries for tta_votes={o.tta_votes}"
        )


def tta_transforms(
    votes: int, seed: int = 0, jitter_std: float = 0.1, jitter_clip: float = 0.3
) -> list[tuple[np.ndarray, np.ndarray]]:
    """`votes` rigid transforms (mat [3,3], shift [3]) applied as xyz @ mat + shift.

    Vote 0 is the identity; the others: rotation about z by a uniform angle, a flip
    (none / x / y / both, cycled) and a jitter N(0, jitter_std) clipped to ±jitter_clip
    (metres), from a generator seeded with `seed`.
    """
    rng = np.random.default_rng(seed)
    flips = np.array([[1, 1], [-1, 1], [1, -1], [-1, -1]], np.float64)
    out = [(np.eye(3, dtype=np.float32), np.zeros(3, np.float32))]
    for t in range(1, votes):
        a = rng.uniform(0.0, 2.0 * np.pi)
        c, s = np.cos(a), np.sin(a)
        mat = np.eye(3)
        mat[:2, :2] = np.array([[c, s], [-s, c]]) * flips[t % 4][None, :]
        shift = np.clip(rng.normal(0.0, jitter_std, 3), -jitter_clip, jitter_clip)
        out.append((mat.astype(np.float32), shift.astype(np.float32)))
    return out


def _apply_transform(points: np.ndarray, transform) -> np.ndarray:
    """xyz @ mat + shift with one rounding order, x m0j + y m1j + z m2j + tj summed left to
    right (a matmul's order is its library's), which the device path repeats exactly."""
    mat, shift = (np.asarray(a, np.float32) for a in transform)
    out = np.array(points, np.float32, copy=True)
    x, y, z = (np.ascontiguousarray(points[:, c], np.float32) for c in range(3))
    for j in range(3):
        out[:, j] = x * mat[0, j] + y * mat[1, j] + z * mat[2, j] + shift[j]
    return out


def _check_points(points) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 4:
        raise ValueError(
            f"points must have shape (N, >=4) (x, y, z, intensity), got {points.shape}"
        )
    if points.shape[0] == 0:
        raise ValueError("points: empty scan (0 points)")
    if not np.issubdtype(points.dtype, np.floating):
        raise ValueError(f"points must be floating point, got {points.dtype}")
    return points[:, :4].astype(np.float32, copy=False)


def _softmax(logits: np.ndarray) -> np.ndarray:
    z = logits - logits.max(axis=-1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=-1, keepdims=True)
    return z


_END = object()


def read_ahead(items: Iterable, read: Callable, depth: int = 1, name: str = "read-ahead"):
    """(item, read(item), None), or (item, None, the exception `read` raised), for each of
    `items` in order, with up to `depth` items read ahead in a thread while the caller works
    on the one before (file reads, decoding and transfers to the device release the GIL).
    An exception from iterating `items` itself comes last, as (None, None, exception). A
    caller that stops early stops the thread at its next item."""
    ready: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(x) -> bool:
        while not stop.is_set():
            try:
                ready.put(x, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce():
        try:
            for item in items:
                try:
                    got = (item, read(item), None)
                except BaseException as e:  # noqa: BLE001 - handed to the caller
                    got = (item, None, e)
                if not put(got):
                    return
        except BaseException as e:  # noqa: BLE001 - the items' own iterator failed
            if not put((None, None, e)):
                return
        put(_END)

    thread = threading.Thread(target=produce, name=name, daemon=True)
    thread.start()
    try:
        while (got := ready.get()) is not _END:
            yield got
    finally:
        stop.set()


@dataclasses.dataclass
class Prediction:
    """Everything one scan's prediction produced (`Predictor.predict`).

    labels: (N,) int32 train ids after post-processing and TTA.
    record: the identity vote's evaluation record (with the ground truth when given).
    pred_views: [V,H,W'] int32 argmax of the identity vote's views.
    outputs: the identity vote's model outputs (logits, and heatmap / offset when panoptic).
      On the device path (path="device") record and pred_views are None, outputs empty.
    proba: (N, C) vote-averaged probabilities (when asked for or with several votes).
    instance: (N,) int32 instance ids, 0 = none (panoptic models).
    fit: `projection.sensor_fit` of the scan, with its "problems" (None: fit_check off).
    """

    labels: np.ndarray
    record: pipeline.EvalRecord | None
    pred_views: np.ndarray | None
    outputs: dict
    proba: np.ndarray | None = None
    instance: np.ndarray | None = None
    fit: dict | None = None  # how the scan fits the projection (`Predictor.check_fit`)


class Predictor:
    """Per-point labels of whole scans from a trained network.

    Args:
      model: the flax module (`models.build(config.model)`).
      params, batch_stats: its variables.
      config: the full config (data: dataset, height, width, fov; model; the inference
        group for the defaults).
      **options: overrides of the `inference` group.
    """

    def __init__(self, model, params, batch_stats, config, **options):
        if not isinstance(config, ml_collections.ConfigDict):
            config = ml_collections.ConfigDict(dict(config))
        self.config = config
        self.model = model
        self.params = params
        self.batch_stats = batch_stats if batch_stats is not None else {}
        self.dataset = datasets.get(config.data.dataset)
        self.label_set = self.dataset.label_set
        self.num_classes = int(config.model.num_classes)
        if self.num_classes != self.label_set.num_classes:
            raise ValueError(
                f"config.model.num_classes={self.num_classes} but dataset "
                f"{config.data.dataset!r} has {self.label_set.num_classes} classes"
            )
        self.panoptic = bool(config.model.get("panoptic", False))
        self.rows = datasets.rows(config.data)  # "elevation" or "ring" (data.rows)
        self.defaults = resolve_options(config, options)
        self.fit_warned = False
        self._forwards: dict = {}
        self._data_configs: dict = {}
        self.last_timing: dict[str, float] = {}
        self.step: int | None = None

    @classmethod
    def from_workdir(cls, workdir, step: str | int = "best", config=None, **options):
        """Restore a training workdir's model: `step` "best" (the best validation
        checkpoint, else the latest), "latest", or a step number. `config` (default: the
        workdir's config.json) must describe the same model."""
        variables, cfg, at = checkpoint.restore_variables(workdir, step, config)
        log.info("restored %s at step %d", workdir, at)
        model = models.build(cfg.model)
        pred = cls(model, variables["params"], variables["batch_stats"], cfg, **options)
        pred.step = at
        return pred

    def settings(self) -> dict:
        """What decides this predictor's labels besides the weights, for records: the
        projection's rows and the default inference options (JSON-able)."""
        return {"rows": self.rows, **self.defaults.settings()}

    # ------------------------------------------------------------------ stages

    def options(self, **overrides) -> Options:
        """The defaults with per-call overrides applied (validated)."""
        if not overrides:
            return self.defaults
        merged = {**dataclasses.asdict(self.defaults), **overrides}
        return resolve_options(self.config, merged)

    def data_config(self, num_points: int, opts: Options) -> ml_collections.ConfigDict:
        """The `data` group for `pipeline.eval_record` (n_max padded to the point bucket)."""
        n_max = device.bucket_size(num_points, opts.point_bucket)
        if n_max not in self._data_configs:
            d = ml_collections.ConfigDict(self.config.data.to_dict(), type_safe=False)
            d.n_max = n_max
            self._data_configs[n_max] = d
        return self._data_configs[n_max]

    def rasterize(self, points: np.ndarray, opts: Options, semantic=None, instance=None, ring=None):
        """One stacked evaluation record (V views) per TTA vote; the ground truth, when
        given, goes into the identity vote's record. A vote moves the points, never their
        beams: every vote's record takes the same `ring` (rows by ring)."""
        transforms = opts.tta_transforms or tta_transforms(
            opts.tta_votes, opts.tta_seed, opts.tta_jitter_std, opts.tta_jitter_clip
        )
        data = self.data_config(points.shape[0], opts)
        kw = dict(num_sub=opts.num_sub, str_views=opts.str_views, panoptic=self.panoptic)
        out = []
        for t, tr in enumerate(transforms):
            identity = t == 0 and opts.tta_transforms is None
            pts = points if identity else _apply_transform(points, tr)
            gt = (semantic, instance) if t == 0 else (None, None)
            out.append(pipeline.eval_record(pts, gt[0], data, gt[1], ring=ring, **kw))
        return out

    def forward_fn(self, dtype: str | None = None, cpu_fusion: str | None = None):
        """The jitted forward of the model under compute-dtype policy `dtype` (a name of
        models/options.py; None: the model's own) and XLA CPU fusion setting `cpu_fusion`
        (None: the default), built once per pair."""
        policy = model_options.resolve_policy(dtype) if dtype is not None else None
        key = (policy, model_options.check_cpu_fusion(cpu_fusion))
        if key not in self._forwards:
            self._forwards[key] = models.make_forward(self.model_under(dtype), key[1])
        return self._forwards[key]

    def model_under(self, dtype: str | None):
        """The model under compute-dtype policy `dtype` (None: the predictor's own)."""
        if dtype is None:
            return self.model
        compute, operands = model_options.POLICIES[model_options.resolve_policy(dtype)]
        return self.model.clone(dtype=compute, matmul_dtype=operands)

    def onnx_forward(self, image_shape: tuple[int, int, int]):
        """``images -> outputs`` of the onnxruntime backend for images [B, *image_shape]:
        the float32 ONNX export of the forward (`export.onnx_model`, dynamic batch) in an
        onnxruntime CPU session, built once per image shape."""
        key = ("onnxruntime", tuple(int(d) for d in image_shape))
        if key not in self._forwards:
            from rangeformer_jax import export

            proto = export.onnx_model(self.model, self.params, self.batch_stats, key[1])
            session = export.onnx_session(proto)
            self._forwards[key] = lambda images: export.run_onnx(session, images)
        return self._forwards[key]

    def forward(
        self, images: np.ndarray, batch: int, dtype: str | None = None, backend: str = "xla",
        cpu_fusion: str | None = None,
    ) -> dict:  # fmt: skip
        """Model outputs of images [M,H,W',6], run in chunks of exactly `batch` images (the
        last one zero-padded) so that every call has the same shape; `dtype` and
        `cpu_fusion` as in :meth:`forward_fn` (backend "xla"), or by onnxruntime
        (:meth:`onnx_forward`, backend "onnxruntime")."""
        if backend == "onnxruntime":
            run = self.onnx_forward(images.shape[1:])
            forward = lambda params, batch_stats, x: run(x)  # noqa: E731
        else:
            forward = self.forward_fn(dtype, cpu_fusion)
        m = images.shape[0]
        chunks: dict[str, list] = {}
        for lo in range(0, m, batch):
            x = images[lo : lo + batch]
            if x.shape[0] < batch:
                x = np.concatenate([x, np.zeros((batch - x.shape[0],) + x.shape[1:], x.dtype)])
            out = forward(self.params, self.batch_stats, x)
            for k in ("logits", "heatmap", "offset"):
                if k in out:
                    chunks.setdefault(k, []).append(out[k])
        # one host transfer at the end, after all chunks were dispatched
        return {k: np.concatenate(jax.device_get(v))[:m] for k, v in chunks.items()}

    def postprocess_views(self, pred_views: np.ndarray, record, opts: Options) -> np.ndarray:
        """(num_points,) labels: each point's pixel prediction, refined by kNN / NLA
        inside its own view (`postprocess.views_to_points`)."""
        return pp.views_to_points(
            pred_views, record, opts.postprocess, self.num_classes,
            knn_k=opts.knn_k, knn_window=opts.knn_window, knn_sigma=opts.knn_sigma,
            knn_cutoff=opts.knn_cutoff, knn_rule=opts.knn_rule, nla_window=opts.nla_window,
        )  # fmt: skip

    def _vote(self, logits, preds, records, opts: Options, n: int) -> np.ndarray:
        """(n, C) probabilities averaged over the votes (module docstring)."""
        v = records[0].num_views
        total = np.zeros((n, self.num_classes), np.float32)
        for t, rec in enumerate(records):
            sl = slice(t * v, (t + 1) * v)
            lab = self.postprocess_views(preds[sl], rec, opts)
            prob = pipeline.points_from_views(_softmax(logits[sl]), rec, fill=0.0)
            if opts.postprocess != "none":
                own = pipeline.points_from_views(preds[sl], rec, fill=0)
                changed = np.flatnonzero(lab != own)
                prob[changed] = 0.0
                prob[changed, lab[changed]] = 1.0
            total += prob
        placed = total.sum(axis=1) > 0
        total[placed] /= total[placed].sum(axis=1, keepdims=True)
        return total

    def _fallback_class(self, placed_labels: np.ndarray) -> int:
        """The class of points no view holds (non-finite or at the sensor origin): the
        scan's most frequent predicted class, else the dataset's most frequent one. Never
        the ignore class, which benchmark servers reject (nuScenes) or score as a miss."""
        counts = np.bincount(placed_labels, minlength=self.num_classes)
        counts[IGNORE_ID] = 0
        if counts.any():
            return int(np.argmax(counts))
        freq = np.asarray(self.label_set.frequencies, np.float64).copy()
        freq[IGNORE_ID] = -1.0
        return int(np.argmax(freq))

    # ------------------------------------------------------------------ public

    def check_fit(
        self, points: np.ndarray, opts: Options, source: str | None = None, ring=None
    ) -> dict:
        """`projection.sensor_fit` of a scan against this model's projection and input
        normalisation, with its "problems": warned about once per Predictor (the first
        scan that has any), or raised (SensorFitError) with fit_check="strict". With rows
        by ring (`ring`, the points' beam indices) no point is clamped."""
        d = self.config.data
        up, down = float(d.fov_up), float(d.fov_down)
        fit = projection.sensor_fit(points, up, down, *datasets.normalization(d), ring=ring)
        fit["problems"] = projection.fit_problems(fit, up, down)
        if fit["problems"]:
            what = f"{source or 'a scan'} does not fit the model's projection: " + "; ".join(
                fit["problems"]
            )
            if opts.fit_check == "strict":
                raise SensorFitError(what + " (inference.fit_check='strict')")
            if not self.fit_warned:
                self.fit_warned = True
                log.warning("%s. Its labels there are unreliable; later scans are not "
                            "warned about (inference.fit_check)", what)  # fmt: skip
        return fit

    def predict(
        self, points, semantic=None, instance=None, want_proba: bool = False,
        group_instances: bool | None = None, source: str | None = None, ring=None,
        **overrides,
    ) -> Prediction:  # fmt: skip
        """The whole prediction of one scan (points (N, >=4) x, y, z, intensity); the
        ground truth `semantic` / `instance`, when given, is rasterized into the record
        for pixel-level scores. `group_instances` (default: for panoptic models) adds the
        instances, and their points take their instance's majority class. `source` names
        the scan in the fit check's messages and errors. `ring` (N,): each point's beam
        index (a nuScenes file's fifth column), required when the model places rows by
        ring (`self.rows`, data.rows), ignored otherwise."""
        opts = self.options(**overrides)
        points = _check_points(points)
        n = points.shape[0]
        if self.rows == "ring":
            ring = datasets.require_ring(ring, source or "the points")
            try:  # checked once here, where the scan can be named
                projection.ring_rows(ring, int(self.config.data.height), n)
            except ValueError as e:
                raise ValueError(f"{source or 'the points'}: {e}") from None
        else:
            ring = None
        fit = None if opts.fit_check == "off" else self.check_fit(points, opts, source, ring)
        if opts.path == "device":
            if semantic is not None or instance is not None:
                raise ValueError(
                    "path='device' gives labels, not the record that pixel scores need: "
                    "predict with ground truth on path='numpy'"
                )
            group = self.panoptic if group_instances is None else bool(group_instances)
            if group and not self.panoptic:
                raise ValueError("group_instances: the model has no panoptic head")
            return self._predict_device(points, ring, opts, want_proba, fit, group)
        t0 = time.perf_counter()
        records = self.rasterize(points, opts, semantic, instance, ring)
        t1 = time.perf_counter()
        v = records[0].num_views
        images = np.concatenate([r.range_image for r in records])
        batch = v * min(opts.votes_per_batch, len(records))
        outputs = self.forward(images, batch, opts.dtype, opts.backend, opts.cpu_fusion)
        t2 = time.perf_counter()
        logits = np.asarray(outputs["logits"], np.float32).copy()
        if opts.knn_rule != "peer":  # the peers' user.py takes the argmax over every class
            logits[..., IGNORE_ID] = -np.inf  # never predict the ignore class
        preds = np.argmax(logits, axis=-1).astype(np.int32)
        proba = None
        if len(records) == 1 and not want_proba:
            labels = self.postprocess_views(preds, records[0], opts)
            placed = records[0].point_view[:n] >= 0
        else:
            proba = self._vote(logits, preds, records, opts, n)
            labels = np.argmax(proba, axis=1).astype(np.int32)
            placed = proba.sum(axis=1) > 0
        labels[~placed] = self._fallback_class(labels[placed])
        result = Prediction(
            labels=labels, record=records[0], pred_views=preds[:v],
            outputs={k: a[:v] for k, a in outputs.items()}, proba=proba, fit=fit,
        )  # fmt: skip
        if self.panoptic if group_instances is None else group_instances:
            if not self.panoptic:
                raise ValueError("group_instances: the model has no panoptic head")
            inst, sem_inst = pp.panoptic_from_views(
                result.outputs, result.pred_views, result.record, self.label_set,
                return_semantic=True,
            )  # fmt: skip
            inst, sem_inst = inst[:n], sem_inst[:n]
            result.labels = np.where(inst > 0, sem_inst, labels).astype(np.int32)
            result.instance = inst.astype(np.int32)
        t3 = time.perf_counter()
        self.last_timing = {"rasterize": t1 - t0, "forward": t2 - t1, "postprocess": t3 - t2}
        return result

    # ------------------------------------------------------------------ device path

    def device_spec(
        self, opts: Options, want_proba: bool = False, group: bool = False
    ) -> device.Spec:
        """The static description of the device program for `opts` (`group`: with the
        panoptic grouping)."""
        d = self.config.data
        mean, std = datasets.normalization(d)
        freq = np.asarray(self.label_set.frequencies, np.float64).copy()
        freq[IGNORE_ID] = -1.0
        return device.Spec(
            height=int(d.height), width=int(d.width), fov_up=float(d.fov_up),
            fov_down=float(d.fov_down), rows_by_ring=self.rows == "ring",
            mean=tuple(float(x) for x in mean), std=tuple(float(x) for x in std),
            num_classes=self.num_classes, num_sub=int(opts.num_sub),
            str_views=int(opts.str_views), postprocess=opts.postprocess, knn_k=int(opts.knn_k),
            knn_window=int(opts.knn_window), knn_sigma=float(opts.knn_sigma),
            knn_cutoff=None if opts.knn_cutoff is None else float(opts.knn_cutoff),
            knn_rule=opts.knn_rule, nla_window=int(opts.nla_window),
            votes=int(opts.tta_votes), votes_per_batch=int(opts.votes_per_batch),
            fallback_class=int(np.argmax(freq)), want_proba=bool(want_proba),
            thing_ids=tuple(int(c) for c in self.label_set.thing_ids) if group else (),
        )  # fmt: skip

    def device_program(self, opts: Options, want_proba: bool = False, group: bool = False):
        """The jitted scan-to-labels program (`inference_device.build_program`) for
        `opts`, built once per spec and forward setting (it compiles once per bucket)."""
        spec = self.device_spec(opts, want_proba, group)
        policy = model_options.resolve_policy(opts.dtype) if opts.dtype is not None else None
        key = ("device", spec, policy, model_options.check_cpu_fusion(opts.cpu_fusion))
        if key not in self._forwards:
            model = self.model_under(opts.dtype)
            self._forwards[key] = device.build_program(model, spec, key[3])
        return self._forwards[key]

    def device_transforms(self, opts: Options) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mats [T,3,3], shifts [T,3], moved [T] bool) of the TTA votes: the program's
        inputs; vote 0 keeps the points as they are unless the transforms are explicit."""
        transforms = opts.tta_transforms or tta_transforms(
            opts.tta_votes, opts.tta_seed, opts.tta_jitter_std, opts.tta_jitter_clip
        )
        mats = np.stack([np.asarray(m, np.float32) for m, _ in transforms])
        shifts = np.stack([np.asarray(t, np.float32) for _, t in transforms])
        moved = np.ones(len(transforms), bool)
        moved[0] = opts.tta_transforms is not None
        return mats, shifts, moved

    def device_inputs(self, points: np.ndarray, ring, opts: Options):
        """(n, points [N_max,4], ring [N_max]) host arrays of one checked scan, padded to
        its point bucket."""
        n = points.shape[0]
        n_max = device.bucket_size(n, opts.point_bucket)
        return (n, *device.pad_inputs(points, ring, n_max))

    def _predict_device(
        self, points, ring, opts: Options, want_proba: bool, fit, group: bool = False
    ) -> Prediction:
        t0 = time.perf_counter()
        program = self.device_program(opts, want_proba, group)
        n, pts, rg = self.device_inputs(points, ring, opts)
        tta = self.device_transforms(opts)
        args = jax.device_put((pts, np.int32(n), rg, *tta))
        t1 = time.perf_counter()
        out = program(self.params, self.batch_stats, *args)
        out = jax.block_until_ready(out)
        t2 = time.perf_counter()
        labels, proba, inst = out if isinstance(out, tuple) else (out, None, None)
        labels = np.asarray(labels)[:n]
        proba = None if proba is None else np.asarray(proba)[:n]
        inst = None if inst is None else np.asarray(inst)[:n]
        t3 = time.perf_counter()
        self.last_timing = {"host": (t1 - t0) + (t3 - t2), "program": t2 - t1}
        return Prediction(labels, None, None, {}, instance=inst, proba=proba, fit=fit)

    def stream(self, scans, source: str | None = None, **overrides):
        """Labels (N,) int32 of each scan of `scans`, in order, on the device path
        (path="device"; semantic head only, as `__call__`): an iterable of points
        (N, >=4) or of (points, ring) pairs (rows by ring). A thread checks, pads and
        transfers scan k+1 while the program runs on scan k, and scan k+1's program is
        dispatched before scan k's labels are read back, so the device never waits for
        the host."""
        opts = self.options(**{**overrides, "path": "device"})
        program = self.device_program(opts)
        tta = jax.device_put(self.device_transforms(opts))
        h = int(self.config.data.height)

        def prepare(k_item):
            k, item = k_item
            points, ring = item if isinstance(item, tuple) else (item, None)
            name = f"{source or 'scan'} {k}"
            points = _check_points(points)
            if self.rows == "ring":
                ring = datasets.require_ring(ring, name)
                try:
                    projection.ring_rows(ring, h, points.shape[0])
                except ValueError as e:
                    raise ValueError(f"{name}: {e}") from None
            else:
                ring = None
            if opts.fit_check != "off":
                self.check_fit(points, opts, name, ring)
            n, pts, rg = self.device_inputs(points, ring, opts)
            return n, jax.device_put((pts, np.int32(n), rg))

        pending = None
        ahead = read_ahead(enumerate(scans), prepare, depth=2, name="predictor-stream")
        with contextlib.closing(ahead):  # the thread stops when the caller does
            for _, got, error in ahead:
                if error is not None:
                    if pending is not None:  # the scans before the bad one come out first
                        yield np.asarray(pending[1])[: pending[0]]
                    raise error
                n, (pts, n_dev, rg) = got
                out = program(self.params, self.batch_stats, pts, n_dev, rg, *tta)
                if pending is not None:
                    yield np.asarray(pending[1])[: pending[0]]
                pending = (n, out)
        if pending is not None:
            yield np.asarray(pending[1])[: pending[0]]

    def __call__(self, points: np.ndarray, ring=None, **overrides) -> np.ndarray:
        """(N,) int32 train ids of points (N, >=4) x, y, z, intensity (any N), from the
        semantic head alone (`predict_panoptic` adds the instance vote); `ring` as in
        `predict`."""
        return self.predict(points, group_instances=False, ring=ring, **overrides).labels

    def predict_proba(self, points: np.ndarray, ring=None, **overrides) -> np.ndarray:
        """(N, C) float32 per-point class probabilities averaged over the TTA votes; `argmax`
        of a row is the semantic pipeline's label, except for unplaceable points
        (non-finite, at the origin), whose rows are 0 and whose label is the scan's most
        frequent class."""
        res = self.predict(points, want_proba=True, group_instances=False, ring=ring, **overrides)
        return res.proba

    def predict_panoptic(
        self, points: np.ndarray, ring=None, **overrides
    ) -> tuple[np.ndarray, np.ndarray]:
        """(semantic (N,) int32, instance (N,) int32, 0 = none) for a panoptic model."""
        if not self.panoptic:
            raise ValueError("predict_panoptic: the model has no panoptic head (model.panoptic)")
        res = self.predict(points, ring=ring, **overrides)
        return res.labels, res.instance
