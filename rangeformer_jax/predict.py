"""--mode=predict: label a split of a dataset (benchmark submission files) or any point
files, and record how (OUT/settings.json, OUT/failures.txt).

    failures = predict.predict_workdir(config, "/tmp/kitti", "/tmp/submission", split="test")
    failures = predict.predict_files(config, "/tmp/kitti", "/data/my_scans/*.bin", "/tmp/labels")

Each scan goes through `inference.Predictor.predict`, the path eval and the notebook
take (numpy or device, `inference.path`); a thread reads scan k+1 while scan k is
labelled (`inference.read_ahead`). Several processes split the scans (`distributed.shard`); each
writes the files of its own scans and process 0 the run's records, after the gather.
"""

from __future__ import annotations

import json
import logging
import pathlib
import sys
from collections.abc import Collection

import numpy as np

from rangeformer_jax import config as config_lib
from rangeformer_jax import distributed
from rangeformer_jax.commands import (
    fit_summary,
    option_sources,
    print_settings,
    progress_bar,
    report_failure,
    resolve_config,
    save_pictures,
)
from rangeformer_jax.data import datasets, pipeline, semantic_kitti, sensors, storage
from rangeformer_jax.data.point_files import expand_inputs, read_point_file, read_ring, scan_format
from rangeformer_jax.inference import Predictor, read_ahead

log = logging.getLogger("rangeformer_jax")
READER = "predict-read-ahead"  # the read-ahead thread's name


def _read_scan(ds, rec):
    """(points, ring) of one scan to predict, None for an empty sweep."""
    if storage.size(rec.scan_path) == 0:
        return None
    return ds.read_points(rec)


def _predict_scan(predictor: Predictor, rec, read):
    """(points, ring, semantic, instance, fit) of one scan to predict from what
    `_read_scan` read; an empty sweep gets an empty prediction (the benchmark servers check
    that every scan has a file)."""
    if read is None:
        log.warning("%s: empty scan; writing an empty prediction", rec.scan_path)
        inst = np.zeros(0, np.int32) if predictor.panoptic else None
        return np.zeros((0, 4), np.float32), None, np.zeros(0, np.int32), inst, None
    pts, ring = read
    res = predictor.predict(pts, source=str(rec.scan_path), ring=ring)
    return pts, ring, res.labels, res.instance, res.fit


def predict_workdir(
    config, workdir, output_dir, split=None, visualize: bool = False, step: str | int = "best",
    cli_keys: Collection[str] = (), **options,
) -> list[str]:  # fmt: skip
    """Label every scan of `split` (default "val"; "test" for benchmark submissions) and
    write the benchmark layout under `output_dir`:

      SemanticKITTI: OUT/sequences/NN/predictions/XXXXXX.label (uint32 raw ids, instance
        ids in the upper 16 bits for panoptic models);
      nuScenes: OUT/lidarseg/<split>/<token>_lidarseg.bin and OUT/<split>/submission.json;
        panoptic models also OUT/panoptic_submission/ (panoptic/<split>/<token>_panoptic.npz
        and <split>/submission.json with task "segmentation"), the panoptic challenge's zip.

    TTA votes default to eval.predict_tta_votes (11) unless inference.tta_votes (or the
    `tta_votes` argument) is set. The settings used, and where each came from (`cli_keys`:
    the config keys given on the command line), are printed and written to
    OUT/settings.json. Pictures of the first scans go to OUT/viz/ with
    `visualize`. A scan that cannot be read is reported on stderr and in the log, skipped,
    and listed in the returned failures (also OUT/failures.txt); the others are still
    written. Returns the list of failures (empty = success).
    """
    out = storage.path(output_dir)
    cfg, ev, predictor = _predict_setup(config, workdir, step, options)
    ds = predictor.dataset
    split = "val" if split is None else split
    records = ds.scan_records(cfg.data, split, require_labels=False)
    name = datasets.split_name(cfg.data, split)
    settings = {"split": name, "step": int(predictor.step), **predictor.settings()}
    sources = option_sources(cfg, "predict", cli_keys, options)
    if distributed.is_primary():
        print_settings("predict", settings, sources)
    settings["sources"] = sources
    found: list[tuple[int, str | None, dict | None]] = []  # (scan, failure, fit)
    mine = distributed.shard(records)  # each scan in exactly one process
    bar = progress_bar(len(mine), f"predict {name}", cfg)
    reads = read_ahead(mine, lambda item: _read_scan(ds, item[1]), name=READER)
    for (i, rec), read, error in reads:
        bar.update(1)
        try:
            if error is not None:
                raise error
            pts, ring, sem, inst, fit = _predict_scan(predictor, rec, read)
        except (pipeline.DataError, ValueError, OSError) as e:
            found.append((i, report_failure(rec.scan_path, e), None))
            continue
        found.append((i, None, None if fit is None else fit_summary(fit)))
        ds.write_prediction(out, name, rec, sem, inst)
        if visualize and i < int(ev.max_visualize) and len(pts):
            save_pictures(
                out / "viz", ds.scan_name(rec), pts, sem, None, cfg, predictor.label_set, ring
            )
    bar.close()
    names = [ds.scan_name(r) for r in records]
    failures, settings["fit"] = _gather(found, names)
    if distributed.is_primary():  # after every process wrote its scans (_gather)
        ds.finish_submission(out, name, predictor.panoptic)
    return _finish(out, settings, failures, len(records), "scans")


