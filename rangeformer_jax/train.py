"""Training (paper §4 "Implementation Details"): importable from a notebook.

    from rangeformer_jax import train
    from configs import demo
    train.train_and_evaluate(demo.get_config(), "/tmp/demo")

Reads top to bottom: mesh -> optimizer and schedules -> sharded train state -> the
jitted `train_step(state, batch) -> (state, metrics)` -> the loop (validation through
`evaluation.evaluate`, the evaluator of `--mode=eval`; checkpoints through
`checkpoint.Checkpoints`). The train step runs under `jax.jit` with a `data` mesh axis
over all devices (global batch split across devices and processes, BatchNorm statistics
over the global batch). Given an `axis_name`, the same step averages gradients, metrics
and BatchNorm statistics over that axis, so it can also run under `jax.pmap` /
`jax.shard_map` (the latter with `check_vma=False`: the depthwise conv's CPU kernel
gradient, an FFI call traced for every platform, carries no varying-axes type).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import logging
import math
import os
import pathlib
import shutil
import sys
import tempfile
import time
from collections.abc import Mapping
from typing import Any

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from rangeformer_jax import (
    checkpoint,
    distributed,
    evaluation,
    inference,
    losses,
    models,
    pretrained,
)
from rangeformer_jax import config as config_lib
from rangeformer_jax.data import datasets, pipeline, sensors, storage

log = logging.getLogger("rangeformer_jax")

DATA_AXIS = "data"
ConfigError = config_lib.ConfigError


class NonFiniteLossError(FloatingPointError):
    """Training produced a non-finite loss; the message names the step."""


# ----------------------------------------------------------------------------- mesh


def mesh_size(config) -> int:
    n = config.mesh.data
    return jax.device_count() if n in (-1, None) else int(n)


def make_mesh(config) -> Mesh:
    """1-D device mesh with the `data` axis (config.mesh.data devices, -1 = all)."""
    n = mesh_size(config)
    if n > jax.device_count():
        raise ConfigError(f"config.mesh.data={n} but only {jax.device_count()} devices exist")
    return Mesh(np.asarray(jax.devices()[:n]), (DATA_AXIS,))


# ----------------------------------------------------------------------------- state


class TrainState(flax.struct.PyTreeNode):
    """Everything a training step reads and writes; checkpointed as a whole."""

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array


def init_state(model, tx, rng, shape, variables=None) -> TrainState:
    """The state at step 0: `variables` ({"params", "batch_stats"}) or, without them, the
    model's initialisation for inputs of `shape`."""
    params_rng, dropout_rng, state_rng = jax.random.split(rng, 3)
    if variables is None:
        variables = models.init_variables(model, params_rng, dropout_rng, shape)
    # Jitted when called eagerly too: op by op it dispatches one op per leaf.
    opt_init = jax.jit(tx.init, compiler_options=models.run_once_options(rng))
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=variables["params"],
        batch_stats=variables["batch_stats"],
        opt_state=opt_init(variables["params"]),
        rng=state_rng,
    )


def create_train_state(config, model, tx, mesh: Mesh, variables=None) -> tuple[TrainState, Any]:
    """The train state of `init_state`, replicated on the mesh: (state, shardings).

    Its parts are computed on one device by programs that depend on the model (and the
    optimizer) alone, then placed on the mesh: runs on other meshes, process counts or
    batch sizes share their compiles (the init program is the larger one to compile)."""
    rng = jax.random.PRNGKey(config.train.seed)
    host = jax.device_get(init_state(model, tx, rng, models.input_shape(config.data), variables))
    shardings = jax.tree.map(lambda _: NamedSharding(mesh, PartitionSpec()), host)
    # Every process holds the same values: each builds its devices' copies from them.
    place = lambda x, s: jax.make_array_from_callback(np.shape(x), s, lambda i: x[i])  # noqa: E731
    return jax.tree.map(place, host, shardings), shardings


def abstract_train_state(config, model, tx, mesh: Mesh) -> tuple[TrainState, Any]:
    """(`create_train_state`'s state as shapes and dtypes, its shardings), computing
    nothing: what a checkpoint is restored into, or weights are converted against."""
    rng = jax.random.PRNGKey(config.train.seed)
    shape = models.input_shape(config.data)
    abstract = jax.eval_shape(lambda r: init_state(model, tx, r, shape), rng)
    shardings = jax.tree.map(lambda _: NamedSharding(mesh, PartitionSpec()), abstract)
    return abstract, shardings


