"""Spinning LiDAR models: the Velodyne HDL-64E of SemanticKITTI and the HDL-32E of nuScenes.

A sensor is a set of beam blocks; each block is a column of beam elevations fired at a
fixed number of azimuth steps per revolution. Ranges beyond `max_range` give no return.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Sensor:
    """A spinning LiDAR: beam blocks of (elevations in degrees, azimuth steps).

    `intensity_scale` and `ring_channel` describe the point records the sensor's dataset
    stores: remission in [0, 1] and no ring (SemanticKITTI) or intensity in [0, 255]
    followed by the beam index (nuScenes). `ring_from_bottom`: the dataset numbers the
    beams from the bottom one (nuScenes: ring 0 is the lowest beam), else from the top.
    """

    name: str
    blocks: tuple[tuple[tuple[float, ...], int], ...]
    height: float
    max_range: float
    range_noise: float
    dropout: tuple[float, float]  # per-scan dropout rate drawn from this interval
    min_points: int  # a required class with fewer points triggers a re-sample
    intensity_scale: float = 1.0
    ring_channel: bool = False
    ring_from_bottom: bool = False

    @property
    def num_beams(self) -> int:
        return sum(len(e) for e, _ in self.blocks)

    def pack(self, points: np.ndarray, ring: np.ndarray) -> np.ndarray:
        """The stored point records from (N, 4) x, y, z, remission and (N,) beam indices."""
        if self.intensity_scale == 1.0 and not self.ring_channel:
            return points
        cols = [points[:, :3], points[:, 3:4] * self.intensity_scale]
        if self.ring_channel:
            cols.append(ring[:, None])
        return np.concatenate(cols, 1).astype(np.float32)


def _lin(a: float, b: float, n: int) -> tuple[float, ...]:
    return tuple(float(x) for x in np.linspace(a, b, n))


# HDL-64E as mounted on the KITTI car (1.73 m above the road): 64 beams in an upper and a
# lower block of 32, from +2 to -24.8 degrees (26.8 degree vertical field of view); the
# upper block is denser (about 1/3 degree apart) than the lower one (about 1/2 degree).
HDL64 = Sensor(
    "HDL-64E",
    blocks=((_lin(2.0, -8.33, 32), 2170), (_lin(-8.83, -24.8, 32), 2090)),
    height=1.73,
    max_range=80.0,
    range_noise=0.015,
    dropout=(0.05, 0.10),
    min_points=15,
)
# HDL-32E as mounted on the nuScenes car (1.84 m): 32 beams 4/3 degrees apart from +10.67
# to -30.67 degrees (its datasheet; the shared nuScenes scan's beams lie at +10.6 to -30.6,
# median elevation per ring) at 20 Hz, so about half the azimuth steps of the HDL-64E at
# 10 Hz; nuScenes numbers its rings from the bottom beam.
HDL32 = Sensor(
    "HDL-32E",
    blocks=((_lin(10.67, -30.67, 32), 1085),),
    height=1.84,
    max_range=80.0,
    range_noise=0.02,
    dropout=(0.03, 0.06),
    min_points=4,
    intensity_scale=255.0,
    ring_channel=True,
    ring_from_bottom=True,
)
# Scan modes: the sensor that each one simulates.
SENSORS = {"hdl64": HDL64, "nuscenes": HDL32}
MODES = tuple(SENSORS)
