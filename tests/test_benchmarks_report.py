"""benchmarks/run_all.py: one section per script, `--only` keeps the other sections."""

from __future__ import annotations

import dataclasses
import sys

import pytest

from benchmarks import common, run_all


def test_every_benchmark_script_is_registered():
    scripts = {p.stem for p in (run_all.REPO / "benchmarks").glob("*.py")}
    scripts -= {"run_all", "__main__", "__init__", "common"}
    registered = {b.name.removesuffix("_default_malloc") for b in run_all.BENCHES}
    assert registered == scripts


def test_only_regenerates_the_named_section(tmp_path, kitti_root, monkeypatch):
    # The script finds the sample where the tests do ($RANGEFORMER_SHARED_DATA).
    monkeypatch.setenv("RANGEFORMER_SHARED_DATA", str(kitti_root.parent))
    out = tmp_path / "BENCHMARKS.md"
    kept = "<!-- bench:pipeline -->\n## old pipeline section\nfigures\n<!-- /bench:pipeline -->\n"
    manual = run_all.MANUAL + "\n## Demo run\nhand-written\n"
    out.write_text("# Benchmarks\nold header\n\n" + kept + "\n" + manual)
    rc = run_all.main(["--only", "projection", "--quick", "--out", str(out)])
    text = out.read_text()
    assert rc == 0
    sections = run_all._sections(text)
    assert set(sections) == {"projection", "pipeline"}
    assert sections["pipeline"] == kept  # untouched
    proj = sections["projection"]
    assert (
        "| 64x2048 |" in proj
        and "target: >= 3x" in proj
        and "python benchmarks/projection.py" in proj
    )
    assert text.index("bench:projection") < text.index("bench:pipeline")  # registry order
    assert "old header" not in text and "Machine:" in text
    assert text.endswith(manual) and "machine reference" in proj
    assert str(common.REPO) not in text  # no absolute paths of this machine
    with pytest.raises(SystemExit):
        run_all.main(["--only", "nonexistent", "--out", str(out)])


def test_a_script_whose_interpreter_is_absent_keeps_its_section(tmp_path, monkeypatch):
    # gpu_memory runs under its own environment (.venv-gpu-aot); without it, `--only` must
    # keep the recorded section rather than overwrite it with a failure.
    env = "RANGEFORMER_TEST_NO_SUCH_PYTHON"
    monkeypatch.delenv(env, raising=False)
    bench = dataclasses.replace(run_all.BY_NAME["gpu_memory"], python=(env, "no/such/python"))
    monkeypatch.setitem(run_all.BY_NAME, "gpu_memory", bench)
    assert run_all.interpreter(bench) is None
    assert run_all.interpreter(run_all.BY_NAME["model"]) == sys.executable
    out = tmp_path / "BENCHMARKS.md"
    kept = "<!-- bench:gpu_memory -->\n## recorded\n1.97 GB\n<!-- /bench:gpu_memory -->\n"
    out.write_text("# Benchmarks\n\n" + kept)
    assert run_all.main(["--only", "gpu_memory", "--out", str(out)]) == 0
    assert run_all._sections(out.read_text())["gpu_memory"] == kept
    fake = tmp_path / "python"
    fake.write_text("")
    monkeypatch.setenv(env, str(fake))
    assert run_all.interpreter(bench) == str(fake)


def test_a_gpu_section_is_kept_without_a_gpu(tmp_path, monkeypatch):
    assert run_all.BY_NAME["device_check"].backend == "gpu"
    assert run_all.BY_NAME["model"].backend == "cpu"  # its peer is torch on the CPU
    monkeypatch.setattr(run_all, "_backend", lambda: "cpu")
    ran = []
    monkeypatch.setattr(run_all, "run", lambda *a, **k: ran.append(a) or ("", True))
    out = tmp_path / "BENCHMARKS.md"
    kept = "<!-- bench:device_check -->\n## recorded on an H100\n<!-- /bench:device_check -->\n"
    out.write_text("# Benchmarks\n\n" + kept)
    assert run_all.main(["--only", "device_check", "--out", str(out)]) == 0
    assert not ran and run_all._sections(out.read_text())["device_check"] == kept


