"""Every configuration key, declared once with its meaning (ml_collections).

    from rangeformer_jax import config as config_lib
    c = config_lib.get_config()            # the defaults below
    config_lib.validate_config(c)          # clear errors before anything is compiled

The files in `configs/` start from `get_config()` and override; nothing else declares a
key. Groups: data (input pipeline), model, loss, optim, schedule, train, eval, inference,
ckpt, mesh. Paper references: §4 "Implementation Details" for the training recipe, §3.2
for RangeAug / RangePost, §3.3 for STR, the appendix for the post-processing settings.

This module imports only ml_collections and numpy-level constants, so that config files
load instantly; `validate_config` imports the model registry when it runs.
"""

from __future__ import annotations

import difflib
import json

import ml_collections
from ml_collections import config_dict

from rangeformer_jax.data import augment, projection
from rangeformer_jax.data.labels import IGNORE_ID

GROUPS = (
    "data",
    "model",
    "loss",
    "optim",
    "schedule",
    "train",
    "eval",
    "inference",
    "ckpt",
    "mesh",
)


class ConfigError(ValueError):
    """A config value is missing, unknown, of the wrong type or inconsistent."""


def data_config() -> ml_collections.ConfigDict:
    """The `data` group (SemanticKITTI 64x2048 defaults)."""
    # Not type-safe: split keys take a split name or a sequence list, frame ranges a pair.
    c = ml_collections.ConfigDict(type_safe=False)
    # semantic_kitti | scribble_kitti | nuscenes | synthetic (rangeformer_jax/data/datasets.py)
    c.dataset = "semantic_kitti"
    # KITTI layout: the folder holding sequences/; nuScenes: the one holding <version>/ and
    # samples/. Synthetic with an empty root: WORKDIR/synthetic, generated on first use.
    c.root = ""
    c.version = "v1.0-trainval"  # nuScenes version folder (v1.0-trainval, v1.0-mini, ...)
    # KITTI: a split name (train / valid / test), one sequence or a list of sequences;
    # nuScenes: an official split name, "all", or a list of scene names.
    c.train_split = "train"
    c.val_split = "valid"
    # Optional [start, stop) frame-number ranges (KITTI layout). Typed placeholders, so
    # that --config.data.train_frames=(0,2) can set them.
    c.train_frames = config_dict.placeholder(tuple)
    c.val_frames = config_dict.placeholder(tuple)
    c.synthetic_scans = (40, 4)  # (train, val) scans of a generated synthetic dataset
    # Range image (paper Eq. 1): H x W and the vertical field of view in degrees.
    c.height = 64
    c.width = 2048
    c.fov_up, c.fov_down = projection.KITTI_FOV
    # A sensor preset (data/sensors.py: kitti, hdl64e, hdl32e, vlp16, vlp32c, os1-64,
    # os1-128) sets fov_up / fov_down and the raw intensity scale of point files; "": none.
    c.sensor = ""
    # How rows are placed: "elevation" (Eq. 1 within fov_up / fov_down), "ring" (the
    # point's beam index, ring r in row height-1-r: one row per beam, nothing clamped;
    # needs files that hold a ring, such as nuScenes', and height = the beam count), or
    # "dataset": the registry's choice for data.dataset (data/datasets.py; nuScenes: ring).
    c.rows = "dataset"
    # STR (paper §3.3): Z azimuth views; training sees one random view of W/Z columns,
    # evaluation stacks all Z. 1 = off.
    c.str_views = 1
    c.n_max = 160000  # evaluation padding of the per-point arrays (>= the largest scan)
    c.augment = True  # CommonAug + RangeAug (paper §3.2) on training records
    c.common_aug_probs = augment.COMMON_AUG_PROBS  # scale, rotate, jitter, flip, drop
    # Mix, Union, Paste, Shift (paper order; applied as Mix, Paste, Union, Shift).
    c.range_aug_probs = augment.RANGE_AUG_PROBS
    c.k_mix = augment.K_MIX  # RangeMix band counts to draw from
    # Probability that a RangeMix also splits the columns (a checkerboard); 0 = row bands.
    c.checkerboard = 0.0
    c.k_union = augment.K_UNION  # fraction of A's empty pixels RangeUnion fills from B
    # Robo3D corruptions as training augmentation (data/corruptions.py): with probability
    # corruption_prob a training scan (A and B alike) is first corrupted by one of
    # `corruptions` at one of `corruption_severities`, drawn uniformly; () = off. Its own
    # generator per (seed, epoch, scan), so the other augmentations draw as without it.
    c.corruptions = ()
    c.corruption_severities = ("light", "moderate", "heavy")
    c.corruption_prob = 0.5
    c.paste_classes = config_dict.placeholder(tuple)  # RangePaste classes; None = tail classes
    c.panoptic = False  # add the instance / heatmap / offset / thing_mask targets
    # Centre-heatmap sigma in metres (Panoptic-PolarNet's 5 BEV cells of about 0.1 m).
    c.heatmap_sigma_m = 0.5
    c.shuffle = True  # a new seeded order of the training scans every epoch
    # Base seed of the shuffle and of every record's generator when a loader is built
    # without one (training passes train.seed), and of generated synthetic scenes.
    c.seed = 0
    # The input statistics, (v - mean) / std per channel: "dataset" (the registry's, of
    # data.dataset) or "cenet" (senet-512.yml's, which CENet's released models expect). Part
    # of what a model was trained on: eval and predict take it from the workdir.
    c.normalization = "dataset"
    c.num_workers = 0  # grain worker processes (0 = in the main process)
    # A training scan or label file whose size does not fit (data/scan_check.py, checked
    # before step 1): "stop" the run naming them, or "skip" them (counted in the metrics).
    c.on_bad_scan = "stop"
    # threads per process reading and transforming records (they read ahead); -1: 1 on
    # local disk, 4 when data.root is a bucket's URL, whose per-request latency they
    # overlap (benchmarks/loader.py: 8 -> 20 scans/s at 20 ms a request)
    c.read_threads = -1
    c.prefetch = 2  # batches buffered per process / worker
    return c


