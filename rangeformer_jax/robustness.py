"""`--mode=robustness`: a model's mIoU under Robo3D's corruptions and its CE / RR / mCE / mRR
(Kong et al., "Robo3D", ICCV 2023, §3.3 "Evaluation Metrics").

    python launch.py --config=configs/kitti.py --workdir=/tmp/kitti --mode=robustness
    python launch.py ... --mode=robustness --config.eval.robustness_root=/data/SemanticKITTI-C

The clean split is scored by `evaluation.evaluate` exactly as `--mode=eval` scores it;
then the same evaluator scores each of the 8 corruptions x 3 severities:

  * generated on the fly (default): every scan of the split is corrupted in memory by
    data/corruptions.py, with the generator `corruptions.corruption_rng(seed, scan index,
    corruption, severity)` (eval.robustness_seed), nothing written to disk;
  * or read from the released SemanticKITTI-C layout, eval.robustness_root =
    ROOT/<corruption>/<light|moderate|heavy>/{velodyne,labels}/<frame>.{bin,label}
    (Robo3D's noise ids 21 / 22 / 23, fog / snow / crosstalk returns, count as ignore).

Scores (Robo3D's `calculate_mCE` / `calculate_mRR`), with mIoU in percent and a
corruption's mIoU the mean over its three severities:

  CE_c = (100 - mIoU_c) / (100 - mIoU_c of the baseline)     mCE = mean of CE_c
  RR_c = mIoU_c / clean mIoU                                 mRR = mean of RR_c

The baseline is Robo3D's MinkUNet-18 (cr 1.0) row of the benchmark (their mCE reference)
or, with eval.robustness_baseline=PATH, the corruption mIoUs of an earlier robustness JSON.
The result goes to WORKDIR/eval/robustness_<split>.{json,txt}.
"""

from __future__ import annotations

import json
import logging
import pathlib
from typing import Any

import numpy as np

from rangeformer_jax import commands, distributed, evaluation, inference
from rangeformer_jax.data import corruptions, datasets, storage
from rangeformer_jax.data import labels as labels_lib
from rangeformer_jax.data import semantic_kitti as sk

log = logging.getLogger("rangeformer_jax")

CORRUPTIONS = corruptions.CORRUPTIONS
SEVERITIES = corruptions.SEVERITIES

# Robo3D's published MinkUNet-18 (cr 1.0) mIoU (%), the mCE baseline of each benchmark:
# GET_STARTED.md of github.com/ldkong1205/Robo3D (commit eb81d5c), section "Baseline".
MINKUNET18 = {
    corruptions.KITTI: {  # SemanticKITTI-C
        "clean": 62.76,
        "fog": 55.87,
        "wet_ground": 53.99,
        "snow": 53.28,
        "motion_blur": 32.92,
        "beam_missing": 56.32,
        "crosstalk": 58.34,
        "incomplete_echo": 54.43,
        "cross_sensor": 46.05,
    },
    corruptions.NUSCENES: {  # nuScenes-C (Seg3D)
        "clean": 75.76,
        "fog": 53.64,
        "wet_ground": 73.91,
        "snow": 40.35,
        "motion_blur": 73.39,
        "beam_missing": 68.54,
        "crosstalk": 26.58,
        "incomplete_echo": 63.83,
        "cross_sensor": 50.95,
    },
}
BENCHMARK_NAME = {corruptions.KITTI: "SemanticKITTI-C", corruptions.NUSCENES: "nuScenes-C"}
# Raw ids Robo3D writes for returns that are noise (fog, snow, crosstalk): ignore.
RELEASED_NOISE_IDS = (21, 22, 23)


def robo3d_scores(model: dict[str, float], baseline: dict[str, float]) -> dict[str, Any]:
    """CE / RR per corruption and mCE / mRR (fractions, 1.0 = 100 %) of `model` {"clean":
    mIoU, corruption: mIoU} (percent) against `baseline` (the same keys): module
    docstring. The corruptions are the model's, in its order; each must be in the
    baseline."""
    names = [k for k in model if k != "clean"]
    missing = [k for k in names if k not in baseline]
    if missing:
        raise ValueError(f"the CE baseline has no mIoU for {', '.join(missing)}")
    score = 100.0 - np.array([model[k] for k in names], np.float64)
    ce = score / (100.0 - np.array([baseline[k] for k in names], np.float64))
    rr = np.array([model[k] for k in names], np.float64) / float(model["clean"])
    return {
        "CE": dict(zip(names, ce.tolist(), strict=True)),
        "RR": dict(zip(names, rr.tolist(), strict=True)),
        "mCE": float(np.mean(ce)),
        "mRR": float(np.mean(rr)),
    }


