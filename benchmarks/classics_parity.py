"""RangeNet++ (DarkNet21 / 53), SqueezeSeg / V2 and SalsaNext (models/rangenet.py,
squeezeseg.py, salsanext.py) against their originals, loaded unmodified from
../shared/reference/peers/lidar_bonnetal/train and ../shared/reference/peers/salsanext/train.

    python benchmarks/classics_parity.py      # every network (16x128 crops), two released

Their code finds its files through ``import __init__ as booger`` and
``imp.load_source(booger.TRAIN_PATH + ...)`` (TRAIN_PATH "../../", relative to the
directory it is started from): while :func:`reference_code` lasts, ``__init__`` is served
as a module whose TRAIN_PATH is the reference tree, which is also first on ``sys.path``
(for their ``tasks.semantic...`` imports); afterwards every module it imported is gone
again (both trees have a ``tasks`` package). Nothing of theirs is modified.

The inputs: the shared real scans projected at 64x2048 (their arch configs' img_prop;
our projection equals their LaserScan's, tests/test_released.py), normalised with their
arch configs' img_means / img_stds (``datasets.NORMALIZATIONS["rangenet"]``), cropped to
rows 16-47 (the band around the horizon) and 256 columns ahead of the car. Their
networks are built from their arch configs with random weights, then BatchNorm
calibrated on those inputs (:func:`calibrate_batchnorm`) so that eval-mode BatchNorm is not
the identity.

Their trainers (:func:`recipe_training_parity`, run by benchmarks/training_parity.py):
lidar-bonnetal's and SalsaNext's ``trainer.py`` against our train step with
configs/kitti_rangenet.py / kitti_salsanext.py, as training_parity runs CENet's.
"""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import io
import pathlib
import sys
import types
import warnings

import numpy as np
import yaml

try:
    from benchmarks import common, released_parity, training_parity
except ModuleNotFoundError:  # run as `python benchmarks/classics_parity.py`
    import common
    import released_parity
    import training_parity

REFERENCE = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "reference"
TREES = {
    "lidar_bonnetal": REFERENCE / "peers" / "lidar_bonnetal" / "train",
    "salsanext": REFERENCE / "peers" / "salsanext" / "train",
}
ARCH_DIR = TREES["lidar_bonnetal"] / "tasks" / "semantic" / "config" / "arch"
K = 20
# the names their imp.load_source calls register
_IMP_LOADED = {"bboneModule", "decoderModule", "parserModule"}
ROWS, COLS = slice(16, 48), slice(896, 1152)  # 32 x 256, the horizon band ahead


def _torch():
    import torch

    return torch


@contextlib.contextmanager
def reference_code(tree: str):
    """`load(relative_path, module_name)` of the reference tree `tree` ("lidar_bonnetal" or
    "salsanext") with their booger / sys.path conventions served (module docstring)."""
    root = TREES[tree]
    if not root.is_dir():
        raise FileNotFoundError(f"reference tree {common.shown(root)} not found")
    before = set(sys.modules)
    sys.path.insert(0, str(root))

    def load(relative: str, module_name: str):
        spec = importlib.util.spec_from_file_location(module_name, root / relative)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    booger = types.ModuleType("__init__")
    booger.TRAIN_PATH = str(root)
    with training_parity.served_modules() as serve:
        serve("__init__", booger)
        try:
            yield load
        finally:
            sys.path.remove(str(root))
            for name in set(sys.modules) - before:
                file = str(getattr(sys.modules[name], "__file__", None) or "")
                if file.startswith(str(root)) or name in _IMP_LOADED:
                    sys.modules.pop(name, None)


