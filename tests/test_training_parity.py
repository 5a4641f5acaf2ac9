"""Our training against the trainer behind the published numbers, step for step.

CENet's own ``trainer.py`` (with its network, losses and schedulers, loaded unmodified from
``../shared/reference/peers/cenet``) against our jitted train step for 10 steps of CENet
(Hardswish, cosine warm restarts) and FIDNet (LeakyReLU, warm-up then decay) on crops of
the shared real scans: how the two are run and compared is ``benchmarks/training_parity.py``
(whose table BENCHMARKS.md shows); the bounds are asserted here.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import REFERENCE_PEERS

pytestmark = pytest.mark.parity


@pytest.fixture(scope="module")
def parity():
    pytest.importorskip("torch", reason="the parity extra (torch) is not installed")
    pytest.importorskip("cv2", reason="CENet's trainer and boundary loss import cv2")
    if not (REFERENCE_PEERS / "cenet" / "trainer.py").is_file():
        pytest.skip("CENet's trainer.py not found (../shared/reference/peers absent)")
    import torch

    from benchmarks import training_parity

    # two xdist workers share the two cores: one torch thread each (jax's own are per worker)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield training_parity
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def batches(parity, kitti_root):
    return parity.real_batches(kitti_root)


@pytest.mark.slow  # the trainer twice and ours, 10 steps of each base network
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
