"""The one evaluator: validation during training, `--mode=eval` and the notebook.

    predictor = inference.Predictor.from_workdir("/tmp/demo")
    result = evaluation.evaluate(predictor, predictor.config.data, "val")
    result["point_miou"], result["settings"]

Every scan of the split goes through `Predictor.predict`, the same path as inference
(RangePost sub-clouds, STR views, kNN / NLA, TTA: the predictor's options), and is
scored against its full point labels (paper §4: mIoU over the classes; PQ / PQ† / SQ /
RQ for panoptic models). A result holds:

  point_miou          mIoU of the per-point predictions (post-processing, TTA)
  point_miou_present  the same over the classes present in the ground truth or prediction
  point_miou_raw      without post-processing: each point takes its own pixel's label
                      (the identity vote)
  pixel_miou          mIoU of the range-image pixels (the identity vote's views)
  point_iou           per-class IoU (class name -> IoU)
  pq, sq, rq, ...     panoptic models evaluated on labels with instances
  settings            the options that produced the numbers (split, step, inference)
  table               the per-class IoU table (and PQ table) as printed

The same predictor options on the same weights give the same numbers in every mode.
"""

from __future__ import annotations

import json
import logging
import pathlib
from typing import Any

import numpy as np

from rangeformer_jax import commands, distributed, inference, metrics
from rangeformer_jax.data import datasets, pipeline, storage
from rangeformer_jax.data.labels import IGNORE_ID

log = logging.getLogger("rangeformer_jax")


def check_scorable(data, split: str = "val") -> list:
    """The split's scan records; DataError when none of them has labels (scoring it would
    give all-ignore confusion matrices, not an error)."""
    ds = datasets.get(data.dataset)
    records = ds.scan_records(data, split, require_labels=False)
    if not any(datasets.has_labels(r) for r in records):
        spec = datasets.split_spec(data, split)[0]
        spec = list(spec) if isinstance(spec, (list, tuple)) else spec
        raise pipeline.DataError(
            f"split {split!r} ({spec!r}) has no label files for any of its {len(records)} "
            f"scans (first: {records[0].scan_path}); it cannot be evaluated. Is "
            "data.val_split a labelled split?"
        )
    return records


class _Scores:
    """Confusion matrices (and the panoptic evaluator) accumulated over scans."""

    def __init__(self, label_set, panoptic: bool):
        c = label_set.num_classes
        self.c = c
        self.inverse_lut = label_set.inverse_lut()
        self.points = np.zeros((c, c), np.int64)
        self.raw = np.zeros((c, c), np.int64)
        self.pixels = np.zeros((c, c), np.int64)
        self.pq = metrics.PanopticEvaluator.from_labels(label_set) if panoptic else None
        self.pq_scans = 0

    def counts(self) -> dict[str, np.ndarray]:
        """What `merge` adds: every accumulated count."""
        out = {"points": self.points, "raw": self.raw, "pixels": self.pixels}
        if self.pq is not None:
            out.update(pq_scans=np.int64(self.pq_scans), **self.pq.counts())
        return out

    def merge(self, counts: dict[str, np.ndarray]) -> None:
        """Add one scan's `counts()`. Every mode accumulates scan by scan in split order,
        so that one process and several (each scoring its share) add the same float
        sums in the same order: the same numbers to the last digit."""
        self.points += counts["points"]
        self.raw += counts["raw"]
        self.pixels += counts["pixels"]
        if self.pq is not None:
            self.pq_scans += int(counts["pq_scans"])
            self.pq.merge(counts)

    def add(self, res: inference.Prediction, semantic, instance, raw_ids=None) -> None:
        """One scan: its prediction and ground truth (train ids, instance ids and raw
        semantic ids, as `Dataset.load` gives them; `instance` None: no PQ)."""
        rec, c = res.record, self.c
        n = int(rec.num_points)
        self.points += metrics.confusion_matrix(res.labels, semantic, c)
        raw = pipeline.points_from_views(res.pred_views, rec)[:n]
        self.raw += metrics.confusion_matrix(raw, semantic, c)
        mask = rec.label > 0
        self.pixels += metrics.confusion_matrix(res.pred_views[mask], rec.label[mask], c)
        if self.pq is not None and instance is not None:
            self.add_panoptic(res.labels, res.instance, semantic, instance, raw_ids)

    def add_panoptic(self, pred_sem, pred_inst, semantic, instance, raw_ids) -> None:
        """One scan's PQ inputs. Segments as the official scripts form them
        (metrics.segment_ids): the ground truth by (raw id, instance), the prediction by
        the raw id its submission file holds (the inverse learning map) and its instance."""
        if raw_ids is None:
            raise ValueError("panoptic scores need the raw semantic ids of the labels")
        gt_seg = metrics.segment_ids(raw_ids, instance)
        pred_seg = metrics.segment_ids(self.inverse_lut[pred_sem], pred_inst)
        self.pq.add(pred_sem, pred_seg, semantic, gt_seg)
        self.pq_scans += 1


