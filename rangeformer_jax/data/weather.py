"""Physical models behind the weather corruptions (data/corruptions.py).

Fog: the soft-target (fog) response of a pulsed LiDAR, Hahner et al., "Fog Simulation on
Real LiDAR Point Clouds for 3D Object Detection in Adverse Weather", ICCV 2021, §3
(Eq. 2-9): a sin² pulse of half-power width tau_h, a receiver/transmitter overlap ξ(R)
rising linearly from 0 at R1 = 0.9 m to 1 at R2 = 1 m, and two-way attenuation e^{-2αR}.
Robo3D (Kong et al., ICCV 2023, §3.1) uses it with tau_h = 20 ns and
α ∈ {0, 0.005, 0.01, 0.02, 0.03, 0.06}, reading a table per α of (distance of the fog
response's maximum, its value divided by C_A P_0 β) for hard-target ranges 0-200 m in
0.1 m steps; `fog_table` computes that table.

Wet ground: the Fresnel power coefficients of an air/water/ground layer (Hahner et al.,
"LiDAR Snowfall Simulation for Robust 3D Object Detection", CVPR 2022, supplementary,
wet-ground model): refractive indices 1.0003 (air) and 1.33 (water), a ground of
reflectivity rho under the water film, multiple reflections summed as a geometric series.
"""

from __future__ import annotations

import functools

import numpy as np

SPEED_OF_LIGHT = 299792458.0  # m/s (scipy.constants.speed_of_light)

FOG_ALPHAS = (0.0, 0.005, 0.01, 0.02, 0.03, 0.06)
FOG_TAU_H = 2e-8  # s
FOG_GAMMA = 1e-6  # hard-target reflectivity of the simulation's parameter set
FOG_R1, FOG_R2 = 0.9, 1.0  # m: overlap ξ(R) rises from 0 to 1 between these ranges
FOG_TABLE_STEPS = 2000  # 0-200 m in 0.1 m steps (2001 entries)
FOG_R_MAX = 200.0
# The response is searched on this grid of ranges (the reference tables' grid).
_FOG_GRID = np.linspace(0.0, FOG_R_MAX, FOG_TABLE_STEPS)
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(48)


def _xi(r: np.ndarray) -> np.ndarray:
    return np.clip((r - FOG_R1) / (FOG_R2 - FOG_R1), 0.0, 1.0)


def _fog_response(ranges: np.ndarray, alpha: float, tau_h: float) -> np.ndarray:
    """∫ sin²(π (R - R') / (c tau_h)) ξ(R') / R'² e^{-2αR'} (2 / c) dR' over the pulse's
    extent R' ∈ [R - c tau_h, R], for each R of `ranges` (the fog response / C_A P_0 β).

    The integrand is smooth between the overlap's kinks (R1, R2), so each piece is
    integrated with Gauss-Legendre quadrature."""
    pulse = SPEED_OF_LIGHT * tau_h
    out = np.zeros(ranges.shape)
    for i, R in enumerate(ranges):
        lo, hi = max(R - pulse, FOG_R1), R
        if hi <= lo:
            continue
        cuts = [lo] + [b for b in (FOG_R2,) if lo < b < hi] + [hi]
        total = 0.0
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            r = 0.5 * (b - a) * _GAUSS_X + 0.5 * (a + b)
            f = np.sin(np.pi * (R - r) / pulse) ** 2 * _xi(r) / r**2 * np.exp(-2 * alpha * r)
            total += 0.5 * (b - a) * float(np.dot(_GAUSS_W, f))
        out[i] = total * 2.0 / SPEED_OF_LIGHT
    return out


