import gc
import os

# One OpenBLAS thread in the test workers and every process they start (set here, in the
# pytest-xdist controller, before the workers are spawned: they inherit it). The numpy/scipy
# references multiply tiny matrices, for which OpenBLAS's extra threads only spin: with two
# workers on two cores they take CPU from the other worker (the rrls references alone: 5.4 ->
# 3.2 CPU-s for the same wall time). Results can move at the rounding level (OpenBLAS's kernels depend on
# the thread count): the references compare to tolerances, and the one that did not (an SLSQP run chosen by
# SLSQP's own value in tests/test_mimo.py) now compares by the exact objective.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# No program store (lrmpc_jax.program_store) in the suite or the processes it starts: tests
# monkeypatch library internals, which the store's key cannot see, and a cold process is what
# the tests of compile counts expect. tests/test_program_store.py turns it on where it tests it.
# (Sharing one store between the benchmark smoke runs was measured: 235 s against 215 s without;
# their programs hardly overlap.)
os.environ["LRMPC_PROGRAM_STORE"] = "off"

# The suite is mostly XLA compiling (thousands of small programs): every program compiles
# with XLA's faster-compiling CPU emitters and without LLVM optimisation of the generated code
# (lrmpc_jax.compile_options, use_fast_compile(optimize=False): the compile time of the suite
# 1030 -> 451 s, its wall time 18:04 -> 11:46 on the 2-core machine; programs run 2-3x slower,
# the results agree to rounding). Subprocesses (command-line runs, benchmark smoke runs, notebook
# kernels, the jax.distributed groups) inherit it through XLA_FLAGS. LRMPC_FAST_COMPILE=0 runs
# with XLA's defaults (tests/test_compile_options.py compares the two in fresh processes either way).
from lrmpc_jax.compile_options import use_fast_compile

use_fast_compile(optimize=False)

import jax

jax.config.update("jax_enable_x64", True)
# No persistent XLA compilation cache by default. Sessions 2-3 shared one between test
# modules and notebook kernels to save compile time, but in two long local runs XLA
# crashed inside the cache itself (a segfault deserialising an entry, an abort
# serialising one), late in the session, never in a module run alone. Compiling
# again is slower but cannot crash that way. LRMPC_TEST_CACHE=<dir> turns a
# persistent cache back on (e.g. for quick local reruns of single modules).
# The `lrmpc` command keeps a persistent cache by default; command-line runs started by
# the tests (subprocesses inherit this) stay cold and write nothing to the user's cache.
os.environ.setdefault("LRMPC_CACHE_DIR", "off")
_cache = os.environ.get("LRMPC_TEST_CACHE")
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import pytest

import lrmpc_jax as lj


@pytest.fixture(scope="session")
def prob():
    """The paper's problem (Tables I-II), shared by every test module."""
    return lj.paper_problem()


@pytest.fixture(scope="session")
def ctrl(prob):
    """The NMPC of the paper's problem (modules may override it with their own controller)."""
    return lj.NMPC(prob)


