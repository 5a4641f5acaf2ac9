"""A CENet / FIDNet model as CENet's authors release it: the file their trainer writes,
made a workdir by ``launch.py --mode=import`` and labelled by our predict / eval, against
CENet's own inference path (``user.py`` with ``parser.py``, ``laserscan.py``,
``ResNet.py`` / ``Fid.py`` and ``KNN.py``, unmodified, from ../shared/reference/peers) on
the shared real scans. How both sides run: ``benchmarks/released_parity.py`` (its table is
in BENCHMARKS.md); the bounds are asserted here.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import cenet_code

pytestmark = pytest.mark.parity


@pytest.fixture(scope="module")
def harness():
    with cenet_code("user.py", "released_parity") as module:
        yield module


# FIDNet (0 of 373,751 points differ) is run by benchmarks/released_parity.py: its path
# is CENet's but for the network, whose conversion tests/test_peers.py checks.
@pytest.mark.parametrize("network", ["cenet"])
def test_released_model_labels_as_cenets_inference_does(harness, kitti_root, tmp_path, network):
    """With `knn_rule="peer"` (the imported workdir's) every point's label equals CENet's
    user.py's, up to float32 near-ties of the network's argmax. Measured: CENet 3 of 373,751
    points (one pixel whose top-2 softmax gap is 4.8e-8), FIDNet 0. CENet's side runs with
    its first-point mask fixed (the next test shows that is its only input difference)."""
    full = network == "cenet"  # eval and the notebook: once is enough
    rows = harness.compare(
        network, kitti_root, tmp_path, rules=("peer",), as_is=False, evaluate=full
    )
    peer = rows["peer", "fixed"]
    assert peer["scans"] == 3 and peer["points"] > 370_000
    assert peer["fraction"] <= 2e-5, peer
    if not full:
        return
    # --mode=eval prints the mIoU of the labels --mode=predict writes, and CENet's labels
    # scored alike agree with it to within those near-tie points.
    ours = harness._read_labels(tmp_path / "workdir" / "predict_peer")
    assert peer["point_miou"] == pytest.approx(harness.peer_miou(ours, kitti_root), abs=1e-12)
    assert peer["point_miou"] == pytest.approx(rows["theirs_point_miou"], abs=1e-4)
    assert peer["point_miou"] > 0  # a random network, but not one class everywhere
    # The notebook's Predictor on the workdir alone (its own config) labels as predict does.
    from rangeformer_jax import inference
    from rangeformer_jax.data import labels

    points = np.fromfile(kitti_root / "sequences" / "00" / "velodyne" / "000001.bin", np.float32)
    predictor = inference.Predictor.from_workdir(tmp_path / "workdir")
    got = predictor(points.reshape(-1, 4))
    np.testing.assert_array_equal(got, labels.SEMANTIC_KITTI.lut()[ours["000001"]])


def test_cenets_laserscan_empties_the_first_points_pixel(harness, kitti_scans):
    """CENet's laserscan.py (as is) gives the network an input equal to ours except at one
    pixel per scan: the one won by the scan's first point, which its `proj_idx > 0` mask
    counts as empty. Everything else (range, xyz, remission, which point wins) is equal."""
    from rangeformer_jax.data import projection

    scan_module = harness._laserscan(first_point_fix=False)
    for points, _, _ in kitti_scans:
        scan = scan_module.LaserScan(project=True, H=64, W=512, fov_up=3.0, fov_down=-25.0)
        scan.set_points(points[:, :3], points[:, 3])
        ours = projection.rasterize(points, 64, 512, 3.0, -25.0)
        np.testing.assert_array_equal(scan.proj_idx, ours.proj_idx)
        differ = np.argwhere((scan.proj_mask > 0) != (ours.proj_idx >= 0))
        first = np.argwhere(ours.proj_idx == 0)
        if len(first):  # point 0 won its pixel: that pixel, and only it
            np.testing.assert_array_equal(differ, first)
        else:
            assert len(differ) == 0
