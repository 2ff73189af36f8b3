"""``lrmpc_jax.app.gc_tuning``: the collector settings of processes that mostly compile.

The reference is Python's own ``gc`` module: the thresholds and the freeze count it reports,
and the collections it runs when asked (``gc.collect()`` is one full collection).
"""

import gc
import os
import subprocess
import sys

import pytest

from lrmpc_jax.app.gc_tuning import FULL_COLLECTION_THRESHOLD, GCStats, tune_for_compiling


@pytest.fixture
def restore_gc():
    before = gc.get_threshold()
    yield
    gc.set_threshold(*before)


def test_tune_freezes_and_raises_only_the_full_threshold(restore_gc):
    gc.set_threshold(700, 10, 10)
    alive = object(), [1, 2]  # tracked objects alive at the call end up frozen
    previous = tune_for_compiling()
    assert previous == (700, 10, 10)
    assert gc.get_threshold() == (700, 10, FULL_COLLECTION_THRESHOLD)
    n_frozen = gc.get_freeze_count()
    assert n_frozen > 0
    assert not any(o is alive[1] for o in gc.get_objects())  # frozen objects are not visited by collections
    gc.set_threshold(700, 10, 5000)
    tune_for_compiling()  # idempotent, never lowers a higher threshold
    assert gc.get_threshold() == (700, 10, 5000) and gc.get_freeze_count() >= n_frozen


@pytest.mark.parametrize("bad", [0, -3, 2.5, "100"])
def test_bad_threshold_is_named(bad):
    with pytest.raises(ValueError, match="full_threshold"):
        tune_for_compiling(bad)


def test_stats_count_what_gc_runs():
    stats = GCStats.start()
    assert GCStats.start() is stats  # one listener per process
    before = stats.snapshot()
    gc.collect()
    gc.collect(0)
    after = stats.snapshot()
    assert after["collections"][2] - before["collections"][2] >= 1
    assert after["collections"][0] - before["collections"][0] >= 1
    assert all(b >= a for a, b in zip(before["seconds"], after["seconds"], strict=True))


def test_a_fresh_process_keeps_pythons_defaults_until_asked():
    """Importing the package changes nothing (only the command line and the test suite call it)."""
    code = ("import gc; t0 = gc.get_threshold(); import lrmpc_jax, lrmpc_jax.app.gc_tuning as g; "
            "assert gc.get_threshold() == t0 and gc.get_freeze_count() == 0, (gc.get_threshold(), t0); "
            "g.tune_for_compiling(); print(t0[2], gc.get_threshold()[2], gc.get_freeze_count() > 0)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert p.returncode == 0, p.stderr[-2000:]
    default, tuned, frozen = p.stdout.split()
    assert int(tuned) == max(int(default), FULL_COLLECTION_THRESHOLD) and frozen == "True"
