r"""A model released by CENet's authors (or trained with CENet's code), run as they run it:
their 5 input channels normalised with senet-512.yml's statistics, 64x512 images of the
whole scan, their activation, and RangeNet++'s kNN as their KNN.py computes it (k=7, S=7,
sigma=1, cutoff 2 m; `inference.knn_rule = "peer"`). No RangePost, STR or TTA.

    python launch.py --mode=import --config=configs/released.py:cenet \
        --input=/models/SENet_valid_best --workdir=/tmp/cenet_released
    python launch.py --mode=eval --config=configs/released.py:cenet \
        --workdir=/tmp/cenet_released --config.data.root=/data/semantickitti
    python launch.py --mode=predict --config=configs/released.py:cenet \
        --workdir=/tmp/cenet_released --config.data.root=/data/semantickitti \
        --split=test --output_dir=/tmp/cenet_submission

Arguments: `cenet` (default: CENet's ResNet.py with Hardswish, senet-512.yml's `act`) or
`fidnet` (Fid.py with LeakyReLU: CENet's code swaps the activation only for "res");
sample=True: the three shared sample scans as the validation split.
`--mode=train` on the imported workdir fine-tunes it with CENet's recipe
(configs/kitti_cenet.py).
"""

from configs import default, kitti, kitti_cenet

PRESETS = {"cenet": dict(network="cenet"), "fidnet": dict(network="fidnet")}


def get_config(arg: str | None = None):
    a = default.parse_arg(arg, PRESETS, network="cenet", sample=False)
    if a.network not in PRESETS:
        raise ValueError(f"network={a.network!r}: one of {sorted(PRESETS)}")
    activation = "hardswish" if a.network == "cenet" else "leaky_relu"
    c = kitti_cenet.peer_config("base", a.network, activation=activation, postprocess="knn")
    c.model.peer_input = True
    c.model.dtype = "float32"  # their CPU path (CUDA autocast only on a GPU)
    c.model.remat = False
    c.data.normalization = "cenet"
    c.data.height, c.data.width, c.data.str_views = 64, 512, 1  # senet-512.yml img_prop
    c.data.fov_up, c.data.fov_down = 3.0, -25.0
    i = c.inference
    i.num_sub, i.str_views, i.tta_votes = 1, 1, 1
    i.knn_rule = "peer"
    c.eval.predict_tta_votes = 1
    if a.sample:
        kitti.sample_run(c)
        c.data.width = 512
        c.data.val_frames = (0, 3)  # all three scans, as their valid loader reads sequence 00
        c.model.dtype = "float32"
    return c
