"""Test setup: 8 fake CPU devices and fast compilation, set before jax is imported."""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import json
import os
import pathlib
import shutil

# XLA's legacy CPU emitters compile the tests' small programs in about half the time of
# the fusion emitters (the test model's train step: 10 s against 19 s), and without the
# concurrency-optimised scheduler and copy insertion's region analysis the step compiles
# in about 8 s instead of 11: passes that order and copy buffers, not what is computed.
# What the tests check does not depend on them. Subprocesses that set XLA_FLAGS add these.
TEST_XLA_FLAGS = (
    "--xla_cpu_use_fusion_emitters=false --xla_cpu_enable_concurrency_optimized_scheduler=false"
    " --xla_cpu_copy_insertion_use_region_analysis=false"
)
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count=8 {TEST_XLA_FLAGS}"
).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Two xdist workers share the two cores: one thread each for numpy's BLAS and torch's
# OpenMP, whose waiting threads spin on the core the other worker needs (peers and
# classics tests: 164 s of CPU against 145 s).
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")
# XLA's CPU runtime faults each step's temporaries in 4 KiB pages unless glibc asks for
# huge pages (rangeformer_jax/data/allocator.py). xdist's workers and the tests'
# subprocesses start after this and inherit it; launch.py re-runs itself instead.
from rangeformer_jax.data import allocator  # noqa: E402

os.environ.update(allocator.hugepage_environ() or {})

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_disable_most_optimizations", True)

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED_DATA = pathlib.Path(
    os.environ.get("RANGEFORMER_SHARED_DATA", REPO.parent / "shared" / "data")
)
KITTI_ROOT = SHARED_DATA / "semantickitti"
# The unmodified reference files (peers' networks, trainers, the official evaluators).
REFERENCE_PEERS = REPO.parent / "shared" / "reference" / "peers"


def load_reference(path: pathlib.Path, module_name: str):
    """A reference file imported by path as `module_name`; skips the test when absent."""
    if not path.is_file():
        pytest.skip(f"reference file {path} not found (../shared/reference/peers absent)")
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def cenet_boundary_module():
    """CENet's boundary_loss.py on the CPU (benchmarks/training_parity.py: boundary_module);
    skips the test when torch, cv2 or the file is absent."""
    pytest.importorskip("torch", reason="the parity extra (torch) is not installed")
    pytest.importorskip("cv2", reason="CENet's boundary_loss.py imports cv2")
    if not (REFERENCE_PEERS / "cenet" / "boundary_loss.py").is_file():
        pytest.skip("CENet's boundary_loss.py not found (../shared/reference/peers absent)")
    from benchmarks import training_parity

    return training_parity.boundary_module()


@contextlib.contextmanager
def cenet_code(reference_file: str, harness: str):
    """The benchmark module `harness` (benchmarks/<harness>.py), which runs CENet's
    `reference_file` and its imports; skips the test when torch, cv2 or the file is absent.
    Torch runs one thread meanwhile: two xdist workers share the two cores."""
    torch = pytest.importorskip("torch", reason="the parity extra (torch) is not installed")
    pytest.importorskip("cv2", reason="CENet's trainer and boundary loss import cv2")
    if not (REFERENCE_PEERS / "cenet" / reference_file).is_file():
        pytest.skip(f"CENet's {reference_file} not found (../shared/reference/peers absent)")
    module = importlib.import_module(f"benchmarks.{harness}")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield module
    finally:
        torch.set_num_threads(threads)


NUSCENES_ROOT = SHARED_DATA / "nuscenes"


@pytest.fixture(scope="session")
def kitti_root() -> pathlib.Path:
    """Root of the real SemanticKITTI sample (sequence 00, frames 0-2)."""
    if not (KITTI_ROOT / "sequences" / "00" / "velodyne" / "000000.bin").exists():
        pytest.skip(
            f"real SemanticKITTI sample not found under {KITTI_ROOT} "
            "(set RANGEFORMER_SHARED_DATA to the shared/data folder)"
        )
    return KITTI_ROOT


@pytest.fixture(scope="session")
def kitti_scans(kitti_root):
    """The three real scans as a list of (points (N,4), train labels (N,), instances (N,))."""
    from rangeformer_jax.data import labels as L
    from rangeformer_jax.data import semantic_kitti as sk

    out = []
    for i in range(3):
        pts = sk.read_scan(kitti_root / "sequences" / "00" / "velodyne" / f"{i:06d}.bin")
        sem, inst = sk.read_label(kitti_root / "sequences" / "00" / "labels" / f"{i:06d}.label")
        out.append((pts, L.remap(sem, L.SEMANTIC_KITTI), inst))
    return out


@pytest.fixture(scope="session")
def nuscenes_scan_path() -> pathlib.Path:
    """The real nuScenes LIDAR_TOP sample scan (no labels)."""
    files = sorted((NUSCENES_ROOT / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))
    if not files:
        pytest.skip(f"real nuScenes sample not found under {NUSCENES_ROOT}")
    return files[0]


