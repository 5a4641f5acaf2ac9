"""Checkpoints of a training workdir (orbax), for training and for inference.

    WORKDIR/config.json            the config the run trained with
    WORKDIR/checkpoints/<step>/    state (the whole train state) + data (iterator state)

Training saves and resumes the whole state with `Checkpoints`; inference reads only the
model's variables with `restore_variables`, which builds no optimizer:

    variables, config, step = checkpoint.restore_variables("/tmp/demo", "best")

A workdir may be a gs:// or s3:// URL (`data/storage.py`). Orbax then writes each step
into a local staging folder, and the finished step is uploaded to WORKDIR/checkpoints/
<step>/ with a WORKDIR/checkpoints/<step>.complete marker written last: a step without
its marker (an upload cut short) is never restored, and is replaced when that step is
saved again. Opening such a workdir downloads its complete steps into the staging folder.
In a run of several processes (a TPU pod's hosts, a cluster's nodes) each process stages
the bucket's steps on its own disk and restores its shards from there; the state is
replicated, so process 0 alone writes and uploads each step, and the others write nothing.

A step that does not restore when a run resumes (garbled files) is moved, on disk or in the
bucket, to WORKDIR/checkpoints.unrestorable/<step>: the run falls back to the step before
and saves that step again when it gets there (orbax never overwrites a step).
"""

from __future__ import annotations

import copy
import functools
import json
import logging
import os
import pathlib
import shutil
import tempfile
from typing import Any

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint._src.metadata import array_metadata_store  # no public name

from rangeformer_jax import distributed
from rangeformer_jax.data import storage

log = logging.getLogger("rangeformer_jax")

CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoints"
# Uploaded last, beside a step's folder in a bucket: the step is complete.
COMPLETE_SUFFIX = ".complete"


def _val_miou(metrics: dict) -> float:
    return metrics["val_miou"]