def load_baseline(spec: str, sensor: str) -> tuple[str, dict[str, float]]:
    """(name, {corruption: mIoU}) of eval.robustness_baseline: "minkunet18" or the path of
    an earlier robustness JSON (its corruptions' mean mIoU)."""
    if spec in ("", "minkunet18"):
        return f"MinkUNet-18 (Robo3D, {BENCHMARK_NAME[sensor]})", dict(MINKUNET18[sensor])
    path = storage.path(spec)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: robustness baseline not found (a robustness JSON)")
    try:
        result = json.loads(path.read_text())
        scores = {"clean": float(result["clean_miou"])}
        scores.update({c: float(v["miou"]) for c, v in result["corruptions"].items()})
    except (ValueError, KeyError, TypeError) as e:
        raise sk.DataError(f"{path}: not a robustness result ({type(e).__name__}: {e})") from e
    return str(path), scores


# ----------------------------------------------------------------------------- scans


def corrupted_loader(ds: datasets.Dataset, corruption: str, severity: str, seed: int):
    """`load(index, record)` for `evaluation.evaluate`: the scan, corrupted in memory."""
    sensor = corruptions.sensor_of(ds.name)

    def load(index: int, record) -> dict:
        scan = ds.load(record)
        if scan["semantic"] is None:
            return scan
        pts = corruptions.to_file_points(scan["points"], scan["ring"], sensor)
        rng = corruptions.corruption_rng(seed, index, corruption, severity)
        pts, sem = corruptions.corrupt(pts, scan["semantic"], corruption, severity, rng, sensor)
        points, ring = corruptions.from_file_points(pts, sensor)
        # Corruptions drop, move and add points: instances are not followed (Robo3D scores
        # segmentation by mIoU only).
        return {"points": points, "ring": ring, "semantic": sem.astype(np.int32),
                "instance": None, "raw": None}  # fmt: skip

    return load


def released_records(root, corruption: str, severity: str) -> list:
    """The scans of ROOT/<corruption>/<severity>/velodyne (labels alongside), sorted; ROOT
    local or a bucket's URL."""
    base = storage.join(root, corruption, severity)
    scans = sorted((base / "velodyne").glob("*.bin"))
    if not scans:
        raise sk.DataError(f"{base / 'velodyne'}: no .bin scans (released corrupted layout)")
    out = []
    for scan in scans:
        label = base / "labels" / f"{scan.stem}.label"
        out.append(sk.ScanRecord(f"{corruption}/{severity}", scan.stem, scan,
                                 label if label.is_file() else None))  # fmt: skip
    return out


def released_loader(label_set: labels_lib.LabelSet):
    """`load(index, record)` of a released corrupted scan: its noise ids become ignore."""
    lut = label_set.lut()
    lut = np.concatenate([lut, np.full(max(0, 256 - lut.size), -1, lut.dtype)])
    lut[list(RELEASED_NOISE_IDS)] = labels_lib.IGNORE_ID

    def load(index: int, record) -> dict:
        points = sk.read_scan(record.scan_path)
        semantic = None
        if record.label_path is not None:
            raw, _ = sk.read_label(record.label_path, points.shape[0])
            if raw.max(initial=0) >= lut.size or (lut[raw] < 0).any():
                bad = sorted(set(raw[(raw >= lut.size) | (lut[np.minimum(raw, lut.size - 1)] < 0)]))
                raise labels_lib.UnknownLabelError(
                    f"{record.label_path}: raw ids {bad[:5]} are not SemanticKITTI-C ids"
                )
            semantic = lut[raw].astype(np.int32)
        return {"points": points, "ring": None, "semantic": semantic, "instance": None,
                "raw": None}  # fmt: skip

    return load


# ----------------------------------------------------------------------------- the run


