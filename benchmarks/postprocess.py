"""Post-processing: the oracle ablation (paper's post-processing table, model-free) and
kNN speed against the peers' unfold-based method.

    python benchmarks/postprocess.py [--data DIR] [--repeats 10]

`--data` defaults to `$RANGEFORMER_SHARED_DATA/semantickitti` (`../shared/data` without it).

(a) An oracle "model" returns the rasterized ground truth of whatever image it is fed,
so every error is a back-projection error (occluded points inherit their pixel's label).
Point-level mIoU (classes present in the scans) over the scans of sequence 00, at 64×512
and 64×2048, for: no post-processing, kNN (ours: winners keep their prediction), kNN with
every point voted (RangeNet++), NLA, RangePost (3 sub-clouds i::3, each with its own
oracle image), RangePost + kNN (kNN inside each sub-cloud's image).

(b) kNN time per scan at 64×2048 (k=5, S=5, σ=1, cutoff=1), ours
(`rangeformer_jax.postprocess.knn`, every point voted, and the default) against the
RangeNet++ `KNN` module (torch: F.unfold of the range and label images, columns indexed by
each point's pixel, |Δr|·inverted Gaussian, topk, cutoff, scatter_add vote) written here,
same scans, same process; also the fraction of points where both agree. Times are medians
of `--repeats` calls after a warm-up call (`benchmarks/common.py`).
"""

from __future__ import annotations

import argparse
import functools
import pathlib
import sys

