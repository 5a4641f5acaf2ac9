"""Semantic and panoptic metrics as the official benchmark scripts compute them (paper §4:
mIoU for semantic, PQ / PQ† / SQ / RQ for panoptic segmentation).

* ``confusion_matrix`` is jit-able and additive: sum it over batches, or ``psum`` it
  over devices, then derive IoUs once. Convention: ``cm[gt, pred]`` (rows = ground
  truth, columns = prediction). It works on any shape, so pixel level (range images
  with the projection mask) and point level (per-point predictions, padded to a fixed
  size with a mask) use the same function.
* ``iou_from_confusion`` / ``miou``: the semantic-kitti-api (``np_ioueval.iouEval``, as
  ``evaluate_semantics.py`` drives it, and ``eval_np.PanopticEval.getSemIoU``): points
  whose ground truth is an ignored class are dropped; a point of class c predicted as
  an ignored class is a false negative of c. mIoU averages all non-ignored classes (19
  for SemanticKITTI), absent classes counting 0.
* ``miou_present``: the nuScenes-lidarseg devkit (``nuscenes.eval.lidarseg``,
  ``ConfusionMatrix.get_mean_iou``): the ignored rows *and* columns are dropped and the
  mean runs over the classes with TP + FP + FN > 0 (present in the ground truth or the
  prediction). On a split where every class occurs it equals ``miou`` for predictions
  that never use the ignore class.
* ``PanopticEvaluator`` (numpy) accumulates PQ / SQ / RQ per class over scans exactly as
  ``evaluate_panoptic.py`` with ``eval_np.PanopticEval`` (and the nuScenes panoptic
  devkit, which uses the same class) computes them; ``segment_ids`` builds its segment
  identity from raw semantic ids and instance ids.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from rangeformer_jax.data import labels as labels_lib

IGNORE_ID = labels_lib.IGNORE_ID


# --------------------------------------------------------------------------- semantic


def confusion_matrix(
    pred: jax.Array, label: jax.Array, num_classes: int, mask: jax.Array | None = None
) -> jax.Array:
    """[C, C] counts cm[gt, pred] over the entries where ``mask`` is true (int32; int64
    for host inputs).

    pred, label: int arrays of the same (any) shape; entries with a value outside
    [0, num_classes) in either are not counted. jit-able (fixed output shape),
    additive over batches and devices (``jax.lax.psum``). int32 holds 2.1e9 points.
    Host (numpy) inputs are counted by numpy into int64: eager jax ops would compile once
    per new point count, i.e. for nearly every scan of an evaluation.
    """
    if pred is None or label is None or np.shape(pred) != np.shape(label):
        raise ValueError(
            f"confusion_matrix: pred shape {np.shape(pred)} != label shape {np.shape(label)}"
        )
    if mask is not None and np.shape(mask) != np.shape(pred):
        raise ValueError(
            f"confusion_matrix: mask shape {np.shape(mask)} != pred shape {np.shape(pred)}"
        )
    if not any(isinstance(a, jax.Array) for a in (pred, label, mask)):
        pred = np.asarray(pred).reshape(-1).astype(np.int64)
        label = np.asarray(label).reshape(-1).astype(np.int64)
        ok = (pred >= 0) & (pred < num_classes) & (label >= 0) & (label < num_classes)
        if mask is not None:
            ok &= np.asarray(mask).reshape(-1).astype(bool)
        counts = np.bincount(label[ok] * num_classes + pred[ok], minlength=num_classes**2)
        return counts.reshape(num_classes, num_classes)
    pred = jnp.asarray(pred)
    label = jnp.asarray(label)
    pred = pred.reshape(-1).astype(jnp.int32)
    label = label.reshape(-1).astype(jnp.int32)
    ok = (pred >= 0) & (pred < num_classes) & (label >= 0) & (label < num_classes)
    if mask is not None:
        ok = ok & jnp.asarray(mask).reshape(-1).astype(bool)
    idx = jnp.where(ok, label * num_classes + pred, 0)
    counts = jnp.zeros(num_classes * num_classes, jnp.int32).at[idx].add(ok.astype(jnp.int32))
    return counts.reshape(num_classes, num_classes)


def _xp(a):
    """numpy for host arrays (fast, exact int64 counts), jax.numpy for jax arrays/tracers."""
    return jnp if isinstance(a, jax.Array) else np


def _include_mask(num_classes: int, ignore_ids: Sequence[int]) -> np.ndarray:
    inc = np.ones(num_classes, bool)
    inc[list(ignore_ids)] = False
    return inc


def _strip_ignored(cm, ignore_ids: Sequence[int], ignore_predicted: bool = False):
    xp = _xp(cm)
    cm = xp.asarray(cm)
    if cm.ndim != 2 or cm.shape[0] != cm.shape[1]:
        raise ValueError(f"confusion matrix: expected a square [C, C] array, got {cm.shape}")
    inc = _include_mask(cm.shape[0], ignore_ids)
    keep = inc[:, None] & (inc[None, :] if ignore_predicted else np.ones((1, cm.shape[0]), bool))
    dtype = np.float64 if xp is np else jnp.float32
    return cm.astype(dtype) * keep


def _iou(cm, ignore_ids: Sequence[int], ignore_predicted: bool):
    """(per-class IoU [C], TP + FP + FN [C]) of a [gt, pred] confusion matrix."""
    xp = _xp(cm)
    cm = _strip_ignored(cm, ignore_ids, ignore_predicted)
    tp = xp.diagonal(cm)
    union = xp.sum(cm, axis=1) + xp.sum(cm, axis=0) - tp
    if ignore_predicted and xp is np:
        # The devkit divides by the union cast to float32 (exact below 2**24 points).
        denom = union.astype(np.float32).astype(np.float64)
    else:
        denom = union
    return xp.where(union > 0, tp / xp.maximum(denom, 1), 0.0), union


def iou_from_confusion(
    cm, ignore_ids: Sequence[int] = (IGNORE_ID,), ignore_predicted: bool = False
):
    """Per-class IoU = TP/(TP+FP+FN) [C] as the semantic-kitti-api computes it.

    The ground-truth rows of the ignored classes are dropped, so a point predicted as an
    ignored class counts as a false negative of its true class (``np_ioueval``:
    ``conf[:, ignore] = 0`` on its [pred, gt] matrix). ``ignore_predicted`` also drops
    the ignored columns (the nuScenes-lidarseg devkit's ``ConfusionMatrix``). Classes with
    TP+FP+FN = 0 (and the ignored ones) get 0. numpy in, numpy out; a jax array in (also
    under jit), a jax array out.
    """
    return _iou(cm, ignore_ids, ignore_predicted)[0]


def miou(cm, ignore_ids: Sequence[int] = (IGNORE_ID,)):
    """Mean IoU over all non-ignored classes, absent ones counting 0 (semantic-kitti-api
    ``evaluate_semantics.py``: 19 classes for SemanticKITTI)."""
    iou = iou_from_confusion(cm, ignore_ids)
    return _xp(cm).mean(iou[_include_mask(iou.shape[0], ignore_ids)])


def present_classes(cm, ignore_ids: Sequence[int] = (IGNORE_ID,)):
    """[C] bool: non-ignored classes with at least one ground-truth entry."""
    xp = _xp(cm)
    cm = xp.asarray(cm)
    return (xp.sum(cm, axis=1) > 0) & _include_mask(cm.shape[0], ignore_ids)


def scored_classes(cm, ignore_ids: Sequence[int] = (IGNORE_ID,)):
    """[C] bool: the classes ``miou_present`` averages (TP + FP + FN > 0 once the ignored
    rows and columns are dropped)."""
    return _iou(cm, ignore_ids, True)[1] > 0


def miou_present(cm, ignore_ids: Sequence[int] = (IGNORE_ID,)):
    """The nuScenes-lidarseg devkit's mIoU (``ConfusionMatrix.get_mean_iou``): ignored
    rows and columns dropped, mean over the classes with TP + FP + FN > 0, i.e. present
    in the ground truth or the prediction (0 if none)."""
    xp = _xp(cm)
    iou, union = _iou(cm, ignore_ids, True)
    pres = union > 0
    n = xp.sum(pres)
    return xp.where(n > 0, xp.sum(xp.where(pres, iou, 0.0)) / xp.maximum(n, 1), 0.0)


def segment_ids(raw, instance) -> np.ndarray:
    """(N,) int64 segment identity of points from their raw semantic ids and instance ids:
    ``instance << 32 | raw``.

    The official panoptic scripts pass a full label per point as its instance id and
    segment each class by it: ``evaluate_panoptic.py`` the SemanticKITTI label
    (instance << 16 | raw id) of the ground truth and of the submission, the nuScenes
    devkit (``nuscenes.eval.panoptic``) the panoptic value (class * 1000 + instance). Both
    are one-to-one in (raw id, instance id), and so is this value: it gives the same
    segments. Hence a class that merges several raw ids has one ground-truth segment per
    raw id (SemanticKITTI road: road 40 and lane-marking 60), and a stuff point with an
    instance id is a segment of its own. A prediction's raw id is a function of its class
    (the inverse learning map, or the class itself on nuScenes), so its segments are
    (class, instance).
    """
    raw = np.asarray(raw).reshape(-1).astype(np.int64)
    instance = np.asarray(instance).reshape(-1).astype(np.int64)
    if raw.shape != instance.shape:
        raise ValueError(f"segment_ids: {raw.shape[0]} raw ids for {instance.shape[0]} instances")
    if raw.size and (raw.min() < 0 or raw.max() >= 2**32 or instance.min() < 0):
        raise ValueError("segment_ids: raw ids must be in [0, 2**32), instance ids >= 0")
    if instance.size and instance.max() >= 2**31:
        raise ValueError("segment_ids: instance ids must be < 2**31")
    return instance << 32 | raw


class PanopticEvaluator:
    """Panoptic quality on points, accumulated over scans, as the semantic-kitti-api's
    ``evaluate_panoptic.py`` computes it with ``eval_np.PanopticEval`` (the nuScenes
    panoptic devkit runs the same class).

    ``add`` takes, per point, train ids and a *segment id* for the prediction and the
    ground truth. The segment id is the identity the official script passes as the
    instance id: the full label of the file, or ``segment_ids(raw, instance)``, which
    segments the points alike (see there). Per scan: points whose ground-truth class is
    ignored are dropped; within each non-ignored class, a segment is the set of its
    points that share a segment id (id 0 included: the script's +1 offset only keeps 0
    from meaning "no segment"), for stuff and things alike; points predicted as an ignored
    class belong to no segment. A ground-truth and a predicted segment of the same class
    match when IoU > 0.5 (unique by construction); TP adds the IoU; an unmatched segment
    is a FN (ground truth) / FP (prediction) only if it has >= ``min_points`` points (50
    SemanticKITTI, 15 nuScenes: the scripts' defaults). Per class SQ = ΣIoU/TP,
    RQ = TP/(TP + ½FP + ½FN), PQ = SQ·RQ; the semantic confusion matrix over the same
    points gives IoU (``iou_from_confusion``, ``getSemIoU``).

    ``merge_stuff=True`` is not the official metric: it replaces every stuff point's
    segment id by 0 in both, one segment per stuff class and scan, which scores a stuff
    class whose ground truth spans several raw ids (road and lane-marking) as one region.
    """

    def __init__(
        self,
        num_classes: int,
        thing_ids: Sequence[int],
        ignore_ids: Sequence[int] = (IGNORE_ID,),
        min_points: int = 50,
        class_names: Sequence[str] | None = None,
        merge_stuff: bool = False,
    ):
        self.num_classes = int(num_classes)
        self.thing_ids = tuple(int(c) for c in thing_ids)
        self.ignore_ids = tuple(int(c) for c in ignore_ids)
        self.min_points = int(min_points)
        self.class_names = tuple(class_names) if class_names is not None else None
        self.merge_stuff = bool(merge_stuff)
        include = _include_mask(self.num_classes, self.ignore_ids)
        self.is_thing = np.zeros(self.num_classes, bool)
        self.is_thing[list(self.thing_ids)] = True
        self.is_thing &= include
        self.is_stuff = include & ~self.is_thing
        self.include = include
        self.reset()

    @classmethod
    def from_labels(
        cls, labels: labels_lib.LabelSet, min_points: int | None = None, merge_stuff=False
    ):
        """Evaluator for a dataset's label set (min_points 50 KITTI, 15 nuScenes)."""
        return cls(
            labels.num_classes,
            labels.thing_ids,
            (labels_lib.IGNORE_ID,),
            labels.min_points if min_points is None else min_points,
            labels.class_names,
            merge_stuff,
        )

    def reset(self) -> None:
        c = self.num_classes
        self.tp = np.zeros(c, np.int64)
        self.fp = np.zeros(c, np.int64)
        self.fn = np.zeros(c, np.int64)
        self.iou_sum = np.zeros(c, np.float64)
        self.confusion = np.zeros((c, c), np.int64)

    COUNTS = ("tp", "fp", "fn", "iou_sum", "confusion")

    def counts(self) -> dict[str, np.ndarray]:
        """The accumulated counts (copies), which `merge` adds to another evaluator's."""
        return {k: getattr(self, k).copy() for k in self.COUNTS}

    def merge(self, counts: dict[str, np.ndarray]) -> None:
        """Add `counts()` of an evaluator of the same classes (e.g. one scan's)."""
        for k in self.COUNTS:
            setattr(self, k, getattr(self, k) + counts[k])

    def _check(self, name: str, a, n: int | None) -> np.ndarray:
        a = np.asarray(a).reshape(-1)
        if n is not None and a.shape[0] != n:
            raise ValueError(f"PanopticEvaluator.add {name}: {a.shape[0]} points, expected {n}")
        if not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"PanopticEvaluator.add {name}: integer ids expected, got {a.dtype}")
        return a

    def add(self, pred_sem, pred_seg, gt_sem, gt_seg) -> None:
        """Accumulate one scan: per-point integer arrays of equal length, train ids
        (``*_sem``) and segment ids (``*_seg``, class docstring)."""
        gt_sem = self._check("gt_sem", gt_sem, None)
        n = gt_sem.shape[0]
        pred_sem = self._check("pred_sem", pred_sem, n)
        pred_seg = self._check("pred_seg", pred_seg, n)
        gt_seg = self._check("gt_seg", gt_seg, n)
        c = self.num_classes
        for name, a in (("pred_sem", pred_sem), ("gt_sem", gt_sem)):
            if n and (a.min() < 0 or a.max() >= c):
                raise ValueError(
                    f"PanopticEvaluator.add {name}: class ids must be in [0, {c}), got "
                    f"[{a.min()}, {a.max()}]"
                )
        keep = ~np.isin(gt_sem, self.ignore_ids)
        pred_sem, gt_sem = pred_sem[keep].astype(np.int64), gt_sem[keep].astype(np.int64)
        pred_seg, gt_seg = pred_seg[keep].astype(np.int64), gt_seg[keep].astype(np.int64)
        if self.merge_stuff:
            pred_seg = np.where(self.is_stuff[pred_sem], 0, pred_seg)
            gt_seg = np.where(self.is_stuff[gt_sem], 0, gt_seg)
        self.confusion += np.bincount(gt_sem * c + pred_sem, minlength=c * c).reshape(c, c)
        self._add_segments(pred_sem, pred_seg, gt_sem, gt_seg)

    @staticmethod
    def _segments(sem, seg):
        """(class of each segment, segment index per point, points per segment): a segment
        is a (class, segment id) pair."""
        ids, seg_idx = np.unique(seg, return_inverse=True)
        keys, idx, counts = np.unique(
            sem * max(len(ids), 1) + seg_idx.reshape(-1), return_inverse=True, return_counts=True
        )
        return keys // max(len(ids), 1), idx.reshape(-1), counts

    def _add_segments(self, pred_sem, pred_seg, gt_sem, gt_seg) -> None:
        c = self.num_classes
        gt_cls, gt_idx, gt_counts = self._segments(gt_sem, gt_seg)
        pred_ok = self.include[pred_sem]
        pred_cls, idx, pred_counts = self._segments(pred_sem[pred_ok], pred_seg[pred_ok])
        pred_idx = np.full(gt_sem.shape[0], -1, np.int64)
        pred_idx[pred_ok] = idx
        same = pred_ok & (pred_sem == gt_sem)
        m = max(len(pred_cls), 1)
        pairs, inter = np.unique(gt_idx[same] * m + pred_idx[same], return_counts=True)
        g, p = pairs // m, pairs % m
        iou = inter / (gt_counts[g] + pred_counts[p] - inter)
        match = iou > 0.5
        matched_gt = np.zeros(len(gt_cls), bool)
        matched_pred = np.zeros(len(pred_cls), bool)
        matched_gt[g[match]] = True
        matched_pred[p[match]] = True
        self.tp += np.bincount(gt_cls[g[match]], minlength=c)
        self.iou_sum += np.bincount(gt_cls[g[match]], weights=iou[match], minlength=c)
        fn_seg = ~matched_gt & (gt_counts >= self.min_points)
        fp_seg = ~matched_pred & (pred_counts >= self.min_points)
        self.fn += np.bincount(gt_cls[fn_seg], minlength=c)
        self.fp += np.bincount(pred_cls[fp_seg], minlength=c)

    def per_class(self) -> dict[str, np.ndarray]:
        """Per-class [C] arrays pq, sq, rq, iou, tp, fp, fn, present (ignored classes 0)."""
        tp = self.tp.astype(np.float64)
        sq = np.where(tp > 0, self.iou_sum / np.maximum(tp, 1), 0.0)
        den = tp + 0.5 * self.fp + 0.5 * self.fn
        rq = np.where(den > 0, tp / np.where(den > 0, den, 1), 0.0)
        pq = sq * rq
        iou = iou_from_confusion(self.confusion, self.ignore_ids)
        present = self.include & ((self.tp + self.fp + self.fn) > 0)
        zero = ~self.include
        for a in (sq, rq, pq, iou):
            a[zero] = 0.0
        return {
            "pq": pq,
            "sq": sq,
            "rq": rq,
            "iou": iou,
            "tp": self.tp.copy(),
            "fp": self.fp.copy(),
            "fn": self.fn.copy(),
            "present": present,
        }

    def results(self, present_only: bool = False) -> dict[str, float | np.ndarray]:
        """Aggregates: PQ, SQ, RQ, PQ_dagger, PQ/SQ/RQ _th and _st, mIoU, plus per class.

        As ``evaluate_panoptic.py`` (and the nuScenes panoptic devkit): means over all
        non-ignored classes, absent ones counting 0; PQ† = mean of PQ (things) and IoU
        (stuff); mIoU is ``PanopticEval.getSemIoU``'s. With ``present_only`` (not an
        official number), means over the classes with TP+FP+FN > 0 (mIoU over the
        classes present in the ground truth).
        """
        pc = self.per_class()
        sel = pc["present"] if present_only else self.include

        def mean(v, m):
            return float(np.mean(v[m])) if m.any() else 0.0

        dagger = np.where(self.is_thing, pc["pq"], pc["iou"])
        out: dict[str, float | np.ndarray] = {}
        for key in ("pq", "sq", "rq"):
            out[key.upper()] = mean(pc[key], sel)
            out[key.upper() + "_th"] = mean(pc[key], sel & self.is_thing)
            out[key.upper() + "_st"] = mean(pc[key], sel & self.is_stuff)
        out["PQ_dagger"] = mean(dagger, sel)
        miou_sel = (self.confusion.sum(axis=1) > 0) & self.include if present_only else self.include
        out["mIoU"] = mean(pc["iou"], miou_sel)
        out.update({f"per_class/{k}": v for k, v in pc.items()})
        return out

    def table(self, labels: labels_lib.LabelSet | None = None, present_only: bool = False) -> str:
        """Per-class PQ/SQ/RQ/IoU table with the aggregate rows."""
        pc = self.per_class()
        res = self.results(present_only)
        names = labels.class_names if labels is not None else self.class_names
        summary = {
            "all": {"PQ": res["PQ"], "SQ": res["SQ"], "RQ": res["RQ"], "IoU": res["mIoU"]},
            "things": {"PQ": res["PQ_th"], "SQ": res["SQ_th"], "RQ": res["RQ_th"]},
            "stuff": {"PQ": res["PQ_st"], "SQ": res["SQ_st"], "RQ": res["RQ_st"]},
            "PQ†": {"PQ": res["PQ_dagger"]},
        }
        rows = np.flatnonzero(pc["present"] if present_only else self.include)
        return format_table(
            {"PQ": pc["pq"], "SQ": pc["sq"], "RQ": pc["rq"], "IoU": pc["iou"]},
            names,
            class_ids=rows,
            summary=summary,
        )


# --------------------------------------------------------------------------- tables


def format_table(
    columns: Mapping[str, np.ndarray],
    labels: labels_lib.LabelSet | Sequence[str] | None,
    class_ids: Sequence[int] | None = None,
    summary: Mapping[str, Mapping[str, float]] | None = None,
    percent: bool = True,
    ignore_ids: Sequence[int] = (IGNORE_ID,),
) -> str:
    """Plain-text table: one row per class (names from ``labels``), one column per metric.

    columns: metric name -> [C] values; class_ids: rows to show (default every
    non-ignored class); summary: row name -> {metric: value} appended under a rule.
    Values are shown ×100 with one decimal when ``percent``; missing cells as "-".
    """
    if not columns:
        raise ValueError("format_table: no columns given")
    cols = {k: np.asarray(v, np.float64).reshape(-1) for k, v in columns.items()}
    num = {v.shape[0] for v in cols.values()}
    if len(num) != 1:
        raise ValueError(f"format_table: columns have different lengths {sorted(num)}")
    (c,) = num
    if isinstance(labels, labels_lib.LabelSet):
        names = list(labels.class_names)
    elif labels is None:
        names = [str(i) for i in range(c)]
    else:
        names = list(labels)
    if len(names) < c:
        raise ValueError(f"format_table: {len(names)} class names for {c} classes")
    if class_ids is None:
        class_ids = [i for i in range(c) if i not in ignore_ids]
    scale = 100.0 if percent else 1.0

    def cell(v):
        if v is None or not np.isfinite(v):
            return "-"
        return f"{v * scale:.1f}" if percent else f"{v:.4f}"

    header = ["class", *cols]
    body = [[names[i], *(cell(cols[k][i]) for k in cols)] for i in class_ids]
    tail = [[name, *(cell(vals.get(k)) for k in cols)] for name, vals in (summary or {}).items()]
    width = [max(len(r[j]) for r in [header, *body, *tail]) for j in range(len(header))]

    def line(r):
        return "  ".join(
            r[0].ljust(width[0]) if j == 0 else r[j].rjust(width[j]) for j in range(len(r))
        ).rstrip()

    rule = "-" * (sum(width) + 2 * (len(width) - 1))
    out = [line(header), rule, *map(line, body)]
    if tail:
        out += [rule, *map(line, tail)]
    return "\n".join(out)


def iou_table(cm, labels: labels_lib.LabelSet, present_only: bool = False) -> str:
    """Per-class IoU table with the mIoU row (API definitions) from a confusion matrix.

    A class absent from the ground truth shows "-" (its IoU is 0 when predicted, 0/0
    otherwise; the API's mIoU counts it as 0). When some classes are absent, a second
    summary row gives ``miou_present`` (the mean over the classes in the ground truth or
    the prediction), so a small split's table is not read as a model that fails on
    classes it never saw.
    """
    cm = np.asarray(cm)
    iou = np.asarray(iou_from_confusion(cm), np.float64)
    pres = np.asarray(present_classes(cm))
    keep = [i for i in range(cm.shape[0]) if i != IGNORE_ID]
    rows = np.flatnonzero(pres) if present_only else keep
    shown = np.where(pres, iou, np.nan)
    if present_only:
        summary = {"mIoU": {"IoU": float(miou_present(cm))}}
    else:
        summary = {"mIoU": {"IoU": float(miou(cm))}}
        num_present = int(np.asarray(scored_classes(cm))[keep].sum())
        if num_present < len(keep):
            summary[f"mIoU ({num_present} present)"] = {"IoU": float(miou_present(cm))}
    return format_table({"IoU": shown}, labels, class_ids=rows, summary=summary)
