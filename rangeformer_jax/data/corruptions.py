"""The eight Robo3D corruptions (Kong et al., "Robo3D: Towards Robust and Reliable 3D
Perception against Corruptions", ICCV 2023, §3 and appendix) at its three severities.

Every corruption is a pure numpy function (points, labels, rng) -> (points, labels):

  points  (N, C) float32 as stored in the dataset's files: SemanticKITTI (and the synthetic
          scenes, written in its layout) x, y, z, remission in [0, 1]; nuScenes x, y, z,
          intensity 0-255, ring (beam index 0-31). `to_file_points` / `from_file_points`
          convert from / to the readers' (points (N, 4) intensity in [0, 1], ring).
  labels  (N,) int train ids, 0 = ignore.
  rng     a numpy random generator. Both `np.random.Generator` and `np.random.RandomState`
          work: the functions draw in the same order and with the same calls as Robo3D's
          generators, so a `RandomState` seeded like their `np.random` reproduces them.

Label rules (Robo3D's): dropped points leave with their labels; points turned into noise
(fog and snow returns, crosstalk) become 0 (ignore: Robo3D writes raw ids outside the
learning map, 21 / 22 / 23 for SemanticKITTI and 41 / 42 / 43 for nuScenes); moved points
keep theirs. `corrupt(...)` applies one corruption at a severity; `corruption_rng` gives the
generator of one (seed, scan, corruption, severity), which makes every corrupted copy
deterministic. Snow's physics (Hahner et al., CVPR 2022: beams traced through sampled
snowflake disks) is in data/snow.py, fog's and wet ground's in data/weather.py.
"""

from __future__ import annotations

import numpy as np

from rangeformer_jax.data import snow as snow_lib
from rangeformer_jax.data import weather

CORRUPTIONS = (
    "fog",
    "wet_ground",
    "snow",
    "motion_blur",
    "beam_missing",
    "crosstalk",
    "incomplete_echo",
    "cross_sensor",
)
SEVERITIES = ("light", "moderate", "heavy")
# Those `corrupt` can generate: all eight.
AUGMENTATIONS = CORRUPTIONS
KITTI, NUSCENES = "semantic_kitti", "nuscenes"

# Severity parameters (light, moderate, heavy), from Robo3D's generator scripts (their
# comments and .sh files). Marked "assumed" where the nuScenes scripts state no severity
# (they state only the default, which is used as "light").
PARAMS = {
    KITTI: {
        "fog": (0.008, 0.05, 0.2),  # backscattering coefficient beta (1/sr)
        "wet_ground": ((0.0002, 0.3), (0.001, 0.3), (0.0012, 0.7)),  # water (m), noise floor
        "snow": ((0.5, 2.0), (1.0, 1.6), (2.5, 1.6)),  # snowfall (mm/h), terminal vel. (m/s)
        "motion_blur": (0.2, 0.25, 0.3),  # translation std (m)
        "beam_missing": (16, 32, 48),  # beams dropped (drawn with replacement)
        "crosstalk": (0.006, 0.008, 0.01),  # fraction of points
        "incomplete_echo": (0.75, 0.85, 0.95),  # fraction of vehicle points dropped
        "cross_sensor": (16, 32, 48),  # of 64 beams dropped on a fixed pattern
    },
    NUSCENES: {
        "fog": (0.008, 0.05, 0.2),
        "wet_ground": ((0.0002, 0.2), (0.001, 0.3), (0.0012, 0.7)),
        "snow": ((0.5, 2.0), (1.0, 1.6), (2.5, 1.6)),
        "motion_blur": (0.2, 0.25, 0.3),  # assumed: the script's default is 0.2
        "beam_missing": (8, 16, 24),
        "crosstalk": (0.03, 0.07, 0.12),  # assumed: the script's default is 0.03
        "incomplete_echo": (0.75, 0.85, 0.95),
        "cross_sensor": (8, 16, 24),  # of 32 beams
    },
}

