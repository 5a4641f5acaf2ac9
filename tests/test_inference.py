"""Predictor (RangePost, STR stitching, TTA), the evaluator, eval / predict workdir modes.

Every test reads the session's trained run (conftest.trained_run: the `test` model,
16x64, 4 steps of batch 2 on one device); all predictor calls use V = num_sub * str_views
= 2 * 2 views of 16x32, one jitted shape.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil

import jax
import numpy as np
import pytest
from conftest import panoptic_rangeformer

from rangeformer_jax import checkpoint, commands, evaluation, inference, predict
from rangeformer_jax.data import datasets, point_files
from rangeformer_jax.data import labels as L
from rangeformer_jax.data import nuscenes as nu
from rangeformer_jax.data import projection as P
from rangeformer_jax.data import semantic_kitti as sk
from rangeformer_jax.models.options import CPU_FUSION_DEFAULT

# The session's trained run is built once: its modules share a worker (--dist loadgroup).
pytestmark = pytest.mark.xdist_group("trained_run")

C = L.SEMANTIC_KITTI.num_classes
NUM_SUB, STR_VIEWS = 2, 2


@pytest.fixture(scope="module")
def trained(trained_run):
    cfg, workdir, final = trained_run
    assert (cfg.inference.num_sub, cfg.inference.str_views) == (NUM_SUB, STR_VIEWS)
    return cfg, workdir, final


@pytest.fixture(scope="module")
def best_steps(trained):
    """The checkpoints with the best validation mIoU (steps 2 and 4 are validated)."""
    _, workdir, _ = trained
    lines = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    val = {x["step"]: x["point_miou"] for x in lines if x["split"] == "val"}
    assert sorted(val) == [2, 4]
    return {s for s in val if val[s] == max(val.values())}


@pytest.fixture(scope="module")
def predictor(trained):
    _, workdir, _ = trained
    return inference.Predictor.from_workdir(workdir)


@pytest.fixture(scope="module")
def scan(synthetic_root):
    return sk.read_scan(synthetic_root / "sequences" / "01" / "velodyne" / "000000.bin")


def test_predictor_from_workdir(trained, best_steps, predictor, scan):
    cfg, workdir, _ = trained
    assert predictor.step in best_steps  # the default: the best validated checkpoint
    variables, _, _ = checkpoint.restore_variables(workdir, step=predictor.step)
    for a, b in zip(_leaves(predictor.params), _leaves(variables["params"]), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert predictor.defaults.num_sub == NUM_SUB and predictor.defaults.postprocess == "knn"
    # any N: a small scan, a scan over one point bucket, and a tiny one. (The forward is
    # the run's own: its validations compiled their shapes before; the first scan may add
    # this one's, no other may.)
    compiled = []
    for n in (scan.shape[0], 20000, 3):
        pts = (
            scan[:n]
            if n <= scan.shape[0]
            else np.concatenate([scan] * (n // scan.shape[0] + 1))[:n]
        )
        lab = predictor(pts)
        assert lab.shape == (n,) and lab.dtype == np.int32
        assert lab.min() >= 1 and lab.max() < C  # the ignore class is never predicted
        compiled.append(predictor.forward_fn()._cache_size())
    assert compiled[0] == compiled[-1] >= 1  # one compiled shape for every N
    assert inference.Predictor.from_workdir(workdir, step="latest").step == 4
    assert inference.Predictor.from_workdir(workdir, step=2).step == 2
    with pytest.raises(ValueError, match="step"):
        inference.Predictor.from_workdir(workdir, step="newest")
    with pytest.raises(ValueError, match="postprocess"):
        predictor(scan, postprocess="crf")
    with pytest.raises(ValueError, match="points"):
        predictor(scan[:, :3])


def test_predictor_dtype_option_runs_the_bfloat16_matmul_forward(predictor, scan):
    # The option rebuilds the same weights under the policy: labels of (almost) every
    # point agree with the float32 forward, the logits within bf16 rounding, and the policy
    # is part of the recorded settings.
    f32 = predictor(scan)
    mixed = predictor(scan, dtype="bfloat16_matmul")
    assert np.mean(f32 == mixed) > 0.97
    rec = predictor.rasterize(scan, predictor.options())[0]
    images = np.asarray(rec.range_image)
    a = predictor.forward(images, images.shape[0])["logits"]
    b = predictor.forward(images, images.shape[0], "bfloat16_matmul")["logits"]
    assert 0 < np.max(np.abs(a - b)) < 2e-2 * np.max(np.abs(a))
    assert predictor.options(dtype="bfloat16_matmul").settings()["dtype"] == "bfloat16_matmul"
    default = CPU_FUSION_DEFAULT
    assert set(predictor._forwards) == {(None, default), ("bfloat16_matmul", default)}
    with pytest.raises(ValueError, match="unknown dtype 'bf16'"):
        predictor(scan, dtype="bf16")


def _leaves(tree):

    return jax.tree.leaves(tree)


def _oracle_forward(images_unused=None):
    """A "model" whose class per pixel is read from the winner's intensity channel."""
    mean, std = P.KITTI_MEAN[4], P.KITTI_STD[4]

    def forward(params, batch_stats, images):
        images = np.asarray(images)
        inten = images[..., 4] * std + mean
        cls = np.where(images[..., 5] > 0, np.rint(inten * 20), 1).astype(np.int64)
        cls = np.clip(cls, 1, C - 1)
        return {"logits": np.eye(C, dtype=np.float32)[cls] * 10.0}

    return forward