def write_nuscenes_layout(tmp_path, scan_path, with_panoptic=True):
    """A tiny nuScenes v1.0-mini layout around the real scan under tmp_path/nuscenes: two
    scenes, one key frame each, random lidarseg (and panoptic) labels. (root, version, N)."""
    import numpy as np

    version = "v1.0-mini"
    root = tmp_path / "nuscenes"
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True)
    (root / version).mkdir()
    (root / "lidarseg" / version).mkdir(parents=True)
    (root / "panoptic" / version).mkdir(parents=True)
    n = os.path.getsize(scan_path) // 20
    rng = np.random.default_rng(0)
    sample_data, samples, scenes, lidarseg, panoptic = [], [], [], [], []
    for i, scene_name in enumerate(["scene-0061", "scene-0103"]):
        fname = f"samples/LIDAR_TOP/scan{i}.pcd.bin"
        shutil.copy(scan_path, root / fname)
        sd_tok, s_tok, sc_tok = f"sd{i}", f"s{i}", f"sc{i}"
        sample_data.append(
            {
                "token": sd_tok,
                "sample_token": s_tok,
                "filename": fname,
                "is_key_frame": True,
                "timestamp": i,
            }
        )
        sample_data.append(
            {
                "token": f"sweep{i}",
                "sample_token": s_tok,
                "is_key_frame": False,
                "filename": f"sweeps/LIDAR_TOP/x{i}.pcd.bin",
                "timestamp": i,
            }
        )
        samples.append({"token": s_tok, "scene_token": sc_tok})
        scenes.append({"token": sc_tok, "name": scene_name})
        raw = rng.choice([0, 9, 17, 24, 30], size=n).astype(np.uint8)
        seg = f"lidarseg/{version}/{sd_tok}_lidarseg.bin"
        raw.tofile(root / seg)
        lidarseg.append({"token": f"l{i}", "sample_data_token": sd_tok, "filename": seg})
        if with_panoptic:
            inst = np.where(raw == 17, 1 + (np.arange(n) % 3), 0)
            pan = f"panoptic/{version}/{sd_tok}_panoptic.npz"
            np.savez_compressed(
                root / pan, data=(raw.astype(np.uint16) * 1000 + inst).astype(np.uint16)
            )
            panoptic.append({"token": f"p{i}", "sample_data_token": sd_tok, "filename": pan})
    for name, table in [
        ("sample_data", sample_data),
        ("sample", samples),
        ("scene", scenes),
        ("lidarseg", lidarseg),
        ("panoptic", panoptic),
    ]:
        (root / version / f"{name}.json").write_text(json.dumps(table))
    return root, version, n


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> pathlib.Path:
    """A small synthetic SemanticKITTI-layout dataset: sequences 00 (3 scans) and 01 (2 scans)."""
    from rangeformer_jax.data import synthetic

    root = tmp_path_factory.mktemp("synthetic")
    synthetic.write_dataset(root, sequences=["00", "01"], scans_per_sequence=[3, 2], seed=0)
    return root


def trained_run_config(root):
    """The run every test of "a trained model" reads: FIDNet's `test` variant (float32) at
    16x64 on a synthetic dataset, 4 steps of batch 2 on one device, checkpoints at steps 2
    and 4, the periodic validation (eval.during_training: one sub-cloud) at step 2 and the
    final one (the inference group: RangePost over 2 sub-clouds x 2 STR views, kNN) at
    step 4."""
    from configs import demo

    c = demo.get_config("test")
    # float32 on every host: "cpu_auto" is bfloat16_matmul on a CPU with bf16 dot
    # instructions, where two differently fused programs (the numpy and the device path)
    # round different float32 sums to bfloat16 and need not label every point alike.
    c.model.dtype = "float32"
    # FIDNet's test variant: what these tests check (the loop, checkpoints, buckets, the
    # predictor, eval and predict) does not depend on the network, which RangeFormer's
    # test variant takes three times as long to trace and compile (test_model and
    # test_train_step cover RangeFormer's own training).
    c.model.name = "fidnet"
    c.data.root = str(root)
    c.data.height, c.data.width = 16, 64
    c.data.n_max = 140000
    c.optim.batch_size = 2
    c.mesh.data = 1  # one device: the multi-device step has its own test (test_train_step)
    c.train.num_steps = 4
    c.train.log_every = 1
    c.train.progress_bar = False
    c.ckpt.every_steps = 2
    c.ckpt.async_save = True
    c.eval.every_steps = 2
    c.inference.num_sub = 2
    c.inference.str_views = 2
    c.inference.postprocess = "knn"
    c.eval.predict_tta_votes = 1
    c.eval.max_visualize = 1
    return c


@pytest.fixture(scope="session")
def run_config():
    """`trained_run_config`, for tests that train or resume a run of their own."""
    return trained_run_config


@pytest.fixture(scope="session")
def trained_run(synthetic_root, tmp_path_factory):
    """(config, workdir, final validation) of `trained_run_config` on `synthetic_root`,
    trained once per worker; the test modules that use it share an xdist group, so it is
    trained once per run. Tests leave its checkpoints and
    metrics as they are (one that changes them works on a copy)."""
    from rangeformer_jax import train

    workdir = tmp_path_factory.mktemp("trained_run")
    config = trained_run_config(synthetic_root)
    return config, workdir, train.train_and_evaluate(config, workdir)


