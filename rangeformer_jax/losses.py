"""Segmentation and panoptic losses (paper §4 "Implementation Details").

All losses are pure, jit-able functions of fixed-shape arrays. Pixels whose label is
the ignore id (0) contribute nothing: changing their logits leaves every loss unchanged,
and a batch where everything is ignored gives loss 0 with finite gradients.

Conventions:
  logits  [B, H, W, C] float (C includes the ignore class 0, as in the peers' heads)
  labels  [B, H, W] int32, 0 = ignore
  probs   [B, H, W, C] softmax of the logits

Definitions chosen where the paper is silent (see each function):
  * CE: class-weighted mean, normalised by the summed weights of the valid pixels
    (PyTorch ``CrossEntropyLoss(weight, ignore_index=0)``).
  * Dice: batch-flattened soft dice per class with additive smoothing in numerator
    and denominator, averaged over the non-ignore classes.
  * Lovász-softmax: batch-flattened, mean over the classes present in the batch.
  * Boundary: Bokhovkin et al. boundary F1 (θ0 = 3, extension θ = 5), per image and
    class, averaged over the (image, class) pairs whose ground truth has a boundary.
  * Panoptic: heatmap MSE and offset L1 (summed over x, y) averaged over thing pixels.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from rangeformer_jax import config as config_lib
from rangeformer_jax.data import datasets
from rangeformer_jax.data import labels as labels_lib

IGNORE_ID = labels_lib.IGNORE_ID
HEAD_NAMES = ("main", "aux1", "aux2", "aux3", "aux4")  # RangeFormer's; see head_names


def head_names(n: int) -> tuple[str, ...]:
    """Names of ``n`` heads in loss terms: main, then aux1 .. aux{n-1} (RangeFormer 4 aux
    heads, FIDNet / CENet 3)."""
    return ("main",) + tuple(f"aux{i}" for i in range(1, n))


_EPS = 1e-7


# --------------------------------------------------------------------------- helpers


def _check_pair(logits_or_probs: jax.Array, labels: jax.Array, what: str) -> None:
    if logits_or_probs.ndim != 4:
        raise ValueError(f"{what}: expected [B,H,W,C], got shape {logits_or_probs.shape}")
    if labels.shape != logits_or_probs.shape[:3]:
        raise ValueError(
            f"{what}: labels shape {labels.shape} does not match {what} spatial shape "
            f"{logits_or_probs.shape[:3]}"
        )


def _real(x: jax.Array):
    """The dtype losses compute in: float32, or the input's where it is wider (float64
    under jax's x64 mode, for finite-difference checks)."""
    return jnp.promote_types(x.dtype, jnp.float32)


def _valid(labels: jax.Array, ignore_id: int) -> jax.Array:
    return labels != ignore_id


def _safe_div(num: jax.Array, den: jax.Array) -> jax.Array:
    """num / den where den > 0, else 0; gradients stay finite in both branches."""
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _non_ignore(num_classes: int, ignore_id: int) -> np.ndarray:
    return np.asarray([c for c in range(num_classes) if c != ignore_id], np.int32)


# --------------------------------------------------------------------------- CE


def cross_entropy(
    logits: jax.Array,
    labels: jax.Array,
    class_weights: jax.Array | np.ndarray | None = None,
    ignore_id: int = IGNORE_ID,
    prob_min: float = 0.0,
) -> jax.Array:
    """Class-weighted cross-entropy, mean over valid pixels (paper §4).

    loss = Σ_i w[y_i]·(−log p_i[y_i]) / Σ_i w[y_i] over pixels with y_i != ignore_id;
    w = 1 everywhere when ``class_weights`` is None. Shapes: logits [B,H,W,C],
    labels [B,H,W], class_weights [C] (e.g. ``SEMANTIC_KITTI.class_weights()``).
    ``prob_min`` > 0 takes −log max(p, prob_min), as the peers' trainers do (CENet:
    ``NLLLoss(log(softmax.clamp(min=1e-8)))``): a pixel whose true class is below the
    floor adds −log(prob_min) and no gradient.
    """
    _check_pair(logits, labels, "cross_entropy logits")
    logits = logits.astype(_real(logits))
    num_classes = logits.shape[-1]
    valid = _valid(labels, ignore_id)
    safe_labels = jnp.where(valid, labels, 0)
    logp = jax.nn.log_softmax(logits, axis=-1)
    if prob_min > 0:
        logp = jnp.maximum(logp, math.log(prob_min))
    nll = -jnp.take_along_axis(logp, safe_labels[..., None], axis=-1)[..., 0]
    if class_weights is None:
        w = valid.astype(logits.dtype)
    else:
        cw = jnp.asarray(class_weights, logits.dtype)
        if cw.shape != (num_classes,):
            raise ValueError(
                f"cross_entropy class_weights: expected shape ({num_classes},), got {cw.shape}"
            )
        w = cw[safe_labels] * valid
    return _safe_div(jnp.sum(w * nll), jnp.sum(w))