def initial_state(config, model, tx, mesh: Mesh, workdir, abstract=None, **load_options):
    """(the state a run starts from, its shardings, `model.init_from`'s report or None):
    the model's initialisation, with the weights of `model.init_from` over it (`init_from`).
    A source that holds every variable is converted against their shapes alone: the
    random initialisation it would replace is then never computed (its compile costs
    seconds on a CPU). `abstract`: `abstract_train_state`'s state, when the caller has it.
    `load_options` go to `pretrained.load`."""
    if not config.model.init_from:
        return (*create_train_state(config, model, tx, mesh), None)
    if abstract is None:
        abstract, _ = abstract_train_state(config, model, tx, mesh)
    shapes = {"params": abstract.params, "batch_stats": abstract.batch_stats}
    loaded = pretrained.load(config.model.init_from, config.model, shapes, **load_options)
    if loaded.missing:  # the leaves it lacks keep the model's initialisation
        state, shardings = create_train_state(config, model, tx, mesh)
        if loaded.state_dict is not None:
            load_options["state_dict"] = loaded.state_dict
        state, report = init_from(config, state, shardings, workdir, **load_options)
        return state, shardings, report
    # in the shapes' structure and dtypes, as `_place` reads converted variables
    treedef = jax.tree.structure(shapes)
    leaves = treedef.flatten_up_to(loaded.variables)
    variables = treedef.unflatten(
        [np.asarray(x, a.dtype) for x, a in zip(leaves, jax.tree.leaves(shapes), strict=True)]
    )
    state, shardings = create_train_state(config, model, tx, mesh, variables)
    _report(loaded.report, workdir)
    return state, shardings, loaded.report


RUN_ONCE_OPTIONS = models.RUN_ONCE_OPTIONS


# ----------------------------------------------------------------------------- optimizer


def onecycle(total_steps: int, start: float, peak: float, end: float, pct_start: float):
    """PyTorch's OneCycleLR curve (two phases, cosine annealing), step for step: ``start``
    at step 0, ``peak`` at step pct_start * N - 1, ``end`` at step N - 1 (and after).
    Also used for the momentum, which torch cycles inversely (max -> base -> max)."""
    n = max(int(total_steps), 1)
    up_end, down_end = float(pct_start) * n - 1.0, float(n - 1)

    def anneal(a, b, pct):
        return b + (a - b) / 2.0 * (jnp.cos(jnp.pi * pct) + 1.0)

    def schedule(step):
        k = jnp.asarray(step, jnp.float32)
        rise = anneal(start, peak, k / up_end if up_end > 0 else 1.0)
        fall = anneal(peak, end, jnp.clip((k - up_end) / (down_end - up_end), 0.0, 1.0))
        return jnp.where(k <= up_end, rise, fall)

    return schedule


def cosine_warm_restarts(
    total_steps: int, base: float, peak: float, t0: int, t_mult: int = 1, t_up: int = 0,
    gamma: float = 1.0,
):  # fmt: skip
    """CENet's `CosineAnnealingWarmUpRestarts` stepped once per batch, the lr of update k
    (k = 0, 1, ...): cycle i lasts T_i steps (T_0 = t0, T_{i+1} = (T_i - t_up) * t_mult +
    t_up) with peak_i = peak * gamma^i; within it, at t steps from its start, the lr rises
    linearly from base for t_up steps, lr = base + (peak_i - base) * t / t_up, then anneals
    by a half cosine, lr = base + (peak_i - base) * (1 + cos(pi (t - t_up) / (T_i - t_up))) / 2.
    Cycle starts are tabulated up to total_steps (the schedule's steps beyond it stay in the
    last tabulated cycle)."""
    if t0 <= 0 or t_mult < 1 or not 0 <= t_up < t0:
        raise ValueError(
            f"cosine restarts: need t0 > t_up >= 0, t_mult >= 1 ({t0}, {t_up}, {t_mult})"
        )
    starts, lengths = [0], [int(t0)]
    while starts[-1] + lengths[-1] <= total_steps:
        starts.append(starts[-1] + lengths[-1])
        lengths.append((lengths[-1] - t_up) * t_mult + t_up)
    starts_a = jnp.asarray(starts, jnp.int32)
    lengths_a = jnp.asarray(lengths, jnp.float32)

    def schedule(step):
        k = jnp.asarray(step, jnp.int32)
        i = jnp.searchsorted(starts_a, k, side="right") - 1
        t = (k - starts_a[i]).astype(jnp.float32)
        top = peak * jnp.power(jnp.float32(gamma), i.astype(jnp.float32))
        rise = base + (top - base) * t / max(t_up, 1)
        cos = jnp.cos(jnp.pi * (t - t_up) / (lengths_a[i] - t_up))
        fall = base + (top - base) * (1.0 + cos) / 2.0
        return jnp.where(t < t_up, rise, fall)

    return schedule


