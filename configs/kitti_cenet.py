r"""CENet w/ STR on SemanticKITTI (RangeFormer paper Table 1, "CENet w/ STR": 65.8 test
mIoU): W=1920 in Z=5 views of 64x384, RangeAug and RangePost applied, CENet's own recipe.

    python launch.py --config=configs/kitti_cenet.py --workdir=/tmp/kitti_cenet \
        --config.data.root=/data/semantickitti
    python launch.py --config=configs/kitti_cenet.py --workdir=/tmp/kitti_cenet \
        --mode=predict --split=test --output_dir=/tmp/cenet_submission \
        --config.data.root=/data/semantickitti
    python launch.py --config=configs/kitti_cenet.py:test --workdir=/tmp/cenet_test
    python launch.py --config=configs/kitti_cenet.py:test --workdir=/tmp/cenet_test \
        --mode=predict --output_dir=/tmp/cenet_sub

Arguments as configs/kitti.py's (`:base`, `:tiny`, `:test` presets; variant=..., sample=True:
the three shared sample scans at CPU scale, full sample width, no STR; pretrained=PATH: start
from a CENet / FIDNet trainer checkpoint or a workdir, `model.init_from`).

The recipe is CENet's (its senet-512.yml and trainer): SGD, momentum 0.9, weight decay 1e-4
on every parameter (BatchNorm scales and biases included: `optim.decay_on = "all"`), batch
6, 100 epochs, its cosine warm restarts stepped per batch (`schedule.name =
"cosine_restarts"`: 1e-4 -> 0.01 linearly over the first epoch of each 50-epoch cycle, a
half cosine back to 1e-4 over the rest, two cycles, gamma 1), no gradient clipping,
Hardswish; every head (main + 3 auxiliary, weight 1 each: `train.lamda`) gets weighted
CE (on log of the softmax clamped at 1e-8: `loss.ce_prob_min`) + 1.5 Lovász + 1 boundary
loss, the boundary term as CENet computes it (`loss.boundary_variant = "cenet"`), class
weights 1 / (f_c + 0.001); kNN post-processing with k=7, S=7, sigma=1, cutoff=2 m.
BatchNorm updates its running variance with the unbiased batch variance, as PyTorch's does
(`models/batchnorm.py`). The paper's STR rows keep that recipe's epochs ("the same number
of training epochs"), and apply RangeAug and RangePost.
"""

from configs import default, kitti


def get_config(arg: str | None = None):
    return peer_config(arg, "cenet", activation="hardswish", postprocess="knn")


def peer_config(arg, network: str, activation: str, postprocess: str):
    """configs/kitti.py's run with a peer network (fidnet / cenet) and CENet's recipe."""
    a = default.parse_arg(arg, kitti.PRESETS, variant="base", sample=False, pretrained="")
    c = kitti.get_config(f"variant={a.variant},sample=False")
    c.model.init_from = a.pretrained  # a CENet / FIDNet trainer checkpoint, or a workdir
    c.model.name = network
    c.model.activation = activation
    c.data.width, c.data.str_views = 1920, 5  # Table 1's STR rows: W_train = 384
    o, s, loss = c.optim, c.schedule, c.loss
    o.name, o.learning_rate, o.momentum, o.weight_decay = "sgd", 0.01, 0.9, 1e-4
    o.batch_size, o.grad_clip = 6, 0.0
    o.decay_on = "all"  # torch.optim.SGD(model.parameters(), weight_decay=...)
    c.train.num_epochs = 100
    # senet-512.yml's "consine" group: min_lr, first_cycle, cycle, wup_epochs, gamma.
    s.name, s.min_lr, s.first_cycle_epochs, s.cycle_mult = "cosine_restarts", 1e-4, 50.0, 1
    s.warmup_epochs, s.gamma, s.cycle_momentum = 1.0, 1.0, False
    loss.ce_weight, loss.lovasz_weight, loss.boundary_weight, loss.dice_weight = 1, 1.5, 1, 0
    loss.head_weights = (1.0, 1.0, 1.0, 1.0)  # main + 3 auxiliary heads (lamda = 1)
    loss.aux_terms = ("ce", "lovasz", "boundary")
    loss.boundary_variant = "cenet"  # its boundary_loss.py, not Bokhovkin's as we define it
    loss.ce_prob_min = 1e-8  # NLLLoss(log(softmax.clamp(min=1e-8))): no gradient below it
    i = c.inference
    i.postprocess = postprocess
    i.knn_k, i.knn_window, i.knn_sigma, i.knn_cutoff = 7, 7, 1.0, 2.0
    if a.sample:
        c.data.str_views = 1
        kitti.sample_run(c, small=a.variant == "test")
    return c
