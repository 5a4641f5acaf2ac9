"""nuScenes lidarseg / panoptic reader and submission writer (paper §4 datasets).

Layout under ROOT: `samples/LIDAR_TOP/*.pcd.bin` (float32 x, y, z, intensity 0-255,
ring 0-31), `lidarseg/<version>/<token>_lidarseg.bin` (uint8 raw class per point),
`panoptic/<version>/<token>_panoptic.npz` (key `data`: raw class * 1000 + instance), and
the JSON tables in `ROOT/<version>/`. Key frames are indexed through `sample_data.json`,
`sample.json`, `scene.json` and `lidarseg.json` / `panoptic.json`. The official train/val
scene lists live in nuscenes-devkit (`pip install ".[nuscenes]"` and
`pip install --no-deps nuscenes-devkit==1.2.0`: the devkit pins numpy<2).
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import pathlib

import numpy as np

from rangeformer_jax.data import labels as labels_lib
from rangeformer_jax.data import storage
from rangeformer_jax.data.semantic_kitti import DataError, read_points


@dataclasses.dataclass(frozen=True)
class NuScenesRecord:
    """One LIDAR_TOP key frame."""

    token: str  # sample_data token (names the lidarseg / panoptic files)
    scene: str
    scan_path: pathlib.Path
    lidarseg_path: pathlib.Path | None
    panoptic_path: pathlib.Path | None


def _table(root: pathlib.Path, version: str, name: str, required: bool = True) -> list[dict]:
    path = root / version / f"{name}.json"
    if not path.is_file():
        if required:
            raise DataError(f"nuScenes table missing: {path}")
        return []
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not valid JSON ({e})") from None


def official_split_scenes(split: str) -> set[str]:
    """Scene names of an official split (train, val, test, mini_train, mini_val) from
    nuscenes-devkit."""
    try:
        from nuscenes.utils import splits
    except ImportError:
        raise DataError(
            f"the nuScenes split {split!r} needs nuscenes-devkit: pip install -e '.[nuscenes]' "
            "&& pip install --no-deps nuscenes-devkit==1.2.0, or pass a list of scene names"
        ) from None
    table = splits.create_splits_scenes()
    if split not in table:
        raise DataError(f"unknown nuScenes split {split!r}; expected one of {sorted(table)}")
    return set(table[split])


def scan_index(
    root: str | os.PathLike,
    version: str = "v1.0-trainval",
    split="train",
    require_labels: bool = False,
) -> list[NuScenesRecord]:
    """LIDAR_TOP key frames of `split` ("all", an official split name, or a list of scene
    names), sorted by scene and timestamp."""
    root = storage.path(root)
    if not (root / version).is_dir():
        raise DataError(
            f"nuScenes root not found: {root / version} does not exist. Point "
            "--config.data.root at the folder that holds the version directory and samples/."
        )
    sample_data = _table(root, version, "sample_data")
    samples = {s["token"]: s for s in _table(root, version, "sample")}
    scenes = {s["token"]: s["name"] for s in _table(root, version, "scene")}
    lidarseg = {
        r["sample_data_token"]: r["filename"] for r in _table(root, version, "lidarseg", False)
    }
    panoptic = {
        r["sample_data_token"]: r["filename"] for r in _table(root, version, "panoptic", False)
    }
    if split == "all":
        keep = None
    elif isinstance(split, str):
        keep = official_split_scenes(split)
    else:
        keep = set(split)
    rows = []
    for sd in sample_data:
        if not sd.get("is_key_frame", True) or "LIDAR_TOP" not in sd["filename"]:
            continue
        sample = samples.get(sd["sample_token"])
        if sample is None:
            raise DataError(
                f"{root / version / 'sample_data.json'}: sample {sd['sample_token']} unknown"
            )
        scene = scenes.get(sample["scene_token"], "?")
        if keep is not None and scene not in keep:
            continue
        token = sd["token"]
        seg = root / lidarseg[token] if token in lidarseg else None
        pan = root / panoptic[token] if token in panoptic else None
        if require_labels and seg is None and pan is None:
            raise DataError(
                f"no lidarseg/panoptic labels for sample_data {token} ({sd['filename']})"
            )
        rows.append(
            (
                scene,
                sd.get("timestamp", 0),
                NuScenesRecord(token, scene, root / sd["filename"], seg, pan),
            )
        )
    if not rows:
        raise DataError(f"no LIDAR_TOP key frames for split {split!r} under {root / version}")
    return [r for _, _, r in sorted(rows, key=lambda r: (r[0], r[1]))]


def read_scan(path: str | os.PathLike) -> np.ndarray:
    """(N, 5) float32 x, y, z, intensity (0-255), ring."""
    points = read_points(path, 5)
    if points.shape[0] == 0:
        raise DataError(f"{path}: empty scan (0 points)")
    return points


def read_lidarseg(path: str | os.PathLike, num_points: int | None = None) -> np.ndarray:
    """(N,) int32 raw lidarseg class per point."""
    path = storage.path(path)
    try:
        raw = storage.fromfile(path, np.uint8).astype(np.int32)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise DataError(f"{path}: lidarseg file not found") from None
    if num_points is not None and raw.shape[0] != num_points:
        raise DataError(f"{path}: {raw.shape[0]} labels for a scan of {num_points} points")
    return raw


def read_panoptic(path: str | os.PathLike, num_points: int | None = None):
    """(semantic_raw (N,) int32, instance (N,) int32) from a `_panoptic.npz` file."""
    path = storage.path(path)
    if not path.is_file():
        raise DataError(f"{path}: panoptic file not found")
    try:
        data = np.load(io.BytesIO(path.read_bytes()))["data"].astype(np.int64)
    except (KeyError, ValueError, OSError) as e:
        raise DataError(f"{path}: not a nuScenes panoptic .npz with a 'data' array ({e})") from None
    if num_points is not None and data.shape[0] != num_points:
        raise DataError(f"{path}: {data.shape[0]} labels for a scan of {num_points} points")
    return (data // 1000).astype(np.int32), (data % 1000).astype(np.int32)


def load_record(
    record: NuScenesRecord, label_set: labels_lib.LabelSet = labels_lib.NUSCENES
) -> dict:
    """{points (N,4) with intensity scaled to [0, 1], ring (N,), semantic (train ids) or
    None, instance (panoptic value % 1000) or None, raw (N,) raw lidarseg class (panoptic
    value // 1000, or the lidarseg file) or None}. Panoptic labels are preferred when both
    exist."""
    raw_points = read_scan(record.scan_path)
    n = raw_points.shape[0]
    points = raw_points[:, :4].copy()
    points[:, 3] /= 255.0
    semantic = instance = raw = None
    if record.panoptic_path is not None:
        raw, instance = read_panoptic(record.panoptic_path, n)
        semantic = labels_lib.remap(raw, label_set, source=str(record.panoptic_path))
    elif record.lidarseg_path is not None:
        raw = read_lidarseg(record.lidarseg_path, n)
        semantic = labels_lib.remap(raw, label_set, source=str(record.lidarseg_path))
    return {
        "points": points,
        "ring": raw_points[:, 4].astype(np.int32),
        "semantic": semantic,
        "instance": instance,
        "raw": raw,
    }


# ----------------------------------------------------------------------------- submissions

# The panoptic challenge takes its own zip, beside the lidarseg one.
PANOPTIC_SUBMISSION = "panoptic_submission"


def _write_atomic(path, write) -> None:
    """`write(file)` into an in-memory file, stored whole at `path` (`storage.write_bytes`)."""
    buf = io.BytesIO()
    write(buf)
    storage.write_bytes(path, buf.getvalue())


def write_prediction(out_dir, split_name: str, token: str, semantic, instance=None) -> pathlib.Path:
    """nuScenes results: OUT/lidarseg/<split>/<token>_lidarseg.bin (uint8 lidarseg class
    index 1-16, which is our train id: the devkit evaluator compares predictions with the
    16-class mapping of the ground truth) and, with `instance`, the panoptic challenge's
    own submission folder OUT/panoptic_submission/panoptic/<split>/<token>_panoptic.npz
    (`data` uint16 class * 1000 + instance; the two challenges take separate zips, each
    with its own <split>/submission.json)."""
    out_dir = storage.path(out_dir)
    sem = np.asarray(semantic)
    k = labels_lib.NUSCENES.num_classes
    if sem.size and (sem.min() < 1 or sem.max() >= k):
        # The devkit: "predictions are between 1 and 16 (inclusive); 0 is ignored".
        raise ValueError(
            f"nuScenes prediction for {token}: class ids out of range [1, {k - 1}] "
            f"(got {sem.min()}..{sem.max()})"
        )
    if instance is not None and np.asarray(instance).size and np.asarray(instance).max() >= 1000:
        raise ValueError(
            f"nuScenes panoptic prediction for {token}: instance ids must be < 1000 "
            "(class * 1000 + instance)"
        )
    path = out_dir / "lidarseg" / split_name / f"{token}_lidarseg.bin"
    _write_atomic(path, lambda f: f.write(sem.astype(np.uint8).tobytes()))
    if instance is not None:
        data = (sem.astype(np.uint16) * 1000 + np.asarray(instance).astype(np.uint16)).astype(
            np.uint16
        )
        pan = out_dir / PANOPTIC_SUBMISSION / "panoptic" / split_name / f"{token}_panoptic.npz"
        _write_atomic(pan, lambda f: np.savez_compressed(f, data=data))
    return path


def write_submission_json(out_dir, split_name: str, task: str | None = None) -> pathlib.Path:
    """OUT/<split>/submission.json with the `meta` dict the nuScenes server expects: the
    five modality flags for lidarseg, plus `task` ("segmentation") for panoptic."""
    meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
            "use_external": False}  # fmt: skip
    if task is not None:
        meta = {"task": task, **meta}
    path = storage.join(out_dir, split_name, "submission.json")
    _write_atomic(path, lambda f: f.write(json.dumps({"meta": meta}, indent=2).encode()))
    return path