@pytest.fixture(scope="session")
def case1(prob):
    """The case-1 references of 144 samples (the paper's scenario 1)."""
    return lj.case1_references(prob, steps=144)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's in-memory compilation caches after each test module.

    Every jitted variant compiled by a module otherwise stays alive until the session
    ends; with ~900 tests that is thousands of executables, and late in such sessions
    XLA crashed (segfault in compile, abort serialising) in modules that pass alone.
    Later modules recompile what they need. A full collection then frees what only cycles
    still held (full collections are rarer in the suite's processes: see below).
    """
    yield
    jax.clear_caches()
    gc.collect()


def pytest_collection_finish(session):
    """Python's collector in each of the suite's processes, once the test modules are imported
    (``lrmpc_jax.app.gc_tuning``): the objects alive now are frozen (never visited again) and full
    collections are ten times rarer. Measured on two modules in one process (test_mimo,
    test_lrmpc_constraints): 27 full collections, 4.8-5.3 s of 110 s, became 10 (3 of them asked
    for: the freeze and one per module), at the same peak memory. Side by side (four modules under
    pytest-xdist, two rounds alternating): 144.3 and 153.1 CPU-s with Python's defaults, 140.9 and
    145.8 with this; freezing alone (defaults otherwise) 145.4 and 151.7. Processes the tests start
    (command-line runs, notebooks, benchmark scripts) keep Python's defaults, except the ``lrmpc``
    command, which does the same itself. ``LRMPC_TEST_GC=off`` keeps Python's defaults here too."""
    from lrmpc_jax.app.gc_tuning import tune_for_compiling

    if os.environ.get("LRMPC_TEST_GC") != "off":
        tune_for_compiling()


# --- the order in which pytest-xdist hands out the modules (pyproject: --dist loadfile --no-loadscope-reorder) ---
#: the longest modules (wall seconds in a full run on the 2-core machine, session 15: 145, 129, 100, 66, 45, 37,
#: 33, 30, 29, 28, 27, 27; the other ~30 modules take 1-21 s) start first, so that the two workers finish
#: together (longest-processing-time-first). xdist's default order (most tests first) started the few-test,
#: long modules (benchmark smoke runs, notebooks, jax.distributed groups) last: one worker idled for the
#: last ~40 s. A module missing from this list only runs later; nothing is skipped.
LONGEST_FIRST = ("test_constrained_grads", "test_benchmarks_smoke", "test_mimo", "test_notebooks", "test_rnmpc",
                 "test_compile_options", "test_distributed", "test_program_store", "test_tuning", "test_rrls",
                 "test_lrmpc_constraints", "test_contract")


def pytest_collection_modifyitems(session, config, items):
    rank = {m: i for i, m in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda it: rank.get(getattr(it.module, "__name__", "").rsplit(".", 1)[-1], len(rank)))  # stable


# --- where the suite's time goes: XLA programs compiled and wall time per test module ---
_MODULE_STATS: dict = {}


@pytest.fixture(autouse=True, scope="module")
def _count_compiles(request):
    """Record the programs XLA compiled and the wall time of each test module (printed at the
    end of the run, and written to ``$LRMPC_TEST_STATS`` as JSON when that is set)."""
    import time

    from lrmpc_jax.app.compile_stats import CompileStats

    stats = CompileStats.start()
    n0, c0, tr0, lo0, t0 = stats.programs, stats.compile_s, stats.trace_s, stats.lower_s, time.perf_counter()
    yield
    _MODULE_STATS[request.module.__name__] = {"programs": stats.programs - n0,
                                              "compile_s": round(stats.compile_s - c0, 2),
                                              "trace_lower_s": round(stats.trace_s - tr0 + stats.lower_s - lo0, 2),
                                              "wall_s": round(time.perf_counter() - t0, 2)}


def pytest_sessionfinish(session):
    """Under pytest-xdist, a worker hands its module statistics to the controller."""
    out = getattr(session.config, "workeroutput", None)
    if out is not None:
        import json

        out["lrmpc_module_stats"] = json.dumps(_MODULE_STATS)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    import json

    _MODULE_STATS.update(json.loads(getattr(node, "workeroutput", {}).get("lrmpc_module_stats", "{}")))


def pytest_terminal_summary(terminalreporter):
    if not _MODULE_STATS:
        return
    rows = sorted(_MODULE_STATS.items(), key=lambda kv: -kv[1]["wall_s"])
    tot = {k: round(sum(r[k] for _, r in rows), 1) for k in ("programs", "compile_s", "trace_lower_s", "wall_s")}
    terminalreporter.write_sep("-", f"XLA programs compiled per module (total {tot['programs']:.0f} programs, "
                                    f"{tot['compile_s']} s compiling, {tot['trace_lower_s']} s tracing and lowering, "
                                    f"{tot['wall_s']} s in modules)")
    for name, r in rows[:12]:
        terminalreporter.write_line(f"{name:40s} {r['wall_s']:8.1f} s  {r['programs']:6d} programs  "
                                    f"{r['compile_s']:7.1f} s compile  {r['trace_lower_s']:7.1f} s trace+lower")
    path = os.environ.get("LRMPC_TEST_STATS")
    if path:
        import json

        with open(path, "w") as f:
            json.dump({"total": tot, "modules": dict(rows)}, f, indent=1)
