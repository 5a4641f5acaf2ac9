"""Post-processing (kNN, NLA, RangePost, panoptic grouping) and pictures."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rangeformer_jax import metrics
from rangeformer_jax import postprocess as pp
from rangeformer_jax.data import labels as L
from rangeformer_jax.data import projection as P
from rangeformer_jax.data.pipeline import EvalRecord
from rangeformer_jax.data.targets import panoptic_targets

C = L.SEMANTIC_KITTI.num_classes


# --------------------------------------------------------------------------- oracle ablation


def _oracle(proj: P.RangeProjection) -> np.ndarray:
    """The oracle "model": the rasterized ground truth of the image it is fed."""
    return proj.label


def _predict(points, gt, width, method):
    """Per-point predictions of the oracle with one post-processing method."""
    depth = P.spherical_coords(points, 64, width, *P.KITTI_FOV)[2]
    subs = P.subcloud_indices(len(points), 3 if method.startswith("rangepost") else 1)
    out = np.zeros(len(points), np.int32)
    for idx in subs:
        proj = P.rasterize(points[idx], 64, width, labels=gt[idx])
        img, d = _oracle(proj), depth[idx]
        if method in ("none", "rangepost"):
            out[idx] = img[proj.v, proj.u]  # every KITTI point is placed
        elif method in ("knn", "rangepost+knn"):
            out[idx] = pp.knn(
                proj.image[..., 3],
                img,
                d,
                proj.v,
                proj.u,
                num_classes=C,
                is_winner=proj.is_winner,
            )
        elif method == "nla":
            out[idx] = pp.nla(proj.image[..., 3], img, d, proj.v, proj.u, is_winner=proj.is_winner)
    return out


METHODS = ("none", "knn", "nla", "rangepost", "rangepost+knn")


def test_oracle_postprocessing_ablation(kitti_scans):
    table = {}
    for width in (512, 2048):
        for method in METHODS:
            cm = np.zeros((C, C), np.int64)
            for points, gt, _ in kitti_scans:
                pred = _predict(points, gt, width, method)
                cm += np.asarray(metrics.confusion_matrix(pred, gt, C))
            table[width, method] = float(metrics.miou_present(cm))
    print("\noracle point-level mIoU (classes present in the 3 scans), %")
    print("| method | " + " | ".join(f"64x{w}" for w in (512, 2048)) + " |")
    print("|---|---|---|")
    for m in METHODS:
        print(f"| {m} | " + " | ".join(f"{100 * table[w, m]:.2f}" for w in (512, 2048)) + " |")
    for w in (512, 2048):
        none = table[w, "none"]
        assert none < 0.97  # occlusion really costs the plain back-projection something
        assert table[w, "knn"] > none + 0.01
        assert table[w, "rangepost"] > none + 0.01
        assert table[w, "nla"] > none
        assert table[w, "rangepost+knn"] >= table[w, "rangepost"]
    assert table[2048, "none"] > table[512, "none"]  # fewer occluded points at full width


# --------------------------------------------------------------------------- kNN units


def _image(cells, shape=(5, 7)):
    """depth and label images from {(v, u): (depth, label)}; other pixels empty."""
    depth = np.zeros(shape, np.float32)
    label = np.zeros(shape, np.int32)
    for (v, u), (d, lab) in cells.items():
        depth[v, u], label[v, u] = d, lab
    return depth, label


def _knn1(depth, label, d, v=2, u=3, **kw):
    kw.setdefault("num_classes", 6)
    return int(pp.knn(depth, label, np.array([d]), np.array([v]), np.array([u]), **kw)[0])


def test_knn_majority_beats_own_pixel():
    # a pole (label 1) at 5 m wins the pixel; the occluded point at 10 m sits among wall
    # pixels (label 2) at 10.1-10.3 m: 4 wall votes against the own pixel's 1.
    cells = {(2, 3): (5.0, 1)}
    cells.update({p: (10.1 + 0.05 * i, 2) for i, p in enumerate([(1, 3), (3, 3), (2, 2), (2, 4)])})
    depth, label = _image(cells)
    assert _knn1(depth, label, 10.0) == 2
    # the winner itself keeps its prediction by default, and is voted with keep_winners=False
    assert _knn1(depth, label, 5.0) == 1
    assert _knn1(depth, label, 5.0, keep_winners=False, cutoff=10.0) == 2
    # k = 3: centre + 2 walls -> still 2; k = 1: only the centre votes
    assert _knn1(depth, label, 10.0, k=3) == 2
    assert _knn1(depth, label, 10.0, k=1) == 1


def test_knn_cutoff_fallback_to_own_pixel():
    # every neighbour is 10 m behind: beyond the cutoff, only the centre votes
    cells = {(2, 3): (5.0, 4)}
    cells.update({p: (20.0, 2) for p in [(1, 3), (3, 3), (2, 2), (2, 4), (1, 2)]})
    depth, label = _image(cells)
    assert _knn1(depth, label, 10.0) == 4
    assert _knn1(depth, label, 10.0, cutoff=None) == 2  # no cutoff: the 5 walls win
    # own pixel predicted as the ignore class: nobody may vote; we keep the pixel's
    # prediction (0) where the peers' argmax(counts[1:]) + 1 would say class 1
    label[2, 3] = 0
    assert _knn1(depth, label, 10.0) == 0


def test_knn_empty_pixels_do_not_vote():
    # labels painted on empty pixels (depth 0) near a point at 0.5 m: |0 - 0.5| < cutoff,
    # so they would vote if empties counted
    depth = np.zeros((5, 7), np.float32)
    label = np.full((5, 7), 3, np.int32)
    depth[2, 3], label[2, 3] = 0.2, 1
    assert _knn1(depth, label, 0.5) == 1
    # a pixel outside the image is empty as well (corner point)
    depth2 = np.zeros((5, 7), np.float32)
    depth2[0, 0], label[0, 0] = 0.2, 5
    assert _knn1(depth2, label, 0.5, v=0, u=0) == 5


def test_knn_tie_goes_to_own_pixel_then_lowest_class():
    cells = {(2, 3): (5.0, 4), (1, 3): (10.1, 2), (3, 3): (10.1, 3), (2, 2): (10.2, 4)}
    depth, label = _image(cells)
    # votes: own 4, 2, 3, 4 -> 4 (2 votes) wins outright
    assert _knn1(depth, label, 10.0) == 4
    label[2, 2] = 3  # own 4, 2, 3, 3 -> 3
    assert _knn1(depth, label, 10.0) == 3
    label[2, 2] = 5  # own 4, 2, 3, 5: four-way tie -> own pixel 4
    assert _knn1(depth, label, 10.0) == 4
    label[2, 3] = 0  # own ignored; 2, 3, 5 tie -> lowest class id
    assert _knn1(depth, label, 10.0) == 2


def _knn_reference(depth, pred, pd, pv, pu, k, window, sigma, cutoff, c):
    """Per-point loop implementation of the documented rules (independent of the code)."""
    r = window // 2
    offs = [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]
    offs.sort(key=lambda o: (o[0] ** 2 + o[1] ** 2, o[0], o[1]))
    g = np.array([np.exp(-(dy * dy + dx * dx) / (2 * sigma**2)) for dy, dx in offs])
    w = 1 - g / g.sum()
    h, wd = depth.shape
    out = []
    for i in range(len(pd)):
        cand = []
        for j, (dy, dx) in enumerate(offs):
            y, x = pv[i] + dy, pu[i] + dx
            if j == 0:
                cand.append((0.0, j, pred[y, x]))
            elif 0 <= y < h and 0 <= x < wd and depth[y, x] > 0:
                cand.append((abs(float(depth[y, x]) - pd[i]) * w[j], j, pred[y, x]))
        cand.sort()
        votes = [lab for dist, _, lab in cand[:k] if dist <= cutoff and lab != 0]
        own = pred[pv[i], pu[i]]
        counts = np.bincount(np.array(votes, np.int64), minlength=c)
        out.append(own if counts[own] == counts.max() else int(np.argmax(counts)))
    return np.array(out)


@pytest.mark.parametrize("k,window,cutoff", [(5, 5, 1.0), (7, 7, 2.0), (3, 3, 0.5)])
def test_knn_matches_per_point_reference(k, window, cutoff):
    rng = np.random.default_rng(k)
    h, w, n = 8, 16, 300
    depth = rng.uniform(5, 8, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.3] = 0
    pred = rng.integers(0, 5, (h, w)).astype(np.int32)
    pv, pu = rng.integers(0, h, n), rng.integers(0, w, n)
    pd = rng.uniform(5, 8, n).astype(np.float32)
    got = pp.knn(
        depth,
        pred,
        pd,
        pv,
        pu,
        k=k,
        window=window,
        cutoff=cutoff,
        num_classes=5,
        keep_winners=False,
    )
    want = _knn_reference(depth, pred, pd, pv, pu, k, window, 1.0, cutoff, 5)
    np.testing.assert_array_equal(got, want)
    # the default path: winners (range == their pixel's depth) keep the pixel's prediction,
    # every other point is voted as above
    win = rng.random(n) < 0.4
    pd_w = np.where(win, depth[pv, pu], pd).astype(np.float32)
    win &= depth[pv, pu] > 0
    got_w = pp.knn(depth, pred, pd_w, pv, pu, k=k, window=window, cutoff=cutoff, num_classes=5)
    want_w = _knn_reference(depth, pred, pd_w, pv, pu, k, window, 1.0, cutoff, 5)
    assert win.any() and (~win).any()
    np.testing.assert_array_equal(got_w[win], pred[pv, pu][win])
    np.testing.assert_array_equal(got_w[~win], want_w[~win])
    # points outside the image get the fill value; the others are unchanged
    pv2 = pv.copy()
    pv2[:10] = -1
    got2 = pp.knn(
        depth,
        pred,
        pd,
        pv2,
        pu,
        k=k,
        window=window,
        cutoff=cutoff,
        num_classes=5,
        keep_winners=False,
        fill=-1,
    )
    assert (got2[:10] == -1).all()
    np.testing.assert_array_equal(got2[10:], got[10:])


def test_knn_bad_input_names_argument():
    depth, label = _image({(2, 3): (5.0, 1)})
    with pytest.raises(ValueError, match="pred_image"):
        pp.knn(depth, label[:, :3], np.ones(1), np.zeros(1, int), np.zeros(1, int), num_classes=6)
    with pytest.raises(ValueError, match="window"):
        pp.knn(
            depth, label, np.ones(1), np.zeros(1, int), np.zeros(1, int), num_classes=6, window=4
        )
    with pytest.raises(ValueError, match="outside"):
        pp.knn(depth, label, np.ones(1), np.array([9]), np.zeros(1, int), num_classes=6)
    with pytest.raises(ValueError, match=r"\[0, 6\)"):
        pp.knn(depth, label + 9, np.ones(1), np.zeros(1, int), np.zeros(1, int), num_classes=6)


def test_nla_nearest_range_label():
    cells = {(2, 3): (5.0, 1), (1, 3): (10.3, 2), (3, 3): (9.0, 3), (2, 2): (11.0, 4)}
    depth, label = _image(cells)
    label[2, 4] = 5  # painted on an empty pixel (depth 0): must be ignored
    pv, pu = np.array([2, 2, 2]), np.array([3, 3, 3])
    pd = np.array([10.0, 5.0, 9.5], np.float32)
    # occluded at 10 m -> 10.3 (label 2); the winner at 5 m -> its pixel; 9.5 m -> 9.0 (3)
    np.testing.assert_array_equal(pp.nla(depth, label, pd, pv, pu), [2, 1, 3])
    # an explicit winner flag wins even when the range does not match the pixel exactly
    got = pp.nla(depth, label, pd, pv, pu, is_winner=np.array([True, False, False]))
    np.testing.assert_array_equal(got, [1, 1, 3])
    # window 1: only the own pixel exists
    np.testing.assert_array_equal(pp.nla(depth, label, pd, pv, pu, window=1), [1, 1, 1])
    # a point outside the image -> fill
    assert pp.nla(depth, label, pd[:1], np.array([-1]), np.array([-1]), fill=-7)[0] == -7


# --------------------------------------------------------------------------- panoptic


def test_find_centers_nms_threshold_mask_wrap():
    hm = np.zeros((6, 20), np.float32)
    hm[2, 5], hm[3, 6] = 0.9, 0.5  # 0.5 is inside 0.9's 5x5 window: suppressed
    hm[1, 14] = 0.7
    hm[4, 0], hm[4, 19] = 0.3, 0.6  # neighbours only across the 360° seam
    hm[5, 10] = 0.05  # under the threshold
    v, u, s = pp.find_centers(hm)
    assert list(zip(v, u, strict=True)) == [(2, 5), (1, 14), (4, 19), (4, 0)]
    np.testing.assert_allclose(s, [0.9, 0.7, 0.6, 0.3])
    v, u, _ = pp.find_centers(hm, wrap=True)
    assert list(zip(v, u, strict=True)) == [(2, 5), (1, 14), (4, 19)]
    v, u, _ = pp.find_centers(hm, top_k=2)
    assert list(zip(v, u, strict=True)) == [(2, 5), (1, 14)]
    mask = np.ones_like(hm, bool)
    mask[2, 5] = False  # masked pixels neither become centres nor suppress others
    v, u, _ = pp.find_centers(hm, mask=mask)
    assert (3, 6) in list(zip(v, u, strict=True)) and (2, 5) not in list(zip(v, u, strict=True))


def test_merge_centers_greedy():
    c = np.array([[0, 0], [0.3, 0], [5, 5], [0.6, 0], [5.2, 5]], np.float32)
    s = np.array([0.5, 0.9, 0.8, 0.4, 0.1])
    kept, ks = pp.merge_centers(c, s, radius=0.5)
    np.testing.assert_allclose(kept, [[0.3, 0], [5, 5]])
    np.testing.assert_allclose(ks, [0.9, 0.8])
    kept, _ = pp.merge_centers(c, s, radius=0.5, top_k=1)
    assert kept.shape == (1, 2)


def _gt_instances(points, sem, inst):
    """Per-point gt centres (mean XY of each (class, instance) of thing points) and offsets."""
    thing = np.isin(sem, L.SEMANTIC_KITTI.thing_ids)
    key = sem.astype(np.int64) << 32 | inst.astype(np.int64)
    uniq, inv = np.unique(key[thing], return_inverse=True)
    cnt = np.bincount(inv)
    centres = np.stack([np.bincount(inv, points[thing, d]) / cnt for d in (0, 1)], -1)
    offset = np.zeros((len(points), 2), np.float32)
    offset[thing] = centres[inv] - points[thing, :2]
    return centres.astype(np.float32), offset, thing


def _pq(pred_sem, pred_inst, gt_sem, gt_inst):
    ev = metrics.PanopticEvaluator.from_labels(L.SEMANTIC_KITTI)
    ev.add(pred_sem, pred_inst, gt_sem, gt_inst)
    return ev.results(present_only=True)


def test_group_instances_recovers_real_scan(kitti_scans):
    points, sem, inst = kitti_scans[0]
    centres, offset, thing = _gt_instances(points, sem, inst)
    assert len(centres) >= 5  # the scan really has several thing instances
    # corrupt 20% of the thing points' classes: the instance vote must restore them
    rng = np.random.default_rng(0)
    noisy = sem.copy()
    flip = thing & (rng.random(len(sem)) < 0.2)
    noisy[flip] = np.where(sem[flip] == 1, 4, 1)
    pred_inst, pred_sem = pp.group_instances(
        points, noisy, centres, offset, L.SEMANTIC_KITTI.thing_ids
    )
    assert (pred_inst[~thing] == 0).all() and (pred_inst[thing] >= 1).all()
    assert (pred_sem[thing] == sem[thing]).mean() > 0.99
    np.testing.assert_array_equal(pred_sem[~thing], sem[~thing])
    res = _pq(pred_sem, pred_inst, sem, inst)
    assert res["PQ_th"] > 0.97 and res["PQ"] > 0.97
    # without offsets, instances merge/split: the grouping really uses them
    bad_inst, _ = pp.group_instances(
        points, sem, centres, np.zeros_like(offset), L.SEMANTIC_KITTI.thing_ids
    )
    assert _pq(sem, bad_inst, sem, inst)["PQ_th"] < res["PQ_th"]
    # no centres: nothing is grouped
    none_inst, none_sem = pp.group_instances(
        points, sem, np.zeros((0, 2)), offset, L.SEMANTIC_KITTI.thing_ids
    )
    assert (none_inst == 0).all() and (none_sem == sem).all()


def test_panoptic_from_views_ground_truth_heads(kitti_scans):
    """RangePost record (3 sub-cloud views) with gt heatmap / offset / semantics -> PQ ≈ 1."""
    points, sem, inst = kitti_scans[0]
    n, n_max, h, w = len(points), len(points) + 100, 64, 1024
    heat, off, label, proj_idx = [], [], [], []
    rec = EvalRecord(
        range_image=None, label=None, range=None, proj_idx=None,
        point_view=np.full(n_max, -1, np.int32), point_v=np.full(n_max, -1, np.int32),
        point_u=np.full(n_max, -1, np.int32), point_range=None, point_label=None,
        point_mask=np.arange(n_max) < n, num_points=n, points=np.zeros((n_max, 4), np.float32),
    )  # fmt: skip
    rec.points[:n] = points
    for z, idx in enumerate(P.subcloud_indices(n, 3)):
        proj = P.rasterize(points[idx], h, w, labels=sem[idx])
        inst_img = P.gather_image(inst[idx], proj.proj_idx, 0)
        hm, of, _ = panoptic_targets(
            proj.image[..., :3], proj.label, inst_img, L.SEMANTIC_KITTI.thing_ids, 0.5
        )
        heat.append(hm[..., None])
        off.append(of)
        label.append(proj.label)
        proj_idx.append(np.where(proj.proj_idx >= 0, idx[proj.proj_idx], -1))
        placed = proj.v >= 0
        rec.point_view[idx[placed]] = z
        rec.point_v[idx[placed]] = proj.v[placed]
        rec.point_u[idx[placed]] = proj.u[placed]
    outputs = {"heatmap": np.stack(heat), "offset": np.stack(off)}
    pred_views = np.stack(label)
    inst_a, sem_a = pp.panoptic_from_views(
        outputs, pred_views, rec, L.SEMANTIC_KITTI, return_semantic=True
    )
    assert inst_a.shape == (n_max,) and (inst_a[n:] == 0).all()
    res = _pq(sem_a[:n], inst_a[:n], sem, inst)
    assert res["PQ_th"] > 0.95, res["PQ_th"]
    # occluded background points inherit a car pixel's class and offset; without the
    # distance limit they join far-away instances and flip their class vote
    inst_c, sem_c = pp.panoptic_from_views(
        outputs, pred_views, rec, L.SEMANTIC_KITTI, max_distance=None, return_semantic=True
    )
    assert _pq(sem_c[:n], inst_c[:n], sem, inst)["PQ_th"] < res["PQ_th"]
    # same result without proj_idx in the record (recomputed from the points)
    rec.proj_idx = np.stack(proj_idx)
    inst_b = pp.panoptic_from_views(outputs, pred_views, rec, L.SEMANTIC_KITTI)
    np.testing.assert_array_equal(inst_a, inst_b)
    with pytest.raises(ValueError, match="points"):
        pp.panoptic_from_views(
            outputs, pred_views, dataclasses.replace(rec, points=None), L.SEMANTIC_KITTI
        )


# --------------------------------------------------------------------------- pictures


def test_viz_writes_png(kitti_scans, tmp_path):
    import matplotlib.image as mpimg

    from rangeformer_jax import viz

    points, sem, _ = kitti_scans[0]
    proj = P.rasterize(points, 64, 512, labels=sem)
    pred = proj.label.copy()
    pred[:, :100] = np.where(pred[:, :100] > 0, 9, 0)  # some errors to show
    paths = [
        viz.save_png(
            viz.range_image_figure(proj.image[..., 3], pred, proj.label, L.SEMANTIC_KITTI),
            tmp_path / "a" / "range.png",
        ),
        viz.save_png(
            viz.range_image_figure(proj.image[..., 3], pred, None, L.SEMANTIC_KITTI),
            tmp_path / "range_nogt.png",
        ),
        viz.save_png(viz.bev_figure(points, sem, L.SEMANTIC_KITTI), tmp_path / "bev.png"),
    ]
    for path in paths:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(path)
        assert img.shape[0] > 200 and img.shape[1] > 400
        colours = np.unique((img[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
        assert len(colours) > 8
    # the class colours really are drawn: the road colour appears in the BEV picture
    bev = (mpimg.imread(paths[2])[..., :3] * 255).round().astype(np.int64)
    road = L.SEMANTIC_KITTI.color_lut()[9].astype(np.int64)
    assert (np.abs(bev - road).sum(-1) == 0).sum() > 1000
    with pytest.raises(ValueError, match="png"):
        viz.save_png(viz.bev_figure(points, sem, L.SEMANTIC_KITTI), tmp_path / "x.jpg")


@pytest.mark.parametrize("width", [512, 2048])
def test_every_legend_lies_inside_its_figure(width):
    """All 19 classes present (the longest legend): each legend's drawn box is inside the
    figure, at the notebook's 64x512 as at the full 64x2048."""
    from rangeformer_jax import viz

    rng = np.random.default_rng(0)
    classes = np.arange(1, L.SEMANTIC_KITTI.num_classes)
    pred = rng.choice(classes, (64, width)).astype(np.int32)
    depth = rng.uniform(1, 50, (64, width)).astype(np.float32)
    pts = rng.normal(0, 10, (5000, 4)).astype(np.float32)
    figures = [
        viz.range_image_figure(depth, pred, pred, L.SEMANTIC_KITTI),
        viz.bev_figure(pts, rng.choice(classes, 5000), L.SEMANTIC_KITTI, extent=40.0),
    ]
    for fig in figures:
        renderer = viz._renderer(fig)
        fig.draw(renderer)
        (legend,) = fig.legends
        box, page = legend.get_window_extent(renderer), fig.bbox
        assert len(legend.get_texts()) == len(classes)
        assert page.x0 <= box.x0 and box.x1 <= page.x1, (box, page)
        assert page.y0 <= box.y0 and box.y1 <= page.y1, (box, page)
        for ax in fig.axes:  # the legend does not cover the pictures
            assert ax.get_window_extent(renderer).y0 >= box.y1 - 1.0
