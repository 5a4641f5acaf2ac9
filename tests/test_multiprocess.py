"""Several `launch.py` processes as one run, each a real subprocess on loopback (gloo
collectives), 2 CPU devices each, against one process with 4 devices: training, restoring
checkpoints across process counts, a lost process, a run resumed, evaluated and predicted
with its workdir in a bucket (the session's local GCS server), and a coordinator that
cannot start. Every subprocess has a timeout, so nothing can hang.

The one-process reference also runs with `mesh.distributed=True` (one process of one):
its cross-device sums then go through gloo as the two processes' do, and the two runs are
the same computation bit for bit. (Without it XLA's in-process all-reduce adds in another
order; its float rounding reaches the parameters through AdamW, which turns a
zero-up-to-rounding gradient, e.g. the attention's key bias, into lr-sized steps.)"""

import json
import pathlib
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid

import jax
import numpy as np
import pytest
from conftest import in_flight, steps_done, subprocess_env

from rangeformer_jax import checkpoint, distributed
from rangeformer_jax.data import datasets, semantic_kitti, storage

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("multiprocess")]
REPO = pathlib.Path(__file__).resolve().parents[1]
TIMEOUT_S = 240  # any one subprocess
HEARTBEAT_S = 5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _args(root, workdir, mode="train"):
    return [
        "launch.py",
        "--config=configs/demo.py:test",
        f"--workdir={workdir}",
        f"--mode={mode}",
        f"--config.data.root={root}",
        # FIDNet's test variant: what is shared across processes (batches, gradients,
        # BatchNorm statistics, checkpoints, the scans of eval and predict) does not depend
        # on the network, and each of the suite's dozen processes traces it in 2/3 the time
        "--config.model.name=fidnet",
        "--config.model.dtype=float32",  # cpu_auto would depend on the host's CPU
        "--config.data.height=16",
        "--config.data.width=64",
        "--config.data.n_max=140000",
        "--config.optim.batch_size=4",
        "--config.train.num_steps=4",
        "--config.train.log_every=1",
        "--config.train.progress_bar=False",
        "--config.ckpt.every_steps=2",
        "--config.eval.every_steps=2",
        "--config.inference.num_sub=1",
        "--config.inference.postprocess=knn",
        "--config.inference.tta_votes=1",
        f"--config.mesh.heartbeat_timeout_s={HEARTBEAT_S}",
    ]


def _slurm_job_id() -> int:
    """A job id whose coordinator port (jax's SLURM rule: 61440 + id mod 4096) is free."""
    for _ in range(100):
        job_id = 4096 * 1000 + int(np.random.default_rng().integers(4096))
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", 61440 + job_id % 4096))
            except OSError:
                continue
        return job_id
    raise RuntimeError("no free port in 61440-65535")


def _slurm_environ(n: int, i: int, job_id: int) -> dict:
    """What `srun --ntasks=n` on one node sets for task i (and nothing of ours)."""
    keys = {
        "SLURM_JOB_ID": job_id, "SLURM_JOBID": job_id, "SLURM_STEP_ID": 0,
        "SLURM_NTASKS": n, "SLURM_NPROCS": n, "SLURM_STEP_NUM_TASKS": n,
        "SLURM_PROCID": i, "SLURM_LOCALID": i, "SLURM_NODEID": 0,
        "SLURM_STEP_NODELIST": "127.0.0.1", "SLURM_JOB_NODELIST": "127.0.0.1",
        "SLURM_NODELIST": "127.0.0.1", "SLURM_STEP_NUM_NODES": 1, "SLURM_JOB_NUM_NODES": 1,
        "SLURM_NNODES": 1, "SLURM_TASKS_PER_NODE": n, "SLURM_STEP_TASKS_PER_NODE": n,
    }  # fmt: skip
    return {k: str(v) for k, v in keys.items()}