class _NoMetricsWarningFilter(logging.Filter):
    """Drop orbax's warning for a save without metrics: with best_fn set it fires on every
    checkpoint between evaluations, which is how the training loop saves by design."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "did not provide metrics" not in record.getMessage()


_NO_METRICS_FILTER = _NoMetricsWarningFilter()


# What a train state holds besides jax arrays (orbax's default handlers for them).
_SAVED_TYPES = (int, float, bytes, np.number, np.ndarray, str)


class _OneWriterValidator(array_metadata_store.Validator):
    """Orbax's check of the arrays' metadata, for a step that one process of several
    writes alone (a bucket's, staged per process): orbax's own refuses metadata from one
    process in a run of several, which elsewhere means the others' writes were lost."""

    def _validate_process_count(self, *, ref_process_index: int) -> None:
        pass


def _state_handler(multiprocessing, one_writer: bool) -> ocp.PyTreeCheckpointHandler:
    """The train state's handler: orbax's own, except that each array is written whole by
    one replica. The state is replicated on every device; orbax's replica-parallel save
    would cut every leaf into one slice per device so that hosts write disjoint parts,
    and on the first save each slice shape is an eager op compiled on its own (thousands
    of them on a CPU mesh). A few hundred MB of model do not need it: orbax itself turns it
    off on GPUs."""
    array_handler = copy.copy(ocp.type_handlers.get_type_handler(jax.Array))
    array_handler._use_replica_parallel = False  # noqa: SLF001 - no public setter
    registry = ocp.type_handlers.create_type_handler_registry(
        *[(t, ocp.type_handlers.get_type_handler(t)) for t in _SAVED_TYPES],
        (jax.Array, array_handler),
    )
    validator = _OneWriterValidator() if one_writer else array_metadata_store.Validator()
    return ocp.PyTreeCheckpointHandler(
        type_handler_registry=registry,
        multiprocessing_options=multiprocessing,
        array_metadata_validator=validator,
    )


class Checkpoints:
    """Orbax CheckpointManager: the latest `keep` steps plus the best by validation mIoU
    (both policies: best-only could delete the latest and break resuming). The input
    iterator state is saved beside the model state. Saves are asynchronous."""

    def __init__(self, directory: str | os.PathLike, keep: int = 3, async_save: bool = True):
        policy = ocp.checkpoint_managers.AnyPreservationPolicy(
            [
                ocp.checkpoint_managers.LatestN(n=keep),
                ocp.checkpoint_managers.BestN(
                    get_metric_fn=_val_miou, n=1, keep_checkpoints_without_metrics=False
                ),
            ]
        )
        # `directory` as the user named it (messages); `local`: the folder orbax writes.
        self.directory = storage.path(directory).absolute()
        self.remote = self.directory if storage.is_url(self.directory) else None
        self.local = self.directory
        self._saved = False  # only a writer changes a bucket's steps
        # A bucket's steps are staged on each process's own disk: each process's manager
        # then works alone (its own barriers), and only process 0 writes.
        self.staged_per_process = self.remote is not None and jax.process_count() > 1
        self.writer = not self.staged_per_process or jax.process_index() == 0
        if self.remote is not None:
            self.local = _staging(self.remote)
        multiprocessing = ocp.options.MultiprocessingOptions()
        if self.staged_per_process:
            me = jax.process_index()
            multiprocessing = ocp.options.MultiprocessingOptions(
                primary_host=me, active_processes={me}, barrier_sync_key_prefix=f"staged{me}"
            )
        self.multiprocessing = multiprocessing
        options = ocp.CheckpointManagerOptions(
            preservation_policy=policy,
            # best_fn is what makes orbax write each step's metrics and rank by them: without
            # it best_step() is the latest step (the policy's metric function alone is not).
            best_fn=_val_miou,
            best_mode="max",
            enable_async_checkpointing=async_save,
            create=True,
            multiprocessing_options=multiprocessing,
        )
        logging.getLogger("absl").addFilter(_NO_METRICS_FILTER)  # idempotent (same object)
        registry = ocp.handlers.DefaultCheckpointHandlerRegistry()
        state_handler = _state_handler(multiprocessing, self.staged_per_process)
        data_handler = ocp.JsonCheckpointHandler(multiprocessing_options=multiprocessing)
        for args in (ocp.args.PyTreeSave, ocp.args.PyTreeRestore):
            registry.add("state", args, state_handler)
        for args in (ocp.args.JsonSave, ocp.args.JsonRestore):
            registry.add("data", args, data_handler)
        self.manager = ocp.CheckpointManager(self.local, options=options, handler_registry=registry)

    def _sync(self):
        """A bucket's steps made equal to orbax's finished local ones (`remote` only)."""
        if self.remote is None or not self._saved:
            return
        self.manager.wait_until_finished()
        local = set(self.manager.all_steps())
        remote = complete_steps(self.remote)
        for s in sorted(remote - local):  # deleted by the preservation policy
            (self.remote / f"{s}{COMPLETE_SUFFIX}").unlink(missing_ok=True)
            (self.remote / str(s)).rmtree()
        for s in sorted(local - remote):
            (self.remote / str(s)).rmtree()  # what an upload cut short left
            storage.upload_tree(self.local / str(s), self.remote / str(s))
            (self.remote / f"{s}{COMPLETE_SUFFIX}").write_text("ok\n")

    def save(self, step: int, state: Any, data_state: Any, val_miou: float | None = None):
        if not self.writer:
            return  # process 0 writes the bucket's copy of the replicated state
        if self.staged_per_process:
            _check_replicated(state, self.directory)
        self._sync()  # the previous step to the bucket, before this one starts
        self._saved = True
        data_json = {"iterator": _jsonable(data_state)}
        self.manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.PyTreeSave(state), data=ocp.args.JsonSave(data_json)
            ),
            metrics=None if val_miou is None else {"val_miou": float(val_miou)},
            force=True,
        )

    def all_steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def restore(self, abstract_state, step: int | None = None):
        """(state, data_state, step) from `step` or the newest restorable checkpoint; a
        corrupted or half-written one is skipped with a warning. None when there is none."""
        steps = [step] if step is not None else sorted(self.manager.all_steps(), reverse=True)
        for s in steps:
            try:
                restored = self.manager.restore(
                    s,
                    args=ocp.args.Composite(
                        state=ocp.args.PyTreeRestore(
                            abstract_state,
                            restore_args=ocp.checkpoint_utils.construct_restore_args(
                                abstract_state
                            ),
                        ),
                        data=ocp.args.JsonRestore(),
                    ),
                )
            except Exception as e:  # noqa: BLE001 - any failure means "not restorable"
                _warn_unrestorable(s, self.directory, e)
                self._set_aside(s)
                continue
            return restored["state"], _from_jsonable(restored["data"]["iterator"]), s
        return None

    def _set_aside(self, step: int) -> None:
        """Move an unrestorable step out of the checkpoint folder, to
        <checkpoints>.unrestorable/<step>[-n], so that the resumed run can save that step
        again (orbax never overwrites one) and the files stay for a look."""
        if distributed.is_primary():
            aside = self.directory.with_name(f"{self.directory.name}.unrestorable")
            target, n = aside / str(step), 0
            while target.exists():
                n += 1
                target = aside / f"{step}-{n}"
            if self.remote is None:
                aside.mkdir(parents=True, exist_ok=True)
                os.replace(self.local / str(step), target)
            else:  # the marker first: a move cut short leaves an incomplete step
                (self.remote / f"{step}{COMPLETE_SUFFIX}").unlink(missing_ok=True)
                storage.upload_tree(self.local / str(step), target)
                (self.remote / str(step)).rmtree()
            log.warning("set checkpoint step %s aside in %s", step, target)
        if self.remote is not None and (self.local / str(step)).exists():
            shutil.rmtree(self.local / str(step))  # every process's staged copy
        ocp.multihost.sync_global_processes(f"rangeformer_set_aside_{step}")
        self.manager.reload()

    def best_step(self) -> int | None:
        return self.manager.best_step()

    def wait(self):
        self.manager.wait_until_finished()
        self._sync()

    def close(self):
        self._sync()
        self.manager.close()
        if self.remote is not None:
            shutil.rmtree(self.local, ignore_errors=True)


