"""Our training step against CENet's own trainer, step for step, on the shared real scans.

    python benchmarks/training_parity.py            # CENet (Hardswish) and FIDNet (LeakyReLU)
    python benchmarks/training_parity.py --networks cenet

CENet's ``trainer.py`` (../shared/reference/peers/cenet, MIT, loaded unmodified with its
network, Lovász, boundary loss and schedulers) builds the model, the class weights
``1 / (content + epsilon_w)``, the loss of every head (``NLLLoss`` on the log of the clamped
softmax, 1.5 Lovász, the boundary loss, ``lamda`` on the auxiliary heads), SGD with
momentum and weight decay and the schedule from senet-512.yml's ``train`` group, and runs
``Trainer.train_epoch`` in float32 on the CPU (its autocast and GradScaler are CUDA's:
inactive there). CENet trains with its cosine warm restarts, FIDNet with its ``decay``
alternative (warmupLR). Our jitted train step (``train.make_train_step``, what
``launch.py`` runs, configured by configs/kitti_cenet.py / kitti_fidnet.py) starts from
the trainer's random initialisation (``convert.convert_peer``) and trains on the same
batches: 32 x 32 crops of the range images, batch 2, the loader's fixed order, no
augmentation.

What is compared: every step's loss and its terms per head, the learning rate, and after
the last step every parameter and BatchNorm running statistic (worst relative difference
of a tensor), against the same trainer started from weights changed by 1e-6 relative,
which measures how far the trainer itself moves under rounding-sized changes. The
trainer's trajectory is chaotic at senet-512.yml's learning rates (a 1e-6 change of its
start moves its step-4 loss by 3%), so both run them x 1/1000, with the schedules' shape
kept (3-step epochs: a warm-up, a cosine, a restart within 10 steps). What this cannot
show: full-length training (60-100 epochs of SemanticKITTI on GPUs) and its final mIoU.
tests/test_training_parity.py asserts the bounds.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import pathlib
import sys
import time
import types

import numpy as np
import yaml

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/training_parity.py`
    import common

from rangeformer_jax.data import labels as L

PEERS = common.REPO.parent / "shared" / "reference" / "peers" / "cenet"
STEPS, BATCH = 10, 2
STEPS_PER_EPOCH = 3  # the schedules' epochs, short enough that 10 steps see warm-up and more
# senet-512.yml's learning rates times this. At its own rates the trainer's trajectory is
# chaotic from the first steps (measured here: initial weights changed by 1e-6 relative move
# its step-4 loss by 3%), so no second implementation, nor the trainer on other hardware,
# could follow it to 1e-4; at 1/1000 of them that change moves its losses by about 1e-4
# over 10 steps (FIDNet, the more sensitive of the two; CENet about 10x less).
LR_SCALE = 0.001
ROWS = slice(16, 48)  # 32 of the 64 beams: the band around the horizon


def _torch():
    import cv2  # noqa: F401  (CENet's trainer and boundary loss import it)
    import torch

    return torch


def load_reference(name: str, module_name: str):
    """A file of CENet's code base (../shared/reference/peers/cenet) imported by path."""
    path = PEERS / name
    if not path.is_file():
        raise FileNotFoundError(f"reference file {common.shown(path)} not found")
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def boundary_module():
    """CENet's boundary_loss.py, loaded as is; its one_hot asks for a CUDA eye, so the
    module sees torch with `eye` on the CPU (everything else untouched)."""
    torch = _torch()
    module = load_reference("boundary_loss.py", "_peer_boundary_loss")

    class CpuTorch:
        def __getattr__(self, name):
            return getattr(torch, name)

        @staticmethod
        def eye(*args, device=None, **kwargs):
            return torch.eye(*args, **kwargs)

    module.torch = CpuTorch()
    return module


# ----------------------------------------------------------------------- CENet's trainer