def arch_config(name: str, size: tuple[int, int] | None = None, **dropout) -> dict:
    """lidar-bonnetal's config/arch/NAME.yaml (darknet21, darknet53, squeezeseg,
    squeezesegV2, ..._crf); ``dropout=0`` zeroes every dropout rate (train-mode parity);
    `size` (H, W) replaces img_prop (the size of the stub pass its Segmentator makes)."""
    arch = yaml.safe_load((ARCH_DIR / f"{name}.yaml").read_text())
    if size is not None:
        arch["dataset"]["sensor"]["img_prop"] = {"height": size[0], "width": size[1]}
    if "dropout" in dropout:
        for part in ("backbone", "decoder", "head"):
            arch[part]["dropout"] = dropout["dropout"]
    return arch


def segmentator(arch: dict, nclasses: int = K, seed: int = 0, path=None):
    """Their ``Segmentator`` (backbone + decoder + head [+ CRF]) built from `arch`, quietly
    (it prints its parameter counts); `path`: a model directory it loads."""
    torch = _torch()
    with reference_code("lidar_bonnetal") as load, contextlib.redirect_stdout(io.StringIO()):
        module = load("tasks/semantic/modules/segmentator.py", "_peer_segmentator")
        torch.manual_seed(seed)
        return module.Segmentator(copy.deepcopy(arch), nclasses, path)


def salsanext(nclasses: int = K, seed: int = 0):
    """Their ``SalsaNext`` network (tasks/semantic/modules/SalsaNext.py)."""
    torch = _torch()
    with reference_code("salsanext") as load:
        module = load("tasks/semantic/modules/SalsaNext.py", "_peer_salsanext")
        torch.manual_seed(seed)
        return module.SalsaNext(nclasses)


def calibrate_batchnorm(model, inputs, seed: int) -> None:
    """Random BatchNorm affines and running statistics of the network's own batch
    statistics on `inputs` (benchmarks/released_parity.py's recipe), restoring each
    layer's momentum; `inputs` are torch-ready arrays (or (x, mask) pairs)."""
    torch = _torch()
    g = torch.Generator().manual_seed(seed + 1)
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    momenta = [m.momentum for m in bns]
    with torch.no_grad():
        for m in bns:
            m.weight.uniform_(0.5, 1.5, generator=g)
            m.bias.normal_(0.0, 0.2, generator=g)
            m.reset_running_stats()
            m.momentum = None
        model.train()
        for x in inputs:
            args = x if isinstance(x, tuple) else (x,)
            model(*[torch.from_numpy(np.ascontiguousarray(a)) for a in args])
        model.eval()
        for m, mom in zip(bns, momenta, strict=True):
            m.momentum = mom


def sharpen_head(net, args, spread: float = 2.0) -> None:
    """Zero the last conv's bias (their ``head.1`` / SalsaNext's ``logits``) and scale its
    weight so that the eval-mode logits on `args` vary across pixels with standard
    deviation `spread`: random weights leave them near constant (a near-uniform softmax,
    every pixel the same class), and the comparison would show little."""
    torch = _torch()
    conv = net.logits if hasattr(net, "logits") else net.head[1]
    seen = {}
    hook = conv.register_forward_hook(lambda _m, _i, out: seen.__setitem__("y", out))
    net.eval()
    with torch.no_grad():
        conv.bias.zero_()  # a class offset alone would pick one class everywhere
        net(*args)
        hook.remove()
        y = seen["y"]
        conv.weight.mul_(spread / float((y - y.mean((0, 2, 3), keepdim=True)).std()))


def randomize_crf(net, seed: int) -> None:
    """Random compatibilities of their CRF (``compat_conv``: N(0, 0.1^2) weights, zero bias):
    its initial xyz_coef (1 - I) gives every class but a pixel's agreed one the same
    message, and so exact ties of the argmax between them; a trained CRF has none."""
    torch = _torch()
    if getattr(net, "CRF", None) is None:
        return
    g = torch.Generator().manual_seed(seed + 2)
    with torch.no_grad():
        w = net.CRF.compat_conv.weight
        w.copy_(0.1 * torch.randn(w.shape, generator=g))
        net.CRF.compat_conv.bias.zero_()