def warmup_decay(peak: float, warmup_steps: int, decay: float):
    """CENet's `warmupLR` stepped once per batch, the lr of update k: a linear ramp
    peak * (k + 1) / W for k < W (its CyclicLR from 0, stepped once more as it is built),
    then peak * decay^(k - W) (W = max(warmup_steps, 1))."""
    w = max(int(warmup_steps), 1)
    # exp of a float64 log: decay^k with decay = 0.99^(1/steps_per_epoch) rounded to
    # float32 first drifts by 3e-6 within a hundred steps.
    log_decay = math.log(decay)

    def schedule(step):
        k = jnp.asarray(step, jnp.float32)
        ramp = peak * (k + 1.0) / w
        return jnp.where(k < w, ramp, peak * jnp.exp((k - w) * log_decay))

    return schedule


def learning_rate_schedule(
    config, total_steps: int, steps_per_epoch: int | None = None
) -> optax.Schedule:
    """The lr of each update: OneCycle (PyTorch's OneCycleLR: cosine up for pct_start of
    the steps, then down to lr / div_factor / final_div_factor), CENet's cosine warm
    restarts (`cosine_warm_restarts`; optim.learning_rate is the peak, schedule.min_lr
    the floor), CENet's warm-up then exponential decay (`warmup_decay`: schedule.lr_decay
    per epoch) or constant. CENet's two count epochs: they need `steps_per_epoch`."""
    lr = float(config.optim.learning_rate)
    s = config.schedule
    if s.name == "constant":
        return optax.constant_schedule(lr)
    if s.name in ("cosine_restarts", "warmup_decay") and not steps_per_epoch:
        raise ValueError(f"schedule {s.name}: steps_per_epoch is needed")
    n = int(steps_per_epoch or 1)
    if s.name == "warmup_decay":
        return warmup_decay(lr, int(s.warmup_epochs * n), float(s.lr_decay) ** (1.0 / n))
    if s.name == "cosine_restarts":
        return cosine_warm_restarts(
            total_steps, float(s.min_lr), lr, int(s.first_cycle_epochs * n), int(s.cycle_mult),
            int(s.warmup_epochs * n), float(s.gamma),
        )  # fmt: skip
    initial = lr / float(s.div_factor)
    return onecycle(total_steps, initial, lr, initial / float(s.final_div_factor), s.pct_start)


def momentum_schedule(config, total_steps: int) -> optax.Schedule | None:
    """AdamW's beta1 under OneCycle with ``schedule.cycle_momentum`` (PyTorch's default):
    max_momentum -> base_momentum -> max_momentum; None (constant optim.b1) otherwise."""
    s = config.schedule
    if s.name != "onecycle" or not s.get("cycle_momentum", False):
        return None
    lo, hi = float(s.base_momentum), float(s.max_momentum)
    return onecycle(total_steps, hi, lo, hi, s.pct_start)


def make_optimizer(
    config, total_steps: int, steps_per_epoch: int | None = None, leafwise: bool = False
) -> optax.GradientTransformation:
    """AdamW (or SGD) with the schedule and global-norm clipping, as PyTorch's AdamW / SGD
    + clip_grad_norm_ + the schedule (OneCycleLR with beta1 cycled by default), updating
    flat vectors (`flat_update`; `leafwise`: optax's own update, leaf by leaf, the same
    state). The same object for equal settings, so that `make_train_step` can reuse its
    jitted step."""
    groups = {"optim": config.optim.to_dict(), "schedule": config.schedule.to_dict()}
    key = json.dumps(groups, sort_keys=True)
    # Only CENet's schedules count epochs: for the others the epoch's length changes
    # nothing, and must not make another optimizer (and another compiled step).
    epochs = config.schedule.name in ("cosine_restarts", "warmup_decay")
    n = None if steps_per_epoch is None or not epochs else int(steps_per_epoch)
    return models.reused(_optimizer, key, int(total_steps), n, bool(leafwise))


def _optimizer(key: str, total_steps: int, steps_per_epoch: int | None, leafwise: bool):
    config = ml_collections.ConfigDict(json.loads(key))
    o = config.optim
    sched = learning_rate_schedule(config, total_steps, steps_per_epoch)
    b1 = momentum_schedule(config, total_steps) if o.name == "adamw" else None

    def build(mask):
        if o.name == "adamw":
            # mask is a function, not a hyperparameter: static, or inject_hyperparams would
            # call it as a schedule (and silently drop the weight decay).
            adamw = optax.inject_hyperparams(optax.adamw, static_args=("mask",))
            opt = adamw(
                learning_rate=sched, b1=o.b1 if b1 is None else b1, b2=o.b2,
                weight_decay=o.weight_decay, mask=mask,
            )  # fmt: skip
        else:
            # torch SGD's weight_decay is coupled (added to the gradient before momentum).
            opt = optax.chain(
                optax.add_decayed_weights(o.weight_decay, mask=mask),
                optax.sgd(sched, momentum=o.momentum or None),
            )
        if o.grad_clip and o.grad_clip > 0:
            opt = optax.chain(optax.clip_by_global_norm(o.grad_clip), opt)
        return opt

    # optim.decay_on = "weights": no weight decay on biases and norm scales (1-D leaves).
    decays = None if o.get("decay_on", "weights") == "all" else (lambda p: p.ndim > 1)
    return build(_tree_mask(decays)) if leafwise else flat_update(build, decays)