@functools.lru_cache(maxsize=16)
def fog_table(alpha: float, tau_h: float = FOG_TAU_H) -> tuple[np.ndarray, np.ndarray]:
    """(distance (2001,), integral (2001,)) float64: for the hard-target range k / 10 m
    (k = 0..2000), the range of the fog response's maximum among the grid ranges up to
    it, and that maximum / (C_A P_0 β). Entries where no fog response exists are (0, 0).

    The response at R does not depend on the hard target's range once R is below it, so
    one response curve gives every entry (running arg-max over the grid)."""
    # Beyond a few pulse lengths past the peak the response only decays: evaluate the
    # curve where it can still hold the maximum and treat the rest as smaller.
    pulse = SPEED_OF_LIGHT * tau_h
    limit = FOG_R2 + pulse + 10.0 / max(alpha, 1e-3)
    n_eval = int(np.searchsorted(_FOG_GRID, min(limit, FOG_R_MAX), side="right"))
    response = np.zeros(_FOG_GRID.shape)
    response[:n_eval] = _fog_response(_FOG_GRID[:n_eval], alpha, tau_h)
    # Running first arg-max (np.argmax picks the first of equal values).
    best = np.zeros(response.shape, dtype=np.int64)
    for j in range(1, response.shape[0]):
        best[j] = j if response[j] > response[best[j - 1]] else best[j - 1]
    r0 = np.arange(FOG_TABLE_STEPS + 1) / 10.0
    count = np.searchsorted(_FOG_GRID, r0, side="right")  # grid ranges <= r0
    idx = best[np.maximum(count - 1, 0)]
    integral = response[idx]
    # Below this the response is quadrature noise at the overlap's edge (R just above R1),
    # not fog: it would turn zero-intensity returns into fog.
    integral = np.where(integral > 1e-9 * integral.max(initial=0.0), integral, 0.0)
    distance = np.where(integral > 0, _FOG_GRID[idx], 0.0)
    return distance, integral


def fresnel_power(angle: np.ndarray, n1: float, n2: float):
    """Power reflection / transmission coefficients (rs, ts, rp, tp) and the refracted
    angle for light from a medium of index n1 into n2 at incidence `angle` (rad)."""
    aout = np.arcsin(np.clip(np.sin(angle) * n1 / n2, -1, 1))
    ci, co = np.cos(angle), np.cos(aout)
    power_fraction = ci * n1 / n2 / co
    rs = (n1 * ci - n2 * co) / (n1 * ci + n2 * co)
    ts = 2 * n1 * ci / (n1 * ci + n2 * co)
    rp = (n2 * ci - n1 * co) / (n2 * ci + n1 * co)
    tp = 2 * n1 * ci / (n2 * ci + n1 * co)
    return rs**2, ts**2 / power_fraction, rp**2, tp**2 / power_fraction, aout


def wet_ground_transmittance(angle: np.ndarray, rho: np.ndarray, n_air=1.0003, n_water=1.33):
    """(ts, tp): power returned through a water film over a ground of reflectivity rho, s and
    p polarisation: air->water transmission, ground reflection, water->air transmission,
    with the film's internal reflections summed (1 / (1 - rho r))."""
    _, tas, _, tap, aout = fresnel_power(angle, n_air, n_water)
    rws, tws, rwp, twp, _ = fresnel_power(aout, n_water, n_air)
    ts = tas * rho * tws / (1 - rho * rws)
    tp = tap * rho * twp / (1 - rho * rwp)
    return ts, tp


def linregress(x, y) -> tuple[float, float]:
    """(slope, intercept) of the least-squares line (scipy.stats.linregress)."""
    from scipy.stats import linregress as _linregress

    fit = _linregress(x, y)
    return fit[0], fit[1]


def noise_level_fit(distance, normalized, low: float, fallback) -> tuple[float, float]:
    """(slope, intercept) over range of the sensor's noise level, estimated from ground
    returns (Hahner et al. 2022, wet-ground model): per 1.2 m range bin of 10-70 m, the
    lowest occupied intensity bin of 2555 between `low` and the largest normalized
    intensity, fitted linearly where above 5; `fallback` with 3 or fewer such bins."""
    hist, xedges, yedges = np.histogram2d(
        distance, normalized, bins=(50, 2555), range=((10, 70), (low, np.abs(np.max(normalized))))
    )
    hist[hist == 0] = len(distance)
    # One of the two emptiest-after-filling (lowest-count) intensity bins of each range
    # bin, as the model picks it.
    lowest = np.argpartition(hist, 2, axis=1)[:, 0]
    min_vals = yedges[lowest]
    rows = np.where(min_vals > 5)
    min_vals = min_vals[rows]
    centres = (xedges[rows[0]] + xedges[rows[0] + 1]) / 2
    return linregress(centres, min_vals) if len(min_vals) > 3 else fallback
