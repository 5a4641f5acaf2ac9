"""Input pipeline (rangeformer_jax/data/pipeline.py): determinism, resumption, eval stacking."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from conftest import write_nuscenes_layout

from rangeformer_jax import config as config_lib
from rangeformer_jax import evaluation
from rangeformer_jax.data import datasets
from rangeformer_jax.data import labels as L
from rangeformer_jax.data import nuscenes as nu
from rangeformer_jax.data import pipeline as PL
from rangeformer_jax.data import projection as P


def _config(root, **kw):
    d = config_lib.data_config()
    d.dataset = "synthetic"
    d.root = str(root)
    d.train_split = ("00",)
    d.val_split = ("01",)
    d.height, d.width = 16, 64
    d.num_workers = 0
    for k, v in kw.items():
        d[k] = v
    return d


def _records(d, split, require_labels=False):
    return datasets.get(d.dataset).scan_records(d, split, require_labels)


def _same(xs, ys) -> bool:
    return len(xs) == len(ys) and all(
        set(x) == set(y) and all(np.array_equal(x[k], y[k]) for k in x)
        for x, y in zip(xs, ys, strict=True)
    )


def test_default_config_accepts_split_lists_and_frames():
    d = config_lib.data_config()
    d.train_split = ["00", "01"]  # a split name by default; sequence lists must override it
    d.train_frames = (0, 2)
    assert d.train_split == ["00", "01"] and d.train_frames == (0, 2)
    for key in ("dataset", "root", "height", "width", "str_views", "n_max", "seed"):
        assert key in d


def test_train_batches_keys_shapes_and_consistency(synthetic_root):
    d = _config(synthetic_root, str_views=2)
    loader = PL.make_train_loader(d, 2, seed=0, process=(0, 1))
    assert loader.num_scans == 3
    batch = next(loader)
    assert set(batch) == {"range_image", "label"}
    assert batch["range_image"].shape == (2, 16, 32, 6)  # STR: W / Z columns
    assert batch["range_image"].dtype == np.float32 and batch["label"].dtype == np.int32
    exist = batch["range_image"][..., 5]
    assert set(np.unique(exist)) <= {0.0, 1.0} and exist.any()
    assert (batch["range_image"][exist == 0] == 0).all()
    assert (batch["label"][exist == 0] == 0).all() and (batch["label"][exist == 1] > 0).any()
    assert batch["label"].max() < L.SEMANTIC_KITTI.num_classes


def test_train_record_without_augmentation_is_the_rasterized_scan(synthetic_root):
    d = _config(synthetic_root, augment=False)
    records = _records(d, "train", require_labels=True)
    tr = PL.TrainTransform(d, records, seed=0)
    ex = tr.example(1, epoch=0)
    rec = datasets.get(d.dataset).load(records[1])
    proj = P.rasterize(rec["points"], 16, 64, labels=rec["semantic"])
    np.testing.assert_array_equal(ex["label"], proj.label)
    img = proj.image
    want = np.concatenate([(img[..., :5] - P.KITTI_MEAN) / P.KITTI_STD, img[..., 5:]], axis=-1)
    want *= img[..., 5:6]  # empty pixels stay 0
    np.testing.assert_allclose(ex["range_image"], want, atol=1e-5)


def test_same_seed_same_batches_with_0_and_2_workers(synthetic_root):
    d = _config(synthetic_root)
    ref = PL.make_train_loader(d, 2, seed=3, num_workers=0, process=(0, 1))
    want = [next(ref) for _ in range(4)]  # 8 records: crosses two epochs of 3 scans
    mp = PL.make_train_loader(d, 2, seed=3, num_workers=2, process=(0, 1))
    try:
        got = [next(mp) for _ in range(4)]
    finally:
        mp.close()
    assert _same(want, got)
    other = PL.make_train_loader(d, 2, seed=4, process=(0, 1))
    assert not _same(want[:1], [next(other)])
    assert not _same(want[:1], want[1:2])
    # a record is a function of (seed, epoch, scan): same scan, next epoch -> new augmentation
    tr = PL.TrainTransform(d, _records(d, "train", True), seed=3)
    assert _same([tr.example(0, 0)], [tr.example(0, 0)])
    assert not _same([tr.example(0, 0)], [tr.example(0, 1)])


def test_each_epoch_visits_every_scan_once_in_its_own_order(synthetic_root):
    d = _config(synthetic_root)
    records = _records(d, "train", True) * 10  # 30 entries: orders can differ
    tr = PL.TrainTransform(d, records, seed=0)
    n = len(records)
    epochs = [[tr.scan_at(e * n + i) for i in range(n)] for e in range(3)]
    for e, visits in enumerate(epochs):
        assert sorted(i for i, _ in visits) == list(range(n))
        assert {ep for _, ep in visits} == {e}
    orders = [tuple(i for i, _ in visits) for visits in epochs]
    assert len(set(orders)) == 3 and orders[0] != tuple(range(n))
    d.shuffle = False
    plain = PL.TrainTransform(d, records, seed=0)
    assert [plain.scan_at(n + i) for i in range(n)] == [(i, 1) for i in range(n)]


def test_tune_allocator_is_idempotent():
    from rangeformer_jax.data import allocator

    first = allocator.tune_allocator()
    assert allocator.tune_allocator() == first == allocator.is_tuned()
    if sys.platform.startswith("linux") and os.environ.get("RANGEFORMER_MALLOC") != "default":
        assert first, "glibc mallopt should be reachable on Linux"


@pytest.mark.parametrize(
    "mode,environ,want",
    [
        ("always [madvise] never", {}, "glibc.malloc.hugetlb=1"),
        ("always [madvise] never", {"GLIBC_TUNABLES": "a.b=1"}, "a.b=1:glibc.malloc.hugetlb=1"),
        ("always [madvise] never", {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, None),
        ("always [madvise] never", {"RANGEFORMER_MALLOC": "default"}, None),
        ("[always] madvise never", {}, None),  # huge pages without asking
        ("always madvise [never]", {}, None),  # asking would change nothing
        (None, {}, None),  # no such file: not a Linux with THP
    ],
)  # fmt: skip
def test_hugepage_environ_adds_the_tunable_only_where_it_changes_something(
    tmp_path, monkeypatch, mode, environ, want
):
    from rangeformer_jax.data import allocator

    monkeypatch.setattr(sys, "platform", "linux")
    mode_file = tmp_path / "enabled"
    if mode is not None:
        mode_file.write_text(mode + "\n")
    got = allocator.hugepage_environ({"PATH": "/bin", **environ}, str(mode_file))
    if want is None:
        assert got is None
    else:
        assert got == {"PATH": "/bin", **environ, "GLIBC_TUNABLES": want}


def _probe_huge_pages(tmp_path, env) -> list[str]:
    """Lines printed by a script that re-runs itself as launch.py does, then mallocs and
    touches 64 MiB (as XLA's CPU runtime allocates a step's temporaries: glibc malloc, not
    numpy, which asks for huge pages itself) and reads that mapping's AnonHugePages."""
    script = tmp_path / "probe.py"
    script.write_text(
        "import ctypes, os, sys\n"
        "from rangeformer_jax.data import allocator\n"
        "print('start', os.environ.get('GLIBC_TUNABLES'), flush=True)\n"
        "allocator.reexec_with_hugepages()\n"
        "libc = ctypes.CDLL('libc.so.6')\n"
        "libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]\n"
        "size = 64 * 2**20\n"
        "ptr = libc.malloc(size)\n"
        "ctypes.memset(ptr, 1, size)\n"
        "huge, region = 0, False\n"
        "for line in open('/proc/self/smaps'):\n"
        "    head = line.split()\n"
        "    if '-' in head[0] and len(head) > 4:\n"
        "        lo, hi = (int(x, 16) for x in head[0].split('-'))\n"
        "        region = lo <= ptr < hi\n"
        "    elif region and head[0] == 'AnonHugePages:':\n"
        "        huge = int(head[1])\n"
        "print('end', os.environ.get('GLIBC_TUNABLES'), huge, sys.argv[1:])\n"
    )
    out = subprocess.run(
        [sys.executable, str(script), "--flag=1"], env=env, capture_output=True, text=True,
        timeout=120, cwd=pathlib.Path(__file__).resolve().parents[1],
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.splitlines()


def test_reexec_gives_large_buffers_huge_pages(tmp_path):
    from rangeformer_jax.data import allocator

    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "RANGEFORMER_MALLOC")}
    if allocator.hugepage_environ(env) is None:
        pytest.skip("transparent huge pages are not in madvise mode here: nothing to ask for")
    tunable = allocator.HUGEPAGE_TUNABLE
    start, again, end = _probe_huge_pages(tmp_path, env)
    assert (start, again) == ("start None", f"start {tunable}")  # ran twice, then on
    word, tunables, huge_kb, argv = end.split(" ", 3)
    assert (word, tunables, argv) == ("end", tunable, "['--flag=1']")
    assert int(huge_kb) >= 32 * 1024, end  # most of the 64 MiB in 2 MiB pages
    # Opted out: one run, and glibc maps the same buffer in 4 KiB pages.
    start, end = _probe_huge_pages(tmp_path, {**env, "RANGEFORMER_MALLOC": "default"})
    assert (start, end) == ("start None", "end None 0 ['--flag=1']")