# --------------------------------------------------------------------------- dice


def dice_loss_from_probs(
    probs: jax.Array, labels: jax.Array, smooth: float = 1.0, ignore_id: int = IGNORE_ID
) -> jax.Array:
    """Soft dice over the batch: mean_c 1 − (2Σpy + s)/(Σp + Σy + s) (paper §4).

    p and the one-hot y are zeroed at ignored pixels; the mean runs over the
    non-ignore classes. The smoothing s (in numerator and denominator) makes a class
    that is neither present nor predicted cost 0, so a perfect one-hot prediction
    gives exactly 0. probs [B,H,W,C], labels [B,H,W].
    """
    _check_pair(probs, labels, "dice probs")
    num_classes = probs.shape[-1]
    dtype = _real(probs)
    valid = _valid(labels, ignore_id)[..., None].astype(dtype)
    p = probs.astype(dtype) * valid
    y = jax.nn.one_hot(labels, num_classes, dtype=dtype) * valid
    inter = jnp.sum(p * y, axis=(0, 1, 2))
    total = jnp.sum(p, axis=(0, 1, 2)) + jnp.sum(y, axis=(0, 1, 2))
    per_class = 1.0 - (2.0 * inter + smooth) / (total + smooth)
    return jnp.mean(per_class[_non_ignore(num_classes, ignore_id)])


# --------------------------------------------------------------------------- Lovász


