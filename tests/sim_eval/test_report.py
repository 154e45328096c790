"""`dynamem report` from a fixed JSONL run (tests/sim_eval/data/eval_fixed): numbers, intervals, merging."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from dynamem.sim_eval.report import (
    build_summary,
    load_records,
    newcombe_diff,
    welch_diff,
    wilson,
    write_report,
)
from dynamem.sim_eval.results import MergeConflict

FIXED = Path(__file__).parent / "data" / "eval_fixed"


def test_wilson_and_differences_match_hand_values():
    lo, hi = wilson(2, 3)
    assert (round(lo, 1), round(hi, 1)) == (20.8, 93.9)
    lo, hi = wilson(3, 3)
    assert (round(lo, 1), hi) == (43.9, 100.0)
    assert wilson(0, 4)[0] == 0.0
    # Newcombe: d = 1 - 1/3; wilson(3, 3) = [43.85, 100], wilson(1, 3) = [6.15, 79.23] (in %), so
    # lo = d - sqrt((1 - .4385)^2 + (.7923 - 1/3)^2) = -5.86 and hi = d + sqrt(0 + (1/3 - .0615)^2) = 93.85
    d, lo, hi = newcombe_diff(3, 3, 1, 3)
    assert (round(d, 2), round(lo, 2), round(hi, 2)) == (66.67, -5.86, 93.85)
    # Welch: d = 83.33 - 100; se = sqrt(var([100, 100, 50]) / 3 + 0) = sqrt(833.33 / 3) = 16.667, df = 2,
    # t(0.975, 2) = 4.3027, so the half-width is 71.71
    d, lo, hi = welch_diff([100, 100, 50], [100, 100, 100])
    assert (round(d, 2), round(lo, 2), round(hi, 2)) == (-16.67, -88.38, 55.04)


def test_summary_from_fixed_jsonl():
    records, dups, _ = load_records([FIXED])
    assert len(records) == 18 and dups == 0
    s = build_summary(records)
    pb = s["cells"]["memory"]["PressButtonN"]
    assert pb["n"] == 3 and round(pb["csr"], 2) == 88.89 and round(pb["tsr"], 1) == 66.7
    assert [round(x, 1) for x in pb["tsr_ci"]] == [20.8, 93.9]
    assert round(s["cells"]["control"]["PressButtonN"]["csr"], 2) == 44.44
    three = s["three_arm"]
    assert round(three["PressButtonN"]["d_mc_csr"][0], 2) == 44.44
    assert round(three["PressButtonN"]["d_mz_csr"][0], 2) == 11.11
    assert round(three["PickPlace"]["d_mz_csr"][0], 2) == 16.67
    assert round(three["__macro__"]["csr"]["memory"], 2) == 94.44
    assert round(three["__macro__"]["d_mc_csr"][0], 2) == 22.22
    assert round(three["__macro__"]["d_mz_csr"][0], 2) == 13.89
    assert s["memory_vs_zeroed"] == {"pairs": 6, "identical": 3}
    # serving share of step = serving time / step time: the six control episodes each spent 0.4 s serving and
    # ran 100 + 100 + 80 + 100 + 90 + 110 = 580 steps of 40 ms env + 5 ms policy: 2.4 s / 26.1 s
    o = s["overall"]["control"]
    assert o["steps"] == 580 and o["serving_share_of_step"] == pytest.approx(2.4 / 26.1, rel=1e-9)


def test_report_files(tmp_path):
    md = write_report([FIXED], tmp_path / "rep")
    text = md.read_text()
    assert "## PressButtonN" in text and "## PickPlace" in text
    assert "| memory | scripted | 3 | 88.9 [" in text
    assert "Three-arm comparison (CSR" in text and "Three-arm comparison (TSR" in text
    assert "| PressButtonN | 44.4 | 88.9 | 77.8 | +44.4" in text
    assert "**macro mean** | 72.2 | 94.4 | 80.6 | +22.2 | +13.9 |" in text
    assert "3 of 6 (task, seed) pairs ran identically with the memory masked" in text
    for arm in ("memory", "zeroed", "control"):
        png = tmp_path / "rep" / "plots" / f"{arm}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    js = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert js["duplicates_merged"] == 0 and set(js["arms"]) == {"memory", "zeroed", "control"}


def test_merge_identical_duplicates_and_refuse_conflicts(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(FIXED, a)
    shutil.copytree(FIXED, b)
    records, dups, _ = load_records([a, b])
    assert len(records) == 18 and dups == 18  # the same episodes twice: merged, counted

    # b's PickPlace seed 100 (memory) now disagrees on the outcome -> refused, naming the episode
    changed = 0
    for p in sorted((b / "results").glob("*.jsonl")):
        lines = [json.loads(x) for x in p.read_text().splitlines()]
        for r in lines:
            if (r["arm"], r["task"], r["seed"]) == ("memory", "PickPlace", 100):
                r.update(stages_completed=1, success=False, csr=50.0, tsr=0.0)
                changed += 1
        p.write_text("".join(json.dumps(r) + "\n" for r in lines))
    assert changed == 1
    with pytest.raises(MergeConflict, match=r"arm='memory' task='PickPlace' seed=100.*stages_completed"):
        load_records([a, b])
    res = subprocess.run([sys.executable, "-m", "dynamem.cli", "report", str(a), str(b), "-o", str(tmp_path / "r")],
                         check=False, capture_output=True, text=True)
    assert res.returncode == 2 and "conflicting results" in res.stderr


def test_report_cli_on_fixed_run(tmp_path):
    res = subprocess.run([sys.executable, "-m", "dynamem.cli", "report", str(FIXED), "-o", str(tmp_path / "r")],
                         check=False, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "Three-arm comparison" in res.stdout
    assert (tmp_path / "r" / "report.md").exists()