def test_iterator_state_restore_gives_identical_next_batches(synthetic_root):
    d = _config(synthetic_root)
    a = PL.make_train_loader(d, 2, seed=1, process=(0, 1))
    for _ in range(2):
        next(a)
    state = a.get_state()
    want = [next(a) for _ in range(3)]
    b = PL.make_train_loader(d, 2, seed=1, process=(0, 1))
    b.set_state(state)
    assert _same(want, [next(b) for _ in range(3)])
    fresh = PL.make_train_loader(d, 2, seed=1, process=(0, 1))
    assert not _same(want[:1], [next(fresh)])  # the restored stream is not a restart


def test_processes_read_blocks_of_the_global_batch_and_together_every_scan(synthetic_root):
    d = _config(synthetic_root)
    one = PL.make_train_loader(d, 4, seed=2, process=(0, 1))
    parts = [PL.make_train_loader(d, 4, seed=2, process=(p, 2)) for p in range(2)]
    for _ in range(2):  # two global steps
        whole, halves = next(one), [next(x) for x in parts]
        assert halves[0]["label"].shape[0] == 2
        for k in whole:  # concatenated in process order: the one-process batch, in order
            np.testing.assert_array_equal(np.concatenate([h[k] for h in halves]), whole[k])
    # Over whole epochs the processes' scans are disjoint and together every scan, once.
    records = _records(d, "train", True) * 4  # 12 scans: 3 global steps of 4 per epoch
    tr = PL.TrainTransform(d, records, seed=0)
    n = len(records)
    for count in (2, 4):
        b = 4 // count
        for epoch in range(2):
            seen = []
            for p in range(count):
                block = PL._ProcessBlock(tr, b, p, count)
                local = range(epoch * n // count, (epoch + 1) * n // count)
                mine = [block.position(i) for i in local]
                seen.append({tr.scan_at(k) for k in mine})
                assert {e for _, e in seen[-1]} == {epoch}
            assert sum(len(x) for x in seen) == n
            assert set().union(*seen) == {(i, epoch) for i in range(n)}
    with pytest.raises(ValueError, match="multiple of the process count"):
        PL.make_train_loader(d, 3, process=(0, 2))


def test_panoptic_training_targets(synthetic_root):
    d = _config(synthetic_root, panoptic=True, width=128)
    batch = next(PL.make_train_loader(d, 1, seed=0, process=(0, 1)))
    assert {"instance", "heatmap", "offset", "thing_mask"} <= set(batch)
    assert batch["offset"].shape == (1, 16, 128, 2) and batch["heatmap"].dtype == np.float32
    things = np.isin(batch["label"], L.SEMANTIC_KITTI.thing_ids)
    np.testing.assert_array_equal(batch["thing_mask"], things)
    assert (batch["offset"][~things] == 0).all()
    assert (batch["instance"][batch["range_image"][..., 5] == 0] == 0).all()


@pytest.mark.parametrize("num_sub,views", [(1, 1), (3, 2)])
def test_eval_stacking_puts_every_point_back_once(kitti_root, num_sub, views):
    d = _config(kitti_root, dataset="semantic_kitti", width=512, str_views=views)
    d.val_split, d.val_frames = ("00",), (2, 3)
    scan = datasets.get(d.dataset).load(_records(d, "val")[0])
    rec = PL.eval_record(scan["points"], scan["semantic"], d, num_sub=num_sub)
    v_count = num_sub * views
    assert rec.range_image.shape == (v_count, 16, 512 // views, 6)
    n = int(rec.num_points)
    assert n == 124478 and rec.point_mask.sum() == n and not rec.point_mask[n:].any()
    view, pv, pu = rec.point_view[:n], rec.point_v[:n], rec.point_u[:n]
    assert (view >= 0).all() and (rec.point_view[n:] == -1).all()
    assert (view < v_count).all() and (pv < 16).all() and (pu < 512 // views).all()
    # RangePost: point i lies in sub-cloud i % num_sub
    np.testing.assert_array_equal(view // views, np.arange(n) % num_sub)
    # each winner appears exactly once over all views, in its own pixel
    idx = rec.proj_idx
    winners = idx[idx >= 0]
    assert len(np.unique(winners)) == len(winners)
    vv, rr, cc = np.nonzero(idx >= 0)
    np.testing.assert_array_equal(view[winners], vv)
    np.testing.assert_array_equal(pv[winners], rr)
    np.testing.assert_array_equal(pu[winners], cc)
    # oracle model: the label image itself; winners get their own label back
    back = PL.points_from_views(rec.label, rec)
    assert back.shape == (n,)
    np.testing.assert_array_equal(back[winners], rec.point_label[winners])
    # every point gets its pixel's winner's label, and the winner is no farther away
    pix_winner = idx[view, pv, pu]
    np.testing.assert_array_equal(back, rec.point_label[pix_winner])
    assert (rec.point_range[pix_winner] <= rec.point_range[:n] + 1e-6).all()
    np.testing.assert_allclose(rec.range[vv, rr, cc], rec.point_range[winners], rtol=1e-6)
    # per-point vectors of predictions go back too
    logits = np.random.default_rng(0).normal(size=idx.shape + (3,)).astype(np.float32)
    np.testing.assert_array_equal(PL.points_from_views(logits, rec), logits[view, pv, pu])


def test_eval_record_unplaced_points_and_limits(nuscenes_scan_path):
    d = config_lib.data_config()
    d.dataset = "nuscenes"
    d.height, d.width, d.str_views, d.n_max = 32, 480, 2, 40000
    d.fov_up, d.fov_down = P.NUSCENES_FOV
    raw = nu.read_scan(nuscenes_scan_path)
    points, ring = raw[:, :4].copy(), raw[:, 4].astype(np.int32)
    points[:, 3] /= 255.0
    points[5] = np.nan  # cannot be placed
    points[6, :3] = 0.0  # origin
    with pytest.raises(ValueError, match="needs each point's ring"):
        PL.eval_record(points, None, d)  # nuScenes places rows by ring
    rec = PL.eval_record(points, None, d, ring=ring)
    n = len(points)
    assert rec.range_image.shape == (2, 32, 240, 6)
    assert rec.point_view[5] == rec.point_view[6] == -1
    assert np.isfinite(rec.range_image).all()
    back = PL.points_from_views(rec.proj_idx, rec, fill=-7)
    assert back[5] == back[6] == -7 and (back[np.arange(n) != 5] >= -7).all()
    placed = rec.point_view[:n] >= 0
    assert placed.sum() == n - 2 and (back[placed] >= 0).all()
    # rows by ring in every RangePost sub-cloud and STR view: ring r in row 31 - r
    sub = PL.eval_record(points, None, d, ring=ring, num_sub=3)
    assert sub.num_views == 6 and (sub.point_view[:n][placed] >= 0).all()
    np.testing.assert_array_equal(sub.point_v[:n][placed], 31 - ring[placed])
    d.n_max = 1000
    with pytest.raises(ValueError, match="n_max"):
        PL.eval_record(points, None, d, ring=ring)
    with pytest.raises(ValueError, match="do not match"):
        PL.points_from_views(np.zeros((1, 32, 240)), rec)


def test_bad_config_errors(synthetic_root, tmp_path):
    with pytest.raises(ValueError, match="data.dataset"):
        PL.make_train_loader(_config(synthetic_root, dataset="kitti"), 1, process=(0, 1))
    with pytest.raises(ValueError, match="str_views"):
        PL.make_train_loader(_config(synthetic_root, str_views=3), 1, process=(0, 1))
    with pytest.raises(PL.DataError, match="root"):
        PL.make_train_loader(_config(tmp_path / "missing"), 1, process=(0, 1))
    with pytest.raises(PL.DataError, match="data.root is empty"):
        PL.make_train_loader(_config(""), 1, process=(0, 1))


def _kitti_tree(root, seqs_and_dirs):
    for seq, label_dirs in seqs_and_dirs.items():
        velo = root / "sequences" / seq / "velodyne"
        velo.mkdir(parents=True)
        np.ones((20, 4), np.float32).tofile(velo / "000000.bin")
        for d in label_dirs:
            (root / "sequences" / seq / d).mkdir()
            np.full(20, 40, np.uint32).tofile(root / "sequences" / seq / d / "000000.label")


def test_scribblekitti_trains_on_scribbles_and_validates_on_full_labels(tmp_path):
    # ScribbleKITTI ships scribbles for the training sequences; sequence 08 is scored on
    # SemanticKITTI's own labels (paper §4).
    _kitti_tree(tmp_path, {"00": ["scribbles", "labels"], "08": ["labels"]})
    d = _config(tmp_path, dataset="scribble_kitti", train_split=("00",), val_split="08")
    train = _records(d, "train", require_labels=True)
    val = _records(d, "val")
    assert train[0].label_path.parent.name == "scribbles"
    assert val[0].label_path.parent.name == "labels" and val[0].sequence == "08"


def test_evaluating_a_split_without_labels_is_an_error(tmp_path):
    _kitti_tree(tmp_path, {"00": ["labels"], "11": []})
    d = _config(tmp_path, dataset="semantic_kitti", train_split=("00",), val_split=("11",))
    with pytest.raises(PL.DataError, match=r"split 'val' \(\['11'\]\) has no label files"):
        evaluation.check_scorable(d, "val")
    recs = _records(d, "val")  # prediction (e.g. the test split) is fine
    assert not datasets.has_labels(recs[0])
    assert datasets.has_labels(evaluation.check_scorable(d, "train")[0])


def _ring_coded_nuscenes(tmp_path, scan_path):
    """The tiny nuScenes layout with each scan's intensity replaced by a code of its points'
    ring and of the scan (8 * ring + 4 * scan, out of 255): it survives CommonAug and moves
    with its pixel through RangeAug, so the output image says where each pixel came from."""
    root, version, _ = write_nuscenes_layout(tmp_path, scan_path, with_panoptic=False)
    for i in range(2):
        path = root / "samples" / "LIDAR_TOP" / f"scan{i}.pcd.bin"
        raw = nu.read_scan(path)
        raw[:, 3] = 8 * raw[:, 4] + 4 * i
        raw.tofile(path)
    d = config_lib.data_config()
    d.update(dataset="nuscenes", root=str(root), version=version, train_split="all")
    d.height, d.width = 32, 256
    d.fov_up, d.fov_down = P.NUSCENES_FOV
    d.common_aug_probs = (1.0, 1.0, 1.0, 1.0, 1.0)  # scale, rotate, jitter, flip, drop
    d.range_aug_probs = (1.0, 1.0, 1.0, 1.0)  # mix, union, paste, shift
    d.paste_classes = (1, 4)  # classes of the random labels
    return d


def test_rows_by_ring_survive_common_aug_and_range_aug(tmp_path, nuscenes_scan_path):
    """Rows by ring through the whole training record: CommonAug moves the points (scale,
    rotation, jitter, flip) and drops some, RangeAug mixes, pastes and unions two scans and
    shifts the result; every occupied pixel of row r still holds a point of ring 31 - r,
    from either scan. By elevation, the same record breaks that."""
    d = _ring_coded_nuscenes(tmp_path, nuscenes_scan_path)
    records = _records(d, "train")
    mean, std = P.NUSCENES_MEAN[4], P.NUSCENES_STD[4]
    sources = set()
    for epoch in range(4):
        ex = PL.TrainTransform(d, records, seed=0).example(0, epoch)
        img = ex["range_image"]
        occ = img[..., 5] == 1
        code = np.rint((img[..., 4] * std + mean) * 255.0).astype(int)
        rows = np.broadcast_to(np.arange(32)[:, None], occ.shape)
        np.testing.assert_array_equal(code[occ] // 8, 31 - rows[occ])
        sources |= set(np.unique(code[occ] % 8 // 4).tolist())
    assert sources == {0, 1}  # pixels of both scans were checked
    d.rows = "elevation"
    img = PL.TrainTransform(d, records, seed=0).example(0, 0)["range_image"]
    occ = img[..., 5] == 1
    code = np.rint((img[..., 4] * std + mean) * 255.0).astype(int)
    rows = np.broadcast_to(np.arange(32)[:, None], occ.shape)
    assert (code[occ] // 8 != 31 - rows[occ]).mean() > 0.05


def test_rows_by_ring_need_a_ring_and_one_row_per_beam(tmp_path, synthetic_root):
    d = _config(synthetic_root, rows="ring")
    with pytest.raises(ValueError, match="dataset 'synthetic' hold no ring"):
        PL.make_train_loader(d, 1, process=(0, 1))
    c = config_lib.get_config()
    c.data.dataset, c.data.rows, c.model.num_classes = "nuscenes", "ring", 17
    c.data.height = 64
    with pytest.raises(config_lib.ConfigError, match="data.height must be 32, got 64"):
        config_lib.validate_config(c, 1)
    c.data.height, c.data.rows = 32, "beam"
    with pytest.raises(config_lib.ConfigError, match="data.rows='beam'"):
        config_lib.validate_config(c, 1)
    c.data.rows = "dataset"
    config_lib.validate_config(c, 1)
    assert datasets.rows(c.data) == "ring"  # the registry's choice for nuScenes
    assert datasets.rows(_config(synthetic_root)) == "elevation"
    # a scan without ring ids, where rows are by ring: named
    with pytest.raises(PL.DataError, match=r"scan\.bin: no ring \(beam\) index per point"):
        PL._rasterize_pair(
            PL._TrainOptions.from_config(c.data, 0),
            {"points": np.ones((4, 4), np.float32), "semantic": None, "instance": None},
            np.random.default_rng(0), 0, "scan.bin",
        )  # fmt: skip