def lovasz_softmax_from_probs(
    probs: jax.Array, labels: jax.Array, ignore_id: int = IGNORE_ID, class_sharding=None
) -> jax.Array:
    """Lovász-softmax (Berman et al. 2018), batch-flattened, classes present only.

    For each non-ignore class c: errors e = |1[y=c] − p_c| over the valid pixels of the
    whole batch, sorted descending; loss_c = <e_sorted, ∇Δ_J> with the Lovász-extension
    weights of the Jaccard loss (I = g − cumsum(fg), U = g + cumsum(1 − fg),
    J = 1 − I/U, discrete differences). Mean over classes with g > 0; 0 if none.

    Fixed shapes: every class sorts all B·H·W pixels, ignored ones last (their weight is
    exactly 0: J is already 1 there). probs [B,H,W,C], labels [B,H,W]; `class_sharding`
    (a NamedSharding splitting axis 0 over the mesh, or None) gives each device all
    pixels of some classes to sort.

    One key per pixel: e ∈ [0, 1] is non-negative, so its float32 bits order as the
    float does; shifted left by 2 they leave room for the pixel's code (ignored /
    background / foreground) and still fit a uint32. A single-operand integer sort is
    several times faster than a keyed float sort on CPU, and nothing differentiates
    through it: each pixel takes the Jaccard weight of its rank, found by binary search
    of its own key, as a constant, and the loss is <e, weight>. Pixels with equal keys
    (equal error, same kind) share the mean of their ranks' weights, which sums to the
    same loss as any order of them.
    """
    _check_pair(probs, labels, "lovasz probs")
    num_classes = probs.shape[-1]
    classes = _non_ignore(num_classes, ignore_id)
    n = int(np.prod(labels.shape))
    dtype = _real(probs)
    p = probs.astype(dtype).reshape(n, num_classes)[:, classes].T  # [K, N]
    lab = labels.reshape(n)
    valid = _valid(lab, ignore_id)[None, :]
    fg = (lab[None, :] == jnp.asarray(classes)[:, None]) & valid  # [K, N]
    if class_sharding is not None:
        # Under a batch-sharded jit XLA would partition the sort along the sharded pixel
        # axis into a distributed sort, far slower than each device sorting all pixels of
        # its own classes (8 CPU devices, 8x16x64, loss and gradient: 1.6 s against 20 ms;
        # one device 16 ms).
        p = jax.lax.with_sharding_constraint(p, class_sharding)
        fg = jax.lax.with_sharding_constraint(fg, class_sharding)
        whole = jax.sharding.NamedSharding(class_sharding.mesh, jax.sharding.PartitionSpec())
        valid = jax.lax.with_sharding_constraint(valid, whole)
    errors = jnp.abs(fg.astype(dtype) - p)
    # Ascending order of key = descending error, foreground before background at equal
    # error, ignored (key 2^32 − 1, above any valid key) last.
    # (float32 bits under x64 too: pixels within a float32 rounding share one key)
    key_errors = jax.lax.stop_gradient(errors).astype(jnp.float32)
    bits = jax.lax.bitcast_convert_type(key_errors, jnp.uint32)
    packed = (bits << 2) | jnp.where(fg, 2, 1).astype(jnp.uint32)
    keys = jnp.where(valid, jnp.uint32(0xFFFFFFFE) - packed, jnp.uint32(0xFFFFFFFF))
    keys_sorted = jax.lax.sort(keys, dimension=1)
    code_sorted = jnp.uint32(0xFFFFFFFE) - keys_sorted  # & 3: 2 fg, 1 bg, 3 ignored
    fg_sorted = ((code_sorted & 3) == 2).astype(jnp.int32)
    bg_sorted = ((code_sorted & 3) == 1).astype(jnp.int32)
    gts = jnp.sum(fg_sorted, axis=1, keepdims=True)
    inter = (gts - jnp.cumsum(fg_sorted, axis=1)).astype(dtype)
    union = (gts + jnp.cumsum(bg_sorted, axis=1)).astype(dtype)
    jac = 1.0 - _safe_div(inter, union)  # jac[i]: J after the first i + 1 pixels
    # Pixels of one key hold ranks lo..hi-1; their weights telescope to
    # jac[hi-1] − jac[lo-1] (jac[-1] = 0). hi by binary search of the pixel's key, lo
    # as the start of the run of equal keys that ends at hi − 1.
    hi = jax.vmap(lambda a, v: jnp.searchsorted(a, v, side="right"))(keys_sorted, keys)
    ranks = jnp.arange(n, dtype=hi.dtype)
    new_run = jnp.concatenate(
        [jnp.ones_like(keys_sorted[:, :1], bool), keys_sorted[:, 1:] != keys_sorted[:, :-1]],
        axis=1,
    )
    run_start = jax.lax.cummax(jnp.where(new_run, ranks, 0), axis=1)
    lo = jnp.take_along_axis(run_start, jnp.maximum(hi - 1, 0), 1)
    jac0 = jnp.concatenate([jnp.zeros_like(jac[:, :1]), jac], axis=1)  # jac0[i] = jac[i-1]
    block = jnp.take_along_axis(jac0, hi, 1) - jnp.take_along_axis(jac0, lo, 1)
    weight = jnp.where(valid, block / jnp.maximum(hi - lo, 1).astype(dtype), 0.0)
    per_class = jnp.sum(errors * jax.lax.stop_gradient(weight), axis=1)
    present = (gts[:, 0] > 0).astype(dtype)
    return _safe_div(jnp.sum(per_class * present), jnp.sum(present))


# --------------------------------------------------------------------------- boundary


def _maxpool(x: jax.Array, k: int) -> jax.Array:
    """Stride-1 k×k max-pool over H, W of [B,H,W,C] with −inf padding (same size)."""
    pad = (k - 1) // 2
    return jax.lax.reduce_window(
        x,
        -jnp.inf,
        jax.lax.max,
        (1, k, k, 1),
        (1, 1, 1, 1),
        ((0, 0), (pad, k - 1 - pad), (pad, k - 1 - pad), (0, 0)),
    )