def evaluate_robustness(
    predictor: inference.Predictor,
    data,
    split: str = "val",
    max_scans: int = -1,
    root: str | pathlib.Path = "",
    seed: int = 0,
    baseline: str = "minkunet18",
    corruption_names=CORRUPTIONS,
    progress: bool = True,
) -> dict[str, Any]:
    """The robustness result (module docstring) of `predictor` on `split` of `data`."""
    ds = datasets.get(data.dataset)
    sensor = corruptions.sensor_of(ds.name)
    clean = evaluation.evaluate(predictor, data, split, max_scans, progress=progress)
    split_name = clean["settings"]["split"]
    per: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    for c in corruption_names:
        if c not in CORRUPTIONS:
            raise ValueError(f"unknown corruption {c!r} (one of {', '.join(CORRUPTIONS)})")
        values = {}
        for s in SEVERITIES:
            kwargs = {"name": f"{split_name}/{c}/{s}", "progress": progress}
            if root:
                recs = released_records(root, c, s)
                kwargs.update(records=recs, load=released_loader(ds.label_set))
            else:
                kwargs.update(load=corrupted_loader(ds, c, s, seed))
            try:
                res = evaluation.evaluate(predictor, data, split, max_scans, **kwargs)
            except NotImplementedError as e:
                skipped[c] = str(e)
                break
            values[s] = 100.0 * res["point_miou"]
        if c in skipped:
            continue
        per[c] = {"severities": values, "miou": float(np.mean(list(values.values())))}
    base_name, base = load_baseline(baseline, sensor)
    model = {"clean": 100.0 * clean["point_miou"], **{c: v["miou"] for c, v in per.items()}}
    scores = robo3d_scores(model, base)
    for c in per:
        per[c]["CE"] = scores["CE"][c]
        per[c]["RR"] = scores["RR"][c]
    result = {
        "benchmark": BENCHMARK_NAME[sensor],
        "source": str(root) if root else f"generated on the fly (seed {seed})",
        "clean_miou": model["clean"],
        "corruptions": per,
        "not_scored": skipped,
        "mCE": scores["mCE"],
        "mRR": scores["mRR"],
        "complete": len(per) == len(CORRUPTIONS),
        "baseline": {"name": base_name, "miou": base},
        "clean": {k: clean[k] for k in ("point_miou", "point_iou", "num_scans", "settings")},
        "settings": clean["settings"],
    }
    result["table"] = table(result)
    return result


def table(result: dict) -> str:
    """Robo3D's table: clean mIoU, each corruption's mIoU per severity and mean, CE, RR,
    and mCE / mRR (over the corruptions scored)."""
    lines = [
        f"{result['benchmark']} ({result['source']}); CE baseline: {result['baseline']['name']}",
        f"{'corruption':<16}{'light':>8}{'moderate':>10}{'heavy':>8}{'mIoU':>8}{'CE %':>8}"
        f"{'RR %':>8}",
        f"{'clean':<16}{'':>26}{result['clean_miou']:>8.2f}",
    ]
    for c, v in result["corruptions"].items():
        s = v["severities"]
        lines.append(
            f"{c:<16}{s['light']:>8.2f}{s['moderate']:>10.2f}{s['heavy']:>8.2f}{v['miou']:>8.2f}"
            f"{100 * v['CE']:>8.2f}{100 * v['RR']:>8.2f}"
        )
    for c, why in result["not_scored"].items():
        lines.append(f"{c:<16}not scored: {why}")
    n = len(result["corruptions"])
    note = "" if result["complete"] else f" (over {n} of {len(CORRUPTIONS)}: not Robo3D's mCE)"
    lines.append(f"mCE {100 * result['mCE']:.2f} %   mRR {100 * result['mRR']:.2f} %{note}")
    return "\n".join(lines)


def robustness_workdir(config, workdir, split=None, visualize: bool = False,
                       step: str | int = "best", cli_keys=()) -> dict:  # fmt: skip
    """`--mode=robustness`: prints the settings and the table, writes
    WORKDIR/eval/robustness_<split>.{json,txt} (and with `visualize` the pictures of the
    split's first scan under every corruption, WORKDIR/eval/viz/corruptions.png)."""
    distributed.initialize_if_asked(config)
    workdir = storage.path(workdir)
    cfg = commands.resolve_config(config, workdir)
    predictor = inference.Predictor.from_workdir(workdir, step, config=cfg)
    split = "val" if split is None else split
    ev = cfg.eval
    result = evaluate_robustness(
        predictor, cfg.data, split, int(ev.get("max_scans", -1)),
        root=ev.get("robustness_root", ""), seed=int(ev.get("robustness_seed", 0)),
        baseline=ev.get("robustness_baseline", "minkunet18"),
        corruption_names=tuple(ev.get("robustness_corruptions", CORRUPTIONS)),
    )  # fmt: skip
    if distributed.is_primary():
        commands.print_settings("robustness", result["settings"],
                                 commands.option_sources(cfg, "eval", cli_keys, {}))  # fmt: skip
        out_dir = workdir / "eval"
        evaluation.write(result, out_dir, f"robustness_{result['settings']['split']}")
        print(result["table"])
        if visualize:
            from rangeformer_jax import corruption_viz

            path = corruption_viz.dataset_figure(cfg.data, split, out_dir / "viz")
            print(f"pictures: {path}")
    return result