class _Meter:
    """The interface of CENet's ``common/avgmeter.AverageMeter`` (not among the reference
    files); every instance keeps the values it was given, so the test reads the loss the
    trainer itself computed at each step."""

    made: list[_Meter] = []

    def __init__(self):
        self.val = self.avg = self.sum = self.count = 0
        self.history: list[float] = []
        _Meter.made.append(self)

    def update(self, val, n=1):
        self.val = val
        self.history.append(float(val))
        self.sum += val * n
        self.count += n
        self.avg = self.sum / self.count


def record_lrs(optimizer) -> list[float]:
    """The list that `optimizer.step` now appends its first group's learning rate to, at
    each call (the lr each update used)."""
    lrs, step = [], optimizer.step

    def recording_step(*args, **kwargs):
        lrs.append(optimizer.param_groups[0]["lr"])
        return step(*args, **kwargs)

    optimizer.step = recording_step
    return lrs


class _Recorder:
    """A loss module of the trainer, recording each value it returns."""

    def __init__(self, fn):
        self.fn, self.values = fn, []

    def __call__(self, *args):
        out = self.fn(*args)
        self.values.append(float(out.detach()))
        return out


def _module(name: str, **attrs) -> types.ModuleType:
    m = types.ModuleType(name)
    m.__dict__.update(attrs)
    return m


@contextlib.contextmanager
def _cenet_trainer_class(boundary_module):
    """``trainer.Trainer``, with its imports served from the reference files while the
    context lasts; what is not among them (CENet's average meter, its SyncBN converter,
    TensorBoard's writer, the dataset parser) is replaced by the smallest object with the
    interface it uses."""
    torch = _torch()
    served = {
        "common": _module("common"),
        "common.avgmeter": _module("common.avgmeter", AverageMeter=_Meter),
        "common.sync_batchnorm": _module("common.sync_batchnorm"),
        "common.sync_batchnorm.batchnorm": _module("bn", convert_model=lambda m: m),
        "torch.utils.tensorboard": _module("tb", SummaryWriter=lambda **kw: None),
        "modules": _module("modules"),
        "modules.scheduler": _module("modules.scheduler"),
        "modules.losses": _module("modules.losses"),
        "modules.network": _module("modules.network"),
        "modules.losses.boundary_loss": boundary_module,
        "dataset": _module("dataset"),
        "dataset.kitti": _module("dataset.kitti"),
        "dataset.kitti.parser": _module("dataset.kitti.parser", Parser=_Parser),
    }
    for name, file in {
        "modules.scheduler.warmupLR": "warmupLR.py",
        "modules.scheduler.cosine": "cosine.py",
        "modules.ioueval": "ioueval.py",
        "modules.losses.Lovasz_Softmax": "Lovasz_Softmax.py",
        "modules.network.ResNet": "ResNet.py",
        "modules.network.Fid": "Fid.py",
    }.items():
        served[name] = load_reference(file, f"_peer_{name.replace('.', '_')}")
    with served_modules() as serve:
        for name, module in served.items():
            serve(name, module)
        assert torch.utils is not None
        yield load_reference("trainer.py", "_peer_trainer").Trainer


@contextlib.contextmanager
def served_modules():
    """`serve(name, module)`: `module` is what `import name` gives until the context ends,
    when every name served is restored to what it was (or removed)."""
    saved: dict[str, types.ModuleType | None] = {}

    def serve(name: str, module: types.ModuleType) -> None:
        saved.setdefault(name, sys.modules.get(name))
        sys.modules[name] = module

    try:
        yield serve
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module


class _Parser:
    """CENet's dataset parser as the trainer's constructor and train_epoch use it: class
    count, label map, and the number of batches per epoch."""

    def __init__(self, **kwargs):
        self.learning_map = kwargs["learning_map"]

    def get_n_classes(self):
        return L.SEMANTIC_KITTI.num_classes

    def to_xentropy(self, label):
        return self.learning_map[label]

    def get_train_size(self):
        return STEPS_PER_EPOCH

    def get_valid_size(self):
        return 1


