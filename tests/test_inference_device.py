"""The device path (inference_device: points to labels as one jitted program) against the
numpy path (inference.Predictor's host stages), label for label.

The trained network of the session (conftest.trained_run: FIDNet's test variant at 16x64,
RangePost 2 x STR 2 views) labels the three real KITTI scans, a synthetic scan and an edge
scan (duplicate points: equal depths in one pixel; NaN, infinite intensity, the origin,
signed zeros, points above the field of view). Rows by ring run the real nuScenes scan through a
one-hot "oracle" model (the class of a pixel from its channels), which both paths call
through the same `model.apply`, so the stitching is tested without a second network.
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import panoptic_rangeformer

from configs import nuscenes as nuscenes_config
from rangeformer_jax import export, inference
from rangeformer_jax import inference_device as device
from rangeformer_jax.data import datasets, pipeline
from rangeformer_jax.data import nuscenes as nu
from rangeformer_jax.data import semantic_kitti as sk

# The session's trained run is built once: its modules share a worker (--dist loadgroup).
pytestmark = pytest.mark.xdist_group("trained_run")

BUCKET = 131072  # every scan here in one point bucket: one compile per program


@pytest.fixture(scope="module", autouse=True)
def optimized():
    """XLA's full optimisations, as a user's program compiles (conftest turns most off for
    compile time): its algebraic rewrites are what could make the paths differ."""
    jax.config.update("jax_disable_most_optimizations", False)
    yield
    jax.config.update("jax_disable_most_optimizations", True)


@pytest.fixture(scope="module")
def predictor(trained_run):
    _, workdir, _ = trained_run
    return inference.Predictor.from_workdir(workdir, fit_check="off", point_bucket=BUCKET)


def _edge_scan(points: np.ndarray) -> np.ndarray:
    """`points` with the projection's hard cases appended: exact duplicates (equal depths
    in one pixel: the lowest index wins), NaN, infinite intensity, the origin, x = -0.0
    (atan2's signed zero), straight up (clamped into row 0)."""
    special = np.array(
        [[np.nan, 1, 1, 0.5], [3, 4, 0, np.inf], [0, 0, 0, 0.2], [-0.0, 0.0, 1.0, 0.3],
         [-0.0, 5.0, 0.0, 0.3], [0.0, 0.0, 40.0, 0.1], [2.0, -0.0, -30.0, 0.1]],
        np.float32,
    )  # fmt: skip
    return np.concatenate([points[:4000], points[:500], special, points[4000:6000]])


@pytest.fixture(scope="module")
def scans(kitti_scans, synthetic_root):
    syn = sk.read_scan(synthetic_root / "sequences" / "01" / "velodyne" / "000000.bin")
    return [s[0] for s in kitti_scans] + [syn, _edge_scan(syn)]


def test_projection_equals_eval_record(predictor, scans, nuscenes_scan_path):
    """`inference_device.project` builds `pipeline.eval_record`'s arrays bit for bit, rows
    by elevation (KITTI, edge scan: RangePost 3 x STR 2) and by ring (nuScenes, 32 rows)."""
    kitti_data = predictor.data_config(BUCKET, predictor.defaults)
    nus = nuscenes_config.get_config("variant=test").data
    nus.width, nus.n_max = 64, 40960
    raw = nu.read_scan(nuscenes_scan_path)
    cases = [
        (kitti_data, scans[0], None), (kitti_data, scans[-1], None),
        (nus, raw[:, :4], raw[:, 4].astype(np.int32)),
    ]  # fmt: skip
    for data, pts, ring in cases:
        spec = _spec(data, ring is not None, num_sub=3, str_views=2)
        rec = pipeline.eval_record(pts, None, data, num_sub=3, str_views=2, ring=ring)
        padded, rg = device.pad_inputs(pts, ring, int(data.n_max))
        out = jax.jit(device.project, static_argnums=3)(padded, np.int32(len(pts)), rg, spec)
        out = jax.device_get(out)
        for key in ("range_image", "range", "proj_idx", "point_view", "point_v", "point_u",
                    "point_range"):  # fmt: skip
            np.testing.assert_array_equal(out[key], getattr(rec, key), err_msg=key)
        np.testing.assert_array_equal(out["winner"], _winners(rec))
    # the edge scan's duplicates lost to their originals (lowest index on equal depth)
    one = pipeline.eval_record(scans[-1], None, kitti_data, num_sub=1, str_views=1)
    assert _winners(one)[:500].any() and not _winners(one)[4000:4500].any()


def _winners(rec) -> np.ndarray:
    winner = np.zeros(rec.point_view.shape[0], bool)
    winner[rec.proj_idx[rec.proj_idx >= 0]] = True
    return winner


def _spec(data, by_ring: bool, **kw) -> device.Spec:
    mean, std = datasets.normalization(data)
    return device.Spec(
        height=int(data.height), width=int(data.width), fov_up=float(data.fov_up),
        fov_down=float(data.fov_down), rows_by_ring=by_ring, mean=tuple(map(float, mean)),
        std=tuple(map(float, std)), num_classes=20, **kw,
    )  # fmt: skip


@pytest.mark.parametrize(
    "options,network",
    [(dict(postprocess="knn"), "trained"), (dict(postprocess="nla"), "oracle"),
     (dict(postprocess="knn", knn_rule="peer"), "oracle")],
    ids=["knn", "nla", "knn-peer"],
)  # fmt: skip
def test_device_labels_equal_numpy(predictor, scans, options, network):
    """The trained network with kNN; NLA and the peers' kNN rule through the oracle (the
    post-processing is what differs; a program with the network compiles for long)."""
    if network == "oracle":
        predictor = inference.Predictor(
            _OracleModel(20), {}, {}, predictor.config, fit_check="off", point_bucket=BUCKET
        )
    for pts in scans:
        np.testing.assert_array_equal(predictor(pts, path="device", **options),
                                      predictor(pts, **options))  # fmt: skip
    assert predictor.device_program(predictor.options(**options))._cache_size() == 1


def test_device_tta_votes_equal_numpy(predictor, scans):
    """Three TTA votes (kNN's hard votes mixed with softmax votes): the vote-averaged
    probabilities within float32 rounding (XLA's exp is not libm's), the labels equal."""
    opts = dict(tta_votes=3, postprocess="knn")
    for pts in (scans[0], scans[-1]):
        p_np = predictor.predict_proba(pts, **opts)
        p_dev = predictor.predict_proba(pts, path="device", **opts)
        np.testing.assert_allclose(p_dev, p_np, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(predictor(pts, path="device", **opts), predictor(pts, **opts))


def test_stream_yields_each_scans_device_labels(predictor, scans):
    order = [scans[1], scans[-1], scans[0]]
    streamed = list(predictor.stream(iter(order)))
    assert len(streamed) == 3
    for pts, lab in zip(order, streamed, strict=True):
        np.testing.assert_array_equal(lab, predictor(pts))
    # a bad scan stops the stream with an error naming it; the scans before it came out
    out = []
    with pytest.raises(ValueError, match="points must have shape"):
        for lab in predictor.stream([scans[1], scans[1][:, :3]]):
            out.append(lab)
    assert len(out) == 1


def test_the_exported_scan_program_labels_as_the_predictor(predictor, scans, trained_run, tmp_path):
    """The whole path serialized (`export.export_scan_program`: points in, labels out, a
    bucket of 8192 points) and reloaded labels the edge scan as the numpy path does; a scan
    over its bucket is refused by name; the workdir's settings give the config's bucket."""
    opts = dict(postprocess="knn", point_bucket=8192)
    path = export.export_scan_program(predictor, tmp_path / "scan.jaxexport", 7000, **opts)
    meta = json.loads(pathlib.Path(f"{path}.json").read_text())
    assert meta["bucket"] == 8192 and meta["inputs"]["points"] == [8192, 4]
    assert meta["settings"]["postprocess"] == "knn" and meta["rows"] == "elevation"
    scan = export.load_exported(path)
    edge = scans[-1]
    np.testing.assert_array_equal(scan(edge), predictor(edge, **opts))
    with pytest.raises(ValueError, match="bucket of 8192"):
        scan(np.zeros((8193, 4), np.float32))
    whole = inference.Predictor.from_workdir(trained_run[1])
    out = export.export_scan(whole, tmp_path / "w", "stablehlo_scan", num_points=10)
    assert out.name == "scan.jaxexport"
    assert export.describe(out).startswith("jax.export scan program: up to 16384 points")


def test_the_scan_path_in_onnx_labels_as_the_predictor(predictor, scans, tmp_path):
    """The whole path as ONNX (`export.export_scan_onnx`) in onnxruntime: the edge scan
    (NaN, duplicates, the origin, signed zeros) gets the numpy path's labels."""
    pytest.importorskip("jax2onnx", reason="the onnx extra is not installed")
    opts = dict(postprocess="knn", point_bucket=8192)
    # (the export's own onnxruntime check: test_onnx's export-mode test)
    path = export.export_scan_onnx(predictor, tmp_path / "scan.onnx", 7000, check=False, **opts)
    meta = json.loads(pathlib.Path(f"{path}.json").read_text())
    assert meta["opset"] == export.SCAN_ONNX_OPSET and "check" not in meta
    edge = scans[-1]
    pts, ring = device.pad_inputs(edge, None, 8192)
    feed = {"points": pts, "n": np.asarray(len(edge), np.int32), "ring": ring}
    got = export.onnx_session(path).run(["labels"], feed)[0][: len(edge)]
    np.testing.assert_array_equal(got, predictor(edge, **opts))
    assert export.describe(path).startswith("ONNX opset 18 scan program: up to 8192 points")


def test_panoptic_grouping_on_the_device_equals_numpy(predictor, scans):
    """A panoptic RangeFormer (test variant, random weights, a heatmap bias of 1 so that
    every view offers its top 100 candidates to the merge) on the real scans and the edge
    scan: the device program's instances and labels are the numpy path's."""
    c = predictor.config.copy_and_resolve_references()
    c.model.variant, c.model.dtype = "test", "float32"
    model, params, stats = panoptic_rangeformer(c)
    pan = inference.Predictor(model, params, stats, c, fit_check="off", point_bucket=BUCKET)
    for pts in (scans[0], scans[2], scans[-1]):
        want, got = pan.predict(pts), pan.predict(pts, path="device")
        assert want.instance.max() > 5  # instances formed, of several centres
        np.testing.assert_array_equal(got.instance, want.instance)
        np.testing.assert_array_equal(got.labels, want.labels)


def test_device_path_refuses_what_it_does_not_do(predictor, scans):
    pts = scans[1]
    with pytest.raises(ValueError, match="ground truth"):
        predictor.predict(pts, semantic=np.zeros(len(pts), np.int32), path="device")
    with pytest.raises(ValueError, match="no panoptic head"):
        predictor.predict(pts, group_instances=True, path="device")
    with pytest.raises(ValueError, match="xla backend"):
        predictor(pts, path="device", backend="onnxruntime")
    with pytest.raises(ValueError, match="path='gpu'"):
        predictor(pts, path="gpu")


class _OracleModel:
    """One-hot logits from a pixel's own channels (occupied pixels: a class from its
    normalised x and depth; empty: class 1), as a flax module's `apply` is called."""

    def __init__(self, num_classes: int):
        self.num_classes = num_classes

    def apply(self, variables, images, train=False):
        cls = 1 + jnp.floor(jnp.abs(images[..., 0]) * 7 + jnp.abs(images[..., 3]) * 5)
        cls = jnp.where(images[..., 5] > 0, cls.astype(jnp.int32) % (self.num_classes - 1), 0)
        return {"logits": jax.nn.one_hot(cls + 1, self.num_classes) * 10.0}

    def clone(self, **_):
        return self


def test_rows_by_ring_nuscenes_equal_numpy(nuscenes_scan_path):
    cfg = nuscenes_config.get_config("variant=test")
    cfg.data.width = 64
    raw = nu.read_scan(nuscenes_scan_path)
    pts, ring = raw[:, :4] / np.array([1, 1, 1, 255], np.float32), raw[:, 4].astype(np.int32)
    pred = inference.Predictor(
        _OracleModel(17), {}, {}, cfg, num_sub=2, str_views=2, fit_check="off",
        point_bucket=40960, tta_votes=1,
    )  # fmt: skip
    assert pred.rows == "ring"
    for post in ("knn", "nla"):
        dev = pred(pts, ring=ring, path="device", postprocess=post)
        np.testing.assert_array_equal(dev, pred(pts, ring=ring, postprocess=post))
    assert len(np.unique(dev)) > 5  # the oracle's classes do vary over the scan
