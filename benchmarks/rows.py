"""Rows by ring against rows by elevation on nuScenes scans: counts, no timings.

    python benchmarks/rows.py [--scans 8] [--widths 1920,480]

nuScenes files carry each point's ring (beam) index; `data.rows` places an image row by
it ("ring": ring r in row H-1-r) or by the point's elevation (Eq. 1). At 32 x W (the
nuScenes config's 32x1920, and 32x480, where a ring's 1084 azimuth steps share columns
and the post-processing has work to do), for three projections (rows by ring; by
elevation in the config's field of view, +10 to -30 degrees; by elevation in the HDL-32E
preset's, +10.67 to -30.67):

(a) on the real nuScenes scan (`$RANGEFORMER_SHARED_DATA/nuscenes`) and on `--scans`
synthetic nuScenes-mode scans (HDL-32E, data/synthetic): the points clamped into the edge
rows (outside the field of view; none by ring), the points that keep their own pixel
(its closest point, not overwritten by a closer one; all points, and those beyond 1 m:
23% of the real scan lies within 1 m of the sensor, returns that pile up either way), and
the occupancy (pixels holding a point);
(b) on the synthetic scans, which have labels: the model-free post-processing table of
benchmarks/postprocess.py (an oracle returning the rasterized ground truth, point mIoU of
the classes present) under each projection.

The synthetic sensor's beams are exactly on their rings' elevations and it simulates no
returns from the vehicle itself; the real scan has both (its beams reach -57 degrees near
the vehicle), which is where the projections differ most.

The nuScenes default (`datasets.get("nuscenes").rows`) is checked against them: the
target line says whether the numbers support it.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/rows.py`
    import common

from benchmarks import postprocess as oracle
from rangeformer_jax.data import datasets, sensors, synthetic
from rangeformer_jax.data import labels as L
from rangeformer_jax.data import nuscenes as nu
from rangeformer_jax.data import projection as P

HEIGHT = 32
# name -> (field of view, rows by ring)
PROJECTIONS = {
    "ring": (P.NUSCENES_FOV, True),
    "elevation +10/-30 (config)": (P.NUSCENES_FOV, False),
    "elevation hdl32e preset": (
        (sensors.get("hdl32e").fov_up, sensors.get("hdl32e").fov_down),
        False,
    ),
}

COLUMNS = {"kept": "keep their pixel", "kept_far": "beyond 1 m", "occupancy": "occupancy"}


def counts(scans, width: int, fov, by_ring: bool) -> dict:
    """Totals over scans [(points, ring, ...)]: clamped, kept (own pixel), kept beyond 1 m,
    occupancy."""
    n = clamped = kept = far = kept_far = occupied = pixels = 0
    for pts, ring, *_ in scans:
        ring = ring if by_ring else None
        fit = P.sensor_fit(pts, *fov, P.NUSCENES_MEAN, P.NUSCENES_STD, ring=ring)
        proj = P.rasterize(pts, HEIGHT, width, *fov, ring=ring)
        beyond = np.linalg.norm(pts[:, :3], axis=1) > 1.0
        win = proj.is_winner
        n += len(pts)
        clamped += fit["clamped"]
        kept += int(win.sum())
        far += int(beyond.sum())
        kept_far += int(win[beyond].sum())
        occupied += int(proj.mask.sum())
        pixels += proj.mask.size
    return {
        "clamped": clamped / n,
        "kept": kept / n,
        "kept_far": kept_far / far,
        "occupancy": occupied / pixels,
    }


def count_table(scans, width: int) -> tuple[str, dict]:
    rows = {name: counts(scans, width, fov, ring) for name, (fov, ring) in PROJECTIONS.items()}
    lines = [
        f"| rows at {HEIGHT}x{width} | clamped | keep their pixel | beyond 1 m | occupancy |",
        "|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {100 * r['clamped']:.2f}% | {100 * r['kept']:.2f}% | "
            f"{100 * r['kept_far']:.2f}% | {100 * r['occupancy']:.2f}% |"
        )
    return "\n".join(lines), rows


def miou_table(scans, width: int) -> tuple[str, dict]:
    rings = [ring for _, ring, _ in scans]
    labelled = [(pts, gt) for pts, _, gt in scans]
    out = {
        (name, m): oracle.oracle_miou(labelled, width, m, HEIGHT, fov, rings if ring else None)
        for name, (fov, ring) in PROJECTIONS.items()
        for m in oracle.METHODS
    }
    names = list(PROJECTIONS)
    lines = [
        f"| post-processing (oracle), {HEIGHT}x{width} | " + " | ".join(names) + " |",
        "|---" * (len(names) + 1) + "|",
    ]
    for m in oracle.METHODS:
        lines.append(f"| {m} | " + " | ".join(f"{out[n, m]:.2f}" for n in names) + " |")
    return "\n".join(lines), out


def real_scan():
    folder = common.shared_data_root() / "nuscenes"
    files = sorted((folder / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))
    if not files:
        sys.exit(f"no nuScenes scan under {folder}")
    raw = nu.read_scan(files[0])
    points = raw[:, :4].copy()
    points[:, 3] /= 255.0
    return files[0], [(points, raw[:, 4].astype(np.int32))]


def synthetic_scans(num: int):
    """nuScenes-mode scans of sequence 00, seed 0: (points (N,4), ring, train labels)."""
    out = []
    for i in range(num):
        pts, sem, _, ring = synthetic.generate_scan(
            synthetic.scan_rng(0, "00", i), mode="nuscenes", return_ring=True
        )
        points = pts[:, :4].copy()
        points[:, 3] /= 255.0
        out.append((points, ring.astype(np.int32), L.remap(sem, L.SEMANTIC_KITTI)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scans", type=int, default=8, help="synthetic nuScenes-mode scans")
    ap.add_argument("--widths", default="1920,480", help="image widths (nuScenes: 1920)")
    args = ap.parse_args()
    widths = [int(w) for w in args.widths.split(",")]
    path, real = real_scan()
    syn = synthetic_scans(args.scans)
    print(f"(a) the real nuScenes scan ({path.name}, {len(real[0][0])} points)")
    r_real, r_syn, miou = {}, {}, {}
    for w in widths:
        text, r_real[w] = count_table(real, w)
        print("\n" + text)
    print(f"\n    {args.scans} synthetic nuScenes-mode scans (HDL-32E, seed 0, "
          f"{sum(len(s[0]) for s in syn)} points)")  # fmt: skip
    for w in widths:
        text, r_syn[w] = count_table(syn, w)
        print("\n" + text)
    print("\n(b) the synthetic scans' labels (SemanticKITTI classes), point mIoU %")
    for w in widths:
        text, miou[w] = miou_table(syn, w)
        print("\n" + text)

    decide(widths, r_real, r_syn, miou)


def decide(widths, r_real, r_syn, miou) -> None:
    """The choice at the nuScenes config's width (the first): rows by ring when they clamp
    none of the real scan's points and keep at least as many points in their own pixel,
    with at least the occupancy, as either elevation projection on the real and the
    synthetic scans, and the oracle mIoU stays within 0.05 of elevation's or above.
    Where rows by ring are behind, at any width or on any column, is listed."""
    w0 = widths[0]
    elev = [n for n in PROJECTIONS if n != "ring"]
    ring_best = r_real[w0]["ring"]["clamped"] == 0 and all(
        r[w0]["ring"][k] >= r[w0][e][k] for r in (r_real, r_syn) for e in elev
        for k in ("kept", "occupancy")
    )  # fmt: skip
    miou_ok = all(
        miou[w0]["ring", m] >= miou[w0][e, m] - 0.05 for e in elev for m in oracle.METHODS
    )
    behind = [
        f"{what} 32x{w}, {COLUMNS[k]}: {100 * r[w]['ring'][k]:.2f}% against "
        f"{100 * r[w][e][k]:.2f}% ({e})"
        for what, r in (("real", r_real), ("synthetic", r_syn)) for w in widths for e in elev
        for k in COLUMNS if r[w]["ring"][k] < r[w][e][k]
    ] + [
        f"oracle 32x{w}, {m}: {miou[w]['ring', m]:.2f} against {miou[w][e, m]:.2f} ({e})"
        for w in widths for e in elev for m in oracle.METHODS
        if miou[w]["ring", m] < miou[w][e, m] - 0.05
    ]  # fmt: skip
    default = datasets.get("nuscenes").rows
    favoured = "ring" if ring_best and miou_ok else "elevation"
    print(
        f"\nAt 32x{w0}, rows by ring clamp none of the real scan's points and keep at least "
        "as many points in their own pixel, with at least the occupancy, as either elevation "
        f"projection on the real and the synthetic scans: {'yes' if ring_best else 'no'}; "
        f"oracle mIoU by ring at most 0.05 below elevation's: {'yes' if miou_ok else 'no'}."
    )
    print("Where rows by ring are behind: " + ("; ".join(behind) or "nowhere"))
    print(
        f"target: the nuScenes default (registry: data.rows={default!r}) is the projection "
        f"these numbers favour ({favoured!r}): {common.verdict(default == favoured)}"
    )


if __name__ == "__main__":
    main()