def _data_yaml():
    """The parts of semantic-kitti.yaml the trainer reads, from the package's copy of the
    label facts: each train class stands for one raw id carrying its whole frequency."""
    ls = L.SEMANTIC_KITTI
    raw_of = ls.learning_map_inv
    return {
        "content": {raw_of[c]: float(ls.frequencies[c]) for c in range(ls.num_classes)},
        "learning_map": {raw_of[c]: c for c in range(ls.num_classes)},
        "learning_map_inv": raw_of,
        "learning_ignore": {c: c == L.IGNORE_ID for c in range(ls.num_classes)},
        "split": {"train": [], "valid": []},
        "labels": {},
        "color_map": {},
    }


def _arch(pipeline: str, act: str, scheduler: str):
    """senet-512.yml with the run shortened: its ``train`` group as published, except the
    schedule's cycle (2 epochs of 3 steps, so 10 steps cross a restart), its learning rates
    (times LR_SCALE), the batch and what only logs (scans shown, reports)."""
    arch = yaml.safe_load((PEERS / "senet-512.yml").read_text())
    t = arch["train"]
    t.update(pipeline=pipeline, act=act, scheduler=scheduler, batch_size=BATCH, max_epochs=1)
    t.update(show_scans=False, save_scans=False, report_batch=STEPS, workers=0)
    t["consine"]["first_cycle"] = 2
    for group, key in (("consine", "min_lr"), ("consine", "max_lr"), ("decay", "lr")):
        t[group][key] *= LR_SCALE
    return arch


def run_cenet_trainer(workdir, batches, pipeline, act, scheduler, seed=0, perturb=0.0):
    """CENet's Trainer on `batches`: (initial state_dict, per-step records, trained model).
    `perturb` > 0 multiplies every initial weight by 1 + perturb * N(0, 1) after the
    initial state is taken (the trainer's own sensitivity to rounding)."""
    torch = _torch()
    # its prints (weights, parameter count, per-batch log lines) go nowhere: this script's
    # own output is the table
    quiet = contextlib.redirect_stdout(io.StringIO())
    with _cenet_trainer_class(boundary_module()) as Trainer, quiet:
        torch.manual_seed(seed)
        trainer = Trainer(_arch(pipeline, act, scheduler), _data_yaml(), "", str(workdir))
        return _train(trainer, batches, seed, perturb)


def _train(trainer, batches, seed, perturb):
    torch = _torch()
    initial = {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}
    if perturb:
        g = torch.Generator().manual_seed(seed + 1)
        with torch.no_grad():
            for w in trainer.model.parameters():
                w.mul_(1 + perturb * torch.randn(w.shape, generator=g))
    ce, trainer.ls, trainer.bd = (
        _Recorder(trainer.criterion), _Recorder(trainer.ls), _Recorder(trainer.bd),
    )  # fmt: skip
    lrs = record_lrs(trainer.optimizer)
    loader = [
        (
            torch.from_numpy(np.ascontiguousarray(b["peer_input"])),
            None,
            torch.from_numpy(b["label"].astype(np.int64)),
            *([None] * 12),
        )
        for b in batches
    ]
    _Meter.made.clear()
    trainer.train_epoch(
        train_loader=loader, model=trainer.model, criterion=ce, optimizer=trainer.optimizer,
        epoch=0, evaluator=trainer_evaluator(trainer), scheduler=trainer.scheduler,
        color_fn=None, report=STEPS, show_scans=False,
    )  # fmt: skip
    losses_meter = _Meter.made[0]  # train_epoch's first meter: the loss of every batch
    heads = 4
    per_step = lambda rec: np.asarray(rec.values).reshape(len(batches), heads)
    records = {
        "loss": np.asarray(losses_meter.history),
        "ce": per_step(ce),
        "lovasz": per_step(trainer.ls),
        "boundary": per_step(trainer.bd),
        "lr": np.asarray(lrs),
        "class_weights": trainer.loss_w.numpy(),
        "step_s": np.asarray(trainer.batch_time_t.history),  # its own per-batch timer
    }
    return initial, records, trainer.model


def trainer_evaluator(trainer):
    ioueval = sys.modules["modules.ioueval"]
    return ioueval.iouEval(trainer.parser.get_n_classes(), "cpu", [0])


