"""Object storage (data/storage.py) against real servers on loopback: a GCS emulator and
moto's S3 (conftest.object_stores, one each per session). The path layer's operations,
checkpoints whose upload was cut short, the one-line errors, and the `test` model trained
(on GCS interrupted and resumed), evaluated and run on a bucket equal to the same on
local disk."""

from __future__ import annotations

import http.server
import json
import pathlib
import shutil
import threading
import uuid

import chex
import jax
import numpy as np
import pytest
from conftest import trained_run_config
from object_stores import free_port

from rangeformer_jax import checkpoint, evaluation, export, inference, predict, pretrained, train
from rangeformer_jax.data import point_files, semantic_kitti, storage, synthetic

# One worker for the module (--dist loadgroup): one pair of servers per test session, and
# the session's trained run (conftest.trained_run) that the bucket run is compared with.
pytestmark = pytest.mark.xdist_group("trained_run")


def _fresh(bucket: str) -> storage.URLPath:
    return storage.path(f"{bucket}/{uuid.uuid4().hex[:8]}")


def test_path_layer_round_trip(bucket, tmp_path):
    base = _fresh(bucket)
    points = np.arange(40, dtype=np.float32).reshape(10, 4)
    storage.tofile(points, base / "scans" / "a" / "000001.bin")
    storage.write_bytes(base / "scans" / "000000.bin", points[:3].tobytes())
    storage.write_text(base / "notes.txt", "hello\n")
    np.save(tmp_path / "x.npy", points)
    storage.write_bytes(base / "scans" / "b.npy", (tmp_path / "x.npy").read_bytes())

    assert (base / "scans").is_dir() and not (base / "scans").is_file()
    assert (base / "notes.txt").is_file() and (base / "notes.txt").read_text() == "hello\n"
    assert not (base / "nothing").exists()
    assert storage.size(base / "scans" / "000000.bin") == 48
    np.testing.assert_array_equal(storage.fromfile(base / "scans/a/000001.bin", np.float32),
                                  points.reshape(-1))  # fmt: skip
    assert [p.name for p in base.iterdir()] == ["notes.txt", "scans"]
    assert [p.name for p in (base / "scans").glob("*.bin")] == ["000000.bin"]
    assert [str(p) for p in storage.glob(f"{base}/scans/**/*.bin")] == [
        f"{base}/scans/000000.bin", f"{base}/scans/a/000001.bin"]  # fmt: skip
    # the readers: a glob, a folder, each format; a scan's reader and its error lines
    files = point_files.expand_inputs(f"{base}/scans")
    assert [p.name for p in files] == ["000000.bin", "000001.bin", "b.npy"]
    np.testing.assert_array_equal(point_files.read_point_file(files[2]), points)
    np.testing.assert_array_equal(semantic_kitti.read_scan(files[1]), points)
    storage.write_bytes(base / "scans" / "bad.bin", b"x" * 18)
    with pytest.raises(semantic_kitti.DataError, match=r"/scans/bad.bin: truncated .*\(18 bytes"):
        semantic_kitti.read_scan(base / "scans" / "bad.bin")
    with pytest.raises(semantic_kitti.DataError, match=f"{base}/no.bin: scan file not found"):
        semantic_kitti.read_scan(f"{base}/no.bin")
    with storage.local_copy(base / "scans" / "b.npy") as local:
        np.testing.assert_array_equal(np.load(local), points)
    # any bytes come back as written: line breaks and the upload's boundary at the end too
    for tail in (b"\r", b"\n", b"\r\n", b"--"):
        storage.write_bytes(base / "tail", b"\x00ok" + tail)
        assert (base / "tail").read_bytes() == b"\x00ok" + tail, tail
    (base / "notes.txt").unlink()
    assert not (base / "notes.txt").exists()
    # the synthetic generator's bytes are the same in a bucket as on disk
    synthetic.write_dataset(base / "gen", ["00"], [1], seed=3)
    synthetic.write_dataset(tmp_path / "gen", ["00"], [1], seed=3)
    for rel in ("sequences/00/velodyne/000000.bin", "sequences/00/labels/000000.label"):
        assert (base / "gen" / rel).read_bytes() == (tmp_path / "gen" / rel).read_bytes()


