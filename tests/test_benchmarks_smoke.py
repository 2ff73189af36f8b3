"""Every ``benchmarks/*.py --smoke`` runs (a new script is covered automatically).

Each script (files starting with ``_`` are helpers and skipped) runs in its own
subprocess with ``--smoke`` and a timeout; the test asserts exit status 0 and at
least one JSON line on stdout. The scripts are started together from a module
fixture, ``LRMPC_SMOKE_JOBS`` (default 2) at a time, so the file takes about as
long as the slowest scripts rather than their sum (mostly compilation: about a
minute and a half on an idle 2-core CPU).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.name for p in (ROOT / "benchmarks").glob("*.py") if not p.name.startswith("_"))
TIMEOUT_S = 600
JOBS = max(1, int(os.environ.get("LRMPC_SMOKE_JOBS", "2")))
#: started first, longest first (CPU seconds of each --smoke alone, session 17: 39, 18, 18, 18, 12,
#: 11, 11; the others 3-9), so that the two job slots finish together
LONGEST_FIRST = ("bench_compile.py", "bench_cstr.py", "bench_suite.py", "stress_cache.py", "bench_qp.py",
                 "bench_stress.py", "bench_tuning.py")

pytestmark = pytest.mark.slow


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["LRMPC_CACHE_DIR"] = "off"  # measure nothing from a cache, write none
    return env


def _run(script):
    t0 = time.perf_counter()
    try:
        p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--smoke"], cwd=ROOT, env=_env(),
                           capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired as e:
        err = e.stderr or b""
        return None, time.perf_counter() - t0, (err.decode(errors="replace") if isinstance(err, bytes) else err)[-3000:]
    return p, time.perf_counter() - t0, p.stderr[-3000:]


@pytest.fixture(scope="module")
def smoke_runs(request):
    selected = {item.callspec.params["script"] for item in request.session.items
                if item.module is request.module and "script" in getattr(getattr(item, "callspec", None), "params", {})}
    order = sorted(selected, key=lambda s: (s not in LONGEST_FIRST, LONGEST_FIRST.index(s) if s in LONGEST_FIRST
                                            else 0, s))
    pool = ThreadPoolExecutor(max_workers=JOBS)
    futures = {s: pool.submit(_run, s) for s in order}
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


def test_the_scripts_are_found():
    assert {"bench_nmpc.py", "bench_lrmpc.py", "bench_rnmpc.py", "bench_suite.py", "bench_compare.py"} <= set(SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS)
def test_smoke(script, smoke_runs):
    p, wall, err = smoke_runs[script].result()
    assert p is not None, f"{script} --smoke ran past {TIMEOUT_S} s:\n{err}"
    assert p.returncode == 0, f"{script} --smoke exited {p.returncode} after {wall:.0f} s:\n{err}"
    records = []
    for line in p.stdout.splitlines():
        if line.startswith("{"):
            try:
                records.append(json.loads(line))
            except ValueError:
                pass
    assert records, f"{script} --smoke printed no JSON line:\n{p.stdout[-2000:]}"
