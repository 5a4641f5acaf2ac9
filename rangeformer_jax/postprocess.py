"""Post-processing of range-view predictions: kNN, NLA and panoptic grouping (paper §3.2
"RangePost", appendix "Post-Processing Configuration").

All functions are vectorised numpy (no Python loop over points) and work on any number
of points, so they need no padding or per-shape compilation.

Range-image conventions (those of `rangeformer_jax.data.projection`): a pixel is empty
where its depth is <= 0 or not finite; every point carries its pixel (v, u), -1 for
points that are not in the image (dropped, padding, another view or sub-cloud); those
points get `fill` in every per-point output.

kNN (RangeNet++, paper appendix "Post-Processing Configuration"): for each point, the
S×S window around its pixel; distance = |r_neighbour − r_point| · (1 − g) with g the
normalised S×S Gaussian of the window offsets (the "inverted Gaussian": far offsets
weigh more); the window centre always counts as the point's own pixel at distance 0
(RangeNet++ writes the point's own range into the centre), so it votes with its pixel's
prediction; the k nearest vote, except neighbours farther than `cutoff`, empty pixels
and ignore-class (0) labels. Differences from the peers' implementation:
  * by default (`keep_winners=True`) only occluded points are voted; a point that won
    its pixel keeps that pixel's prediction (the peers vote every point: with the oracle
    below, voting winners costs 1.8 mIoU at 64×2048 and 5 after RangePost);
  * when no vote is left (every candidate beyond the cutoff, empty, or labelled 0), the
    point keeps its own pixel's prediction; the peers' `argmax(counts[1:]) + 1` gives
    class 1 ("car") there;
  * ties in the k-selection go to the offset nearest the centre (then row-major order),
    not torch.topk's unspecified order; ties in the vote go to the point's own pixel
    prediction when it is among the tied classes, else to the lowest class id.

With `rule="peer"` the vote is RangeNet++'s / CENet's `KNN.py` as written: every point is
voted, the window reaches past the image's edges into zero padding (range 0, label 0:
finite distances that can take a neighbour's place), no vote left gives class 1, and ties
go to the lowest class id (the k nearest: to the first in the window's row-major order).

NLA (FIDNet): a point that won its pixel takes the pixel's label; any other point takes
the label of the occupied window pixel whose depth is nearest its own range (ties: the
offset nearest the centre).

Panoptic grouping (Panoptic-PolarNet style, adapted to the range view):
  1. centre candidates = local maxima of the predicted heatmap over the range image
     (max-pool `nms_kernel`×`nms_kernel`), above `threshold`, only at occupied pixels
     predicted as a thing class (the heatmap loss only trains thing pixels), best
     `top_k` per image;
  2. each candidate's centre = the XY of the point that won the pixel + the pixel's
     predicted offset (the offset target is centre − xy, `losses.panoptic_targets`);
  3. a range image shows one object at many pixels and RangePost / STR give several
     images of a scan, so candidates are merged in BEV: greedily by score, a candidate
     within `merge_radius` metres of a kept one is dropped; the best `top_k` are kept;
  4. thing points shifted by their offsets go to the nearest centre (instance ids
     1..K, 0 for stuff / unplaced points); each instance's class is the majority of its
     points' semantic predictions (ties: lowest class id), written back to them;
     `panoptic_from_views` leaves thing points farther than `max_distance` (3 m) from
     every centre without an instance (occluded points inherit a foreground pixel's
     offset and would otherwise join far-away instances).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from rangeformer_jax.data import labels as labels_lib
from rangeformer_jax.data import pipeline, projection

IGNORE_ID = labels_lib.IGNORE_ID
_MAX_WINDOW = 15  # window index fits in the low 8 bits of the kNN sort key


# --------------------------------------------------------------------------- helpers


KNN_RULES = ("ours", "peer")


def _window(window: int) -> tuple[np.ndarray, np.ndarray]:
    """Offsets (dy, dx) of an S×S window, centre first, then by distance from the centre
    (ties row-major): position in this order breaks every tie in kNN / NLA."""
    if not (isinstance(window, (int, np.integer)) and window >= 1 and window % 2 == 1):
        raise ValueError(f"window must be an odd integer >= 1, got {window!r}")
    if window > _MAX_WINDOW:
        raise ValueError(f"window must be <= {_MAX_WINDOW}, got {window}")
    r = window // 2
    dy, dx = (a.reshape(-1) for a in np.mgrid[-r : r + 1, -r : r + 1])
    order = np.lexsort((dx, dy, dy * dy + dx * dx))
    return dy[order], dx[order]


def inverted_gaussian(window: int, sigma: float) -> np.ndarray:
    """[S*S] float32 weights 1 − g of the window offsets (in `_window` order), with g the
    S×S Gaussian of std `sigma` normalised to sum 1 (RangeNet++'s kernel)."""
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    dy, dx = _window(window)
    g = np.exp(-(dy * dy + dx * dx) / (2.0 * sigma * sigma))
    return (1.0 - g / g.sum()).astype(np.float32)


def _check_inputs(name, depth, pred, point_depth, point_v, point_u, num_classes=None):
    depth = np.asarray(depth)
    pred = np.asarray(pred)
    if depth.ndim != 2:
        raise ValueError(f"{name}: range_image_depth must be [H, W], got shape {depth.shape}")
    if pred.shape != depth.shape:
        raise ValueError(
            f"{name}: pred_image shape {pred.shape} != range_image_depth shape {depth.shape}"
        )
    if not np.issubdtype(pred.dtype, np.integer):
        raise ValueError(f"{name}: pred_image must hold integer class ids, got {pred.dtype}")
    pd, pv, pu = (np.asarray(a).reshape(-1) for a in (point_depth, point_v, point_u))
    if not (pd.shape == pv.shape == pu.shape):
        raise ValueError(
            f"{name}: point_depth {pd.shape}, point_v {pv.shape}, point_u {pu.shape} must "
            "have the same length"
        )
    h, w = depth.shape
    ok = pv >= 0
    if ok.any():
        bad = ok & ((pv >= h) | (pu < 0) | (pu >= w))
        if bad.any():
            raise ValueError(
                f"{name}: {int(bad.sum())} points have a pixel outside the {h}x{w} image "
                "(point_v / point_u)"
            )
    if num_classes is not None and pred.size and (pred.min() < 0 or pred.max() >= num_classes):
        raise ValueError(
            f"{name}: pred_image ids must be in [0, {num_classes}), got "
            f"[{pred.min()}, {pred.max()}]"
        )
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    return depth, pred, pd.astype(np.float32), pv, pu, ok


def _gather_windows(depth, pred, pv, pu, window):
    """Window depths and labels around each point's pixel: (S*S, n) each, rows in
    `_window` order (centre first); pixels outside the image read as empty (depth 0,
    label 0). Window-major so that reductions over the window run along axis 0, which
    numpy vectorises over the points."""
    dy, dx = _window(window)
    r = window // 2
    h, w = depth.shape
    wp = w + 2 * r
    dpad = np.zeros((h + 2 * r, wp), np.float32)
    dpad[r : r + h, r : r + w] = depth
    lpad = np.zeros((h + 2 * r, wp), pred.dtype)
    lpad[r : r + h, r : r + w] = pred
    base = (pv.astype(np.int64) + r) * wp + (pu + r)
    idx = (dy * wp + dx)[:, None] + base[None, :]
    return np.take(dpad.reshape(-1), idx), np.take(lpad.reshape(-1), idx)


# --------------------------------------------------------------------------- kNN / NLA


def knn(
    range_image_depth: np.ndarray,
    pred_image: np.ndarray,
    point_depth: np.ndarray,
    point_v: np.ndarray,
    point_u: np.ndarray,
    *,
    k: int = 5,
    window: int = 5,
    sigma: float = 1.0,
    cutoff: float | None = 1.0,
    num_classes: int,
    keep_winners: bool = True,
    is_winner: np.ndarray | None = None,
    fill: int = IGNORE_ID,
    rule: str = "ours",
) -> np.ndarray:
    """RangeNet++ kNN refinement of per-point labels (module docstring for the rules).

    Args:
      range_image_depth: [H, W] depth in metres (<= 0 / non-finite = empty pixel).
      pred_image: [H, W] int predicted class per pixel, ids in [0, num_classes).
      point_depth: (N,) range of every point (metres).
      point_v, point_u: (N,) pixel of every point, -1 for points not in the image.
      k, window, sigma, cutoff: RangeNet++ k=5, S=5, σ=1, cutoff=1 m (CENet 7, 7, 1, 2);
        cutoff None or <= 0 disables it.
      num_classes: number of classes including the ignore class 0.
      keep_winners: True (default): the points that won their pixel keep its prediction
        and only the occluded points are voted; False: every point is voted, as in
        RangeNet++. Voting the winners overrides the network's own answer at its own
        pixel with its neighbours': in sparse images (RangePost sub-clouds at 64×2048)
        that costs more than it gains (see benchmarks/postprocess.py).
      is_winner: optional (N,) bool winners (`RangeProjection.is_winner`); without it a
        point whose range equals its pixel's depth (relative 1e-5) is the winner.
      fill: label of the points not in the image.
      rule: "ours" (the rules above) or "peer" (KNN.py's: `keep_winners` and `is_winner`
        are then unused, every point is voted).
    Returns:
      (N,) int32 refined labels.
    """
    if rule not in KNN_RULES:
        raise ValueError(f"knn: rule={rule!r}: choose from {KNN_RULES}")
    depth, pred, pd, pv, pu, ok = _check_inputs(
        "knn", range_image_depth, pred_image, point_depth, point_v, point_u, num_classes
    )
    if not (isinstance(k, (int, np.integer)) and k >= 1):
        raise ValueError(f"knn: k must be an integer >= 1, got {k!r}")
    weights = inverted_gaussian(window, sigma)
    s2 = window * window
    if k > s2:
        raise ValueError(f"knn: k={k} exceeds the {window}x{window} window ({s2} pixels)")
    if is_winner is not None:
        is_winner = np.asarray(is_winner, bool).reshape(-1)
        if is_winner.shape != pd.shape:
            raise ValueError(f"knn: is_winner has shape {is_winner.shape}, expected {pd.shape}")
    out = np.full(pd.shape[0], fill, np.int32)
    sel = np.flatnonzero(ok)
    if sel.size == 0:
        return out
    pv, pu, pd = np.take(pv, sel), np.take(pu, sel), np.take(pd, sel)
    if rule == "peer":
        out[sel] = _knn_vote_peer(depth, pred, pd, pv, pu, k, window, sigma, cutoff, num_classes)
        return out
    own = pred[pv, pu].astype(np.int32)
    out[sel] = own
    if keep_winners:
        if is_winner is not None:
            occluded = ~np.take(is_winner, sel)
        else:
            pix = depth[pv, pu]
            occluded = np.abs(pix - pd) > 1e-5 * np.maximum(pd, 1.0)
        sub = np.flatnonzero(occluded)
        sel, pv, pu, pd, own = sel[sub], pv[sub], pu[sub], pd[sub], own[sub]
        if sel.size == 0:
            return out
    out[sel] = _knn_vote(depth, pred, pd, pv, pu, own, weights, k, window, cutoff, num_classes)
    return out


def _knn_vote_peer(depth, pred, pd, pv, pu, k, window, sigma, cutoff, num_classes):
    """KNN.py's vote for every given point (module docstring, `rule="peer"`)."""
    r = window // 2
    wy, wx = _window(window)
    row_major = np.argsort((wy + r) * window + wx + r)  # F.unfold's window order
    # Inside the image an empty pixel is "infinitely far"; past its edges the window reads
    # `_gather_windows`' padding, range 0 and label 0, as F.unfold's zero padding (only
    # negative ranges are made infinite).
    nd, nl = _gather_windows(np.where(depth > 0, depth, np.inf), pred, pv, pu, window)
    nd, nl = nd[row_major], nl[row_major].astype(np.int32)
    nd[(window * window) // 2] = pd  # the point's own range at the centre: distance 0
    weights = inverted_gaussian(window, sigma)[row_major, None]
    dist = np.abs(nd - pd[None, :]) * weights
    order = np.argsort(dist, axis=0, kind="stable")[:k]
    cols = np.arange(pd.shape[0])
    lab = nl[order, cols]
    if cutoff is not None and cutoff > 0:
        lab = np.where(dist[order, cols] > np.float32(cutoff), num_classes, lab)
    counts = np.zeros((num_classes + 1, pd.shape[0]), np.int32)
    np.add.at(counts, (lab, np.broadcast_to(cols, lab.shape)), 1)
    # argmax over classes 1 .. K-1 (neither the ignore class nor "beyond the cutoff"),
    # the first on ties: class 1 when nothing votes.
    return (np.argmax(counts[1:num_classes], axis=0) + 1).astype(np.int32)


def _knn_vote(depth, pred, pd, pv, pu, own, weights, k, window, cutoff, num_classes):
    """RangeNet++'s vote for the selected points: the k nearest in range among the window's
    pixels (inverse-Gaussian weighted), within the cutoff, majority class."""
    s2 = window * window
    sel_size = pd.shape[0]
    nd, nl = _gather_windows(depth, pred, pv, pu, window)
    dist = np.abs(nd - pd[None, :])
    dist *= weights[:, None]
    dist[nd <= 0] = np.inf
    dist[0] = 0.0  # the centre is the point itself (RangeNet++)
    # k nearest by k passes of a min-reduction over the window, on exact sort keys
    # (non-negative float32 bits order like uint32, inf last) << 8 | window position, so
    # ties go to the offset nearest the centre and each pass picks one candidate.
    key = dist.view(np.uint32).astype(np.uint64) << np.uint64(8)
    key |= np.arange(s2, dtype=np.uint64)[:, None]
    n = sel_size
    cols = np.arange(n)
    flat_key = key.reshape(-1)
    flat_lab = nl.reshape(-1)
    lab = np.empty((k, n), np.int32)
    val = np.empty((k, n), bool)
    limit = np.inf if cutoff is None or cutoff <= 0 else np.float32(cutoff)
    taken = np.uint64(np.iinfo(np.uint64).max)
    for j in range(k):
        m = np.minimum.reduce(key, axis=0)
        pos = (m & np.uint64(0xFF)).astype(np.int64) * n + cols
        d = (m >> np.uint64(8)).astype(np.uint32).view(np.float32)
        lab[j] = np.take(flat_lab, pos)
        val[j] = d <= limit  # inf (empty) never passes
        flat_key[pos] = taken
    val &= lab != IGNORE_ID
    # vote: count of each candidate's label among the valid candidates (k×k compares)
    count = np.zeros((k, n), np.int32)
    for a in range(k):
        for b in range(k):
            count[a] += (lab[a] == lab[b]) & val[b]
    count *= val
    own_count = np.sum((lab == own) & val, axis=0, dtype=np.int32)
    # best count first, then the lowest class id
    score = count * num_classes + (num_classes - 1 - lab)
    j = np.argmax(score, axis=0)
    top = count[j, cols]
    winner_label = lab[j, cols]
    # own pixel's prediction on ties and when nobody votes (top == 0 == own_count)
    return np.where(own_count == top, own, winner_label)


def nla(
    range_image_depth: np.ndarray,
    pred_image: np.ndarray,
    point_depth: np.ndarray,
    point_v: np.ndarray,
    point_u: np.ndarray,
    *,
    window: int = 5,
    is_winner: np.ndarray | None = None,
    fill: int = IGNORE_ID,
) -> np.ndarray:
    """FIDNet nearest-label assignment.

    Args:
      range_image_depth, pred_image, point_depth, point_v, point_u: as in `knn`.
      window: S of the S×S search window.
      is_winner: optional (N,) bool, True for the points that won their pixel
        (`RangeProjection.is_winner`). Without it a point whose range equals its pixel's
        depth counts as the winner (the centre is then at distance 0 and wins the
        argmin, which is the same thing).
      fill: label of the points not in the image.
    Returns:
      (N,) int32 labels: the pixel's label for winners, else the label of the occupied
      window pixel with the nearest depth (ties: nearest offset).
    """
    depth, pred, pd, pv, pu, ok = _check_inputs(
        "nla", range_image_depth, pred_image, point_depth, point_v, point_u
    )
    out = np.full(pd.shape[0], fill, np.int32)
    sel = np.flatnonzero(ok)
    if sel.size == 0:
        return out
    nd, nl = _gather_windows(depth, pred, np.take(pv, sel), np.take(pu, sel), window)
    dist = np.abs(nd - np.take(pd, sel)[None, :])
    dist[nd <= 0] = np.inf
    if is_winner is not None:
        is_winner = np.asarray(is_winner, bool).reshape(-1)
        if is_winner.shape != pd.shape:
            raise ValueError(f"nla: is_winner has shape {is_winner.shape}, expected {pd.shape}")
        dist[0, np.take(is_winner, sel)] = -1.0
    # first minimum = nearest offset; a fully empty window keeps the centre label
    m = np.minimum.reduce(dist, axis=0)
    best = np.zeros(sel.size, np.int64)
    for j in range(dist.shape[0] - 1, 0, -1):  # loop over the window, not the points
        best[dist[j] == m] = j
    best[dist[0] == m] = 0
    out[sel] = np.take(nl.reshape(-1), best * sel.size + np.arange(sel.size))
    return out


# --------------------------------------------------------------------------- panoptic


def _max_pool(x: np.ndarray, kernel: int, wrap: bool) -> np.ndarray:
    """Separable k×k max filter of [H, W] (padding -inf; columns circular with `wrap`)."""
    r = kernel // 2
    rows = np.pad(x, ((r, r), (0, 0)), constant_values=-np.inf)
    x = np.lib.stride_tricks.sliding_window_view(rows, kernel, axis=0).max(-1)
    if wrap:
        cols = np.pad(x, ((0, 0), (r, r)), mode="wrap")
    else:
        cols = np.pad(x, ((0, 0), (r, r)), constant_values=-np.inf)
    return np.lib.stride_tricks.sliding_window_view(cols, kernel, axis=1).max(-1)


def find_centers(
    heatmap: np.ndarray,
    *,
    threshold: float = 0.1,
    nms_kernel: int = 5,
    top_k: int | None = 100,
    mask: np.ndarray | None = None,
    wrap: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre candidates of one range image: local maxima of the heatmap.

    A pixel is a candidate when it is inside `mask`, equals the `nms_kernel`×`nms_kernel`
    max-pool of the masked heatmap (equal neighbours on a plateau are all kept) and
    exceeds `threshold` (PolarNet: 5, 0.1, top 100).

    Args:
      heatmap: [H, W] (or [H, W, 1]) predicted centre heatmap.
      mask: optional [H, W] bool, pixels allowed as centres (e.g. occupied & thing).
      wrap: treat the columns as circular (a full 360° image).
    Returns:
      v, u (K,) int32 pixels and score (K,) float32, by decreasing score (ties: row-major
      order), K <= top_k.
    """
    hm = np.asarray(heatmap, np.float32)
    if hm.ndim == 3 and hm.shape[-1] == 1:
        hm = hm[..., 0]
    if hm.ndim != 2:
        raise ValueError(f"find_centers: heatmap must be [H, W] or [H, W, 1], got {hm.shape}")
    if not (isinstance(nms_kernel, (int, np.integer)) and nms_kernel >= 1 and nms_kernel % 2):
        raise ValueError(
            f"find_centers: nms_kernel must be an odd integer >= 1, got {nms_kernel!r}"
        )
    hm = np.where(np.isfinite(hm), hm, -np.inf)
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != hm.shape:
            raise ValueError(f"find_centers: mask shape {mask.shape} != heatmap shape {hm.shape}")
        hm = np.where(mask, hm, -np.inf)
    peak = (hm == _max_pool(hm, nms_kernel, wrap)) & (hm > threshold)
    flat = np.flatnonzero(peak)
    score = hm.reshape(-1)[flat]
    order = np.argsort(-score, kind="stable")
    if top_k is not None:
        order = order[:top_k]
    flat = flat[order]
    v, u = np.divmod(flat, hm.shape[1])
    return v.astype(np.int32), u.astype(np.int32), score[order]


def merge_centers(
    center_xy: np.ndarray, score: np.ndarray, radius: float = 0.5, top_k: int | None = 100
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy BEV suppression: by decreasing score, drop a centre within `radius` metres
    of a kept one. center_xy (K, 2), score (K,) -> kept (K', 2), (K',), best first.
    Float32 throughout, squared distances as dx * dx + dy * dy with each step rounded (the
    device path's rule, `inference_device`)."""
    c = np.asarray(center_xy, np.float32).reshape(-1, 2)
    s = np.asarray(score, np.float32).reshape(-1)
    if s.shape[0] != c.shape[0]:
        raise ValueError(f"merge_centers: {c.shape[0]} centres but {s.shape[0]} scores")
    order = np.argsort(-s, kind="stable")
    c, s = c[order], s[order]
    alive = np.ones(len(s), bool)
    keep = []
    r2 = np.float32(radius) * np.float32(radius)
    for i in range(len(s)):  # loop over candidates (<= a few hundred), not points
        if not alive[i]:
            continue
        keep.append(i)
        if top_k is not None and len(keep) >= top_k:
            break
        d = c[i + 1 :] - c[i]
        alive[i + 1 :] &= d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] > r2
    keep = np.asarray(keep, np.int64)
    return c[keep], s[keep]


def group_instances(
    points_xyz: np.ndarray,
    sem_pred: np.ndarray,
    center_xy: np.ndarray,
    offset: np.ndarray,
    thing_ids: Sequence[int],
    *,
    valid: np.ndarray | None = None,
    max_distance: float | None = None,
    chunk: int = 65536,
) -> tuple[np.ndarray, np.ndarray]:
    """Assign thing points to centres and vote each instance's class.

    Args:
      points_xyz: (N, >=2) point coordinates (only x, y are used).
      sem_pred: (N,) int predicted classes.
      center_xy: (K, 2) instance centres (BEV, metres), K may be 0.
      offset: (N, 2) predicted XY offset of every point to its instance centre.
      thing_ids: thing class ids; only points predicted as one of them are grouped.
      valid: optional (N,) bool, points to consider (others get instance 0).
      max_distance: optional; a thing point whose shifted XY is farther than this (m)
        from every centre gets instance 0 and keeps its class (None: always the nearest).
    Returns:
      instance (N,) int32: 1 + index of the nearest centre to xy + offset for thing
        points, 0 for the others (and for all points when K = 0);
      semantic (N,) int32: sem_pred with every grouped point set to its instance's
        majority class (ties: lowest class id).
    """
    xyz = np.asarray(points_xyz)
    sem = np.asarray(sem_pred).reshape(-1)
    off = np.asarray(offset, np.float32)
    centres = np.asarray(center_xy, np.float32).reshape(-1, 2)
    n = sem.shape[0]
    if xyz.ndim != 2 or xyz.shape[0] != n or xyz.shape[1] < 2:
        raise ValueError(f"group_instances: points_xyz must be (N={n}, >=2), got {xyz.shape}")
    if off.shape != (n, 2):
        raise ValueError(f"group_instances: offset must be ({n}, 2), got {off.shape}")
    if not np.issubdtype(sem.dtype, np.integer):
        raise ValueError(f"group_instances: sem_pred must be integer ids, got {sem.dtype}")
    thing = np.isin(sem, np.asarray(tuple(thing_ids), np.int64))
    if valid is not None:
        valid = np.asarray(valid, bool).reshape(-1)
        if valid.shape != (n,):
            raise ValueError(f"group_instances: valid must be ({n},), got {valid.shape}")
        thing &= valid
    instance = np.zeros(n, np.int32)
    semantic = sem.astype(np.int32).copy()
    idx = np.flatnonzero(thing)
    k = centres.shape[0]
    if k == 0 or idx.size == 0:
        return instance, semantic
    shifted = xyz[idx, :2].astype(np.float32) + off[idx]
    nearest = np.empty(idx.size, np.int64)
    near_d2 = np.empty(idx.size, np.float32)
    for lo in range(0, idx.size, chunk):  # bounded (chunk, K) distance matrix
        d = shifted[lo : lo + chunk, None, :] - centres[None, :, :]
        d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]  # each step rounded, no FMA
        nearest[lo : lo + chunk] = np.argmin(d2, axis=1)
        near_d2[lo : lo + chunk] = np.min(d2, axis=1)
    if max_distance is not None:
        close = near_d2 <= np.float32(max_distance) * np.float32(max_distance)
        idx, nearest = idx[close], nearest[close]
        if idx.size == 0:
            return instance, semantic
    instance[idx] = nearest + 1
    c = int(sem.max()) + 1
    counts = np.bincount(nearest * c + sem[idx], minlength=k * c).reshape(k, c)
    semantic[idx] = counts.argmax(axis=1)[nearest]
    return instance, semantic


def views_to_points(
    pred_views: np.ndarray,
    record: pipeline.EvalRecord,
    method: str,
    num_classes: int,
    *,
    knn_k: int = 5,
    knn_window: int = 5,
    knn_sigma: float = 1.0,
    knn_cutoff: float | None = 1.0,
    knn_rule: str = "ours",
    nla_window: int = 5,
) -> np.ndarray:
    """(num_points,) labels of an evaluation record's points from its views' predictions.

    pred_views: [V, H, W'] int class per pixel of the record's stacked views
    (`pipeline.eval_record`). Each point takes its own pixel's prediction
    (`method="none"`), refined by kNN or NLA inside its own view ("knn" / "nla"; a loop
    over the V views, vectorised over the points). Unplaced points get 0.
    """
    own = pipeline.points_from_views(pred_views, record, fill=0).astype(np.int32)
    if method == "none":
        return own
    if method not in ("knn", "nla"):
        raise ValueError(f"post-processing {method!r}: choose none | knn | nla")
    n = int(record.num_points)
    view = np.asarray(record.point_view)[:n]
    proj_idx = np.asarray(record.proj_idx)
    winner = np.zeros(n, bool)
    winner[proj_idx[proj_idx >= 0]] = True
    out = own.copy()
    for k in range(pred_views.shape[0]):
        sel = np.flatnonzero(view == k)
        if sel.size == 0:
            continue
        args = (
            record.range[k], pred_views[k], record.point_range[sel],
            record.point_v[sel], record.point_u[sel],
        )  # fmt: skip
        if method == "knn":
            out[sel] = knn(
                *args, k=knn_k, window=knn_window, sigma=knn_sigma, cutoff=knn_cutoff,
                num_classes=num_classes, is_winner=winner[sel], rule=knn_rule,
            )  # fmt: skip
        else:
            out[sel] = nla(*args, window=nla_window, is_winner=winner[sel])
    return out


def _record_array(record, key: str) -> np.ndarray:
    value = getattr(record, key, None)
    if value is None:
        raise ValueError(f"panoptic_from_views: the record has no {key!r} (a panoptic record?)")
    return np.asarray(value)


def panoptic_from_views(
    outputs: Mapping,
    pred_views: np.ndarray,
    record: pipeline.EvalRecord,
    label_set: labels_lib.LabelSet,
    *,
    threshold: float = 0.1,
    nms_kernel: int = 5,
    top_k: int = 100,
    merge_radius: float = 0.5,
    max_distance: float | None = 3.0,
    wrap: bool = False,
    return_semantic: bool = False,
):
    """Instances of one evaluation record from the stacked per-view predictions.

    Args:
      outputs: {"heatmap": [V, H, W, 1] (or [V, H, W]), "offset": [V, H, W, 2]} model
        outputs of the record's V stacked views (numpy or jax arrays).
      pred_views: [V, H, W] int predicted classes of the views.
      record: one evaluation record (`data.pipeline.EvalRecord`) with
        `points` (N_max or num_points, >=3) raw xyz: `point_view`, `point_v`,
        `point_u` (N_max,) (-1 for padding / unplaced points), `num_points`, optional
        `point_mask` (N_max,) and `proj_idx` [V, H, W] (pixel winners; recomputed from
        the points when absent).
      label_set: supplies the thing class ids.
      threshold, nms_kernel, top_k, merge_radius, wrap: centre search (module docstring);
        `wrap` only for views that span 360° (no STR).
      max_distance: `group_instances`' limit (m). An occluded point inherits its
        pixel's class and offset: a background point behind a car is "car", and its
        shifted position lands metres behind the car; the limit keeps such points out
        of unrelated instances (and out of their class vote).
      return_semantic: also return the per-point semantics after the instance vote.
    Returns:
      instance (N_max,) int32 (0 = no instance; padding 0), and with `return_semantic`
      also semantic (N_max,) int32 (per-point view predictions, thing points replaced by
      their instance's majority class; padding 0).
    """
    heat, off, pred = _heads(outputs, pred_views)
    nv, h, w = pred.shape
    view = _record_array(record, "point_view").reshape(-1)
    pv = _record_array(record, "point_v").reshape(-1)
    pu = _record_array(record, "point_u").reshape(-1)
    n_max = view.shape[0]
    n = int(_record_array(record, "num_points"))
    points = _record_array(record, "points")
    if points.ndim != 2 or points.shape[1] < 3 or points.shape[0] < n:
        raise ValueError(
            f"panoptic_from_views: record['points'] must be (>= {n}, >=3), got {points.shape}"
        )
    xyz = points[:n, :3].astype(np.float32)
    ok = view[:n] >= 0
    if record.point_mask is not None:
        ok &= np.asarray(record.point_mask).reshape(-1)[:n].astype(bool)
    if (view[:n][ok] >= nv).any():
        raise ValueError(f"panoptic_from_views: point_view refers to more than {nv} views")
    proj_idx = _pixel_winners(record, pred.shape, xyz, pv, pu, view, ok, n)
    things = np.asarray(label_set.thing_ids, np.int64)
    thing_px = np.isin(pred, things) & (proj_idx >= 0)

    centres = _centres(
        heat, off, thing_px, proj_idx, xyz, threshold, nms_kernel, top_k, merge_radius, wrap
    )
    sel = np.flatnonzero(ok)
    flat = (view[sel].astype(np.int64) * h + pv[sel]) * w + pu[sel]
    sem_pt = np.zeros(n, np.int64)
    sem_pt[sel] = np.take(pred.reshape(-1), flat)
    off_pt = np.zeros((n, 2), np.float32)
    off_pt[sel] = np.take(off.reshape(-1, 2), flat, axis=0)
    inst, sem = group_instances(
        xyz, sem_pt, centres, off_pt, things, valid=ok, max_distance=max_distance
    )
    instance = np.zeros(n_max, np.int32)
    instance[:n] = inst
    if not return_semantic:
        return instance
    semantic = np.zeros(n_max, np.int32)
    semantic[:n] = sem
    return instance, semantic


def _pixel_winners(record, shape, xyz, pv, pu, view, ok, n) -> np.ndarray:
    """[V,H,W] index of each pixel's winning point: the record's, or the closest point."""
    nv, h, w = shape
    if record.proj_idx is not None:
        proj_idx = np.asarray(record.proj_idx)
        if proj_idx.shape != shape:
            raise ValueError(
                f"panoptic_from_views: proj_idx {proj_idx.shape} != pred_views {shape}"
            )
        return proj_idx
    depth = np.sqrt(np.einsum("ij,ij->i", xyz, xyz))
    return np.stack(
        [
            projection.closest_wins(pv[:n], pu[:n], depth, h, w, ok & (view[:n] == z))
            for z in range(nv)
        ]
    )


def _centres(heat, off, thing_px, proj_idx, xyz, threshold, nms_kernel, top_k, radius, wrap):
    """Instance centres (K, 2) in metres: each view's heatmap peaks moved by their
    offsets, merged across views."""
    cands, scores = [], []
    for z in range(heat.shape[0]):  # loop over views (a handful), not points
        cv, cu, s = find_centers(
            heat[z], threshold=threshold, nms_kernel=nms_kernel, top_k=top_k,
            mask=thing_px[z], wrap=wrap,
        )  # fmt: skip
        winner = proj_idx[z, cv, cu]
        cands.append(xyz[winner, :2] + off[z, cv, cu])
        scores.append(s)
    centres, _ = merge_centers(np.concatenate(cands), np.concatenate(scores), radius, top_k)
    return centres


def _heads(outputs, pred_views):
    """(heatmap [V,H,W], offset [V,H,W,2], classes [V,H,W]) as float32 / int arrays."""
    heat = np.asarray(outputs["heatmap"], np.float32)
    if heat.ndim == 4:
        if heat.shape[-1] != 1:
            raise ValueError(f"panoptic_from_views: heatmap must be [V,H,W,1], got {heat.shape}")
        heat = heat[..., 0]
    off = np.asarray(outputs["offset"], np.float32)
    pred = np.asarray(pred_views)
    if pred.ndim != 3 or heat.shape != pred.shape or off.shape != pred.shape + (2,):
        raise ValueError(
            f"panoptic_from_views: heatmap {heat.shape}, offset {off.shape} and pred_views "
            f"{pred.shape} must be [V,H,W], [V,H,W,2], [V,H,W]"
        )
    return heat, off, pred