# ------------------------------------------------------------------------------- ours


def real_batches(kitti_root, steps: int = STEPS, batch: int = BATCH) -> list[dict]:
    """`steps` training batches of the three shared scans, in the loader's fixed order
    without augmentation: 64 x 32 STR views of the 64 x 2048 projection, rows 16-47."""
    from configs import kitti
    from rangeformer_jax.data import pipeline
    from rangeformer_jax.models import fidnet

    c = kitti.get_config("test")
    d = c.data
    d.root, d.train_split, d.train_frames = str(kitti_root), ("00",), (0, 3)
    d.height, d.width, d.str_views, d.augment = 64, 2048, 64, False
    ds, _, _ = pipeline.make_train_dataset(d, batch, seed=0, process=(0, 1))
    out = []
    for i in range(steps):
        b = ds[i]
        img = np.ascontiguousarray(b["range_image"][:, ROWS], np.float32)
        out.append(
            {
                "range_image": img,
                "label": np.ascontiguousarray(b["label"][:, ROWS], np.int32),
                "peer_input": img[..., list(fidnet.PEER_CHANNELS)].transpose(0, 3, 1, 2),
            }
        )
    return out


def peer_config(network: str, scheduler: str):
    """configs/kitti_cenet.py (kitti_fidnet.py) at float32, batch 2, with the same
    shortened schedule and learning rates as `_arch` gives the trainer."""
    import importlib

    c = importlib.import_module(f"configs.kitti_{network}").get_config("variant=base")
    c.model.dtype, c.model.remat, c.model.peer_input = "float32", False, True
    c.optim.batch_size, c.mesh.data = BATCH, 1
    c.optim.learning_rate *= LR_SCALE
    s = c.schedule
    s.min_lr *= LR_SCALE
    if scheduler == "consine":
        s.first_cycle_epochs = 2.0
    else:  # senet-512.yml's "decay" group
        s.name, s.warmup_epochs, s.lr_decay = "warmup_decay", 1.0, 0.99
    return c


def run_ours(config, variables, batches, mesh_devices: int = 1, model=None):
    """Our jitted train step (the one `launch.py` runs) from `variables` over `batches`:
    (per-step metrics, learning rates, final state, seconds per step). `model`: the
    config's network unless given."""
    import jax

    from rangeformer_jax import models, train

    model = model or models.build(config.model)
    tx = train.make_optimizer(config, STEPS, STEPS_PER_EPOCH)
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:mesh_devices]), (train.DATA_AXIS,))
    state = train.TrainState(
        step=np.zeros((), np.int32),
        params=variables["params"],
        batch_stats=variables["batch_stats"],
        opt_state=tx.init(variables["params"]),
        rng=jax.random.PRNGKey(0),
    )
    shardings = jax.tree.map(
        lambda _: jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()), state
    )
    state = jax.device_put(state, shardings)
    step = train.make_train_step(config, model, tx, mesh, shardings)
    sched = train.learning_rate_schedule(config, STEPS, STEPS_PER_EPOCH)
    metrics, lrs, seconds = [], [], []
    for i, b in enumerate(batches):
        lrs.append(float(sched(i)))
        t0 = time.perf_counter()
        state, m = step(state, train.shard_batch(b, mesh))
        metrics.append(jax.device_get(m))
        seconds.append(time.perf_counter() - t0)
    return metrics, np.asarray(lrs), jax.device_get(state), np.asarray(seconds)


def _rel(got, want) -> float:
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    return float(np.abs(got - want).max() / max(np.abs(want).max(), 1e-12))