def evaluate(
    predictor: inference.Predictor,
    data,
    split="val",
    max_scans: int = -1,
    viz_dir: pathlib.Path | None = None,
    max_visualize: int = 0,
    progress: bool = True,
    records: list | None = None,
    load=None,
    name: str | None = None,
) -> dict[str, Any]:
    """Scores of `predictor` (with its default options) on `split` of `data` (module
    docstring). Scans without labels are skipped and counted; a scan that cannot be read
    is reported and skipped (listed under "failures"). `max_scans` >= 1 keeps the first
    scans only. Pictures of the first `max_visualize` scans go to `viz_dir`.

    `records` (reader records) replaces the split's scan list, `name` its name;
    `load(index, record) -> scan` replaces `Dataset.load` (its dict) for reading a scan
    (robustness.py: corrupted copies, the released corrupted datasets)."""
    if max_scans == 0 or max_scans < -1:
        raise ValueError(f"max_scans={max_scans}: -1 (all) or a positive number of scans")
    ds = datasets.get(data.dataset)
    if records is None:
        records = ds.scan_records(data, split, require_labels=False)
    if max_scans > 0:
        records = records[:max_scans]
    name = datasets.split_name(data, split) if name is None else name
    cfg = predictor.config if progress else {"train": {"progress_bar": False}}
    mine = distributed.shard(records)  # all of them in one process
    bar = commands.progress_bar(len(mine), f"eval {name}", cfg)
    found = []  # (scan index, "scored" | "unlabelled" | "failed", what it found)
    for i, rec in mine:
        bar.update(1)
        try:
            scan = ds.load(rec) if load is None else load(i, rec)
        except (pipeline.DataError, ValueError, OSError) as e:
            found.append((i, "failed", commands.report_failure(rec.scan_path, e)))
            continue
        if scan["semantic"] is None:
            found.append((i, "unlabelled", None))
            continue
        # (the numpy path whatever inference.path says: pixel scores need its record)
        res = predictor.predict(
            scan["points"], scan["semantic"], scan["instance"], source=str(rec.scan_path),
            ring=scan["ring"], path="numpy",
        )  # fmt: skip
        one = _Scores(ds.label_set, predictor.panoptic)
        one.add(res, scan["semantic"], scan["instance"], scan.get("raw"))
        fit = None if res.fit is None else commands.fit_summary(res.fit)
        found.append((i, "scored", (one.counts(), ds.scan_name(rec), fit)))
        if viz_dir is not None and i < max_visualize:
            commands.save_pictures(
                viz_dir, ds.scan_name(rec), scan["points"], res.labels, scan["semantic"],
                predictor.config, ds.label_set, scan["ring"],
            )  # fmt: skip
    bar.close()
    scores = _Scores(ds.label_set, predictor.panoptic)
    failures: list[str] = []
    fits: dict[str, dict] = {}
    n_scans = n_unlabelled = 0
    for _, kind, what in sorted(sum(distributed.allgather(found), []), key=lambda x: x[0]):
        if kind == "failed":
            failures.append(what)
        elif kind == "unlabelled":
            n_unlabelled += 1
        else:
            counts, scan_name, fit = what
            scores.merge(counts)
            if fit is not None:
                fits[scan_name] = fit
            n_scans += 1
    if n_scans == 0:
        raise pipeline.DataError(
            f"no labelled scan could be evaluated in split {split!r} "
            f"({n_unlabelled} unlabelled, {len(failures)} failed)"
        )
    result = _result(scores, predictor, ds.label_set, name, n_scans, n_unlabelled, failures)
    result["fit"] = fits  # per scan: clamped points and what does not fit the projection
    return result


