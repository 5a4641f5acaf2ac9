"""One synthetic scan: sample a scene, cast one revolution, turn the hits into points.

Returns beyond the sensor's `max_range`, a per-scan random dropout and semi-transparent
surfaces remove points; range noise (sensor noise plus surface roughness) is added along
each ray. Labels are raw SemanticKITTI ids (`labels.KITTI_RAW`; lane markings 60, moving
cars 252, bins / benches 99 -> ignore); thing instances are numbered 1.. within a scan
(not tracked over a sequence), stuff has instance 0.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable

import numpy as np

from rangeformer_jax.data import labels as labels_lib
from rangeformer_jax.data.synthetic import objects as ob
from rangeformer_jax.data.synthetic import raycast
from rangeformer_jax.data.synthetic.road import GROUND_IDS, sample_layout
from rangeformer_jax.data.synthetic.scene import Scene, populate
from rangeformer_jax.data.synthetic.sensors import MODES, SENSORS, Sensor

# The 19 SemanticKITTI train classes, each guaranteed in every scan by default.
ALL_CLASSES = tuple(labels_lib.SEMANTIC_KITTI.class_names[1:])
# Scenes sampled per scan before one whose required classes all have enough points.
_ATTEMPTS = 4


def _as_rng(rng) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise TypeError(f"rng: expected numpy Generator or int seed, got {type(rng).__name__}")


def _check_required(require) -> set[str]:
    if require is None:
        return set(ALL_CLASSES)
    req = {require} if isinstance(require, str) else set(require)
    bad = sorted(req - set(ALL_CLASSES))
    if bad:
        raise ValueError(
            f"require: unknown SemanticKITTI class names {bad}; expected among {list(ALL_CLASSES)}"
        )
    return req


def _missing(sem: np.ndarray, required: set[str], min_points: int) -> list[str]:
    """Required train classes with fewer than `min_points` points."""
    counts = np.bincount(
        labels_lib.remap(sem, labels_lib.SEMANTIC_KITTI),
        minlength=labels_lib.SEMANTIC_KITTI.num_classes,
    )
    names = labels_lib.SEMANTIC_KITTI.class_names
    return [n for n in sorted(required) if counts[names.index(n)] < min_points]


def _cast(rng: np.random.Generator, sensor: Sensor, required: set[str]):
    """Sample one scene and fill the depth buffers: (blocks, primitives)."""
    lay = sample_layout(rng)
    sc = Scene(rng, lay, sensor.height)
    populate(sc, required)
    prims = sc.primitives()
    blocks = raycast.make_blocks(sensor, rng)
    for blk in blocks:
        raycast.cast_ground(blk, lay, sensor)
        for i, p in enumerate(prims):
            raycast.cast_prim(blk, p, len(GROUND_IDS) + i, rng)
    return blocks, prims


def _tables(rng: np.random.Generator, prims: list[ob.Prim]):
    """Per depth-buffer id (ground regions first): semantic, instance, remission mean and
    per-point std, extra range noise."""
    sem_t = np.array(list(GROUND_IDS) + [p.sem for p in prims], np.uint32)
    inst_t = np.array([0] * len(GROUND_IDS) + [p.inst for p in prims], np.uint32)
    rem = ob.REMISSION
    ground_rem = [rem[g][0] + rng.normal(0, rem[g][1]) for g in GROUND_IDS]
    rem_t = np.array(ground_rem + [p.rem for p in prims])
    rstd_t = np.array([rem[g][2] for g in GROUND_IDS] + [p.rem_std for p in prims])
    noise_t = np.array([ob.ROUGHNESS.get(g, 0.0) for g in GROUND_IDS] + [p.noise for p in prims])
    return sem_t, inst_t, rem_t, rstd_t, noise_t


def _points(rng: np.random.Generator, sensor: Sensor, blocks, tables):
    """Noisy, thinned returns of the depth buffers: (points (N,4), semantic, instance, ring)."""
    sem_t, inst_t, rem_t, rstd_t, noise_t = tables
    dropout = float(rng.uniform(*sensor.dropout))
    out_pts, out_sem, out_inst, out_ring = [], [], [], []
    ring0 = 0
    for blk in blocks:
        keep = blk.pid >= 0
        rows = np.nonzero(keep)
        pid = blk.pid[keep]
        t = blk.t[keep]
        t = t + rng.normal(0, 1, t.shape) * np.hypot(sensor.range_noise, noise_t[pid])
        keep2 = (rng.random(t.shape) >= dropout) & (t > 0.5) & (t <= sensor.max_range - 1e-3)
        d = np.stack([blk.dx[keep], blk.dy[keep], blk.dz[keep]], 1)
        xyz = d * t[:, None]
        rem = np.clip(rem_t[pid] + rng.normal(0, 1, t.shape) * rstd_t[pid], 0.0, 1.0)
        out_pts.append(np.concatenate([xyz, rem[:, None]], 1)[keep2])
        out_sem.append(sem_t[pid][keep2])
        out_inst.append(inst_t[pid][keep2])
        out_ring.append((rows[0] + ring0)[keep2].astype(np.uint8))
        ring0 += len(blk.elev)
    # Points are ordered ring-major (top beam first), azimuth-ascending within a ring.
    ring = np.concatenate(out_ring)
    order = np.argsort(ring, kind="stable")
    points = np.concatenate(out_pts)[order].astype(np.float32)
    sem = np.concatenate(out_sem)[order]
    inst = np.concatenate(out_inst)[order]
    ring = ring[order]
    return points, sem, inst, ring


def _scan_once(rng: np.random.Generator, sensor: Sensor, required: set[str]):
    """Sample one scene and cast all rays: (points (N,4), semantic, instance, ring)."""
    blocks, prims = _cast(rng, sensor, required)
    return _points(rng, sensor, blocks, _tables(rng, prims))


def generate_scan(
    rng: np.random.Generator | int,
    *,
    mode: str = "hdl64",
    require: Iterable[str] | None = None,
    return_ring: bool = False,
):
    """One synthetic scan of a fresh procedural scene, in sensor coordinates.

    Args:
      rng: numpy Generator or int seed; the scan is a pure function of its state.
      mode: a key of `SENSORS`: "hdl64" (HDL-64E, SemanticKITTI) or "nuscenes" (HDL-32E,
        32 beams, +10.67..-30.67 deg).
      require: SemanticKITTI train-class names that get one guaranteed visible instance
        near the sensor (default None = all 19; () = counts only). A scan whose required
        class has fewer than `Sensor.min_points` points is re-sampled.
      return_ring: also return the (N,) uint8 beam index as the mode's dataset numbers
        it: 0 = top beam ("hdl64"), 0 = bottom beam ("nuscenes", its ring column).

    Returns:
      points: (N, 4) float32 x, y, z, remission in [0, 1] ("hdl64"), or (N, 5) float32
        x, y, z, intensity in [0, 255], ring ("nuscenes").
      semantic_raw: (N,) uint32 raw SemanticKITTI ids (both modes; no nuScenes labels).
      instance: (N,) uint32, 1.. per thing within the scan, 0 for stuff.
      ring: (N,) uint8, only with return_ring.
    """
    if mode not in SENSORS:
        raise ValueError(f"mode: expected one of {list(MODES)}, got {mode!r}")
    rng = _as_rng(rng)
    required = _check_required(require)
    sensor = SENSORS[mode]

    for attempt in range(_ATTEMPTS):
        points, sem, inst, ring = _scan_once(rng, sensor, required)
        if attempt == _ATTEMPTS - 1 or not _missing(sem, required, sensor.min_points):
            break
    if sensor.ring_from_bottom:
        ring = (sensor.num_beams - 1 - ring.astype(np.int64)).astype(np.uint8)
    points = sensor.pack(points, ring)
    if return_ring:
        return points, sem, inst, ring
    return points, sem, inst


def scan_rng(seed: int, sequence: str, index: int) -> np.random.Generator:
    """The generator of scan `index` of `sequence`: independent of every other scan."""
    key = int(sequence) if sequence.isdigit() else zlib.crc32(sequence.encode())
    return np.random.default_rng(
        np.random.SeedSequence(entropy=int(seed), spawn_key=(key, int(index)))
    )