def test_a_scan_and_its_labels_cost_one_request_each(bucket, object_stores, monkeypatch):
    """Read as a loader's worker process reads (no listing cached): one GET per file, no
    metadata request before it (that doubled and tripled the requests per scan)."""
    from object_stores import DelayProxy

    server = object_stores[bucket.split("://")[0]]
    base = _fresh(bucket)
    scans = [base / f"{i}.bin" for i in range(2)]
    for scan in scans:
        storage.tofile(np.ones((10, 4), np.float32), scan)
        storage.tofile(np.ones(10, np.uint32), scan.with_suffix(".label"))
    proxy = DelayProxy(server.url, 0.0)
    try:
        for k, v in server.environ().items():  # a new endpoint: a new client, nothing cached
            monkeypatch.setenv(k, v.replace(server.url, proxy.url))
        semantic_kitti.read_scan(scans[0])  # the client's own first requests
        proxy.requests.clear()
        semantic_kitti.read_scan(scans[1])
        semantic_kitti.read_label(scans[1].with_suffix(".label"), 10)
        assert [r.split(" ")[0] for r in proxy.requests] == ["GET", "GET"], proxy.requests
    finally:
        proxy.stop()


def test_local_paths_stay_pathlib(tmp_path):
    # local files take today's path: pathlib and np.fromfile, no fsspec
    assert type(storage.path(str(tmp_path))) is type(tmp_path)
    assert not storage.is_url(tmp_path / "gs:" / "x") and storage.is_url("s3://b/k")


def test_a_cut_short_checkpoint_upload_is_never_restored(bucket):
    remote = _fresh(bucket) / "checkpoints"
    ckpt = checkpoint.Checkpoints(remote, keep=3, async_save=True)
    for step in (1, 2):
        ckpt.save(step, {"w": np.full(3, float(step), np.float32)}, {"pos": step})
    ckpt.close()
    assert checkpoint.complete_steps(remote) == {1, 2}
    # step 2's upload cut short: its marker and one of its objects are missing
    (remote / f"2{checkpoint.COMPLETE_SUFFIX}").unlink()
    next(iter((remote / "2").rglob("*"))).unlink()
    ckpt = checkpoint.Checkpoints(remote, keep=3, async_save=False)
    try:
        assert ckpt.all_steps() == [1]
        state, data, step = ckpt.restore({"w": np.zeros(3, np.float32)})
        assert step == 1 and data == {"pos": 1}
        np.testing.assert_array_equal(state["w"], np.ones(3, np.float32))
        ckpt.save(2, {"w": np.full(3, 5.0, np.float32)}, {"pos": 5})  # saved again: whole
    finally:
        ckpt.close()
    ckpt = checkpoint.Checkpoints(remote, keep=3, async_save=False)
    try:
        state, data, step = ckpt.restore({"w": np.zeros(3, np.float32)})
        assert step == 2 and data == {"pos": 5} and state["w"][0] == 5.0
    finally:
        ckpt.close()
    # a complete step that does not restore (garbled) is set aside in the bucket
    for obj in (remote / "2").rglob("*"):
        obj.write_bytes(b"corrupted")
    ckpt = checkpoint.Checkpoints(remote, keep=3, async_save=False)
    try:
        assert ckpt.restore({"w": np.zeros(3, np.float32)})[2] == 1
    finally:
        ckpt.close()
    assert checkpoint.complete_steps(remote) == {1} and not (remote / "2").exists()
    aside = remote.with_name("checkpoints.unrestorable") / "2"
    assert {o.read_bytes() for o in aside.rglob("*")} == {b"corrupted"}


# ----------------------------------------------------------------------------- errors


def _one_line(err: Exception, *parts: str) -> str:
    import launch

    msg = str(err)
    assert isinstance(err, launch.expected_errors()), (type(err), msg)
    assert "\n" not in msg and all(p in msg for p in parts), msg
    return msg


