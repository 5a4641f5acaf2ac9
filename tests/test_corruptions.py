"""The Robo3D corruptions (data/corruptions.py) against Robo3D's own generators.

Robo3D's scripts (../shared/reference/robo3d, unmodified) are run at test time on the real
scans: the five whose corruption sits in their `__main__` block are run as scripts over a
one-scan dataset copy in tmp_path (their process pool replaced by a serial map, their
`np.random` seeded as the script seeds it), so the same draws must give the same points and
labels exactly; fog and wet ground are called as functions on arrays. Their outputs hold raw
ids; noise ids (21 / 22 / 23 SemanticKITTI, 41 / 42 / 43 nuScenes) become 0 (ignore) as ours.
Snow's simulation is called as a function on a scan crop, reading flakes we draw and write
in its particle-file format.
"""

from __future__ import annotations

import contextlib
import faulthandler
import importlib.util
import multiprocessing
import multiprocessing.pool  # Robo3D's snow reaches it as `mp.pool` without importing it
import os
import pathlib
import pickle
import random
import runpy
import shutil
import sys
import types

import numpy as np
import pytest

from rangeformer_jax.data import corruptions as C
from rangeformer_jax.data import labels as L
from rangeformer_jax.data import nuscenes as nu
from rangeformer_jax.data import snow as snow_lib
from rangeformer_jax.data import weather

ROBO3D = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "robo3d"
SCRIPT_SEED = 1205  # every Robo3D script seeds random / np.random with it at import
NOISE_IDS = {C.KITTI: (21, 22, 23), C.NUSCENES: (41, 42, 43)}
LABEL_SET = {C.KITTI: L.SEMANTIC_KITTI, C.NUSCENES: L.NUSCENES}


def _robo3d(sub: str) -> pathlib.Path:
    path = ROBO3D / sub
    if not path.exists():
        pytest.skip(f"Robo3D's generators not found at {path} (../shared/reference/robo3d)")
    return path


def _train_ids(raw, sensor):
    lut = LABEL_SET[sensor].lut()
    lut = np.concatenate([lut, np.full(max(0, 256 - lut.size), -1, lut.dtype)])
    lut[list(NOISE_IDS[sensor])] = C.IGNORE
    out = lut[np.asarray(raw).reshape(-1).astype(np.int64) & 0xFFFF]
    assert (out >= 0).all(), "unexpected raw id in Robo3D's output"
    return out


class _SerialPool:
    """multiprocessing.Pool stand-in: the scripts map a local closure over the files."""

    def __init__(self, *a, **k):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def imap(self, fn, items):
        return map(fn, items)


def _fake_nuscenes(label_name: str):
    """A `nuscenes` devkit stand-in: the scripts only ask it for one lidarseg filename."""

    class NuScenes:
        def __init__(self, *a, **k):
            pass

        def get(self, table, token):
            if table == "sample":
                return {"data": {"LIDAR_TOP": token}}
            return {"filename": f"lidarseg/v1.0-trainval/{label_name}"}

    return types.SimpleNamespace(NuScenes=NuScenes)


@contextlib.contextmanager
def _in_dir(path):
    old = os.getcwd()
    os.chdir(path)
    sys.path.insert(0, str(path))
    try:
        yield
    finally:
        sys.path.remove(str(path))
        os.chdir(old)


SCRIPT_TIMEOUT_S = 120  # one reference script on one scan: seconds, not minutes


def _no_processes(*a, **k):
    raise AssertionError("a reference script started a process: the serial pool was bypassed")


