"""--mode=robustness (rangeformer_jax/robustness.py): Robo3D's scores and the corrupted runs.

The scores are checked against `calculate_mCE` / `calculate_mRR` executed from Robo3D's
GET_STARTED.md code blocks (../shared/reference/robo3d), the run on the session's trained
model (conftest.trained_run) and on a released-layout copy written here.
"""

from __future__ import annotations

import json
import pathlib
import re

import numpy as np
import pytest

from rangeformer_jax import evaluation, inference, robustness
from rangeformer_jax.data import corruptions as C
from rangeformer_jax.data import datasets
from rangeformer_jax.data import labels as L

GET_STARTED = (
    pathlib.Path(__file__).resolve().parents[1].parent
    / "shared" / "reference" / "robo3d" / "GET_STARTED.md"
)  # fmt: skip


def _get_started_namespace() -> dict:
    """Every python code block of GET_STARTED.md that defines a function or a score dict,
    executed: calculate_mCE, calculate_mRR and the published baseline rows."""
    if not GET_STARTED.is_file():
        pytest.skip(f"{GET_STARTED} not found (../shared/reference/robo3d absent)")
    blocks = re.findall(r"```python\n(.*?)```", GET_STARTED.read_text(), re.S)
    ns: dict = {"np": np}
    rows = {}
    for block in blocks:
        code = "\n".join(line[2:] if line.startswith("  ") else line for line in block.splitlines())
        if "def calculate_" in code:
            exec(code, ns)  # noqa: S102 - the reference's own code, run as it documents
        elif re.match(r"\s*\w+ = \{", code):
            row: dict = {}
            exec(code, {}, row)  # noqa: S102
            rows.setdefault(next(iter(row)), []).append(next(iter(row.values())))
    ns["rows"] = rows
    return ns


def test_scores_equal_robo3d_calculate_mce_mrr():
    ns = _get_started_namespace()
    kitti, nusc = ns["rows"]["MinkUNet_18_cr10"][0], ns["rows"]["MinkUNet_18_cr10"][-1]
    # Our baselines are the published rows, the order of the keys included.
    assert {k: [v] for k, v in robustness.MINKUNET18[C.KITTI].items()} == kitti
    assert {k: [v] for k, v in robustness.MINKUNET18[C.NUSCENES].items()} == nusc
    rng = np.random.default_rng(0)
    for base in (kitti, nusc):
        model = {k: [float(rng.uniform(20, 80))] for k in base}
        mce, ce = ns["calculate_mCE"](model, base)
        mrr, rr = ns["calculate_mRR"](model)
        ours = robustness.robo3d_scores(
            {k: v[0] for k, v in model.items()}, {k: v[0] for k, v in base.items()}
        )
        assert ours["mCE"] == pytest.approx(mce, rel=1e-12)
        assert ours["mRR"] == pytest.approx(mrr, rel=1e-12)
        np.testing.assert_allclose(np.round(np.array(list(ours["CE"].values())) * 100, 2), ce)
        np.testing.assert_allclose(np.round(np.array(list(ours["RR"].values())) * 100, 2), rr)
    # The baseline against itself: CE 100 % everywhere; its mRR is the documented 81.90 %.
    own = robustness.robo3d_scores(robustness.MINKUNET18[C.KITTI], robustness.MINKUNET18[C.KITTI])
    assert own["mCE"] == pytest.approx(1.0) and round(100 * own["mRR"], 2) == 81.90


pytestmark_group = pytest.mark.xdist_group("trained_run")


@pytest.fixture(scope="module")
def on_the_fly(trained_run):
    """The robustness run of the trained model, as --mode=robustness makes it, and the
    corrupted scans it scored: {(corruption, severity, scan index): scan}."""
    cfg, workdir, _ = trained_run
    import time

    scored, make_loader = {}, robustness.corrupted_loader

    def recording(ds, corruption, severity, seed):
        load = make_loader(ds, corruption, severity, seed)

        def recorded(index, record):
            scored[corruption, severity, index] = scan = load(index, record)
            return scan

        return recorded

    t = time.perf_counter()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(robustness, "corrupted_loader", recording)
        result = robustness.robustness_workdir(None, workdir, visualize=True)
    print(f"robustness run: {time.perf_counter() - t:.1f} s")
    return cfg, workdir, result, scored