def _rel_steps(got, want) -> np.ndarray:
    """Per step (leading axis): the worst relative difference."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    axes = tuple(range(1, got.ndim))
    return np.abs(got - want).max(axis=axes) / np.abs(want).max(axis=axes)


def our_records(metrics, lrs, final, seconds) -> dict:
    """Our run in the trainer's record layout (terms [steps, heads] in its head order;
    the heads and terms the run's metrics hold)."""
    from rangeformer_jax import losses

    heads = [h for h in losses.head_names(5) if f"{h}/total" in metrics[0]]
    terms = [t for t in ("ce", "lovasz", "boundary") if f"main/{t}" in metrics[0]]
    pick = lambda term: np.asarray([[m[f"{h}/{term}"] for h in heads] for m in metrics])
    return {
        "loss": np.asarray([m["loss"] for m in metrics]),
        **{t: pick(t) for t in terms},
        "lr": lrs,
        "params": final.params,
        "batch_stats": final.batch_stats,
        "step_s": seconds,
    }


def trainer_final(records, trained_model, shapes) -> dict:
    """The trainer's records with its trained weights and statistics in our layout."""
    from rangeformer_jax.models import convert

    variables, _ = convert.convert_peer(trained_model.state_dict(), shapes, strict=True)
    return {**records, "params": variables["params"], "batch_stats": variables["batch_stats"]}


# Parameters the trained function does not see, left out of the comparison: their gradient
# is zero up to rounding, which AdamW normalises into lr-sized steps of either sign, so no
# two implementations agree on them. The attention's key bias adds q.b to every logit of a
# query, which the softmax over keys removes; the SegFormer head's per-stage linear biases
# (and the last stage's LayerNorm shift before them) reach a train-mode BatchNorm through
# linear maps only, as per-channel constants, which it subtracts.
FUNCTION_BLIND = ("['key']['bias']", "['decoder']['linear_c_", "['encoder']['norm_3']['bias']")


def differences(got: dict, want: dict) -> dict:
    """Relative differences of two runs: per step for the losses and the learning rate,
    per tensor (flattened path -> value) for the parameters and BatchNorm statistics."""
    import jax

    def leaves(a, b):
        rel = jax.tree_util.tree_leaves_with_path(jax.tree.map(_rel, a, b))
        named = {jax.tree_util.keystr(k): v for k, v in rel}
        return {k: v for k, v in named.items() if not any(b in k for b in FUNCTION_BLIND)}

    steps = [k for k in ("loss", "ce", "lovasz", "boundary", "lr") if k in got and k in want]
    out = {k: _rel_steps(got[k], want[k]) for k in steps}
    out["params"] = leaves(got["params"], want["params"])
    out["batch_stats"] = leaves(got["batch_stats"], want["batch_stats"])
    return out


def worst(diff: dict) -> dict:
    """The largest value of each entry of `differences`."""
    return {
        k: float(max(v.values(), default=0.0) if isinstance(v, dict) else v.max())
        for k, v in diff.items()
    }


def peer_training_parity(network, scheduler, act, batches, workdir) -> dict:
    """CENet's trainer, the same trainer from weights perturbed by PERTURB, and our step,
    over `batches` from the trainer's random initialisation:
    {"ours": differences(ours, trainer), "noise": differences(perturbed, trainer)}."""
    import jax
    import jax.numpy as jnp

    from rangeformer_jax import losses, models
    from rangeformer_jax.models import convert

    pipeline_name = {"cenet": "res", "fidnet": "fid"}[network]
    run = lambda sub, perturb: run_cenet_trainer(
        workdir / sub, batches, pipeline_name, act, scheduler, perturb=perturb
    )
    (workdir / "a").mkdir(parents=True), (workdir / "b").mkdir()
    initial, records, trained = run("a", 0.0)
    _, records_p, trained_p = run("b", PERTURB)
    config = peer_config(network, scheduler)
    # the trainer's class weights are ours: 1 / (f_c + epsilon_w), 0 for the ignore class
    ours_w = losses.resolve_class_weights(config.loss.class_weights, L.SEMANTIC_KITTI.num_classes)
    np.testing.assert_allclose(ours_w, records["class_weights"], rtol=1e-6)
    model = models.build(config.model)
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, 8, 8, 6))))
    variables, report = convert.convert_peer(initial, shapes, strict=True)
    assert not report.mismatched and not report.missing
    ours = our_records(*run_ours(config, variables, batches))
    final = lambda rec, net: trainer_final(rec, net, shapes)
    return compared(ours, final(records, trained), final(records_p, trained_p))


