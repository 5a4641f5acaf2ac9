"""What the eval and predict commands (`evaluation.py`, `predict.py`) share: the
config a workdir is run with, a progress bar per scan, the line a failed scan gets, the
settings lines, and the pictures of a prediction.

A workdir's config for eval and predict (`resolve_config`): the model
group always comes from WORKDIR/config.json (it must match the checkpoint); the data,
eval and inference groups come from the command-line config (dataset root, split,
post-processing, TTA), except that an empty generated (synthetic) root means the
workdir's generated one, and data.rows "dataset" means the rows the workdir trained
with. A model group on the command line that differs from the workdir's is reported and
ignored.
"""

from __future__ import annotations

import json
import logging
import pathlib
import sys
from collections.abc import Collection, Mapping
from typing import Any

import ml_collections
import numpy as np

from rangeformer_jax import checkpoint, distributed
from rangeformer_jax import config as config_lib
from rangeformer_jax import progress as progress_lib
from rangeformer_jax.data import datasets, projection, sensors, storage

log = logging.getLogger("rangeformer_jax")


def resolve_config(config, workdir) -> ml_collections.ConfigDict:
    """The config for eval / predict (module docstring): model from WORKDIR/config.json,
    data / eval / inference from `config` (None: all from the workdir). A data root given
    that does not exist falls back to the training run's, when that one does."""
    trained = checkpoint.load_config(workdir)
    if config is None:
        return ml_collections.ConfigDict(trained.to_dict(), type_safe=False)
    merged = trained.to_dict()
    for group in ("data", "eval", "inference"):
        if group in config and config[group] is not None:
            merged[group] = config[group].to_dict()
    d = merged["data"]
    _resolve_root(d, trained.data)
    sensors.apply(d)
    cli_model = config.model.to_dict() if "model" in config else None
    if cli_model is not None and (
        config_lib.model_identity(cli_model) != config_lib.model_identity(trained.model)
    ):
        log.warning(
            "the model config given differs from %s/config.json; using the workdir's model "
            "(the checkpoint's): %s", workdir, trained.model.to_dict(),
        )  # fmt: skip
    # The input statistics belong to the model: what it was trained on.
    norm = trained.data.get("normalization", "dataset")
    if d.get("normalization", "dataset") != norm:
        log.warning("data.normalization=%r: using the training run's %r", d["normalization"], norm)
    d["normalization"] = norm
    # Rows as the model trained, unless given: "dataset" means the registry's choice now.
    if d.get("rows", "dataset") == "dataset":
        d["rows"] = trained.data.rows
    for key in ("dataset", "height", "width", "fov_up", "fov_down", "rows"):
        if key in trained.data and d.get(key) != trained.data[key]:
            log.warning("data.%s=%r differs from the training run's %r", key, d.get(key),
                        trained.data[key])  # fmt: skip
    return ml_collections.ConfigDict(merged, type_safe=False)


def _resolve_root(d: dict, trained_data) -> None:
    """An empty generated root, or a root that does not exist, becomes the training run's."""
    generated = d.get("dataset") in datasets.DATASETS and datasets.get(d["dataset"]).generated
    if generated and not d.get("root"):
        d["root"] = trained_data.root
    elif (
        d.get("root") != trained_data.get("root")
        and not storage.path(d.get("root") or "").exists()
        and trained_data.get("root")
        and storage.path(trained_data.root).exists()
    ):
        # `--mode=eval --config=configs/kitti.py` without --config.data.root gets the
        # config file's placeholder root: evaluate on the data the run trained on.
        log.warning(
            "data.root=%r does not exist; using the training run's %r", d.get("root"),
            trained_data.root,
        )  # fmt: skip
        d["root"] = trained_data.root


def save_pictures(
    out_dir: pathlib.Path, name: str, points, pred, gt, config, label_set, ring=None
) -> None:
    """NAME_range.png and NAME_bev.png of one scan's prediction (and ground truth); `ring`
    places the range picture's rows when the config's rows are by ring."""
    from rangeformer_jax import viz

    d = config.data
    ring = ring if datasets.rows(d) == "ring" else None
    proj = projection.rasterize(
        points, int(d.height), int(d.width), d.fov_up, d.fov_down, ring=ring
    )
    pred_img = projection.gather_image(pred, proj.proj_idx, 0)
    gt_img = None
    if gt is not None:
        gt_img = projection.gather_image(np.asarray(gt, np.int32), proj.proj_idx, 0)
    viz.save_png(
        viz.range_image_figure(proj.image[..., 3], pred_img, gt_img, label_set, title=name),
        out_dir / f"{name}_range.png",
    )
    viz.save_png(viz.bev_figure(points, pred, label_set, title=name), out_dir / f"{name}_bev.png")


def progress_bar(total: int, desc: str, config):
    """A per-scan progress bar (`progress.bar`; off with train.progress_bar=False)."""
    # One bar per run: in several processes, process 0's (its share of the scans).
    enabled = bool(config.get("train", {}).get("progress_bar", True)) and distributed.is_primary()
    return progress_lib.bar(total, desc, unit="scan", enabled=enabled)


def report_failure(path, err: Exception) -> str:
    """Report a scan that could not be read (log and stderr); it is skipped, the others go
    on. Returns the line that the run's failures list."""
    msg = f"{path}: {type(err).__name__}: {err}"
    log.error("skipping scan %s", msg)
    progress_lib.print_line(f"error: skipping scan {msg}")  # below the bar, if one runs
    return msg


def print_settings(
    mode: str, settings: Mapping[str, Any], sources: Mapping[str, str] | None = None
) -> None:
    """One line with the settings a score or a submission was made with, and one saying
    where each inference setting that is not the default came from."""
    print(f"{mode} settings: " + json.dumps(settings, sort_keys=True), file=sys.stderr)
    if sources:
        print(f"{mode} settings from: " + json.dumps(dict(sources), sort_keys=True),
              file=sys.stderr)  # fmt: skip


def option_sources(
    cfg, mode: str, cli_keys: Collection[str] = (), options: Mapping[str, Any] | None = None
) -> dict[str, str]:
    """Where each inference option of `cfg` (a resolved eval / predict config) comes from,
    for the options that are not at their default: "argument" (a Python keyword of the
    call), "command line" (`cli_keys`, e.g. {"inference.tta_votes"}), "config file", or
    "predict default" (tta_votes from eval.predict_tta_votes in predict mode)."""
    defaults = config_lib.inference_config().to_dict()
    given = dict(cfg.get("inference") or {})
    out = {}
    for key, default in defaults.items():
        if options and options.get(key) is not None:
            out[key] = "argument"
        elif f"inference.{key}" in cli_keys:
            out[key] = "command line"
        elif key == "tta_votes" and given.get(key) is None and mode == "predict":
            out[key] = "predict default (eval.predict_tta_votes)"
        elif given.get(key, default) != default:
            out[key] = "config file"
    return out


def fit_summary(fit: dict) -> dict:
    """A scan's fit as settings.json records it: what the network could not see as it
    trained (clamped points) and what does not fit."""
    keys = ("points", "rows", "clamped", "outside_fraction", "elevation_deg", "intensity_p99",
            "range_ratio", "problems")  # fmt: skip
    return {k: fit[k] for k in keys if k in fit}