def model_config() -> ml_collections.ConfigDict:
    """The `model` group (rangeformer_jax/models)."""
    c = ml_collections.ConfigDict()
    c.name = "rangeformer"  # the network (rangeformer_jax/models/__init__.py: NETWORKS)
    c.variant = "base"  # base | tiny | test (the VARIANTS table of the network's file)
    c.num_classes = 20  # including the ignore class 0; the configs set it from the dataset
    c.panoptic = False  # add the panoptic head (centre heatmap + XY offset, paper §3.2)
    # The paper's batch 32 on one 80 GB GPU needs bfloat16 with remat (BENCHMARKS.md,
    # gpu_memory). CPU configs use float32 without remat: XLA's CPU backend upcasts
    # bfloat16 arithmetic, and remat only costs time there.
    c.dtype = "bfloat16"  # compute dtype; params stay float32
    c.remat = True  # rematerialise every block (memory for compute)
    c.overrides = ml_collections.ConfigDict()  # extra attributes of the network module
    # FIDNet / CENet only (rangeformer ignores them): the activation everywhere in the
    # network, leaky_relu | hardswish | silu (CENet's train.act; its senet-512.yml and
    # released models: hardswish) ...
    c.activation = "leaky_relu"
    # ... and the peers' 5 input channels (range, x, y, z, remission, selected from ours)
    # instead of our 6, so that their checkpoints apply (models/fidnet.py: normalisation).
    c.peer_input = False
    # Weights a new run starts from (rangeformer_jax/pretrained.py): a Hugging Face SegFormer
    # / MiT checkpoint (directory, .safetensors, .bin, .pth) for rangeformer, a CENet /
    # FIDNet trainer checkpoint for those, or another workdir (its params and BatchNorm
    # statistics). Empty: random initialisation. A resumed run ignores it.
    c.init_from = ""
    return c


def model_identity(model) -> dict:
    """A `model` group as plain values, without what does not change the network (where its
    weights came from): two groups with equal identities build the same model."""
    d = model.to_dict() if hasattr(model, "to_dict") else dict(model)
    return {k: v for k, v in json.loads(json.dumps(d)).items() if k != "init_from"}