def real_crops(kitti_root, height: int = 64, width: int = 2048) -> np.ndarray:
    """[3, 32, 256, 6] crops of the shared scans, ours (x, y, z, depth, intensity,
    existence), normalised with the arch configs' statistics (module docstring)."""
    from rangeformer_jax.data import datasets, pipeline, projection

    mean, std = datasets.NORMALIZATIONS["rangenet"]
    out = []
    files = sorted((pathlib.Path(kitti_root) / "sequences" / "00" / "velodyne").glob("*.bin"))
    for f in files:
        points = np.fromfile(f, np.float32).reshape(-1, 4)
        image = projection.rasterize(points, height, width, 3.0, -25.0).image
        out.append(pipeline.normalize(image, mean, std)[ROWS, COLS])
    return np.stack(out)


def peer_input(x: np.ndarray) -> np.ndarray:
    """Ours [B, H, W, 6] -> theirs [B, 5, H, W] (range, x, y, z, remission)."""
    from rangeformer_jax.models import fidnet

    return np.ascontiguousarray(x[..., list(fidnet.PEER_CHANNELS)].transpose(0, 3, 1, 2))


def original(name: str, x: np.ndarray, seed: int = 0):
    """Their network `name` (an arch config's name, e.g. darknet53 / squeezesegV2_crf, or
    "salsanext") with random weights, the CRF's compatibilities random, BatchNorm
    calibrated on the crops `x` [B, H, W, 6], the head sharpened, every dropout 0."""
    torch = _torch()
    if name == "salsanext":
        net = salsanext(K, seed)
    else:
        net = segmentator(arch_config(name, x.shape[1:3], dropout=0.0), K, seed)
    for m in net.modules():
        if isinstance(m, torch.nn.Dropout2d):
            m.p = 0.0
    randomize_crf(net, seed)
    args = their_args(name, x)
    calibrate_batchnorm(net, [tuple(a.numpy() for a in args)], seed)
    sharpen_head(net, args)
    return net


def their_args(name: str, x: np.ndarray) -> list:
    """Their forward's arguments for our crops: the 5-channel input (and the CRF's mask)."""
    torch = _torch()
    args = [torch.from_numpy(peer_input(x))]
    if name.endswith("crf"):
        args.append(torch.from_numpy(np.ascontiguousarray(x[..., 5] > 0.5)))
    return args


# ----------------------------------------------------------------- released models
LABELS_YAML = TREES["lidar_bonnetal"] / "tasks" / "semantic" / "config" / "labels"
SEQUENCE = "00"


def _data_cfg() -> dict:
    """Their semantic-kitti.yaml with the shared sequence as train and valid split."""
    d = yaml.safe_load((LABELS_YAML / "semantic-kitti.yaml").read_text())
    d["split"] = {"train": [int(SEQUENCE)], "valid": [int(SEQUENCE)], "test": []}
    return d


def released_arch(base: str, width: int = 256, knn: bool = True) -> dict:
    """An arch_cfg.yaml: lidar-bonnetal's `base` (for SalsaNext: darknet53's sensor, post and
    train sections, as its released arch_cfg.yaml has them) at 64 x `width`, kNN on."""
    arch = arch_config(base, (64, width))
    arch["post"]["KNN"]["use"] = knn
    arch["train"]["workers"] = 0
    return arch


