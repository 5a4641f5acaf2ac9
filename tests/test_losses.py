"""Tests for rangeformer_jax.losses (hand-computed values, Lovász brute force, masking)."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rangeformer_jax import config as config_lib
from rangeformer_jax import losses
from rangeformer_jax.data import labels as labels_lib


def _img(rows):
    """[W, C] probabilities of one 1×W image -> [1, 1, W, C]."""
    return jnp.asarray(rows, jnp.float32)[None, None]


def _random_batch(seed=0, b=2, h=6, w=10, c=5, ignore_frac=0.2):
    rng = np.random.default_rng(seed)
    labels = rng.integers(1, c, size=(b, h, w)).astype(np.int32)
    labels[rng.random((b, h, w)) < ignore_frac] = 0
    logits = rng.normal(size=(b, h, w, c)).astype(np.float32) * 2
    return jnp.asarray(logits), jnp.asarray(labels)


# ----------------------------------------------------------------------------- CE


def test_cross_entropy_hand_values():
    # pixel a: label 1, softmax [1/5, 1/5, 3/5] -> nll ln 5; pixel b: label 2, uniform
    # -> nll ln 3; pixel c: ignored.
    logits = _img([[0.0, 0.0, math.log(3.0)], [0.0, 0.0, 0.0], [5.0, -3.0, 1.0]])
    labels = jnp.asarray([[[1, 2, 0]]], jnp.int32)
    np.testing.assert_allclose(
        losses.cross_entropy(logits, labels), (math.log(5) + math.log(3)) / 2, rtol=1e-6
    )
    w = np.asarray([0.0, 2.0, 1.0], np.float32)
    eager = losses.cross_entropy(logits, labels, w)
    np.testing.assert_allclose(eager, (2 * math.log(5) + math.log(3)) / 3, rtol=1e-6)
    np.testing.assert_allclose(jax.jit(losses.cross_entropy)(logits, labels, w), eager, rtol=1e-6)


def test_cross_entropy_kitti_weights_shape_checked():
    logits, labels = _random_batch(c=5)
    with pytest.raises(ValueError, match="class_weights"):
        losses.cross_entropy(logits, labels, labels_lib.SEMANTIC_KITTI.class_weights())


# ----------------------------------------------------------------------------- dice


def test_dice_hand_value():
    probs = _img([[0.1, 0.7, 0.2], [0.2, 0.3, 0.5], [0.3, 0.3, 0.4]])
    labels = jnp.asarray([[[1, 2, 0]]], jnp.int32)
    # class 1: 1 - (2*0.7 + 1)/(1.0 + 1 + 1) = 1/5; class 2: 1 - (2*0.5 + 1)/(0.7 + 1 + 1) = 7/27
    expected = (1 / 5 + 7 / 27) / 2
    eager = losses.dice_loss_from_probs(probs, labels)
    np.testing.assert_allclose(eager, expected, rtol=1e-6)
    np.testing.assert_allclose(
        jax.jit(losses.dice_loss_from_probs)(probs, labels), eager, rtol=1e-6
    )


def test_dice_and_boundary_zero_for_perfect_one_hot():
    _, labels = _random_batch(seed=3, b=2, h=8, w=16, c=6)
    onehot = jax.nn.one_hot(labels, 6)

    @jax.jit
    def values(probs, logits):
        return jnp.stack(
            [
                losses.dice_loss_from_probs(probs, labels),
                losses.boundary_loss_from_probs(probs, labels),
                losses.boundary_loss_from_probs(probs, labels, theta=None),
                losses.lovasz_softmax_from_probs(probs, labels),
                # and through the softmax of saturated logits
                losses.dice_loss_from_probs(jax.nn.softmax(logits, axis=-1), labels),
                losses.boundary_loss_from_probs(jax.nn.softmax(logits, axis=-1), labels),
                losses.lovasz_softmax_from_probs(jax.nn.softmax(logits, axis=-1), labels),
                # the test must actually contain boundaries: uniform predictions score badly
                losses.boundary_loss_from_probs(jnp.full_like(probs, 1 / 6), labels),
            ]
        )

    v = np.asarray(values(onehot, 60.0 * onehot))
    np.testing.assert_allclose(v[:7], 0.0, atol=1e-5)
    assert v[7] > 0.5


# ----------------------------------------------------------------------------- Lovász


def test_lovasz_hand_value():
    probs = _img([[0.1, 0.8, 0.1], [0.1, 0.4, 0.5], [0.1, 0.3, 0.6]])
    labels = jnp.asarray([[[1, 1, 2]]], jnp.int32)
    # class 1: e = [.2, .6, .3] -> sorted [.6 fg, .3 bg, .2 fg], J = [1/2, 2/3, 1],
    #   weights [1/2, 1/6, 1/3] -> 5/12; class 2: e = [.1, .5, .4] -> [.5 bg, .4 fg, .1 bg],
    #   J = [1/2, 1, 1], weights [1/2, 1/2, 0] -> 9/20.  Mean = 13/30.
    eager = losses.lovasz_softmax_from_probs(probs, labels)
    np.testing.assert_allclose(eager, 13 / 30, rtol=1e-6)
    np.testing.assert_allclose(
        jax.jit(losses.lovasz_softmax_from_probs)(probs, labels), eager, rtol=1e-6
    )


def _jaccard_set_loss(mispredicted: set[int], gt: set[int]) -> float:
    union = gt | mispredicted
    return len(mispredicted) / len(union) if union else 0.0


def _lovasz_brute(probs: np.ndarray, labels: np.ndarray, ignore_id: int = 0) -> float:
    """Lovász extension as a Choquet integral: ∫_0^1 Δ({i : e_i >= t}) dt, per class."""
    p = probs.reshape(-1, probs.shape[-1]).astype(np.float64)
    y = labels.reshape(-1)
    keep = y != ignore_id
    p, y = p[keep], y[keep]
    vals = []
    for c in range(p.shape[1]):
        if c == ignore_id or not (y == c).any():
            continue
        e = np.abs((y == c).astype(np.float64) - p[:, c])
        gt = set(np.flatnonzero(y == c).tolist())
        levels = np.unique(np.concatenate([[0.0], e]))
        total = 0.0
        for lo, hi in itertools.pairwise(levels):
            total += (hi - lo) * _jaccard_set_loss(set(np.flatnonzero(e >= hi).tolist()), gt)
        vals.append(total)
    return float(np.mean(vals)) if vals else 0.0


@pytest.mark.parametrize("seed", range(6))
def test_lovasz_matches_brute_force_extension(seed):
    rng = np.random.default_rng(seed)
    c = 4
    labels = rng.integers(0, c, size=(2, 2, 3)).astype(np.int32)
    labels[0, 0, 0] = 1
    if seed % 2:
        labels[labels == 3] = 2  # a class absent from the batch
    probs = rng.dirichlet(np.ones(c), size=(2, 2, 3)).astype(np.float32)
    if seed == 4:
        probs = np.round(probs * 4) / 4  # ties in the errors
        probs /= probs.sum(-1, keepdims=True)
    got = float(losses.lovasz_softmax_from_probs(jnp.asarray(probs), jnp.asarray(labels)))
    assert got == pytest.approx(_lovasz_brute(probs, labels), rel=1e-5, abs=1e-6)


def test_lovasz_gradient_matches_finite_differences_and_ignores_masked():
    rng = np.random.default_rng(7)
    labels = jnp.asarray(rng.integers(0, 3, size=(1, 3, 4)), jnp.int32)
    probs = jnp.asarray(rng.dirichlet(np.ones(3), size=(1, 3, 4)), jnp.float32)
    f = lambda q: losses.lovasz_softmax_from_probs(q, labels)
    g = np.asarray(jax.grad(f)(probs))
    assert np.all(g[np.asarray(labels) == 0] == 0)
    assert np.all(g[..., 0] == 0)  # ignore channel is never scored
    # piecewise linear: central differences are exact away from ties
    p64 = np.asarray(probs, np.float64)
    h = 1e-3
    for idx in [(0, 0, 0, 1), (0, 1, 2, 2), (0, 2, 3, 1), (0, 1, 1, 2)]:
        up, dn = p64.copy(), p64.copy()
        up[idx] += h
        dn[idx] -= h
        fd = (_lovasz_brute(up, np.asarray(labels)) - _lovasz_brute(dn, np.asarray(labels))) / (
            2 * h
        )
        assert g[idx] == pytest.approx(fd, abs=1e-3)


def test_lovasz_gradient_at_tied_errors_is_shared_and_exact_along_the_tie():
    """Pixels with equal errors of the same kind share one weight (the mean of their ranks'
    weights), which makes the gradient exact along any move that keeps them tied."""
    rng = np.random.default_rng(3)
    labels = rng.integers(1, 3, size=(1, 2, 6)).astype(np.int32)
    probs = rng.dirichlet(np.ones(3), size=(1, 2, 6))
    labels[0, 1, :4], probs[0, 1, :4] = 1, probs[0, 0, 0]  # four copies of one pixel
    labels[0, 0, 0] = 1
    probs = probs.astype(np.float32)
    f = lambda q: losses.lovasz_softmax_from_probs(q, jnp.asarray(labels))
    g = np.asarray(jax.grad(f)(jnp.asarray(probs)))
    tied = [(0, 0, 0), (0, 1, 0), (0, 1, 1), (0, 1, 2), (0, 1, 3)]
    for c in (1, 2):
        assert len({float(g[i + (c,)]) for i in tied}) == 1, g[..., c]
    d = np.zeros_like(probs, np.float64)
    for i in tied:
        d[i + (1,)] = 1.0  # raise class 1's probability of all five together
    h = 1e-3
    p64 = probs.astype(np.float64)
    fd = (_lovasz_brute(p64 + h * d, labels) - _lovasz_brute(p64 - h * d, labels)) / (2 * h)
    assert float(np.sum(g * d)) == pytest.approx(fd, abs=1e-4)


# ----------------------------------------------------------------------------- boundary


def test_boundary_hand_values():
    labels = jnp.asarray([[[1, 1, 2, 2]]], jnp.int32)
    probs = _img([[0, 1.0, 0], [0, 0.75, 0.25], [0, 0.25, 0.75], [0, 0, 1.0]])
    # gt boundaries: class 1 [0,1,0,0], class 2 [0,0,1,0];
    # pred boundaries: class 1 [.25,.5,.25,0], class 2 [0,.25,.5,.25].
    # no extension: P = R = .5 per class -> BF1 .5 -> loss .5
    np.testing.assert_allclose(
        losses.boundary_loss_from_probs(probs, labels, theta=None), 0.5, rtol=1e-5
    )
    # θ = 5 covers the whole row: P = 1, R = .5 -> BF1 = 2/3 -> loss 1/3
    eager = losses.boundary_loss_from_probs(probs, labels, theta=5)
    np.testing.assert_allclose(eager, 1 / 3, rtol=1e-5)
    jitted = jax.jit(losses.boundary_loss_from_probs, static_argnames=("theta0", "theta"))
    np.testing.assert_allclose(jitted(probs, labels, theta=5), eager, rtol=1e-6)


def test_boundary_rejects_even_kernel():
    logits, labels = _random_batch()
    with pytest.raises(ValueError, match="odd"):
        losses.boundary_loss_from_probs(jax.nn.softmax(logits, axis=-1), labels, theta0=2)


# ----------------------------------------------------------------------------- masking


def test_masked_equals_subset():
    logits, labels = _random_batch(seed=1, b=2, h=5, w=7, c=5, ignore_frac=0.3)
    keep = np.asarray(labels).reshape(-1) != 0
    sub_logits = jnp.asarray(np.asarray(logits).reshape(-1, 5)[keep])[None, None]
    sub_labels = jnp.asarray(np.asarray(labels).reshape(-1)[keep])[None, None]
    w = np.linspace(0.0, 2.0, 5).astype(np.float32)

    def all_terms(a, b):
        return jnp.stack(
            [
                losses.cross_entropy(a, b),
                losses.cross_entropy(a, b, w),
                losses.dice_loss_from_probs(jax.nn.softmax(a, axis=-1), b),
                losses.lovasz_softmax_from_probs(jax.nn.softmax(a, axis=-1), b),
            ]
        )

    f = jax.jit(all_terms)
    np.testing.assert_allclose(f(logits, labels), f(sub_logits, sub_labels), rtol=1e-5)


def test_ignored_pixels_change_nothing():
    logits, labels = _random_batch(seed=2, b=2, h=6, w=9, c=5, ignore_frac=0.3)
    noise = jax.random.normal(jax.random.PRNGKey(0), logits.shape) * 10
    other = jnp.where((labels == 0)[..., None], noise, logits)
    cfg = {"class_weights": None}
    outs = {"logits": logits, "aux_logits": (logits * 0.5,) * 4}
    outs2 = {
        "logits": other,
        "aux_logits": tuple(
            jnp.where((labels == 0)[..., None], noise, a) for a in outs["aux_logits"]
        ),
    }
    f = jax.jit(lambda o: losses.segmentation_loss(o, labels, cfg)[1])
    t1, t2 = f(outs), f(outs2)
    for k in t1:
        np.testing.assert_allclose(t1[k], t2[k], rtol=1e-5, err_msg=k)


def test_everything_masked_gives_zero_and_finite_grads():
    logits, _ = _random_batch(seed=4, c=20)
    labels = jnp.zeros(logits.shape[:3], jnp.int32)

    def f(x):
        return losses.segmentation_loss({"logits": x, "aux_logits": (x,) * 4}, labels)

    (total, terms), g = jax.jit(jax.value_and_grad(f, has_aux=True))(logits)
    assert float(total) == 0.0
    assert all(np.isfinite(np.asarray(v)) for v in terms.values())
    assert np.all(np.isfinite(np.asarray(g)))
    assert float(jnp.max(jnp.abs(g))) == 0.0


# ----------------------------------------------------------------------------- combined


def test_segmentation_loss_combines_terms():
    logits, labels = _random_batch(seed=5, b=2, h=8, w=12, c=20)
    aux = tuple(logits * s for s in (0.5, 1.5, -1.0, 2.0))
    outs = {"logits": logits, "aux_logits": aux}
    cfg = config_lib.loss_config()
    cfg.head_weights = (1.0, 0.4, 0.3, 0.2, 0.1)
    total, terms = jax.jit(lambda o: losses.segmentation_loss(o, labels, cfg))(outs)
    cw = labels_lib.SEMANTIC_KITTI.class_weights()

    @jax.jit
    def parts_of(x):
        return {
            "ce": losses.cross_entropy(x, labels, cw),
            "dice": losses.dice_loss_from_probs(jax.nn.softmax(x, axis=-1), labels),
            "lovasz": losses.lovasz_softmax_from_probs(jax.nn.softmax(x, axis=-1), labels),
            "boundary": losses.boundary_loss_from_probs(jax.nn.softmax(x, axis=-1), labels),
        }

    expected = 0.0
    for name, x, hw in zip(losses.HEAD_NAMES, (logits, *aux), cfg.head_weights, strict=True):
        parts = parts_of(x)
        for k, v in parts.items():
            np.testing.assert_allclose(terms[f"{name}/{k}"], v, rtol=1e-5)
        head = parts["ce"] + parts["dice"] + 1.5 * parts["lovasz"] + parts["boundary"]
        np.testing.assert_allclose(terms[f"{name}/total"], head, rtol=1e-5)
        expected += hw * float(head)
    np.testing.assert_allclose(total, expected, rtol=1e-5)
    np.testing.assert_allclose(terms["total"], total)

    # eval-time outputs without auxiliary heads, and a zero-weight term is skipped
    t_main, terms_main = jax.jit(
        lambda x: losses.segmentation_loss(
            {"logits": x, "aux_logits": ()}, labels, {"boundary_weight": 0.0}
        )
    )(logits)
    assert "aux1/ce" not in terms_main and "main/boundary" not in terms_main
    np.testing.assert_allclose(
        t_main, terms["main/total"] - float(terms["main/boundary"]), rtol=1e-5
    )


def test_aux_terms_and_zero_weight_heads():
    logits, labels = _random_batch(seed=6, b=2, h=8, w=12, c=20)
    outs = {"logits": logits, "aux_logits": (logits * 0.5, logits * 2.0, logits, -logits)}
    full = jax.jit(lambda o: losses.segmentation_loss(o, labels)[1])(outs)
    cfg = {"aux_terms": ("ce",), "head_weights": (1.0, 1.0, 0.0, 1.0, 1.0)}
    total, terms = jax.jit(lambda o: losses.segmentation_loss(o, labels, cfg))(outs)
    assert "aux2/ce" not in terms  # weight 0: not computed at all
    assert set(k for k in terms if k.startswith("aux1/")) == {"aux1/ce", "aux1/total"}
    np.testing.assert_allclose(terms["aux1/total"], full["aux1/ce"], rtol=1e-6)
    np.testing.assert_allclose(terms["main/total"], full["main/total"], rtol=1e-6)
    want = full["main/total"] + full["aux1/ce"] + full["aux3/ce"] + full["aux4/ce"]
    np.testing.assert_allclose(total, want, rtol=1e-5)
    with pytest.raises(ValueError, match="aux_terms"):
        losses.segmentation_loss(outs, labels, {"aux_terms": ("lovaz",)})


def test_segmentation_loss_config_errors():
    logits, labels = _random_batch(c=5)
    with pytest.raises(ValueError, match="unknown keys"):
        losses.segmentation_loss({"logits": logits}, labels, {"lovasz_wieght": 1.0})
    with pytest.raises(ValueError, match="class_weights"):
        losses.segmentation_loss({"logits": logits}, labels, {"class_weights": "semantic_kitti"})
    with pytest.raises(ValueError, match="head_weights"):
        losses.segmentation_loss(
            {"logits": logits, "aux_logits": (logits,) * 4},
            labels,
            {"class_weights": None, "head_weights": (1.0, 1.0)},
        )
    with pytest.raises(ValueError, match="logits"):
        losses.segmentation_loss({"aux_logits": ()}, labels)


# ----------------------------------------------------------------------------- panoptic


def test_panoptic_loss_hand_values():
    thing = jnp.asarray([[[True, False, True]]])
    hm_t = jnp.asarray([[[1.0, 0.5, 0.2]]])
    off_t = jnp.asarray([[[[1.0, 2.0], [9.0, 9.0], [0.0, -1.0]]]])
    outs = {
        "heatmap": jnp.asarray([[[[0.5], [0.0], [0.2]]]]),
        "offset": jnp.asarray([[[[0.0, 2.5], [0.0, 0.0], [1.0, 1.0]]]]),
    }
    total, terms = losses.panoptic_loss(outs, hm_t, off_t, thing)
    # heatmap: (0.25 + 0) / 2; offset: ((1 + .5) + (1 + 2)) / 2
    np.testing.assert_allclose(terms["heatmap"], 0.125, rtol=1e-6)
    np.testing.assert_allclose(terms["offset"], 2.25, rtol=1e-6)
    np.testing.assert_allclose(total, 100 * 0.125 + 10 * 2.25, rtol=1e-6)
    # no thing pixels: zero loss, finite gradients
    none = jnp.zeros_like(thing)
    g = jax.jit(jax.grad(lambda o: losses.panoptic_loss(o, hm_t, off_t, none)[0]))(outs)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in g.values())
    with pytest.raises(ValueError, match="offset"):
        losses.panoptic_loss({"heatmap": outs["heatmap"]}, hm_t, off_t, thing)
