"""Shared helpers for the scripts in benchmarks/: JSON-line emitter, machine info, timing.

The implementation lives in :mod:`lrmpc_jax.bench` (so that ``lrmpc bench`` works
after ``pip install``); this module re-exports it for scripts run from a checkout::

    from _common import Emitter, machine_info, timeit, time_call

    em = Emitter()                     # JSON lines to stdout (and Emitter(path=...) to a file)
    t = timeit(f, x, repeats=7)        # seconds, after one warm-up call, results blocked on
    em.emit("my_solve", [1e3 * v for v in t], controller="LRMPC", implementation="jax", unit="ms",
            compile_s=0.8)             # name, controller, implementation, n, median, min, max, mean,
                                       # unit, machine {platform, processor, cpu_count, jax, backend, ...},
                                       # loadavg, extras
    em.ratio("speedup_my_solve", "LRMPC", scipy_record, jax_record, target=50)
"""

from lrmpc_jax.bench import (  # noqa: F401
    Emitter as Emitter,
    block as block,
    loadavg as loadavg,
    machine_info as machine_info,
    summary as summary,
    time_call as time_call,
    timeit as timeit,
)

MACHINE = machine_info()