def real_peer_inputs(kitti_root, width: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(x [1, 5, 64, W], mask [1, 64, W])] of the shared scans as their parser feeds them."""
    from rangeformer_jax.data import datasets, pipeline, projection

    mean, std = datasets.NORMALIZATIONS["rangenet"]
    out = []
    files = sorted((pathlib.Path(kitti_root) / "sequences" / SEQUENCE / "velodyne").glob("*.bin"))
    for f in files:
        points = np.fromfile(f, np.float32).reshape(-1, 4)
        image = pipeline.normalize(
            projection.rasterize(points, 64, width, 3.0, -25.0).image, mean, std
        )[None]
        out.append((peer_input(image), np.ascontiguousarray(image[..., 5] > 0.5)))
    return out


def write_bonnetal_dir(base: str, modeldir, kitti_root, seed: int = 0, width: int = 256):
    """MODELDIR as lidar-bonnetal releases a model: its Segmentator's ``save_checkpoint``
    (random weights, BatchNorm calibrated on the shared scans) with arch_cfg.yaml and
    data_cfg.yaml beside."""
    torch = _torch()
    modeldir = pathlib.Path(modeldir)
    modeldir.mkdir(parents=True, exist_ok=True)
    arch = released_arch(base, width)
    net = segmentator(arch, K, seed)
    inputs = real_peer_inputs(kitti_root, width)
    randomize_crf(net, seed)
    inputs = inputs[:1]  # calibration and sharpening on the first scan
    calibrate_batchnorm(net, inputs if net.CRF is not None else [x for x, _ in inputs], seed)
    args = [torch.from_numpy(a) for a in inputs[0]][: 2 if net.CRF is not None else 1]
    sharpen_head(net, args)
    net.save_checkpoint(str(modeldir))
    (modeldir / "arch_cfg.yaml").write_text(yaml.safe_dump(arch))
    (modeldir / "data_cfg.yaml").write_text(yaml.safe_dump(_data_cfg()))
    return modeldir


def write_salsanext_dir(modeldir, kitti_root, seed: int = 0, width: int = 256):
    """MODELDIR as SalsaNext releases a model: ``SalsaNext`` holding what its trainer's
    ``save_checkpoint`` writes (``{"epoch", "state_dict" (of its DataParallel), "optimizer",
    "info", "scheduler"}``, numpy scalars in ``info``), arch_cfg.yaml and data_cfg.yaml."""
    torch = _torch()
    modeldir = pathlib.Path(modeldir)
    modeldir.mkdir(parents=True, exist_ok=True)
    net = salsanext(K, seed)
    inputs = [x for x, _ in real_peer_inputs(kitti_root, width)][:1]
    calibrate_batchnorm(net, inputs, seed)
    sharpen_head(net, [torch.from_numpy(inputs[0])])
    model = torch.nn.DataParallel(net)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
    state = {
        "epoch": 7,
        "state_dict": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "info": {
            "train_loss": 0.5,
            "best_val_iou": np.float64(0.125),
            "valid_acc": np.float32(0.5),
        },
        "scheduler": {"last_epoch": 7},
    }
    torch.save(state, str(modeldir / "SalsaNext"))
    (modeldir / "arch_cfg.yaml").write_text(yaml.safe_dump(released_arch("darknet53", width)))
    (modeldir / "data_cfg.yaml").write_text(yaml.safe_dump(_data_cfg()))
    return modeldir


def _laserscan(load, first_point_fix: bool):
    """Their common/laserscan.py, seeing numpy with the `np.float` alias SemLaserScan names
    (numpy 1.24 removed it). Its ``proj_mask`` is ``proj_idx > 0``: the pixel won by the
    scan's first point counts as empty, and their parser zeroes it in the network's input
    (ours tests ``>= 0``); `first_point_fix` recomputes it as ``>= 0``."""
    return released_parity.peer_laserscan(
        load("common/laserscan.py", "common.laserscan"), first_point_fix
    )


def run_user(tree: str, modeldir, kitti_root, logdir, first_point_fix: bool = True) -> dict:
    """Their user.py (lidar-bonnetal's or SalsaNext's ``User``, unmodified) on the valid
    split: {scan name: per-point raw label ids}. torchvision (which they import, and use
    for nothing inference runs) and SalsaNext's missing SalsaNextUncertainty module are
    stood in by empty modules; torch.load runs under our numpy allow-list."""
    torch = _torch()
    from rangeformer_jax import pretrained

    modeldir, logdir = pathlib.Path(modeldir), pathlib.Path(logdir)
    arch = yaml.safe_load((modeldir / "arch_cfg.yaml").read_text())
    data = yaml.safe_load((modeldir / "data_cfg.yaml").read_text())
    (logdir / "sequences" / SEQUENCE / "predictions").mkdir(parents=True, exist_ok=True)
    quiet = contextlib.redirect_stdout(io.StringIO())
    allow = torch.serialization.safe_globals(pretrained.numpy_allow_list())
    with reference_code(tree) as load, training_parity.served_modules() as serve, quiet, allow:
        try:
            import torchvision  # noqa: F401
        except ImportError:
            tv = types.ModuleType("torchvision")
            tv.transforms = types.ModuleType("torchvision.transforms")
            serve("torchvision", tv)
            serve("torchvision.transforms", tv.transforms)
        if tree == "salsanext":
            serve("tasks.semantic.modules.SalsaNextUncertainty",
                  types.ModuleType("SalsaNextUncertainty"))  # fmt: skip
        serve("common.laserscan", _laserscan(load, first_point_fix))
        user_module = load("tasks/semantic/modules/user.py", f"_peer_user_{tree}")
        if tree == "salsanext":
            user = user_module.User(arch, data, str(kitti_root), str(logdir), str(modeldir),
                                    "valid", False)  # fmt: skip
            user.infer()
        else:
            user = user_module.User(arch, data, str(kitti_root), str(logdir), str(modeldir))
            user.infer_subset(loader=user.parser.get_valid_set(),
                              to_orig_fn=user.parser.to_original)  # fmt: skip
    files = sorted((logdir / "sequences" / SEQUENCE / "predictions").glob("*.label"))
    return {f.stem: np.fromfile(f, np.int32).astype(np.uint32) & 0xFFFF for f in files}


def run_ours(preset: str, modeldir, kitti_root, workdir) -> dict:
    """--mode=import of MODELDIR, then --mode=predict with the config the import wrote:
    {scan name: per-point raw label ids}."""
    from configs import released as released_configs
    from rangeformer_jax import checkpoint, predict, released

    workdir = pathlib.Path(workdir)
    config = released_configs.get_config(f"{preset},sample=True")
    config.data.root = str(kitti_root)
    config.train.progress_bar = False
    out = workdir / "predict"
    with contextlib.redirect_stdout(io.StringIO()):
        released.import_checkpoint(config, modeldir, workdir)
        failures = predict.predict_workdir(checkpoint.load_config(workdir), workdir, out)
    assert not failures, failures
    files = sorted((out / "sequences" / SEQUENCE / "predictions").glob("*.label"))
    return {f.stem: np.fromfile(f, np.uint32) & 0xFFFF for f in files}


# name -> (our module name, variant, overrides)
NETWORKS = {
    "darknet21": ("rangenet", "darknet21", {}),
    "darknet53": ("rangenet", "darknet53", {}),
    "squeezeseg": ("squeezeseg", "squeezeseg", {}),
    "squeezesegV2": ("squeezeseg", "squeezesegV2", {}),
    "squeezesegV2_crf": ("squeezeseg", "squeezesegV2", {"crf": True}),
    "salsanext": ("salsanext", "base", {}),
}


def forward_parity(name: str, kitti_root) -> dict:
    """Max |probabilities| between ours (float32) and theirs (float64) on 2 x 16 x 128
    crops of the shared scans, eval and train mode (the tests' comparison, ours in float32)."""
    import importlib

    import jax
    import jax.numpy as jnp

    from rangeformer_jax.models import convert

    torch = _torch()
    x = real_crops(kitti_root)[:2, 8:24, 64:192]
    net = original(name, x).double()
    module, variant, overrides = NETWORKS[name]
    drop = {"dropout": 0.0} if module == "salsanext" else {"dropout": 0.0, "head_dropout": 0.0}
    model = importlib.import_module(f"rangeformer_jax.models.{module}").get_model(
        variant, K, peer_input=True, **overrides, **drop
    )
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros(x.shape)))
    variables, _ = convert.convert_classic(net.state_dict(), shapes, strict=True)
    args = [a.double() if a.is_floating_point() else a for a in their_args(name, x)]
    out = {}
    for train in (False, True):
        net.train(train)
        with torch.no_grad():
            want = net(*args).numpy().transpose(0, 2, 3, 1)
        mutable = ["batch_stats"] if train else False
        fwd = jax.jit(lambda v, x, t=train, m=mutable: model.apply(v, x, train=t, mutable=m))
        got = fwd(variables, x)
        logits = (got[0] if train else got)["logits"]
        out["train" if train else "eval"] = float(np.abs(jax.nn.softmax(logits, -1) - want).max())
    return out


