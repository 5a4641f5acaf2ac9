"""Writing synthetic scans in the file layout of the dataset each mode imitates."""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Sequence

import numpy as np

from rangeformer_jax.data import storage
from rangeformer_jax.data.synthetic.scan import generate_scan, scan_rng
from rangeformer_jax.data.synthetic.sensors import MODES


@dataclasses.dataclass(frozen=True)
class SemanticKittiLayout:
    """ROOT/sequences/NN/velodyne/XXXXXX.bin (float32 records) and
    ROOT/sequences/NN/labels/XXXXXX.label (uint32 instance << 16 | raw semantic id)."""

    def prepare(self, root: pathlib.Path, seq: str) -> None:
        (root / "sequences" / seq / "velodyne").mkdir(parents=True, exist_ok=True)
        (root / "sequences" / seq / "labels").mkdir(parents=True, exist_ok=True)

    def write(self, root: pathlib.Path, seq: str, index: int, points, sem, inst) -> None:
        velodyne = root / "sequences" / seq / "velodyne" / f"{index:06d}.bin"
        storage.tofile(points.astype(np.float32), velodyne)
        label = (inst.astype(np.uint32) << 16) | sem.astype(np.uint32)
        storage.tofile(label, root / "sequences" / seq / "labels" / f"{index:06d}.label")

    def where(self, sequences: Sequence[str]) -> str:
        """The written folders, relative to ROOT."""
        return "sequences/{" + ",".join(sequences) + "}"


@dataclasses.dataclass(frozen=True)
class NuScenesLayout:
    """ROOT/samples/LIDAR_TOP/syn_NN_XXXXXX.pcd.bin (float32 records), points only: no
    lidarseg labels or JSON tables."""

    def prepare(self, root: pathlib.Path, seq: str) -> None:
        (root / "samples" / "LIDAR_TOP").mkdir(parents=True, exist_ok=True)

    def write(self, root: pathlib.Path, seq: str, index: int, points, sem, inst) -> None:
        storage.tofile(
            points.astype(np.float32),
            root / "samples" / "LIDAR_TOP" / f"syn_{seq}_{index:06d}.pcd.bin",
        )

    def where(self, sequences: Sequence[str]) -> str:
        return "samples/LIDAR_TOP"


# The file layout of each scan mode (the keys of sensors.SENSORS).
LAYOUTS = {"hdl64": SemanticKittiLayout(), "nuscenes": NuScenesLayout()}


def _scan_counts(sequences, scans_per_sequence) -> tuple[list[str], list[int]]:
    """Validated (sequence names, scan count per sequence)."""
    if isinstance(sequences, str):
        sequences = [sequences]
    sequences = [str(s) for s in sequences]
    if not sequences or any(not s for s in sequences):
        raise ValueError(f"sequences: expected non-empty names, got {sequences!r}")
    if isinstance(scans_per_sequence, (int, np.integer)):
        counts = [int(scans_per_sequence)] * len(sequences)
    else:
        counts = [int(c) for c in scans_per_sequence]
        if len(counts) != len(sequences):
            raise ValueError(
                f"scans_per_sequence: {len(counts)} counts for {len(sequences)} sequences"
            )
    if any(c < 0 for c in counts):
        raise ValueError(f"scans_per_sequence: counts must be >= 0, got {counts}")
    return sequences, counts


def write_dataset(
    root: str | os.PathLike,
    sequences: Sequence[str] = ("00", "01"),
    scans_per_sequence: int | Sequence[int] = 20,
    seed: int = 0,
    mode: str = "hdl64",
) -> pathlib.Path:
    """Write a synthetic dataset; same arguments give the same bytes.

    "hdl64": the SemanticKITTI layout (`SemanticKittiLayout`, float32 x4 records);
    "nuscenes": the nuScenes LIDAR_TOP layout (`NuScenesLayout`, float32 x5 records).
    Scan i of sequence s is `generate_scan(scan_rng(seed, s, i), mode=mode)`.
    Returns ROOT.
    """
    if mode not in LAYOUTS:
        raise ValueError(f"mode: expected one of {list(MODES)}, got {mode!r}")
    layout = LAYOUTS[mode]
    sequences, counts = _scan_counts(sequences, scans_per_sequence)
    root = storage.path(root)
    for seq, n in zip(sequences, counts, strict=True):
        layout.prepare(root, seq)
        for i in range(n):
            pts, sem, inst = generate_scan(scan_rng(seed, seq, i), mode=mode)
            layout.write(root, seq, i, pts, sem, inst)
    return root