@contextlib.contextmanager
def _bounded(monkeypatch):
    """Reference code run in this process: a real process is refused (any start method),
    and a run past SCRIPT_TIMEOUT_S ends the worker with every thread's traceback instead
    of stalling the suite."""
    # BaseProcess: every context's Process (fork, spawn, forkserver) and the pools and
    # executors built on them start through it, not only multiprocessing.Process.
    monkeypatch.setattr(multiprocessing.process.BaseProcess, "start", _no_processes)
    faulthandler.dump_traceback_later(SCRIPT_TIMEOUT_S, exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def _run_script(monkeypatch, script: pathlib.Path, argv: list[str]):
    """Their script's __main__ in this process (`_bounded`), its pool mapping serially."""
    monkeypatch.setattr(multiprocessing, "Pool", _SerialPool)
    monkeypatch.setattr(sys, "argv", [script.name, "--n_cpus", "1", *argv])
    with _bounded(monkeypatch), _in_dir(script.parent):
        runpy.run_path(str(script), run_name="__main__")


def _kitti_copy(tmp_path, points, raw_label):
    """A one-scan SemanticKITTI sequence 08 (the scripts read only that sequence)."""
    root = tmp_path / "sequences"
    (root / "08" / "velodyne").mkdir(parents=True)
    (root / "08" / "labels").mkdir()
    points.astype(np.float32).tofile(root / "08" / "velodyne" / "000000.bin")
    raw_label.astype(np.uint32).tofile(root / "08" / "labels" / "000000.label")
    return root


def _kitti_run(monkeypatch, tmp_path, script, flag, value, points, raw):
    root = _kitti_copy(tmp_path, points, raw)
    dst = tmp_path / "out"
    _run_script(monkeypatch, script, ["-r", str(root), "-d", str(dst), flag, str(value)])
    pts = np.fromfile(dst / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    lab = np.fromfile(dst / "labels" / "000000.label", np.uint32)
    return pts, _train_ids(lab, C.KITTI)


def _nuscenes_run(monkeypatch, tmp_path, script, flag, value, points, raw):
    root = tmp_path / "nuscenes"
    lidar = "samples/LIDAR_TOP/scan.pcd.bin"
    label = "scan_lidarseg.bin"
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True)
    (root / "lidarseg" / "v1.0-trainval").mkdir(parents=True)
    points.astype(np.float32).tofile(root / lidar)
    raw.astype(np.uint8).tofile(root / "lidarseg" / "v1.0-trainval" / label)
    # The scripts drop the first 16 characters of each info's lidar path.
    infos = {"infos": [{"lidar_path": "./data/nuscenes/" + lidar, "token": "t0"}]}
    with open(root / "nuscenes_infos_val.pkl", "wb") as f:
        pickle.dump(infos, f)
    monkeypatch.setitem(sys.modules, "nuscenes", _fake_nuscenes(label))
    dst = tmp_path / "out"
    _run_script(monkeypatch, script, ["-r", str(root), "-d", str(dst), flag, str(value)])
    pts = np.fromfile(dst / lidar, np.float32).reshape(-1, 5)
    lab = np.fromfile(dst / "lidarseg" / "v1.0-trainval" / label, np.uint8)
    return pts, _train_ids(lab, C.NUSCENES)


@pytest.fixture(scope="module")
def kitti_scan(kitti_root):
    from rangeformer_jax.data import semantic_kitti as sk

    pts = sk.read_scan(kitti_root / "sequences" / "00" / "velodyne" / "000000.bin")
    raw = np.fromfile(kitti_root / "sequences" / "00" / "labels" / "000000.label", np.uint32)
    return pts, raw


@pytest.fixture(scope="module")
def nuscenes_scan(nuscenes_scan_path):
    """The real nuScenes scan with labels of our drawing (the sample has none): ground
    (driveable surface) below -1.4 m, elsewhere raw ids drawn among the 32 with cars
    (17) frequent so every vehicle rule acts."""
    pts = nu.read_scan(nuscenes_scan_path)
    rng = np.random.default_rng(0)
    raw = rng.choice(np.arange(32), pts.shape[0])
    raw[rng.random(pts.shape[0]) < 0.2] = 17
    raw[pts[:, 2] < -1.4] = 24
    return pts, raw.astype(np.uint8)


SCRIPTED = [
    # (corruption, script folder and file, flag, severity index of the parameter)
    ("beam_missing", "beam_missing/gen_beam_missing.py", "-b"),
    ("cross_sensor", "cross_sensor/gen_cross_sensor.py", "-n"),
    ("crosstalk", "crosstalk/gen_crosstalk.py", "-p"),
    ("incomplete_echo", "incomplete_echo/gen_incomplete_echo.py", "-t"),
    ("motion_blur", "motion_blur/gen_motion_blur.py", "-t"),
]


@pytest.mark.parametrize("sensor", [C.KITTI, C.NUSCENES])
@pytest.mark.parametrize(("corruption", "script", "flag"), SCRIPTED)
def test_scripted_corruptions_equal_robo3d(
    monkeypatch, tmp_path, kitti_scan, nuscenes_scan, sensor, corruption, script, flag
):
    """Same seed, same draws: our points and labels equal Robo3D's output files exactly
    (heaviest severity: the most draws; cross_sensor at all three patterns)."""
    folder = "semantickitti_c" if sensor == C.KITTI else "nuscenes_c"
    if sensor == C.NUSCENES and corruption == "motion_blur":
        script = "motion_blur/gen_motion.py"
    path = _robo3d(folder) / script
    points, raw = kitti_scan if sensor == C.KITTI else nuscenes_scan
    run = _kitti_run if sensor == C.KITTI else _nuscenes_run
    severities = C.SEVERITIES if corruption == "cross_sensor" else ("heavy",)
    for severity in severities:
        param = C.severity_params(corruption, severity, sensor)
        out = tmp_path / severity
        out.mkdir()
        ref_pts, ref_lab = run(monkeypatch, out, path, flag, param, points, raw)
        ours_pts, ours_lab = C.corrupt(
            points,
            _train_ids(raw, sensor),
            corruption,
            severity,
            np.random.RandomState(SCRIPT_SEED),
            sensor=sensor,
        )
        assert ours_pts.shape[0] < points.shape[0] or corruption in ("crosstalk", "motion_blur")
        np.testing.assert_array_equal(ours_pts, ref_pts)
        np.testing.assert_array_equal(ours_lab, ref_lab)


def _load(path: pathlib.Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    with _in_dir(path.parent):
        spec.loader.exec_module(module)
    return module


def _reference_table(folder, beta_name, alpha):
    path = (
        folder
        / "fog"
        / beta_name
        / "original"
        / f"integral_0m_to_200m_stepsize_0.1m_tau_h_20ns_alpha_{alpha}.pickle"
    )
    with open(path, "rb") as f:
        table = pickle.load(f)
    keys = sorted(table)
    assert np.allclose(keys, np.arange(len(keys)) / 10)
    return np.array([table[k][0] for k in keys]), np.array([table[k][1] for k in keys])


def test_fog_tables_equal_robo3d_lookup_tables():
    """Our fog integral (data/weather.py) against the precomputed tables Robo3D reads:
    the same maximum's range everywhere, the value within 0.1 %."""
    folder = _robo3d("semantickitti_c")
    for alpha in weather.FOG_ALPHAS:
        ref_d, ref_i = _reference_table(folder, "integral_lookup_tables_seg_heavy_0.2beta", alpha)
        d, i = weather.fog_table(alpha)
        np.testing.assert_array_equal(d, ref_d)
        np.testing.assert_allclose(i, ref_i, rtol=1e-3, atol=1e-22)


@pytest.mark.parametrize("sensor", [C.KITTI, C.NUSCENES])
def test_fog_equals_robo3d_simulate_fog(monkeypatch, kitti_scan, nuscenes_scan, sensor):
    """simulate_fog with its lookup table and generator: ours, given that table and a
    generator in the same state, gives the same points (float tolerance) and labels.
    Their simulate_fog first draws one unused integer; ours is advanced by the same draw.
    A 3000-point subsample (the reference loops over points in Python)."""
    folder = _robo3d("semantickitti_c" if sensor == C.KITTI else "nuscenes_c")
    if sensor == C.NUSCENES:
        monkeypatch.setitem(sys.modules, "nuscenes", _fake_nuscenes("x"))
    ref = _load(folder / "fog" / "fog_simulation.py", f"robo3d_fog_{sensor}")
    points, raw = kitti_scan if sensor == C.KITTI else nuscenes_scan
    pick = np.random.default_rng(1).choice(points.shape[0], 3000, replace=False)
    points, raw = points[np.sort(pick)], raw[np.sort(pick)]
    for severity, alpha in (("light", 0.06), ("heavy", 0.02)):
        beta = C.severity_params("fog", severity, sensor)
        name = f"integral_lookup_tables_seg_{severity}_{beta}beta"
        ref.INTEGRAL_PATH = folder / "fog" / name / "original"
        ref.RNG = np.random.default_rng(7)
        p = ref.ParameterSet(alpha=np.float64(alpha), gamma=0.000001, beta=beta)
        with _bounded(monkeypatch):
            ref_pts, _, ref_lab, num_fog, _ = ref.simulate_fog(
                p, points.copy(), raw.astype(np.uint32).reshape(-1, 1).copy(), 10
            )
        assert num_fog > 0
        rng = np.random.default_rng(7)
        rng.integers(low=1, high=20, size=1)
        ours_pts, ours_lab = C.fog(
            points,
            _train_ids(raw, sensor),
            rng,
            beta=beta,
            sensor=sensor,
            alpha=alpha,
            table=_reference_table(folder, name, alpha),
        )
        np.testing.assert_allclose(ours_pts, ref_pts.astype(np.float32), rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(ours_lab, _train_ids(ref_lab, sensor))
        assert (ours_lab == 0).sum() >= num_fog
        # With our own table (data/weather.py) instead: the same points and labels; fog
        # intensities within the tables' 0.1 %.
        rng = np.random.default_rng(7)
        rng.integers(low=1, high=20, size=1)
        own_pts, own_lab = C.fog(points, _train_ids(raw, sensor), rng, beta=beta, sensor=sensor,
                                 alpha=alpha)  # fmt: skip
        np.testing.assert_array_equal(own_lab, ours_lab)
        np.testing.assert_array_equal(own_pts[:, :3], ours_pts[:, :3])
        np.testing.assert_allclose(own_pts[:, 3], ours_pts[:, 3], rtol=1e-3)


@pytest.mark.parametrize("sensor", [C.KITTI, C.NUSCENES])
def test_wet_ground_equals_robo3d(monkeypatch, kitti_scan, nuscenes_scan, sensor):
    """ground_water_augmentation (no random draw) on the whole real scan, light and heavy
    (they differ in both parameters; moderate shares heavy's water fraction).
    For nuScenes the script's two array lines around it (intensity / 255 before, x 255
    clipped after) are applied to its inputs / outputs here."""
    folder = _robo3d("semantickitti_c" if sensor == C.KITTI else "nuscenes_c")
    if sensor == C.NUSCENES:
        monkeypatch.setitem(sys.modules, "nuscenes", _fake_nuscenes("x"))
    ref = _load(folder / "wet_ground" / "augmentation.py", f"robo3d_wet_{sensor}")
    # The script indexes the bin edges with `xedges[[i + 1 for i in idx]]` (idx a 1-tuple):
    # numpy < 1.23 read that list as a tuple index (k,), numpy >= 1.23 as a (1, k) array,
    # which then breaks its linear fit; flattening the fit's x restores the old reading.
    from scipy.stats import linregress

    monkeypatch.setattr(ref, "linregress", lambda x, y: linregress(np.ravel(x), np.ravel(y)))
    points, raw = kitti_scan if sensor == C.KITTI else nuscenes_scan
    for severity in ("light", "heavy"):
        water, floor = C.severity_params("wet_ground", severity, sensor)
        inp = points.copy()
        if sensor == C.NUSCENES:
            inp[:, 3] = inp[:, 3] / 255
        with _bounded(monkeypatch):
            ref_pts, ref_lab, _ = ref.ground_water_augmentation(
                inp,
                raw.astype(np.uint32).reshape(-1, 1) & 0xFFFF,
                water_height=water,
                noise_floor=floor,
            )
        if sensor == C.NUSCENES:
            ref_pts[:, 3] = np.clip(ref_pts[:, 3] * 255, 0, 255)
        ours_pts, ours_lab = C.corrupt(
            points, _train_ids(raw, sensor), "wet_ground", severity, None, sensor=sensor
        )
        assert ours_pts.shape[0] < points.shape[0]
        np.testing.assert_allclose(ours_pts, ref_pts.astype(np.float32), rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(ours_lab, _train_ids(ref_lab, sensor))


def test_corruptions_are_deterministic_per_seed(kitti_scan):
    """The same (seed, scan, corruption, severity) gives the same copy; another seed or
    another scan index another one."""
    points, raw = kitti_scan
    labels = _train_ids(raw, C.KITTI)
    for corruption in ("beam_missing", "crosstalk", "motion_blur", "incomplete_echo"):
        a = C.corrupt(
            points, labels, corruption, "light", C.corruption_rng(0, 3, corruption, "light")
        )
        b = C.corrupt(
            points, labels, corruption, "light", C.corruption_rng(0, 3, corruption, "light")
        )
        c = C.corrupt(
            points, labels, corruption, "light", C.corruption_rng(0, 4, corruption, "light")
        )
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        assert a[0].shape != c[0].shape or not np.array_equal(a[0], c[0])


def _train_config(root, **kw):
    from rangeformer_jax import config as config_lib

    d = config_lib.data_config()
    d.dataset, d.root = "synthetic", str(root)
    d.train_split, d.val_split = ("00",), ("01",)
    d.height, d.width, d.num_workers = 16, 64, 0
    for k, v in kw.items():
        d[k] = v
    return d


def test_corruptions_as_training_augmentation(synthetic_root):
    """data.corruptions: the record is the corrupted scan rasterized; a pure function of
    (seed, epoch, scan), so a new transform (a resumed run) makes the same records; with
    probability 0 every other augmentation draws exactly as without it."""
    from rangeformer_jax.data import datasets
    from rangeformer_jax.data import pipeline as PL
    from rangeformer_jax.data import projection as P

    d = _train_config(synthetic_root, augment=False, corruptions=("cross_sensor",),
                      corruption_severities=("heavy",), corruption_prob=1.0)  # fmt: skip
    ds = datasets.get("synthetic")
    records = ds.scan_records(d, "train", True)
    ex = PL.TrainTransform(d, records, seed=0).example(1, epoch=0)
    rec = ds.load(records[1])
    pts, sem = C.cross_sensor(rec["points"], rec["semantic"], num_beams=48)
    assert pts.shape[0] < rec["points"].shape[0] // 4
    np.testing.assert_array_equal(ex["label"], P.rasterize(pts, 16, 64, labels=sem).label)

    # Snow aside (seconds per synthetic scan; its determinism has its own test below).
    kw = dict(corruptions=tuple(c for c in C.AUGMENTATIONS if c != "snow"), corruption_prob=1.0)
    a = PL.TrainTransform(_train_config(synthetic_root, **kw), records, seed=5)
    b = PL.TrainTransform(_train_config(synthetic_root, **kw), records, seed=5)
    for epoch in (0, 1):
        x, y = a.example(2, epoch), b.example(2, epoch)
        assert all(np.array_equal(x[k], y[k]) for k in x)
    assert not np.array_equal(a.example(2, 0)["label"], a.example(2, 1)["label"])

    plain = PL.TrainTransform(_train_config(synthetic_root), records, seed=5)
    off = PL.TrainTransform(_train_config(synthetic_root, corruptions=("fog",),
                                          corruption_prob=0.0), records, seed=5)  # fmt: skip
    for i in range(len(records)):
        x, y = plain.example(i, 0), off.example(i, 0)
        assert all(np.array_equal(x[k], y[k]) for k in x)
    with pytest.raises(ValueError, match="data.corruptions"):
        PL.TrainTransform(_train_config(synthetic_root, corruptions=("rain",)), records, seed=0)


# ----------------------------------------------------------------------------- snow

# The crop's azimuth half-width (deg): Robo3D's beam loop is Python per point.
SNOW_CROP_DEG = {C.KITTI: 3.0, C.NUSCENES: 8.0}
# The flakes written for the reference: drawn in a 25 m disk (the 80 m disk's density,
# fewer to write and trace) and only those that can enter the crop's beams.
SNOW_TEST_RADIUS = 25.0


def _crop(points, raw, half_deg):
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    keep = np.abs(az) < half_deg
    return points[keep], raw[keep]


def _stub_unused(monkeypatch, *names, **attrs):
    """Stand-ins for modules a reference imports but never calls on our path (sklearn's
    RANSAC for its unused ground-plane fit, pyplot for its unused plots), where not
    imported yet: their import alone costs a second here."""
    for name in names:
        if name not in sys.modules:
            monkeypatch.setitem(sys.modules, name, types.SimpleNamespace(**attrs))


def _snow_reference(monkeypatch, tmp_path, sensor):
    """Robo3D's snow simulation, unmodified, in a temporary copy laid out as it reads its
    files: (module, the folder of its particle files, the folder to call it from).
    SemanticKITTI's reads npy/ and ./calib next to simulation.py; nuScenes' reads npy/
    and calib/ three folders up. Its noise-level fit gets numpy < 1.23's reading of its bin
    centres (test_wet_ground_equals_robo3d)."""
    from scipy.stats import linregress

    folder = _robo3d("semantickitti_c" if sensor == C.KITTI else "nuscenes_c") / "snow"
    if sensor == C.KITTI:
        code = tmp_path / "snow"
        npy = code / "npy"
    else:
        code = tmp_path / "nuscenes_c" / "snow"
        npy = tmp_path / "npy"
        shutil.copytree(folder / "calib", tmp_path / "calib")
        monkeypatch.setitem(sys.modules, "nuscenes", _fake_nuscenes("x"))
    shutil.copytree(folder, code)
    npy.mkdir()
    _stub_unused(monkeypatch, "sklearn", "sklearn.linear_model", RANSACRegressor=None)
    ref = _load(code / "simulation.py", f"robo3d_snow_{sensor}")
    monkeypatch.setattr(ref, "linregress", lambda x, y: linregress(np.ravel(x), np.ravel(y)))
    return ref, npy, code


@pytest.mark.parametrize(("sensor", "severity"), [(C.KITTI, "heavy"), (C.NUSCENES, "light")])
def test_snow_equals_robo3d_given_the_same_flakes(
    monkeypatch, tmp_path, kitti_scan, nuscenes_scan, sensor, severity
):
    """Robo3D's `augment` on a crop of the real scan (+-3 / +-8 deg azimuth, every beam), reading
    64 particle files of our drawing (`gunn_<rain>_<occupancy>_<k>.npy`, float64 (M, 3));
    its beam-to-file shuffle replayed from its seed: our snow, given those flakes, gives
    the same points, intensities and labels. Tolerance: float32 rounding (rtol = atol =
    1e-6); our flake tangents (centre +- arcsin(r / d)) and line distances differ from its
    formulas in the last bits of float64, far below that. nuScenes: its fifth column
    holds its 0 / 1 / 2 outcome where ours keeps the ring; its 2 is our snow label."""
    ref, npy, cwd = _snow_reference(monkeypatch, tmp_path, sensor)
    points, raw = kitti_scan if sensor == C.KITTI else nuscenes_scan
    points, raw = _crop(points, raw, SNOW_CROP_DEG[sensor])
    rate, velocity = C.severity_params("snow", severity, sensor)
    occ, rain = snow_lib.occupancy(rate, velocity), snow_lib.rainfall_rate(rate, velocity)
    prefix = f"gunn_{rain}_{occ}"
    rng = np.random.default_rng(3)
    reach = np.radians(SNOW_CROP_DEG[sensor]) + 0.01
    for k in range(snow_lib.NUM_LASERS):
        flakes = snow_lib.sample_particles(rng, occ, rain, radius=SNOW_TEST_RADIUS)
        phi = np.arctan2(flakes[:, 1], flakes[:, 0])
        spread = np.arcsin(flakes[:, 2] / np.hypot(flakes[:, 0], flakes[:, 1]))
        np.save(npy / f"{prefix}_{k + 1}.npy", flakes[np.abs(phi) < reach + spread])
    # As its __main__ reads them: SemanticKITTI uint32 & 0xFFFF, nuScenes lidarseg uint8.
    label = raw.astype(np.uint32) & 0xFFFF if sensor == C.KITTI else raw.astype(np.uint8)
    ref.random.seed(SCRIPT_SEED)
    with _bounded(monkeypatch), _in_dir(cwd):
        stats, ref_pts, ref_lab = ref.augment(
            points.copy(), label.reshape(-1, 1),
            particle_file_prefix=prefix, beam_divergence=snow_lib.BEAM_DIVERGENCE_DEG,
            shuffle=True, show_progressbar=False, noise_floor=snow_lib.NOISE_FLOOR,
        )  # fmt: skip
    order = list(range(snow_lib.NUM_LASERS))
    random.Random(SCRIPT_SEED).shuffle(order)
    flakes = {c: np.load(npy / f"{prefix}_{order[c] + 1}.npy") for c in order}
    ours_pts, ours_lab = C.snow(points, _train_ids(raw, sensor), None, rate, velocity,
                                sensor=sensor, particles=flakes)  # fmt: skip
    ref_lab = ref_lab.reshape(-1)
    snow_id = 22 if sensor == C.KITTI else 42
    num_attenuated, num_removed, _ = stats
    # Every outcome occurs: snow returns, new intensities, returns lost.
    assert (ref_lab == snow_id).sum() > 20 and num_attenuated > 20 and num_removed > 20
    expect = ref_pts[:, :4].copy()
    if sensor == C.KITTI:
        expect[:, 3] = expect[:, 3] / 255  # as its __main__ writes the file
    else:
        np.testing.assert_array_equal(ref_pts[:, 4] == 2, ref_lab == snow_id)
        assert set(np.unique(ours_pts[:, 4])) <= set(np.unique(points[:, 4]))
    assert ours_pts.shape[0] == ref_pts.shape[0]
    np.testing.assert_allclose(ours_pts[:, :4], expect.astype(np.float32), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(ours_lab, _train_ids(ref_lab, sensor))
    print(f"{sensor} {severity}: {points.shape[0]} points -> {ours_pts.shape[0]}, max |diff| "
          f"{np.abs(ours_pts[:, :4] - expect.astype(np.float32)).max():.3g}")  # fmt: skip


def test_snow_flakes_follow_robo3d_dart_throwing(monkeypatch):
    """Our batched dart throwing against Robo3D's one-by-one `dart_throwing` (Gunn-Marshall
    diameters) in a 15 m disk, 4 seeds each, light and heavy: no flake overlaps another
    or covers the sensor, both cover the occupancy's area to within one flake, flake
    counts agree within 25 % (a count's spread is ~7-10 % here), and the disk radii and
    the centres' ranges pass a two-sample KS test at p > 1e-3."""
    from scipy.stats import ks_2samp

    if "matplotlib.pyplot" not in sys.modules:
        _stub_unused(monkeypatch, "matplotlib.pyplot")
        _stub_unused(monkeypatch, "matplotlib", pyplot=sys.modules["matplotlib.pyplot"])
    ref = _load(_robo3d("semantickitti_c") / "snow" / "sampling.py", "robo3d_snow_sampling")
    radius = 15.0
    for severity in ("light", "heavy"):
        rate, velocity = C.severity_params("snow", severity, C.KITTI)
        occ, rain = snow_lib.occupancy(rate, velocity), snow_lib.rainfall_rate(rate, velocity)
        assert occ == ref.compute_occupancy(rate, velocity)
        assert rain == pytest.approx(ref.snowfall_rate_to_rainfall_rate(rate, velocity), rel=1e-15)
        with _bounded(monkeypatch):
            theirs = [ref.dart_throwing(occ, rain, radius, np.random.default_rng(s), "gunn")
                      for s in range(4)]  # fmt: skip
        ours = [snow_lib.sample_particles(np.random.default_rng(10 + s), occ, rain, radius)
                for s in range(4)]  # fmt: skip
        target = occ * np.pi * radius**2
        for flakes in ours + theirs:
            area = np.pi * flakes[:, 2] ** 2
            assert target <= area.sum() < target + area[-1]
            assert (flakes[:, 0] ** 2 + flakes[:, 1] ** 2 > flakes[:, 2] ** 2).all()
            assert snow_lib._overlaps(flakes)[0].size == 0
        n_ours, n_theirs = np.mean([len(f) for f in ours]), np.mean([len(f) for f in theirs])
        assert abs(n_ours / n_theirs - 1) < 0.25
        a, b = np.concatenate(ours), np.concatenate(theirs)
        assert ks_2samp(a[:, 2], b[:, 2]).pvalue > 1e-3
        assert ks_2samp(np.hypot(a[:, 0], a[:, 1]), np.hypot(b[:, 0], b[:, 1])).pvalue > 1e-3


def test_snow_is_deterministic_per_seed(kitti_scan):
    """Drawn flakes: the same (seed, scan, severity) gives the same copy, another scan index
    another one; the moved points are snow returns (ignore). Four beams of the scan: one
    flake draw per beam present."""
    points, raw = kitti_scan
    labels = _train_ids(raw, C.KITTI)
    beams = snow_lib.kitti_channels(points)
    keep = (beams >= 30) & (beams < 34)
    points, labels = points[keep], labels[keep]
    a = C.corrupt(points, labels, "snow", "heavy", C.corruption_rng(0, 3, "snow", "heavy"))
    b = C.corrupt(points, labels, "snow", "heavy", C.corruption_rng(0, 3, "snow", "heavy"))
    c = C.corrupt(points, labels, "snow", "heavy", C.corruption_rng(0, 4, "snow", "heavy"))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[0].shape != c[0].shape or not np.array_equal(a[0], c[0])
    # The points that moved (to a flake) are exactly the snow returns, and there are some.
    moved = ~_rows_in(a[0][:, :3], points[:, :3])
    assert moved.sum() > 5 and (a[1][moved] == C.IGNORE).all()


def _rows_in(rows, table):
    view = np.dtype((np.void, rows.dtype.itemsize * rows.shape[1]))
    rows, table = np.ascontiguousarray(rows).view(view), np.ascontiguousarray(table).view(view)
    return np.isin(rows, table)[:, 0]
