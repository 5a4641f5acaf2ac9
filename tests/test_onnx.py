"""The CPU inference backends and the deployment export: ONNX (rangeformer_jax/export.py)
run in onnxruntime on real scans, for every network; the plain forms it traces compute the
default forward; the Predictor's onnxruntime backend; `launch.py --mode=export`; XLA's CPU
library fusions (models/options.py CPU_FUSIONS) keep the forward's outputs.

Cheap by construction: the `test` variants at 32x64, two real SemanticKITTI scans
projected at that size. The tests that need the `onnx` extra skip, saying so, without it.
"""

from __future__ import annotations

import json
import re
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rangeformer_jax import checkpoint, export, inference, models
from rangeformer_jax.models import numerics, options

# One worker imports jax2onnx's plugins (its slowest part) once for all of them.
pytestmark = pytest.mark.xdist_group("onnx")

H, W = 32, 64
NETWORKS = ("rangeformer", "fidnet", "cenet")


def _needs_onnx():
    why = export.onnx_missing()
    if why is not None:
        pytest.skip(f"the onnx extra is not installed: {why}")


def _config(network: str):
    """configs/kitti.py's `test` variant of `network` at H x W, on the shared sample."""
    from configs import kitti

    c = kitti.get_config(f"network={network},variant=test,sample=True")
    c.data.height, c.data.width, c.data.str_views = H, W, 1
    c.model.dtype = "float32"  # cpu_auto would be bfloat16_matmul on some hosts
    c.inference.num_sub, c.inference.tta_votes, c.inference.fit_check = 1, 1, "off"
    return c


def _variables(model, seed: int = 0) -> dict:
    """Random parameters and BatchNorm statistics away from their initial 0 / 1, so that
    the eval-mode normalisations are exercised."""
    v = models.init_variables(model, jax.random.PRNGKey(seed), jax.random.PRNGKey(1), (1, H, W, 6))
    rng = np.random.default_rng(seed)

    def stat(path, a):
        if path[-1].key == "var":
            return jnp.asarray(rng.uniform(0.5, 1.5, a.shape), a.dtype)
        return jnp.asarray(0.1 * rng.standard_normal(a.shape), a.dtype)

    return {
        "params": v["params"],
        "batch_stats": jax.tree_util.tree_map_with_path(stat, v["batch_stats"]),
    }


@pytest.fixture(scope="module")
def real_images(kitti_scans):
    """[2, H, W, 6] range images of two real scans (as the Predictor rasterizes and
    normalises them: configs/kitti.py's statistics)."""
    cfg = _config("rangeformer")
    model = models.build(cfg.model)
    pred = inference.Predictor(model, None, None, cfg)
    recs = [pred.rasterize(pts, pred.options())[0] for pts, _, _ in kitti_scans[:2]]
    images = np.concatenate([np.asarray(r.range_image, np.float32) for r in recs])
    assert images.shape == (2, H, W, 6) and images[..., 5].mean() > 0.5  # mostly occupied
    return images


def test_plain_forms_compute_the_default_forward(real_images):
    """The forms the export traces (numerics.plain_forms) give the default forward's
    outputs, and they are other forms: no per-platform choice, grouped convolutions."""
    cfg = _config("rangeformer")
    cfg.model.panoptic = True
    model = models.build(cfg.model)
    v = _variables(model)
    fn = lambda images: model.apply(v, images, train=False)  # noqa: E731
    want = jax.jit(fn)(real_images)
    default = str(jax.make_jaxpr(fn)(real_images))
    with numerics.plain_forms():  # new functions: traced inside the block, not cached
        got = jax.jit(lambda images: fn(images))(real_images)
        plain = str(jax.make_jaxpr(lambda images: fn(images))(real_images))
    assert "platform_index" in default and "platform_index" not in plain
    groups = lambda jaxpr: {int(g) for g in re.findall(r"feature_group_count=(\d+)", jaxpr)}  # noqa: E731
    assert groups(default) == {1} and max(groups(plain)) > 1  # the depthwise convs
    for k in ("logits", "heatmap", "offset"):
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(want[k]), rtol=1e-5, atol=1e-5)
    assert not numerics.plain_forms_active()


@pytest.mark.slow  # trains or compiles a real-size program: out of the fast subset
def test_cpu_fusion_settings_keep_the_forward_within_1e_5(real_images):
    """The XLA CPU library fusions (compiled with XLA's optimisations, which the tests
    otherwise turn off): outputs within 1e-5 of XLA's own choice on real scans, and the
    YNNPACK setting does compile another program. oneDNN's is not compiled here: on CPUs
    without AVX-512 XLA dies with SIGILL compiling it (models/options.py)."""
    cfg = _config("rangeformer")
    model = models.build(cfg.model)
    v = _variables(model)
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        runs = {}
        for name in ("xla", "xnnpack", "ynnpack"):
            forward = models.make_forward(model, name)
            compiled = forward.lower(v["params"], v["batch_stats"], real_images).compile()
            fusions = len(re.findall(r'"kind":"__(?:xnn|ynn)_fusion"', compiled.as_text()))
            out = compiled(v["params"], v["batch_stats"], real_images)["logits"]
            runs[name] = (fusions, {"logits": jax.device_get(out)})
    finally:
        jax.config.update("jax_disable_most_optimizations", True)
    assert runs["ynnpack"][0] > runs["xla"][0]
    for name, (_, out) in runs.items():
        assert export.onnx_difference(out, runs["xla"][1]) <= 1e-5, name
    assert set(options.CPU_FUSIONS) >= set(runs) and options.CPU_FUSION_DEFAULT in runs