# ----------------------------------------------------------------- their trainers
# The recipe each trainer runs: lidar-bonnetal's (one trainer for DarkNet21 / 53 and
# SqueezeSeg / V2: the network comes from the arch config) and SalsaNext's.
RECIPE_TREES = {"rangenet": "lidar_bonnetal", "salsanext": "salsanext"}
# The arch config lidar-bonnetal's trainer runs by default: its recipe is the same code for
# every arch config (their numbers: tests/test_classics.py), so the network with the
# cheapest compile (no BatchNorm; SalsaNext's recipe runs its BatchNorms).
BONNETAL_ARCH = "squeezeseg"


def _label_config() -> dict:
    """Their semantic-kitti.yaml (content, learning map, ignore), as the trainers read it."""
    return yaml.safe_load((LABELS_YAML / "semantic-kitti.yaml").read_text())


@contextlib.contextmanager
def trainer_class(tree: str):
    """Their ``trainer.Trainer`` (lidar-bonnetal's or SalsaNext's, unmodified), its imports
    served from the reference tree while the context lasts. What it needs and the tree
    does not hold or this machine cannot run is stood in by the smallest object with the
    interface it uses: TensorBoard's logger (TensorFlow), the SyncBN converter,
    torchvision, the average meter (training_parity's, which keeps each value) and the
    dataset parser (training_parity's: class count, label map, batches per epoch), the
    last through an ``imp`` whose ``load_source`` returns it for their parser's path and
    loads every other file (backbones, decoders) as ``imp`` does."""
    import imp as real_imp

    m = training_parity._module
    parser = m("parserModule", Parser=training_parity._Parser)
    imp = m("imp", load_source=lambda name, path, *a: (
        parser if name == "parserModule" else real_imp.load_source(name, path, *a)))  # fmt: skip
    with reference_code(tree) as load, training_parity.served_modules() as serve:
        served = {
            "imp": imp,
            "common.logger": m("common.logger", Logger=lambda *a, **k: None),
            "common.avgmeter": m("common.avgmeter", AverageMeter=training_parity._Meter),
            "common.sync_batchnorm": m("common.sync_batchnorm"),
            "common.sync_batchnorm.batchnorm": m("bn", convert_model=lambda model: model),
        }
        try:
            import torchvision  # noqa: F401
        except ImportError:
            served["torchvision"] = m("torchvision")
            served["torchvision.transforms"] = served["torchvision"].transforms = m("tvt")
        for name, module in served.items():
            serve(name, module)
        yield load("tasks/semantic/modules/trainer.py", f"_peer_trainer_{tree}").Trainer


