"""Rasterization (paper §3.1, Eq. 1), STR views (§3.3) and RangePost splits (§3.2) on real
and random scans, and pixel-exact parity with RangeNet++'s `LaserScan`."""

import importlib.util
import pathlib
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from rangeformer_jax.data import projection as P
from rangeformer_jax.data import semantic_kitti as sk

# RangeNet++'s projection (lidar-bonnetal, MIT, unmodified), next to the shared data.
LASERSCAN = (
    pathlib.Path(__file__).resolve().parents[1].parent
    / "shared" / "reference" / "peers" / "lidar_bonnetal" / "laserscan.py"
)  # fmt: skip


def _load_laserscan():
    """A fresh instance of the reference `laserscan` module, loaded from its file."""
    if not LASERSCAN.exists():
        pytest.skip(f"RangeNet++ reference laserscan.py not found at {LASERSCAN}")
    spec = importlib.util.spec_from_file_location("rangenet_laserscan", LASERSCAN)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def laserscan():
    """The reference `laserscan` module, as is (skip when absent)."""
    return _load_laserscan()


def brute_force_closest(points, height, width, fov_up=3.0, fov_down=-25.0):
    """Independent reference: per-pixel minimum depth by a Python dict, then the lowest index
    among the points at that depth (float64 geometry, float32 depth as the code stores it)."""
    v, u, depth, valid = P.spherical_coords(points, height, width, fov_up, fov_down)
    best = {}
    for i in np.flatnonzero(valid):
        key = (v[i], u[i])
        if key not in best or depth[i] < depth[best[key]]:
            best[key] = i
    out = np.full((height, width), -1, np.int32)
    for (vv, uu), i in best.items():
        out[vv, uu] = i
    return out


def reference_coords(points, height, width, fov_up, fov_down):
    """Eq. 1 in float64 with floor, for comparison with the float32 code."""
    p = points.astype(np.float64)
    d = np.linalg.norm(p[:, :3], axis=1)
    yaw = -np.arctan2(p[:, 1], p[:, 0])
    pitch = np.arcsin(p[:, 2] / d)
    fd, fov = abs(np.radians(fov_down)), abs(np.radians(fov_up)) + abs(np.radians(fov_down))
    u = np.clip(np.floor(0.5 * (yaw / np.pi + 1) * width), 0, width - 1)
    v = np.clip(np.floor((1 - (pitch + fd) / fov) * height), 0, height - 1)
    return v.astype(int), u.astype(int)


@pytest.mark.parametrize("width", [512, 2048])
def test_real_scan_closest_wins_and_invariants(kitti_scans, width):
    points, labels, _ = kitti_scans[0]
    proj = P.rasterize(points, 64, width, labels=labels)
    v, u = reference_coords(points, 64, width, 3.0, -25.0)
    # float32 vs float64 can differ only on exact pixel borders
    assert (proj.v == v).mean() > 0.9999 and (proj.u == u).mean() > 0.9999
    # closest wins: winner's depth is the minimum depth of all points in that pixel
    depth = np.linalg.norm(points[:, :3], axis=1).astype(np.float32)
    pix = proj.v.astype(np.int64) * width + proj.u
    min_depth = np.full(64 * width, np.inf, np.float32)
    np.minimum.at(min_depth, pix, depth)
    occ = proj.mask.reshape(-1)
    np.testing.assert_array_equal(depth[proj.proj_idx.reshape(-1)[occ]], min_depth[occ])
    assert (np.isinf(min_depth) == ~occ).all()
    # every occupied pixel's point maps to that pixel
    vv, uu = np.nonzero(proj.mask)
    idx = proj.proj_idx[vv, uu]
    np.testing.assert_array_equal(proj.v[idx], vv)
    np.testing.assert_array_equal(proj.u[idx], uu)
    # channels and labels come from the winning point; empty pixels are zero everywhere
    np.testing.assert_allclose(proj.image[vv, uu, :3], points[idx, :3])
    np.testing.assert_allclose(proj.image[vv, uu, 4], points[idx, 3])
    np.testing.assert_allclose(proj.image[vv, uu, 3], depth[idx], rtol=1e-6)
    np.testing.assert_array_equal(proj.label[vv, uu], labels[idx])
    assert (proj.image[~proj.mask] == 0).all() and (proj.label[~proj.mask] == 0).all()
    np.testing.assert_array_equal(proj.image[..., 5], proj.mask.astype(np.float32))
    assert 0.7 < proj.mask.mean() < 0.85  # real 64x2048 occupancy ~76%, 64x512 ~80%
    assert proj.num_dropped == 0


