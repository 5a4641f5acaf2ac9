"""A whole scan, points to labels, as one jitted program (the `Predictor`'s path="device").

    program = build_program(model, spec)           # jitted once per point bucket N_max
    labels = program(params, batch_stats, points, n, ring, mats, shifts, moved)

points [N_max, 4] (x, y, z, intensity; rows >= n are padding), n [] int32, ring
[N_max] int32 (rows by ring; ignored by elevation), mats [T, 3, 3] / shifts [T, 3] the
TTA transforms, moved [T] bool (False: vote t takes the points as they are) -> labels
[N_max] int32 (padding 0); with `spec.want_proba` or `spec.thing_ids` the triple (labels,
the (N_max, C) vote average or None, instance [N_max] int32 or None).

Inside, in this order, everything that `inference.Predictor` does on the host with
numpy (the reference, `data/projection.py`, `data/pipeline.py`, `postprocess.py`), as
fixed-shape array programs:
  * each vote's transform (xyz @ mat + shift, summed left to right);
  * Eq. 1 (paper §3.1) with LaserScan's float32 operation order, rows by elevation or by
    ring (H - 1 - ring), into all V = num_sub * str_views images at once: RangePost
    sub-cloud s = i mod num_sub (§3.2), STR view z = u // (W / Z) (§3.3), image
    s * Z + z; closest point wins by two scatter-mins (depth, then the lowest index among
    the points at that depth: numpy's rule, `projection.closest_wins`);
  * the normalised images of all votes through the forward in chunks of
    V * min(votes_per_batch, T) images (the numpy path's chunks), logits of the ignore
    class masked (except kNN rule "peer"), argmax;
  * each point's pixel prediction, kNN / NLA on the S x S window of its own image
    (`postprocess.knn` / `nla` rules: the k nearest by a stable top-k, ties to the window
    offset nearest the centre), the votes' average (`Predictor._vote`), the fallback
    class of the points no view holds;
  * with `spec.thing_ids` (a panoptic model), `postprocess.panoptic_from_views` on vote
    0's views: heatmap peaks by a k x k max-pool, the top k of each view by `top_k`,
    moved by their offsets, merged by the greedy BEV suppression (a loop over the V k
    candidates), each thing point grouped to the nearest kept centre within the limit,
    its instance's majority class; the same float32 steps as the reference.

The program serializes whole (`export.export_scan_program`) and converts to ONNX
(`export.export_scan_onnx`): every operation has an ONNX form, and the two places where
onnxruntime would differ are written so that it does not (the column's atan2 at a zero
coordinate, `_atan2`, and u from the coordinates before a Where that can drop a zero's
sign).

Equal to the numpy path: every float32 operation is the reference's, in its order; two
things XLA would change are pinned. XLA contracts a product feeding a sum into one fused
multiply-add (one rounding, not numpy's two), so every such product goes through
`_exact`, which XLA cannot see through; and it turns a division by a scalar or a
broadcast into a multiplication by the reciprocal, so such divisions go through `_div`.
What remains are XLA's own float32 atan2, asin and exp, within an ulp of libm's: a
column or row of Eq. 1 can differ only where the point's angle lies within an ulp of a
pixel border, and a TTA vote's argmax only where two classes' vote-averaged probabilities
agree to about 1e-7. None in the tests' scans at their 16 x 64 (tests/
test_inference_device.py); at 64 x 2048 the shared KITTI scans hold 0, 2 and 2 such
points (of 124k), whose pixels then hold other points: with a random network's nearly
tied logits that moved 0, 54 and 31 labels (float32).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from rangeformer_jax import postprocess as pp
from rangeformer_jax.data import projection
from rangeformer_jax.data.labels import IGNORE_ID
from rangeformer_jax.models import options as model_options


@dataclasses.dataclass(frozen=True)
class Spec:
    """What the program is compiled for besides the point bucket (hashable)."""

    height: int
    width: int
    fov_up: float
    fov_down: float
    rows_by_ring: bool
    mean: tuple  # [5] input normalisation (x, y, z, depth, intensity)
    std: tuple
    num_classes: int
    num_sub: int = 1
    str_views: int = 1
    postprocess: str = "none"  # none | knn | nla
    knn_k: int = 5
    knn_window: int = 5
    knn_sigma: float = 1.0
    knn_cutoff: float | None = 1.0
    knn_rule: str = "ours"
    nla_window: int = 5
    votes: int = 1
    votes_per_batch: int = 1
    fallback_class: int = 1  # class of unplaced points when no point is placed at all
    want_proba: bool = False
    # panoptic grouping (`postprocess.panoptic_from_views`' settings; () = none)
    thing_ids: tuple = ()
    center_threshold: float = 0.1
    center_nms: int = 5
    center_top_k: int = 100
    merge_radius: float = 0.5
    group_max_distance: float | None = 3.0

    @property
    def num_views(self) -> int:
        return self.num_sub * self.str_views


def _exact(x):
    """x, bit for bit, as a value XLA cannot fuse into the next operation: the NaN test
    keeps a product out of a fused multiply-add (module docstring)."""
    return jnp.where(jnp.isnan(x), jnp.float32(np.nan), x)


def _div(a, b):
    """a / b rounded as numpy divides, b a scalar or broadcast to a's shape: XLA would
    multiply by 1 / b. The divisor depends on `a` (NaN where a is, which a / b is there
    anyway), so it is no broadcast that XLA's rewrite (or constant folding) can see."""
    return a / jnp.where(jnp.isnan(a), jnp.float32(np.nan), jnp.broadcast_to(b, a.shape))


