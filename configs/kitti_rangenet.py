r"""RangeNet++ (DarkNet21 / 53) and SqueezeSeg / V2 on SemanticKITTI with lidar-bonnetal's
own recipe (its trainer.py and the train section of its arch configs):

    python launch.py --config=configs/kitti_rangenet.py:darknet53 \
        --workdir=/tmp/kitti_darknet53 --config.data.root=/data/semantickitti
    python launch.py --config=configs/kitti_rangenet.py:squeezesegV2,sample=True \
        --workdir=/tmp/squeezesegV2_sample

Arguments: `darknet21`, `darknet53` (default), `squeezeseg`, `squeezesegV2` (their arch
configs of those names); sample=True: the three shared sample scans at CPU scale;
pretrained=PATH: start from a workdir (`model.init_from`; a released model directory is
imported with configs/released.py instead).

The recipe: the whole scan at 64 x 2048 (img_prop; no STR), their 5 input channels
normalised with the arch configs' sensor statistics (`data.normalization = "rangenet"`),
no augmentation (their parser only projects), weighted cross-entropy on the log of the
softmax clamped at 1e-8 (``NLLLoss(log(output.clamp(min=1e-8)))``, `loss.ce_prob_min`)
with class weights 1 / (content_c + epsilon_w), epsilon_w = 0.001, the ignore class 0
(`loss.class_weights = "semantic_kitti:content"`: semantic-kitti.yaml's content per raw
id summed per class in float32, as their trainer computes it, equal to its weights bit
for bit; the label table's rounded frequencies would differ by up to 7e-4 of the
largest), no other loss term; SGD with momentum 0.9 and
weight decay 1e-4 on every parameter (`optim.decay_on = "all"`), their warmupLR stepped per
batch (`schedule.name = "warmup_decay"`: a linear ramp over wup_epochs, then lr_decay per
epoch), 150 epochs; lr, batch size and lr_decay per arch config (darknet21: 0.01, 2,
0.995; darknet53: 0.005, 8, 0.99; squeezeseg: 0.01, 36, 0.995; squeezesegV2: 0.002, 8,
0.99). BatchNorm
momentum bn_d (0.01) and the dropouts are the arch configs'. Checked against their
trainer.py step for step (benchmarks/classics_parity.py, tests/test_training_parity.py):
10 steps on real-scan crops, SqueezeSeg, learning rates x 1/1000, dropout 0.
"""

from configs import default, kitti, released

# name -> (lr, batch size, wup_epochs, lr_decay): the train sections of their arch configs
RECIPES = {
    "darknet21": (0.01, 2, 1.0, 0.995),
    "darknet53": (0.005, 8, 1.0, 0.99),
    "squeezeseg": (0.01, 36, 1.0, 0.995),
    "squeezesegV2": (0.002, 8, 1.0, 0.99),
}
PRESETS = {name: dict(network=name) for name in RECIPES}


def get_config(arg: str | None = None):
    a = default.parse_arg(arg, PRESETS, network="darknet53", sample=False, pretrained="")
    if a.network not in RECIPES:
        raise ValueError(f"network={a.network!r}: one of {sorted(RECIPES)}")
    return bonnetal_recipe(released.classic_config(a.network), *RECIPES[a.network],
                           sample=a.sample, pretrained=a.pretrained)  # fmt: skip


def bonnetal_recipe(c, lr, batch, wup_epochs, lr_decay, sample=False, pretrained=""):
    """Their trainer's recipe (module docstring) on a configs/released.py config."""
    c.model.init_from = pretrained
    c.data.augment = False
    o, s, loss = c.optim, c.schedule, c.loss
    o.name, o.learning_rate, o.momentum, o.weight_decay = "sgd", lr, 0.9, 1e-4
    o.batch_size, o.grad_clip, o.decay_on = batch, 0.0, "all"
    s.name, s.warmup_epochs, s.lr_decay = "warmup_decay", wup_epochs, lr_decay
    c.train.num_epochs = 150
    loss.ce_weight, loss.lovasz_weight, loss.boundary_weight, loss.dice_weight = 1, 0, 0, 0
    loss.head_weights = (1.0,)
    loss.aux_terms = ("ce",)
    loss.ce_prob_min = 1e-8
    loss.class_weights = "semantic_kitti:content"
    if sample:
        kitti.sample_run(c)
        c.data.width = 512
        c.optim.batch_size = 2
    return c
