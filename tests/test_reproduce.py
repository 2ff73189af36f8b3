"""`lrmpc reproduce --quick` end to end (a subprocess of the CLI): the project's main job writes every promised file.

Checks the outputs against what the run itself computed (the tables' CSVs equal the
summary's numbers), that solver failures are counted, and the paper's qualitative claims
that hold even in the short (10-run) version: NMPC has the largest scenario-1 error, and
the beyond-the-paper integral action lowers the scenario-1 error of every controller.
"""

import csv
import json
import math
import os
import subprocess
import sys

import pytest

from lrmpc_jax.app import reproduce as R

FIGURES = ["fig1_tracking_X.png", "fig8_integral_action_X.png"]
TABLES = ["table3_timing", "table4_montecarlo", "light_disturbance", "offset_free_integral_action",
          "scenario1_tracking"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The command-line entry point, as a user runs it, in its own process (its compilations do not
    pile up in the test session's process)."""
    out = tmp_path_factory.mktemp("reproduce")
    cmd = [sys.executable, "-m", "lrmpc_jax.app.cli", "reproduce", "--quick", "--no-progress", "--out", str(out)]
    env = dict(os.environ, LRMPC_CACHE_DIR="off")  # a cold run: no persistent cache read or written
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    assert "wrote figures, tables and summary.json" in res.stdout
    with open(out / "summary.json") as fh:
        summary = json.load(fh)
    return out, summary


@pytest.mark.slow
def test_writes_every_file(run):
    out, summary = run
    names = set(os.listdir(out))
    for f in FIGURES:
        assert f in names and os.path.getsize(out / f) > 10_000, f
    assert sum(n.endswith(".png") for n in names) >= 8
    for t in TABLES:
        assert {t + ".md", t + ".csv"} <= names, t
    assert {"summary.json", "report.md"} <= names
    with open(out / "summary.json") as fh:
        on_disk = json.load(fh)
    assert on_disk["settings"]["seed"] == 0 and on_disk["settings"]["quick"] is True
    assert on_disk["settings"]["integral_gain_beyond_paper"] == R.INTEGRAL_GAIN
    report = (out / "report.md").read_text()
    assert "Table IV" in report and "integral action" in report
    with open(out / "compile_stats_reproduce.json") as fh:  # the command's compile and collector breakdown
        stats = json.load(fh)
    assert stats["programs"] > 0 and len(stats["gc"]["collections"]) == 3
    assert stats["gc"]["collections"][0] > 0  # the young generation still runs: only full collections are rarer


@pytest.mark.slow
def test_tables_match_the_summary(run):
    out, summary = run
    with open(out / "table4_montecarlo.csv") as fh:
        rows = {r["controller"]: r for r in csv.DictReader(fh)}
    for name, s in summary["table4_montecarlo"].items():
        assert float(rows[name]["std of mean(X-X_ref)"]) == pytest.approx(s["std_of_mean_error"], rel=1e-12)
        assert int(rows[name]["failed solves"]) == s["failed_solves"]
        assert int(rows[name]["solves"]) == s["total_solves"] == s["n_runs"] * 144
    with open(out / "offset_free_integral_action.csv") as fh:
        rows = {r["controller"]: r for r in csv.DictReader(fh)}
    for name in summary["beyond_paper_integral_action"]:
        assert float(rows[name]["scenario 1 mean |e|"]) == pytest.approx(summary["scenario1"][name]["mean_abs_error"])


@pytest.mark.slow
def test_claims_that_hold_in_the_quick_run(run):
    _, summary = run
    s1 = {n: v["mean_abs_error"] for n, v in summary["scenario1"].items()}
    assert all(math.isfinite(v) for v in s1.values())
    assert max(s1, key=s1.get) == "NMPC"                      # the paper's offset of the nominal controller
    for name, v in summary["beyond_paper_integral_action"].items():
        assert v["scenario1_mean_abs_error"] < v["scenario1_mean_abs_error_without"], name
        assert v["failed_solves"] == 0, name
    for name, t in summary["table3_timing"].items():
        assert 0 < t["min_s"] <= t["mean_s"] <= t["max_s"], name