# Sensor facts per dataset family.
_BEAMS = {KITTI: 64, NUSCENES: 32}
# beam_missing draws beams among these (Robo3D keeps the lowest and highest few).
_DROPPABLE_BEAMS = {KITTI: (4, 59), NUSCENES: (2, 29)}
# incomplete_echo: vehicle train ids, in the order Robo3D processes them.
_VEHICLES = {KITTI: (1, 2, 3, 4, 5), NUSCENES: (2, 3, 4, 5, 6, 9, 10)}
# wet_ground: ground train ids (road, parking, sidewalk, other-ground / driveable surface,
# other-flat, sidewalk).
_GROUND = {KITTI: (9, 10, 11, 12), NUSCENES: (11, 12, 13)}
IGNORE = 0
FOG_ALPHAS = weather.FOG_ALPHAS


def sensor_of(dataset: str) -> str:
    """The corruption parameter set of a registered dataset: nuScenes-C's for files that
    hold each point's ring of a 32-beam sensor (nuScenes), else SemanticKITTI-C's (HDL-64E
    scans stored beam after beam: SemanticKITTI, ScribbleKITTI, the synthetic scenes)."""
    from rangeformer_jax.data import datasets

    return NUSCENES if datasets.get(dataset).beams == _BEAMS[NUSCENES] else KITTI


def severity_params(corruption: str, severity: str, sensor: str):
    if corruption not in CORRUPTIONS:
        raise ValueError(f"unknown corruption {corruption!r} (one of {', '.join(CORRUPTIONS)})")
    if severity not in SEVERITIES:
        raise ValueError(f"unknown severity {severity!r} (one of {', '.join(SEVERITIES)})")
    return PARAMS[sensor][corruption][SEVERITIES.index(severity)]


def corruption_rng(seed: int, scan: int, corruption: str, severity: str) -> np.random.Generator:
    """The generator of one corrupted copy of scan index `scan`."""
    key = [int(seed), int(scan), CORRUPTIONS.index(corruption), SEVERITIES.index(severity)]
    return np.random.default_rng(np.random.SeedSequence(key))


def to_file_points(points: np.ndarray, ring: np.ndarray | None, sensor: str) -> np.ndarray:
    """Readers' points (N, >=4, intensity in [0, 1]) and ring -> the file layout above."""
    points = np.asarray(points, np.float32)[:, :4]
    if sensor == KITTI:
        return points.copy()
    if ring is None:
        raise ValueError("nuScenes corruptions need each point's ring index")
    out = np.concatenate([points, np.asarray(ring, np.float32)[:, None]], axis=1)
    out[:, 3] *= 255.0
    return out


