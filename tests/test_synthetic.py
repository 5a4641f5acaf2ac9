"""Synthetic LiDAR scenes (rangeformer_jax.data.synthetic): sensor pattern, labels, files."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from rangeformer_jax.data import labels as L
from rangeformer_jax.data import synthetic as S
from rangeformer_jax.data.synthetic import raycast, road

N_SEQ_SCANS = 20
NAMES = L.SEMANTIC_KITTI.class_names


@pytest.fixture(scope="module")
def sequence():
    """The 20 scans of sequence 00, seed 0, as (points, raw semantic, instance, ring)."""
    return [S.generate_scan(S.scan_rng(0, "00", i), return_ring=True) for i in range(N_SEQ_SCANS)]


def _occupancy(points: np.ndarray, h: int = 64, w: int = 2048, fov_up=3.0, fov_down=-25.0):
    """Fraction of occupied pixels of a spherical range projection, computed independently."""
    d = np.linalg.norm(points[:, :3], axis=1)
    yaw = -np.arctan2(points[:, 1], points[:, 0])
    pitch = np.arcsin(points[:, 2] / d)
    fu, fd = np.radians(fov_up), np.radians(fov_down)
    u = np.clip(np.floor(0.5 * (yaw / np.pi + 1.0) * w), 0, w - 1).astype(np.int64)
    v = np.clip(np.floor((1.0 - (pitch + abs(fd)) / (fu - fd)) * h), 0, h - 1).astype(np.int64)
    occ = np.zeros((h, w), bool)
    occ[v, u] = True
    return occ.mean()


def test_point_count_rings_and_geometry(sequence):
    for pts, sem, inst, ring in sequence:
        assert pts.dtype == np.float32 and pts.shape[1] == 4
        assert sem.dtype == np.uint32 and inst.dtype == np.uint32
        assert len(pts) == len(sem) == len(inst) == len(ring)
        assert 100_000 <= len(pts) <= 130_000
        assert np.isfinite(pts).all()
        d = np.linalg.norm(pts[:, :3], axis=1)
        assert d.max() <= 80.0 and d.min() > 0.5
        assert pts[:, 3].min() >= 0.0 and pts[:, 3].max() <= 1.0
        # 64 distinct rings; every point of a ring has that beam's pitch (noise is radial).
        assert np.array_equal(np.unique(ring), np.arange(64))
        assert np.all(np.diff(ring.astype(int)) >= 0)  # ring-major order
        pitch = np.degrees(np.arcsin(pts[:, 2] / d))
        lo = np.full(64, np.inf)
        hi = np.full(64, -np.inf)
        np.minimum.at(lo, ring, pitch)
        np.maximum.at(hi, ring, pitch)
        assert (hi - lo).max() < 0.01
        mean = np.bincount(ring, pitch) / np.bincount(ring)
        assert np.all(np.diff(mean) < 0)  # beam 0 is the top one
        assert 1.8 < mean[0] < 2.2 and -25.0 < mean[-1] < -24.6
        # Upper block (+2 .. -8.33, 32 beams) is denser than the lower one (-8.83 .. -24.8).
        gaps = -np.diff(mean)
        assert np.allclose(gaps[:31].mean(), 10.33 / 31, atol=0.01)
        assert np.allclose(gaps[32:].mean(), 15.97 / 31, atol=0.01)


def test_ground_heights(sequence):
    for pts, sem, _, _ in sequence:
        z = pts[:, 2]
        road = (sem == L.KITTI_RAW["road"]) | (sem == L.KITTI_RAW["lane-marking"])
        assert np.abs(z[road] + 1.73).max() < 0.04
        # Sidewalk: on the kerb top (0.15 m up) or on the kerb face (many far-away hits).
        side = z[sem == L.KITTI_RAW["sidewalk"]]
        assert side.min() > -1.76 and side.max() < -1.55
        assert np.mean(np.abs(side + 1.58) < 0.03) > 0.5
        assert np.abs(z[sem == L.KITTI_RAW["parking"]] + 1.73).max() < 0.03
        # Nothing but terrain bumps lies below the road plane.
        assert z.min() > -1.73 - 0.15


def test_occupancy_like_a_real_scan(sequence):
    try:
        from rangeformer_jax.data.projection import rasterize
    except ImportError:  # pragma: no cover - projection is built in parallel
        rasterize = None
    occ = []
    for pts, *_ in sequence[:5]:
        o = _occupancy(pts)
        if rasterize is not None:
            assert rasterize(pts, 64, 2048).mask.mean() == pytest.approx(o)
        occ.append(o)
    assert 0.6 <= min(occ) and max(occ) <= 0.9


def test_all_19_classes_in_every_scan_and_over_the_sequence(sequence):
    seen = set()
    for _, sem, _, _ in sequence:
        train = L.remap(sem, L.SEMANTIC_KITTI, source="synthetic")
        counts = np.bincount(train, minlength=20)
        present = {NAMES[c] for c in np.nonzero(counts)[0] if c > 0}
        assert present == set(S.ALL_CLASSES), sorted(set(S.ALL_CLASSES) - present)
        assert counts[1:].min() >= S.HDL64.min_points
        seen |= present
    assert len(seen) == 19


def test_counts_only_mode_can_omit_rare_classes():
    # Without guarantees the rare classes come from sampled counts only.
    present = []
    for i in range(6):
        _, sem, _ = S.generate_scan(S.scan_rng(7, "00", i), require=())
        present.append(set(np.unique(L.remap(sem, L.SEMANTIC_KITTI)).tolist()))
    road = NAMES.index("road")
    assert all(road in p for p in present)
    assert any(len(p - {0}) < 19 for p in present)


def test_labels_and_instances(sequence):
    known = set(L.SEMANTIC_KITTI.learning_map)
    things = set(L.SEMANTIC_KITTI.thing_ids)
    for _, sem, inst, _ in sequence:
        assert set(np.unique(sem).tolist()) <= known
        train = L.remap(sem, L.SEMANTIC_KITTI)
        is_thing = np.isin(train, list(things))
        assert np.all(inst[~is_thing] == 0)
        assert np.all(inst[is_thing] > 0)
        # Each instance id has one semantic class; ids fit the label file's 16 bits.
        ids, first = np.unique(inst[is_thing], return_index=True)
        cls_of = dict(zip(ids.tolist(), sem[is_thing][first].tolist(), strict=True))
        assert np.all(sem[is_thing] == np.vectorize(cls_of.get)(inst[is_thing]))
        assert inst.max() < 2**16
        assert len(ids) >= 8  # at least one instance per thing class


def test_per_class_remission_separates_classes(sequence):
    pts = np.concatenate([s[0] for s in sequence[:3]])
    sem = np.concatenate([s[1] for s in sequence[:3]])
    mean = {
        c: pts[sem == L.KITTI_RAW[c], 3].mean() for c in ("road", "lane-marking", "traffic-sign")
    }
    assert mean["road"] < 0.25 and mean["lane-marking"] > 0.6 and mean["traffic-sign"] > 0.8


def test_determinism_and_independent_scans(tmp_path):
    a = S.write_dataset(tmp_path / "a", sequences=["00"], scans_per_sequence=2, seed=3)
    b = S.write_dataset(tmp_path / "b", sequences=["00"], scans_per_sequence=2, seed=3)
    c = S.write_dataset(tmp_path / "c", sequences=["00"], scans_per_sequence=2, seed=4)
    for i in range(2):
        for sub, ext in (("velodyne", "bin"), ("labels", "label")):
            rel = f"sequences/00/{sub}/{i:06d}.{ext}"
            assert (a / rel).read_bytes() == (b / rel).read_bytes()
            assert (a / rel).read_bytes() != (c / rel).read_bytes()
    # Scan 1 depends only on (seed, sequence, index), not on scan 0 having been made.
    pts, sem, inst = S.generate_scan(S.scan_rng(3, "00", 1))
    assert pts.tobytes() == (a / "sequences/00/velodyne/000001.bin").read_bytes()
    lab = np.fromfile(a / "sequences/00/labels/000001.label", np.uint32)
    assert np.array_equal(lab & 0xFFFF, sem) and np.array_equal(lab >> 16, inst)
    # Same int seed, same scan; a Generator is accepted too.
    p1, *_ = S.generate_scan(5)
    p2, *_ = S.generate_scan(np.random.default_rng(5))
    assert np.array_equal(p1, p2)


def test_layouts_vary_with_seed():
    headings, curved, crossings = set(), 0, 0
    for i in range(12):
        lay = road.sample_layout(S.scan_rng(0, "00", i))
        headings.add(round(lay.heading, 3))
        curved += lay.curvature != 0
        crossings += lay.cross_s is not None
    assert len(headings) == 12 and 0 < curved < 12 and 0 < crossings < 12


def test_every_mode_has_a_sensor_and_a_file_layout():
    assert set(S.SENSORS) == set(S.LAYOUTS) == set(S.MODES) == {"hdl64", "nuscenes"}
    assert S.SENSORS["hdl64"].num_beams == 64 and S.SENSORS["nuscenes"].num_beams == 32


@pytest.mark.parametrize("kind", ["box", "cyl", "ell"])
def test_ray_hits_lie_on_the_surface(kind):
    """Hit distances checked against the implicit surface and a march along each ray."""
    rng = np.random.default_rng(0)
    n = 4000
    az = rng.uniform(-0.5, 0.5, n)
    el = rng.uniform(-0.4, 0.2, n)
    dx, dy, dz = np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)
    c = np.array([8.0, 0.5, -0.8])
    yaw = 0.6
    if kind == "box":
        params = (tuple(c), (1.5, 0.8, 0.7), yaw)

        def inside(p):
            q = p - c
            cs, sn = np.cos(yaw), np.sin(yaw)
            lx, ly = cs * q[..., 0] + sn * q[..., 1], -sn * q[..., 0] + cs * q[..., 1]
            return np.maximum.reduce([np.abs(lx) / 1.5, np.abs(ly) / 0.8, np.abs(q[..., 2]) / 0.7])
    elif kind == "cyl":
        params = (c[0], c[1], -1.73, 0.3, 0.9)

        def inside(p):
            rr = np.hypot(p[..., 0] - c[0], p[..., 1] - c[1]) / 0.9
            zz = np.abs(p[..., 2] - (-1.73 + 0.3) / 2) / ((0.3 + 1.73) / 2)
            return np.maximum(rr, zz)
    else:
        radii = (2.0, 1.5, 1.0)
        params = (tuple(c), radii)

        def inside(p):
            return np.sqrt((((p - c) / radii) ** 2).sum(-1))

    t = raycast.HIT[kind](dx, dy, dz, params)
    d = np.stack([dx, dy, dz], -1)
    hit = np.isfinite(t)
    assert 0.05 < hit.mean() < 0.95
    # Hit points are on the surface (normalised implicit value 1).
    assert np.allclose(inside(d[hit] * t[hit, None]), 1.0, atol=1e-6)
    # Marching along the rays: no point before the hit (or anywhere, for misses) is inside.
    ts = np.linspace(0.05, 20.0, 800)
    f = inside(d[:, None, :] * ts[None, :, None])
    limit = np.where(hit, t, np.inf)[:, None]
    assert not np.any((f < 1.0 - 1e-6) & (ts[None, :] < limit - 1e-6))
    # And every hit ray does pass through the interior just behind the hit.
    assert np.all(inside(d[hit] * (t[hit, None] + 1e-3)) <= 1.0 + 1e-6)


def test_nuscenes_mode(tmp_path):
    pts, sem, inst, ring = S.generate_scan(
        S.scan_rng(0, "00", 0), mode="nuscenes", return_ring=True
    )
    assert pts.shape[1] == 5 and pts.dtype == np.float32
    assert 25_000 < len(pts) < 40_000 and len(sem) == len(pts) == len(inst)
    assert np.array_equal(pts[:, 4], ring) and np.array_equal(np.unique(ring), np.arange(32))
    assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 255 and pts[:, 3].max() > 100
    pitch = np.degrees(np.arcsin(pts[:, 2] / np.linalg.norm(pts[:, :3], axis=1)))
    assert pitch.max() < 10.8 and pitch.min() > -30.8
    # nuScenes numbers its rings from the bottom beam: each ring's elevation rises with it,
    # at the datasheet's 4/3 degree spacing.
    mean = np.bincount(ring, pitch) / np.bincount(ring)
    np.testing.assert_allclose(mean, np.linspace(-30.67, 10.67, 32), atol=0.1)
    road = sem == L.KITTI_RAW["road"]
    assert np.abs(pts[road, 2] + 1.84).max() < 0.06  # 6 sigma of the radial noise at -30 deg
    root = S.write_dataset(tmp_path, sequences=["00"], scans_per_sequence=1, mode="nuscenes")
    back = np.fromfile(root / "samples/LIDAR_TOP/syn_00_000000.pcd.bin", np.float32).reshape(-1, 5)
    assert np.array_equal(back, pts)


def test_cli_writes_readable_scans(tmp_path):
    out = tmp_path / "syn"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "rangeformer_jax.data.synthetic",
            "--out",
            str(out),
            "--sequences",
            "1",
            "--scans",
            "2",
            "--seed",
            "0",
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    assert "wrote 2 hdl64 scans" in res.stdout
    for i in range(2):
        raw = np.fromfile(out / f"sequences/00/velodyne/{i:06d}.bin", np.float32)
        assert raw.size % 4 == 0
        pts = raw.reshape(-1, 4)
        lab = np.fromfile(out / f"sequences/00/labels/{i:06d}.label", np.uint32)
        assert len(lab) == len(pts)
        ref_pts, ref_sem, ref_inst = S.generate_scan(S.scan_rng(0, "00", i))
        assert np.array_equal(pts, ref_pts)
        assert np.array_equal(lab & 0xFFFF, ref_sem) and np.array_equal(lab >> 16, ref_inst)
    assert sorted(p.name for p in (out / "sequences").iterdir()) == ["00"]


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="mode"):
        S.generate_scan(0, mode="hdl32")
    with pytest.raises(ValueError, match="require"):
        S.generate_scan(0, require=["cars"])
    with pytest.raises(TypeError, match="rng"):
        S.generate_scan("0")
    with pytest.raises(ValueError, match="scans_per_sequence"):
        S.write_dataset(tmp_path, sequences=["00", "01"], scans_per_sequence=[1])
    with pytest.raises(ValueError, match="scans_per_sequence"):
        S.write_dataset(tmp_path, sequences=["00"], scans_per_sequence=-1)
    with pytest.raises(ValueError, match="mode"):
        S.write_dataset(tmp_path, mode="kitti")
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "rangeformer_jax.data.synthetic",
            "--out",
            str(tmp_path),
            "--sequences",
            "0",
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode != 0 and "--sequences" in res.stderr