def _predict_setup(config, workdir, step, options: dict):
    """(config, eval group, Predictor) of predict mode: TTA votes eval.predict_tta_votes."""
    distributed.initialize_if_asked(config)
    cfg = resolve_config(config, storage.path(workdir))
    ev = config_lib.eval_config()
    ev.update(dict(cfg.get("eval", {}) or {}))
    if options.get("tta_votes") is None and cfg.inference.get("tta_votes") is None:
        options = {**options, "tta_votes": int(ev.predict_tta_votes)}
    return cfg, ev, Predictor.from_workdir(workdir, step, config=cfg, **options)


def _gather(found: list, names: list[str]) -> tuple[list[str], dict]:
    """(failures, fit per scan name) of every process's `found` (scan index, failure or
    None, fit summary or None), in input order."""
    failures, fits = [], {}
    for i, failure, fit in sorted(sum(distributed.allgather(found), []), key=lambda x: x[0]):
        if failure is not None:
            failures.append(failure)
        elif fit is not None:
            fits[names[i]] = fit
    return failures, fits


def _finish(out: pathlib.Path, settings: dict, failures: list, total: int, what: str):
    """OUT/settings.json, and OUT/failures.txt with a line on stderr when some failed
    (process 0 writes them for all)."""
    if not distributed.is_primary():
        return failures
    out.mkdir(parents=True, exist_ok=True)
    storage.write_text(out / "settings.json", json.dumps(settings, indent=2) + "\n")
    if failures:
        storage.write_text(out / "failures.txt", "\n".join(failures) + "\n")
        print(f"{len(failures)} of {total} {what} failed (see {out / 'failures.txt'})",
              file=sys.stderr)  # fmt: skip
    log.info("wrote predictions of %d %s to %s", total - len(failures), what, out)
    return failures


# ----------------------------------------------------------------------------- any files


def _stem(path: pathlib.Path) -> str:
    return path.name[: -len(scan_format(path))]


def predict_files(
    config, workdir, inputs: str, output_dir, visualize: bool = False, step: str | int = "best",
    cli_keys: Collection[str] = (), **options,
) -> list[str]:  # fmt: skip
    """Label every point file `inputs` matches (a file, a folder or a glob; KITTI `.bin`,
    nuScenes `.pcd.bin`, `.npy` N x >=4 float; with rows by ring, files that hold a ring:
    `.pcd.bin`) and write OUT/<name>.label (uint32 raw ids
    in the SemanticKITTI format; instance ids in the upper 16 bits for panoptic models),
    pictures under OUT/viz/ with `visualize`, and OUT/settings.json. Unreadable files are
    reported, skipped and listed (the returned failures, OUT/failures.txt). TTA votes and
    settings as `predict_workdir`'s."""
    out = storage.path(output_dir)
    files = expand_inputs(inputs)
    cfg, ev, predictor = _predict_setup(config, workdir, step, options)
    settings = {"input": str(inputs), "step": int(predictor.step), **predictor.settings()}
    sources = option_sources(cfg, "predict", cli_keys, options)
    if distributed.is_primary():
        print_settings("predict", settings, sources)
    settings["sources"] = sources
    stems = [_stem(p) for p in files]
    repeated = {s for s in stems if stems.count(s) > 1}
    # Files of the same name in different folders keep their folders apart.
    names = [
        str(path.with_name(stem)).strip("/").replace("/", "_") if stem in repeated else stem
        for path, stem in zip(files, stems, strict=True)
    ]
    found: list[tuple[int, str | None, dict | None]] = []  # (file, failure, fit)
    mine = distributed.shard(files)  # each file in exactly one process
    bar = progress_bar(len(mine), "predict", cfg)
    scale = sensors.intensity_scale(cfg.data, None)

    def read(item):
        path = item[1]
        return read_point_file(path, scale), read_ring(path) if predictor.rows == "ring" else None

    for (i, path), got, error in read_ahead(mine, read, name=READER):
        bar.update(1)
        try:
            if error is not None:
                raise error
            points, ring = got
            res = predictor.predict(points, source=str(path), ring=ring)
        except (pipeline.DataError, ValueError, OSError) as e:
            found.append((i, report_failure(path, e), None))
            continue
        found.append((i, None, None if res.fit is None else fit_summary(res.fit)))
        semantic_kitti.write_label(
            out / f"{names[i]}.label", res.labels, res.instance, predictor.label_set
        )
        if visualize and i < int(ev.max_visualize):
            save_pictures(
                out / "viz", names[i], points, res.labels, None, cfg, predictor.label_set, ring
            )
    bar.close()
    failures, settings["fit"] = _gather(found, names)
    return _finish(out, settings, failures, len(files), "files")