def test_missing_bucket_and_object_are_one_line(bucket, run_config, tmp_path):
    scheme = bucket.split("://")[0]
    nob = f"{scheme}://no-such-bucket-{uuid.uuid4().hex[:6]}"
    with pytest.raises(storage.StorageError) as e:
        semantic_kitti.read_scan(f"{nob}/sequences/00/velodyne/000000.bin")
    _one_line(e.value, f"{nob}/sequences/00/velodyne/000000.bin", f"bucket {nob} does not exist")
    # a workdir in a missing bucket fails before anything is generated or trained
    with pytest.raises(storage.StorageError) as e:
        train.train_and_evaluate(run_config(tmp_path), f"{nob}/run")
    _one_line(e.value, f"bucket {nob} does not exist")
    with pytest.raises(FileNotFoundError) as e:  # eval of a workdir that is not there
        evaluation.evaluate_workdir(None, f"{bucket}/no-such-run")
    _one_line(e.value, f"{bucket}/no-such-run/config.json", "no config.json")
    c = run_config(f"{bucket}/no-such-dataset")
    with pytest.raises(semantic_kitti.DataError) as e:
        train.train_and_evaluate(c, tmp_path / "run")
    _one_line(e.value, f"{bucket}/no-such-dataset does not exist")
    # --mode=import of a release in a bucket: a missing object, then one that is no
    # PyTorch file, each named by its URL
    from configs import released as released_config
    from rangeformer_jax import released

    rel = released_config.get_config("cenet")
    with pytest.raises(FileNotFoundError) as e:
        released.import_checkpoint(rel, f"{bucket}/no-such-model", tmp_path / "w")
    _one_line(e.value, f"{bucket}/no-such-model: no such checkpoint")
    bad = _fresh(bucket) / "SENet_valid_best"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(pretrained.WeightsError) as e:
        released.import_checkpoint(rel, bad, tmp_path / "w")
    _one_line(e.value, f"{bad}: truncated or not a PyTorch file")


_GCS_DENIED = b'{"error": {"code": 403, "message": "caller does not have storage.objects.get"}}'
_S3_DENIED = b"<Error><Code>AccessDenied</Code><Message>Access Denied</Message></Error>"


class _Denied(http.server.BaseHTTPRequestHandler):
    """Answers every request as a store answers refused credentials."""

    def _deny(self):
        gcs = "/storage/v1/" in self.path or "/download/" in self.path
        body = _GCS_DENIED if gcs else _S3_DENIED
        self.send_response(403)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    do_GET = do_HEAD = do_PUT = do_POST = _deny

    def log_message(self, *args):
        pass


@pytest.mark.parametrize("scheme", ["gs", "s3"])
def test_denied_credentials_and_unreachable_endpoint_are_one_line(scheme, monkeypatch):
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Denied)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    var = "STORAGE_EMULATOR_HOST" if scheme == "gs" else "AWS_ENDPOINT_URL_S3"
    url = f"{scheme}://private/sequences/00/velodyne/000000.bin"
    try:
        monkeypatch.setenv(var, f"http://127.0.0.1:{server.server_port}")
        for key in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"):
            monkeypatch.setenv(key, "refused")
        monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
        with pytest.raises(storage.StorageError) as e:
            semantic_kitti.read_scan(url)
        _one_line(e.value, url, "access denied")
    finally:
        server.shutdown()
        server.server_close()
    closed = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    monkeypatch.setenv(var, closed)
    with pytest.raises(storage.StorageError) as e:
        semantic_kitti.read_scan(url)
    _one_line(e.value, f"{scheme}:// endpoint {closed} unreachable")


def test_launch_prints_a_bucket_error_as_one_line_with_status_2(object_stores, capsys):
    import launch

    nob = f"gs://no-such-bucket-{uuid.uuid4().hex[:6]}"
    launch.parse_flags(["launch.py", "--config=configs/demo.py:test", f"--workdir={nob}/run"])
    try:
        with pytest.raises(SystemExit) as e:
            launch.main([])
    finally:
        launch.FLAGS.unparse_flags()
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"error: {nob}/run: bucket {nob} does not exist", err[-3:]


# ----------------------------------------------------------------------------- a run


@pytest.fixture(scope="module")
def local_outputs(trained_run, tmp_path_factory):
    """Eval and predict (a split; a glob of files) of the session's local trained run."""
    cfg, workdir, result = trained_run
    out = tmp_path_factory.mktemp("local_outputs")
    scans = f"{cfg.data.root}/sequences/01/velodyne/*.bin"
    return _eval_and_predict(workdir, out, scans) + (result,)


def _eval_and_predict(workdir, out, scans) -> tuple:
    ev = evaluation.evaluate_workdir(None, workdir)
    assert predict.predict_workdir(None, workdir, storage.join(out, "split"), split="val") == []
    assert predict.predict_files(None, workdir, scans, storage.join(out, "files")) == []
    return ev, out