@pytestmark_group
def test_robustness_mode_on_trained_run(on_the_fly, capsys):
    cfg, workdir, result, _ = on_the_fly
    predictor = inference.Predictor.from_workdir(workdir)
    clean = evaluation.evaluate(predictor, cfg.data, "val", progress=False)
    # The one evaluator: the clean row is --mode=eval's number to the last digit.
    assert result["clean_miou"] == 100.0 * clean["point_miou"]
    # All 8 generated: Robo3D's mCE / mRR, without the partial-table note.
    assert list(result["corruptions"]) == list(C.CORRUPTIONS) and not result["not_scored"]
    assert result["complete"]
    for c, v in result["corruptions"].items():
        assert set(v["severities"]) == set(C.SEVERITIES)
        assert v["miou"] == pytest.approx(np.mean(list(v["severities"].values())))
        base = robustness.MINKUNET18[C.KITTI][c]
        assert v["CE"] == pytest.approx((100 - v["miou"]) / (100 - base))
        assert v["RR"] == pytest.approx(v["miou"] / result["clean_miou"])
    # Corruptions change what the model sees: not every corrupted copy scores the clean mIoU.
    assert any(
        s != result["clean_miou"] for v in result["corruptions"].values()
        for s in v["severities"].values()
    )  # fmt: skip
    stem = f"robustness_{result['settings']['split']}"
    written = json.loads((workdir / "eval" / f"{stem}.json").read_text())
    assert written["mCE"] == result["mCE"] and written["table"] == result["table"]
    assert "mCE" in result["table"] and "not Robo3D's mCE" not in result["table"]
    # A partial run (eval.robustness_corruptions a subset) still says so.
    seven = {c: v for c, v in result["corruptions"].items() if c != "snow"}
    partial = {**result, "complete": False, "corruptions": seven}
    assert "(over 7 of 8: not Robo3D's mCE)" in robustness.table(partial)
    assert (workdir / "eval" / "viz" / "corruptions.png").stat().st_size > 10000


@pytestmark_group
def test_released_layout_reads_as_the_generated_copies(on_the_fly, tmp_path):
    """A released-layout copy written from the corrupted copies the generated run scored
    (noise labels written as Robo3D's raw ids 21 / 22 / 23) scores as that run, complete
    with all 8."""
    cfg, workdir, generated, scored = on_the_fly
    ds = datasets.get(cfg.data.dataset)
    records = ds.scan_records(cfg.data, "val")
    assert len(scored) == len(C.CORRUPTIONS) * len(C.SEVERITIES) * len(records)
    inv = L.SEMANTIC_KITTI.inverse_lut()
    root = tmp_path / "kitti_c"
    for c in C.CORRUPTIONS:
        for s in C.SEVERITIES:
            out = root / c / s
            (out / "velodyne").mkdir(parents=True)
            (out / "labels").mkdir()
            for i, rec in enumerate(records):
                scan = scored[c, s, i]
                pts, sem = scan["points"], scan["semantic"]
                raw = inv[sem].astype(np.uint32)
                raw[sem == 0] = np.array([0, 21, 22, 23], np.uint32)[
                    np.arange((sem == 0).sum()) % 4
                ]
                pts.astype(np.float32).tofile(out / "velodyne" / f"{rec.frame}.bin")
                raw.tofile(out / "labels" / f"{rec.frame}.label")
    predictor = inference.Predictor.from_workdir(workdir)
    released = robustness.evaluate_robustness(predictor, cfg.data, "val", root=root,
                                              progress=False)  # fmt: skip
    assert released["complete"] and released["clean_miou"] == generated["clean_miou"]
    assert list(released["corruptions"]) == list(generated["corruptions"])
    for c, v in generated["corruptions"].items():
        assert released["corruptions"][c]["severities"] == pytest.approx(v["severities"])
    print(released["table"])
