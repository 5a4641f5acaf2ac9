"""A real training process killed with SIGKILL exactly while a checkpoint is being
written (frozen with SIGSTOP the moment orbax's temporary directory appears, checked to be
still unfinished, then killed) after an earlier checkpoint completed: the restart ignores
the half-written one, resumes from the last complete checkpoint and ends with exactly the
parameters of an uninterrupted run: the session's trained run (conftest.trained_run), the
same model, data and steps with other checkpoint and validation cadences, which change no
step. (A kill between two checkpoints is the easier case of the same: the in-flight step
is lost and redone.)"""

import pathlib
import signal
import subprocess
import sys
import time

import chex
import jax
import pytest
from conftest import in_flight, steps_done, subprocess_env

from rangeformer_jax import checkpoint

# On the trained run's worker: it is the uninterrupted reference, and its compiled
# programs are compilation-cache hits for the subprocesses.
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("trained_run")]
REPO = pathlib.Path(__file__).resolve().parents[2]


def _cmd(root, workdir, steps):
    return [
        sys.executable,
        "launch.py",
        "--config=configs/demo.py:test",
        f"--workdir={workdir}",
        f"--config.data.root={root}",
        "--config.data.height=16",
        "--config.data.width=64",
        "--config.data.n_max=140000",
        "--config.optim.batch_size=2",
        "--config.mesh.data=1",
        f"--config.train.num_steps={steps}",
        "--config.train.log_every=1",
        "--config.train.progress_bar=False",
        "--config.train.tensorboard=False",
        "--config.ckpt.every_steps=1",
        "--config.eval.every_steps=0",
        # the final validation only has to run: its cheapest form
        "--config.eval.max_scans=1",
        "--config.inference.num_sub=1",
        "--config.inference.postprocess=none",
    ]


def _kill_during_checkpoint_write(proc, workdir, deadline):
    """SIGKILL while a checkpoint directory is still a temporary one, after at least one
    checkpoint is complete (so that there is one to resume from); returns the names."""
    while True:
        assert proc.poll() is None, "training ended before a save could be caught in flight"
        assert time.time() < deadline
        if in_flight(workdir) and steps_done(workdir):
            proc.send_signal(signal.SIGSTOP)  # freeze first, then look again
            caught = [p.name for p in in_flight(workdir)]
            if caught:
                proc.send_signal(signal.SIGKILL)
                return caught
            proc.send_signal(signal.SIGCONT)  # the save completed in between: next one
        time.sleep(0.001)


def _resume_and_compare(synthetic_root, full, killed, steps):
    last_complete = max(steps_done(killed))
    out = subprocess.run(
        _cmd(synthetic_root, killed, steps),
        cwd=REPO,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"resumed from step {last_complete}" in out.stderr, out.stderr[-3000:]
    a, _, sa = checkpoint.restore_variables(full, "latest")
    b, _, sb = checkpoint.restore_variables(killed, "latest")
    assert sa == sb == steps
    chex.assert_trees_all_equal(jax.device_get(a), jax.device_get(b))


def test_sigkill_during_a_checkpoint_write_then_resume_equals_uninterrupted(
    synthetic_root, trained_run, tmp_path
):
    config, uninterrupted, _ = trained_run
    steps = config.train.num_steps
    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        _cmd(synthetic_root, killed, steps),
        cwd=REPO,
        env=subprocess_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 600
    try:
        caught = _kill_during_checkpoint_write(proc, killed, deadline)
        assert caught and in_flight(killed), "the kill did not land inside a write"
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert max(steps_done(killed), default=0) < steps  # it really was interrupted
    _resume_and_compare(synthetic_root, uninterrupted, killed, steps)
