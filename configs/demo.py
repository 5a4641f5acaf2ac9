r"""The embedded default: synthetic LiDAR scenes, tiny model, CPU, no download.

    python launch.py --config=configs/demo.py --workdir=/tmp/demo
    # two processes of 2 CPU devices each, on this machine (tests/test_multiprocess.py):
    for i in 0 1; do XLA_FLAGS=--xla_force_host_platform_device_count=2 python launch.py \
      --config=configs/demo.py:test --workdir=/tmp/two --config.optim.batch_size=4 \
      --config.mesh.distributed=True --config.mesh.coordinator_address=127.0.0.1:12355 \
      --config.mesh.num_processes=2 --config.mesh.process_id=$i & done; wait

Generates SemanticKITTI-format synthetic scans into WORKDIR/synthetic (sequence 00 to
train, 01 to validate; rangeformer_jax/data/synthetic/), then trains the tiny model at
32x256 and reports the validation mIoU. Meant to finish within 5 minutes on 2 cores
(BENCHMARKS.md, "Demo run").
"""

from configs import default

# Train ids 0..19 (0 = ignore); see the comment in get_config.
SYNTHETIC_CLASS_WEIGHTS = (0.0, 0.8, 1.41, 1.14, 0.52, 0.83, 2.5, 2.25, 1.97, 0.16, 0.41,
                           0.29, 0.72, 0.36, 0.67, 0.36, 1.04, 0.46, 0.79, 2.33)  # fmt: skip


def get_config(arg: str | None = None):
    """Argument: variant=tiny (default) | test | base, the model size."""
    a = default.parse_arg(arg, {v: dict(variant=v) for v in ("tiny", "test", "base")},
                          variant="tiny")  # fmt: skip
    c = default.get_config()
    c.data.dataset = "synthetic"
    c.data.root = ""  # empty: WORKDIR/synthetic, generated on first use
    c.data.synthetic_scans = (40, 4)  # scans in the train / validation sequences
    c.data.train_split = ("00",)
    c.data.val_split = ("01",)
    # CPU scale: 32x256 (the full-resolution stage-1 attention dominates CPU time; see
    # BENCHMARKS.md). The 64-beam synthetic scans are rasterized many-to-one into 32 rows.
    c.data.height = 32
    c.data.width = 256
    c.model.variant = a.variant
    c.model.num_classes = 20
    default.cpu_scale(c)
    # Every synthetic scan holds all 19 classes, so SemanticKITTI's inverse frequencies
    # (bicycle 170x road) only teach the model to over-predict the small classes (cars
    # came out as bicycles: 25% val mIoU; unweighted CE: 42%, persons never predicted).
    # Instead: 1/sqrt(pixel frequency) of the synthetic training images at 32x256
    # (measured over 8 training records), normalised to mean 1; ignore weighs 0.
    c.loss.class_weights = None  # the string default cannot take a tuple directly
    c.loss.class_weights = SYNTHETIC_CLASS_WEIGHTS
    # Batch 2 for 270 steps at a higher peak: above batch 4 x 240 steps at lr 2e-3 (53.8%
    # vs 52.9%) in about half its time (BENCHMARKS.md, "Demo run").
    c.optim.batch_size = 2
    c.optim.learning_rate = 4e-3
    c.train.num_steps = 270
    c.train.log_every = 10
    c.ckpt.every_steps = 90
    return c