def compared(ours: dict, theirs: dict, theirs_perturbed: dict) -> dict:
    """{"ours": ours against theirs, "noise": theirs from a perturbed start against theirs,
    "step_s": each side's median time per step}."""
    return {
        "ours": differences(ours, theirs),
        "noise": differences(theirs_perturbed, theirs),
        # the first step of each includes compiling (ours) or allocator warm-up (torch)
        "step_s": {"ours": float(np.median(ours["step_s"][1:])),
                   "trainer": float(np.median(theirs["step_s"][1:]))},
    }  # fmt: skip


# Relative size of the perturbation that measures the trainer's own sensitivity. Two float32
# implementations differ by rounding in every operation of every step, not once at the
# start: after one step ours and the trainer's weights differ by up to 1e-4 relative on
# tensors whose gradient is mostly cancellation (BatchNorm shifts followed by BatchNorm),
# by 1e-7 elsewhere. A one-time change of 1e-6 is of that order, not larger.
PERTURB = 1e-6
# Ours may differ from the trainer by the tolerance or by this many times what a rounding-
# level change of the trainer's own start does, whichever is larger.
NOISE_FACTOR = 10.0
# lr: the schedules are float32 functions of the step (OneCycle's cosines: 2e-6 relative)
TOLERANCE = {"loss": 1e-4, "ce": 1e-4, "lovasz": 1e-4, "boundary": 1e-4, "lr": 1e-5,
             "params": 1e-3, "batch_stats": 1e-3}  # fmt: skip


def assert_within(diff: dict, noise: dict) -> None:
    """Every step and tensor of `diff` within TOLERANCE or NOISE_FACTOR x `noise`."""
    for k, tol in TOLERANCE.items():
        if k not in diff:
            continue
        got, floor = diff[k], noise[k]
        if isinstance(got, dict):
            bad = {
                n: (v, floor[n]) for n, v in got.items() if v > max(tol, NOISE_FACTOR * floor[n])
            }
        else:
            limit = np.maximum(tol, NOISE_FACTOR * floor)
            bad = {int(i): (got[i], floor[i]) for i in np.flatnonzero(got > limit)}
        assert not bad, (k, dict(list(bad.items())[:5]))


# ------------------------------------------------------------------ RangeFormer vs SegFormer


def segformer_config(network_variant: str = "test"):
    """configs/kitti.py's recipe (AdamW, OneCycle with beta1 cycled, clipping) for our
    encoder + semantic head at float32, without dropout or drop path (HF's SegFormer of the
    same configuration has them off too), LayerNorm eps 1e-5 as HF's, and the loss the
    SegFormer comparison can share: weighted CE + 1.5 Lovász on the main head."""
    from configs import kitti

    c = kitti.get_config(network_variant)
    c.model.dtype, c.model.remat = "float32", False
    c.model.overrides = {"drop_path_rate": 0.0, "head_dropout": 0.0, "block_epsilon": 1e-5}
    c.optim.batch_size, c.mesh.data = BATCH, 1
    c.loss.dice_weight, c.loss.boundary_weight = 0.0, 0.0
    c.loss.head_weights = (1.0,)
    return c


def _segformer(config, seed: int, perturb: float):
    """Hugging Face's SegformerForSemanticSegmentation with our variant's configuration
    (convert.segformer_config_kwargs), dropout and drop path 0, in train mode."""
    import torch
    from transformers import SegformerConfig, SegformerForSemanticSegmentation

    from rangeformer_jax.models import convert

    kw = convert.segformer_config_kwargs(config.model.variant, L.SEMANTIC_KITTI.num_classes)
    zero = dict(hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0,
                classifier_dropout_prob=0.0, drop_path_rate=0.0)  # fmt: skip
    torch.manual_seed(seed)
    net = SegformerForSemanticSegmentation(SegformerConfig(**kw, **zero)).train()
    initial = {k: v.detach().clone() for k, v in net.state_dict().items()}
    if perturb:
        g = torch.Generator().manual_seed(seed + 1)
        with torch.no_grad():
            for w in net.parameters():
                w.mul_(1 + perturb * torch.randn(w.shape, generator=g))
    return net, initial


