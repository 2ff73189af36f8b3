"""Shared helpers of the scripts in benchmarks/ (not a benchmark: the smoke test skips files starting with ``_``).

The implementation lives in :mod:`lrmpc_jax.app.report` (``lrmpc bench`` and
``lrmpc reproduce`` use it too); this module re-exports it, plus the
``--smoke`` convention of every script::

    from _common import Emitter, add_smoke, timeit

    ap = add_smoke(argparse.ArgumentParser())
    args = ap.parse_args()
    em = Emitter(common=smoke_fields(args))   # JSON lines to stdout
    t = timeit(f, x, repeats=7)               # seconds, after one warm-up call, results blocked on
    em.emit("my_solve", [1e3 * v for v in t], controller="LRMPC", implementation="jax", unit="ms",
            compile_s=0.8)                    # name, controller, implementation, n, median, min, max, mean,
                                              # unit, extras, machine {platform, processor, cpu_count, jax, ...},
                                              # loadavg
"""

from lrmpc_jax.app.report import PAPER_TABLE3 as PAPER_TABLE3
from lrmpc_jax.app.report import CompileTimer as CompileTimer
from lrmpc_jax.app.report import Emitter as Emitter
from lrmpc_jax.app.report import block as block
from lrmpc_jax.app.report import loadavg as loadavg
from lrmpc_jax.app.report import machine_info as machine_info
from lrmpc_jax.app.report import measured_states as measured_states
from lrmpc_jax.app.report import paper_table3_ms as paper_table3_ms
from lrmpc_jax.app.report import parse_json_lines as parse_json_lines
from lrmpc_jax.app.report import peak_rss_mb as peak_rss_mb
from lrmpc_jax.app.report import pin_to_core as pin_to_core
from lrmpc_jax.app.report import reference_windows as reference_windows
from lrmpc_jax.app.report import strong_types as strong_types
from lrmpc_jax.app.report import summary as summary
from lrmpc_jax.app.report import time_call as time_call
from lrmpc_jax.app.report import timeit as timeit


def add_smoke(ap):
    """Add ``--smoke`` (tiny sizes: seconds to a few tens of seconds; the numbers mean nothing) to a parser."""
    ap.add_argument("--smoke", action="store_true",
                    help="tiny sizes: checks that the script runs (seconds); the numbers mean nothing")
    return ap


def smoke_fields(args):
    """The fields every line of a ``--smoke`` run carries (``{"smoke": True}``), else none."""
    return {"smoke": True} if getattr(args, "smoke", False) else {}