import numpy as np

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/postprocess.py`
    import common

from rangeformer_jax import metrics
from rangeformer_jax import postprocess as pp
from rangeformer_jax.data import labels as L
from rangeformer_jax.data import projection as P
from rangeformer_jax.data import semantic_kitti as sk

C = L.SEMANTIC_KITTI.num_classes
METHODS = ("none", "knn", "knn (all points)", "nla", "rangepost", "rangepost+knn")


def oracle_predict(points, gt, width, method, height=64, fov=P.KITTI_FOV, ring=None):
    """Per-point labels of an oracle "model" (the rasterized ground truth of each image it
    is fed) after post-processing `method`, at height x width with vertical field of view
    `fov`, or with rows by ring when `ring` (N,) is given."""
    depth = P.spherical_coords(points, height, width, *fov)[2]
    subs = P.subcloud_indices(len(points), 3 if method.startswith("rangepost") else 1)
    out = np.zeros(len(points), np.int32)
    for idx in subs:
        sub_ring = None if ring is None else ring[idx]
        proj = P.rasterize(points[idx], height, width, *fov, labels=gt[idx], ring=sub_ring)
        img, d, dimg = proj.label, depth[idx], proj.image[..., 3]  # oracle = gt raster
        if method in ("none", "rangepost"):
            out[idx] = np.where(proj.in_view, img[proj.v, proj.u], 0)  # each point's pixel
        elif method in ("knn", "rangepost+knn", "knn (all points)"):
            out[idx] = pp.knn(
                dimg,
                img,
                d,
                proj.v,
                proj.u,
                num_classes=C,
                keep_winners=method != "knn (all points)",
                is_winner=proj.is_winner,
            )
        elif method == "nla":
            out[idx] = pp.nla(dimg, img, d, proj.v, proj.u, is_winner=proj.is_winner)
    return out


def oracle_miou(scans, width, method, height=64, fov=P.KITTI_FOV, rings=None) -> float:
    """Point-level mIoU % (classes present) of `oracle_predict` over scans [(points, train
    labels, ...)], with rows by ring where `rings` gives each scan's (N,) ring."""
    cm = np.zeros((C, C), np.int64)
    for i, (pts, gt, *_) in enumerate(scans):
        ring = None if rings is None else rings[i]
        pred = oracle_predict(pts, gt, width, method, height, fov, ring)
        cm += np.bincount(gt * C + pred, minlength=C * C).reshape(C, C)
    return 100 * float(metrics.miou_present(cm))


def ablation(scans):
    rows = {(w, m): oracle_miou(scans, w, m) for w in (512, 2048) for m in METHODS}
    lines = ["| post-processing (oracle) | 64×512 | 64×2048 |", "|---|---|---|"]
    lines += [f"| {m} | {rows[512, m]:.2f} | {rows[2048, m]:.2f} |" for m in METHODS]
    ok = all(
        rows[w, "knn"] > rows[w, "none"]
        and rows[w, "rangepost"] > rows[w, "none"]
        and rows[w, "rangepost+knn"] >= rows[w, "rangepost"]
        for w in (512, 2048)
    )
    lines.append(
        "\ntarget: kNN and RangePost each beat none, RangePost + kNN >= RangePost, at both "
        f"sizes: {'met' if ok else 'NOT met'}"
    )
    return "\n".join(lines)


def peer_knn_torch(
    proj_range, unproj_range, proj_argmax, px, py, k=5, search=5, sigma=1.0, cutoff=1.0, nclasses=C
):
    """RangeNet++ `KNN.forward`, re-written from its description (torch, CPU)."""
    import torch
    import torch.nn.functional as F

    h, w = proj_range.shape
    pad = (search - 1) // 2
    ax = torch.arange(search, dtype=torch.float32) - (search - 1) / 2
    g = torch.exp(-(ax[:, None] ** 2 + ax[None, :] ** 2) / (2 * sigma**2))
    inv_gauss = (1 - g / g.sum()).reshape(1, -1, 1)
    unf_r = F.unfold(proj_range[None, None], kernel_size=(search, search), padding=(pad, pad))
    idx = py * w + px
    r = unf_r[:, :, idx]
    r[r < 0] = float("inf")
    center = (search * search - 1) // 2
    r[:, center, :] = unproj_range
    dist = torch.abs(r - unproj_range) * inv_gauss
    _, knn_idx = dist.topk(k, dim=1, largest=False, sorted=False)
    unf_l = F.unfold(
        proj_argmax[None, None].float(), kernel_size=(search, search), padding=(pad, pad)
    ).long()
    knn_lab = torch.gather(unf_l[:, :, idx], 1, knn_idx)
    if cutoff > 0:
        knn_lab[torch.gather(dist, 1, knn_idx) > cutoff] = nclasses
    onehot = torch.zeros((1, nclasses + 1, idx.shape[0]), dtype=torch.float32)
    onehot.scatter_add_(1, knn_lab, torch.ones_like(knn_lab, dtype=torch.float32))
    return onehot[:, 1:-1].argmax(dim=1)[0] + 1


def timing(scans, repeats):
    import torch

    torch.set_num_threads(1)  # ours is single-threaded numpy
    ours_all, ours_def, peer, agree, explained, n_pts = [], [], [], [], [], 0
    for pts, gt, _ in scans:
        proj = P.rasterize(pts, 64, 2048, labels=gt)
        d = P.spherical_coords(pts, 64, 2048, *P.KITTI_FOV)[2]
        dimg, lab = proj.image[..., 3], proj.label
        win = proj.is_winner
        # peers: empty pixels at -1 in the range image, argmax image of the model
        t_range = torch.from_numpy(np.where(proj.mask, dimg, -1).astype(np.float32))
        t_lab = torch.from_numpy(lab.astype(np.int64))
        t_d = torch.from_numpy(d)
        t_u = torch.from_numpy(proj.u.astype(np.int64))
        t_v = torch.from_numpy(proj.v.astype(np.int64))

        def median(fn):
            r = common.timed(fn, repeats)
            return r.wall, r.result

        t_p, res_p = median(functools.partial(peer_knn_torch, t_range, t_d, t_lab, t_u, t_v))
        ours = functools.partial(pp.knn, dimg, lab, d, proj.v, proj.u, num_classes=C)
        t_a, res_a = median(functools.partial(ours, keep_winners=False))
        t_o, _ = median(functools.partial(ours, is_winner=win))
        peer.append(t_p)
        ours_all.append(t_a)
        ours_def.append(t_o)
        res_p = res_p.numpy()
        agree.append(float(np.mean(res_p == res_a)))
        # documented differences: our fallback to the own pixel where the peers say 1,
        # and ties going to the own pixel's prediction
        own = lab[proj.v, proj.u]
        explained.append(float(np.mean((res_p != res_a) & (res_a == own))))
        n_pts += len(pts)
    p, a, o = (float(np.mean(x)) * 1e3 for x in (peer, ours_all, ours_def))
    return "\n".join(
        [
            f"kNN at 64x2048, k=5 S=5 sigma=1 cutoff=1, {len(scans)} scans "
            f"({n_pts // len(scans)} points each), median of {repeats}, 1 thread:",
            f"  peers (RangeNet++ unfold, torch {torch.__version__}): {p:8.1f} ms/scan",
            f"  ours, every point voted (numpy):             {a:8.1f} ms/scan  "
            f"ratio peers/ours = {p / a:.2f}x",
            f"  ours, default (occluded points voted):       {o:8.1f} ms/scan  "
            f"ratio peers/ours = {p / o:.2f}x",
            f"  labels equal to the peers' (every point voted): {100 * np.mean(agree):.3f}%; "
            f"the other {100 - 100 * np.mean(agree):.3f}% keep their own pixel's prediction "
            f"(fallback / tie rule): {100 * np.mean(explained):.3f}%",
        ]
    )


def load_scans(data: pathlib.Path):
    """The real scans of sequence 00 under `data`: [(points, train labels, instances)]."""
    seq = data / "sequences" / "00"
    files = sorted((seq / "velodyne").glob("*.bin"))
    if not files:
        sys.exit(f"no scans under {seq / 'velodyne'}")
    scans = []
    for f in files:
        pts = sk.read_scan(f)
        sem, inst = sk.read_label(seq / "labels" / (f.stem + ".label"), len(pts))
        scans.append((pts, L.remap(sem, L.SEMANTIC_KITTI), inst))
    return scans


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(common.kitti_root()))
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    scans = load_scans(pathlib.Path(args.data))
    print(f"(a) oracle post-processing ablation, point-level mIoU %, {len(scans)} scans\n")
    print(ablation(scans))
    print("\n(b)")
    print(timing(scans, args.repeats))


if __name__ == "__main__":
    main()