def test_stacked_str_rangepost_puts_each_point_back_once(predictor, scan):
    """With an oracle that labels a pixel by its winner's class, each point's label must
    be the class of the closest point of ITS sub-cloud in ITS full-width pixel: checks
    that the V = num_sub * Z stacked views are stitched back to the right points."""
    n = scan.shape[0]
    cls = (1 + (np.arange(n) * 7) % (C - 1)).astype(np.int64)
    pts = scan.copy()
    pts[:, 3] = cls / 20.0
    pts[5, :3], pts[6, :3] = np.nan, 0.0  # held by no view: non-finite, at the origin
    pred = inference.Predictor(
        predictor.model, predictor.params, predictor.batch_stats, predictor.config
    )
    pred._forwards[(None, CPU_FUSION_DEFAULT)] = _oracle_forward()  # the model's own dtype
    out = pred(pts, postprocess="none")
    opts = pred.options(postprocess="none")
    rec = pred.rasterize(pts, opts)[0]
    assert rec.range_image.shape[0] == NUM_SUB * STR_VIEWS
    # every placed point is in exactly one view, of its own sub-cloud
    view = rec.point_view[:n]
    placed = view >= 0
    assert np.all(view[placed] // STR_VIEWS == (np.arange(n) % NUM_SUB)[placed])
    # independent reference: full-width pixel, closest point per (sub-cloud, pixel)
    d = pred.config.data
    v, u, depth, valid = P.spherical_coords(pts, d.height, d.width, d.fov_up, d.fov_down)
    assert np.array_equal(valid, placed)
    sub = np.arange(n) % NUM_SUB
    key = (sub * d.height + v) * d.width + u
    idx = np.flatnonzero(valid)
    order = idx[np.lexsort((idx, depth[idx], key[idx]))]
    first = np.ones(order.size, bool)
    first[1:] = key[order][1:] != key[order][:-1]
    winner_of_key = dict(zip(key[order][first].tolist(), order[first].tolist(), strict=True))
    expected = np.zeros(n, np.int64)
    expected[idx] = cls[[winner_of_key[k] for k in key[idx].tolist()]]
    np.testing.assert_array_equal(out[placed], expected[placed])
    # points no view holds take the scan's most frequent class (never the ignore class)
    assert not placed[5] and not placed[6]
    assert np.all(out[~placed] == np.bincount(out[placed]).argmax()) and out[5] != 0
    # the winners are exactly labelled with their own class
    winners = np.zeros(n, bool)
    pi = rec.proj_idx
    winners[pi[pi >= 0]] = True
    assert winners.sum() == (pi >= 0).sum()  # a point wins at most one pixel
    np.testing.assert_array_equal(out[winners], cls[winners])


def test_tta_identity_equals_no_tta(predictor, scan):
    ident = [(np.eye(3, dtype=np.float32), np.zeros(3, np.float32))] * 3
    for post in ("knn", "none"):
        one = predictor(scan, postprocess=post)
        three = predictor(scan, postprocess=post, tta_votes=3, tta_transforms=ident)
        np.testing.assert_array_equal(one, three)
        p1 = predictor.predict_proba(scan, postprocess=post)
        p3 = predictor.predict_proba(scan, postprocess=post, tta_votes=3, tta_transforms=ident)
        np.testing.assert_allclose(p1, p3, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(np.argmax(p1, axis=1), one)
    # real TTA votes do transform the points (probabilities change) and stay normalised
    p_tta = predictor.predict_proba(scan, tta_votes=3)
    assert not np.allclose(p_tta, p1)
    np.testing.assert_allclose(p_tta.sum(axis=1), 1.0, rtol=1e-5)
    tr = inference.tta_transforms(11)
    assert len(tr) == 11 and np.array_equal(tr[0][0], np.eye(3))
    # two votes are the mean of the two single-vote probabilities, point for point
    proba = lambda ts: predictor.predict_proba(
        scan, postprocess="none", tta_votes=len(ts), tta_transforms=ts
    )
    p_a, p_b = proba([ident[0]]), proba([tr[1]])
    assert not np.allclose(p_a, p_b)
    np.testing.assert_allclose(proba([ident[0], tr[1]]), (p_a + p_b) / 2, rtol=1e-5, atol=1e-6)
    for mat, shift in tr[1:]:
        np.testing.assert_allclose(mat @ mat.T, np.eye(3), atol=1e-6)  # rigid
        assert np.all(np.abs(shift) <= 0.3 + 1e-6)


def test_eval_mode_writes_json_and_table(trained, best_steps, synthetic_root, capsys):
    cfg, workdir, _ = trained
    res = evaluation.evaluate_workdir(cfg, workdir, visualize=True)
    captured = capsys.readouterr()
    table = captured.out
    assert "mIoU" in table and "car" in table
    assert "eval settings: {" in captured.err and '"num_sub": 2' in captured.err
    saved = json.loads((workdir / "eval" / "seq01_knn.json").read_text())
    assert saved["num_scans"] == 2 and saved["settings"]["postprocess"] == "knn"
    assert saved["settings"]["num_sub"] == NUM_SUB and saved["settings"]["step"] in best_steps
    assert 0.0 <= saved["point_miou"] <= 1.0 and saved["point_miou"] == res["point_miou"]
    # the confusion matrix counts every labelled point of the split exactly once
    n_labelled = n_points = 0
    for f in ("000000", "000001"):
        raw, _ = sk.read_label(synthetic_root / "sequences" / "01" / "labels" / f"{f}.label")
        n_labelled += int((L.remap(raw, L.SEMANTIC_KITTI) > 0).sum())
        n_points += raw.shape[0]
    cm = np.asarray(saved["point_confusion"])  # cm[gt, pred]
    assert cm.sum() == n_points and cm[1:].sum() == n_labelled
    assert (workdir / "eval" / "seq01_knn.txt").read_text().strip() == table.strip()
    pngs = sorted(p.name for p in (workdir / "eval" / "viz").glob("*.png"))
    assert pngs == ["01_000000_bev.png", "01_000000_range.png"]


def test_predict_mode_files_one_uint32_per_point(trained, synthetic_root, tmp_path):
    cfg, workdir, _ = trained
    failures = predict.predict_workdir(cfg, workdir, tmp_path, split="val")
    assert failures == []
    settings = json.loads((tmp_path / "settings.json").read_text())
    assert settings["tta_votes"] == 1 and settings["num_sub"] == NUM_SUB
    valid_raw = set(L.SEMANTIC_KITTI.learning_map_inv.values()) - {0}
    for f in ("000000", "000001"):
        n = sk.read_scan(synthetic_root / "sequences" / "01" / "velodyne" / f"{f}.bin").shape[0]
        path = tmp_path / "sequences" / "01" / "predictions" / f"{f}.label"
        assert path.stat().st_size == 4 * n
        raw = np.fromfile(path, np.uint32)
        assert set(np.unique(raw & 0xFFFF).tolist()) <= valid_raw
        assert np.all(raw >> 16 == 0)  # semantic model: no instance bits
    # inference.path=device: predict labels each scan with one device program, the same
    # files; eval still scores on the numpy path (its record), the same numbers
    import ml_collections

    c = ml_collections.ConfigDict(cfg.to_dict())
    c.inference.path = "device"
    assert predict.predict_workdir(c, workdir, tmp_path / "device", split="val") == []
    assert json.loads((tmp_path / "device" / "settings.json").read_text())["path"] == "device"
    for f in ("000000", "000001"):
        rel = pathlib.Path("sequences", "01", "predictions", f"{f}.label")
        assert (tmp_path / "device" / rel).read_bytes() == (tmp_path / rel).read_bytes()
    on_device = evaluation.evaluate_workdir(c, workdir, max_scans=1)
    assert on_device["settings"]["path"] == "numpy"  # what scored
    assert (
        on_device["point_confusion"]
        == evaluation.evaluate_workdir(cfg, workdir, max_scans=1)["point_confusion"]
    )


def test_predict_corrupted_scan_is_reported_and_skipped(
    trained, run_config, synthetic_root, tmp_path, capsys
):
    cfg, workdir, _ = trained
    root = tmp_path / "data"
    shutil.copytree(synthetic_root / "sequences" / "01", root / "sequences" / "01")
    bad = root / "sequences" / "01" / "velodyne" / "000000.bin"
    bad.write_bytes(bad.read_bytes()[:1001])  # truncated mid-point
    c = run_config(root)
    out = tmp_path / "out"
    failures = predict.predict_workdir(c, workdir, out, split="val")
    assert len(failures) == 1 and str(bad) in failures[0]
    assert str(bad) in capsys.readouterr().err
    pred_dir = out / "sequences" / "01" / "predictions"
    assert sorted(p.name for p in pred_dir.iterdir()) == ["000001.label"]
    assert str(bad) in (out / "failures.txt").read_text()
    # an empty sweep is not a failure: it gets its empty file, as the servers require
    bad.write_bytes(b"")
    assert predict.predict_workdir(c, workdir, out, split="val") == []
    assert (pred_dir / "000000.label").stat().st_size == 0


def test_nuscenes_submission_layout(tmp_path):
    sem = np.array([1, 1, 16, 4, 4], np.int32)
    path = nu.write_prediction(tmp_path, "test", "tok", sem, np.array([0, 0, 0, 3, 3]))
    assert path == tmp_path / "lidarseg" / "test" / "tok_lidarseg.bin"
    np.testing.assert_array_equal(np.fromfile(path, np.uint8), sem)
    pan_dir = tmp_path / "panoptic_submission"  # the panoptic challenge's own zip
    pan = np.load(pan_dir / "panoptic" / "test" / "tok_panoptic.npz")["data"]
    np.testing.assert_array_equal(pan, [1000, 1000, 16000, 4003, 4003])
    pan_meta = json.loads(nu.write_submission_json(pan_dir, "test", "segmentation").read_text())
    assert pan_meta["meta"]["task"] == "segmentation" and pan_meta["meta"]["use_lidar"] is True
    with pytest.raises(ValueError, match=r"t0: class ids out of range \[1, 16\]"):
        nu.write_prediction(tmp_path, "test", "t0", np.array([0, 3]))
    with pytest.raises(ValueError, match="instance ids must be < 1000"):
        nu.write_prediction(tmp_path, "test", "t1", np.array([4]), np.array([1000]))
    meta = json.loads(nu.write_submission_json(tmp_path, "test").read_text())
    assert meta["meta"]["use_lidar"] is True and meta["meta"]["use_camera"] is False
    assert "task" not in meta["meta"]  # the lidarseg validator wants exactly the five flags
    with pytest.raises(ValueError, match="range"):
        nu.write_prediction(tmp_path, "test", "t2", np.array([17]))


def test_resolve_config_takes_the_model_from_the_workdir(trained, run_config):
    cfg, workdir, _ = trained
    c = run_config(pathlib.Path(cfg.data.root))
    c.model.variant = "tiny"
    c.inference.postprocess = "nla"
    out = commands.resolve_config(c, workdir)
    assert out.model.variant == "test" and out.inference.postprocess == "nla"
    # a config file's placeholder root (no --config.data.root): the run's own data
    c.data.dataset, c.data.root = "semantic_kitti", "data/semantickitti"
    trained_root = json.loads((workdir / "config.json").read_text())["data"]["root"]
    assert commands.resolve_config(c, workdir).data.root == trained_root
    c.data.root = str(workdir)  # one that exists is kept
    assert commands.resolve_config(c, workdir).data.root == str(workdir)


def test_final_training_validation_equals_eval_mode(trained):
    """One evaluator: the run's final validation (inference group as configured) and
    --mode=eval on the saved checkpoint with the same options give the same numbers."""
    cfg, workdir, final = trained
    again = evaluation.evaluate_workdir(cfg, workdir, step=4)
    assert final["settings"] == again["settings"]
    for key in ("point_miou", "point_miou_raw", "pixel_miou", "point_miou_present", "num_scans"):
        assert final[key] == again[key], key
    assert final["point_confusion"] == again["point_confusion"]
    saved = json.loads((workdir / "final_metrics.json").read_text())
    assert saved["point_miou"] == again["point_miou"]
    # the periodic validations record their own (cheaper) settings
    lines = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    val = [x for x in lines if x["split"] == "val"]
    assert (
        val[-1]["settings"]["num_sub"] == NUM_SUB and val[-1]["point_miou"] == final["point_miou"]
    )


def _panoptic_predictor(c):
    model, params, stats = panoptic_rangeformer(c)
    return inference.Predictor(model, params, stats, c, num_sub=1, tta_votes=1)


def test_evaluator_scores_what_eval_mode_predicts_panoptic(run_config, synthetic_root, tmp_path):
    # An instance's points carry its majority class (Predictor.predict_panoptic), not each
    # point's own label. Scored against that prediction written as ground truth, every
    # class present is perfect.
    from rangeformer_jax import metrics

    c = run_config(synthetic_root)
    pred = _panoptic_predictor(c)
    scan = datasets.get(c.data.dataset).scan_records(c.data, "val")[0].scan_path
    sem, inst = pred.predict_panoptic(sk.read_scan(scan))
    assert inst.max() > 0 and (pred(sk.read_scan(scan)) != sem).any()  # mixed instances
    seq = tmp_path / "sequences" / "01"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "labels").mkdir()
    shutil.copy(scan, seq / "velodyne" / "000000.bin")
    raw = np.array([L.SEMANTIC_KITTI.learning_map_inv[int(k)] for k in sem], np.uint32)
    ((inst.astype(np.uint32) << 16) | raw).tofile(seq / "labels" / "000000.label")
    c.data.root = str(tmp_path)
    got = evaluation.evaluate(pred, c.data, "val", max_scans=1)
    perfect = metrics.PanopticEvaluator.from_labels(L.SEMANTIC_KITTI)
    perfect.add(sem, inst, sem, inst)
    r = perfect.results()  # PQ 1 for every class present, 0 for the absent ones
    assert r["PQ"] < 1 and got["PQ"] == pytest.approx(float(r["PQ"]), abs=1e-9)
    assert got["point_miou_present"] == 1.0


def test_panoptic_model_on_labels_without_instances(
    run_config, synthetic_root, monkeypatch, caplog
):
    # nuScenes lidarseg has no instances: a panoptic model gets its semantic scores and
    # no PQ (it used to raise TypeError in eval mode and score instances as 0 in training).
    c = run_config(synthetic_root)
    pred = _panoptic_predictor(c)
    ds = datasets.get(c.data.dataset)
    semantic_only = lambda rec: {**ds.load(rec), "instance": None}
    monkeypatch.setitem(
        datasets.DATASETS, c.data.dataset, dataclasses.replace(ds, _load=semantic_only)
    )
    got = evaluation.evaluate(pred, c.data, "val")
    assert got["num_scans"] == 2 and 0.0 <= got["point_miou"] <= 1.0
    assert "PQ" not in got and "no instance labels" in caplog.text


def test_evaluation_rejects_zero_scans(trained):
    cfg, workdir, _ = trained
    with pytest.raises(ValueError, match="max_scans=0"):
        evaluation.evaluate_workdir(cfg, workdir, max_scans=0)


def test_predict_any_point_files(trained, synthetic_root, tmp_path, capsys):
    """--input: a folder of a user's own scans in any of the three formats, one broken."""
    cfg, workdir, _ = trained
    scan = sk.read_scan(synthetic_root / "sequences" / "01" / "velodyne" / "000000.bin")
    src = tmp_path / "scans"
    (src / "sub").mkdir(parents=True)
    scan.tofile(src / "a.bin")
    five = np.concatenate([scan[:, :3], scan[:, 3:4] * 255.0, np.zeros((len(scan), 1))], 1)
    five.astype(np.float32).tofile(src / "sub" / "b.pcd.bin")  # nuScenes: intensity 0-255
    np.save(src / "c.npy", scan.astype(np.float64))
    (src / "broken.bin").write_bytes(b"\x00" * 10)  # not a multiple of 4 floats
    (src / "notes.txt").write_text("ignored")
    out = tmp_path / "out"
    failures = predict.predict_files(cfg, workdir, str(src), out, visualize=True)
    assert len(failures) == 1 and "broken.bin" in failures[0]
    assert "broken.bin" in capsys.readouterr().err
    want = inference.Predictor.from_workdir(workdir)(scan)
    raw_of = L.SEMANTIC_KITTI.inverse_lut()
    for name in ("a", "b", "c"):
        raw = np.fromfile(out / f"{name}.label", np.uint32)
        np.testing.assert_array_equal(raw, raw_of[want])  # the same scan, the same labels
    assert (out / "failures.txt").exists() and (out / "settings.json").exists()
    assert sorted(p.name for p in (out / "viz").glob("*.png"))[:2] == ["a_bev.png", "a_range.png"]
    glob_only = point_files.expand_inputs(str(src / "*.bin"))
    assert [p.name for p in glob_only] == ["a.bin", "broken.bin"]
    with pytest.raises(FileNotFoundError, match="no point files"):
        point_files.expand_inputs(str(tmp_path / "nothing" / "*.bin"))


def test_an_explicit_tta_votes_wins_in_every_mode_and_says_so(trained, tmp_path, capsys):
    """inference.tta_votes unset: eval and the notebook use 1 vote, predict
    eval.predict_tta_votes. Set (config or command line), it is what every mode uses; the
    printed settings say where each non-default value came from."""
    cfg, workdir, _ = trained
    import ml_collections

    c = ml_collections.ConfigDict(cfg.to_dict())
    c.eval.predict_tta_votes = 2
    predict.predict_workdir(c, workdir, tmp_path / "default", split="val")
    saved = json.loads((tmp_path / "default" / "settings.json").read_text())
    assert saved["tta_votes"] == 2
    assert saved["sources"]["tta_votes"] == "predict default (eval.predict_tta_votes)"
    c.inference.tta_votes = 1  # as --config.inference.tta_votes=1 sets it
    predict.predict_workdir(
        c, workdir, tmp_path / "set", split="val", cli_keys={"inference.tta_votes"}
    )
    saved = json.loads((tmp_path / "set" / "settings.json").read_text())
    assert saved["tta_votes"] == 1 and saved["sources"]["tta_votes"] == "command line"
    assert "predict settings from: " in capsys.readouterr().err
    c.inference.tta_votes = 2
    result = evaluation.evaluate_workdir(c, workdir, max_scans=1)
    assert result["settings"]["tta_votes"] == 2
    assert result["settings_sources"] == {
        "num_sub": "config file", "str_views": "config file", "tta_votes": "config file"
    }  # fmt: skip
    notebook = inference.Predictor.from_workdir(workdir, config=commands.resolve_config(c, workdir))
    assert notebook.defaults.tta_votes == 2
    c.inference.tta_votes = None
    unset = inference.Predictor.from_workdir(workdir, config=commands.resolve_config(c, workdir))
    assert unset.defaults.tta_votes == 1


def test_predict_reads_the_next_scan_while_this_one_is_labelled():
    """`inference.read_ahead` (predict's and `Predictor.stream`'s): items in order, a read's
    exception handed over in its place (the scan is reported, the next still read), scan
    k+1 read before the caller is done with scan k (the consumer waits for the read of the
    next item; without read-ahead it would wait in vain), an iterator that fails ends the
    items with its exception instead of leaving the caller waiting."""
    import threading

    started = {k: threading.Event() for k in range(4)}

    def read(k):
        started[k].set()
        if k == 2:
            raise OSError("unreadable")
        return k * 10

    got = []
    for k, value, error in inference.read_ahead(range(4), read, name=predict.READER):
        if k < 3:
            assert started[k + 1].wait(timeout=10), f"item {k + 1} not read ahead"
        got.append((k, value, type(error).__name__ if error else None))
    assert got == [(0, 0, None), (1, 10, None), (2, None, "OSError"), (3, 30, None)]

    def failing():
        yield 1
        raise ValueError("listing failed")

    got = list(inference.read_ahead(failing(), lambda k: k))
    assert got[0] == (1, 1, None) and got[1][:2] == (None, None) and len(got) == 2
    assert isinstance(got[1][2], ValueError)
    # a consumer that stops early leaves no thread waiting
    for _ in inference.read_ahead(range(100), lambda k: k, name=predict.READER):
        break
    alive = lambda: [t for t in threading.enumerate() if t.name == predict.READER]  # noqa: E731
    for _ in range(100):
        if not alive():
            break
        threading.Event().wait(0.05)
    assert not alive()