@pytest.mark.slow  # trains or compiles a real-size program: out of the fast subset
@pytest.mark.parametrize("network", NETWORKS)
def test_onnx_export_runs_in_onnxruntime_on_real_scans(network, real_images, tmp_path):
    _needs_onnx()
    import onnx

    cfg = _config(network)
    cfg.model.panoptic = network == "rangeformer"
    model = models.build(cfg.model)
    v = _variables(model)
    path = export.export_onnx(
        model, v["params"], v["batch_stats"], (H, W, 6), tmp_path / "m.onnx",
        class_names=["c"] * 20, data_config=cfg.data,
    )  # fmt: skip
    proto = onnx.load(str(path))
    assert {o.domain: o.version for o in proto.opset_import}[""] == export.ONNX_OPSET
    ops = {n.op_type for n in proto.graph.node}
    assert "Loop" not in ops and "Conv" in ops
    if network == "rangeformer":
        assert "Softmax" in ops  # the attention, unchunked
    (inp,) = proto.graph.input
    assert inp.name == "images" and inp.type.tensor_type.shape.dim[0].dim_param == "B"
    meta = json.loads((tmp_path / "m.onnx.json").read_text())
    names = list(export.output_names(model))
    assert meta["opset"] == export.ONNX_OPSET and meta["input_shape"] == ["B", H, W, 6]
    assert list(meta["outputs"]) == names and meta["outputs"]["logits"] == ["B", H, W, 20]
    assert meta["check"]["max_difference"] <= export.ONNX_TOLERANCE
    assert meta["preprocessing"]["height"] == H and meta["ignore_class_id"] == 0

    # The file alone, in onnxruntime, on real scans: batch 2 and batch 1 (dynamic axis).
    session = export.onnx_session(path)
    forward = models.make_forward(model)
    for images in (real_images, real_images[1:]):
        got = export.run_onnx(session, images)
        want = jax.device_get(forward(v["params"], v["batch_stats"], images))
        assert set(got) == set(names) and got["logits"].shape == (len(images), H, W, 20)
        assert export.onnx_difference(got, want) <= export.ONNX_TOLERANCE
    assert not np.allclose(got["logits"][0], export.run_onnx(session, real_images)["logits"][0])


def test_predictor_onnxruntime_backend_labels_as_the_xla_one(kitti_scans):
    _needs_onnx()
    cfg = _config("cenet")  # the backend is the same for every network; CENet converts fast
    cfg.inference.num_sub, cfg.inference.postprocess = 2, "knn"
    model = models.build(cfg.model)
    v = _variables(model, seed=3)
    pred = inference.Predictor(model, v["params"], v["batch_stats"], cfg)
    pts = kitti_scans[2][0]
    ours = pred.predict(pts)
    ort = pred.predict(pts, backend="onnxruntime")
    assert export.onnx_difference(ort.outputs, ours.outputs) <= export.ONNX_TOLERANCE
    # Labels are the argmax of logits within 1e-4: equal but for near ties.
    assert np.mean(ort.labels == ours.labels) > 0.9999
    assert pred.options(backend="onnxruntime").settings()["backend"] == "onnxruntime"
    with pytest.raises(ValueError, match="onnxruntime backend runs float32"):
        pred.predict(pts, backend="onnxruntime", dtype="bfloat16")
    with pytest.raises(ValueError, match="backend='trt'"):
        pred.predict(pts, backend="trt")


def test_export_mode_writes_checked_onnx_and_stablehlo_files(real_images, tmp_path, capsys):
    _needs_onnx()
    import launch

    cfg = _config("fidnet")
    v = _variables(models.build(cfg.model))
    workdir = tmp_path / "work"
    checkpoint.write_workdir(workdir, v, cfg)  # as --mode=import writes one
    out = tmp_path / "out"
    args = dict(mode="export", workdir=str(workdir), output_dir=str(out), batch=None, opset=None,
                points=None)  # fmt: skip
    assert launch.run(types.SimpleNamespace(format="onnx", **args)) == 0
    assert "ONNX opset 17, input images Bx32x64x6" in capsys.readouterr().out
    meta = json.loads((out / "model.onnx.json").read_text())
    assert meta["class_names"][1] == "car" and meta["preprocessing"]["width"] == W
    assert launch.run(types.SimpleNamespace(format="stablehlo", **{**args, "batch": 2})) == 0
    hlo = export.load_exported(out / "model.jaxexport")(real_images)["logits"]
    ort = export.run_onnx(export.onnx_session(out / "model.onnx"), real_images)
    assert export.onnx_difference(ort, {"logits": hlo}) <= export.ONNX_TOLERANCE
    # the whole scan path, points to labels, checked in onnxruntime by the command
    assert launch.run(types.SimpleNamespace(format="onnx_scan", **{**args, "points": 3000})) == 0
    assert "ONNX opset 18 scan program: up to 16384 points" in capsys.readouterr().out
    assert json.loads((out / "scan.onnx.json").read_text())["check"]["mismatch"] <= 1e-3
    with pytest.raises(ValueError, match="export format 'tflite'"):
        export.export_workdir(workdir, out, "tflite")
