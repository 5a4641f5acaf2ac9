"""SemanticKITTI / ScribbleKITTI reader and submission writer (paper §4 datasets).

Layout: ROOT/sequences/NN/velodyne/XXXXXX.bin (float32 x, y, z, remission per point) and
ROOT/sequences/NN/labels/XXXXXX.label (uint32: raw semantic id in the lower 16 bits,
instance id in the upper 16). ScribbleKITTI keeps the scans and puts its labels under
`scribbles/`. The test split (11-21) has no labels.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib

import numpy as np

from rangeformer_jax.data import labels as labels_lib
from rangeformer_jax.data import storage

TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")
VALID_SEQUENCES = ("08",)
TEST_SEQUENCES = tuple(f"{i:02d}" for i in range(11, 22))
SPLITS = {
    "train": TRAIN_SEQUENCES,
    "valid": VALID_SEQUENCES,
    "val": VALID_SEQUENCES,
    "test": TEST_SEQUENCES,
}


class DataError(ValueError):
    """A dataset file or folder is missing or malformed; the message names it."""


@dataclasses.dataclass(frozen=True)
class ScanRecord:
    """One scan of the index: sequence, frame, and the files that hold it."""

    sequence: str
    frame: str
    scan_path: pathlib.Path
    label_path: pathlib.Path | None


def _normalise_sequence(seq) -> str:
    return f"{int(seq):02d}" if str(seq).isdigit() else str(seq)


def sequence_list(sequences) -> list[str]:
    """Two-digit sequence names of a split name ("train", "valid", "test"), one sequence
    ("08" or 8) or a sequence of them; a sequence listed twice is an error."""
    if isinstance(sequences, str) and sequences in SPLITS:
        sequences = SPLITS[sequences]
    elif isinstance(sequences, (str, int)):
        sequences = [sequences]  # one sequence, not its characters
    names = [_normalise_sequence(seq) for seq in sequences]
    repeated = sorted({seq for seq in names if names.count(seq) > 1})
    if repeated:
        raise DataError(f"sequences listed more than once: {repeated} (in {names})")
    return names


def scan_index(
    root: str | os.PathLike,
    sequences,
    label_dir: str | None = "labels",
    frames: tuple[int, int] | None = None,
    require_labels: bool = False,
) -> list[ScanRecord]:
    """All scans of `sequences` under `root`, sorted by (sequence, frame).

    Args:
      root: dataset root holding `sequences/`.
      sequences: sequence names or numbers ("00", 8, ...) or a split name (train/valid/test).
      label_dir: "labels" (SemanticKITTI), "scribbles" (ScribbleKITTI) or None (no labels).
      frames: optional [start, stop) range of frame numbers to keep (small real subsets).
      require_labels: raise if a scan has no label file (training); otherwise it gets None.
    """
    root = storage.path(root)
    sequences = sequence_list(sequences)
    if not (root / "sequences").is_dir():
        raise DataError(
            f"SemanticKITTI root not found: {root / 'sequences'} does not exist. Point "
            "--config.data.root at the folder that holds 'sequences/', or run the synthetic "
            "demo: python launch.py --config=configs/demo.py --workdir=/tmp/demo"
        )
    records = []
    for seq in sequences:
        velo = root / "sequences" / seq / "velodyne"
        if not velo.is_dir():
            raise DataError(f"sequence folder missing: {velo}")
        label_names = _names(root / "sequences" / seq / label_dir) if label_dir else set()
        for scan in sorted(velo.glob("*.bin")):
            frame = scan.stem
            if frames is not None:
                if not frame.isdigit():
                    raise DataError(
                        f"{scan}: frame names must be numbers to select frames {frames}"
                    )
                if not frames[0] <= int(frame) < frames[1]:
                    continue
            label = None
            if label_dir is not None:
                candidate = root / "sequences" / seq / label_dir / f"{frame}.label"
                if candidate.name in label_names:
                    label = candidate
                elif require_labels:
                    raise DataError(f"label file missing for {scan}: expected {candidate}")
            records.append(ScanRecord(seq, frame, scan, label))
    if not records:
        raise DataError(
            f"no scans found in sequences {list(sequences)} under {root}"
            + (f" for frames {frames}" if frames else "")
        )
    return records


def _names(folder) -> set[str]:
    """The names in a folder (one listing, not a request per file on a bucket)."""
    return {p.name for p in folder.iterdir()} if folder.is_dir() else set()


def read_points(path: str | os.PathLike, num_fields: int) -> np.ndarray:
    """(N, num_fields) float32 from a raw float32 file (local or a URL, `storage`); clear
    errors for bad files."""
    path = storage.path(path)
    try:
        points = storage.read_records(path, np.float32, 4 * num_fields)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise DataError(f"{path}: scan file not found") from None
    except storage.PartialRecordError as e:
        raise DataError(f"{path}: truncated or not a {num_fields}-float point file ({e})") from None
    return points.reshape(-1, num_fields)


def read_scan(path: str | os.PathLike) -> np.ndarray:
    """(N, 4) float32 x, y, z, remission. Non-finite points are kept (the projection drops
    and counts them); an empty scan is an error."""
    points = read_points(path, 4)
    if points.shape[0] == 0:
        raise DataError(f"{path}: empty scan (0 points)")
    return points


def read_label(path: str | os.PathLike, num_points: int | None = None):
    """(semantic_raw (N,) int32, instance (N,) int32) from a .label file.

    With `num_points`, a count mismatch with the scan is an error naming the file.
    """
    path = storage.path(path)
    try:
        raw = storage.read_records(path, np.uint32, 4)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise DataError(f"{path}: label file not found") from None
    except storage.PartialRecordError as e:
        raise DataError(f"{path}: truncated label file ({e})") from None
    if num_points is not None and raw.shape[0] != num_points:
        raise DataError(f"{path}: {raw.shape[0]} labels for a scan of {num_points} points")
    return (raw & 0xFFFF).astype(np.int32), (raw >> 16).astype(np.int32)


def load_record(
    record: ScanRecord, label_set: labels_lib.LabelSet = labels_lib.SEMANTIC_KITTI
) -> dict:
    """Read one scan and its labels: {points (N,4), semantic (N,) train ids or None,
    instance (N,) (label >> 16) or None, raw (N,) raw semantic ids (label & 0xFFFF) or
    None}."""
    points = read_scan(record.scan_path)
    semantic = instance = raw = None
    if record.label_path is not None:
        raw, instance = read_label(record.label_path, points.shape[0])
        semantic = labels_lib.remap(raw, label_set, source=str(record.label_path))
    return {"points": points, "semantic": semantic, "instance": instance, "raw": raw}


def write_predictions(
    out_dir: str | os.PathLike,
    sequence: str,
    frame: str,
    semantic_train: np.ndarray,
    instance: np.ndarray | None = None,
    label_set: labels_lib.LabelSet = labels_lib.SEMANTIC_KITTI,
) -> pathlib.Path:
    """Write a benchmark submission file OUT/sequences/NN/predictions/XXXXXX.label
    (`write_label`)."""
    path = storage.join(out_dir, "sequences", sequence, "predictions", f"{frame}.label")
    return write_label(path, semantic_train, instance, label_set)


def write_label(
    path: str | os.PathLike,
    semantic_train: np.ndarray,
    instance: np.ndarray | None = None,
    label_set: labels_lib.LabelSet = labels_lib.SEMANTIC_KITTI,
) -> pathlib.Path:
    """One .label file: uint32 raw ids via the inverse learning map, instance ids in the
    upper 16 bits. Written to a temporary name and renamed, so a file is either whole or
    absent."""
    semantic_train = np.asarray(semantic_train)
    if semantic_train.min(initial=0) < 0 or semantic_train.max(initial=0) >= label_set.num_classes:
        raise ValueError(f"prediction train ids out of range [0, {label_set.num_classes})")
    raw = label_set.inverse_lut()[semantic_train].astype(np.uint32)
    if instance is not None:
        instance = np.asarray(instance).astype(np.uint32)
        if instance.max(initial=0) > 0xFFFF:
            raise ValueError("instance ids must fit in 16 bits")
        raw = raw | (instance << np.uint32(16))
    path = storage.path(path)
    storage.write_bytes(path, raw.tobytes())
    return path