def trainer_arch(network: str, lr_scale: float, name: str = BONNETAL_ARCH) -> dict:
    """The arch config their trainer runs: lidar-bonnetal's NAME.yaml at the crops' size
    (its stub pass), or for SalsaNext darknet53.yaml's sensor with the train section of
    configs/kitti_salsanext.py (SalsaNext's own arch config is not among the reference
    files). Changed: every dropout 0 (torch's dropout masks cannot be reproduced), the
    batch, the learning rate x `lr_scale`, and what only logs."""
    from configs import kitti_salsanext

    size = (training_parity.ROWS.stop - training_parity.ROWS.start, 32)
    if network == "salsanext":
        arch = arch_config("darknet53", size)
        c = kitti_salsanext.get_config()
        o, s = c.optim, c.schedule
        arch["train"].update(lr=o.learning_rate, batch_size=o.batch_size, momentum=o.momentum,
                             w_decay=o.weight_decay, wup_epochs=s.warmup_epochs,
                             lr_decay=s.lr_decay)  # fmt: skip
    else:
        arch = arch_config(name, size, dropout=0.0)
    t = arch["train"]
    t["lr"] *= lr_scale
    t.update(batch_size=training_parity.BATCH, max_epochs=1, workers=0, show_scans=False,
             save_scans=False, report_batch=training_parity.STEPS)  # fmt: skip
    return arch