def boundary_loss_from_probs(
    probs: jax.Array,
    labels: jax.Array,
    theta0: int = 3,
    theta: int | None = 5,
    ignore_id: int = IGNORE_ID,
) -> jax.Array:
    """Boundary loss (Bokhovkin et al. 2019; as in Lite-HDSeg / CENet; paper §4).

    Boundaries b(x) = maxpool_θ0(1 − x) − (1 − x) of the one-hot gt and of the
    probabilities, both zeroed at ignored pixels (so ignored pixels carry no boundary
    and their predictions do not matter). With the extension θ (None: no extension),
    P = Σ b_p·maxpool_θ(b_g)/Σ b_p, R = Σ maxpool_θ(b_p)·b_g/Σ b_g, BF1 = 2PR/(P+R),
    loss = mean(1 − BF1) over (image, class) pairs, non-ignore classes, whose gt has a
    boundary (0 if none). probs [B,H,W,C], labels [B,H,W].
    """
    _check_pair(probs, labels, "boundary probs")
    if theta0 < 1 or theta0 % 2 == 0 or (theta is not None and (theta < 1 or theta % 2 == 0)):
        raise ValueError(f"boundary loss: theta0={theta0}, theta={theta} must be odd and >= 1")
    num_classes = probs.shape[-1]
    dtype = _real(probs)
    valid = _valid(labels, ignore_id)[..., None].astype(dtype)
    p = probs.astype(dtype) * valid
    y = jax.nn.one_hot(labels, num_classes, dtype=dtype) * valid

    def bnd(x):
        return _maxpool(1.0 - x, theta0) - (1.0 - x)

    gb, pb = bnd(y), bnd(p)
    gb_ext, pb_ext = (gb, pb) if theta is None else (_maxpool(gb, theta), _maxpool(pb, theta))
    axes = (1, 2)
    prec = jnp.sum(pb * gb_ext, axes) / (jnp.sum(pb, axes) + _EPS)  # [B, C]
    rec = jnp.sum(pb_ext * gb, axes) / (jnp.sum(gb, axes) + _EPS)
    bf1 = 2.0 * prec * rec / (prec + rec + _EPS)
    classes = _non_ignore(num_classes, ignore_id)
    has = (jnp.sum(gb, axes) > 0)[:, classes].astype(dtype)
    return _safe_div(jnp.sum((1.0 - bf1[:, classes]) * has), jnp.sum(has))


def cenet_boundary_loss_from_probs(
    probs: jax.Array, labels: jax.Array, theta0: int = 3
) -> jax.Array:
    """CENet's boundary loss (its ``boundary_loss.py``, what its trainer optimises): the
    boundaries b(x) = maxpool_θ0(1 − x) − (1 − x) of the one-hot gt and of the
    probabilities over every pixel and class, the ignore class included; no θ extension;
    P = Σ b_p·b_g / (Σ b_p + ε), R = Σ b_p·b_g / (Σ b_g + ε), BF1 = 2PR / (P + R + ε),
    ε = 1e-7; loss = mean(1 − BF1) over all (image, class) pairs, absent classes (BF1 0,
    so 1 each) included. probs [B,H,W,C], labels [B,H,W]."""
    _check_pair(probs, labels, "boundary probs")
    if theta0 < 1 or theta0 % 2 == 0:
        raise ValueError(f"boundary loss: theta0={theta0} must be odd and >= 1")
    p = probs.astype(_real(probs))
    y = jax.nn.one_hot(labels, p.shape[-1], dtype=p.dtype)
    gb = _maxpool(1.0 - y, theta0) - (1.0 - y)
    pb = _maxpool(1.0 - p, theta0) - (1.0 - p)
    eps, axes = 1e-7, (1, 2)
    both = jnp.sum(pb * gb, axes)
    prec = both / (jnp.sum(pb, axes) + eps)
    rec = both / (jnp.sum(gb, axes) + eps)
    return jnp.mean(1.0 - 2.0 * prec * rec / (prec + rec + eps))


# --------------------------------------------------------------------------- config