def _start(n, root, workdir, *extra, mode="train", distributed=True, slurm=False, logs=None):
    """`n` processes of one run (n = 1: one process of 4 devices; `distributed` joins it
    to a coordinator of its own, as the reference does). `slurm`: the processes are given
    only what `srun` sets, and `--config.mesh.distributed=True` as
    examples/slurm_train.sbatch has it; jax finds the coordinator, count and ids there.
    `logs`: the local path the processes' log files begin with (default: `workdir`)."""
    port, procs = _free_port(), []
    job_id = _slurm_job_id() if slurm else None
    for i in range(n):
        cmd = [sys.executable, *_args(root, workdir, mode), *extra]
        env = subprocess_env(4 // n)
        if slurm:
            cmd.append("--config.mesh.distributed=True")
            env.update(_slurm_environ(n, i, job_id))
        elif distributed:
            cmd += [
                "--config.mesh.distributed=True",
                f"--config.mesh.coordinator_address=127.0.0.1:{port}",
                f"--config.mesh.num_processes={n}",
                f"--config.mesh.process_id={i}",
            ]
        log = open(f"{logs or workdir}.{mode}.{i}.log", "w")  # noqa: SIM115 - closed in _wait
        procs.append(subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT))
        procs[-1].log = log
    return procs


def _wait(procs, timeout=TIMEOUT_S) -> list[tuple[int, str]]:
    deadline = time.time() + timeout
    out = []
    for p in procs:
        try:
            p.wait(timeout=max(deadline - time.time(), 1))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail(f"a process of the run did not end within {timeout} s")
        p.log.close()
        out.append((p.returncode, pathlib.Path(p.log.name).read_text()))
    return out


def _run(n, root, workdir, *extra, mode="train", distributed=True, slurm=False, logs=None):
    results = _wait(
        _start(n, root, workdir, *extra, mode=mode, distributed=distributed, slurm=slurm, logs=logs)
    )
    for i, (rc, log) in enumerate(results):
        assert rc == 0, f"process {i} of {n}: exit {rc}\n{log[-4000:]}"
    return [log for _, log in results]


def _metrics(workdir) -> list[dict]:
    return [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]


def _assert_same_params(a, b, tol=1e-6):
    va, _, sa = checkpoint.restore_variables(a, "latest")
    vb, _, sb = checkpoint.restore_variables(b, "latest")
    assert sa == sb
    diff = jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x) - np.asarray(y)))), va, vb)
    assert max(jax.tree.leaves(diff)) <= tol


def _losses(workdir) -> dict[int, float]:
    return {m["step"]: m["loss"] for m in _metrics(workdir) if m["split"] == "train"}


def _to_bucket(local: pathlib.Path, url: str) -> storage.URLPath:
    """A workdir on local disk as a bucket keeps it (checkpoint.py): each complete step with
    its completion marker; a step orbax was writing (its temporary folder) as an upload
    cut short, its files under the step's name and no marker."""
    remote = storage.path(url)
    for p in local.iterdir():
        if p.is_file():
            (remote / p.name).write_bytes(p.read_bytes())
        elif p.name != "checkpoints":
            storage.upload_tree(p, remote / p.name)
    for p in (local / "checkpoints").iterdir():
        step = p.name.split(".")[0]
        storage.upload_tree(p, remote / "checkpoints" / step)
        if p.name.isdigit():
            (remote / "checkpoints" / f"{step}{checkpoint.COMPLETE_SUFFIX}").write_text("ok\n")
    return remote


def _freeze_process_1_in_the_step_4_save(root, workdir, *extra, attempts=3):
    """(the two processes of a run, process 1 frozen (SIGSTOP) while the step-4 checkpoint
    is being written, the step's unfinished directories). The save can complete in the
    few milliseconds between seeing it in flight and freezing process 1: the run is then
    started afresh, at most `attempts` times."""
    for _ in range(attempts):
        shutil.rmtree(workdir, ignore_errors=True)
        procs = _start(2, root, workdir, *extra)
        deadline = time.time() + TIMEOUT_S
        while not (in_flight(workdir) and steps_done(workdir) == [2]):
            assert procs[1].poll() is None, "the run ended before its step-4 save was caught"
            assert time.time() < deadline
            time.sleep(0.002)
        procs[1].send_signal(signal.SIGSTOP)  # it cannot finish its part of the save now
        half = [p.name for p in in_flight(workdir)]
        if half:
            return procs, half
        for q in procs:
            q.kill()
        _wait(procs)
    pytest.fail(f"the step-4 save completed before process 1 stopped, {attempts} times")


