"""Weights in (`model.init_from`, rangeformer_jax/pretrained.py): Hugging Face SegFormer
checkpoints, CENet / FIDNet trainer files and workdirs start a run; files are read with
``weights_only=True`` and an allow-list; unreadable, truncated and wrong-network files stop
with one line naming the file."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import cenet_code

from rangeformer_jax import pretrained, train
from rangeformer_jax.models import convert

REPO = pathlib.Path(__file__).resolve().parents[1]
# One worker builds the trainer file (module fixture) for all of them.
pytestmark = [pytest.mark.parity, pytest.mark.xdist_group("pretrained")]


@pytest.fixture(scope="module")
def torch():
    return pytest.importorskip("torch", reason="the parity extra (torch) is not installed")


@pytest.fixture(scope="module")
def trainer_file(torch, tmp_path_factory):
    """A CENet checkpoint as CENet's trainer writes it (numpy scalars in `info`)."""
    with cenet_code("trainer.py", "released_parity") as harness:
        yield harness.write_trainer_checkpoint("cenet", tmp_path_factory.mktemp("cenet"))


class Payload:
    """An object whose class a pickle names as a global."""


def _flat(tree):
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in leaves}


def _state_variables(state):
    return jax.device_get({"params": state.params, "batch_stats": state.batch_stats})


def _assert_starts_from(run, trainer_file):
    """The run's step-0 params and statistics are the trainer file's tensors, converted."""
    sd = pretrained.read_state_dict(trainer_file)
    expected, _ = convert.convert_peer(sd, _state_variables(run.state))
    _assert_trees_equal(_state_variables(run.state), expected)


def _assert_trees_equal(a, b):
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


def test_trainer_file_needs_and_gets_the_numpy_allow_list(torch, trainer_file):
    with pytest.raises(Exception, match="weights_only|Unsupported global"):
        torch.load(str(trainer_file), weights_only=True)  # what PyTorch >= 2.6 does by default
    obj = pretrained.read_torch_file(trainer_file)
    assert set(obj) == {"epoch", "state_dict", "optimizer", "info", "scheduler"}
    assert obj["info"]["valid_iou"] == 0.125 and obj["epoch"] == 7


def test_unsafe_truncated_and_missing_files_stop_with_one_line(torch, trainer_file, tmp_path):
    unsafe = tmp_path / "unsafe.pth"
    torch.save({"state_dict": {}, "info": Payload()}, str(unsafe))  # a class: not allowed
    with pytest.raises(pretrained.WeightsError, match=r"unsafe\.pth: cannot be read safely"):
        pretrained.read_state_dict(unsafe)
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes(trainer_file.read_bytes()[:100_000])
    with pytest.raises(pretrained.WeightsError, match=r"truncated\.pth: truncated or not"):
        pretrained.read_state_dict(truncated)
    with pytest.raises(pretrained.WeightsError, match="no such file"):
        pretrained.read_state_dict(tmp_path / "absent.pth")
    with pytest.raises(pretrained.WeightsError, match="no model.safetensors"):
        pretrained.read_state_dict(tmp_path)


def _cenet_config(pretrained_path, tmp_path):
    from configs import kitti_cenet

    c = kitti_cenet.get_config(f"variant=base,sample=True,pretrained={pretrained_path}")
    c.data.width = 64  # init and conversion only: the image size does not matter
    c.model.peer_input = True  # the trainer's 5 input channels: every tensor loads
    c.train.progress_bar = False
    c.mesh.data = 1
    return c


def test_cenet_trainer_file_starts_a_run_and_resume_keeps_the_run(trainer_file, tmp_path):
    config = _cenet_config(trainer_file, tmp_path)
    run = train.setup(config, tmp_path / "w")
    try:
        _assert_starts_from(run, trainer_file)
        report = (tmp_path / "w" / pretrained.REPORT_FILE).read_text()
        assert "matched 208" in report and "mismatched 0" in report
        # a step changes the weights; the resumed run continues from them, not the file
        shifted = jax.tree.map(lambda x: x + 1.0, run.state.params)
        run.state = run.state.replace(params=shifted, step=run.state.step + 1)
        run.ckpt.save(1, run.state, run.loader.get_state())
    finally:
        run.close()
    (tmp_path / "w" / pretrained.REPORT_FILE).unlink()
    again = train.setup(config, tmp_path / "w")
    try:
        assert int(again.state.step) == 1
        _assert_trees_equal(jax.device_get(again.state.params), jax.device_get(shifted))
        assert not (tmp_path / "w" / pretrained.REPORT_FILE).exists()
    finally:
        again.close()


def test_workdir_starts_a_run_with_its_weights_not_its_optimizer(trainer_file, tmp_path):
    from benchmarks import released_parity
    from rangeformer_jax import released

    source = tmp_path / "released"
    released.import_checkpoint(
        released_parity.released_config("cenet", tmp_path), trainer_file, source
    )
    config = _cenet_config(source, tmp_path)
    run = train.setup(config, tmp_path / "w")
    try:
        _assert_starts_from(run, trainer_file)
        assert int(run.state.step) == 0
        assert "(workdir, step 0)" in (tmp_path / "w" / pretrained.REPORT_FILE).read_text()
    finally:
        run.close()


def test_wrong_network_stops_with_the_reason(trainer_file, tmp_path):
    from configs import kitti_fidnet

    c = kitti_fidnet.get_config(f"variant=base,sample=True,pretrained={trainer_file}")
    c.data.width, c.model.peer_input, c.mesh.data = 64, True, 1
    with pytest.raises(pretrained.WeightsError, match="SENet_valid_best: .*another shape"):
        train.setup(c, tmp_path / "w")


def test_hf_segformer_directory_starts_a_rangeformer_run(torch, tmp_path):
    transformers = pytest.importorskip("transformers")
    from configs import kitti

    kw = convert.segformer_config_kwargs("test", 19)  # Cityscapes' 19 classes, not our 20
    torch.manual_seed(0)
    hf = transformers.SegformerForSemanticSegmentation(transformers.SegformerConfig(**kw))
    hf.save_pretrained(tmp_path / "hf")
    config = kitti.get_config(f"test,pretrained={tmp_path / 'hf'}")
    config.train.progress_bar, config.mesh.data = False, 1
    run = train.setup(config, tmp_path / "w")
    try:
        sd = pretrained.read_state_dict(tmp_path / "hf")
        expected, report = convert.convert_segformer(sd, _state_variables(run.state))
        _assert_trees_equal(_state_variables(run.state), expected)
        assert len(report.matched) > 100
        written = (tmp_path / "w" / pretrained.REPORT_FILE).read_text()
        assert "class count differs (19 vs ours 20)" in written
    finally:
        run.close()


def test_launch_import_of_a_bad_file_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "SENet_valid_best"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    proc = subprocess.run(
        [sys.executable, str(REPO / "launch.py"), "--mode=import", "--config=configs/released.py",
         f"--input={bad}", f"--workdir={tmp_path / 'w'}"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    lines = [x for x in proc.stderr.splitlines() if x.startswith("error:")]
    assert len(lines) == 1 and "SENet_valid_best: truncated or not a PyTorch file" in lines[0]
    assert "Traceback" not in proc.stderr
