"""Snowfall on a LiDAR scan: Hahner et al., "LiDAR Snowfall Simulation for Robust 3D Object
Detection", CVPR 2022 (the simulation, §3), at the settings Robo3D (Kong et al., ICCV 2023) uses for
SemanticKITTI-C and nuScenes-C; `corruptions.snow` applies it.

Snowflakes. A snowfall rate S (mm/h) at terminal velocity v (m/s) fills the air with
an occupancy ratio ρ_s = S / (3.6e6 · ρ_snow v) (snow density 0.1 g/cm³) and corresponds to
the equivalent rainfall rate R = (S / (487 · 0.1 · 0.003 · v))^{3/2} mm/h; flake diameters
follow the exponential law of Gunn and Marshall (1958), rate 25.5 R^-0.48 per cm, capped at
20 mm. Each beam's plane gets its own flakes: balls dropped uniformly in a disk of radius
80 m around the sensor, cut by the plane at a uniform height inside the ball (a disk), drawn
until they cover ρ_s of the disk's area; a flake overlapping an earlier one or covering the
sensor is rejected (dart throwing). `sample_particles` draws one plane's (x, y, radius).

Beams. A beam of divergence 3 mrad towards a point: every flake nearer than the
point that enters the beam's wedge occludes the angular share of the beam not yet occluded
by a nearer flake; the rest reaches the point. The received power over range is the sum of
each reflector's sin² pulse (tau_h = 10 ns, 10 cm bins up to 120 m, receiver overlap ξ from
0.9 m to 1 m), each with power 0.9 · I_max · share · ξ(r) / r² (flakes are 90 % reflective;
as in the simulation Robo3D ran, the point's own return takes that constant too). Its
maximum decides: within 0.2 m of the point, the point only takes the new intensity (plus
the sensor's range-dependent intensity correction, focal distance and slope per laser of
the HDL-64E S3 calibration); elsewhere the point moves to the flake's range and becomes a
snow return. Finally every return not scattered by snow must exceed the sensor's noise
level, estimated from the ground's intensities (the wet-ground model's estimate, noise
floor 0.7, then a quadratic in range), or it is lost.

Precision: azimuths and ranges are computed at the precision of the arrays the simulation
Robo3D ran works on (float64 for SemanticKITTI, whose beam column makes the array float64;
the file's float32 for nuScenes), the rest in float64.
"""

from __future__ import annotations

import numpy as np

from rangeformer_jax.data import weather

SPEED_OF_LIGHT = weather.SPEED_OF_LIGHT
BEAM_DIVERGENCE_DEG = float(np.degrees(3e-3))  # 3 mrad, given in degrees as Robo3D does
SAMPLING_RADIUS = 80.0  # m: the disk the flakes are dropped in
SNOW_DENSITY = 0.1  # g/cm³
FLAKE_DIAMETER = 0.003  # m: the snowfall / rainfall conversion's flake
MAX_DIAMETER_MM = 20.0
LIDAR_RANGE = 120  # m
BINS_PER_METRE = 10
TAU_H = 1e-8  # s (10 ns, HDL-64E)
BETA_0 = 1e-6 / np.pi
FLAKE_REFLECTIVITY = 0.9
NOISE_FLOOR = 0.7
NUM_LASERS = 64
# Lasers whose intensity saturates at 230 instead of 255 (HDL-64E S3).
LOW_MAX_LASERS = (53, 55, 56, 58)
# HDL-64E S3 calibration (Velodyne's db.xml of 2017-11-02, as Robo3D ships it), per laser:
# focal distance (m) and focal slope of the intensity correction.
FOCAL_DISTANCE = np.array([
    8.0, 12.5, 24.0, 24.0, 18.0, 24.0, 13.0, 24.0, 23.5, 19.5, 6.5, 21.0, 24.0, 24.0, 14.0,
    24.0, 24.0, 24.0, 24.0, 24.0, 24.0, 24.0, 24.0, 24.0, 11.0, 21.0, 24.0, 24.0, 24.0, 24.0,
    24.0, 24.0, 12.0, 0.25, 12.0, 9.5, 10.0, 9.5, 9.0, 0.25, 0.25, 12.0, 0.25, 8.0, 9.5, 9.5,
    11.5, 0.25, 14.5, 11.5, 10.0, 14.5, 9.0, 12.5, 6.5, 12.0, 9.5, 0.25, 10.0, 0.25, 5.0, 0.25,
    10.0, 15.0,
])  # fmt: skip
FOCAL_SLOPE = np.array([
    0.94999999, 1.0, 0.69999999, 0.75, 0.5, 0.75, 2.0, 0.75, 0.40000001, 0.60000002, 1.2, 1.1,
    0.69999999, 0.85000002, 1.2, 0.75, 0.64999998, 0.80000001, 0.69999999, 0.75, 0.64999998,
    0.75, 0.69999999, 0.69999999, 1.35, 0.64999998, 1.2, 1.0, 0.60000002, 0.64999998,
    0.80000001, 0.75, 2.0, 0.94999999, 0.40000001, 1.45, 1.55, 1.5, 1.35, 1.0, 0.80000001,
    1.95, 1.05, 1.45, 1.5, 0.40000001, 2.0, 0.80000001, 0.5, 1.7, 1.5, 0.40000001, 0.40000001,
    1.7, 0.40000001, 1.65, 1.6, 0.60000002, 1.9, 0.55000001, 0.80000001, 0.44999999, 1.1,
    0.40000001,
])  # fmt: skip

