"""train_and_evaluate end to end on synthetic scans: metrics, checkpoints, exact resume,
non-finite loss, missing dataset root."""

import json

import chex
import jax
import numpy as np
import pytest

from configs import demo
from rangeformer_jax import checkpoint, train
from rangeformer_jax import config as config_lib
from rangeformer_jax.data import datasets, pipeline

# The session's trained run (conftest.trained_run) is built once: its modules share a
# worker (--dist loadgroup).
pytestmark = pytest.mark.xdist_group("trained_run")


@pytest.fixture(scope="module")
def uninterrupted(trained_run):
    _, workdir, result = trained_run
    return workdir, result


def test_train_and_evaluate_writes_metrics_and_checkpoints(uninterrupted):
    workdir, result = uninterrupted
    lines = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    train_lines = [x for x in lines if x["split"] == "train"]
    assert [x["step"] for x in train_lines] == [1, 2, 3, 4]
    assert all(np.isfinite(x["loss"]) and x["loss"] > 0 for x in train_lines)
    val = [x for x in lines if x["split"] == "val"]
    assert [x["step"] for x in val] == [2, 4] and 0.0 <= val[1]["point_miou"] <= 1.0
    assert result["num_scans"] == 2 and result["point_miou"] == val[1]["point_miou"]
    # periodic validation: eval.during_training's cheaper options; the final one: the
    # inference group's (eval mode's) options, and each record says which
    assert val[0]["settings"]["num_sub"] == 1 and val[1]["settings"]["num_sub"] == 2
    assert result["settings"] == val[1]["settings"]
    assert (workdir / "final_metrics.txt").read_text().count("car") >= 1
    ckpts = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    assert ckpts == [2, 4]
    assert list((workdir / "tensorboard").iterdir())
    _, _, step = checkpoint.restore_variables(workdir, "latest")
    assert step == 4