def run_trainer(network, workdir, batches, lr_scale, arch=BONNETAL_ARCH, seed=0, perturb=0.0):
    """Their Trainer's ``train_epoch`` on `batches` (float32, CPU): (initial state_dict,
    per-step records, trained model). `perturb` as training_parity.run_cenet_trainer's."""
    torch = _torch()
    tp = training_parity
    quiet = contextlib.redirect_stdout(io.StringIO())
    with trainer_class(RECIPE_TREES[network]) as Trainer, quiet, warnings.catch_warnings():
        # torch's check of the scheduler's call order cannot see through recording_step
        warnings.filterwarnings("ignore", ".*optimizer.step()", UserWarning)
        torch.manual_seed(seed)
        arch_cfg = trainer_arch(network, lr_scale, arch)
        trainer = Trainer(arch_cfg, _label_config(), "", str(workdir))
        for module in trainer.model.modules():  # SalsaNext's rates are built in
            if isinstance(module, torch.nn.Dropout2d):
                module.p = 0.0
        initial = {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}
        if perturb:
            g = torch.Generator().manual_seed(seed + 1)
            with torch.no_grad():
                for p in trainer.model.parameters():
                    p.mul_(1 + perturb * torch.randn(p.shape, generator=g))
        ce = tp._Recorder(trainer.criterion)
        if network == "salsanext":
            trainer.ls = tp._Recorder(trainer.ls)
        lrs = tp.record_lrs(trainer.optimizer)
        loader = [
            (
                torch.from_numpy(np.ascontiguousarray(b["peer_input"])),
                torch.from_numpy(np.ascontiguousarray(b["range_image"][..., 5] > 0.5)),
                torch.from_numpy(b["label"].astype(np.int64)),
                *([None] * 12),
            )
            for b in batches
        ]
        tp._Meter.made.clear()
        trainer.train_epoch(
            train_loader=loader, model=trainer.model, criterion=ce,
            optimizer=trainer.optimizer, epoch=0,
            evaluator=sys.modules["tasks.semantic.modules.ioueval"].iouEval(K, "cpu", [0]),
            scheduler=trainer.scheduler, color_fn=None, report=tp.STEPS, show_scans=False,
        )  # fmt: skip
    # its own loss meter and per-batch timer (the meters its train_epoch makes, in order)
    if network == "salsanext":
        losses, timer = tp._Meter.made[0], trainer.batch_time_t
    else:
        timer, _, losses = tp._Meter.made[:3]
    records = {
        "loss": np.asarray(losses.history),
        "ce": np.asarray(ce.values)[:, None],
        "lr": np.asarray(lrs),
        "class_weights": trainer.loss_w.numpy(),
        "step_s": np.asarray(timer.history),
    }  # fmt: skip
    if network == "salsanext":
        records["lovasz"] = np.asarray(trainer.ls.values)[:, None]
    return initial, records, trainer.model