def _resolve_config(loss_config: Mapping[str, Any] | None) -> dict[str, Any]:
    """The loss group with the defaults of `rangeformer_jax.config.loss_config` filled in."""
    defaults = config_lib.loss_config().to_dict()
    if loss_config is None:
        return defaults
    if isinstance(loss_config, ml_collections.ConfigDict):
        loss_config = loss_config.to_dict()
    unknown = sorted(set(loss_config) - set(defaults))
    if unknown:
        raise ValueError(
            f"loss_config: unknown keys {unknown}; expected a subset of {sorted(defaults)}"
        )
    return {**defaults, **dict(loss_config)}


def resolve_class_weights(spec: Any, num_classes: int) -> np.ndarray | None:
    """Class-weight spec (None, dataset name, "NAME:content" or sequence) -> [num_classes]
    float32 or None. A dataset name gives 1/(f_c + 0.001) from its label table's
    frequencies; "NAME:content" the same formula from its label config's full-precision
    raw-id content, as RangeNet++'s and SalsaNext's trainers compute it
    (``LabelSet.content_weights``)."""
    if spec is None:
        return None
    if isinstance(spec, str):
        name, _, source = spec.partition(":")
        if source not in ("", "content"):
            raise ValueError(f"loss_config.class_weights={spec!r}: NAME or NAME:content")
        label_set = datasets.get(name).label_set
        w = label_set.content_weights() if source else label_set.class_weights()
    else:
        w = np.asarray(spec, np.float32)
    if w.shape != (num_classes,):
        raise ValueError(
            f"loss_config.class_weights={spec!r}: gives {w.shape[0] if w.ndim else 'scalar'} "
            f"weights but the logits have {num_classes} classes"
        )
    return w


# --------------------------------------------------------------------------- combined


def head_losses(
    logits: jax.Array,
    labels: jax.Array,
    loss_config: Mapping[str, Any] | None = None,
    class_weights: np.ndarray | None = None,
    class_sharding=None,
) -> dict[str, jax.Array]:
    """Unweighted ce / dice / lovasz / boundary of one head (terms with weight 0 skipped).

    logits [B,H,W,C], labels [B,H,W]; class_weights [C] or None (already resolved);
    `class_sharding` as in `lovasz_softmax_from_probs`.
    """
    cfg = _resolve_config(loss_config)
    ignore_id = cfg["ignore_id"]
    _check_pair(logits, labels, "head logits")
    probs = jax.nn.softmax(logits.astype(_real(logits)), axis=-1)
    out = {}
    if cfg["ce_weight"]:
        out["ce"] = cross_entropy(logits, labels, class_weights, ignore_id, cfg["ce_prob_min"])
    if cfg["dice_weight"]:
        out["dice"] = dice_loss_from_probs(probs, labels, cfg["dice_smooth"], ignore_id)
    if cfg["lovasz_weight"]:
        out["lovasz"] = lovasz_softmax_from_probs(probs, labels, ignore_id, class_sharding)
    if cfg["boundary_weight"]:
        theta0 = cfg["boundary_theta0"]
        out["boundary"] = (
            cenet_boundary_loss_from_probs(probs, labels, theta0)
            if cfg["boundary_variant"] == "cenet"
            else boundary_loss_from_probs(probs, labels, theta0, cfg["boundary_theta"], ignore_id)
        )
    return out