def _tree_mask(decays):
    """optax's weight-decay mask (a tree of bools) from `decays(leaf)`; None: every leaf."""
    return None if decays is None else (lambda params: jax.tree.map(decays, params))


def flat_update(build, decays=None) -> optax.GradientTransformation:
    """`build(mask)`'s optimizer (mask: weight decay per leaf, optax's convention) with its
    update computed on one flat vector per group of leaves (decayed or not, per dtype)
    rather than leaf by leaf: the same arithmetic per element, but XLA compiles a few
    elementwise kernels instead of a dozen per leaf (AdamW's update was half of a train
    step's program). `decays(leaf) -> bool`, or None for decay on every leaf.

    The state is `build`'s own on the parameter tree (its init, leaf by leaf), so
    checkpoints keep their layout; the update flattens it, and flattens it back, on the
    way. Reductions over all leaves (the global norm of clipping) add in another order:
    equal up to float rounding."""
    tree_tx = build(_tree_mask(decays))

    def update(updates, state, params=None):
        leaves, treedef = jax.tree.flatten(updates)
        if treedef.num_leaves < 2 or params is None:
            return tree_tx.update(updates, state, params)
        decay = [True] * len(leaves) if decays is None else [bool(decays(x)) for x in leaves]
        group = [
            f"{'decay' if d else 'rest'}_{x.dtype}" for d, x in zip(decay, leaves, strict=True)
        ]
        names = sorted(set(group))
        shapes = [x.shape for x in leaves]
        flat_def = jax.tree.structure({g: 0 for g in names})

        def flatten(tree):
            parts = list(zip(treedef.flatten_up_to(tree), group, strict=True))
            return {g: jnp.concatenate([jnp.ravel(x) for x, h in parts if h == g]) for g in names}

        def unflatten(flat):
            offsets, out = dict.fromkeys(names, 0), []
            for shape, g in zip(shapes, group, strict=True):
                n, start = math.prod(shape), offsets[g]
                out.append(flat[g][start : start + n].reshape(shape))
                offsets[g] = start + n
            return treedef.unflatten(out)

        def per_param(x):  # a subtree laid out as the parameters (Adam's mu, nu, momentum)
            return jax.tree.structure(x) == treedef

        def per_group(x):
            return jax.tree.structure(x) == flat_def

        flat_state = jax.tree.map(lambda x: flatten(x) if per_param(x) else x, state,
                                  is_leaf=per_param)  # fmt: skip
        mask = None if decays is None else (lambda p: {g: g.startswith("decay") for g in p})
        flat_updates, flat_state = build(mask).update(flatten(updates), flat_state, flatten(params))
        state = jax.tree.map(lambda x: unflatten(x) if per_group(x) else x, flat_state,
                             is_leaf=per_group)  # fmt: skip
        return unflatten(flat_updates), state

    return optax.GradientTransformation(tree_tx.init, update)


# ----------------------------------------------------------------------------- step


def compute_loss(outputs, batch, loss_config, panoptic: bool, class_sharding=None):
    total, terms = losses.segmentation_loss(outputs, batch["label"], loss_config, class_sharding)
    if panoptic:
        p_total, p_terms = losses.panoptic_loss(
            outputs, batch["heatmap"], batch["offset"], batch["thing_mask"], loss_config
        )
        total = total + p_total
        terms = {**terms, **{f"panoptic/{k}": v for k, v in p_terms.items()}}
    return total, terms