def complete_steps(remote: storage.URLPath) -> set[int]:
    """The steps of a bucket's checkpoint folder that have their completion marker."""
    if not remote.is_dir():
        return set()
    names = [p.name for p in remote.iterdir()]
    stems = [n[: -len(COMPLETE_SUFFIX)] for n in names if n.endswith(COMPLETE_SUFFIX)]
    return {int(s) for s in stems if s.isdigit()}


def _staging(remote: storage.URLPath) -> pathlib.Path:
    """A new local folder holding the bucket's complete steps, for orbax."""
    storage.check_bucket(remote)
    local = pathlib.Path(tempfile.mkdtemp(prefix="rangeformer-ckpt-"))
    for s in sorted(complete_steps(remote)):
        storage.download_tree(remote / str(s), local / str(s))
    return local


def _check_replicated(state, directory) -> None:
    """Process 0 writes a bucket's steps alone: every array must be whole on it."""
    for path, x in jax.tree_util.tree_leaves_with_path(state):
        if isinstance(x, jax.Array) and not x.is_fully_replicated:
            raise storage.StorageError(
                f"{directory}: {jax.tree_util.keystr(path)} is sharded across processes; "
                "checkpoints in a bucket hold replicated (data-parallel) states only"
            )


def _warn_unrestorable(step, directory, err: Exception) -> None:
    log.warning(
        "checkpoint step %s in %s is not restorable (%s: %s); trying older",
        step, directory, type(err).__name__, str(err)[:200],
    )  # fmt: skip


def _jsonable(state):
    if isinstance(state, bytes):
        return {"__bytes__": state.decode("utf-8")}
    return state