def loss_config() -> ml_collections.ConfigDict:
    """The `loss` group: the peers' CE 1 + Lovász 1.5 + boundary 1, plus dice 1 (paper §4)."""
    c = ml_collections.ConfigDict()
    c.ce_weight = 1.0
    c.ce_prob_min = 0.0  # > 0: -log max(p, floor), CENet's log(softmax.clamp(min=1e-8))
    c.dice_weight = 1.0
    c.lovasz_weight = 1.5
    c.boundary_weight = 1.0
    c.head_weights = (1.0, 1.0, 1.0, 1.0, 1.0)  # main head, then the four auxiliary heads
    # Terms of the auxiliary heads; ("ce",) keeps the Lovász sort (costly on a CPU) on the
    # main head only.
    c.aux_terms = ("ce", "dice", "lovasz", "boundary")
    # A dataset name (its label set's inverse-frequency weights), a length-C sequence of
    # floats, or None (unweighted CE).
    c.class_weights = "semantic_kitti"
    c.ignore_id = IGNORE_ID
    c.dice_smooth = 1.0
    c.boundary_theta0 = 3  # boundary F1 (Bokhovkin et al.): boundary width
    c.boundary_theta = 5  # and its extension
    # bokhovkin: ours (losses.boundary_loss_from_probs: θ extension, ignored pixels and
    # absent classes left out); cenet: CENet's (losses.cenet_boundary_loss_from_probs).
    c.boundary_variant = "bokhovkin"
    c.heatmap_weight = 100.0  # panoptic losses (Panoptic-PolarNet weights)
    c.offset_weight = 10.0
    return c


def optim_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.name = "adamw"  # adamw | sgd
    c.batch_size = 32  # global batch over all devices and processes (paper: 32)
    c.learning_rate = 1e-3  # OneCycle peak (paper)
    c.weight_decay = 0.01  # AdamW decoupled, SGD coupled (added to the gradient)
    # decay_on: "weights" = conv kernels and dense matrices only (not biases, norm scales);
    # "all" = every parameter, as torch.optim.SGD(model.parameters()) does (CENet's trainer).
    c.decay_on = "weights"
    c.b1 = 0.9  # AdamW beta1 when schedule.cycle_momentum is off
    c.b2 = 0.999
    c.grad_clip = 1.0  # global-norm clipping; 0 disables
    c.momentum = 0.9  # sgd only
    return c


def schedule_config() -> ml_collections.ConfigDict:
    """PyTorch's OneCycleLR defaults (the peers' schedule), momentum cycling included."""
    c = ml_collections.ConfigDict()
    c.name = "onecycle"  # onecycle | cosine_restarts | warmup_decay | constant
    c.pct_start = 0.3
    c.div_factor = 25.0
    c.final_div_factor = 1e4
    c.cycle_momentum = True  # AdamW beta1 max -> base -> max (optim.b1 unused)
    c.base_momentum = 0.85
    c.max_momentum = 0.95
    # cosine_restarts (CENet's CosineAnnealingWarmUpRestarts; peak optim.learning_rate):
    c.min_lr = 1e-4  # the floor each cycle anneals to and warms up from
    c.first_cycle_epochs = 50.0  # T_0
    c.cycle_mult = 1  # T_mult: each cycle's length after the first
    c.warmup_epochs = 1.0  # T_up, at the start of every cycle (warmup_decay: its ramp)
    c.gamma = 1.0  # each cycle's peak is gamma times the last's
    # warmup_decay (CENet's warmupLR, senet-512.yml's "decay" group): after the ramp,
    # the lr falls by this factor per epoch, spread evenly over its steps.
    c.lr_decay = 0.99
    return c


def train_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.num_epochs = 60  # paper: 60 SemanticKITTI / ScribbleKITTI, 100 nuScenes
    c.num_steps = -1  # > 0 overrides num_epochs
    c.seed = 0
    c.log_every = 50
    c.progress_bar = True
    c.tensorboard = True
    c.stop_at_step = -1  # end this run early (checkpointed) at this step; -1 = off
    # Sharded batches put on the devices ahead of the step that uses them (0: each batch
    # is transferred just before its step).
    c.prefetch_to_device = 2
    return c


