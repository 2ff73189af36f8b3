"""Count what XLA compiles: programs, seconds, and which functions they came from.

JAX reports every compilation through :mod:`jax.monitoring` (one
``/jax/core/compile/backend_compile_duration`` event per executable, with the name
of the jitted function) and every persistent-cache hit
(``/jax/compilation_cache/cache_hits``). :class:`CompileStats` listens to those
events; the command line uses it to print and write the breakdown of each command
(``compile_stats.json`` in the output folder), and ``benchmarks/bench_compile.py``
to compare commands cold and warm.

Examples:
    >>> stats = CompileStats.start()
    >>> import jax, jax.numpy as jnp
    >>> _ = jax.jit(lambda x: jnp.cos(x) + 1.0)(0.5)
    >>> stats.snapshot()["programs"] >= 1
    True
"""

from __future__ import annotations

import collections
import json
import threading
import time

__all__ = ["CompileStats"]

_COMPILE = "/jax/core/compile/backend_compile_duration"
_TRACE = "/jax/core/compile/jaxpr_trace_duration"
_LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_HIT = "/jax/compilation_cache/cache_hits"


class CompileStats:
    """Process-wide listener of JAX's compile events (one instance per process)."""

    _instance = None

    def __init__(self):
        self._lock = threading.Lock()
        self.t0 = time.perf_counter()
        self.programs = 0
        self.compile_s = 0.0
        self.trace_s = 0.0
        self.lower_s = 0.0
        self.cache_hits = 0
        self.by_function = collections.defaultdict(lambda: [0, 0.0])

    @classmethod
    def start(cls) -> CompileStats:
        """The process's listener, registered on first use (JAX offers no way to unregister)."""
        if cls._instance is None:
            import jax.monitoring as mon

            inst = cls()
            mon.register_event_duration_secs_listener(inst._on_duration)
            mon.register_event_listener(inst._on_event)
            cls._instance = inst
        return cls._instance

    def _on_duration(self, event, duration, **kw):
        with self._lock:
            if event == _COMPILE:
                self.programs += 1
                self.compile_s += duration
                entry = self.by_function[str(kw.get("fun_name", "?"))]
                entry[0] += 1
                entry[1] += duration
            elif event == _TRACE:
                self.trace_s += duration
            elif event == _LOWER:
                self.lower_s += duration

    def _on_event(self, event, **kw):
        if event == _HIT:
            with self._lock:
                self.cache_hits += 1

    def snapshot(self, top: int = 15) -> dict:
        """Counts so far: programs compiled, seconds in XLA compile / tracing / lowering,
        persistent-cache hits, and the ``top`` functions by compile seconds."""
        with self._lock:
            ranked = sorted(self.by_function.items(), key=lambda kv: -kv[1][1])[:top]
            return {
                "programs": self.programs,
                "compile_s": round(self.compile_s, 3),
                "trace_s": round(self.trace_s, 3),
                "lower_s": round(self.lower_s, 3),
                "cache_hits": self.cache_hits,
                "wall_s": round(time.perf_counter() - self.t0, 3),
                "top_functions": [{"function": f, "programs": n, "compile_s": round(s, 3)} for f, (n, s) in ranked],
            }

    def write(self, path: str) -> dict:
        """Write :meth:`snapshot` as JSON to ``path`` and return it."""
        snap = self.snapshot()
        with open(path, "w") as f:
            json.dump(snap, f, indent=1)
        return snap
