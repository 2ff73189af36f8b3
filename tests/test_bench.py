"""The benchmark and report helpers (lrmpc_jax.app.report, lrmpc_jax.app.bench, benchmarks/)."""

import ast
import csv
import io
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import pytest

from lrmpc_jax.app import bench, report, reproduce

ROOT = Path(__file__).resolve().parents[1]

PIN_SCRIPT = textwrap.dedent(
    """
    import json, os
    from lrmpc_jax.app import report
    report.pin_to_core(min(os.sched_getaffinity(0)))
    import jax.numpy as jnp, lrmpc_jax as lj
    prob = lj.paper_problem()
    sol = lj.LRMPC(prob).solve(prob.x0, jnp.full(5, 0.71), jnp.full(5, 25.0))
    print(json.dumps({"affinity": sorted(os.sched_getaffinity(0)), "converged": bool(sol.converged),
                      "machine_affinity": report.machine_info()["affinity"]}))
    """
)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux-only")
def test_pin_to_core_in_a_fresh_process():
    first = min(os.sched_getaffinity(0))
    out = subprocess.run([sys.executable, "-c", PIN_SCRIPT], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    assert rec["affinity"] == [first] and rec["machine_affinity"] == [first]
    assert rec["converged"]


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux-only")
def test_pin_to_core_refuses_after_jax_started():
    jax.devices()  # the test session's backend is running
    assert report.backend_started()
    before = os.sched_getaffinity(0)
    with pytest.raises(RuntimeError, match="before JAX"):
        report.pin_to_core.__wrapped__(min(before))
    assert os.sched_getaffinity(0) == before
    assert bench.pin_to_core is report.pin_to_core


def test_one_table_iii_and_one_table_writer():
    assert reproduce.PAPER_TABLE3 is report.PAPER_TABLE3 is bench.PAPER_TABLE3
    assert report.PAPER_TABLE3["NMPC"][1] == 0.014 and report.PAPER_TABLE3["RNMPC"][1] == 1.85
    assert report.PAPER_TABLE3["LRMPC"][1] == 0.01
    assert report.paper_table3_ms("LRMPC") == pytest.approx({"min": 0.01, "mean": 10.0, "max": 90.0})
    assert reproduce.write_table is report.write_table


def test_markdown_table_and_write_table(tmp_path):
    md = report.markdown_table(["a", "mean |e|", "b"], [["x", 0.123456, None], ["y", 3, float("nan")],
                                                      ["z", True, 1.5e-7]], digits=3)
    lines = md.splitlines()
    assert lines[0] == "| a | mean \\|e\\| | b |" and lines[1] == "|---|---|---|"
    assert lines[2] == "| x | 0.123 | - |" and lines[3] == "| y | 3 | - |" and lines[4] == "| z | yes | 1.5e-07 |"
    text = report.write_table(str(tmp_path), "t", ["k", "v"], [["a", 0.5]])
    assert (tmp_path / "t.md").read_text() == text + "\n"
    assert list(csv.reader(io.StringIO((tmp_path / "t.csv").read_text()))) == [["k", "v"], ["a", "0.5"]]


def test_emitter_lines(tmp_path):
    buf = io.StringIO()
    em = report.Emitter(buf, str(tmp_path / "x.jsonl"), common={"smoke": True})
    a = em.emit("t_jax", [1.0, 3.0, 2.0], controller="LRMPC", implementation="jax", extra=jax.numpy.asarray(2.5))
    b = em.emit("t_scipy", [10.0], controller="LRMPC", implementation="scipy", nan=float("nan"))
    r = em.ratio("speedup_t", "LRMPC", b, a, target=4.0)
    em.close()
    recs = report.parse_json_lines(buf.getvalue() + "not json\n")
    assert [x["name"] for x in recs] == ["t_jax", "t_scipy", "speedup_t"]
    assert recs[0]["median"] == 2.0 and recs[0]["n"] == 3 and recs[0]["extra"] == 2.5 and recs[0]["smoke"]
    assert recs[1]["nan"] is None and "machine" in recs[1] and "loadavg" in recs[1]
    assert r["median"] == 5.0 and r["meets_target"] and r["unit"] == "x"
    assert report.parse_json_lines((tmp_path / "x.jsonl").read_text()) == recs


def test_compile_timer_counts_compiles_only():
    f = jax.jit(lambda x: jax.numpy.sin(x) * 3.0 + 1.0)
    with report.CompileTimer() as ct:
        report.block(f(jax.numpy.ones(7)))
    assert ct.compiles >= 1 and ct.seconds > 0 and ct.backend_s <= ct.seconds
    with report.CompileTimer() as again:
        report.block(f(jax.numpy.ones(7)))
    assert again.compiles == 0 and again.seconds == 0.0


def test_strong_types_removes_weak_types():
    w = {"a": jax.numpy.asarray(1.0), "b": jax.numpy.zeros(3)}
    assert jax.typeof(w["a"]).weak_type
    s = report.strong_types(w)
    assert not any(jax.typeof(v).weak_type for v in s.values())
    assert float(s["a"]) == 1.0 and s["b"].dtype == w["b"].dtype


def test_parse_only_and_sizes():
    assert bench.parse_only(None) == (list(bench.BENCHES), list(bench.CONTROLLERS))
    assert bench.parse_only(["per_sample,lrmpc"]) == (["per_sample"], ["LRMPC"])
    with pytest.raises(ValueError, match="unknown"):
        bench.parse_only("nonsense")
    for mode in ("full", "quick", "smoke"):
        sz = bench.Sizes.of(mode)
        assert set(sz.s_states) <= set(sz.j_states) and sz.nps and sz.nthetas and sz.mc_sizes


def test_markdown_of_records():
    m = report.machine_info()
    base = {"machine": m, "loadavg": [0.1, 0.2, 0.3], "unit": "ms", "n": 1, "min": 1.0, "max": 1.0, "mean": 1.0}
    recs = [{**base, "name": "suite_start", "controller": "-", "implementation": "-", "median": 0.0, "mode": "smoke"},
            {**base, "name": "per_sample", "controller": "LRMPC", "implementation": "jax", "median": 0.2,
             "n_states": 3, "paper_matlab_ms": report.paper_table3_ms("LRMPC")},
            {**base, "name": "speedup_per_sample", "controller": "LRMPC", "implementation": "scipy/jax",
             "median": 60.0, "ratio_of_medians": 60.0, "ratio_of_means": 55.0, "target": 50.0, "meets_target": True,
             "ratio_core": 80.0}]
    md = bench.markdown(recs)
    assert "Smoke run" in md and "| LRMPC | jax | 1 | 1 | 1 | 0.2 |" in md and "0.01 / 10 / 90" in md
    assert "| per_sample | LRMPC | 60 | 55 | >= 50 | yes | against the jitted core: 80 |" in md


def test_the_library_does_not_import_the_app_layer():
    code = "import sys, lrmpc_jax; print(sorted(m for m in sys.modules if m.startswith('lrmpc_jax.app')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def _private_uses(path):
    """Imports of private names/modules and private attributes of imported modules in a source file."""
    tree = ast.parse(path.read_text())
    bad, modules = [], set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                modules.add((a.asname or a.name).split(".")[0])
                if any(p.startswith("_") for p in a.name.split(".")):
                    bad.append(a.name)
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if mod in ("__future__", "_common"):
                continue
            if any(p.startswith("_") for p in mod.split(".")):
                bad.append(mod)
            bad += [f"{mod}.{a.name}" for a in node.names if a.name.startswith("_")]
            modules.update(a.asname or a.name for a in node.names)
        elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            if isinstance(node.value, ast.Name) and node.value.id in modules | {"jax", "lj", "np", "jnp"}:
                bad.append(f"{node.value.id}.{node.attr}")
    return bad


@pytest.mark.parametrize("path", sorted((ROOT / "benchmarks").glob("*.py")) + [ROOT / "lrmpc_jax/app/bench.py",
                                                                             ROOT / "lrmpc_jax/app/report.py"],
                         ids=lambda p: p.name)
def test_benchmarks_use_the_public_api_only(path):
    assert "jax._src" not in path.read_text()
    assert _private_uses(path) == []