def inference_config() -> ml_collections.ConfigDict:
    """The `inference` group: how a scan is labelled (`inference.Predictor`), by eval mode,
    the final validation of a run, predict mode and the notebook alike."""
    c = ml_collections.ConfigDict()
    c.num_sub = 3  # RangePost sub-clouds, points i::num_sub (paper §3.2: 3; 1 = off)
    c.str_views = config_dict.placeholder(int)  # STR views at inference; None = data.str_views
    c.postprocess = "knn"  # none | knn (RangeNet++) | nla (FIDNet)
    c.knn_k = 5  # RangeNet++ kNN: neighbours, window, inverse-Gaussian sigma, cutoff (m)
    c.knn_window = 5
    c.knn_sigma = 1.0
    c.knn_cutoff = 1.0
    # ours | peer: RangeNet++'s / CENet's KNN.py and user.py as written (every point voted,
    # zero padding past the edges, class 1 when nothing votes, the pixel argmax over every
    # class, ignore included); postprocess.py's docstring lists the differences.
    c.knn_rule = "ours"
    c.nla_window = 5  # FIDNet NLA search window
    # Test-time augmentation votes (1 = off). None: the mode's default, 1, or in predict
    # mode eval.predict_tta_votes; a value set here (or on the command line) wins everywhere.
    c.tta_votes = config_dict.placeholder(int)
    # The TTA transforms: rotation about z, flips, jitter N(0, std) clipped (metres).
    c.tta_seed = 0
    c.tta_jitter_std = 0.1
    c.tta_jitter_clip = 0.3
    # Each scan against the projection and normalisation (data/projection.py sensor_fit:
    # points outside the vertical field of view, intensity and range scale): "warn" once
    # per run with the numbers, "strict" stops (exit 2), "off".
    c.fit_check = "warn"
    c.votes_per_batch = 1  # TTA votes stacked in one forward call (batch = V * this)
    c.point_bucket = 16384  # per-point arrays are padded to a multiple of this
    # Compute-dtype policy of the forward (models/options.py: float32, bfloat16,
    # bfloat16_matmul, cpu_auto); None = model.dtype, as trained. The xla backend's only.
    c.dtype = config_dict.placeholder(str)
    # What runs the forward: "xla" (the jitted JAX forward) or "onnxruntime" (the float32
    # ONNX export of it, export.onnx_model, on onnxruntime's CPU provider; the onnx extra).
    c.backend = "xla"
    # XLA's CPU library fusions for the xla backend's forward on a CPU (models/options.py
    # CPU_FUSIONS: xla, xnnpack, ynnpack, onednn); None = options.CPU_FUSION_DEFAULT, the
    # cpu_inference benchmark's choice (BENCHMARKS.md).
    c.cpu_fusion = config_dict.placeholder(str)
    # Where a scan is labelled (inference.PATHS): "numpy", the reference (host rasterize and
    # post-processing around the jitted forward), or "device", one jitted program from
    # points to labels (inference_device.py; the one to use on an accelerator, and on a
    # CPU with TTA votes: BENCHMARKS.md "Inference latency"). Predict and the notebook take
    # it; eval scores on the numpy path, whose record the pixel scores need.
    c.path = "numpy"
    return c


def eval_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.every_steps = 2000  # validation during training; 0: only at the end
    c.max_scans = -1  # scans of the split to score; -1: all
    # Validation during training overrides these inference options to be cheaper; the
    # final validation of a run and --mode=eval use the inference group as it is.
    c.during_training = ml_collections.ConfigDict({"num_sub": 1})
    # predict mode's TTA votes (benchmark submissions) where inference.tta_votes is not set
    c.predict_tta_votes = 11
    c.max_visualize = 4  # --visualize draws this many scans
    # --mode=robustness (rangeformer_jax/robustness.py, Robo3D's corruptions and scores):
    # "" generates the 24 corrupted copies of the split on the fly; else the root of the
    # released layout ROOT/<corruption>/<light|moderate|heavy>/{velodyne,labels}.
    c.robustness_root = ""
    c.robustness_seed = 0  # on-the-fly copies: generator of (seed, scan, corruption, severity)
    # CE baseline: "minkunet18" (Robo3D's published row of the benchmark) or the path of an
    # earlier robustness JSON (WORKDIR/eval/robustness_<split>.json).
    c.robustness_baseline = "minkunet18"
    c.robustness_corruptions = (
        "fog", "wet_ground", "snow", "motion_blur", "beam_missing", "crosstalk",
        "incomplete_echo", "cross_sensor",
    )  # fmt: skip
    return c


def ckpt_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.every_steps = 1000
    c.keep = 3  # the latest N, plus the best by validation mIoU
    c.async_save = True
    return c