# ----------------------------------------------------------------------------- projection


def transform(points, mat, shift):
    """(N, 4) points with xyz @ mat + shift, each coordinate summed left to right
    (x m0j + y m1j + z m2j + tj, every product rounded): `inference._apply_transform`."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    cols = [
        _exact(x * mat[0, j]) + _exact(y * mat[1, j]) + _exact(z * mat[2, j]) + shift[j]
        for j in range(3)
    ]
    return jnp.stack(cols + [points[:, 3]], axis=1)


def _atan2(y, x):
    """numpy's arctan2, signed zeros included: at y = +-0 it is +-pi for x < 0 or x = -0
    and +-0 otherwise. XLA's atan2 computes that itself; ONNX's (export_scan_onnx) drops
    the sign of a zero, so at y = 0 it is set here from the signs 1 / y and 1 / x carry."""
    neg_x = (x < 0) | ((x == 0) & (jnp.float32(1) / x < 0))
    on_axis = jnp.where(neg_x, jnp.float32(np.pi), jnp.float32(0))
    on_axis = jnp.where(jnp.float32(1) / y < 0, -on_axis, on_axis)
    return jnp.where(y == 0, on_axis, jnp.arctan2(y, x))


def project(points, n, ring, spec: Spec) -> dict:
    """The evaluation record of one scan's points (N_max, 4), as `pipeline.eval_record`
    builds it: range_image [V,H,W',6] (normalised), range [V,H,W'], proj_idx [V,H,W']
    (-1 empty), point_view / point_v / point_u [N_max] (-1 unplaced or padding),
    point_range [N_max] (0 unplaced), winner [N_max] bool (the point won its pixel)."""
    h, w, z_views, nv = spec.height, spec.width, spec.str_views, spec.num_views
    wz = w // z_views
    n_max = points.shape[0]
    idx = jnp.arange(n_max, dtype=jnp.int32)
    x, y, z, intensity = (points[:, c] for c in range(4))
    depth = jnp.sqrt(_exact(x * x) + _exact(y * y) + _exact(z * z))
    valid = jnp.isfinite(depth + intensity) & (depth > 0) & (idx < n)
    depth = jnp.where(valid, depth, 0.0)
    # u from the coordinates as given: an invalid point's u is never read, and onnxruntime
    # may drop a zero's sign in a Where (the ONNX export of this program)
    u = _div(_atan2(y, x), jnp.float32(-np.pi)) + jnp.float32(1)
    u = jnp.clip((u * jnp.float32(0.5 * w)).astype(jnp.int32), 0, w - 1)
    x, y, z = (jnp.where(valid, c, 0.0) for c in (x, y, z))
    if spec.rows_by_ring:
        v = (h - 1 - ring).astype(jnp.int32)
    else:
        fd, fov = projection._fov_rad(spec.fov_up, spec.fov_down)
        sin_pitch = jnp.clip(jnp.where(depth > 0, z / jnp.where(depth > 0, depth, 1.0), 0.0), -1, 1)
        vf = _div(_exact(jnp.arcsin(sin_pitch)) + jnp.float32(fd), jnp.float32(fov))
        vf = (jnp.float32(1) - vf) * jnp.float32(h)
        v = jnp.clip(vf.astype(jnp.int32), 0, h - 1)
    zview = u // wz
    view = jnp.where(valid, (idx % spec.num_sub) * z_views + zview, -1)
    ul = u - zview * wz
    num_pix = nv * h * wz
    pix = jnp.where(valid, (view * h + v) * wz + ul, num_pix)  # num_pix: a discard slot
    # Closest wins: the least depth per pixel, then the lowest index at that depth.
    best = jnp.full(num_pix + 1, jnp.inf, jnp.float32).at[pix].min(depth)
    at_best = valid & (depth == best[pix])
    win = jnp.full(num_pix + 1, n_max, jnp.int32).at[pix].min(jnp.where(at_best, idx, n_max))
    proj_idx = jnp.where(win[:num_pix] < n_max, win[:num_pix], -1)
    winner = valid & (win[pix] == idx)
    # Each pixel's channels from its winner (an empty pixel reads the zero row n_max).
    src = jnp.stack([points[:, 0], points[:, 1], points[:, 2], depth, intensity,
                     jnp.ones_like(depth)], axis=1)  # fmt: skip
    src = jnp.concatenate([jnp.where(valid[:, None], src, 0.0), jnp.zeros((1, 6))])
    raw = src[jnp.where(proj_idx >= 0, proj_idx, n_max)].reshape(nv, h, wz, 6)
    mean, std = (np.asarray(a, np.float32) for a in (spec.mean, spec.std))
    scale = np.concatenate([1.0 / std, [1.0]]).astype(np.float32)
    bias = np.concatenate([-mean / std, [0.0]]).astype(np.float32)
    image = (_exact(raw * scale) + bias) * raw[..., 5:6]  # `pipeline.normalize`
    return {
        "range_image": image,
        "range": raw[..., 3],
        "proj_idx": proj_idx.reshape(nv, h, wz),
        "point_view": view.astype(jnp.int32),
        "point_v": jnp.where(valid, v, -1).astype(jnp.int32),
        "point_u": jnp.where(valid, ul, -1).astype(jnp.int32),
        "point_range": depth,
        "winner": winner,
    }


# ----------------------------------------------------------------------------- kNN / NLA


def _windows(image, rec, window: int, order: np.ndarray | None = None, outside=0):
    """(n, S*S) values of `image` [V,H,W'] around each point's pixel in its own view, in
    `postprocess._window` order (or `order` of it); pixels past the edges read `outside`."""
    dy, dx = pp._window(window)
    if order is not None:
        dy, dx = dy[order], dx[order]
    r = window // 2
    padded = jnp.pad(image, ((0, 0), (r, r), (r, r)), constant_values=outside)
    _, hp, wp = padded.shape
    view = jnp.maximum(rec["point_view"], 0)
    base = (view * hp + jnp.maximum(rec["point_v"], 0) + r) * wp + jnp.maximum(rec["point_u"], 0)
    base = base + r
    return padded.reshape(-1)[base[:, None] + jnp.asarray(dy * wp + dx)[None, :]]


def _knn(pred, rec, own, spec: Spec):
    """`postprocess.knn` (rule "ours", winners keep their pixel) of every point."""
    k, s = spec.knn_k, spec.knn_window
    nd = _windows(rec["range"], rec, s)
    nl = _windows(pred, rec, s)
    weights = jnp.asarray(pp.inverted_gaussian(s, spec.knn_sigma))
    dist = jnp.abs(nd - rec["point_range"][:, None]) * weights
    dist = jnp.where(nd <= 0, jnp.inf, dist).at[:, 0].set(0.0)
    # the k nearest, ties to the lower window position (top_k's rule), as the reference's
    # sort keys (distance bits << 8 | position)
    neg, pos = jax.lax.top_k(-dist, k)
    d = -neg
    lab = jnp.take_along_axis(nl, pos, axis=1)
    cut = spec.knn_cutoff
    limit = jnp.inf if cut is None or cut <= 0 else jnp.float32(cut)
    val = (d <= limit) & (lab != IGNORE_ID)
    count = jnp.sum((lab[:, :, None] == lab[:, None, :]) & val[:, None, :], axis=2) * val
    own_count = jnp.sum((lab == own[:, None]) & val, axis=1)
    c = spec.num_classes
    j = jnp.argmax(count * c + (c - 1 - lab), axis=1)
    top = jnp.take_along_axis(count, j[:, None], axis=1)[:, 0]
    best = jnp.take_along_axis(lab, j[:, None], axis=1)[:, 0]
    voted = jnp.where(own_count == top, own, best)
    return jnp.where(rec["winner"], own, voted)


def _knn_peer(pred, rec, spec: Spec):
    """`postprocess.knn(rule="peer")`: KNN.py's vote for every point."""
    k, s = spec.knn_k, spec.knn_window
    r = s // 2
    wy, wx = pp._window(s)
    row_major = np.argsort((wy + r) * s + wx + r)
    rng = jnp.where(rec["range"] > 0, rec["range"], jnp.inf)
    nd = _windows(rng, rec, s, row_major).at[:, (s * s) // 2].set(rec["point_range"])
    nl = _windows(pred, rec, s, row_major)
    weights = jnp.asarray(pp.inverted_gaussian(s, spec.knn_sigma)[row_major])
    dist = jnp.abs(nd - rec["point_range"][:, None]) * weights
    neg, pos = jax.lax.top_k(-dist, k)
    lab = jnp.take_along_axis(nl, pos, axis=1)
    c = spec.num_classes
    if spec.knn_cutoff is not None and spec.knn_cutoff > 0:
        lab = jnp.where(-neg > jnp.float32(spec.knn_cutoff), c, lab)
    counts = jnp.sum(lab[:, :, None] == jnp.arange(1, c)[None, None, :], axis=1)
    return (jnp.argmax(counts, axis=1) + 1).astype(jnp.int32)


def _nla(pred, rec, own, spec: Spec):
    """`postprocess.nla`: winners keep their pixel, the others the nearest-depth label."""
    nd = _windows(rec["range"], rec, spec.nla_window)
    nl = _windows(pred, rec, spec.nla_window)
    dist = jnp.where(nd <= 0, jnp.inf, jnp.abs(nd - rec["point_range"][:, None]))
    dist = dist.at[:, 0].set(jnp.where(rec["winner"], -1.0, dist[:, 0]))
    best = jnp.argmin(dist, axis=1)  # the first minimum: the offset nearest the centre
    return jnp.take_along_axis(nl, best[:, None], axis=1)[:, 0]


def _pixel_values(values, rec):
    """(N_max, ...) values [V,H,W',...] at each point's pixel (garbage where unplaced)."""
    nv, h, w = values.shape[:3]
    flat = values.reshape((nv * h * w,) + values.shape[3:])
    pix = (jnp.maximum(rec["point_view"], 0) * h + jnp.maximum(rec["point_v"], 0)) * w
    return flat[pix + jnp.maximum(rec["point_u"], 0)]


def views_to_points(pred, rec, spec: Spec):
    """(N_max,) labels: each point's pixel prediction refined by `spec.postprocess`
    (`postprocess.views_to_points`); 0 for unplaced points and padding; and the own
    pixel predictions."""
    placed = rec["point_view"] >= 0
    own = jnp.where(placed, _pixel_values(pred, rec), 0)
    if spec.postprocess == "knn":
        out = _knn_peer(pred, rec, spec) if spec.knn_rule == "peer" else _knn(pred, rec, own, spec)
    elif spec.postprocess == "nla":
        out = _nla(pred, rec, own, spec)
    else:
        out = own
    return jnp.where(placed, out, 0).astype(jnp.int32), own


# ----------------------------------------------------------------------------- panoptic


def _max_pool(x, k: int):
    """`postprocess._max_pool` (no wrap) of [H, W]: the k x k max, padded with -inf."""
    r = k // 2
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (k, k), (1, 1), ((r, r), (r, r)))


def _view_centres(heat, off, thing_px, proj_idx, xy, spec: Spec):
    """One view's `postprocess.find_centers` candidates moved by their offsets: (k, 2)
    BEV positions, (k,) scores (-inf: no candidate), k = min(top_k, H W); by decreasing
    score, ties in row-major order (top_k's rule, as the stable sort)."""
    h, w = heat.shape
    hm = jnp.where(jnp.isfinite(heat), heat, -jnp.inf)
    hm = jnp.where(thing_px, hm, -jnp.inf)
    peak = (hm == _max_pool(hm, spec.center_nms)) & (hm > jnp.float32(spec.center_threshold))
    score, flat = jax.lax.top_k(jnp.where(peak, hm, -jnp.inf).reshape(-1),
                                min(spec.center_top_k, h * w))  # fmt: skip
    winner = jnp.maximum(proj_idx.reshape(-1)[flat], 0)
    return xy[winner] + off.reshape(-1, 2)[flat], score


def _merge_centres(cands, scores, spec: Spec):
    """`postprocess.merge_centers`: (top_k, 2) kept centres, best first, and how many
    (the slots after them unused)."""
    m, k = scores.shape[0], spec.center_top_k
    order = jnp.argsort(-scores, stable=True)
    c, s = cands[order], scores[order]
    r2 = jnp.float32(spec.merge_radius) * jnp.float32(spec.merge_radius)

    def body(i, carry):
        alive, slot, kept = carry
        take = alive[i] & (s[i] > -jnp.inf) & (kept < k)
        slot = slot.at[i].set(jnp.where(take, kept, -1))
        d = c - c[i]
        far = _exact(d[:, 0] * d[:, 0]) + _exact(d[:, 1] * d[:, 1]) > r2
        alive = jnp.where(take & (jnp.arange(m) > i), alive & far, alive)
        return alive, slot, kept + take.astype(jnp.int32)

    init = (jnp.ones(m, bool), jnp.full(m, -1, jnp.int32), jnp.int32(0))
    _, slot, kept = jax.lax.fori_loop(0, m, body, init)
    centres = jnp.full((k + 1, 2), jnp.inf, jnp.float32)  # slot k: the discarded rows
    centres = centres.at[jnp.where(slot >= 0, slot, k)].set(c)
    return centres[:k], kept


def _group(xyz, sem, off, ok, centres, kept, spec: Spec):
    """`postprocess.group_instances`: (instance, semantic) of every point."""
    c = spec.num_classes
    thing = jnp.isin(sem, jnp.asarray(spec.thing_ids, jnp.int32)) & ok
    shifted = xyz[:, :2] + off
    d = shifted[:, None, :] - centres[None, :, :]
    d2 = _exact(d[..., 0] * d[..., 0]) + _exact(d[..., 1] * d[..., 1])
    nearest = jnp.argmin(d2, axis=1).astype(jnp.int32)
    near = jnp.min(d2, axis=1)
    grouped = thing & (kept > 0)
    if spec.group_max_distance is not None:
        lim = jnp.float32(spec.group_max_distance)
        grouped &= near <= lim * lim
    instance = jnp.where(grouped, nearest + 1, 0)
    counts = jnp.zeros((spec.center_top_k + 1, c), jnp.int32)
    counts = counts.at[jnp.where(grouped, nearest, spec.center_top_k), sem].add(1)
    majority = jnp.argmax(counts[:-1], axis=1).astype(jnp.int32)
    return instance.astype(jnp.int32), jnp.where(grouped, majority[nearest], sem)


def panoptic(outputs, preds, rec, pts, spec: Spec):
    """`postprocess.panoptic_from_views` on the first vote's V views: (instance [N_max],
    semantic [N_max]) (0 for unplaced points and padding)."""
    nv = spec.num_views
    heat = outputs["heatmap"][:nv].astype(jnp.float32).reshape(preds.shape)
    off = outputs["offset"][:nv].astype(jnp.float32)
    xy = pts[:, :2]
    thing_px = jnp.isin(preds, jnp.asarray(spec.thing_ids, jnp.int32)) & (rec["proj_idx"] >= 0)
    cands, scores = jax.vmap(lambda *a: _view_centres(*a, xy, spec))(
        heat, off, thing_px, rec["proj_idx"]
    )
    centres, kept = _merge_centres(cands.reshape(-1, 2), scores.reshape(-1), spec)
    ok = rec["point_view"] >= 0
    sem = jnp.where(ok, _pixel_values(preds, rec), 0)
    off_pt = jnp.where(ok[:, None], _pixel_values(off, rec), 0.0)
    instance, semantic = _group(pts, sem, off_pt, ok, centres, kept, spec)
    return jnp.where(ok, instance, 0), jnp.where(ok, semantic, 0)


def _softmax(logits):
    """`inference._softmax` (max subtracted, exp, divided by the sum)."""
    z = jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True))
    return _div(z, jnp.sum(z, axis=-1, keepdims=True))


