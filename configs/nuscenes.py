r"""RangeFormer on nuScenes lidarseg (paper §4): 32x1920, 100 epochs; `:str` for STR (Z=2, W=960).

    python launch.py --config=configs/nuscenes.py --workdir=/tmp/nusc \
        --config.data.root=/data/nuscenes --config.data.version=v1.0-trainval
    python launch.py --config=configs/nuscenes.py:str --workdir=/tmp/nusc_str \
        --config.data.root=/data/nuscenes

Rows by ring: each point's row is its beam's (the files' ring ids, ring r in row 31 - r,
ring 0 the bottom beam as nuScenes numbers them), not its elevation's: data.rows is
"dataset", and the registry's choice for nuScenes is "ring" (rangeformer_jax/data/
datasets.py), measured by `python benchmarks/rows.py` (BENCHMARKS.md, rows): at 32x1920
on the shared scan 84.7% of the points keep their own pixel against 79.8% by elevation in
+10 to -30 degrees (fov_up / fov_down below), which clamps 8.2% of them into the edge
rows. The height must stay 32, one row per beam; --config.data.rows=elevation gives
Eq. 1's rows in that field of view.

The official train/val scene split needs nuscenes-devkit (README: Metrics). A test-set
submission reads the test release: --mode=predict --split=test --config.data.version=v1.0-test
(lidarseg/test/*.bin and test/submission.json; panoptic models also panoptic_submission/).
"""

from configs import default
from rangeformer_jax.data import projection


def get_config(arg: str | None = None):
    """Arguments: variant=base | tiny | test (the model size), str=True (STR, Z=2, W=960).
    Presets: `:str` = str=True."""
    a = default.parse_arg(arg, {"str": dict(str=True), "base": {}}, variant="base", str=False)
    c = default.get_config()
    c.model.variant = a.variant
    c.data.dataset = "nuscenes"
    c.data.root = "data/nuscenes"
    c.data.version = "v1.0-trainval"
    c.data.train_split = "train"
    c.data.val_split = "val"
    c.data.height = 32
    c.data.width = 1920
    c.data.fov_up, c.data.fov_down = projection.NUSCENES_FOV
    c.data.n_max = 40000
    c.model.num_classes = 17
    c.loss.class_weights = "nuscenes"
    c.train.num_epochs = 100
    if a.str:
        c.data.width = 960
        c.data.str_views = 2
    return c