def train_step(
    state: TrainState,
    batch: Mapping[str, jax.Array],
    *,
    model,
    tx,
    loss_config,
    panoptic: bool = False,
    axis_name: str | None = None,
    class_sharding=None,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimisation step on a batch {range_image [B,H,W,6], label [B,H,W], ...}.

    Under the sharded jit, B is the global batch and every reduction is global. With
    `axis_name` (pmap / shard_map), each device holds a slice of the batch: the model
    outputs and targets are all-gathered so that the loss is the global-batch loss, and
    gradients are averaged over the axis (BatchNorm averages its statistics itself when
    the model was built with the same `axis_name`). `class_sharding`: the loss's per-class
    arrays split over the mesh by class (`losses.lovasz_softmax_from_probs`).
    """
    step_rng = jax.random.fold_in(state.rng, state.step)
    if axis_name is not None:
        step_rng = jax.random.fold_in(step_rng, jax.lax.axis_index(axis_name))

    def loss_fn(params):
        outputs, updates = model.apply(
            {"params": params, "batch_stats": state.batch_stats},
            batch["range_image"],
            train=True,
            rngs={"dropout": step_rng},
            mutable=["batch_stats"],
        )
        targets = dict(batch)
        if axis_name is not None:
            gather = functools.partial(jax.lax.all_gather, axis_name=axis_name, tiled=True)
            outputs = jax.tree.map(gather, outputs)
            targets = jax.tree.map(gather, targets)
        total, terms = compute_loss(outputs, targets, loss_config, panoptic, class_sharding)
        return total, (terms, updates)

    (loss, (terms, updates)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    if axis_name is not None:
        grads = jax.lax.pmean(grads, axis_name)
        # BatchNorm running statistics: identical on every device when the model reduces
        # over the axis; averaged anyway so replicas can never drift apart.
        updates = jax.lax.pmean(updates, axis_name)
    param_updates, opt_state = tx.update(grads, state.opt_state, state.params)
    new_state = state.replace(
        step=state.step + 1,
        params=optax.apply_updates(state.params, param_updates),
        batch_stats=updates.get("batch_stats", state.batch_stats),
        opt_state=opt_state,
    )
    out = {"loss": loss, "grad_norm": optax.global_norm(grads), **terms}
    if axis_name is not None:
        out = jax.lax.pmean(out, axis_name)
    return new_state, out


def make_train_step(config, model, tx, mesh: Mesh, state_shardings):
    """`train_step` jitted once with in/out shardings and donation of the old state; the
    same function for an equal model, the same optimizer object (`make_optimizer` gives
    one per settings), equal loss settings, mesh and shardings (`models.reused`)."""
    leaves, treedef = jax.tree.flatten(state_shardings)
    loss = json.dumps(config.loss.to_dict(), sort_keys=True)
    panoptic = bool(config.model.panoptic)
    return models.reused(_train_step_program, model, tx, loss, panoptic, mesh, treedef, *leaves)


def _train_step_program(model, tx, loss: str, panoptic: bool, mesh: Mesh, treedef, *leaves):
    state_shardings = jax.tree.unflatten(treedef, leaves)
    batch_sharding = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
    step = functools.partial(
        train_step,
        model=model,
        tx=tx,
        loss_config=ml_collections.ConfigDict(json.loads(loss)),
        panoptic=panoptic,
        class_sharding=NamedSharding(mesh, PartitionSpec(DATA_AXIS)) if mesh.size > 1 else None,
    )
    return jax.jit(
        step,
        in_shardings=(state_shardings, batch_sharding),
        out_shardings=(state_shardings, NamedSharding(mesh, PartitionSpec())),
        donate_argnums=(0,),
    )


TRAIN_KEYS = ("range_image", "label", "heatmap", "offset", "thing_mask")


def shard_batch(batch: Mapping[str, np.ndarray], mesh: Mesh) -> dict[str, jax.Array]:
    """Process-local numpy batch -> global arrays split along the batch axis."""
    sharding = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
    return {
        k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
        for k, v in batch.items()
        if k in TRAIN_KEYS
    }


def _summary_writer():
    """tensorboardX's SummaryWriter class. tensorboardX imports torch wherever torch is
    installed (for torch tensors, which are never logged here): well over a second of every
    run's start. Unless torch is already loaded, the import sees it absent."""
    if "torch" in sys.modules:
        from tensorboardX import SummaryWriter

        return SummaryWriter
    sys.modules["torch"] = None  # `import torch` raises ImportError meanwhile
    try:
        from tensorboardX import SummaryWriter
    finally:
        del sys.modules["torch"]
    return SummaryWriter


class MetricsLog:
    """JSON lines in workdir/metrics.jsonl and, optionally, TensorBoard event files."""

    # A bucket has no appends: its metrics.jsonl is rewritten whole, at most this often
    # (and after every validation line and at the end); its TensorBoard events are written
    # to a local folder and uploaded at the same times.
    UPLOAD_EVERY_S = 30.0

    def __init__(self, workdir, tensorboard: bool, resumed_at: int | None = None):
        workdir = storage.path(workdir)
        self.path = workdir / "metrics.jsonl"
        self.writer = None
        self.remote = storage.is_url(workdir) and distributed.is_primary()
        self._text, self._uploaded, self._tb = "", 0.0, None
        if distributed.is_primary() and self.path.is_file():
            if resumed_at is not None:  # cut before anything is appended, local or not
                self._text = self._up_to(resumed_at)
            elif self.remote:
                self._text = self.path.read_text()
            # A bucket's file is rewritten whole, a resumed run's lines first.
            self._text = self._text if self.remote else ""
        if tensorboard and distributed.is_primary():
            events = workdir / "tensorboard"
            if self.remote:
                self._tb = (pathlib.Path(tempfile.mkdtemp(prefix="rangeformer-tb-")), events)
                events = self._tb[0]
            # A resumed run's first event hides the stopped run's events of the steps it
            # computes again (TensorBoard's purge: steps after the restored checkpoint).
            purge = None if resumed_at is None else resumed_at + 1
            # tensorboardX names the file by the second and the host alone: a restart
            # within the same second would overwrite the stopped run's file. The suffix
            # keeps each start's file, in the order they started.
            suffix = f".{time.time_ns()}"
            self.writer = _summary_writer()(str(events), purge_step=purge, filename_suffix=suffix)

    def _up_to(self, step: int) -> str:
        """The file cut to the lines of steps up to `step`, the checkpoint a run resumes
        from: a stopped run's later lines (and a line it left half-written) describe steps
        the resumed run computes again, and would be there twice."""
        text = self.path.read_text()

        def kept(line: str) -> bool:
            try:
                return int(json.loads(line)["step"]) <= step
            except (ValueError, KeyError, TypeError):
                return False

        out = "".join(x for x in text.splitlines(keepends=True) if kept(x))
        if out != text:
            self.path.write_text(out)
        return out

    def write(self, step: int, split: str, values: Mapping[str, Any]):
        if not distributed.is_primary():
            return
        scalars = {
            k: float(v)
            for k, v in values.items()
            if isinstance(v, (int, float, np.number, np.ndarray, jax.Array)) and np.ndim(v) == 0
        }
        line = {"step": int(step), "split": split, **scalars}
        if "settings" in values:  # which options produced a validation's numbers
            line["settings"] = values["settings"]
        if self.remote:
            self._text += json.dumps(line) + "\n"
        else:
            with open(self.path, "a") as f:
                f.write(json.dumps(line) + "\n")
        if self.writer is not None:
            for k, v in scalars.items():
                self.writer.add_scalar(f"{split}/{k}", v, step)
            self.writer.flush()
        if self.remote and (
            split != "train" or time.monotonic() > self._uploaded + self.UPLOAD_EVERY_S
        ):
            self._upload()

    def _upload(self):
        self.path.write_text(self._text)
        if self._tb is not None:
            storage.upload_tree(*self._tb)
        self._uploaded = time.monotonic()

    def close(self):
        if self.writer is not None:
            self.writer.close()
        if self.remote:
            self._upload()
            if self._tb is not None:
                shutil.rmtree(self._tb[0], ignore_errors=True)


# ----------------------------------------------------------------------------- loop


def total_steps(config, steps_per_epoch: int) -> int:
    if config.train.num_steps > 0:
        return int(config.train.num_steps)
    return int(config.train.num_epochs * max(steps_per_epoch, 1))


class Validation:
    """Validation during training with the evaluator of `--mode=eval`: the periodic ones
    with `eval.during_training`'s cheaper inference options, the final one with the
    inference group as it is (so that it equals --mode=eval on the final checkpoint)."""

    def __init__(self, config, model):
        self.config = config
        self.model = model
        self._predictors: dict[bool, inference.Predictor] = {}

    def __call__(self, state: TrainState, final: bool) -> dict:
        if final not in self._predictors:
            overrides = {} if final else dict(self.config.eval.during_training)
            self._predictors[final] = inference.Predictor(
                self.model, None, None, self.config, **overrides
            )
        predictor = self._predictors[final]
        # This process's own copy (the state is replicated over the mesh): each process
        # scores its share of the scans alone (evaluation.evaluate), on one device.
        predictor.params = jax.tree.map(_local_copy, state.params)
        predictor.batch_stats = jax.tree.map(_local_copy, state.batch_stats)
        predictor.step = int(jax.device_get(state.step))
        return evaluation.evaluate(
            predictor, self.config.data, "val", int(self.config.eval.max_scans), progress=False
        )


def _local_copy(x: jax.Array) -> jax.Array:
    # The buffer itself (addressable_data would compile a slice per leaf).
    return x.addressable_shards[0].data


def prepare(config, workdir: pathlib.Path):
    """Checks, multi-host start and data root, in the order that fails fastest: a bad
    config before any data is generated or read."""
    distributed.initialize_if_asked(config)
    config_lib.validate_config(config, mesh_size(config))
    config = ml_collections.ConfigDict(config.to_dict())
    sensors.apply(config.data)
    # The workdir records the rows the model trains on, not "dataset": the registry's
    # choice may change, the model's may not.
    config.data.rows = datasets.rows(config.data)
    config.data = datasets.prepare_root(config.data, workdir, jax.process_index())
    mesh = make_mesh(config)
    if distributed.is_primary():
        (workdir / checkpoint.CONFIG_FILE).write_text(config.to_json_best_effort(indent=2))
    return config, mesh


def _restore(ckpt, state, shardings, loader) -> tuple[TrainState, bool]:
    """(the newest restorable checkpoint's state, True), or (`state`, False) without one."""
    restored = ckpt.restore(jax.tree.map(_abstract, state, shardings))
    if restored is None:
        return state, False
    state, data_state, at = restored
    if data_state is not None:  # None: a workdir made from weights (released.py)
        loader.set_state(data_state)
    log.info("resumed from step %d in %s", at, ckpt.directory)
    return state, True


def init_from(
    config, state: TrainState, shardings, workdir: pathlib.Path, **load_options
) -> tuple[TrainState, str]:
    """(`state` with the params and BatchNorm statistics of `model.init_from` (converted:
    pretrained.py), the conversion report); the report is printed and written to
    WORKDIR/init_from.txt. `load_options` go to `pretrained.load_variables`."""
    current = jax.device_get({"params": state.params, "batch_stats": state.batch_stats})
    new, report = pretrained.load_variables(
        config.model.init_from, config.model, current, **load_options
    )
    _report(report, workdir)
    params = _place(new["params"], state.params, shardings.params)
    stats = _place(new.get("batch_stats", {}), state.batch_stats, shardings.batch_stats)
    return state.replace(params=params, batch_stats=stats), report


def _report(report: str, workdir) -> None:
    if distributed.is_primary():
        print(report, flush=True)
        (workdir / pretrained.REPORT_FILE).write_text(report + "\n")


def _place(tree, like, shardings):
    """`tree` (numpy, `like`'s structure) as global arrays of `like`'s dtypes on `shardings`;
    each process supplies its own shards (multi-host)."""
    treedef = jax.tree.structure(like)
    leaves = []
    for x, ref, s in zip(
        treedef.flatten_up_to(tree), jax.tree.leaves(like), jax.tree.leaves(shardings),
        strict=True,
    ):  # fmt: skip
        host = np.asarray(x, ref.dtype)
        leaves.append(jax.make_array_from_callback(ref.shape, s, host.__getitem__))
    return jax.tree.unflatten(treedef, leaves)


@dataclasses.dataclass
class Run:
    """A training run set up from its config and workdir, before its first step: what
    `train_and_evaluate` runs, and what the throughput benchmark times piece by piece."""

    config: ml_collections.ConfigDict
    mesh: Mesh
    loader: pipeline.TrainLoader
    steps: int  # the run's total steps (schedule length)
    model: Any
    state: TrainState
    shardings: Any
    step_fn: Any  # the jitted (state, batch) -> (state, metrics)
    ckpt: checkpoint.Checkpoints
    mlog: MetricsLog

    def close(self):
        self.ckpt.wait()
        self.ckpt.close()
        self.mlog.close()


def setup(config: ml_collections.ConfigDict, workdir: str | os.PathLike) -> Run:
    """Checks, data, model, optimizer, the sharded initial state and the jitted step of a
    run in `workdir` (resumed from its latest checkpoint when there is one)."""
    workdir = storage.path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    config, mesh = prepare(config, workdir)
    loader = pipeline.make_train_loader(
        config.data, config.optim.batch_size, seed=config.train.seed
    )
    steps = total_steps(config, loader.steps_per_epoch)
    # Fail now, not after the last step, when the validation split cannot be scored.
    evaluation.check_scorable(config.data, "val")
    model = models.build(config.model)
    tx = make_optimizer(config, steps, loader.steps_per_epoch)
    ckpt = checkpoint.Checkpoints(
        workdir / checkpoint.CHECKPOINT_DIR, config.ckpt.keep, config.ckpt.async_save
    )
    # Restored into the state's shapes: a resumed run never computes the initialisation.
    state, shardings = abstract_train_state(config, model, tx, mesh)
    state, resumed = _restore(ckpt, state, shardings, loader)
    if not resumed:
        state, shardings, _ = initial_state(config, model, tx, mesh, workdir, abstract=state)
    step_fn = make_train_step(config, model, tx, mesh, shardings)
    at = int(jax.device_get(state.step))
    mlog = MetricsLog(workdir, config.train.tensorboard, resumed_at=at if resumed else None)
    if loader.skipped_scans:  # data.on_bad_scan=skip: counted in the run's metrics
        counts = {"skipped_scans": len(loader.skipped_scans), "train_scans": loader.num_scans}
        mlog.write(at, "data", counts)
    return Run(config, mesh, loader, steps, model, state, shardings, step_fn, ckpt, mlog)


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike) -> dict:
    """Train, validate periodically and at the end, checkpoint, and resume from `workdir`
    when restarted. Returns the final validation result (`evaluation.evaluate`)."""
    run = setup(config, workdir)
    try:
        last_eval = run_steps(run, Validation(run.config, run.model))
    finally:
        run.close()
    if last_eval and distributed.is_primary():
        print(last_eval["table"])
        evaluation.write(last_eval, storage.path(workdir), "final_metrics")
    return last_eval


