"""Our training against the trainer behind the published numbers, step for step.

CENet's own ``trainer.py`` (with its network, losses and schedulers, loaded unmodified from
``../shared/reference/peers/cenet``) against our jitted train step for 7 steps of CENet
(Hardswish, cosine warm restarts) and FIDNet (LeakyReLU, warm-up then decay) on crops of
the shared real scans: how the two are run and compared is ``benchmarks/training_parity.py``
(whose table BENCHMARKS.md shows); the bounds are asserted here. The same for the classics'
recipes against lidar-bonnetal's and SalsaNext's trainers (``benchmarks/classics_parity.py``).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import cenet_code

pytestmark = pytest.mark.parity


@pytest.fixture(scope="module")
def parity():
    with cenet_code("trainer.py", "training_parity") as module:
        yield module


# The first 7 of the schedules' 10 steps (benchmarks/training_parity.py runs all 10): the
# 3-step warm-up, the decay, and CENet's warm restart at step 7 all fall within them.
STEPS = 7


@pytest.fixture(scope="module")
def batches(parity, kitti_root):
    return parity.real_batches(kitti_root, steps=STEPS)


@pytest.mark.slow  # the trainer twice and ours, 7 steps of each base network
@pytest.mark.parametrize("network", ["cenet", "fidnet"])
def test_the_trainer_step_for_step(parity, network, batches, tmp_path):
    """Each step's loss and terms within 1e-4 (or 10x the trainer's own spread under a 1e-6
    change of its start), the learning rate equal, every parameter and BatchNorm statistic
    within 1e-3 (or 10x that spread); the first two steps, before any divergence can build
    up, within 1e-5."""
    scheduler, act = parity.NETWORKS[network]
    r = parity.peer_training_parity(network, scheduler, act, batches, tmp_path)
    print(network, "ours", parity.worst(r["ours"]), "trainer", parity.worst(r["noise"]))
    parity.assert_within(r["ours"], r["noise"])
    assert r["ours"]["loss"][:2].max() <= 1e-5, r["ours"]["loss"]
    # the bounds mean something: the trainer's own spread stays far below a step's change
    assert r["noise"]["loss"].max() < 1e-2
    assert np.isfinite(r["step_s"]["ours"]) and r["step_s"]["trainer"] > 0


@pytest.fixture(scope="module")
def classics(parity):
    from benchmarks import classics_parity

    for tree in classics_parity.TREES.values():
        if not tree.is_dir():
            pytest.skip(f"reference tree {tree} not found (../shared/reference/peers absent)")
    return classics_parity


@pytest.mark.slow  # their trainer twice and ours, 7 steps of SqueezeSeg / SalsaNext
@pytest.mark.parametrize("recipe", ["rangenet", "salsanext"])
def test_classic_recipe_against_its_trainer(parity, classics, recipe, batches, tmp_path):
    """configs/kitti_rangenet.py against lidar-bonnetal's trainer.py (one trainer for all
    four arch configs; run on SqueezeSeg, the cheapest network) and kitti_salsanext.py
    against SalsaNext's (with its Lovász term and BatchNorms), both unmodified: class
    weights equal bit for bit (computed from semantic-kitti.yaml's content, which the
    trainer reads from the reference tree and we from the package), then the CENet
    trainer's bounds: each step's loss and terms within 1e-4 or 10x the trainer's own
    spread, the learning rate (warm-up then decay) within 1e-5, parameters and BatchNorm
    statistics within 1e-3 or 10x that spread."""
    r = classics.recipe_training_parity(recipe, batches, tmp_path)
    print(recipe, "ours", parity.worst(r["ours"]), "trainer", parity.worst(r["noise"]))
    np.testing.assert_array_equal(r["class_weights"]["ours"], r["class_weights"]["trainer"])
    parity.assert_within(r["ours"], r["noise"])
    # the first two steps, before divergence builds up, within 5e-5: under the tests'
    # unoptimised XLA (conftest) our float32 sum of the crops' weighted CE rounds to 1.5e-5
    # (the probabilities agree to 7e-8; 7e-7 with XLA's optimisations, as benchmarks run)
    assert r["ours"]["loss"][:2].max() <= 5e-5, r["ours"]["loss"]
    assert r["noise"]["loss"].max() < 1e-2
    terms = {"ce", "lovasz"} if recipe == "salsanext" else {"ce"}
    assert terms <= set(r["ours"]) and "boundary" not in r["ours"]
    assert bool(r["ours"]["batch_stats"]) == (recipe == "salsanext")


@pytest.mark.slow  # HF's SegFormer twice and ours, 7 steps of the test variant
def test_segformer_trained_by_our_recipe_step_for_step(parity, batches):
    """RangeFormer's encoder + semantic head (test variant) against Hugging Face's
    SegformerForSemanticSegmentation of the same configuration (dropout and drop path 0),
    torch.optim.AdamW + OneCycleLR + clip_grad_norm_ with weighted CE + 1.5 x Berman's
    Lovász, against our jitted step with configs/kitti.py's recipe, 7 steps from HF's
    initialisation: the same bounds as the CENet trainer's (parameters the trained function
    does not see excluded: training_parity.FUNCTION_BLIND)."""
    pytest.importorskip("transformers", reason="the parity extra (transformers) is not installed")
    r = parity.segformer_training_parity(batches)
    print("segformer ours", parity.worst(r["ours"]), "torch", parity.worst(r["noise"]))
    parity.assert_within(r["ours"], r["noise"])
    # (torch's own spread is ~1e-7 here: the bound is the 1e-4 tolerance itself)
    assert r["noise"]["loss"].max() < 1e-5, r["noise"]["loss"]
    assert {"ce", "lovasz"} <= set(r["ours"]) and len(r["ours"]["params"]) > 20


def test_the_trainer_is_served_its_own_files(parity):
    """The trainer's imports come from the reference files while it runs, and leave no
    trace in sys.modules after."""
    import sys

    pytest.importorskip("torch")
    with parity._cenet_trainer_class(parity.boundary_module()) as trainer_class:
        assert sys.modules["modules.network.ResNet"].__file__.endswith("cenet/ResNet.py")
        assert trainer_class.__module__ == "_peer_trainer"
        assert hasattr(trainer_class, "train_epoch")
    assert "modules.network.ResNet" not in sys.modules and "dataset.kitti.parser" not in sys.modules


def test_whole_loss_gradient_equals_float64_central_differences(batches):
    """Where no original trainer exists: REM (Linear -> BatchNorm in train mode -> GELU,
    three times), the dice and boundary terms on all five heads beside CE and Lovász, and
    the panoptic heatmap and offset losses. In float64, the gradient of the whole loss
    (train.compute_loss with the default loss group, panoptic terms included) with respect to REM's
    parameters and to every head's output equals central differences along random
    directions to 1e-6 relative. Labels: a crop of a real scan's range image; the five
    heads read REM's features through fixed random 1x1 maps."""
    import jax
    import jax.numpy as jnp

    from rangeformer_jax import config as config_lib
    from rangeformer_jax import train
    from rangeformer_jax.data import labels as L
    from rangeformer_jax.models import rangeformer

    loss_cfg = config_lib.loss_config()  # the default group: every term on every head
    assert len(loss_cfg.head_weights) == 5 and loss_cfg.dice_weight and loss_cfg.boundary_weight
    assert loss_cfg.heatmap_weight and loss_cfg.offset_weight
    k = L.SEMANTIC_KITTI.num_classes
    rng = np.random.default_rng(0)
    x_np = batches[0]["range_image"][:, :16, :32]
    label = batches[0]["label"][:, :16, :32]
    with jax.enable_x64(True):
        x = jnp.asarray(x_np, jnp.float64)
        rem = rangeformer.RangeEmbedding(dtype=jnp.float64, param_dtype=jnp.float64)
        v = jax.jit(lambda x: rem.init(jax.random.key(0), x, False))(x)
        readout = jnp.asarray(rng.normal(size=(5, 128, k)) / np.sqrt(128))
        targets = {
            "label": jnp.asarray(label),
            "heatmap": jnp.asarray(rng.random(label.shape)),
            "offset": jnp.asarray(rng.normal(size=(*label.shape, 2))),
            # (the crop has no thing class: a random third of its labelled pixels)
            "thing_mask": jnp.asarray((rng.random(label.shape) < 0.3) & (label > 0)),
        }
        assert bool(targets["thing_mask"].any())

        def loss(params, outs):
            f, _ = rem.apply(
                {"params": params, "batch_stats": v["batch_stats"]}, x, True,
                mutable=["batch_stats"],
            )  # fmt: skip
            heads = [f @ readout[i] + outs["logits"][i] for i in range(5)]
            out = {"logits": heads[0], "aux_logits": tuple(heads[1:]),
                   "heatmap": outs["heatmap"], "offset": outs["offset"]}  # fmt: skip
            return train.compute_loss(out, targets, loss_cfg, panoptic=True)[0]

        outs = {
            "logits": jnp.asarray(rng.normal(size=(5, *label.shape, k))),
            "heatmap": jnp.asarray(rng.random((*label.shape, 1))),
            "offset": jnp.asarray(rng.normal(size=(*label.shape, 2))),
        }
        args = (v["params"], outs)
        # Jitted: run op by op, the whole loss dispatches thousands of float64 ops 7 times.
        grads = jax.jit(jax.grad(loss, argnums=(0, 1)))(*args)
        loss = jax.jit(loss)
        # The directions and steps in numpy (float64): op by op in jax, each leaf's shape
        # would compile its own small programs.
        leaves, tree = jax.tree.flatten(jax.device_get(args))
        g_leaves = [np.asarray(g) for g in jax.tree.leaves(grads)]
        for seed in range(3):
            r = np.random.default_rng(seed + 10)
            d = [r.normal(size=a.shape) for a in leaves]
            # small enough that no Lovász order or max-pool winner changes along the step
            eps = 1e-6
            moved = [
                tree.unflatten([a + t * b for a, b in zip(leaves, d, strict=True)])
                for t in (eps, -eps)
            ]
            fd = (loss(*moved[0]) - loss(*moved[1])) / (2 * eps)
            exact = sum(float(np.vdot(g, u)) for g, u in zip(g_leaves, d, strict=True))
            assert abs(float(fd) - exact) <= 1e-6 * abs(exact), (seed, fd, exact)