def test_closest_wins_matches_brute_force_on_a_real_subset(kitti_scans):
    points = kitti_scans[1][0][::40]  # ~3k points, small enough for the Python reference
    proj = P.rasterize(points, 64, 256)
    np.testing.assert_array_equal(proj.proj_idx, brute_force_closest(points, 64, 256))


def test_point_zero_can_win():
    pts = np.array([[5.0, 0.0, 0.0, 0.5], [10.0, 0.0, 0.0, 0.1]], np.float32)
    proj = P.rasterize(pts, 16, 64)
    assert proj.proj_idx[proj.v[0], proj.u[0]] == 0
    assert proj.mask.sum() == 1 and proj.is_winner.tolist() == [True, False]


def test_ties_go_to_lowest_index():
    pts = np.array([[7.0, 0.0, 0.0, 0.1], [7.0, 0.0, 0.0, 0.9], [7.0, 0.0, 0.0, 0.5]], np.float32)
    proj = P.rasterize(pts[[2, 1, 0]], 16, 64)
    assert proj.proj_idx.max() == 0


def _assert_matches_laserscan(scan, proj):
    """Every LaserScan output equals the corresponding field of our projection, exactly,
    except where two points of one pixel have the same depth: LaserScan orders them with
    numpy's unstable argsort, whose order of equal keys differs between CPUs (its SIMD
    sorts), while ours gives the pixel to the lower index."""
    mask = proj.mask
    np.testing.assert_array_equal(proj.u, scan.proj_x)
    np.testing.assert_array_equal(proj.v, scan.proj_y)
    ties = proj.proj_idx != scan.proj_idx
    assert ties.sum() <= 2, ties.sum()
    a, b = proj.proj_idx[ties], scan.proj_idx[ties]
    np.testing.assert_array_equal(scan.unproj_range[a], scan.unproj_range[b])
    assert np.all(a < b)
    keep = ~ties
    # LaserScan fills empty pixels with -1 where our image holds 0.
    same = lambda ours, theirs: np.testing.assert_array_equal(ours[keep], theirs[keep])
    same(np.where(mask, proj.image[..., 3], -1), scan.proj_range)
    same(np.where(mask[..., None], proj.image[..., :3], -1), scan.proj_xyz)
    same(np.where(mask, proj.image[..., 4], -1), scan.proj_remission)
    # LaserScan's mask is `proj_idx > 0`: it misses the pixel that point 0 wins.
    same(mask & (proj.proj_idx != 0), scan.proj_mask.astype(bool))


@pytest.mark.parametrize("width", [512, 1024, 2048])
@pytest.mark.parametrize("frame", [0, 1, 2])
def test_real_scans_match_rangenet_laserscan(kitti_root, laserscan, frame, width):
    path = kitti_root / "sequences" / "00" / "velodyne" / f"{frame:06d}.bin"
    scan = laserscan.LaserScan(project=True, H=64, W=width, fov_up=3.0, fov_down=-25.0)
    scan.open_scan(str(path))
    points = sk.read_scan(path)
    proj = P.rasterize(points, 64, width, *P.KITTI_FOV)
    _assert_matches_laserscan(scan, proj)
    depth = P.spherical_coords(points, 64, width, *P.KITTI_FOV)[2]
    np.testing.assert_array_equal(depth, scan.unproj_range)
    # The STR views are column blocks of the same full-width rasterization.
    views, _ = P.rasterize_views(points, 64, width, 4, *P.KITTI_FOV)
    np.testing.assert_array_equal(
        np.concatenate([v.proj_idx for v in views], axis=1), proj.proj_idx
    )