@pytest.fixture(scope="module")
def runs(synthetic_root, tmp_path_factory, request):
    """(two processes' workdir, one process's workdir, logs, the bucket's workdir), 4 steps
    each. The two-process run loses a process: process 1 is frozen, then killed, while the
    step-4 checkpoint is being written (checked to be unfinished: orbax's temporary
    directory; `_freeze_process_1_in_the_step_4_save`); process 0 must stop on its own. What
    it left goes to a bucket as a pod's run keeps it (`_to_bucket`: step 4 an upload cut
    short), and both processes are started again there as SLURM starts a job's tasks (only
    srun's variables, no coordinator, count or id of ours: jax reads them from
    SLURM_STEP_NODELIST, SLURM_JOB_ID, SLURM_NTASKS, SLURM_PROCID) and finish the run with
    --workdir=gs://...: each stages the bucket's steps on its own disk, process 0 alone
    writes. The bucket is then copied back to the local workdir for the checks; the
    one-process reference trains meanwhile. logs: "lost" (what the loss left: process 0's exit
    status, seconds to stop, log, and the checkpoints then) and "two" (the restart's two
    processes).
    Without the bucket extra the restart runs on local disk (the bucket's workdir is then
    the local one)."""
    try:
        request.getfixturevalue("object_stores")
        bucket = f"gs://rangeformer/multiprocess-{uuid.uuid4().hex[:8]}"
    except pytest.skip.Exception:
        bucket = None
    base = tmp_path_factory.mktemp("multiprocess")
    two, one = base / "two", base / "one"
    tb = "--config.train.tensorboard=True"
    procs, half = _freeze_process_1_in_the_step_4_save(synthetic_root, two, tb)
    procs[1].send_signal(signal.SIGKILL)
    t0 = time.time()
    (rc0, log0), _ = _wait(procs)
    lost = {"rc0": rc0, "stop_s": time.time() - t0, "log0": log0, "half": half,
            "steps": steps_done(two), "in_flight": [p.name for p in in_flight(two)]}  # fmt: skip
    ref = _start(1, synthetic_root, one)
    remote = two
    if bucket is not None:
        remote = _to_bucket(two, bucket)
        shutil.rmtree(two)
    restart = _run(2, synthetic_root, remote, tb, slurm=True, logs=base / "restart")
    logs = {"lost": lost, "two": restart}
    ((rc, log),) = _wait(ref)
    assert rc == 0, f"the one-process run: exit {rc}\n{log[-4000:]}"
    if bucket is not None:
        storage.download_tree(remote, two)
        for marker in (two / "checkpoints").glob(f"*{checkpoint.COMPLETE_SUFFIX}"):
            marker.unlink()  # the local copy as orbax keeps a workdir on disk
    return two, one, logs, remote


def test_two_processes_train_as_one_process_and_only_process_0_writes(runs):
    two, one, logs, remote = runs
    # The same global batches in the same order: every step's loss and the final weights.
    assert _losses(two) == _losses(one) and len(_losses(two)) == 4
    _assert_same_params(two, one)
    val = lambda w: [m for m in _metrics(w) if m["split"] == "val"]  # noqa: E731
    assert val(two) == val(one) and [m["step"] for m in val(two)] == [2, 4]
    # Written once, by process 0: each metrics line once (the lost run's lines after step 2
    # cut, not doubled by the restart), one TensorBoard file per start of process 0 (the
    # run and its restart), the table printed by process 0 only (the other process
    # validated its share of the scans).
    lines = [(m["step"], m["split"]) for m in _metrics(two)]
    assert len(lines) == len(set(lines)) == 6
    assert len(list((two / "tensorboard").glob("events.out.tfevents.*"))) == 2
    # config.json: the restart's config, as given (SLURM's count is found at start: -1)
    mesh = json.loads((two / "config.json").read_text())["mesh"]
    assert mesh["distributed"] is True and mesh["num_processes"] == -1
    restart = logs["two"]  # the IoU table: process 0 alone prints it
    assert "traffic-sign" in restart[0] and "traffic-sign" not in restart[1]
    # The bucket's steps: the cut-short step 4 replaced by the restart's, both complete.
    if storage.is_url(remote):
        assert checkpoint.complete_steps(remote / "checkpoints") == {2, 4}
    assert steps_done(two) == [2, 4] and not in_flight(two)


def _resumable_copy(workdir, to, step):
    """A copy of `workdir` whose latest checkpoint is `step` (metrics up to it)."""
    shutil.copytree(workdir, to)
    for s in steps_done(to):
        if s > step:
            shutil.rmtree(to / "checkpoints" / str(s))
    kept = [m for m in _metrics(to) if m["step"] <= step]
    (to / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in kept))
    return to