def from_file_points(points: np.ndarray, sensor: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Inverse of `to_file_points`: ((N, 4) intensity in [0, 1], ring (N,) int32 or None)."""
    points = np.asarray(points, np.float32)
    if sensor == KITTI:
        return points[:, :4].copy(), None
    out = points[:, :4].copy()
    out[:, 3] = np.clip(out[:, 3] / 255.0, 0.0, 1.0)
    return out, np.rint(points[:, 4]).astype(np.int32)


def kitti_rings(points: np.ndarray) -> np.ndarray:
    """(N,) int64 beam index of a SemanticKITTI scan from its file order: the points are
    stored beam after beam, each a turn starting behind the sensor, so a new beam starts
    where the azimuth fraction jumps from above 0.8 to below 0.2 (clipped to 0-63)."""
    yaw = -np.arctan2(points[:, 1], -points[:, 0])
    frac = 0.5 * (yaw / np.pi + 1.0)
    start = np.zeros(frac.shape, frac.dtype)
    start[np.nonzero((frac[1:] < 0.2) & (frac[:-1] > 0.8))[0] + 1] = 1
    return np.clip(np.cumsum(start), 0, 63).astype(np.int64)


def _rings(points: np.ndarray, sensor: str) -> np.ndarray:
    return kitti_rings(points) if sensor == KITTI else points[:, -1].astype(np.int64)


def _check(points, labels):
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 4:
        raise ValueError(f"corruption points: expected (N, >=4), got {points.shape}")
    labels = np.asarray(labels)
    if labels.shape != (points.shape[0],):
        raise ValueError(f"corruption labels: expected ({points.shape[0]},), got {labels.shape}")
    return points.astype(np.float32, copy=True), labels.copy()


# ----------------------------------------------------------------------------- sensor faults


def beam_missing(points, labels, rng, num_beams: int, sensor: str = KITTI):
    """Drop every point of `num_beams` beams drawn uniformly (with replacement, so fewer
    distinct beams may go) among the droppable ones."""
    points, labels = _check(points, labels)
    lo, hi = _DROPPABLE_BEAMS[sensor]
    drop = rng.choice(np.arange(lo, hi, 1), num_beams)
    keep = ~np.isin(_rings(points, sensor), drop)
    return points[keep], labels[keep]


def cross_beams(num_beams: int, sensor: str = KITTI) -> np.ndarray:
    """The beams cross_sensor drops: every 4th / 2nd from beam 1 for a quarter / half of
    the beams, and beams int(1 + 1.33 k) for three quarters."""
    total = _BEAMS[sensor]
    step = {total // 4: 4, total // 2: 2, 3 * total // 4: 1.33}.get(int(num_beams))
    if step is None:
        raise ValueError(f"cross_sensor: {num_beams} of {total} beams is not a Robo3D setting")
    beams = np.arange(1, total, step).astype(int)
    if len(beams) != num_beams:
        raise AssertionError(f"cross_sensor pattern has {len(beams)} beams, not {num_beams}")
    return beams


def cross_sensor(points, labels, rng=None, num_beams: int = 16, sensor: str = KITTI):
    """A sensor with fewer beams and half the horizontal resolution: drop the fixed beams
    of `cross_beams`, then keep every second remaining point (no random draw)."""
    points, labels = _check(points, labels)
    keep = ~np.isin(_rings(points, sensor), cross_beams(num_beams, sensor))
    return points[keep][::2], labels[keep][::2]


def crosstalk(points, labels, rng, fraction: float, sensor: str = KITTI):
    """Another LiDAR's pulses: int(fraction N) distinct points get N(0, 3²) noise on x, y,
    z and intensity (in the file's units; nuScenes' ring is untouched) and become noise
    (ignore)."""
    points, labels = _check(points, labels)
    n = points.shape[0]
    cols = points.shape[1] if sensor == KITTI else points.shape[1] - 1
    count = int(fraction * n)
    index = rng.choice(n, count, replace=False)
    points[index, :cols] += rng.normal(size=(count, cols)) * 3.0
    labels[index] = IGNORE
    return points, labels


def incomplete_echo(points, labels, rng, drop_ratio: float, sensor: str = KITTI):
    """Dark vehicle paint returns too little light: of each vehicle class with more than 10
    points, int(drop_ratio n) of its points (drawn without replacement) are dropped."""
    points, labels = _check(points, labels)
    for cls in _VEHICLES[sensor]:
        where = np.flatnonzero(labels == cls)
        if where.size > 10:
            drop = rng.choice(where, int(where.size * drop_ratio), replace=False)
            keep = np.ones(labels.shape, bool)
            keep[drop] = False
            points, labels = points[keep], labels[keep]
    return points, labels


def motion_blur(points, labels, rng, trans_std: float, sensor: str = KITTI):
    """Ego-motion during a sweep: one N(0, trans_std²) translation of the whole scan, then
    per-point jitter N(0, (0.1 trans_std)²) on x and y, N(0, (0.05 trans_std)²) on z, each
    clipped to ±3 trans_std."""
    points, labels = _check(points, labels)
    shift = np.array([rng.normal(0, trans_std, 1) for _ in range(3)]).T
    points[:, 0:3] += shift
    n = points.shape[0]
    for axis, scale in ((0, 0.1), (1, 0.1), (2, 0.05)):
        jitter = rng.normal(loc=0.0, scale=trans_std * scale, size=n)
        points[:, axis] += np.clip(jitter, -3 * trans_std, 3 * trans_std)
    return points, labels


# ----------------------------------------------------------------------------- weather


def fog(
    points,
    labels,
    rng,
    beta: float,
    sensor: str = KITTI,
    alpha: float | None = None,
    table=None,
    noise: float = 10.0,
):
    """Fog (Hahner et al. 2021, data/weather.py): the hard target's intensity is attenuated
    by e^{-2αr}; where the fog's own response, table integral · i₀ · r² · β / β₀ (β₀ = γ/π,
    γ = 1e-6), exceeds it, the point moves to the fog response's range (times r / u with u
    ~ U(r - 10, r + 10)), takes that response as intensity and becomes noise (ignore).

    α is drawn uniformly from `FOG_ALPHAS` unless given; `table` (distance, integral) of
    that α overrides `weather.fog_table(alpha)`. nuScenes intensities are rounded after
    the attenuation (0-255 integers). Draws: α (if not given), then one uniform per fog
    point in point order.
    """
    points, labels = _check(points, labels)
    if alpha is None:
        alpha = rng.choice(np.asarray(FOG_ALPHAS), size=1)[0]
    # A float64 scalar: the attenuation is computed in float64 before rounding to the
    # file's float32.
    alpha = np.float64(alpha)
    distance_table, integral_table = table if table is not None else weather.fog_table(float(alpha))
    beta_0 = weather.FOG_GAMMA / np.pi
    r0 = np.linalg.norm(points[:, 0:3], axis=1)  # float32, as the files' precision
    intensity0 = points[:, 3].copy()
    attenuated = np.exp(-2 * alpha * r0) * points[:, 3]
    if sensor == NUSCENES:
        attenuated = np.round(attenuated)
    points[:, 3] = attenuated
    key = np.rint(np.round(r0, 1).astype(np.float64) * 10).astype(np.int64)
    key = np.minimum(key, len(integral_table) - 1)
    fog_distance = np.asarray(distance_table, np.float64)[key]
    response = np.asarray(integral_table, np.float64)[key] * intensity0 * r0**2 * beta / beta_0
    is_fog = response > points[:, 3]
    out = points.astype(np.float64)
    idx = np.flatnonzero(is_fog)
    scale = fog_distance[idx] / r0[idx]
    xyz = points[idx, 0:3] * scale[:, None]
    if noise > 0 and idx.size:
        r = r0[idx]
        u = rng.uniform(low=r - noise, high=r + noise)
        xyz = xyz * (r / u)[:, None]
    out[idx, 0:3] = xyz
    out[idx, 3] = response[idx]
    labels[idx] = IGNORE
    return out.astype(np.float32), labels


def wet_ground(
    points,
    labels,
    rng=None,
    water_height: float = 0.0002,
    noise_floor: float = 0.3,
    sensor: str = KITTI,
    pavement_depth: float = 0.0012,
    power_factor: float = 15.0,
):
    """Wet road (Hahner et al. 2022's model, data/weather.py), no random draw. On the ground
    points (needs at least 1000): incidence from a flat ground, the laser's output power
    fitted linearly over range (power_factor times the fit of intensity / cos θ), the noise
    level from the lowest occupied intensity bin per range bin (10-70 m, linear fit, times
    noise_floor), ground reflectivity from the measured intensity; with the water fraction
    f = clip(water / pavement depth, 0, 1) the return becomes (1 - f) of the dry one plus f
    of the water film's transmittance; returns below the noise level are lost. The
    surviving ground points follow the others, with their new intensity.
    """
    points, labels = _check(points, labels)
    work = points
    if sensor == NUSCENES:
        work = points.copy()
        work[:, 3] = work[:, 3] / 255
    ground = np.isin(labels, _GROUND[sensor])
    planes = work[ground]
    if planes.shape[0] < 1000:
        return points, labels
    norm = np.linalg.norm(planes[:, :3], axis=1)
    angle = np.arccos(-np.divide(np.matmul(planes[:, :3], np.asarray([0, 0, 1])), norm * 1.0))
    cos = np.cos(angle)
    normalized = planes[:, 3] / cos
    distance = np.linalg.norm(planes[:, :3], axis=1)
    w, h = weather.linregress(distance, normalized)
    output_power = power_factor * (w * distance + h)
    low = 5 if sensor == KITTI else 0
    pw, ph = weather.noise_level_fit(distance, normalized, low, (w, h))
    threshold = noise_floor * (pw * distance + ph) * cos
    reflectivity = planes[:, 3] / cos / output_power
    ts, tp = weather.wet_ground_transmittance(angle, np.clip(reflectivity, 0.05, 1))
    t = np.maximum(tp, ts)
    f = np.clip(water_height / pavement_depth, 0, 1)
    wet = (1 - f) * reflectivity + f * t / angle
    new_intensity = np.clip(output_power * cos * wet, 0, planes[:, 3])
    new_intensity[new_intensity < threshold] = 0
    kept = new_intensity > threshold
    out = np.concatenate([work[~ground].astype(np.float64), planes[kept].astype(np.float64)])
    out[(~ground).sum() :, 3] = new_intensity[kept]
    if sensor == NUSCENES:
        out[:, 3] = np.clip(out[:, 3] * 255, 0, 255)
    out_labels = np.concatenate([labels[~ground], labels[ground][kept]])
    return out.astype(np.float32), out_labels


def snow(
    points,
    labels,
    rng,
    snowfall_rate: float = 0.5,
    terminal_velocity: float = 2.0,
    sensor: str = KITTI,
    particles=None,
):
    """Snowfall (Hahner et al. 2022, data/snow.py): each beam traced through its plane's
    snowflakes; a beam whose power peaks at a flake moves its point there and the point
    becomes snow (ignore); one that still peaks at its point takes the new intensity; every
    non-snow return below the noise level (fitted on the ground points; no cut with fewer
    than 3) is lost.

    Beams: SemanticKITTI's from `snow.kitti_channels`, nuScenes' from the ring column
    (kept as it is). `particles` {beam: (M, 3) x, y, radius} overrides the draw; else
    each beam present gets its own flakes from `rng` (`snow.sample_particles`), beams in
    increasing order. nuScenes intensities stay in 0-255 (new ones are integers)."""
    points, labels = _check(points, labels)
    if sensor == KITTI:
        channel = snow_lib.kitti_channels(points)
        # Robo3D's array holds the beam column: float64, remission scaled to 0-255.
        work = points.astype(np.float64)
        intensity = work[:, 3] * 255
    else:
        channel = points[:, 4].astype(np.int64)
        work = points
        intensity = points[:, 3]
    if particles is None:
        rain = snow_lib.rainfall_rate(snowfall_rate, terminal_velocity)
        occ = snow_lib.occupancy(snowfall_rate, terminal_velocity)
        beams = [int(c) for c in np.unique(channel) if 0 <= c < snow_lib.NUM_LASERS]
        particles = {c: snow_lib.sample_particles(rng, occ, rain) for c in beams}
    ground = np.isin(labels, _GROUND[sensor])
    xyz, new_i, is_snow, keep = snow_lib.simulate(work[:, :3], intensity, channel, ground,
                                                  particles)  # fmt: skip
    out = points.astype(np.float64)
    out[:, :3] = xyz
    out[:, 3] = new_i / 255 if sensor == KITTI else new_i
    labels[is_snow] = IGNORE
    return out[keep].astype(np.float32), labels[keep]


# ----------------------------------------------------------------------------- dispatch


def corrupt(points, labels, corruption: str, severity: str, rng, sensor: str = KITTI):
    """One corruption at one severity: (points, labels) in the layout above."""
    param = severity_params(corruption, severity, sensor)
    if corruption == "fog":
        return fog(points, labels, rng, beta=param, sensor=sensor)
    if corruption == "wet_ground":
        return wet_ground(
            points, labels, water_height=param[0], noise_floor=param[1], sensor=sensor
        )
    if corruption == "snow":
        return snow(points, labels, rng, snowfall_rate=param[0], terminal_velocity=param[1],
                    sensor=sensor)  # fmt: skip
    if corruption == "motion_blur":
        return motion_blur(points, labels, rng, trans_std=param, sensor=sensor)
    if corruption == "beam_missing":
        return beam_missing(points, labels, rng, num_beams=param, sensor=sensor)
    if corruption == "crosstalk":
        return crosstalk(points, labels, rng, fraction=param, sensor=sensor)
    if corruption == "incomplete_echo":
        return incomplete_echo(points, labels, rng, drop_ratio=param, sensor=sensor)
    return cross_sensor(points, labels, num_beams=param, sensor=sensor)