def _result(scores: _Scores, predictor, label_set, name, n_scans, n_unlabelled, failures):
    cm = scores.points
    res: dict[str, Any] = {
        "num_scans": n_scans,
        "num_unlabelled": n_unlabelled,
        "point_miou": float(metrics.miou(cm)),
        "point_miou_present": float(metrics.miou_present(cm)),
        "point_miou_raw": float(metrics.miou(scores.raw)),
        "pixel_miou": float(metrics.miou(scores.pixels)),
        "point_iou": {
            label_set.class_names[i]: float(v)
            for i, v in enumerate(np.asarray(metrics.iou_from_confusion(cm)))
            if i != IGNORE_ID
        },
        "point_confusion": cm.tolist(),
        "failures": failures,
    }
    table = metrics.iou_table(cm, label_set)
    if scores.pq is not None:
        if scores.pq_scans == n_scans:
            r = scores.pq.results()
            res.update({k: float(v) for k, v in r.items() if np.ndim(v) == 0})
            table += "\n\n" + scores.pq.table(label_set)
        else:
            # A panoptic model on semantic-only labels (e.g. nuScenes lidarseg): PQ of a
            # subset of scans would not be the split's PQ.
            log.warning(
                "PQ not computed: %d of %d scans have no instance labels",
                n_scans - scores.pq_scans, n_scans,
            )  # fmt: skip
    step = predictor.step
    res["settings"] = {
        "split": name,
        "step": None if step is None else int(step),
        **predictor.settings(),
        "path": "numpy",  # what scored, whatever inference.path says (above)
    }
    res["table"] = table
    return res


def write(result: dict, out_dir: pathlib.Path, stem: str) -> None:
    """OUT/<stem>.json (the result) and OUT/<stem>.txt (its table); OUT local or a URL."""
    out_dir = storage.path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    storage.write_text(out_dir / f"{stem}.json", json.dumps(result, indent=2) + "\n")
    storage.write_text(out_dir / f"{stem}.txt", result["table"] + "\n")


def evaluate_workdir(
    config, workdir, split=None, visualize: bool = False, step: str | int = "best",
    max_scans: int | None = None, cli_keys=(), **options,
) -> dict:  # fmt: skip
    """`--mode=eval`: the scores of a workdir's model (module docstring) on `split`
    (default "val") with the config's inference options (and `options` overrides).

    Prints the settings (and where each came from: `cli_keys`, the config keys given on the
    command line) and the table and writes WORKDIR/eval/<split>_<postprocess>.{json,
    txt} (pictures under WORKDIR/eval/viz/ with `visualize`). Returns the result."""
    distributed.initialize_if_asked(config)
    workdir = storage.path(workdir)
    cfg = commands.resolve_config(config, workdir)
    predictor = inference.Predictor.from_workdir(workdir, step, config=cfg, **options)
    split = "val" if split is None else split
    max_scans = int(cfg.eval.get("max_scans", -1)) if max_scans is None else int(max_scans)
    out_dir = workdir / "eval"
    result = evaluate(
        predictor, cfg.data, split, max_scans,
        viz_dir=out_dir / "viz" if visualize else None,
        max_visualize=int(cfg.eval.get("max_visualize", 4)),
    )  # fmt: skip
    sources = commands.option_sources(cfg, "eval", cli_keys, options)
    result["settings_sources"] = sources
    if distributed.is_primary():  # every process has the whole result
        commands.print_settings("eval", result["settings"], sources)
        stem = f"{result['settings']['split']}_{predictor.defaults.postprocess}"
        write(result, out_dir, stem)
        print(result["table"])
    return result
