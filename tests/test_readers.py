"""SemanticKITTI / ScribbleKITTI / nuScenes readers and their errors on bad input."""

import numpy as np
import pytest
from conftest import write_nuscenes_layout

from rangeformer_jax.data import labels as L
from rangeformer_jax.data import nuscenes as nus
from rangeformer_jax.data import semantic_kitti as sk


def test_real_kitti_scans_read(kitti_root):
    recs = sk.scan_index(kitti_root, ["00"], require_labels=True)
    assert [r.frame for r in recs] == ["000000", "000001", "000002"]
    counts = [124668, 124605, 124478]
    for rec, n in zip(recs, counts, strict=True):
        data = sk.load_record(rec)
        assert data["points"].shape == (n, 4) and data["points"].dtype == np.float32
        assert data["semantic"].shape == (n,) and data["semantic"].max() <= 19
        assert 0 <= data["points"][:, 3].min() and data["points"][:, 3].max() <= 1
        # independent decode of the uint32 label word
        word = np.fromfile(rec.label_path, np.uint32)
        sem, inst = sk.read_label(rec.label_path)
        np.testing.assert_array_equal((inst.astype(np.uint32) << 16) | sem.astype(np.uint32), word)
        # things have instance ids, the frame contains cars and roads
        assert (data["semantic"] == 1).any() and (data["semantic"] == 9).any()
        assert (inst[data["semantic"] == 1] > 0).all()
    assert len(sk.scan_index(kitti_root, [0], frames=(1, 3))) == 2


def test_labels_tables_are_consistent():
    ks = L.SEMANTIC_KITTI
    assert ks.num_classes == 20 and len(ks.colors_rgb) == 20 and len(ks.frequencies) == 20
    for train, raw in ks.learning_map_inv.items():
        assert ks.learning_map[raw] == train
    assert ks.stuff_ids == tuple(range(9, 20))
    w = ks.class_weights()
    assert w[0] == 0 and w[1] == pytest.approx(1 / 0.0436, rel=1e-5)
    ns = L.NUSCENES
    assert ns.num_classes == 17 and len(ns.colors_rgb) == 17 and len(ns.frequencies) == 17
    assert sorted(set(ns.learning_map.values())) == list(range(17))
    for train, raw in ns.learning_map_inv.items():
        assert ns.learning_map[raw] == train


def _write_kitti(root, seq="00", n=100, frames=2, label_dir="labels", raw_sem=40):
    rng = np.random.default_rng(0)
    velo = root / "sequences" / seq / "velodyne"
    lab = root / "sequences" / seq / label_dir
    velo.mkdir(parents=True)
    lab.mkdir(parents=True)
    for f in range(frames):
        rng.standard_normal((n, 4)).astype(np.float32).tofile(velo / f"{f:06d}.bin")
        np.full(n, raw_sem, np.uint32).tofile(lab / f"{f:06d}.label")
    return velo, lab


def test_scribblekitti_and_test_split(tmp_path):
    _write_kitti(tmp_path, "00", label_dir="scribbles")
    recs = sk.scan_index(tmp_path, ["00"], label_dir="scribbles", require_labels=True)
    assert all(r.label_path.parent.name == "scribbles" for r in recs)
    # test split: scans without labels are indexed with label_path None
    (tmp_path / "sequences" / "11" / "velodyne").mkdir(parents=True)
    np.zeros((5, 4), np.float32).tofile(tmp_path / "sequences" / "11" / "velodyne" / "000000.bin")
    recs = sk.scan_index(tmp_path, ["11"])
    assert recs[0].label_path is None and sk.load_record(recs[0])["semantic"] is None
    with pytest.raises(sk.DataError, match="label file missing"):
        sk.scan_index(tmp_path, ["11"], require_labels=True)


def test_bad_kitti_input_gives_clear_errors(tmp_path):
    velo, lab = _write_kitti(tmp_path, n=100)
    with pytest.raises(sk.DataError, match="SemanticKITTI root not found.*demo"):
        sk.scan_index(tmp_path / "nope", ["00"])
    with pytest.raises(sk.DataError, match="sequence folder missing.*08"):
        sk.scan_index(tmp_path, ["00", "08"])
    # truncated .bin
    with open(velo / "000000.bin", "ab") as f:
        f.write(b"\x00\x01\x02")
    with pytest.raises(sk.DataError, match="000000.bin: truncated"):
        sk.read_scan(velo / "000000.bin")
    # label count mismatch names the label file
    np.full(99, 40, np.uint32).tofile(lab / "000001.label")
    rec = sk.scan_index(tmp_path, ["00"])[1]
    with pytest.raises(sk.DataError, match="000001.label: 99 labels for a scan of 100 points"):
        sk.load_record(rec)
    # unknown raw id
    np.full(100, 123, np.uint32).tofile(lab / "000001.label")
    with pytest.raises(L.UnknownLabelError, match=r"000001.label.*\[123\]"):
        sk.load_record(rec)
    with pytest.raises(L.UnknownLabelError, match="70000"):
        L.remap(np.array([70000]), L.SEMANTIC_KITTI)
    # empty scan, truncated label file, missing file
    (velo / "000001.bin").write_bytes(b"")
    with pytest.raises(sk.DataError, match="empty scan"):
        sk.read_scan(velo / "000001.bin")
    (lab / "000001.label").write_bytes(b"\x00" * 7)
    with pytest.raises(sk.DataError, match="truncated label"):
        sk.read_label(lab / "000001.label")
    with pytest.raises(sk.DataError, match="not found"):
        sk.read_scan(velo / "000009.bin")