_TWO_PI = 2 * np.pi
_PULSE = SPEED_OF_LIGHT * TAU_H  # m: the pulse's length
_M_EXT = int(np.ceil(LIDAR_RANGE * BINS_PER_METRE + _PULSE * BINS_PER_METRE))
# The range bins of the received power (the simulation's grid: rounded to 1 cm).
_BINS = np.round(np.linspace(0, LIDAR_RANGE + _PULSE, _M_EXT), 2)
_XI_SLOPE = 1 / (1.0 - 0.9)
# Flakes whose half-angle exceeds this are tested against every beam of their plane.
_WIDE = 1e-3
_BLOCK = 4096  # points per block of the received-power profiles


def occupancy(snowfall_rate: float, terminal_velocity: float) -> float:
    """Fraction of the air occupied by snow."""
    return (1.0 * snowfall_rate) / ((3.6 * 10**6) * (SNOW_DENSITY * terminal_velocity))


def rainfall_rate(snowfall_rate: float, terminal_velocity: float) -> float:
    """The equivalent rainfall rate (mm/h) of a snowfall rate (mm/h)."""
    base = snowfall_rate / (487 * SNOW_DENSITY * FLAKE_DIAMETER * terminal_velocity)
    return float(np.sqrt(base**3))


def gunn_marshall(rain_rate: float) -> float:
    """Rate (1/cm) of the exponential law of flake diameters (Gunn and Marshall, 1958)."""
    return 25.5 * rain_rate**-0.48


def sample_particles(rng, occupancy_ratio: float, rain_rate: float,
                     radius: float = SAMPLING_RADIUS) -> np.ndarray:  # fmt: skip
    """(M, 3) float64 x, y, disk radius (m) of one beam plane's flakes (module docstring).

    Dart throwing in batches: a batch's candidates are accepted in their order, each
    rejected if it covers the origin or overlaps an accepted flake (earlier batches or
    earlier in its batch), and the draw stops at the flake whose area reaches the target,
    as a one-by-one draw would."""
    mean_mm = 10.0 / gunn_marshall(rain_rate)
    target = occupancy_ratio * np.pi * radius**2
    # E[π r²] of a ball of diameter D cut at a uniform height: π E[D²] / 6, E[D²] = 2 mean².
    mean_area = np.pi * 2 * (mean_mm / 1000) ** 2 / 6
    out = np.zeros((0, 3))
    area = 0.0
    while area < target:
        n = int(1.2 * (target - area) / mean_area) + 64
        length = np.sqrt(rng.uniform(0, radius**2, n))
        angle = rng.uniform(0, 2, n) * np.pi
        diameter = rng.exponential(mean_mm, n)
        big = diameter > MAX_DIAMETER_MM
        while big.any():  # the law truncated at 20 mm
            diameter[big] = rng.exponential(mean_mm, int(big.sum()))
            big = diameter > MAX_DIAMETER_MM
        diameter = diameter / 1000
        height = rng.uniform(-diameter / 2, diameter / 2)
        r = np.sqrt((diameter / 2) ** 2 - height**2)
        x, y = length * np.cos(angle), length * np.sin(angle)
        ok = x**2 + y**2 > r**2
        cand = np.column_stack([x, y, r])
        every = np.concatenate([out, cand])
        i, j = _overlaps(every)
        if i.size:
            n_old = out.shape[0]
            # Sequential acceptance over the few conflicts, in draw order.
            alive = np.concatenate([np.ones(n_old, bool), ok])
            for k in np.argsort(j, kind="stable"):
                if alive[i[k]] and alive[j[k]]:
                    alive[j[k]] = False
            ok = alive[n_old:]
        cand = cand[ok]
        cum = area + np.cumsum(np.pi * cand[:, 2] ** 2)
        stop = int(np.searchsorted(cum, target, side="left"))
        cand = cand[: stop + 1]
        out = np.concatenate([out, cand])
        area = float(cum[min(stop, len(cum) - 1)]) if len(cum) else area
    return out


