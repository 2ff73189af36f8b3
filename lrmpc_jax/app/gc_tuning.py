"""Python's cycle collector in processes that mostly trace and compile.

Tracing a JAX program creates and drops hundreds of thousands of small Python
objects (tracers, equations, jaxprs). Python's cyclic garbage collector counts
allocations and, every 10 collections of its middle generation, runs a *full*
collection that visits every tracked object of the process: all of numpy's,
jax's, matplotlib's and this package's module-level objects included, which stay
alive to the end anyway. Measured on the 2-core CPU (``gc.callbacks``, library
defaults): ``lrmpc reproduce --quick`` ran 8 full collections, 0.8-1.1 s of its
20-22 s; two test modules (``tests/test_mimo.py``, ``tests/test_lrmpc_constraints.py``,
one process) ran 27, 4.8-5.3 s of 110 s.

:func:`tune_for_compiling` moves everything alive at the call (the imported
modules) into the collector's permanent generation (:func:`gc.freeze`: never
visited again) and makes full collections ten times rarer (the third threshold
10 -> 100); the two young generations keep Python's defaults, so short-lived
cycles are collected as before. With it ``lrmpc reproduce`` (full) did 1 full
collection (0.06 s) instead of 7 (1.5 s of a 47 s run), at the same peak memory; the two
test modules 10 instead of 27. The ``lrmpc`` command
calls it once its imports are done; the test suite calls it in each of its
processes after collecting the tests (``tests/conftest.py``). The library itself
never changes the collector: call it in your own scripts if they, too, mostly
compile.

:class:`GCStats` counts the collections and their seconds per generation (the
command line writes them to ``compile_stats_<command>.json``, key ``"gc"``).

Examples:
    >>> import gc
    >>> stats = GCStats.start()
    >>> before = tune_for_compiling()
    >>> gc.get_threshold()[2] >= 100 and gc.get_freeze_count() > 0
    True
    >>> sorted(stats.snapshot())
    ['collections', 'seconds']
"""

from __future__ import annotations

import gc
import time

__all__ = ["GCStats", "tune_for_compiling"]

#: the collector's third threshold after :func:`tune_for_compiling` (Python's default: 10)
FULL_COLLECTION_THRESHOLD = 100


def tune_for_compiling(full_threshold: int = FULL_COLLECTION_THRESHOLD) -> tuple:
    """Freeze the objects alive now and make full collections rarer; returns the previous thresholds.

    Idempotent: a second call freezes what was created since and never lowers a threshold
    that is already higher. ``gc.unfreeze()`` and ``gc.set_threshold(*previous)`` undo it.
    """
    if not isinstance(full_threshold, int) or full_threshold < 1:
        raise ValueError(f"`full_threshold` must be a positive int, got {full_threshold!r}")
    previous = gc.get_threshold()
    gc.collect()  # garbage of the imports first: a frozen object is never collected
    gc.freeze()
    g0, g1, g2 = previous
    gc.set_threshold(g0, g1, max(g2, full_threshold))
    return previous


class GCStats:
    """Process-wide listener of the collector (``gc.callbacks``; one instance per process).

    It takes no lock: a collection can start at any allocation, including one made while such
    a lock is held, and its callback would then wait for it forever. None is needed: the
    collector never runs two collections at once, and the updates are list stores under the GIL."""

    _instance = None

    def __init__(self):
        self.collections = [0, 0, 0]
        self.seconds = [0.0, 0.0, 0.0]
        self._t0 = None

    @classmethod
    def start(cls) -> GCStats:
        """The process's listener, registered on first use."""
        if cls._instance is None:
            cls._instance = cls()
            gc.callbacks.append(cls._instance._callback)
        return cls._instance

    def _callback(self, phase, info):
        if phase == "start":
            self._t0 = time.perf_counter()
        elif self._t0 is not None:
            g = int(info.get("generation", 2))
            self.collections[g] += 1
            self.seconds[g] += time.perf_counter() - self._t0
            self._t0 = None

    def snapshot(self) -> dict:
        """Collections and seconds so far, per generation (young, middle, full)."""
        return {"collections": list(self.collections), "seconds": [round(s, 3) for s in self.seconds]}