def test_ties_match_laserscan_with_a_stable_sort():
    """Equal depths in one pixel: LaserScan's last write is the first of the tied points in
    its argsort. With a stable argsort that is the lowest index, which is our rule (its
    default quicksort leaves the order of ties unspecified)."""
    module = _load_laserscan()
    stable_np = types.SimpleNamespace(**vars(np))
    stable_np.argsort = lambda a: np.argsort(a, kind="stable")
    module.np = stable_np  # the module's functions look `np` up in its namespace
    rng = np.random.default_rng(0)
    base = rng.normal(0, 5, (200, 4)).astype(np.float32)
    points = base[rng.integers(0, 200, 3000)]  # every point repeated ~15 times
    points[:, 3] = rng.random(3000)  # tied points differ in remission
    scan = module.LaserScan(project=True, H=16, W=64)
    scan.set_points(points[:, :3], points[:, 3])
    proj = P.rasterize(points, 16, 64)
    _assert_matches_laserscan(scan, proj)


def test_points_read_back_their_winners_values(kitti_scans):
    points, labels, _ = kitti_scans[2]
    proj = P.rasterize(points, 64, 2048, labels=labels)
    win = proj.is_winner
    back = proj.label[proj.v, proj.u]  # every point is placed: v, u >= 0
    np.testing.assert_array_equal(back[win], labels[win])
    # occluded points read their pixel's winner; xyz and depth of a winner are its own
    img_back = proj.image[proj.v, proj.u]
    np.testing.assert_allclose(
        img_back[win, :4],
        np.c_[points[win, :3], np.linalg.norm(points[win, :3], axis=1)],
        rtol=1e-6,
    )
    assert (img_back[:, 5] == 1).all()


def test_non_finite_and_origin_points_are_dropped_and_counted():
    pts = np.array(
        [
            [1.0, 2.0, 0.0, 0.3],
            [np.nan, 1, 1, 0.1],
            [np.inf, 0, 0, 0.1],
            [0, 0, 0, 0.2],
            [3e38, 3e38, 0, 0.1],
            [2.0, 1.0, -0.5, np.nan],
            [4.0, -1.0, 0.1, 0.7],
        ],
        np.float32,
    )
    proj = P.rasterize(pts, 16, 64, labels=np.arange(7))
    assert proj.num_dropped == 5
    assert np.isfinite(proj.image).all()
    assert proj.in_view.tolist() == [True, False, False, False, False, False, True]
    assert proj.mask.sum() == 2
    assert proj.v.tolist()[1:6] == [-1] * 5 and proj.u.tolist()[1:6] == [-1] * 5


def test_bad_shapes_raise_clear_errors():
    with pytest.raises(ValueError, match="shape"):
        P.rasterize(np.zeros((10, 3), np.float32), 16, 64)
    with pytest.raises(ValueError, match="labels"):
        P.rasterize(np.ones((10, 4), np.float32), 16, 64, labels=np.zeros(9))
    with pytest.raises(ValueError, match="divisible"):
        P.rasterize_views(np.ones((10, 4), np.float32), 16, 64, num_views=5)