def test_nan_points_are_kept_by_the_reader_and_counted_by_the_projection(tmp_path):
    from rangeformer_jax.data import projection as P

    velo, _ = _write_kitti(tmp_path, n=50, frames=1)
    pts = np.fromfile(velo / "000000.bin", np.float32).reshape(-1, 4)
    pts[3] = np.nan
    pts.tofile(velo / "000000.bin")
    got = sk.read_scan(velo / "000000.bin")
    assert np.isnan(got[3]).all()
    assert P.rasterize(got, 16, 64).num_dropped == 1


def test_write_predictions_round_trip(tmp_path):
    pred = np.array([0, 1, 9, 19, 5])
    inst = np.array([0, 3, 0, 0, 65535])
    path = sk.write_predictions(tmp_path, "11", "000007", pred, inst)
    assert path == tmp_path / "sequences" / "11" / "predictions" / "000007.label"
    sem, ins = sk.read_label(path)
    assert sem.tolist() == [0, 10, 40, 81, 20] and ins.tolist() == inst.tolist()
    assert not list(path.parent.glob("*.tmp"))
    with pytest.raises(ValueError, match="out of range"):
        sk.write_predictions(tmp_path, "11", "000008", np.array([20]))


def test_nuscenes_reader_on_the_real_scan(tmp_path, nuscenes_scan_path):
    root, version, n = write_nuscenes_layout(tmp_path, nuscenes_scan_path)
    assert n == 34688
    recs = nus.scan_index(root, version, split="all", require_labels=True)
    assert [r.scene for r in recs] == ["scene-0061", "scene-0103"]
    assert len(nus.scan_index(root, version, split=["scene-0103"])) == 1
    data = nus.load_record(recs[0])
    assert data["points"].shape == (n, 4) and data["points"][:, 3].max() <= 1.0
    assert set(np.unique(data["ring"])) <= set(range(32)) and len(np.unique(data["ring"])) == 32
    raw = nus.read_lidarseg(recs[0].lidarseg_path)
    np.testing.assert_array_equal(data["semantic"], L.remap(raw, L.NUSCENES))
    assert set(np.unique(data["semantic"])) == {0, 1, 4, 11, 16}
    assert (data["instance"][raw == 17] > 0).all() and (data["instance"][raw != 17] == 0).all()


def test_nuscenes_lidarseg_only_and_errors(tmp_path, nuscenes_scan_path):
    root, version, n = write_nuscenes_layout(tmp_path, nuscenes_scan_path, with_panoptic=False)
    rec = nus.scan_index(root, version, split="all")[0]
    data = nus.load_record(rec)
    assert data["instance"] is None and data["semantic"].shape == (n,)
    with pytest.raises(sk.DataError, match="nuScenes root not found"):
        nus.scan_index(root, "v1.0-trainval")
    np.zeros(10, np.uint8).tofile(rec.lidarseg_path)
    with pytest.raises(sk.DataError, match="10 labels for a scan of 34688"):
        nus.load_record(rec)
    with pytest.raises(sk.DataError, match=r"not a multiple of 20"):
        (root / "bad.pcd.bin").write_bytes(b"\x00" * 24)
        nus.read_scan(root / "bad.pcd.bin")
    try:
        import nuscenes  # noqa: F401
    except ImportError:
        with pytest.raises(sk.DataError, match="nuscenes-devkit"):
            nus.scan_index(root, version, split="mini_train")
    else:
        recs = nus.scan_index(root, version, split="mini_train")
        assert all(r.scene in nus.official_split_scenes("mini_train") for r in recs)


def test_one_sequence_given_alone_is_not_split_into_characters(tmp_path):
    _write_kitti(tmp_path, "00")
    _write_kitti(tmp_path, "08")
    assert sk.sequence_list("08") == ["08"] and sk.sequence_list(8) == ["08"]
    assert sk.sequence_list("valid") == ["08"] and sk.sequence_list(("0", 8)) == ["00", "08"]
    assert [r.sequence for r in sk.scan_index(tmp_path, "08")] == ["08", "08"]
    assert [r.sequence for r in sk.scan_index(tmp_path, 0)] == ["00", "00"]
    with pytest.raises(sk.DataError, match=r"more than once: \['00'\]"):
        sk.scan_index(tmp_path, ["00", "0"])
    (tmp_path / "sequences" / "00" / "velodyne" / "extra.bin").write_bytes(b"")
    with pytest.raises(sk.DataError, match="extra.bin: frame names must be numbers"):
        sk.scan_index(tmp_path, "00", frames=(0, 1))