@pytest.fixture(scope="session")
def real_run(kitti_root, tmp_path_factory):
    """(config, workdir, final validation) of the panoptic `test` model trained 2 steps on
    the real frames 0-1 (validation: frame 2) at 16x64, RangePost 3 sub-clouds + kNN: the
    run the end-to-end and the official-submission tests label, predict and score. Tests
    using it share the xdist group "real_run"; they add eval results, nothing else."""
    from configs import panoptic_kitti
    from rangeformer_jax import train

    c = panoptic_kitti.get_config("test")
    c.data.root = str(kitti_root)
    c.data.height, c.data.width = 16, 64
    c.mesh.data = 1
    c.optim.batch_size = 2
    c.train.num_steps = 2
    c.train.progress_bar = False
    c.train.tensorboard = False
    c.inference.num_sub = 3
    c.inference.postprocess = "knn"
    c.eval.predict_tta_votes = 1
    c.eval.max_scans = -1
    workdir = tmp_path_factory.mktemp("real_run")
    return c, workdir, train.train_and_evaluate(c, workdir)


def panoptic_rangeformer(c):
    """(model, params, batch_stats) of a panoptic RangeFormer for config `c` (which is set
    to it in place), random weights with a heatmap bias of 1: centres everywhere, so that
    instances gather points of mixed predicted classes (what grouping and per-point
    scoring must agree on)."""
    from rangeformer_jax import models

    c.model.name = "rangeformer"  # the network with a panoptic head
    c.model.panoptic = c.data.panoptic = True
    model = models.build(c.model)
    rng = jax.random.PRNGKey(0)
    variables = models.init_variables(model, rng, rng, models.input_shape(c.data))
    params = jax.tree_util.tree_map(lambda x: x, variables["params"])
    head = params["panoptic_head"]["heatmap_fc1"]
    head["bias"] = jax.numpy.ones_like(head["bias"])
    return model, params, variables["batch_stats"]


def subprocess_env(devices: int = 8) -> dict:
    """The environment of a test's `launch.py` subprocess: `devices` CPU devices, the
    suite's XLA flags and compilation cache."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices} {TEST_XLA_FLAGS}"
    env["JAX_PLATFORMS"] = "cpu"
    env["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
    env["JAX_COMPILATION_CACHE_DIR"] = str(REPO / ".pytest_cache" / "jax_cache")
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
    return env


def steps_done(workdir) -> list[int]:
    """The complete checkpoints of a workdir."""
    ckpt = pathlib.Path(workdir) / "checkpoints"
    return sorted(int(p.name) for p in ckpt.iterdir() if p.name.isdigit()) if ckpt.exists() else []


def in_flight(workdir) -> list[pathlib.Path]:
    """Orbax's temporary directories of checkpoints being written (renamed when complete)."""
    ckpt = pathlib.Path(workdir) / "checkpoints"
    return [p for p in ckpt.iterdir() if "tmp" in p.name] if ckpt.exists() else []


# Tests compile the same small programs again and again (each train_and_evaluate builds
# new jitted functions): a persistent compilation cache turns repeats into cache hits.
jax.config.update("jax_compilation_cache_dir", str(REPO / ".pytest_cache" / "jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def pytest_collection_modifyitems(config, items):
    """The slow tests and the xdist groups (a shared trained workdir) first: on two
    workers, the longest jobs scheduled first leave the least idle time at the end."""
    heavy = lambda item: bool(
        item.get_closest_marker("slow") or item.get_closest_marker("xdist_group")
    )
    items.sort(key=lambda item: not heavy(item))  # stable: file order otherwise


# ----------------------------------------------------------------------------- object storage


@pytest.fixture(scope="session")
def object_stores():
    """A local GCS server (gcp-storage-emulator) and a local S3 server (moto), one each per
    session on 127.0.0.1 (tests/object_stores.py), each with a bucket "rangeformer":
    {"gs": Server, "s3": Server}. The storage layer's environment variables point at them
    for the session. Skips when the bucket extra is not installed."""
    import object_stores as stores

    for module in ("gcp_storage_emulator", "moto", "s3fs", "gcsfs"):
        pytest.importorskip(module, reason="the bucket extra is not installed")
    servers = {s.scheme: s for s in (stores.start("gcs"), stores.start("s3"))}  # in parallel
    saved = {}
    try:
        for server in servers.values():
            server.wait_ready(timeout_s=120)
            for key, value in server.environ().items():
                saved.setdefault(key, os.environ.get(key))
                os.environ[key] = value
        from rangeformer_jax.data import storage

        for scheme in servers:
            storage.filesystem(scheme).mkdir("rangeformer")
        yield servers
    finally:
        for server in servers.values():
            server.stop()
        for key, value in saved.items():
            os.environ.pop(key) if value is None else os.environ.__setitem__(key, value)


@pytest.fixture(scope="session", params=["gs", "s3"])
def bucket(request, object_stores) -> str:
    """The URL of the session's bucket on each local server: gs://rangeformer, s3://..."""
    return f"{request.param}://rangeformer"