def test_a_two_process_checkpoint_resumes_in_one_process(runs, synthetic_root, tmp_path):
    two, _, _, _ = runs
    resumed = _resumable_copy(two, tmp_path / "resumed", 2)
    (log,) = _run(1, synthetic_root, resumed)
    assert "resumed from step 2" in log
    # Steps 3 and 4 read the same batches (the data iterator's position) to the same end.
    assert _losses(resumed) == _losses(two)
    _assert_same_params(resumed, two)


def test_lost_process_stops_the_other_and_both_resume_from_the_last_checkpoint(runs):
    """The two-process run of `runs` lost process 1 during its step-4 save: process 0
    stopped, non-zero, naming it, within the heartbeat timeout; the restart (as SLURM
    starts it) ignored the half-written checkpoint and resumed from the last complete one.
    That it then ended with the one-process run's losses, weights and metrics lines, each
    once, is the first test's check of the same workdir."""
    _, _, logs, _ = runs
    lost = logs["lost"]
    assert lost["rc0"] != 0 and lost["stop_s"] < HEARTBEAT_S + 30
    log0 = lost["log0"]
    assert "unhealthy" in log0 and "stopped sending heartbeats" in log0, log0[-3000:]
    assert lost["steps"] == [2] and lost["in_flight"] == lost["half"]
    restart = logs["two"]
    assert all("resumed from step 2" in log for log in restart)


def test_eval_and_predict_split_the_scans_and_equal_one_process(runs, synthetic_root, tmp_path):
    """From the bucket's workdir: each process reads the checkpoint from its own staged
    copy, process 0 writes the result to the bucket."""
    two, _, _, remote = runs
    _run(2, synthetic_root, remote, mode="eval", logs=tmp_path / "w")
    (result,) = [json.loads(p.read_text()) for p in (remote / "eval").glob("*.json")]
    # The one-process run's validation of the same checkpoint, to the last digit.
    step = result["settings"]["step"]
    (val,) = [m for m in _metrics(two) if m["split"] == "val" and m["step"] == step]
    for key in ("point_miou", "point_miou_raw", "pixel_miou", "point_miou_present"):
        assert result[key] == val[key], key
    assert result["num_scans"] == 2  # one scan in each process
    out = tmp_path / "labels"
    _run(2, synthetic_root, remote, f"--output_dir={out}", mode="predict", logs=tmp_path / "w")
    # Every scan's file once; their labels score as eval scored them.
    files = sorted(out.glob("sequences/*/predictions/*.label"))
    assert len(files) == 2 and len(list(out.glob("settings.json"))) == 1
    ds = datasets.get("synthetic")
    cfg = checkpoint.load_config(two)
    cfg.data.root = str(synthetic_root)
    cm = np.zeros_like(np.asarray(result["point_confusion"]))
    for rec, path in zip(ds.scan_records(cfg.data, "val", False), files, strict=True):
        gt = ds.load(rec)["semantic"]
        pred = ds.label_set.lut()[semantic_kitti.read_label(path, len(gt))[0]]
        np.add.at(cm, (gt, pred), 1)
    np.testing.assert_array_equal(cm, result["point_confusion"])


def test_a_coordinator_that_cannot_start_is_one_line_and_exit_2(synthetic_root, tmp_path):
    """Through launch.py: nothing answers at the address (jax would abort the process):
    one line, exit 2, no traceback. The other checks raise the same error type, which
    launch.py prints the same way: a bad address, process 0's port taken."""
    cmd = [
        sys.executable, *_args(synthetic_root, tmp_path / "w"), "--config.mesh.distributed=True",
        f"--config.mesh.coordinator_address=127.0.0.1:{_free_port()}",
        "--config.mesh.num_processes=2", "--config.mesh.process_id=1",
        "--config.mesh.initialization_timeout_s=2",
    ]  # fmt: skip
    out = subprocess.run(
        cmd, cwd=REPO, env=subprocess_env(2), capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 2, out.stderr[-2000:]
    lines = [x for x in out.stderr.splitlines() if x.startswith("error:")]
    assert len(lines) == 1 and "not reachable within 2 s" in lines[0], out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    with pytest.raises(distributed.DistributedError, match="expected HOST:PORT"):
        distributed.check_coordinator("127.0.0.1:port", 1, 2)
    port = _free_port()
    with socket.socket() as holder:
        holder.bind(("", port))
        holder.listen()
        with pytest.raises(distributed.DistributedError, match="cannot listen on port"):
            distributed.check_coordinator(f"127.0.0.1:{port}", 0, 2)