# ----------------------------------------------------------------------------- program


def scan_to_labels(forward, params, batch_stats, points, n, ring, mats, shifts, moved, spec):
    """The traced body of `build_program` (module docstring), `forward(params,
    batch_stats, images)` the model's inference forward."""
    t, nv = spec.votes, spec.num_views
    recs = []
    for i in range(t):  # votes: a handful, unrolled (each a few fused point programs)
        pts = jnp.where(moved[i], transform(points, mats[i], shifts[i]), points)
        recs.append(project(pts, n, ring, spec))
    images = jnp.concatenate([r["range_image"] for r in recs])
    per = min(spec.votes_per_batch, t)
    chunks = -(-t // per)
    if chunks * per > t:  # the last chunk padded with zero images, as the numpy path does
        pad = jnp.zeros(((chunks * per - t) * nv,) + images.shape[1:], images.dtype)
        images = jnp.concatenate([images, pad])
    images = images.reshape((chunks, per * nv) + images.shape[1:])
    keys = ("logits", "heatmap", "offset") if spec.thing_ids else ("logits",)
    run = lambda x: {k: v for k, v in forward(params, batch_stats, x).items() if k in keys}  # noqa: E731
    if chunks == 1:
        out = jax.tree.map(lambda a: a[None], run(images[0]))
    else:
        out = jax.lax.map(run, images)
    heads = {k: out[k][0] for k in keys[1:]}  # the first chunk holds vote 0's views
    logits = out["logits"]
    logits = logits.astype(jnp.float32).reshape((chunks * per * nv,) + logits.shape[2:])
    logits = logits[: t * nv]
    if spec.knn_rule != "peer":
        logits = logits.at[..., IGNORE_ID].set(-jnp.inf)
    preds = jnp.argmax(logits, axis=-1).astype(jnp.int32)
    c = spec.num_classes
    real = jnp.arange(points.shape[0]) < n
    proba = None
    if t == 1 and not spec.want_proba:
        labels, _ = views_to_points(preds, recs[0], spec)
        placed = recs[0]["point_view"] >= 0
    else:
        total = jnp.zeros((points.shape[0], c), jnp.float32)
        for i, rec in enumerate(recs):
            sl = slice(i * nv, (i + 1) * nv)
            lab, own = views_to_points(preds[sl], rec, spec)
            placed_i = (rec["point_view"] >= 0)[:, None]
            prob = jnp.where(placed_i, _pixel_values(_softmax(logits[sl]), rec), 0.0)
            if spec.postprocess != "none":
                changed = (lab != own)[:, None]
                prob = jnp.where(changed, jax.nn.one_hot(lab, c, dtype=jnp.float32), prob)
            total = total + prob
        s = jnp.sum(total, axis=1, keepdims=True)
        placed = s[:, 0] > 0
        proba = jnp.where(placed[:, None], _div(total, jnp.where(placed[:, None], s, 1.0)), total)
        labels = jnp.argmax(proba, axis=1).astype(jnp.int32)
    # `Predictor._fallback_class`: the most frequent placed label, never the ignore class
    counts = jnp.zeros(c, jnp.int32).at[labels].add((placed & real).astype(jnp.int32))
    counts = counts.at[IGNORE_ID].set(0)
    fallback = jnp.where(counts.max() > 0, jnp.argmax(counts), spec.fallback_class)
    labels = jnp.where(placed, labels, fallback)
    instance = None
    if spec.thing_ids:  # `Predictor.predict`'s grouping: vote 0's views and points
        pts0 = jnp.where(moved[0], transform(points, mats[0], shifts[0]), points)
        instance, grouped = panoptic(heads, preds[:nv], recs[0], pts0, spec)
        labels = jnp.where(instance > 0, grouped, labels)
        instance = jnp.where(real, instance, 0)
    labels = jnp.where(real, labels, 0).astype(jnp.int32)
    if spec.want_proba or spec.thing_ids:
        return labels, proba, instance
    return labels


def build_program(model, spec: Spec, cpu_fusion: str | None = None):
    """The jitted scan-to-labels program of `model` (already under its dtype policy) for
    `spec`; it compiles once per point bucket (the shape of `points`)."""
    if spec.width % spec.str_views:
        raise ValueError(f"str_views {spec.str_views} does not divide the width {spec.width}")

    def forward(params, batch_stats, images):
        return model.apply({"params": params, "batch_stats": batch_stats}, images, train=False)

    def program(params, batch_stats, points, n, ring, mats, shifts, moved):
        return scan_to_labels(
            forward, params, batch_stats, points, n, ring, mats, shifts, moved, spec
        )

    opts = model_options.compiler_options(cpu_fusion, jax.default_backend())
    return jax.jit(program, compiler_options=opts or None)


def bucket_size(num_points: int, point_bucket: int) -> int:
    """N_max of a scan of `num_points` points: the next multiple of `point_bucket`."""
    return -(-max(int(num_points), 1) // int(point_bucket)) * int(point_bucket)


def pad_inputs(points: np.ndarray, ring, n_max: int):
    """(points [n_max, 4] float32, ring [n_max] int32) zero-padded host arrays."""
    n = points.shape[0]
    pts = np.zeros((n_max, 4), np.float32)
    pts[:n] = points[:, :4]
    rg = np.zeros(n_max, np.int32)
    if ring is not None:
        rg[:n] = np.asarray(ring, np.int64)
    return pts, rg