def mesh_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.data = -1  # devices on the data axis; -1 = all
    # Several processes (hosts) as one run: rangeformer_jax/distributed.py. Empty / -1: from
    # $JAX_COORDINATOR_ADDRESS, $JAX_NUM_PROCESSES, $JAX_PROCESS_ID or the cluster (SLURM,
    # TPU pods), as jax.distributed.initialize() detects them.
    c.distributed = False  # call jax.distributed.initialize() in every process
    c.coordinator_address = ""  # HOST[:PORT] of process 0
    c.coordinator_port = 8476  # when the address names no port
    c.num_processes = -1
    c.process_id = -1
    c.initialization_timeout_s = 300  # how long the processes wait for each other to start
    # A process that stops sending heartbeats this long is lost: the others stop, non-zero.
    c.heartbeat_timeout_s = 100
    return c


def get_config() -> ml_collections.ConfigDict:
    """Every key with its default."""
    c = ml_collections.ConfigDict()
    c.data = data_config()
    c.model = model_config()
    c.loss = loss_config()
    c.optim = optim_config()
    c.schedule = schedule_config()
    c.train = train_config()
    c.eval = eval_config()
    c.inference = inference_config()
    c.ckpt = ckpt_config()
    c.mesh = mesh_config()
    return c


# ----------------------------------------------------------------------------- checks


def nearest_key(path: str, config: ml_collections.ConfigDict | None = None) -> str | None:
    """The declared key closest to a dotted `path` (for "did you mean ...?"): in the same
    group, a key the typed name abbreviates (lr -> learning_rate) first, else the most
    similar spelling."""
    config = get_config() if config is None else config
    keys = [".".join(k) for k in _flat_keys(config.to_dict())]
    group, _, leaf = path.rpartition(".")
    same_group = [k for k in keys if k.rpartition(".")[0] == group]
    abbreviated = [k for k in same_group if _abbreviates(leaf, k.rpartition(".")[2])]
    for pool in (abbreviated, keys):
        match = difflib.get_close_matches(
            path, pool, n=1, cutoff=0.0 if pool is abbreviated else 0.5
        )
        if match:
            return match[0]
    return None


def _abbreviates(short: str, name: str) -> bool:
    """`short`'s letters appear in `name` in order, starting with its first letter."""
    if not short or not name or short[0] != name[0]:
        return False
    it = iter(name)
    return all(ch in it for ch in short)


def _flat_keys(tree: dict, prefix: tuple = ()) -> list[tuple]:
    out = []
    for k, v in tree.items():
        # during_training / overrides are open mappings: their own keys are free.
        if isinstance(v, dict) and v and k not in ("during_training", "overrides"):
            out.extend(_flat_keys(v, prefix + (k,)))
        else:
            out.append(prefix + (k,))
    return out


def check_known_keys(config: ml_collections.ConfigDict) -> None:
    """Raise ConfigError for a key that `get_config` does not declare."""
    declared = set(_flat_keys(get_config().to_dict()))
    for key in _flat_keys(config.to_dict()):
        if key not in declared and key[:2] not in {("eval", "during_training")}:
            if key[:2] == ("model", "overrides"):
                continue
            path = ".".join(key)
            near = nearest_key(path)
            hint = f"; did you mean {near}?" if near else ""
            raise ConfigError(f"config.{path} is not a known key{hint}")
    extra = set(config.eval.get("during_training", {}) or {}) - set(inference_config())
    if extra:
        raise ConfigError(
            f"config.eval.during_training: {sorted(extra)} are not inference options "
            f"({sorted(inference_config())})"
        )