class DeviceBatches:
    """The loader's batches sharded onto the mesh `size` steps ahead of their use, so that
    a batch's host-to-device transfer overlaps the steps before it (flax's
    `prefetch_to_device`, for global arrays). Each batch comes with the loader state taken
    right after it was read: what a checkpoint of the step that consumes it must hold,
    however far the loader has been read ahead since."""

    def __init__(self, loader: pipeline.TrainLoader, mesh: Mesh, size: int):
        self.loader, self.mesh, self.size = loader, mesh, int(size)
        self._queue: collections.deque = collections.deque()

    def _read(self):
        batch = shard_batch(next(self.loader), self.mesh)
        return batch, self.loader.get_state()

    def __next__(self) -> tuple[dict[str, jax.Array], Any]:
        out = self._queue.popleft() if self._queue else self._read()
        while len(self._queue) < self.size:
            self._queue.append(self._read())
        return out


class StepMetrics:
    """Each step's metrics read on the host one step late: while the device runs step k+1,
    step k's loss is checked (finite, or `NonFiniteLossError` naming step k), shown on the
    progress bar and, every `train.log_every` steps, written to the metrics log.
    `flush()` reads the pending step now: the loop calls it before it validates or
    checkpoints a state, so no state from a non-finite loss is ever saved."""

    def __init__(self, run: Run, start: int):
        self.run = run
        self.bar = _progress(run.config, start, run.steps)
        self._pending: tuple[int, dict] | None = None
        self._t0, self._since_log = time.perf_counter(), 0

    def push(self, step: int, metrics: dict) -> None:
        self.flush()
        self._pending = (step, metrics)

    def flush(self) -> None:
        if self._pending is None:
            return
        (step, m), self._pending = self._pending, None
        loss = float(m["loss"])
        if not math.isfinite(loss):
            ckpt = self.run.ckpt
            raise NonFiniteLossError(
                f"non-finite loss ({loss}) at step {step}; stopping. The last good "
                f"checkpoint in {ckpt.directory} is intact (steps {ckpt.all_steps()})."
            )
        self._since_log += 1
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(loss=f"{loss:.3f}")
        n, c = step + 1, self.run.config
        if n % c.train.log_every == 0 or n == self.run.steps:
            elapsed = max(time.perf_counter() - self._t0, 1e-9)
            rate = self._since_log * c.optim.batch_size / elapsed
            self.run.mlog.write(n, "train", {**jax.device_get(m), "scans_per_s": rate})
            self._t0, self._since_log = time.perf_counter(), 0

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_steps(run: Run, validate) -> dict:
    """The steps from the state's to `run.steps` (or train.stop_at_step): dispatch step k,
    then read step k-1's metrics while it runs; validate (`validate(state, final)`, None:
    never) and checkpoint on the configured cadence. Returns the last validation."""
    c = run.config
    start = int(jax.device_get(run.state.step))
    batches = DeviceBatches(run.loader, run.mesh, c.train.prefetch_to_device)
    metrics = StepMetrics(run, start)
    last_eval: dict = {}
    try:
        for step in range(start, run.steps):
            batch, data_state = next(batches)
            run.state, m = run.step_fn(run.state, batch)
            metrics.push(step, m)
            n = step + 1
            every = c.eval.every_steps
            is_eval = validate is not None and (n == run.steps or (every > 0 and n % every == 0))
            stop_here = n == c.train.stop_at_step
            if not (is_eval or stop_here or n == run.steps or n % c.ckpt.every_steps == 0):
                continue
            metrics.flush()  # the state is about to be used: its loss first
            val_miou = None
            if is_eval:
                try:
                    last_eval = validate(run.state, final=n == run.steps)
                except Exception:
                    run.ckpt.save(n, run.state, data_state)  # keep the step's weights
                    raise
                val_miou = last_eval["point_miou"]
                run.mlog.write(n, "val", last_eval)
                log.info("step %d: validation point mIoU %.4f", n, val_miou)
            run.ckpt.save(n, run.state, data_state, val_miou)
            if stop_here:
                log.info("stopping at step %d (train.stop_at_step)", n)
                break
    finally:
        metrics.close()
    return last_eval


def _abstract(x, sharding):
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)


def _progress(config, start: int, steps: int):
    if not config.train.progress_bar or not distributed.is_primary():
        return None
    from rangeformer_jax import progress

    return progress.bar(steps, "train", unit="step", initial=start, dynamic_ncols=True)