def _metrics(workdir) -> list[dict]:
    lines = [json.loads(x) for x in storage.join(workdir, "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in x.items() if k != "scans_per_s"} for x in lines]


def _files(root) -> dict[str, bytes]:
    root = storage.path(root)
    prefix = len(str(root)) + 1
    return {str(p)[prefix:]: p.read_bytes() for p in root.rglob("*") if storage.is_url(p)
            or p.is_file()}  # fmt: skip


@pytest.mark.slow  # trains: out of the fast subset
def test_a_run_in_a_bucket_equals_the_run_on_local_disk(
    bucket, trained_run, local_outputs, synthetic_root, tmp_path
):
    cfg, local_dir, _ = trained_run
    local_ev, local_out, local_result = local_outputs
    base = _fresh(bucket)
    storage.upload_tree(synthetic_root, base / "data")
    c = trained_run_config(base / "data")
    workdir = base / "run"
    if bucket.startswith("gs"):  # interrupted after its first checkpoint, then resumed
        c.train.stop_at_step = 2
        train.train_and_evaluate(c, workdir)
        assert checkpoint.complete_steps(workdir / "checkpoints") == {2}
        c.train.stop_at_step = -1
    result = train.train_and_evaluate(c, workdir)
    assert result == local_result
    # every line of the metrics (but the measured speed), the weights, the final table
    assert _metrics(workdir) == _metrics(local_dir)
    assert checkpoint.complete_steps(workdir / "checkpoints") == {2, 4}
    a, _, sa = checkpoint.restore_variables(local_dir, "latest")
    b, _, sb = checkpoint.restore_variables(workdir, "latest")
    assert sa == sb == 4
    chex.assert_trees_all_equal(a, b)
    # model.init_from a bucket's workdir loads its best checkpoint, as from local disk
    best, _, step = checkpoint.restore_variables(local_dir, "best")
    loaded, report = pretrained.load_variables(workdir, c.model, best)
    chex.assert_trees_all_equal(loaded, jax.device_get(best))
    assert f"init_from {workdir} (workdir, step {step})" in report
    for name in ("final_metrics.json", "final_metrics.txt"):
        assert (workdir / name).read_bytes() == (local_dir / name).read_bytes()
    assert [p.name for p in (workdir / "tensorboard").iterdir()]
    # eval and predict read the bucket's workdir and data, and write to the bucket
    ev, out = _eval_and_predict(workdir, base / "out", f"{base}/data/sequences/01/velodyne/*.bin")
    assert ev == local_ev
    # the files eval wrote: the local eval's result (other tests add to the local eval/)
    evals = _files(workdir / "eval")
    assert sorted(evals) == [f"{ev['settings']['split']}_knn.{x}" for x in ("json", "txt")]
    for name, data in evals.items():
        want = json.dumps(local_ev, indent=2) if name.endswith("json") else local_ev["table"]
        assert data.decode() == want + "\n", name
    # exports to the bucket: the forward and the whole scan path, read back from it
    fwd = export.load_exported(export.export_workdir(workdir, base / "deploy", "stablehlo"))
    images = export.check_images(fwd.input_shape)
    local_fwd = export.load_exported(export.export_workdir(local_dir, tmp_path, "stablehlo"))
    np.testing.assert_array_equal(fwd(images)["logits"], local_fwd(images)["logits"])
    scan_url = export.export_scan(
        inference.Predictor.from_workdir(workdir), base / "deploy", "stablehlo_scan"
    )
    assert json.loads((base / "deploy" / "scan.jaxexport.json").read_text())["bucket"] == 16384
    scan = synthetic_root / "sequences" / "01" / "velodyne" / "000000.bin"
    pts = semantic_kitti.read_scan(scan)[:12000]  # within the workdir's bucket of 16384
    labels = export.load_exported(scan_url)(pts)
    np.testing.assert_array_equal(labels, inference.Predictor.from_workdir(local_dir)(pts))
    ours, theirs = _files(out), _files(local_out)
    assert sorted(ours) == sorted(theirs) and any(k.endswith(".label") for k in ours)
    for name, data in ours.items():
        if name.endswith("settings.json"):  # the input's name differs: the rest must not
            a_set, b_set = json.loads(data), json.loads(theirs[name])
            a_set.pop("input", None), b_set.pop("input", None)
            assert a_set == b_set, name
        else:
            assert data == theirs[name], name


def test_robustness_reads_a_released_layout_in_a_bucket(bucket, trained_run, tmp_path):
    """A released SemanticKITTI-C layout (one corruption, the val scans as its three
    severities) scores the same from a bucket as from local disk; a baseline JSON and the
    corruption pictures go through the bucket too."""
    from rangeformer_jax import corruption_viz, robustness

    cfg, workdir, _ = trained_run
    src = pathlib.Path(cfg.data.root) / "sequences" / "01"
    local = tmp_path / "kitti_c"
    for sev in ("light", "moderate", "heavy"):
        for kind in ("velodyne", "labels"):
            shutil.copytree(src / kind, local / "beam_missing" / sev / kind)
    url = _fresh(bucket) / "kitti_c"
    storage.upload_tree(local, url)
    predictor = inference.Predictor.from_workdir(workdir)
    kw = dict(max_scans=1, corruption_names=("beam_missing",), progress=False)
    here = robustness.evaluate_robustness(predictor, cfg.data, "val", root=local, **kw)
    there = robustness.evaluate_robustness(predictor, cfg.data, "val", root=url, **kw)
    assert there["corruptions"] == here["corruptions"] and here["corruptions"]["beam_missing"]
    result = url.parent / "robustness.json"
    result.write_text(json.dumps(here))
    name, scores = robustness.load_baseline(str(result), "kitti")
    assert name == str(result) and scores["clean"] == here["clean_miou"]
    assert scores["beam_missing"] == here["corruptions"]["beam_missing"]["miou"]
    if bucket.startswith("gs"):  # the same path layer for both: one picture is enough
        png = corruption_viz.dataset_figure(cfg.data, "val", url.parent / "viz")
        assert str(png).startswith(bucket) and png.stat().st_size > 10000


# ----------------------------------------------------------------------------- bad files


def _spoil(root) -> tuple[str, str]:
    """A truncated scan and a label file one label short in the training split (00)."""
    scan = storage.join(root, "sequences", "00", "velodyne", "000001.bin")
    label = storage.join(root, "sequences", "00", "labels", "000002.label")
    storage.write_bytes(scan, scan.read_bytes()[:-6])
    storage.write_bytes(label, label.read_bytes()[:-4])
    return str(scan), str(label)


def _check_skipped_in_metrics(c, workdir) -> None:
    """With data.on_bad_scan=skip the run starts without them and its metrics say so."""
    c.data.on_bad_scan = "skip"
    run = train.setup(c, workdir)  # the step is not run: nothing compiles for it
    try:
        (line,) = [m for m in _metrics(workdir) if m["split"] == "data"]
        assert (line["step"], line["skipped_scans"], line["train_scans"]) == (0, 2, 1)
    finally:
        run.close()


def _check_bad_scans(root, run_config) -> None:
    from rangeformer_jax.data import pipeline

    scan, label = _spoil(root)
    c = run_config(root)
    with pytest.raises(semantic_kitti.DataError) as e:
        pipeline.train_records(c.data)
    msg = _one_line(e.value, "2 of 3 training scans are bad", f"{scan}: truncated or not a "
                    "4-float point file (", "bytes is not a multiple of 16)",
                    f"{label}: ", "labels for a scan of", "on_bad_scan=skip")  # fmt: skip
    c.data.on_bad_scan = "skip"
    records, skipped = pipeline.train_records(c.data)
    assert [str(r.scan_path) for r in records] == [scan.replace("000001", "000000")]
    assert len(skipped) == 2 and skipped[0] in msg


def test_bad_training_files_are_found_before_step_1(synthetic_root, run_config, tmp_path):
    import shutil

    root = tmp_path / "data"
    shutil.copytree(synthetic_root, root)
    _check_bad_scans(root, run_config)
    c = run_config(root)
    with pytest.raises(semantic_kitti.DataError, match="2 of 3 training scans are bad"):
        train.setup(c, tmp_path / "stopped")
    assert not (tmp_path / "stopped" / "metrics.jsonl").exists()  # before anything ran
    _check_skipped_in_metrics(c, tmp_path / "skipping")


def test_bad_training_files_in_a_bucket_are_found_before_step_1(bucket, synthetic_root, run_config):
    root = _fresh(bucket) / "data"
    storage.upload_tree(synthetic_root, root)
    _check_bad_scans(root, run_config)
    _check_skipped_in_metrics(run_config(root), root.parent / "skipping")