def _check_type(cfg, path: str, types) -> None:
    node = cfg
    for part in path.split("."):
        if part not in node:
            raise ConfigError(f"config: missing key {path!r}")
        node = node[part]
    if isinstance(node, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        node_ok = False
    else:
        node_ok = isinstance(node, types)
    if not node_ok:
        names = types.__name__ if isinstance(types, type) else "/".join(t.__name__ for t in types)
        raise ConfigError(f"config.{path} must be {names}, got {type(node).__name__} {node!r}")


_TYPES = [
    ("data.height", int),
    ("data.width", int),
    ("data.str_views", int),
    ("optim.batch_size", int),
    ("optim.learning_rate", (int, float)),
    ("train.num_steps", int),
    ("train.num_epochs", int),
    ("train.seed", int),
    ("train.prefetch_to_device", int),
    ("ckpt.every_steps", int),
    ("ckpt.keep", int),
    ("eval.every_steps", int),
    ("eval.max_scans", int),
    ("model.name", str),
    ("model.variant", str),
    ("model.num_classes", int),
    ("model.dtype", str),
    ("model.init_from", str),
]


def validate_config(config: ml_collections.ConfigDict, num_devices: int | None = None) -> None:
    """Clear errors for inconsistent configs, before any data is read or anything compiled.

    `num_devices`: the size of the data mesh axis (default: config.mesh.data, or all
    devices); the global batch must split evenly across it."""
    from rangeformer_jax import models
    from rangeformer_jax.data import datasets, sensors

    for group in GROUPS:
        if group not in config:
            raise ConfigError(f"config: missing group {group!r}")
    check_known_keys(config)
    for path, types in _TYPES:
        _check_type(config, path, types)
    _check_shapes(config.data, models.STRIDE)
    try:
        datasets.get(config.data.dataset)
        datasets.normalization(config.data)
        datasets.rows(config.data)
        if config.data.get("sensor"):
            sensors.get(config.data.sensor)
        models.check_model_config(config.model)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if config.data.get("on_bad_scan", "stop") not in ("stop", "skip"):
        raise ConfigError(f"config.data.on_bad_scan={config.data.on_bad_scan!r}: stop or skip")
    if config.optim.name not in ("adamw", "sgd"):
        raise ConfigError(f"config.optim.name={config.optim.name!r}: choose adamw or sgd")
    if config.optim.get("decay_on", "weights") not in ("weights", "all"):
        raise ConfigError(f"config.optim.decay_on={config.optim.decay_on!r}: weights or all")
    if config.loss.boundary_variant not in ("bokhovkin", "cenet"):
        raise ConfigError(
            f"config.loss.boundary_variant={config.loss.boundary_variant!r}: bokhovkin or cenet"
        )
    names = ("onecycle", "cosine_restarts", "warmup_decay", "constant")
    if config.schedule.name not in names:
        raise ConfigError(f"config.schedule.name={config.schedule.name!r}: one of {names}")
    s = config.schedule
    if s.name == "cosine_restarts" and not (
        s.first_cycle_epochs > s.warmup_epochs >= 0 and int(s.cycle_mult) == s.cycle_mult >= 1
    ):
        raise ConfigError(
            "config.schedule: cosine_restarts needs first_cycle_epochs > warmup_epochs >= 0 and "
            f"an integer cycle_mult >= 1 (got {s.first_cycle_epochs}, {s.warmup_epochs}, "
            f"{s.cycle_mult})"
        )
    if config.optim.batch_size <= 0:
        raise ConfigError("config.optim.batch_size must be positive")
    if num_devices is None:
        import jax

        n = config.mesh.data
        num_devices = jax.device_count() if n in (-1, None) else int(n)
    if config.optim.batch_size % num_devices:
        raise ConfigError(
            f"config.optim.batch_size={config.optim.batch_size} is not divisible by the "
            f"{num_devices} devices of the data mesh axis"
        )
    if config.train.prefetch_to_device < 0:
        raise ConfigError(
            f"config.train.prefetch_to_device={config.train.prefetch_to_device} must be >= 0"
        )
    if config.eval.max_scans == 0 or config.eval.max_scans < -1:
        raise ConfigError(
            f"config.eval.max_scans={config.eval.max_scans}: -1 (every scan) or a positive number"
        )
    for path in ("ckpt.every_steps", "train.log_every", "ckpt.keep"):
        group, key = path.split(".")
        if int(config[group][key]) <= 0:
            raise ConfigError(f"config.{path}={config[group][key]} must be positive")
    if config.model.panoptic and not config.data.panoptic:
        raise ConfigError(
            "config.model.panoptic=True needs config.data.panoptic=True (the instance, "
            "heatmap and offset targets come from the data pipeline)"
        )


def _check_shapes(d, stride: int) -> None:
    z = max(d.str_views, 1)
    if d.width % z:
        raise ConfigError(f"config.data.width={d.width} is not divisible by data.str_views={z}")
    view_w = d.width // z
    if d.height % stride or view_w % stride:
        raise ConfigError(
            f"config: the model needs H and W/str_views divisible by {stride}; got "
            f"H={d.height}, W/Z={d.width}/{z}={view_w}"
        )
