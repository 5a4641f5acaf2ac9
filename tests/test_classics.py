"""RangeNet++ (DarkNet21 / 53), SqueezeSeg / V2 (with the CRF) and SalsaNext
(models/rangenet.py, squeezeseg.py, salsanext.py) against their PyTorch originals.

The originals are lidar-bonnetal's ``Segmentator`` (built from its arch configs: backbone,
decoder, head, CRF) and SalsaNext's ``SalsaNext``, loaded unmodified from
``../shared/reference/peers`` at test time (``benchmarks/classics_parity.py``: how their
``imp.load_source`` / ``booger`` imports are served); skipped with a reason when absent or
without torch. Each is built with random weights, its BatchNorm calibrated on real-scan
crops, its ``state_dict`` converted with ``convert.convert_classic``, and our outputs
compared with theirs on 16 x 128 crops of two shared scans (their 5 input channels,
normalised with their arch configs' statistics): eval mode, then train mode (batch
statistics, dropout 0 on both sides) with the updated running statistics.

Their side computes in float64 (their float32 rounding set aside), ours in float32 as it
runs (SalsaNext in float64 too: in float32 its probabilities differ from theirs by up to
1.6e-5, float32 rounding that its BatchNorms after activations amplify; in float64 by
1.6e-6, the float32 cast of our logits). Measured in float32, max |probabilities|:
DarkNet53 2.5e-6, SqueezeSeg 3e-8, SqueezeSegV2 + CRF 2e-8, eval and train mode alike.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rangeformer_jax import models
from rangeformer_jax.models import convert, rangenet, salsanext, squeezeseg

K = 20
# name: (our module, variant, overrides)
CASES = {
    "darknet21": (rangenet, "darknet21", {}),
    "darknet53": (rangenet, "darknet53", {}),
    "squeezeseg": (squeezeseg, "squeezeseg", {}),
    "squeezesegV2_crf": (squeezeseg, "squeezesegV2", {"crf": True}),
    "salsanext": (salsanext, "base", {}),
}
# Parameters with the peers' 5 inputs and 20 classes (asserted equal to the originals'
# below; theirs count the CRF's 5 setting scalars too). The papers: RangeNet21 25M,
# RangeNet53 50M, SqueezeSeg 1M, SalsaNext 6.7M.
PARAMS = {
    "darknet21": 24_712_980,
    "darknet53": 50_377_364,
    "squeezeseg": 915_540,
    "squeezesegV2": 928_464,
    "squeezesegV2_crf": 928_464 + K * K + K,
    "salsanext": 6_711_572,
}
CROP = (slice(0, 2), slice(8, 24), slice(64, 192))  # 2 scans x 16 x 128


@pytest.fixture(scope="module")
def harness():
    pytest.importorskip("torch", reason="the parity extra (torch) is not installed")
    from benchmarks import classics_parity

    for tree in classics_parity.TREES.values():
        if not tree.is_dir():
            pytest.skip(f"reference tree {tree} not found (../shared/reference/peers absent)")
    return classics_parity


@pytest.fixture(scope="module")
def crops(harness, kitti_root):
    return harness.real_crops(kitti_root)[CROP]


def _ours(name, dtype=jnp.float32, **extra):
    module, variant, overrides = CASES[name]
    drop = {"dropout": 0.0, **({} if module is salsanext else {"head_dropout": 0.0})}
    model = module.get_model(variant, K, dtype, peer_input=True, param_dtype=dtype,
                             **overrides, **drop, **extra)  # fmt: skip
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, 16, 128, 6))))
    return model, shapes


def _rel(a, b) -> float:
    return float(np.abs(np.asarray(a, np.float64) - b).max() / max(np.abs(b).max(), 1e-12))


# Computed in float64 on our side too: float32's rounding alone exceeds the bound there.
F64 = {"salsanext"}
# DarkNet21 is DarkNet53 with fewer blocks of the same layers: the smallest crop its output
# stride takes (width 32; 2 x 8 x 32), its compile the cost.
SMALLER = {"darknet21": (slice(None), slice(4, 12), slice(48, 80))}


@pytest.mark.parity
@pytest.mark.parametrize("name", list(CASES))
def test_parity_with_original(harness, crops, name):
    """Eval then train mode (batch statistics; the running statistics they leave) on the
    same variables."""
    import torch

    crops = crops[SMALLER.get(name, slice(None))]
    net = harness.original(name, crops).double()
    assert sum(p.numel() for p in net.parameters()) - 5 * name.endswith("crf") == PARAMS[name]
    args = [a.double() if a.is_floating_point() else a for a in harness.their_args(name, crops)]
    dtype = jnp.float64 if name in F64 else jnp.float32
    worst = {}
    with jax.enable_x64(name in F64):
        model, shapes = _ours(name, dtype)
        assert models.fidnet.count_params(shapes["params"]) == PARAMS[name]
        variables, report = convert.convert_classic(net.state_dict(), shapes, strict=True)
        assert not report.mismatched and not report.unexpected and not report.missing
        x = jnp.asarray(crops, dtype)
        for train in (False, True):
            net.train(train)
            with torch.no_grad():
                want = net(*args).numpy().transpose(0, 2, 3, 1)
            if train:
                fwd = jax.jit(lambda v, x: model.apply(v, x, train=True, mutable=["batch_stats"]))
                out, upd = fwd(variables, x)
                theirs, _ = convert.convert_classic(net.state_dict(), shapes)
                stats = jax.tree.map(
                    _rel, upd.get("batch_stats", {}), theirs.get("batch_stats", {})
                )
                worst["running stats (rel)"] = max(jax.tree.leaves(stats), default=0.0)
            else:
                out = jax.jit(model.apply)(variables, x)
            got = np.asarray(jax.nn.softmax(out["logits"], -1), np.float64)
            assert got.shape == want.shape == (*crops.shape[:3], K)
            worst[f"probs train={train}"] = float(np.abs(got - want).max())
    print(name, {k: f"{v:.1e}" for k, v in worst.items()})
    assert max(worst.values()) <= 1e-5, worst
    # not a trivial agreement: the classes vary across the crop
    assert len(np.unique(want.argmax(-1))) > 2


def test_param_counts_pinned():
    for name in ("darknet21", "squeezeseg", "salsanext"):
        _, shapes = _ours(name)
        assert rangenet.count_params(shapes["params"]) == PARAMS[name]
    # our 6 input channels instead of the peers' 5: the first convs grow by 1 input each
    model = rangenet.get_model("darknet21", K)
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, 8, 32, 6))))
    assert rangenet.count_params(shapes["params"]) == PARAMS["darknet21"] + 32 * 9


def test_registry_train_mode_and_errors():
    """Built by name from a `model` group; in training Dropout2d is active (the rng
    "dropout"); wrong inputs fail with the size rule."""
    for name, variant in (("rangenet", "darknet21"), ("squeezeseg", "squeezesegV2"),
                          ("salsanext", "base")):  # fmt: skip
        cfg = {"name": name, "variant": variant, "num_classes": K, "dtype": "float32"}
        models.check_model_config(cfg)
        assert models.build(cfg, axis_name="data").axis_name == "data"
        with pytest.raises(ValueError, match="its own"):
            models.build({**cfg, "activation": "hardswish"})
        with pytest.raises(ValueError, match="variant"):
            models.check_model_config({**cfg, "variant": "base2"})
    # SqueezeSeg (no BatchNorm: the cheapest compile); BatchNorm in training is compared
    # with the originals' running statistics in test_parity_with_original
    model = squeezeseg.get_model("squeezeseg", K, dropout=0.5)
    x = jax.random.normal(jax.random.key(0), (2, 8, 32, 6))
    variables = jax.jit(model.init)(jax.random.key(1), x)
    train = jax.jit(lambda v, x, r: model.apply(v, x, train=True, rngs={"dropout": r}))
    a, b = train(variables, x, jax.random.key(2)), train(variables, x, jax.random.key(3))
    assert a["logits"].shape == (2, 8, 32, K) and a["aux_logits"] == ()
    assert not np.allclose(a["logits"], b["logits"])  # dropout active, per rng
    with pytest.raises(ValueError, match="multiple of 16"):
        model.apply(variables, x[:, :, :24])
    with pytest.raises(ValueError, match="multiples of 16"):
        salsanext.get_model("base", K).init(jax.random.key(0), jnp.zeros((1, 8, 32, 6)))
    with pytest.raises(ValueError, match="power of 2"):
        rangenet.stage_strides(5, 64)
    assert rangenet.stage_strides(5, 8) == ((2, 2, 2, 1, 1), (1, 1, 2, 2, 2))


def test_pixel_shuffle_and_upconv_match_torch():
    """The two layers without a flax counterpart, against torch's PixelShuffle and
    ConvTranspose2d(kernel (1, 4), stride (1, 2), padding (0, 1))."""
    torch = pytest.importorskip("torch", reason="the parity extra (torch) is not installed")
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 8, 3, 5)).astype(np.float32)  # NCHW
    want = torch.nn.PixelShuffle(2)(torch.from_numpy(x)).numpy()
    got = salsanext.pixel_shuffle(jnp.asarray(x.transpose(0, 2, 3, 1)))
    np.testing.assert_array_equal(np.asarray(got).transpose(0, 3, 1, 2), want)
    up = torch.nn.ConvTranspose2d(8, 4, kernel_size=[1, 4], stride=[1, 2], padding=[0, 1])
    want = up(torch.from_numpy(x)).detach().numpy()
    params = {"params": {"kernel": up.weight.detach().numpy().transpose(2, 3, 0, 1),
                         "bias": up.bias.detach().numpy()}}  # fmt: skip
    got = rangenet.UpConv(4).apply(params, jnp.asarray(x.transpose(0, 2, 3, 1)))
    assert got.shape == (2, 3, 10, 4)
    np.testing.assert_allclose(np.asarray(got).transpose(0, 3, 1, 2), want, atol=1e-5)


# ----------------------------------------------------------------- released models
# (their tree, the model directory writer's argument, our configs/released.py preset)
RELEASED = {
    "squeezesegV2_crf": ("lidar_bonnetal", "squeezesegV2_crf", "squeezesegV2-crf"),
    "salsanext": ("salsanext", None, "salsanext"),
}


@pytest.mark.parity
@pytest.mark.parametrize("name", list(RELEASED))
def test_released_model_labels_as_their_user_py(harness, kitti_root, tmp_path, name):
    """A model directory as their code writes it (lidar-bonnetal: its Segmentator's
    save_checkpoint, here SqueezeSegV2 with the CRF; SalsaNext: its trainer's file), made a
    workdir by --mode=import and labelled by --mode=predict, against their user.py on the
    three shared scans at 64 x 256 with their kNN (k=5, S=5, sigma=1, cutoff 1): every
    point's label. Their side runs with the first point's mask fixed (the next test shows
    it is their only input difference). Measured: 0 of 373,751 points differ for both (at
    64 x 512 SalsaNext's differed at 33: two pixels whose top-2 softmax gap is below 7e-6,
    float32 rounding, and the points whose kNN votes they are in; hence the bound). Then
    the Predictor of the workdir alone."""
    tree, base, preset = RELEASED[name]
    if tree == "salsanext":
        modeldir = harness.write_salsanext_dir(tmp_path / "model", kitti_root)
    else:
        modeldir = harness.write_bonnetal_dir(base, tmp_path / "model", kitti_root)
    theirs = harness.run_user(tree, modeldir, kitti_root, tmp_path / "theirs")
    ours = harness.run_ours(preset, modeldir, kitti_root, tmp_path / "workdir")
    from benchmarks import released_parity

    agree = released_parity.agreement(ours, theirs)
    print(name, agree)
    assert agree["scans"] == 3 and agree["points"] > 370_000
    assert agree["fraction"] <= 2e-4, agree
    import json

    info = json.loads((tmp_path / "workdir" / "released.json").read_text())
    assert info["network"] == CASES[name][0].__name__.rsplit(".", 1)[-1]
    assert "mismatched 0, unexpected 0, missing 0" in info["conversion"][1]
    if tree == "salsanext":  # eval and the Predictor: once is enough
        assert info["epoch"] == 7 and info["info"]["best_val_iou"] == 0.125
        from rangeformer_jax import checkpoint, commands, evaluation, inference
        from rangeformer_jax.data import labels

        # --mode=eval's scores (evaluation.evaluate_workdir's steps, with one Predictor of
        # the workdir alone for them and the per-point check: one compile) are those of the
        # labels --mode=predict wrote, and of theirs scored alike
        workdir = tmp_path / "workdir"
        cfg = commands.resolve_config(checkpoint.load_config(workdir), workdir)
        predictor = inference.Predictor.from_workdir(workdir, config=cfg)
        result = evaluation.evaluate(predictor, cfg.data, "val", -1)
        assert result["num_scans"] == 3
        miou = result["point_miou"]
        assert miou == pytest.approx(released_parity.peer_miou(ours, kitti_root), abs=1e-12)
        assert miou == pytest.approx(released_parity.peer_miou(theirs, kitti_root), abs=1e-4)
        assert miou > 0
        points = np.fromfile(kitti_root / "sequences" / "00" / "velodyne" / "000001.bin",
                             np.float32)  # fmt: skip
        got = predictor(points.reshape(-1, 4))
        np.testing.assert_array_equal(got, labels.SEMANTIC_KITTI.lut()[ours["000001"]])


def test_their_laserscan_empties_the_first_points_pixel(harness, kitti_scans):
    """lidar-bonnetal's common/laserscan.py (SalsaNext's has the same line) gives the
    network an input equal to ours except at one pixel per scan: the one won by the scan's
    first point, which its `proj_idx > 0` mask counts as empty (their parser multiplies the
    input by that mask, and SqueezeSeg's CRF reads it)."""
    from rangeformer_jax.data import projection

    with harness.reference_code("lidar_bonnetal") as load:
        scan_module = harness._laserscan(load, first_point_fix=False)
    for points, _, _ in kitti_scans:
        scan = scan_module.LaserScan(project=True, H=64, W=512, fov_up=3.0, fov_down=-25.0)
        scan.set_points(points[:, :3], points[:, 3])
        ours = projection.rasterize(points, 64, 512, 3.0, -25.0)
        np.testing.assert_array_equal(scan.proj_idx, ours.proj_idx)
        differ = np.argwhere((scan.proj_mask > 0) != (ours.proj_idx >= 0))
        first = np.argwhere(ours.proj_idx == 0)
        if len(first):
            np.testing.assert_array_equal(differ, first)
        else:
            assert len(differ) == 0


def test_import_refuses_with_one_line(harness, tmp_path):
    """What --mode=import of a model directory refuses, each with the file and the reason."""
    import torch
    import yaml

    from configs import released as released_configs
    from rangeformer_jax import pretrained, released

    config = released_configs.get_config("squeezeseg")
    d = tmp_path / "model"
    d.mkdir()
    with pytest.raises(pretrained.WeightsError, match="arch_cfg.yaml: no such file"):
        released.import_checkpoint(config, d, tmp_path / "w")
    arch = harness.arch_config("squeezeseg")
    (d / "arch_cfg.yaml").write_text(yaml.safe_dump(arch))
    (d / "data_cfg.yaml").write_text(yaml.safe_dump(harness._data_cfg()))
    with pytest.raises(pretrained.WeightsError, match="neither a lidar-bonnetal"):
        released.import_checkpoint(config, d, tmp_path / "w")
    torch.save({"conv1a.0.weight": torch.zeros(64, 5, 3, 3)}, d / "backbone")
    with pytest.raises(pretrained.WeightsError, match="segmentation_decoder: no such file"):
        released.import_checkpoint(config, d, tmp_path / "w")
    for f in ("segmentation_decoder", "segmentation_head"):
        torch.save({"x.weight": torch.zeros(1)}, d / f)
    with pytest.raises(
        pretrained.WeightsError, match="builds rangenet .use configs/released.py:squeezeseg"
    ):
        released.import_checkpoint(released_configs.get_config("darknet53"), d, tmp_path / "w")
    arch["dataset"]["sensor"]["img_means"][0] = 11.0
    (d / "arch_cfg.yaml").write_text(yaml.safe_dump(arch))
    with pytest.raises(pretrained.WeightsError, match="not RangeNet"):
        released.import_checkpoint(config, d, tmp_path / "w")
    # the settings an arch config gives the workdir's config
    arch = harness.arch_config("darknet53-crf-1024px")
    arch["backbone"]["input_depth"]["remission"] = False
    arch["post"]["KNN"]["use"] = True
    s = released.arch_settings(arch, d / "arch_cfg.yaml", "bonnetal")
    assert s["model"]["variant"] == "darknet53" and s["data"]["width"] == 1024
    o = s["model"]["overrides"]
    assert o["input_channels"] == (0, 1, 2, 3) and o["crf"] and o["crf_window"] == (3, 5)
    assert o["crf_sigma"] == 0.1 and o["output_stride"] == 32 and o["head_dropout"] == 0.05
    assert s["inference"] == {"postprocess": "knn", "knn_k": 5, "knn_window": 5,
                              "knn_sigma": 1.0, "knn_cutoff": 1.0}  # fmt: skip


@pytest.mark.parametrize("name,arg", [("kitti_rangenet", None), ("kitti_rangenet", "squeezeseg"),
                                      ("kitti_salsanext", "sample=True")])  # fmt: skip
def test_recipe_configs_valid(name, arg):
    import importlib

    from rangeformer_jax import config as config_lib

    c = importlib.import_module(f"configs.{name}").get_config(arg)
    config_lib.validate_config(c, num_devices=1)
    assert (c.optim.name, c.optim.decay_on, c.schedule.name) == ("sgd", "all", "warmup_decay")
    assert c.loss.ce_prob_min == 1e-8 and c.data.normalization == "rangenet"
    assert c.loss.lovasz_weight == (1.0 if name == "kitti_salsanext" else 0.0)
    models.build(c.model)


def test_recipe_numbers_are_their_arch_configs(harness):
    """configs/kitti_rangenet.py's learning rate, batch, warm-up, decay, momentum, weight
    decay and epochs per network are its lidar-bonnetal arch config's train section, whose
    loss and class-weight epsilon the recipe's loss is (the trainer runs them:
    tests/test_training_parity.py)."""
    from configs import kitti_rangenet
    from rangeformer_jax import losses

    for name in kitti_rangenet.RECIPES:
        t = harness.arch_config(name)["train"]
        c = kitti_rangenet.get_config(name)
        o, s = c.optim, c.schedule
        ours = (o.learning_rate, o.batch_size, s.warmup_epochs, s.lr_decay, o.momentum,
                o.weight_decay, c.train.num_epochs)  # fmt: skip
        keys = ("lr", "batch_size", "wup_epochs", "lr_decay", "momentum", "w_decay", "max_epochs")
        assert ours == tuple(t[k] for k in keys), name
        assert t["loss"] == "xentropy" and t["epsilon_w"] == 0.001
        assert c.loss.class_weights == "semantic_kitti:content"
    with pytest.raises(ValueError, match="NAME or NAME:content"):
        losses.resolve_class_weights("semantic_kitti:frequencies", K)