def segmentation_loss(
    outputs: Mapping[str, Any],
    labels: jax.Array,
    loss_config: Mapping[str, Any] | None = None,
    class_sharding=None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Weighted sum of CE, dice, Lovász and boundary over the main and auxiliary heads.

    outputs: {"logits": [B,H,W,C], "aux_logits": tuple of [B,H,W,C] (may be empty or
    absent)}; labels [B,H,W] int32 (0 = ignore). Terms with weight 0 are skipped.
    Returns (total, terms) where terms holds "<head>/<term>" (unweighted, head in
    main, aux1..aux{n}), "<head>/total" (weighted by term weights) and "total"
    (Σ head_weight·head total). Any number of auxiliary heads: ``head_weights`` needs at
    least 1 + their number entries (extra entries are unused). `class_sharding`: as in
    `lovasz_softmax_from_probs`.
    """
    cfg = _resolve_config(loss_config)
    if "logits" not in outputs:
        raise ValueError(f"segmentation_loss outputs: missing 'logits' (keys {sorted(outputs)})")
    heads = [outputs["logits"], *tuple(outputs.get("aux_logits", ()) or ())]
    head_weights = tuple(cfg["head_weights"])
    if len(heads) > len(head_weights):
        raise ValueError(
            f"segmentation_loss: {len(heads)} heads but loss_config.head_weights has "
            f"{len(head_weights)} entries"
        )
    class_weights = resolve_class_weights(cfg["class_weights"], heads[0].shape[-1])
    term_weights = {
        "ce": cfg["ce_weight"],
        "dice": cfg["dice_weight"],
        "lovasz": cfg["lovasz_weight"],
        "boundary": cfg["boundary_weight"],
    }
    aux_terms = tuple(cfg["aux_terms"])
    unknown = sorted(set(aux_terms) - set(term_weights))
    if unknown:
        raise ValueError(
            f"loss_config.aux_terms: unknown terms {unknown}; expected some of {list(term_weights)}"
        )
    aux_cfg = {**cfg, **{f"{k}_weight": 0.0 for k in term_weights if k not in aux_terms}}
    terms: dict[str, jax.Array] = {}
    total = jnp.zeros((), jnp.float32)
    names = head_names(len(heads))
    for i, (name, logits, hw) in enumerate(zip(names, heads, head_weights, strict=False)):
        if not hw:
            continue
        per = head_losses(logits, labels, aux_cfg if i else cfg, class_weights, class_sharding)
        head_total = sum((term_weights[k] * v for k, v in per.items()), jnp.zeros((), jnp.float32))
        terms.update({f"{name}/{k}": v for k, v in per.items()})
        terms[f"{name}/total"] = head_total
        total = total + hw * head_total
    terms["total"] = total
    return total, terms


# --------------------------------------------------------------------------- panoptic


def panoptic_loss(
    outputs: Mapping[str, Any],
    heatmap_target: jax.Array,
    offset_target: jax.Array,
    thing_mask: jax.Array,
    loss_config: Mapping[str, Any] | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Centre-heatmap MSE and XY-offset L1 on thing pixels (Panoptic-PolarNet; paper §3.2).

    outputs: {"heatmap": [B,H,W,1], "offset": [B,H,W,2]}; targets from
    ``panoptic_targets``: heatmap [B,H,W], offset [B,H,W,2], thing_mask [B,H,W] bool.
    heatmap = mean over thing pixels of (h − ĥ)²; offset = mean over thing pixels of
    |Δx| + |Δy|. Returns (heatmap_weight·heatmap + offset_weight·offset,
    {"heatmap", "offset", "total"}).
    """
    cfg = _resolve_config(loss_config)
    for key in ("heatmap", "offset"):
        if key not in outputs:
            raise ValueError(f"panoptic_loss outputs: missing {key!r} (keys {sorted(outputs)})")
    hm, off = outputs["heatmap"], outputs["offset"]
    b, h, w = thing_mask.shape
    if hm.shape != (b, h, w, 1) or off.shape != (b, h, w, 2):
        raise ValueError(
            f"panoptic_loss: heatmap {hm.shape} / offset {off.shape} do not match "
            f"thing_mask {thing_mask.shape} (expected [B,H,W,1] / [B,H,W,2])"
        )
    if heatmap_target.shape != (b, h, w) or offset_target.shape != (b, h, w, 2):
        raise ValueError(
            f"panoptic_loss: targets heatmap {heatmap_target.shape} / offset "
            f"{offset_target.shape} do not match thing_mask {thing_mask.shape}"
        )
    m = thing_mask.astype(_real(outputs["heatmap"]))
    count = jnp.sum(m)
    hm_err = (hm[..., 0].astype(m.dtype) - heatmap_target) ** 2
    off_err = jnp.sum(jnp.abs(off.astype(m.dtype) - offset_target), axis=-1)
    hm_loss = _safe_div(jnp.sum(hm_err * m), count)
    off_loss = _safe_div(jnp.sum(off_err * m), count)
    total = cfg["heatmap_weight"] * hm_loss + cfg["offset_weight"] * off_loss
    return total, {"heatmap": hm_loss, "offset": off_loss, "total": total}
