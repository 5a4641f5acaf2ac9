r"""SalsaNext on SemanticKITTI with its own recipe (its trainer.py):

    python launch.py --config=configs/kitti_salsanext.py --workdir=/tmp/kitti_salsanext \
        --config.data.root=/data/semantickitti
    python launch.py --config=configs/kitti_salsanext.py:sample=True --workdir=/tmp/salsa

As configs/kitti_rangenet.py (64 x 2048, their 5 channels with RangeNet++'s statistics,
weighted cross-entropy on the log of the softmax clamped at 1e-8 with class weights
1 / (content_c + 0.001) as its trainer computes them, SGD momentum 0.9, weight decay 1e-4
on every parameter, warmupLR per batch, 150 epochs) plus SalsaNext's Lovász-softmax
term, weight 1 (``loss = criterion(log(output.clamp(min=1e-8)), labels) + ls(output,
labels)``). The lr (0.01),
batch (24), wup_epochs (1) and lr_decay (0.99) are those of SalsaNext's repository's arch
config, which is not among the reference files: check them against a model's
arch_cfg.yaml train section. Not reproduced: its parser's training augmentation (random
flips, rotations, point drops, and its collate's mirrored copies of scans with classes
5, 8, 12); `data.augment` is off. Checked against its trainer.py step for step
(benchmarks/classics_parity.py, tests/test_training_parity.py): 10 steps on real-scan
crops, learning rates x 1/1000, dropout 0.
"""

from configs import default, kitti_rangenet, released


def get_config(arg: str | None = None):
    a = default.parse_arg(arg, None, sample=False, pretrained="")
    c = kitti_rangenet.bonnetal_recipe(released.classic_config("salsanext"), 0.01, 24, 1.0,
                                       0.99, sample=a.sample, pretrained=a.pretrained)  # fmt: skip
    c.loss.lovasz_weight = 1.0
    return c