def run_segformer(config, feats, batches, seed=0, perturb=0.0):
    """The recipe in PyTorch: AdamW (weight decay on tensors of 2+ dimensions, as our
    optimizer's mask), OneCycleLR with its momentum cycling, clip_grad_norm_, weighted
    cross-entropy (ignore class 0) + 1.5 x Berman's Lovász-softmax (CENet's copy of it)."""
    torch = _torch()
    lovasz = load_reference("Lovasz_Softmax.py", "_peer_lovasz").Lovasz_softmax(ignore=0)
    net, initial = _segformer(config, seed, perturb)
    o, s = config.optim, config.schedule
    named = list(net.named_parameters())
    groups = [
        {"params": [p for _, p in named if p.ndim > 1], "weight_decay": o.weight_decay},
        {"params": [p for _, p in named if p.ndim <= 1], "weight_decay": 0.0},
    ]
    opt = torch.optim.AdamW(groups, lr=o.learning_rate, betas=(o.b1, o.b2), eps=1e-8)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=o.learning_rate, total_steps=STEPS, pct_start=s.pct_start,
        div_factor=s.div_factor, final_div_factor=s.final_div_factor,
        base_momentum=s.base_momentum, max_momentum=s.max_momentum,
    )  # fmt: skip
    from rangeformer_jax import losses

    num_classes = L.SEMANTIC_KITTI.num_classes
    weights = torch.from_numpy(losses.resolve_class_weights(config.loss.class_weights, num_classes))
    rec = {"loss": [], "ce": [], "lovasz": [], "lr": [], "step_s": []}
    for f, b in zip(feats, batches, strict=True):
        t0 = time.perf_counter()
        x = torch.from_numpy(np.ascontiguousarray(f.transpose(0, 3, 1, 2)))
        y = torch.from_numpy(b["label"].astype(np.int64))
        logits = net(pixel_values=x).logits
        ce = torch.nn.functional.cross_entropy(logits, y, weight=weights, ignore_index=0)
        lv = lovasz(torch.softmax(logits, dim=1), y)
        loss = config.loss.ce_weight * ce + config.loss.lovasz_weight * lv
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), o.grad_clip)
        rec["lr"].append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
        rec["step_s"].append(time.perf_counter() - t0)
        rec["loss"].append(float(loss.detach()))
        rec["ce"].append([float(ce.detach())])
        rec["lovasz"].append([float(lv.detach())])
    return initial, {k: np.asarray(v) for k, v in rec.items()}, net


class FeaturesOnly:
    """Our RangeFormer as the train step applies it, but through
    ``RangeFormer.forward_features``: the encoder + semantic head on already embedded
    input (REM bypassed, as HF's SegFormer has none), so the comparison runs
    ``train.train_step`` itself."""

    def __init__(self, model):
        self.model = model

    def apply(self, variables, x, **kwargs):
        from rangeformer_jax.models.rangeformer import RangeFormer

        return self.model.apply(variables, x, method=RangeFormer.forward_features, **kwargs)


def segformer_training_parity(batches) -> dict:
    """HF's SegFormer trained by the recipe in PyTorch, the same from weights changed by
    PERTURB, and ours from HF's initialisation (convert.convert_segformer), on the REM
    features of `batches` (our REM at its initialisation, fixed: the input both see)."""
    import jax
    import jax.numpy as jnp

    from rangeformer_jax import models
    from rangeformer_jax.models import convert

    config = segformer_config()
    model = models.build(config.model)
    x0 = jnp.asarray(batches[0]["range_image"])
    # (jitted: op by op, the init forward takes three times as long on a CPU)
    target = models.init_variables(model, jax.random.key(0), jax.random.key(1), x0.shape)
    target = jax.device_get(target)
    rem = jax.jit(lambda v, x: model.apply(v, x, False, method=lambda m, x, t: m.rem(x, t)))
    feats = [np.asarray(rem(target, b["range_image"])) for b in batches]

    def ours_layout(state_dict):
        v, rep = convert.convert_segformer(dict(state_dict), target, strict=True)
        assert not rep.mismatched and not rep.unexpected
        return v

    initial, records, trained = run_segformer(config, feats, batches)
    _, records_p, trained_p = run_segformer(config, feats, batches, perturb=PERTURB)
    embedded = [
        {"range_image": f, "label": b["label"]} for f, b in zip(feats, batches, strict=True)
    ]
    ours = our_records(*run_ours(config, ours_layout(initial), embedded, model=FeaturesOnly(model)))
    final = lambda rec, net: {**rec, **ours_layout(net.state_dict())}
    return compared(ours, final(records, trained), final(records_p, trained_p))