def _from_jsonable(state):
    if isinstance(state, dict) and "__bytes__" in state:
        return state["__bytes__"].encode("utf-8")
    return state


# ----------------------------------------------------------------------------- inference


def write_workdir(workdir: str | os.PathLike, state: Any, config) -> None:
    """A workdir made without training (`--mode=import`): `state` saved as step 0 and
    `config` as WORKDIR/config.json, so that eval, predict and export read it."""
    workdir = storage.path(workdir)
    ckpt = Checkpoints(workdir / CHECKPOINT_DIR, 1, async_save=False)
    try:
        ckpt.save(0, state, None)
        ckpt.wait()
    finally:
        ckpt.close()
    if distributed.is_primary():
        storage.write_text(workdir / CONFIG_FILE, config.to_json_best_effort(indent=2))


def load_config(workdir: str | os.PathLike) -> ml_collections.ConfigDict:
    """The config a workdir was trained with (WORKDIR/config.json)."""
    path = storage.join(workdir, CONFIG_FILE)
    if not path.is_file():
        storage.check_bucket(path)  # a missing bucket says so
        raise FileNotFoundError(f"{path}: no {CONFIG_FILE}; is {workdir} a training workdir?")
    config = json.loads(path.read_text())
    # Workdirs written before data.rows existed were trained with rows by elevation.
    if isinstance(config.get("data"), dict):
        config["data"].setdefault("rows", "elevation")
    return ml_collections.ConfigDict(config)


def _steps_to_try(ckpt: Checkpoints, workdir, step) -> list[int]:
    if step == "best":
        best = ckpt.best_step()
        if best is not None:
            return [best]
        step = "latest"  # no validated checkpoint: the latest one
    if step == "latest" or step is None:
        return sorted(ckpt.all_steps(), reverse=True)
    if isinstance(step, int) and not isinstance(step, bool):
        return [step]
    raise ValueError(f"checkpoint step must be 'best', 'latest' or an int, got {step!r}")


def restore_variables(workdir: str | os.PathLike, step: int | str = "best", config=None):
    """({"params", "batch_stats"}, config, step) of a workdir's model, on one device.

    `step`: "best" (the best validation checkpoint, else the latest), "latest", or a step
    number. `config` (default WORKDIR/config.json) must describe the same model. Only the
    model's variables are read: no optimizer is built.
    """
    from rangeformer_jax import models

    workdir = storage.path(workdir)
    config = load_config(workdir) if config is None else config
    model = models.build(config.model)
    shape = models.input_shape(config.data)
    key = jax.random.PRNGKey(0)
    init = functools.partial(models.init_variables, model, shape=shape)
    abstract = jax.eval_shape(init, key, key)
    # this process's first device: in a run of several processes devices()[0] is process 0's
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    restore_args = jax.tree.map(lambda _: ocp.ArrayRestoreArgs(sharding=device), abstract)
    ckpt = Checkpoints(workdir / CHECKPOINT_DIR, int(config.ckpt.keep), async_save=False)
    mp = ckpt.multiprocessing  # each process alone where each reads its own staged copy
    reader = ocp.Checkpointer(
        ocp.PyTreeCheckpointHandler(multiprocessing_options=mp), multiprocessing_options=mp
    )
    try:
        for s in _steps_to_try(ckpt, workdir, step):
            path = ckpt.local / str(s) / "state"  # a bucket's: its staging copy
            try:
                variables = reader.restore(
                    path,
                    args=ocp.args.PyTreeRestore(
                        abstract, restore_args=restore_args, partial_restore=True
                    ),
                )
            except Exception as e:  # noqa: BLE001 - any failure means "not restorable"
                _warn_unrestorable(s, workdir / CHECKPOINT_DIR, e)
                continue
            return dict(variables), config, s
    finally:
        ckpt.close()
    raise FileNotFoundError(f"no restorable checkpoint in {workdir / CHECKPOINT_DIR}")