def _overlaps(disks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(i, j), i < j: the pairs of overlapping disks (x, y, radius) of (M, 3). Candidates:
    the disks whose x lies within the largest possible sum of radii after each one's
    (sparse flakes: a few each)."""
    n = disks.shape[0]
    reach = 2 * disks[:, 2].max(initial=0.0)
    order = np.argsort(disks[:, 0])
    xs = disks[order, 0]
    count = np.searchsorted(xs, xs + reach, "right") - np.arange(n) - 1
    first = np.repeat(np.arange(n), count)
    offset = np.arange(first.size) - np.repeat(np.cumsum(count) - count, count)
    a, b = order[first], order[first + 1 + offset]
    near = np.abs(disks[a, 1] - disks[b, 1]) <= reach
    a, b = a[near], b[near]
    d2 = (disks[a, 0] - disks[b, 0]) ** 2 + (disks[a, 1] - disks[b, 1]) ** 2
    hit = d2 <= (disks[a, 2] + disks[b, 2]) ** 2
    a, b = a[hit], b[hit]
    return np.minimum(a, b), np.maximum(a, b)


def kitti_channels(points: np.ndarray) -> np.ndarray:
    """(N,) int32 laser of each SemanticKITTI point as the simulation assigns it: its row
    in a 64-row projection of the field of view +3° to -25°, the elevation taken against
    the norm of (x, y, z, remission) (the file's four columns), at the file's float32."""
    fov_up, fov_down = 3.0 / 180.0 * np.pi, -25.0 / 180.0 * np.pi
    fov = abs(fov_down) + abs(fov_up)
    depth = np.linalg.norm(points[:, :4], 2, axis=1)
    pitch = np.arcsin(points[:, 2] / depth)
    row = (1.0 - (pitch + abs(fov_down)) / fov) * NUM_LASERS
    row = np.maximum(0, np.minimum(NUM_LASERS - 1, np.floor(row)))
    return row.astype(np.int32)


def _azimuth(x, y):
    a = np.arctan2(y, x)
    a[a < 0] = a[a < 0] + 2 * np.pi
    return a


def _beam_pairs(theta, dist, right, left, half, particles):
    """(point index, flake range, a1, a2) per (point, flake) pair: every flake nearer than
    the point whose disk enters the point's beam wedge [right, left] (rad, in [0, 2π)),
    with [a1, a2] the azimuths it occludes (its tangents, cut at the beam limits its disk
    crosses). Flakes are found by azimuth; the few wide ones (near the sensor) are tested
    against every beam."""
    px, py, pr = particles[:, 0], particles[:, 1], particles[:, 2]
    rho = np.sqrt(px * px + py * py)
    phi = _azimuth(px, py)
    spread = np.arcsin(np.minimum(pr / rho, 1.0))
    wide = np.flatnonzero(spread > _WIDE)
    narrow = np.flatnonzero(spread <= _WIDE)
    order = narrow[np.argsort(phi[narrow])]
    key = phi[order]
    # Unrolled over -2π, 0, +2π so one window per beam finds the flakes across 0.
    ext_key = np.concatenate([key - _TWO_PI, key, key + _TWO_PI])
    ext_idx = np.concatenate([order, order, order])
    window = half + _WIDE + 1e-9
    lo = np.searchsorted(ext_key, theta - window, "left")
    hi = np.searchsorted(ext_key, theta + window, "right")
    count = hi - lo
    pi = np.repeat(np.arange(theta.size), count)
    start = np.repeat(lo - np.concatenate([[0], np.cumsum(count)[:-1]]), count)
    pj = ext_idx[start + np.arange(pi.size)]
    if wide.size:
        pi = np.concatenate([pi, np.repeat(np.arange(theta.size), wide.size)])
        pj = np.concatenate([pj, np.tile(wide, theta.size)])
    near = rho[pj] < dist[pi]
    pi, pj = pi[near], pj[near]
    r_a, l_a, ph = right[pi], left[pi], phi[pj]
    wraps = r_a > l_a
    inside = ((r_a <= ph) & (ph <= l_a)) | (
        wraps & (((r_a - 2 * np.pi <= ph) & (ph <= l_a)) | ((r_a <= ph) & (ph <= l_a + 2 * np.pi)))
    )
    x, y, r = px[pj], py[pj], pr[pj]

    def crosses(alpha):
        # Distance from the flake's centre to the ray's line a x + y = 0, a = -tan(alpha),
        # and the ray (not its opposite) pointing to the flake's side.
        a = -np.tan(alpha)
        dist_line = np.abs(x * a + y) / np.sqrt(a**2 + 1)
        vertical = (alpha == np.pi / 2) | (alpha == 3 * np.pi / 2)
        dist_line = np.where(vertical, np.abs(x), dist_line)
        diff = alpha - ph
        ahead = (np.abs(diff) < np.pi / 2) | (np.abs(diff - 2 * np.pi) < np.pi / 2)
        ahead |= np.abs(diff + 2 * np.pi) < np.pi / 2
        return (dist_line < r) & ahead

    hit_r, hit_l = crosses(r_a), crosses(l_a)
    keep = inside | hit_r | hit_l
    pi, pj, hit_r, hit_l = pi[keep], pj[keep], hit_r[keep], hit_l[keep]
    t1 = phi[pj] - spread[pj]
    t1[t1 < 0] += _TWO_PI
    t2 = phi[pj] + spread[pj]
    t2[t2 >= _TWO_PI] -= _TWO_PI
    a1 = np.where(hit_r, right[pi], t1)
    a2 = np.where(hit_l, left[pi], t2)
    return pi, rho[pj], a1, a2


def _shares(right, left, a1, a2, div):
    """Occlusion shares of one group of beams with m flakes each, the flakes nearest first:
    (P, m) share of each flake (0 where it occludes nothing left), (P,) the unoccluded
    share; shares clipped to [0, 1] as the simulation does.

    The beam's span and the flakes' intervals cut it into elementary intervals; each goes
    to the nearest flake covering it, the unclaimed ones reach the point. A beam across
    azimuth 0 is unrolled below 0 (its right limit and the intervals that cross 0) as in
    the simulation."""
    wraps = right > left
    right = np.where(wraps, right - 2 * np.pi, right)
    a1 = np.where(wraps[:, None] & (a1 > a2), a1 - 2 * np.pi, a1)
    ends = np.sort(np.concatenate([right[:, None], a1, a2, left[:, None]], axis=1), axis=1)
    lo, hi = ends[:, :-1], ends[:, 1:]
    width = hi - lo
    cover = (a1[:, :, None] <= lo[:, None, :]) & (hi[:, None, :] <= a2[:, :, None])
    cover &= width[:, None, :] > 0
    first = np.argmax(cover, axis=1)
    claimed = cover.any(axis=1)
    m = a1.shape[1]
    owner = np.where(claimed, first, m)  # m = nobody
    onehot = owner[:, None, :] == np.arange(m + 1)[None, :, None]
    sums = (onehot * width[:, None, :]).sum(axis=2)
    keyed = (onehot & (width[:, None, :] > 0)).any(axis=2)[:, :m]
    share = np.clip(sums / np.radians(div), 0, 1)
    return share[:, :m], keyed, share[:, m]


def _xi(r):
    out = _XI_SLOPE * r + (0 - _XI_SLOPE * 0.9)
    out = np.where(r >= 1.0, 1, out)
    return np.where(r <= 0.9, 0, out)


def simulate(xyz, intensity, channel, ground, particles, beam_divergence=BEAM_DIVERGENCE_DEG,
             noise_floor=NOISE_FLOOR):  # fmt: skip
    """Snowfall on one scan (module docstring).

    xyz (N, 3) float64 (SemanticKITTI) or float32 (nuScenes), intensity (N,) 0-255,
    channel (N,) laser 0-63, ground (N,) bool (the points the noise level is estimated
    from), particles {laser: (M, 3) x, y, radius}. Returns (xyz (N, 3) float64, intensity
    (N,) float64, snow (N,) bool: moved to a flake, keep (N,) bool: above the noise level
    or snow)."""
    n = xyz.shape[0]
    dist_all = np.linalg.norm(xyz[:, :3], axis=1)
    out_xyz = xyz.astype(np.float64)
    out_i = np.asarray(intensity, np.float64).copy()
    snow = np.zeros(n, bool)
    # The range of each point as its beam's trace computes it (summed per coordinate).
    dist_beam = dist_all.copy()
    half = np.radians(beam_divergence / 2)
    if not isinstance(particles, dict):
        particles = dict(enumerate(particles))
    # Contributions to the received power: (point, range, share, is the point itself).
    parts_out = []
    for c in np.unique(channel):
        idx = np.flatnonzero(channel == c)
        flakes = particles.get(int(c))
        if flakes is None or len(flakes) == 0 or c >= NUM_LASERS:
            continue
        x, y, z = xyz[idx, 0], xyz[idx, 1], xyz[idx, 2]
        dist = np.sqrt(x * x + y * y + z * z)
        dist_beam[idx] = dist
        theta = _azimuth(x, y)
        right, left = theta - half, theta + half
        right[right < 0] += 2 * np.pi
        left[left < 0] += 2 * np.pi
        right[right > 2 * np.pi] -= 2 * np.pi
        left[left > 2 * np.pi] -= 2 * np.pi
        pairs = _beam_pairs(theta, dist, right, left, half, np.asarray(flakes, np.float64))
        parts_out += _contributions(idx, dist, right, left, *pairs, beam_divergence)
    if parts_out:
        point, r, share, target = (np.concatenate(v) for v in zip(*parts_out, strict=True))
        # Sum order of the profile: per point its flakes nearest first, then its target.
        order = np.lexsort((np.arange(point.size), target, point))
        point, r, share, target = point[order], r[order], share[order], target[order]
        _receive(point, r, share, target, xyz, dist_beam, channel, out_xyz, out_i, snow)
    keep = snow | (out_i > _noise_threshold(xyz, intensity, ground, dist_all, noise_floor))
    return out_xyz, out_i, snow, keep


def _contributions(idx, dist, right, left, pi, rho, a1, a2, div) -> list:
    """[(point, range, share, is the point itself)] of one laser's beams that meet a flake
    (a flake that occludes some share), from its (point, flake) pairs: per beam its
    flakes, nearest first, then the point with the share left to it. Beams are grouped by
    their number of flakes m, in blocks of at most ~4e5 elementary intervals."""
    if pi.size == 0:
        return []
    order = np.lexsort((rho, pi))
    pi, rho, a1, a2 = pi[order], rho[order], a1[order], a2[order]
    count = np.bincount(pi, minlength=idx.size)
    starts = np.cumsum(count) - count
    out = []
    for m in np.unique(count[count > 0]):
        beams = np.flatnonzero(count == m)
        step = max(1, 400000 // (m * (2 * m + 1)))
        for b in range(0, beams.size, step):
            p = beams[b : b + step]
            sel = starts[p][:, None] + np.arange(m)[None, :]
            share, keyed, free = _shares(right[p], left[p], a1[sel], a2[sel], div)
            snowy = keyed.any(axis=1)
            p, sel, share, keyed, free = (v[snowy] for v in (p, sel, share, keyed, free))
            rows, cols = np.nonzero(keyed)
            out.append((idx[p[rows]], rho[sel[rows, cols]], share[rows, cols],
                        np.zeros(rows.size, bool)))  # fmt: skip
            out.append((idx[p], dist[p].astype(np.float64), free, np.ones(p.size, bool)))
    return out


def _receive(point, r, share, target, xyz, dist_all, channel, out_xyz, out_i, snow):
    """The received-power profile of each snowy beam and its maximum (module docstring)."""
    work = xyz.dtype
    r_tgt = np.where(target, dist_all[point].astype(np.float64), r)
    # A target's range enters the bin bounds and r² at the array's precision.
    r_work = np.where(target, dist_all[point], r.astype(work)).astype(work)
    ten = np.asarray(BINS_PER_METRE, work)
    start = np.where(target, np.ceil(r_work * ten), np.ceil(r * BINS_PER_METRE)).astype(np.int64)
    end = np.where(target, np.floor((r_work + work.type(_PULSE)) * ten) + 1,
                   np.floor((r + _PULSE) * BINS_PER_METRE) + 1).astype(np.int64)  # fmt: skip
    r_sq = np.where(target, (r_work**2).astype(np.float64), r**2)
    xi = np.where(target, _xi(r_work).astype(np.float64), _xi(r))
    lasers = channel[point]
    max_int = np.where(np.isin(lasers, LOW_MAX_LASERS), 230, 255)
    ca_p0 = FLAKE_REFLECTIVITY * max_int / BETA_0
    amp = (ca_p0 * BETA_0 * share * xi) / r_sq
    uniq, row = np.unique(point, return_inverse=True)
    width = int(np.max(end - start, initial=0))
    for b in range(0, uniq.size, _BLOCK):
        sel = (row >= b) & (row < b + _BLOCK)
        k = start[sel][:, None] + np.arange(width)[None, :]
        valid = (k < end[sel][:, None]) & (k < _M_EXT)
        kk = np.where(valid, k, 0)
        phase = (np.pi * (_BINS[kk] - r_tgt[sel][:, None])) / _PULSE
        power = amp[sel][:, None] * np.sin(phase) ** 2
        flat = ((row[sel] - b)[:, None] * _M_EXT + kk)[valid]
        nb = min(_BLOCK, uniq.size - b)
        profile = np.bincount(flat, weights=power[valid], minlength=nb * _M_EXT).reshape(nb, _M_EXT)
        best = np.argmax(profile, axis=1)
        i_max = profile[np.arange(nb), best]
        pts = uniq[b : b + nb]
        d_max = (best / BINS_PER_METRE) - (_PULSE / 2)
        lasers = channel[pts]
        top = np.where(np.isin(lasers, LOW_MAX_LASERS), 230, 255)
        offset = (1 - FOCAL_DISTANCE[lasers] * 100 / 13100) ** 2
        i_max = i_max + top * FOCAL_SLOPE[lasers] * np.abs(offset - (1 - d_max / 120) ** 2)
        new_i = np.trunc(np.clip(i_max, 0, top))
        d_orig = dist_all[pts]
        moved = ~(np.abs(d_max - d_orig) < 2 * (1 / BINS_PER_METRE))
        scale = d_max / d_orig
        out_xyz[pts[moved]] = xyz[pts[moved]].astype(np.float64) * scale[moved][:, None]
        out_i[pts] = new_i
        snow[pts[moved]] = True


def _noise_threshold(xyz, intensity, ground, dist_all, noise_floor):
    """(N,) the noise level at each point's range: the wet-ground model's noise estimate on
    the ground points times cos(incidence), fitted by a quadratic in range; -inf (nothing
    lost) where the ground cannot be fitted (fewer than 3 points, intensities <= 5)."""
    g = xyz[ground]
    gi = np.asarray(intensity)[ground]
    if g.shape[0] < 3:
        return np.full(xyz.shape[0], -np.inf)
    norm = np.linalg.norm(g[:, :3], axis=1)
    # Incidence on a flat ground, at the precisions of the simulation's expression.
    up = np.matmul(g[:, :3], np.asarray([0, 0, 1]))
    angle = np.arccos(-np.divide(up, norm * np.float64(1.0)))
    cos = np.cos(angle)
    normalized = gi / cos
    if not np.isfinite(normalized).all() or np.abs(np.max(normalized)) <= 5:
        return np.full(xyz.shape[0], -np.inf)
    w, h = weather.linregress(norm, normalized)
    pw, ph = weather.noise_level_fit(norm, normalized, 5, (w, h))
    level = noise_floor * (pw * norm + ph)
    level = level * cos
    p = np.polyfit(norm, level, 2)
    return p[0] * dist_all**2 + p[1] * dist_all + p[2]
