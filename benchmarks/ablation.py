"""The paper's generic claims at demo scale: RangeAug and RangePost on every network.

    python benchmarks/ablation.py                  # 7 networks x RangeAug on/off, 80 steps each
    python benchmarks/ablation.py --networks fidnet,salsanext --steps 20   # a smoke run

A small-scale reproduction of the paper's ablations (§4, the augmentation and
post-processing tables, run there on RangeFormer, FIDNet and CENet), labelled as such, on
those three and the classics (RangeNet++'s DarkNet21, SqueezeSeg, SqueezeSegV2, SalsaNext;
``common.DEMO_NETWORKS``): each network's smallest variant trains on the synthetic demo
scenes (configs/demo.py: 40 training scans, 32x256, batch 4) for the same number of steps
with and without RangeAug (Mix, Union, Paste, Shift; CommonAug stays), and each trained
model is scored on the demo's validation scans with and without RangePost (3 sub-clouds vs
1), kNN post-processing in both, by the one evaluator (`evaluation.evaluate`). Same seed
everywhere. Prints the table and draws docs/ablation.png (shown in BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import pathlib
import tempfile

try:
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/ablation.py`
    import common

NETWORKS = tuple(common.DEMO_NETWORKS)


def run_config(network: str, range_aug: bool, steps: int, root: pathlib.Path | None):
    from configs import demo

    c = demo.get_config("tiny")
    # The batch and peak of the recorded ablation (the demo's before it moved to batch 2).
    c.optim.batch_size = 4
    c.optim.learning_rate = 2e-3
    common.demo_network(c, network)
    if not range_aug:
        c.data.range_aug_probs = (0.0, 0.0, 0.0, 0.0)
    return common.short_run(c, steps, root)


def train_and_score(network: str, range_aug: bool, steps: int, root, work: pathlib.Path):
    """(mIoU without RangePost, mIoU with it, seconds): one training run, two evaluations."""
    from rangeformer_jax import evaluation, inference

    workdir = work / f"{network}_{'aug' if range_aug else 'noaug'}"
    c = run_config(network, range_aug, steps, root)
    seconds = common.train_quietly(c, workdir)
    scores = []
    for num_sub in (1, 3):
        pred = inference.Predictor.from_workdir(workdir, "latest", num_sub=num_sub, tta_votes=1)
        res = evaluation.evaluate(pred, pred.config.data, "val", progress=False)
        scores.append(100.0 * res["point_miou"])
    return scores[0], scores[1], seconds


def plot(rows, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 3.6), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    labels = ["none", "RangeAug", "RangePost", "both"]
    width = 0.8 / len(rows)
    for i, (net, r) in enumerate(rows.items()):
        vals = [r[False][0], r[True][0], r[False][1], r[True][1]]
        ax.bar([x + (i - (len(rows) - 1) / 2) * width for x in range(4)], vals, width, label=net)
    ax.set_xticks(range(4), labels)
    ax.set_ylabel("val point mIoU (%)")
    ax.set_title("Demo-scale ablation (synthetic scenes, tiny variants)", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=80, help="training steps per run")
    p.add_argument("--networks", default=",".join(NETWORKS), help=f"some of {list(NETWORKS)}")
    p.add_argument("--plot", default=str(common.REPO / "docs" / "ablation.png"))
    args = p.parse_args(argv)
    networks = [n for n in args.networks.split(",") if n]
    bad = sorted(set(networks) - set(NETWORKS))
    if bad:
        p.error(f"unknown network(s) {bad}; known: {list(NETWORKS)}")
    rows: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        work, root = pathlib.Path(tmp), None
        for net in networks:
            rows[net] = {}
            for aug in (False, True):
                rows[net][aug] = train_and_score(net, aug, args.steps, root, work)
                root = root or work / f"{net}_{'aug' if aug else 'noaug'}" / "synthetic"
    print(f"smallest variants, {args.steps} steps of batch 4 at 32x256 on the synthetic demo")
    print("scenes;", end=" ")
    print("validation point mIoU (%) on the 4 demo validation scans, kNN in every column\n")
    print(
        "| network | none | RangeAug | RangePost | RangeAug + RangePost | train s (no aug / aug) |"
    )
    print("|---|---|---|---|---|---|")
    for net, r in rows.items():
        print(
            f"| {net} | {r[False][0]:.1f} | {r[True][0]:.1f} | {r[False][1]:.1f} | "
            f"{r[True][1]:.1f} | {r[False][2]:.0f} / {r[True][2]:.0f} |"
        )
    if args.plot:
        plot(rows, pathlib.Path(args.plot))
        print(f"\nplot written to {common.shown(args.plot)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
