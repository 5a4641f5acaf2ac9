"""The paper's robustness claim for RangeAug (§3.2) at demo scale, scored as Robo3D scores.

    python benchmarks/robustness.py                          # 3 variants x 3 seeds, 270 steps
    python benchmarks/robustness.py --seeds 0 --steps 80     # the reduced run recorded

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


def run_config(variant: str, seed: int, steps: int, root: pathlib.Path | None):
    from configs import demo
    from rangeformer_jax.data import corruptions

    c = demo.get_config("tiny")
    if variant == "none":
        c.data.range_aug_probs = (0.0, 0.0, 0.0, 0.0)
    if variant == "+corrupt":
        c.data.corruptions = corruptions.AUGMENTATIONS
        c.data.corruption_prob = 0.5
    c.train.seed = seed
    c.eval.every_steps = 0
    return common.short_run(c, steps, root)


def train_and_score(variant, seed, steps, root, work: pathlib.Path):
    """(robustness result, training seconds) of one run."""
    from rangeformer_jax import inference, robustness

    workdir = work / f"{variant}_{seed}"
    c = run_config(variant, seed, steps, root)
    seconds = common.train_quietly(c, workdir)
    pred = inference.Predictor.from_workdir(workdir, "latest")
    res = robustness.evaluate_robustness(pred, pred.config.data, "val", progress=False)
    return res, seconds


def _stat(xs) -> str:
    xs = np.asarray(xs, np.float64)
    if xs.size == 1:
        return f"{xs[0]:.1f}"
    return f"{xs.mean():.1f} ± {xs.std(ddof=1):.1f}"


def main(argv=None) -> int:
    from rangeformer_jax import robustness

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=270, help="training steps per run")
    args = p.parse_args(argv)
    rows = {v: {"clean": [], "mCE": [], "mRR": [], "s": []} for v in VARIANTS}
    per_corruption = {v: [] for v in VARIANTS}
    with tempfile.TemporaryDirectory() as tmp:
        work, root = pathlib.Path(tmp), None
        for seed in args.seeds:
            results = {}
            for v in VARIANTS:
                results[v], secs = train_and_score(v, seed, args.steps, root, work)
                root = root or work / f"{v}_{seed}" / "synthetic"
                rows[v]["s"].append(secs)
            base = {"clean": results["none"]["clean_miou"]}
            base.update({c: x["miou"] for c, x in results["none"]["corruptions"].items()})
            for v, res in results.items():
                model = {"clean": res["clean_miou"]}
                model.update({c: x["miou"] for c, x in res["corruptions"].items()})
                scores = robustness.robo3d_scores(model, base)
                rows[v]["clean"].append(res["clean_miou"])
                rows[v]["mCE"].append(100 * scores["mCE"])
                rows[v]["mRR"].append(100 * scores["mRR"])
                per_corruption[v].append(model)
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