@pytest.mark.parametrize("num_views", [2, 5])
def test_str_views_partition_and_keep_resolution(kitti_scans, num_views):
    points, labels, _ = kitti_scans[0]
    width = 1920
    views, view_id = P.rasterize_views(points, 64, width, num_views, labels=labels)
    full = P.rasterize(points, 64, width, labels=labels)
    assert len(views) == num_views
    counts = np.zeros(len(points), int)
    for z, proj in enumerate(views):
        assert proj.image.shape == (64, width // num_views, 6)
        counts += proj.in_view
        assert (view_id[proj.in_view] == z).all()
        # same angular resolution: view z is exactly columns [z W/Z, (z+1) W/Z) of the full image
        cols = slice(z * width // num_views, (z + 1) * width // num_views)
        np.testing.assert_array_equal(proj.proj_idx, full.proj_idx[:, cols])
        np.testing.assert_array_equal(proj.image, full.image[:, cols])
        np.testing.assert_array_equal(proj.label, full.label[:, cols])
    assert (counts == 1).all()  # every point in exactly one view


def test_subcloud_split_partitions_indices():
    for n, k in [(10, 3), (124668, 3), (5, 7), (1, 1)]:
        parts = P.subcloud_indices(n, k)
        allidx = np.concatenate(parts)
        assert sorted(allidx.tolist()) == list(range(n))
        assert all(np.all(np.diff(p) == k) for p in parts if len(p) > 1)


def test_normalize_keeps_empty_pixels_zero(kitti_scans):
    from rangeformer_jax.data import pipeline as PL

    proj = P.rasterize(kitti_scans[0][0], 64, 512)
    norm = PL.normalize(proj.image, P.KITTI_MEAN, P.KITTI_STD)
    img, mask = proj.image.astype(np.float64), proj.mask
    want = np.zeros_like(img)
    want[mask, :5] = (img[mask, :5] - P.KITTI_MEAN) / P.KITTI_STD
    want[mask, 5] = 1.0
    assert norm.dtype == np.float32
    np.testing.assert_allclose(norm, want, rtol=1e-5, atol=1e-5)
    assert (norm[~mask] == 0).all()


coords = st.one_of(
    st.floats(-100, 100, width=32),
    st.just(0.0),
    st.just(np.nan),
    st.just(np.inf),
    st.just(-np.inf),
    st.floats(width=32, allow_nan=False, allow_infinity=False),
)


@settings(max_examples=60, deadline=None)
@given(
    pts=hnp.arrays(
        np.float32,
        hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=60).map(lambda s: (s[0], 4)),
        elements=coords,
    ),
    dup=st.integers(0, 5),
    width=st.sampled_from([8, 64]),
)
def test_rasterize_properties(pts, dup, width):
    if dup:
        pts = np.concatenate([pts, np.repeat(pts[:1], dup, axis=0)])
    labels = np.arange(len(pts))
    proj = P.rasterize(pts, 8, width, fov_up=10.0, fov_down=-30.0, labels=labels)
    assert np.isfinite(proj.image).all()
    assert proj.num_dropped + proj.in_view.sum() == len(pts)
    # occupied pixels hold points that map there, and a point's pixel is occupied
    vv, uu = np.nonzero(proj.mask)
    idx = proj.proj_idx[vv, uu]
    assert (proj.v[idx] == vv).all() and (proj.u[idx] == uu).all()
    assert proj.mask[proj.v[proj.in_view], proj.u[proj.in_view]].all()
    assert (proj.image[~proj.mask] == 0).all()
    np.testing.assert_array_equal(proj.label[proj.mask], idx)
    # the winner is the closest point of its pixel, by the float32 range LaserScan computes
    # (x^2 + y^2) + z^2: against a float64 norm, coordinates near 1e-23 (squares below
    # float32's subnormals) would compare rounding, not order
    depth = proj.image[..., 3]
    x, y, z = pts[:, :3].T
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        r32 = np.sqrt(x * x + y * y + z * z)
    for i in np.flatnonzero(proj.in_view):
        assert depth[proj.v[i], proj.u[i]] <= r32[i]


# ----------------------------------------------------------------------------- rows by ring


def _nuscenes_points_and_ring(path):
    from rangeformer_jax.data import nuscenes as nu

    raw = nu.read_scan(path)
    points = raw[:, :4].copy()
    points[:, 3] /= 255.0
    return points, raw[:, 4].astype(np.int32)


def test_nuscenes_ring_zero_is_the_bottom_beam(nuscenes_scan_path):
    """Which end ring 0 is, from the data: each ring's median elevation (points beyond
    3 m, away from the vehicle) rises with its index, 4/3 degrees a ring."""
    points, ring = _nuscenes_points_and_ring(nuscenes_scan_path)
    d = np.linalg.norm(points[:, :3].astype(np.float64), axis=1)
    elev = np.degrees(np.arcsin(points[:, 2] / np.maximum(d, 1e-9)))
    far = d > 3.0
    med = np.array([np.median(elev[far & (ring == k)]) for k in range(32)])
    assert np.all(np.diff(med) > 1.0) and -31 < med[0] < -30 and 10 < med[31] < 11


def test_nuscenes_rows_by_ring_clamp_none_of_the_shared_scan(nuscenes_scan_path):
    """With the nuScenes config's field of view (+10 to -30 degrees), rows by elevation
    clamp 8.2% of the shared scan's points into the edge rows; rows by ring clamp none:
    every point lands in its beam's row (ring r in row 31 - r), in Eq. 1's column."""
    points, ring = _nuscenes_points_and_ring(nuscenes_scan_path)
    mean, std = P.NUSCENES_MEAN, P.NUSCENES_STD
    by_elev = P.sensor_fit(points, *P.NUSCENES_FOV, mean, std)
    elev = np.degrees(np.arcsin(points[:, 2] / np.linalg.norm(points[:, :3], axis=1)))
    outside = int(((elev > 10.0) | (elev < -30.0)).sum())  # an independent count
    assert by_elev["clamped"] == outside == 2851 and by_elev["rows"] == "elevation"
    by_ring = P.sensor_fit(points, *P.NUSCENES_FOV, mean, std, ring=ring)
    assert by_ring["clamped"] == 0 and by_ring["outside_fraction"] == 0.0
    assert by_ring["rows"] == "ring" and P.fit_problems(by_ring, *P.NUSCENES_FOV) == []

    proj = P.rasterize(points, 32, 1920, *P.NUSCENES_FOV, labels=ring, ring=ring)
    elev_proj = P.rasterize(points, 32, 1920, *P.NUSCENES_FOV)
    assert proj.num_dropped == 0
    np.testing.assert_array_equal(proj.v, 31 - ring)
    np.testing.assert_array_equal(proj.u, elev_proj.u)
    # each occupied pixel holds the closest point of its beam and column
    vv, uu = np.nonzero(proj.mask)
    np.testing.assert_array_equal(proj.label[vv, uu], 31 - vv)
    depth = np.linalg.norm(points[:, :3], axis=1).astype(np.float32)
    best = np.full(32 * 1920, np.inf, np.float32)
    np.minimum.at(best, proj.v * 1920 + proj.u, depth)
    np.testing.assert_array_equal(depth[proj.proj_idx[vv, uu]], best[vv * 1920 + uu])
    # STR views are column blocks of it, as by elevation
    views, _ = P.rasterize_views(points, 32, 1920, 2, *P.NUSCENES_FOV, ring=ring)
    np.testing.assert_array_equal(
        np.concatenate([v.proj_idx for v in views], axis=1), proj.proj_idx
    )


def test_ring_rows_reject_what_has_no_row():
    pts = np.tile(np.array([[5.0, 1.0, 0.2, 0.5]], np.float32), (4, 1))
    assert P.rasterize(pts, 16, 64, ring=np.array([0, 1, 15, 3])).v.tolist() == [15, 14, 0, 12]
    with pytest.raises(ValueError, match=r"ring indices 0\.\.16 do not fit an image of 16 rows"):
        P.rasterize(pts, 16, 64, ring=np.array([0, 1, 16, 3]))
    with pytest.raises(ValueError, match="do not fit"):
        P.rasterize(pts, 16, 64, ring=np.array([0, -1, 2, 3]))
    with pytest.raises(ValueError, match="fractions"):
        P.rasterize(pts, 16, 64, ring=np.array([0.0, 1.5, 2.0, 3.0]))
    with pytest.raises(ValueError, match=r"ring has shape \(3,\) for 4 points"):
        P.rasterize(pts, 16, 64, ring=np.arange(3))