def test_edits_made_while_a_section_runs_are_kept(tmp_path, monkeypatch):
    # A section runs for up to an hour; another section regenerated (or the manual part
    # edited) meanwhile must survive: the report is read after the run, not before.
    out = tmp_path / "BENCHMARKS.md"
    out.write_text("# Benchmarks\n\n<!-- bench:aot -->\nold aot\n<!-- /bench:aot -->\n")
    newer = "<!-- bench:aot -->\nnew aot\n<!-- /bench:aot -->\n"

    def meanwhile(bench, *a, **k):
        out.write_text(f"# Benchmarks\n\n{newer}\n{run_all.MANUAL}\nhand-written\n")
        return f"<!-- bench:{bench.name} -->\nfresh\n<!-- /bench:{bench.name} -->\n", True

    monkeypatch.setattr(run_all, "run", meanwhile)
    monkeypatch.setattr(run_all, "_backend", lambda: "cpu")
    assert run_all.main(["--only", "precision", "--out", str(out)]) == 0
    sections = run_all._sections(out.read_text())
    assert sections["aot"] == newer and "fresh" in sections["precision"]
    assert out.read_text().endswith("hand-written\n")


def test_shared_data_root_honours_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("RANGEFORMER_SHARED_DATA", str(tmp_path))
    assert common.shared_data_root() == tmp_path
    assert common.kitti_root() == tmp_path / "semantickitti"
    monkeypatch.delenv("RANGEFORMER_SHARED_DATA")
    assert common.shared_data_root() == common.REPO.parent / "shared" / "data"


def test_timed_is_the_median_after_warm_up():
    calls = []
    r = common.timed(lambda: calls.append(len(calls)) or len(calls), 5, warmup=2)
    assert len(calls) == 7 and r.repeats == 5 and r.result == 7
    assert r.wall >= 0 and r.cpu >= 0
    with pytest.raises(ValueError, match="repeats"):
        common.timed(lambda: None, 0)


def test_shown_paths_are_relative_to_the_repository(tmp_path):
    assert common.shown(common.OUT_DIR / "x.png") == "benchmarks/out/x.png"
    assert common.shown(tmp_path) == str(tmp_path)


def test_cpu_inference_chooses_the_fastest_backend_within_tolerance(capsys):
    """benchmarks/cpu_inference.py's rule: the best geometric-mean speed-up over xla
    among the backends measured everywhere whose outputs stay within 1e-5 of xla's."""
    from benchmarks import cpu_inference as ci

    args = ci.parse_args(["--variants", "base", "--sizes", "64x512,64x2048"])
    cells = [("base", (64, 512)), ("base", (64, 2048))]
    ms = {"xla": (100, 400), "ynnpack": (90, 380), "onnxruntime": (50, 200), "xnnpack": (80,)}
    res = {n: {c: {"ms": t} for c, t in zip(cells, times, strict=False)} for n, times in ms.items()}
    worst = {"xla": 0.0, "ynnpack": 6e-7, "onnxruntime": 3e-5, "xnnpack": 0.0}
    # onnxruntime is faster but outside the tolerance; xnnpack missed a size
    assert ci.choose_default(res, worst, args) == "ynnpack"
    res["peer"] = {c: {"ms": 2 * t} for c, t in zip(cells, (90, 380), strict=True)}
    ci.target_line(res, "ynnpack", args)
    assert "2x the HF peer at 64x512 and 64x2048: met (64x512 2.00x" in capsys.readouterr().out
    worst["ynnpack"] = 2e-5
    assert ci.choose_default(res, worst, args) == "xla"

    # A backend that compiled xla's program is faster by noise alone: never chosen, and
    # its time difference is the noise another backend must beat.
    def run(times, prog):
        return {c: {"ms": t, "program": prog} for c, t in zip(cells, times, strict=True)}

    res.update(xla=run((100, 400), "p"), xnnpack=run((70, 300), "p"), ynnpack=run((90, 380), "q"))
    worst["ynnpack"] = 6e-7
    assert ci.choose_default(res, worst, args) == "xla"  # ynnpack's 1.08x < the 1.43x noise
    res["ynnpack"] = run((60, 200), "q")
    assert ci.choose_default(res, worst, args) == "ynnpack"
