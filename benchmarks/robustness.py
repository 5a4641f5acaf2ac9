"""The paper's robustness claim for RangeAug (§3.2) at demo scale, scored as Robo3D scores.

    python benchmarks/robustness.py                          # 3 variants x 3 seeds, 270 steps
    python benchmarks/robustness.py --steps 80               # the reduced run recorded
    python benchmarks/robustness.py --seeds 0 --steps 5 --networks squeezeseg  # smoke run

The paper says RangeAug "increases both accuracy and robustness" but measures accuracy
only. Here the demo's tiny RangeFormer (configs/demo.py: synthetic scenes, 32x256, batch 2)
is trained per seed three ways, the same steps each:

  none        CommonAug only (RangeAug's four probabilities 0)
  rangeaug    CommonAug + RangeAug (the demo's default)
  +corrupt    CommonAug + RangeAug + Robo3D corruptions as augmentation
              (data.corruptions: every generated type, all severities, probability 0.5)

and each model goes through `robustness.evaluate_robustness` on the demo's validation
scans (the one evaluator; corrupted copies generated on the fly with seed 0): clean
mIoU, mCE against the same seed's `none` model (Robo3D's CE with that model as the
baseline) and mRR, over Robo3D's 8 corruptions. Prints mean ± standard deviation over
the seeds (the spread: one number per seed, shown too).

Then every other network of the demo-scale benchmarks (``common.DEMO_NETWORKS``: FIDNet,
CENet, RangeNet++'s DarkNet21, SqueezeSeg, SqueezeSegV2, SalsaNext; ``--networks``) is
trained once the `rangeaug` way with the first seed and scored the same way, its mCE
against that seed's `none` RangeFormer: Robo3D's table of range-view networks, at demo
scale.
"""

from __future__ import annotations

import argparse
import pathlib
import tempfile

import numpy as np

try:  # puts the repository on sys.path (benchmarks/common.py)
    from benchmarks import common
except ModuleNotFoundError:  # run as `python benchmarks/robustness.py`
    import common

VARIANTS = ("none", "rangeaug", "+corrupt")


def run_config(variant: str, seed: int, steps: int, root: pathlib.Path | None, network: str):
    from configs import demo
    from rangeformer_jax.data import corruptions

    c = common.demo_network(demo.get_config("tiny"), network)
    if variant == "none":
        c.data.range_aug_probs = (0.0, 0.0, 0.0, 0.0)
    if variant == "+corrupt":
        c.data.corruptions = corruptions.AUGMENTATIONS
        c.data.corruption_prob = 0.5
    c.train.seed = seed
    c.eval.every_steps = 0
    return common.short_run(c, steps, root)


def train_and_score(variant, seed, steps, root, work: pathlib.Path, network="rangeformer"):
    """(robustness result, training seconds) of one run."""
    from rangeformer_jax import inference, robustness

    workdir = work / f"{network}_{variant}_{seed}"
    c = run_config(variant, seed, steps, root, network)
    seconds = common.train_quietly(c, workdir)
    pred = inference.Predictor.from_workdir(workdir, "latest")
    res = robustness.evaluate_robustness(pred, pred.config.data, "val", progress=False)
    return res, seconds


def _stat(xs) -> str:
    xs = np.asarray(xs, np.float64)
    if xs.size == 1:
        return f"{xs[0]:.1f}"
    return f"{xs.mean():.1f} ± {xs.std(ddof=1):.1f}"


def _miou(res) -> dict:
    """{"clean": mIoU, corruption: mean mIoU over severities} of a robustness result."""
    return {"clean": res["clean_miou"], **{c: x["miou"] for c, x in res["corruptions"].items()}}


def main(argv=None) -> int:
    from rangeformer_jax import robustness

    others = [n for n in common.DEMO_NETWORKS if n != "rangeformer"]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=270, help="training steps per run")
    p.add_argument("--networks", default=",".join(others),
                   help=f"networks beside RangeFormer, trained once: some of {others}")  # fmt: skip
    args = p.parse_args(argv)
    networks = [n for n in args.networks.split(",") if n]
    bad = sorted(set(networks) - set(others))
    if bad:
        p.error(f"unknown network(s) {bad}; known: {others}")
    rows = {v: {"clean": [], "mCE": [], "mRR": [], "s": []} for v in VARIANTS}
    per_corruption = {v: [] for v in VARIANTS}
    first = args.seeds[0]
    with tempfile.TemporaryDirectory() as tmp:
        work, root = pathlib.Path(tmp), None
        for seed in args.seeds:
            results = {}
            for v in VARIANTS:
                results[v], secs = train_and_score(v, seed, args.steps, root, work)
                root = root or work / f"rangeformer_{v}_{seed}" / "synthetic"
                rows[v]["s"].append(secs)
            base = _miou(results["none"])
            if seed == first:
                first_base, first_rangeaug = base, (results["rangeaug"], rows["rangeaug"]["s"][0])
            for v, res in results.items():
                model = _miou(res)
                scores = robustness.robo3d_scores(model, base)
                rows[v]["clean"].append(res["clean_miou"])
                rows[v]["mCE"].append(100 * scores["mCE"])
                rows[v]["mRR"].append(100 * scores["mRR"])
                per_corruption[v].append(model)
        nets = {"rangeformer": first_rangeaug}
        for net in networks:
            nets[net] = train_and_score("rangeaug", first, args.steps, root, work, net)
    n = len(args.seeds)
    print(f"tiny RangeFormer, {args.steps} steps of batch 2 at 32x256 on the synthetic demo "
          f"scenes, seeds {args.seeds};")  # fmt: skip
    print("robustness on the 4 demo validation scans, corruptions generated on the fly (seed 0),")
    print("Robo3D's 8 corruptions; mCE against each seed's `none` run\n")
    spread = "mean ± std over seeds" if n > 1 else "one seed"
    print(f"| variant | clean mIoU % | mCE % | mRR % | train s | ({spread}) |")
    print("|---|---|---|---|---|---|")
    for v, r in rows.items():
        per_seed = ", ".join(f"{x:.1f}" for x in r["mCE"])
        print(f"| {v} | {_stat(r['clean'])} | {_stat(r['mCE'])} | {_stat(r['mRR'])} | "
              f"{np.mean(r['s']):.0f} | mCE per seed: {per_seed} |")  # fmt: skip
    print("\nmean corruption mIoU % (over seeds):\n")
    names = [c for c in per_corruption["none"][0] if c != "clean"]
    print("| variant | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for v, models in per_corruption.items():
        vals = [np.mean([m[c] for m in models]) for c in names]
        print(f"| {v} | " + " | ".join(f"{x:.1f}" for x in vals) + " |")
    print(f"\nevery network, trained the `rangeaug` way ({args.steps} steps, seed {first}; "
          "smallest variants),")  # fmt: skip
    print(f"mCE against the seed-{first} `none` RangeFormer; corruption mIoU % per type:\n")
    print("| network | clean mIoU % | mCE % | mRR % | " + " | ".join(names) + " | train s |")
    print("|---|---|---|---|" + "---|" * len(names) + "---|")
    for net, (res, secs) in nets.items():
        model = _miou(res)
        scores = robustness.robo3d_scores(model, first_base)
        vals = " | ".join(f"{model[c]:.1f}" for c in names)
        print(f"| {net} | {model['clean']:.1f} | {100 * scores['mCE']:.1f} | "
              f"{100 * scores['mRR']:.1f} | {vals} | {secs:.0f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