def recipe_config(network: str, lr_scale: float, arch: str = BONNETAL_ARCH):
    """configs/kitti_rangenet.py:ARCH (kitti_salsanext.py) as their trainer runs
    here: dropout 0, batch 2, the learning rate x `lr_scale`."""
    from configs import kitti_rangenet, kitti_salsanext

    if network == "salsanext":
        c = kitti_salsanext.get_config()
        drop = {"dropout": 0.0}
    else:
        c = kitti_rangenet.get_config(arch)
        drop = {"dropout": 0.0, "head_dropout": 0.0}
    c.model.overrides = {**c.model.overrides, **drop}
    c.optim.batch_size, c.mesh.data = training_parity.BATCH, 1
    c.optim.learning_rate *= lr_scale
    return c


def recipe_training_parity(network, batches, workdir, lr_scale=None, arch=BONNETAL_ARCH) -> dict:
    """Their trainer, the same from weights changed by training_parity.PERTURB, and our
    train step with the recipe's config from the trainer's initialisation
    (training_parity.compared), plus both sides' class weights ("class_weights")."""
    import jax
    import jax.numpy as jnp

    from rangeformer_jax import losses, models
    from rangeformer_jax.models import convert

    tp = training_parity
    lr_scale = tp.LR_SCALE if lr_scale is None else lr_scale
    workdir = pathlib.Path(workdir)
    (workdir / "a").mkdir(parents=True), (workdir / "b").mkdir()
    run = lambda sub, perturb: run_trainer(network, workdir / sub, batches, lr_scale, arch,
                                           perturb=perturb)  # fmt: skip
    initial, records, trained = run("a", 0.0)
    _, records_p, trained_p = run("b", tp.PERTURB)
    config = recipe_config(network, lr_scale, arch)
    model = models.build(config.model)
    x = jnp.zeros((1, *batches[0]["range_image"].shape[1:]))
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), x))

    def ours_layout(state_dict):
        v, rep = convert.convert_classic(dict(state_dict), shapes, strict=True)
        assert not rep.mismatched and not rep.unexpected and not rep.missing, rep
        return {"batch_stats": {}, **v}  # (SqueezeSeg has no BatchNorm)

    ours = tp.our_records(*tp.run_ours(config, ours_layout(initial), batches, model=model))
    final = lambda rec, net: {**rec, **ours_layout(net.state_dict())}
    out = tp.compared(ours, final(records, trained), final(records_p, trained_p))
    out["class_weights"] = {
        "ours": losses.resolve_class_weights(config.loss.class_weights, K),
        "trainer": records["class_weights"],
    }
    return out


def main(argv=None) -> int:
    import argparse
    import tempfile

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--networks", nargs="+", default=list(NETWORKS), choices=list(NETWORKS))
    p.add_argument("--released", nargs="*", default=["squeezesegV2_crf", "salsanext"])
    a = p.parse_args(argv)
    root = common.kitti_root()
    print("| network | max abs probabilities, eval | train |\n|---|---|---|")
    for name in a.networks:
        r = forward_parity(name, root)
        print(f"| {name} | {r['eval']:.1e} | {r['train']:.1e} |")
    print("\n| released model | points | differ |\n|---|---|---|")
    presets = {"squeezesegV2_crf": "squeezesegV2-crf", "salsanext": "salsanext"}
    for name in a.released:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = pathlib.Path(tmp)
            if name == "salsanext":
                md, tree = write_salsanext_dir(tmp / "model", root), "salsanext"
            else:
                md, tree = write_bonnetal_dir(name, tmp / "model", root), "lidar_bonnetal"
            theirs = run_user(tree, md, root, tmp / "theirs")
            ours = run_ours(presets.get(name, name), md, root, tmp / "workdir")
            r = released_parity.agreement(ours, theirs)
            print(f"| {name} | {r['points']} | {r['differ']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
