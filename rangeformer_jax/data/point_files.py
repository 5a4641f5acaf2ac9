"""Point files of any origin, as predict mode and the sensor estimate read them: KITTI
`.bin` (x, y, z, remission 0-1), nuScenes `.pcd.bin` (x, y, z, intensity 0-255, ring) and
`.npy` N x >=4 float arrays."""

from __future__ import annotations

import io
import pathlib

import numpy as np

from rangeformer_jax.data import semantic_kitti, storage
from rangeformer_jax.data.semantic_kitti import DataError

# Point-file formats `predict_files` reads: suffix -> (float32 fields per point, the
# intensity's full scale). nuScenes sweeps store intensity 0-255, KITTI remission 0-1.
SCAN_FORMATS = {".pcd.bin": (5, 255.0), ".bin": (4, 1.0), ".npy": (None, 1.0)}


def scan_format(path: pathlib.Path) -> str | None:
    name = path.name.lower()
    return next((s for s in SCAN_FORMATS if name.endswith(s)), None)


def expand_inputs(pattern: str) -> list[pathlib.Path]:
    """The point files a path, a folder (its files, recursively) or a glob names, sorted;
    only files of a known format (`SCAN_FORMATS`). Local or a gs:// / s3:// URL."""
    path = storage.path(pattern)
    if path.is_dir():
        found = [p for p in path.rglob("*") if storage.is_url(p) or p.is_file()]
    elif storage.is_url(path):  # a glob's listing holds objects only
        found = storage.glob(pattern)
    else:
        found = [p for p in storage.glob(pattern) if p.is_file()]
    files = sorted(p for p in found if scan_format(p) is not None)
    if not files:
        raise FileNotFoundError(
            f"--input={pattern!r}: no point files ({', '.join(SCAN_FORMATS)}) found"
        )
    return files


def read_point_file(path: pathlib.Path, intensity_scale: float | None = None) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity in [0, 1] of a point file (`SCAN_FORMATS`); the
    raw intensity is divided by its format's full scale, or by `intensity_scale` (a sensor
    preset's) for the formats that do not fix one (.bin, .npy)."""
    fmt = scan_format(path)
    fields, scale = SCAN_FORMATS[fmt]
    if intensity_scale is not None and fmt != ".pcd.bin":
        scale = float(intensity_scale)
    raw = None
    if fields is not None:
        raw = semantic_kitti.read_points(path, fields)
        points = raw[:, :4].copy()
    else:
        try:
            source = io.BytesIO(path.read_bytes()) if storage.is_url(path) else path
            points = np.load(source, allow_pickle=False)
        except (ValueError, OSError) as e:
            raise DataError(f"{path}: not a readable .npy array ({e})") from None
        if points.ndim != 2 or points.shape[1] < 4 or not np.issubdtype(points.dtype, np.floating):
            raise DataError(
                f"{path}: expected an N x 4 float array (x, y, z, intensity), got "
                f"{points.dtype} {points.shape}"
            )
        points = np.asarray(points[:, :4], np.float32).copy()
    if points.shape[0] == 0:
        raise DataError(f"{path}: empty (0 points)")
    if raw is not None:
        _check_columns(path, raw.reshape(-1), fields)
    bad = int((~np.isfinite(points).all(axis=1)).sum())
    if bad:
        raise DataError(f"{path}: {bad} of {points.shape[0]} points have NaN / inf values")
    points[:, 3] /= scale
    return points


def _check_columns(path: pathlib.Path, raw: np.ndarray, fields: int) -> None:
    """A DataError when a raw float32 file (`raw`, its values in file order) holds another
    number of columns than its suffix says. KITTI's 4 columns end in a remission in
    [0, 1]; nuScenes' 5 end in a ring index (a small whole number). Read the wrong way,
    those columns hold coordinates instead."""
    looks_5 = raw.size % 5 == 0 and _ring_like(raw.reshape(-1, 5)[:, 4])
    looks_4 = raw.size % 4 == 0 and _remission_like(raw.reshape(-1, 4)[:, 3])
    if fields == 4 and looks_5 and not looks_4:
        raise DataError(
            f"{path}: holds 5 columns per point (x, y, z, intensity, ring: a nuScenes sweep), "
            "not KITTI's 4; name it .pcd.bin"
        )
    if fields == 5 and looks_4 and not looks_5:
        raise DataError(
            f"{path}: holds 4 columns per point (x, y, z, remission: KITTI), not nuScenes' "
            "5; name it .bin"
        )


def _ring_like(col: np.ndarray) -> bool:
    ok = np.isfinite(col)
    return bool(ok.all() and (col == np.round(col)).all() and col.min() >= 0 and col.max() < 256)


def _remission_like(col: np.ndarray) -> bool:
    ok = np.isfinite(col)
    return bool(ok.all() and col.min() >= 0 and col.max() <= 1.0)


def read_ring(path: pathlib.Path) -> np.ndarray | None:
    """(N,) int32 beam index of a point file that holds one (nuScenes .pcd.bin), else None."""
    if scan_format(path) != ".pcd.bin":
        return None
    return semantic_kitti.read_points(path, 5)[:, 4].astype(np.int32)
