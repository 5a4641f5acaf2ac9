"""Synthetic LiDAR scans of procedural urban scenes: the embedded default dataset.

A scene is a set of analytic primitives in sensor coordinates (sensor at the origin,
flat ground at z = -height):

- ground regions as functions of (x, y) in a road-aligned frame (road with dashed lane
  markings, parking strips, sidewalks raised by a 0.15 m kerb, terrain with small bumps,
  other-ground patches), optionally with a crossing road and a gentle curve (`road`);
- yaw-rotated boxes (buildings, fences, hedges, vehicles, sign plates, parked bikes),
  vertical capped cylinders (poles, trunks, people, riders) and ellipsoids (tree crowns,
  bushes, heads) (`objects`, placed by `scene`).

All rays of one revolution (HDL-64E: 2 blocks x 32 beams x ~2100 azimuth steps) are cast
with numpy (`raycast`), and the hits become labelled points (`scan`). Every scan holds all
19 SemanticKITTI train classes by default.

Modes (keys of `SENSORS` and `writer.LAYOUTS`): "hdl64" (Velodyne HDL-64E, SemanticKITTI
layout, points x, y, z, remission in [0, 1]) and "nuscenes" (Velodyne HDL-32E, 32 beams
from +10.67 to -30.67 degrees, nuScenes layout, points x, y, z, intensity in [0, 255],
ring, ring 0 the bottom beam as in nuScenes).

Command line: `python -m rangeformer_jax.data.synthetic --out DIR` (see `__main__`).
"""

from rangeformer_jax.data.synthetic.scan import ALL_CLASSES, generate_scan, scan_rng
from rangeformer_jax.data.synthetic.sensors import HDL32, HDL64, MODES, SENSORS, Sensor
from rangeformer_jax.data.synthetic.writer import LAYOUTS, write_dataset

__all__ = [
    "ALL_CLASSES",
    "HDL32",
    "HDL64",
    "LAYOUTS",
    "MODES",
    "SENSORS",
    "Sensor",
    "generate_scan",
    "scan_rng",
    "write_dataset",
]
