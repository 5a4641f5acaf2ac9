r"""RangeFormer on SemanticKITTI (paper §4): 64x2048, full-width training.

    python launch.py --config=configs/kitti.py --workdir=/tmp/kitti \
        --config.data.root=/data/semantickitti
    python launch.py --config=configs/kitti.py:tiny --workdir=/tmp/kitti_tiny
    python launch.py --config=configs/kitti.py:pretrained=/models/segformer-b2-cityscapes \
        --workdir=/tmp/kitti_pretrained --config.data.root=/data/semantickitti
    # N hosts (SLURM / TPU pods detected; else JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES,
    # JAX_PROCESS_ID or --config.mesh.coordinator_address=...): on every host, a shared
    # workdir; README "Several processes (hosts)"
    srun --nodes=4 python launch.py --config=configs/kitti.py --workdir=/shared/kitti \
        --config.data.root=/data/semantickitti --config.mesh.distributed=True

Arguments (`configs/kitti.py:variant=tiny,sample=True`):
  network: rangeformer (default) | fidnet | cenet (the paper's Table 1 "w/ STR" rows with
    their own recipe: configs/kitti_fidnet.py, configs/kitti_cenet.py).
  variant: the model size, base | tiny | test.
  sample: train on the three shared sample scans at CPU scale (frames 0-1 of sequence 00
    train, frame 2 validates; $RANGEFORMER_SHARED_DATA or ../shared/data).
  pretrained: weights to start from (`model.init_from`): for RangeFormer a Hugging Face
    SegFormer / MiT checkpoint (a directory, .safetensors, .bin or .pth), as the paper's
    Table 5 rows (69.6 val mIoU with Cityscapes pretraining, 68.1 without); for fidnet /
    cenet a CENet / FIDNet trainer checkpoint; or another workdir. The stage-1 patch
    embedding (RGB vs our REM features) and a classifier of another class count are
    skipped; WORKDIR/init_from.txt lists what was loaded.
Presets: `:tiny` = variant=tiny,sample=True (512 wide, 300 steps); `:test` =
  variant=test,sample=True (256 wide, 4 steps); `:base` = the paper's run.
"""

from configs import default

PRESETS = {
    "base": dict(variant="base", sample=False),
    "tiny": dict(variant="tiny", sample=True),
    "test": dict(variant="test", sample=True),
}


PEERS = {"fidnet": "kitti_fidnet", "cenet": "kitti_cenet"}


def get_config(arg: str | None = None):
    a = default.parse_arg(
        arg, PRESETS, network="rangeformer", variant="base", sample=False, pretrained=""
    )
    if a.network != "rangeformer":
        if a.network not in PEERS:
            raise ValueError(f"network={a.network!r}: rangeformer or one of {sorted(PEERS)}")
        import importlib

        peer = importlib.import_module(f"configs.{PEERS[a.network]}")
        return peer.get_config(f"variant={a.variant},sample={a.sample},pretrained={a.pretrained}")
    c = default.get_config()
    c.model.init_from = a.pretrained
    c.data.dataset = "semantic_kitti"
    c.data.root = "data/semantickitti"
    c.data.train_split = "train"
    c.data.val_split = "valid"
    c.model.num_classes = 20
    c.model.variant = a.variant
    if a.sample:
        sample_run(c, small=a.variant == "test")
    return c


def sample_run(c, small: bool = False):
    """The three shared sample scans, at CPU scale."""
    c.data.root = default.shared_data("semantickitti")
    c.data.train_split = ("00",)
    c.data.train_frames = (0, 2)
    c.data.val_split = ("00",)
    c.data.val_frames = (2, 3)
    c.data.width = 256 if small else 512
    c.optim.batch_size = 2
    c.train.num_steps = 4 if small else 300
    c.train.log_every = 10
    c.ckpt.every_steps = 100
    return default.cpu_scale(c)