NETWORKS = {"cenet": ("consine", "Hardswish"), "fidnet": ("decay", "LeakyReLU")}
# RangeFormer's encoder + semantic head against Hugging Face's SegFormer, by our recipe
SEGFORMER = "rangeformer"
# configs/kitti_rangenet.py and kitti_salsanext.py against lidar-bonnetal's and SalsaNext's
# trainers (benchmarks/classics_parity.py): name -> row label
CLASSIC_RECIPES = {
    "rangenet": "rangenet:squeezeseg vs lidar-bonnetal's trainer",
    "salsanext": "salsanext vs SalsaNext's trainer (+ Lovász)",
}


def main(argv=None) -> int:
    import tempfile

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--networks", default=",".join([*NETWORKS, SEGFORMER, *CLASSIC_RECIPES]))
    p.add_argument("--json", default="", help="also write the results here")
    a = p.parse_args(argv)
    root = common.kitti_root()
    if not root.is_dir() or not PEERS.is_dir():
        raise SystemExit(f"needs {common.shown(root)} and {common.shown(PEERS)}")
    batches = real_batches(root)
    print(f"{STEPS} steps, batch {BATCH}, 32x32 crops of the shared scans, float32, CPU")
    print(
        "| network | schedule | worst loss | worst term | worst param | worst BN stat "
        "| trainer itself (loss, param) | ours ms/step | trainer ms/step |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    rows, notes = {}, []
    for net in a.networks.split(","):
        if net == SEGFORMER:
            r, scheduler = segformer_training_parity(batches), "onecycle"
            label = "rangeformer:test vs HF SegFormer (AdamW)"
        elif net in CLASSIC_RECIPES:
            try:
                from benchmarks import classics_parity
            except ModuleNotFoundError:
                import classics_parity
            scheduler, label = "warmupLR", CLASSIC_RECIPES[net]
            with tempfile.TemporaryDirectory() as tmp:
                r = classics_parity.recipe_training_parity(net, batches, tmp)
            w = r["class_weights"]
            same = "equal" if np.array_equal(w["ours"], w["trainer"]) else "DIFFER"
            notes.append(f"{net}: class weights {same} to the trainer's (float32, bit for bit)")
        else:
            scheduler, act = NETWORKS[net]
            label = f"{net} ({act})"
            with tempfile.TemporaryDirectory() as tmp:
                r = peer_training_parity(net, scheduler, act, batches, pathlib.Path(tmp))
        w, n = worst(r["ours"]), worst(r["noise"])
        term = max(w[k] for k in ("ce", "lovasz", "boundary") if k in w)
        bn = f"{w['batch_stats']:.1e}" if r["ours"]["batch_stats"] else "no BatchNorm"
        print(
            f"| {label} | {scheduler} | {w['loss']:.1e} | {term:.1e} | "
            f"{w['params']:.1e} | {bn} | {n['loss']:.1e}, "
            f"{n['params']:.1e} | {1e3 * r['step_s']['ours']:.0f} | "
            f"{1e3 * r['step_s']['trainer']:.0f} |",
            flush=True,
        )
        rows[net] = {"ours": w, "noise": n, "step_s": r["step_s"]}
    if notes:
        print("\n" + "\n".join(notes))
    if a.json:
        pathlib.Path(a.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