@pytest.mark.slow  # trains or compiles a real-size program: out of the fast subset
def test_interrupted_run_resumes_exactly(uninterrupted, run_config, synthetic_root, tmp_path):
    full_dir, _ = uninterrupted
    c = run_config(synthetic_root)
    c.train.stop_at_step = 2
    assert train.train_and_evaluate(c, tmp_path)["settings"]["num_sub"] == 1  # periodic
    c.train.stop_at_step = -1
    train.train_and_evaluate(c, tmp_path)
    a, b = _train_state(c, full_dir), _train_state(c, tmp_path)
    chex.assert_trees_all_equal(jax.device_get(a.params), jax.device_get(b.params))
    chex.assert_trees_all_equal(jax.device_get(a.opt_state), jax.device_get(b.opt_state))
    full = [json.loads(x) for x in (full_dir / "metrics.jsonl").read_text().splitlines()]
    resumed = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    loss = lambda lines: [(x["step"], x["loss"]) for x in lines if x["split"] == "train"]
    assert loss(full) == loss(resumed)  # same batches after the restart
    # TensorBoard: the restart's events file purges what the stopped run logged after step 2
    first, second = sorted((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert not [e for e in _events(first) if e.HasField("session_log")]
    (start,) = [e for e in _events(second) if e.HasField("session_log")]
    assert start.step == 3 and start.session_log.status == start.session_log.START


def test_two_starts_in_one_second_keep_both_events_files(tmp_path):
    """tensorboardX names an events file by the second: a restart within it must not
    overwrite the stopped run's file (each start its own, in start order)."""
    for resumed_at, value in ((None, 1.0), (1, 2.0)):
        mlog = train.MetricsLog(tmp_path, tensorboard=True, resumed_at=resumed_at)
        mlog.write(1, "train", {"loss": value})
        mlog.close()
    files = sorted((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert len(files) == 2
    losses = [[v.simple_value for e in _events(f) for v in e.summary.value] for f in files]
    assert losses == [[1.0], [2.0]]


def _events(path):
    """The Event protos of a TensorBoard events file (TFRecord framing: length, its CRC,
    the record, its CRC)."""
    from tensorboardX.proto import event_pb2

    data, pos, out = path.read_bytes(), 0, []
    while pos < len(data):
        (n,) = np.frombuffer(data[pos : pos + 8], "<u8")
        out.append(event_pb2.Event.FromString(data[pos + 12 : pos + 12 + int(n)]))
        pos += 16 + int(n)
    return out


def _train_state(c, workdir):
    """The whole latest train state (optimizer included) of a workdir."""
    return _checkpoint(c, workdir)[0]


@pytest.mark.slow  # trains or compiles a real-size program: out of the fast subset
def test_non_finite_loss_stops_and_keeps_the_last_checkpoint(
    run_config, synthetic_root, tmp_path, monkeypatch
):
    # A scan that reads as NaN makes the third step's loss (0-based step 2) non-finite;
    # the step itself is the run's own program (no recompile).
    next_batch, calls = pipeline.TrainLoader.__next__, []

    def nan_in_the_third_batch(self):
        batch = next_batch(self)
        calls.append(1)
        if len(calls) == 3:
            batch = {**batch, "range_image": np.full_like(batch["range_image"], np.nan)}
        return batch

    monkeypatch.setattr(pipeline.TrainLoader, "__next__", nan_in_the_third_batch)
    c = run_config(synthetic_root)
    c.eval.every_steps = 0
    with pytest.raises(train.NonFiniteLossError, match="at step 2"):
        train.train_and_evaluate(c, tmp_path)
    _, _, step = checkpoint.restore_variables(tmp_path, "latest")
    assert step == 2


def test_bad_config_fails_before_any_data_is_generated(tmp_path):
    c = demo.get_config("test")
    c.data.width = 500
    with pytest.raises(config_lib.ConfigError, match="divisible by 8"):
        train.train_and_evaluate(c, tmp_path)
    assert not (tmp_path / "synthetic").exists() and not (tmp_path / "config.json").exists()


def test_other_processes_wait_for_the_generated_dataset(tmp_path):
    d = demo.get_config("test").data
    with pytest.raises(pipeline.DataError, match="process 0 did not finish"):
        datasets.prepare_root(d, tmp_path, process_index=1, timeout_s=0.1)
    assert not (tmp_path / "synthetic").exists()  # only process 0 writes it
    (tmp_path / "synthetic").mkdir()
    (tmp_path / "synthetic" / "COMPLETE").write_text("ok\n")
    assert datasets.prepare_root(d, tmp_path, process_index=1).root == str(tmp_path / "synthetic")


def test_missing_dataset_root_fails_at_once(run_config, tmp_path):
    c = run_config(tmp_path / "no_such_dataset")
    with pytest.raises(Exception, match=r"no_such_dataset.*--config.data.root.*configs/demo.py"):
        train.train_and_evaluate(c, tmp_path / "work")


def test_unlabelled_validation_split_fails_before_training(run_config, synthetic_root, tmp_path):
    import shutil

    root = tmp_path / "data"
    shutil.copytree(synthetic_root / "sequences" / "00", root / "sequences" / "00")
    shutil.copytree(
        synthetic_root / "sequences" / "01" / "velodyne", root / "sequences" / "01" / "velodyne"
    )
    with pytest.raises(pipeline.DataError, match=r"split 'val' .* no label files"):
        train.train_and_evaluate(run_config(root), tmp_path / "work")
    assert not list((tmp_path / "work").glob("checkpoints/*"))  # not a step was run


def test_corrupted_or_half_written_latest_checkpoint_falls_back(uninterrupted, tmp_path, caplog):
    import shutil

    src, _ = uninterrupted
    work = tmp_path / "copy"
    shutil.copytree(src, work)
    ckpts = work / "checkpoints"
    # A half-written save (orbax's temporary directory, never committed) is ignored.
    half = ckpts / "6.orbax-checkpoint-tmp-1234567"
    (half / "state").mkdir(parents=True)
    (half / "state" / "garbage").write_bytes(b"\x00" * 10)
    _, _, step = checkpoint.restore_variables(work, "latest")
    assert step == 4
    # A corrupted latest checkpoint: every file of its state garbled -> warning, step 2.
    for f in (ckpts / "4" / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"corrupted")
    with caplog.at_level("WARNING", logger="rangeformer_jax"):
        _, _, step = checkpoint.restore_variables(work, "latest")
    assert step == 2
    assert any("not restorable" in r.message for r in caplog.records)


def test_best_checkpoint_is_tracked_across_a_restart(tmp_path, caplog):
    # The best validation mIoU, not the latest step, is what "best" restores; it survives
    # a restart and pruning (keep=1 keeps the latest and the best).
    tiny = {"w": np.zeros(3, np.float32)}
    ckpt = checkpoint.Checkpoints(tmp_path, keep=1, async_save=False)
    for step, miou in ((10, 0.5), (20, 0.9), (30, 0.3), (40, None)):
        ckpt.save(step, tiny, {"pos": step}, val_miou=miou)
    assert ckpt.best_step() == 20 and ckpt.all_steps() == [20, 40]
    ckpt.close()
    reopened = checkpoint.Checkpoints(tmp_path, keep=1, async_save=False)
    assert reopened.best_step() == 20
    reopened.save(50, tiny, {"pos": 50}, val_miou=0.1)
    reopened.save(60, tiny, {"pos": 60})  # between evaluations: no metrics, no warning
    assert reopened.best_step() == 20 and reopened.all_steps() == [20, 60]
    reopened.close()
    assert not [r for r in caplog.records if "did not provide metrics" in r.getMessage()]


def test_an_unrestorable_step_is_set_aside_and_saved_again(tmp_path, caplog):
    # A resumed run falls back to the older step, and reaching the garbled step again
    # saves it (orbax never overwrites a step): the garbled files are kept aside.
    tiny = lambda v: {"w": np.full(3, float(v), np.float32)}
    ckpt = checkpoint.Checkpoints(tmp_path / "checkpoints", keep=3, async_save=False)
    for step in (1, 2):
        ckpt.save(step, tiny(step), {"pos": step})
    ckpt.close()
    garbled = sorted(f for f in (tmp_path / "checkpoints" / "2").rglob("*") if f.is_file())
    for f in garbled:
        f.write_bytes(b"corrupted")
    ckpt = checkpoint.Checkpoints(tmp_path / "checkpoints", keep=3, async_save=False)
    with caplog.at_level("WARNING", logger="rangeformer_jax"):
        _, data, step = ckpt.restore(tiny(0))
    assert (step, data) == (1, {"pos": 1}) and ckpt.all_steps() == [1]
    aside = tmp_path / "checkpoints.unrestorable" / "2"
    assert sorted(aside.rglob("*"))[-1].read_bytes() == b"corrupted"
    assert any(f"aside in {aside}" in r.getMessage() for r in caplog.records)
    ckpt.save(2, tiny(5), {"pos": 5})
    ckpt.close()
    ckpt = checkpoint.Checkpoints(tmp_path / "checkpoints", keep=3, async_save=False)
    state, data, step = ckpt.restore(tiny(0))
    ckpt.close()
    assert (step, data, float(state["w"][0])) == (2, {"pos": 5}, 5.0)


def test_options_that_default_to_none_can_be_set_from_the_command_line():
    # ml_collections refuses to override a plain None field (NoneType); these are typed
    # placeholders, so launch.py's --config.X=... reaches them. Parsed as launch.py does.
    import pathlib
    import subprocess
    import sys

    repo = pathlib.Path(__file__).resolve().parents[1]
    script = (
        "from absl import app, flags\n"
        "from ml_collections import config_flags\n"
        "config_flags.DEFINE_config_file('config', None, '', lock_config=True)\n"
        "def main(_):\n"
        "    c = flags.FLAGS.config\n"
        "    print(repr((c.inference.postprocess, c.inference.str_views, c.data.val_frames,"
        " c.data.paste_classes, c.data.train_frames)))\n"
        "app.run(main)\n"
    )
    args = [
        "--config=configs/kitti.py", "--config.inference.postprocess=nla",
        "--config.inference.str_views=2", "--config.data.val_frames=(0, 10)",
        "--config.data.paste_classes=(1, 2)",
    ]  # fmt: skip
    out = subprocess.run(
        [sys.executable, "-c", script, *args], cwd=repo, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "('nla', 2, (0, 10), (1, 2), None)"


@pytest.mark.slow  # trains or compiles a real-size program: out of the fast subset
def test_the_loop_equals_a_synchronous_loop_bit_for_bit(
    uninterrupted, run_config, synthetic_root, tmp_path
):
    # The reference is the plain loop, written out here: fetch, shard, step, read the loss.
    full_dir, _ = uninterrupted
    c = run_config(synthetic_root)
    run = train.setup(c, tmp_path)
    losses, data_states = [], []
    try:
        for _ in range(c.train.num_steps):
            batch = train.shard_batch(next(run.loader), run.mesh)
            run.state, m = run.step_fn(run.state, batch)
            losses.append(float(m["loss"]))
            data_states.append(run.loader.get_state())
        reference = jax.device_get(run.state)
    finally:
        run.close()
    lines = [json.loads(x) for x in (full_dir / "metrics.jsonl").read_text().splitlines()]
    assert [x["loss"] for x in lines if x["split"] == "train"] == losses
    for step in (2, 4):  # each checkpoint: the state and the loader position of its step
        state, data_state = _checkpoint(c, full_dir, step)
        assert data_state == data_states[step - 1]
        if step == 4:
            chex.assert_trees_all_equal(jax.device_get(state.params), reference.params)
            chex.assert_trees_all_equal(jax.device_get(state.opt_state), reference.opt_state)


class _LossProbe:
    """A step's loss that records when the host reads it."""

    def __init__(self, value, step, events):
        self.value, self.step, self.events = value, step, events

    def __float__(self):
        self.events.append(("read", self.step))
        return float(self.value)


@pytest.mark.slow  # trains or compiles a real-size program: out of the fast subset
def test_the_loop_dispatches_the_next_step_before_reading_a_loss(
    run_config, synthetic_root, tmp_path, monkeypatch
):
    # ... and the step is traced and compiled once for all its batches.
    monkeypatch.setattr(train, "train_step", chex.assert_max_traces(train.train_step, n=1))
    c = run_config(synthetic_root)
    c.eval.every_steps = 0
    c.train.tensorboard = False
    run = train.setup(c, tmp_path)
    events, step_fn, save = [], run.step_fn, run.ckpt.save

    def recorded_step(state, batch):
        k = sum(e[0] == "dispatch" for e in events)
        events.append(("dispatch", k))
        state, m = step_fn(state, batch)
        return state, {**m, "loss": _LossProbe(m["loss"], k, events)}

    def recorded_save(step, *args, **kw):
        events.append(("save", step))
        return save(step, *args, **kw)

    run.step_fn, run.ckpt.save = recorded_step, recorded_save
    try:
        train.run_steps(run, validate=None)
    finally:
        run.close()
    # Step k's loss is read after step k + 1 is dispatched, except before a checkpoint
    # (every 2 steps here), which waits for its own step's loss to be read and finite.
    assert events == [
        ("dispatch", 0), ("dispatch", 1), ("read", 0), ("read", 1), ("save", 2),
        ("dispatch", 2), ("dispatch", 3), ("read", 2), ("read", 3), ("save", 4),
    ]  # fmt: skip
    assert step_fn._cache_size() == 1


def test_device_batches_carry_the_loader_state_of_their_own_batch(run_config, synthetic_root):
    c = run_config(synthetic_root)
    mesh = train.make_mesh(c)
    reference = pipeline.make_train_loader(c.data, c.optim.batch_size, seed=0)
    ahead = train.DeviceBatches(
        pipeline.make_train_loader(c.data, c.optim.batch_size, seed=0), mesh, size=2
    )
    for _ in range(3):
        expected = next(reference)
        batch, state = next(ahead)
        assert len(ahead._queue) == 2  # two batches on the devices ahead of this one
        np.testing.assert_array_equal(np.asarray(batch["range_image"]), expected["range_image"])
        assert state == reference.get_state()


def _checkpoint(c, workdir, step=None):
    """(train state, loader state) of a workdir's checkpoint `step` (None: the latest)."""
    from rangeformer_jax import models

    model = models.build(c.model)
    tx = train.make_optimizer(c, c.train.num_steps)
    state, shardings = train.create_train_state(c, model, tx, train.make_mesh(c))
    ckpt = checkpoint.Checkpoints(workdir / "checkpoints", async_save=False)
    try:
        abstract = jax.tree.map(train._abstract, state, shardings)
        restored, data_state, _ = ckpt.restore(abstract, step)
        return restored, data_state
    finally:
        ckpt.close()
