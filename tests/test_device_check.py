"""benchmarks/device_check.py (the prepared GPU run), smoke-run on the CPU in its quick mode."""

from __future__ import annotations

import json

import pytest

from benchmarks import device_check


@pytest.mark.slow  # every section of the GPU check, compiled on the CPU
def test_quick_run_writes_every_section(tmp_path, capsys):
    rc = device_check.main(["--quick", "--out", str(tmp_path)])
    res = json.loads((tmp_path / "device_check.json").read_text())
    assert rc == 0, {k: v.get("error") for k, v in res["sections"].items()}
    secs = res["sections"]
    assert list(secs) == list(device_check.SECTIONS)
    # On one backend the "GPU" copy is the CPU itself: float32 must agree exactly.
    assert secs["parity"]["result"]["float32"]["rel_l2"] < 1e-6
    assert 1e-4 < secs["parity"]["result"]["bfloat16"]["rel_l2"] < 0.1
    assert secs["grad"]["result"]["max_rel_l2"] < 1e-6
    rows = secs["forward"]["result"]["rows"]
    assert all(r["ms"] > 0 for r in rows if r["who"] == "ours")
    # the dtype recorded is the model's own: a bfloat16 row really ran in bfloat16
    ours = {(r["dtype"], r["matmul"]) for r in rows if r["who"] == "ours"}
    assert ours == {("float32", "default"), ("float32", "highest"), ("bfloat16", "default")}
    train = secs["train"]["result"]["rows"][0]
    assert train["scans_per_s"] > 0 and (train["dtype"], train["remat"]) == ("float32", False)
    loop = secs["loop"]["result"]
    assert len(loop["alone_s"]) == len(loop["loop_s"]) == 1 and loop["ratio"] > 0
    scan = secs["scan"]["result"]
    assert [r["path"] for r in scan["rows"]] == ["numpy", "device"]
    assert all(r["points_differ"] == 0 and r["program_ms"] > 0 for r in scan["rows"])
    md = (tmp_path / "device_check.md").read_text()
    assert "## train" in md and "| STR Z=2 | 16x64 | 2 |" in md and "## loop" in md
    assert "test 64x256, 16000 points a scan:" in md
    assert md.strip() in capsys.readouterr().out


def test_budget_skips_the_remaining_sections(tmp_path, monkeypatch):
    """The budget logic alone (sections that return at once: what each real one computes is
    the smoke run's business)."""
    ran = []
    fake = {name: (lambda a, name=name: ran.append(name) or {"ran": name}) for name in "abc"}
    monkeypatch.setattr(device_check, "SECTIONS", fake)
    rc = device_check.main(["--quick", "--out", str(tmp_path), "--budget-s", "0"])
    res = json.loads((tmp_path / "device_check.json").read_text())
    assert rc == 0 and ran == ["a"]  # the first always runs
    assert res["sections"]["a"]["result"] == {"ran": "a"}
    assert all("budget" in res["sections"][n]["skipped"] for n in "bc")
    ran.clear()
    device_check.main(["--quick", "--out", str(tmp_path), "--only", "b,c", "--budget-s", "1e9"])
    assert ran == ["b", "c"]
