"""benchmarks/run_all.py: one section per script, `--only` keeps the other sections."""

from __future__ import annotations

import pathlib

import pytest

from benchmarks import run_all

DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "semantickitti"


def test_every_benchmark_script_is_registered():
    scripts = {p.stem for p in (run_all.REPO / "benchmarks").glob("*.py")}
    scripts -= {"run_all", "__main__", "__init__"}
    registered = {b.name.removesuffix("_default_malloc") for b in run_all.BENCHES}
    assert registered == scripts


@pytest.mark.skipif(not DATA.exists(), reason=f"real SemanticKITTI sample not found at {DATA}")
def test_only_regenerates_the_named_section(tmp_path):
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
    with pytest.raises(SystemExit):
        run_all.main(["--only", "nonexistent", "--out", str(out)])
