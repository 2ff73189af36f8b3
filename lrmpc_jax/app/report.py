"""Reporting and timing helpers shared by ``lrmpc bench``, ``lrmpc reproduce`` and ``benchmarks/``.

One place for what every benchmark and report needs:

* the paper's reference values (:data:`PAPER_TABLE3`, Table III);
* where the numbers come from: :func:`machine_info`, :func:`loadavg`,
  :func:`pin_to_core`, :func:`rss_mb` / :func:`peak_rss_mb`;
* JSON lines: :class:`Emitter` (one line per measurement: ``name, controller,
  implementation, n, median, min, max, mean, unit, machine, loadavg`` plus
  extras), :func:`plain`, :func:`summary`, :func:`parse_json_lines`;
* timing after compilation: :func:`block`, :func:`time_call`, :func:`timeit`,
  :class:`CompileTimer` (the seconds JAX spent tracing and compiling, from the
  public :mod:`jax.monitoring` events);
* closed-loop inputs: :func:`measured_states`, :func:`reference_windows`, :func:`strong_types`;
* markdown: :func:`fmt_cell`, :func:`markdown_table`, :func:`write_table`.

This module imports only the standard library, numpy and JAX (never the rest of
``lrmpc_jax``), so ``benchmarks/bench_compare.py`` can load it by file path into
a process that runs an older version of the package. The library never imports
it.
"""

from __future__ import annotations

import csv
import functools
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Optional

import jax
import numpy as np

# =============================================================================
# The paper's values
# =============================================================================

#: Table III of the paper: per-sample computation time in seconds (MATLAB on a PC), (min, mean, max).
PAPER_TABLE3 = {"NMPC": (1e-5, 0.014, 0.29), "RNMPC": (0.55, 1.85, 19.31), "LRMPC": (1e-5, 0.01, 0.09)}


def paper_table3_ms(controller: str) -> dict[str, float]:
    """Table III of ``controller`` in milliseconds: ``{"min", "mean", "max"}`` (NaN if not in the paper)."""
    lo, mean, hi = PAPER_TABLE3.get(controller, (math.nan,) * 3)
    return {"min": 1e3 * lo, "mean": 1e3 * mean, "max": 1e3 * hi}


# =============================================================================
# Where the numbers come from
# =============================================================================


def backend_started() -> Optional[bool]:
    """Whether this process has started XLA's CPU backend (its ``XLA`` worker threads exist).

    Read from ``/proc/self/task/*/comm`` (Linux); ``None`` where that is unavailable.
    """
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:  # pragma: no cover - not Linux
        return None
    for t in tasks:
        try:
            with open(f"/proc/self/task/{t}/comm") as f:
                if "XLA" in f.read():
                    return True
        except OSError:  # the thread ended meanwhile
            continue
    return False


@functools.lru_cache(maxsize=1)
def pin_to_core(core: int) -> None:
    """Pin this process to one CPU core, before JAX starts its CPU backend.

    XLA:CPU sizes its thread pool by the cores the process may use. For the
    small, latency-bound solves of MPC (hundreds of tiny kernels per solve) a
    single-threaded, pinned process is about 2x faster than the default one, as a
    real-time controller would be deployed (``taskset -c 0``); large vmapped
    batches, on the other hand, profit from the second core. The benchmarks
    report which setting produced each number (``machine.affinity``).

    Raises:
        RuntimeError: JAX's backend is already running (its thread pool is sized).
    """
    if backend_started():
        raise RuntimeError("pin_to_core must be called before JAX initialises its backend")
    os.sched_setaffinity(0, {int(core)})


@functools.lru_cache(maxsize=1)
def machine_info() -> dict[str, Any]:
    """Platform, CPU, affinity and library versions (computed once per process)."""
    try:
        import scipy

        scipy_version = scipy.__version__
    except ImportError:  # pragma: no cover
        scipy_version = None
    devs = jax.devices()
    try:
        affinity = sorted(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        affinity = None
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "affinity": affinity, "python": platform.python_version(),
            "jax": jax.__version__, "numpy": np.__version__, "scipy": scipy_version,
            "backend": jax.default_backend(), "device": str(devs[0]), "n_devices": len(devs)}


def loadavg() -> list[float]:
    """1, 5 and 15-minute load averages (``uptime``), or [] where unavailable."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover
        return []


def _proc_status_mb(field: str) -> Optional[float]:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:  # pragma: no cover
        pass
    return None


def rss_mb() -> float:
    """Current resident memory of this process (MB; NaN where /proc is missing)."""
    v = _proc_status_mb("VmRSS")
    return float("nan") if v is None else v


def peak_rss_mb() -> float:
    """Peak resident memory of this process image (MB): ``VmHWM``, which starts afresh at exec.

    (``ru_maxrss`` does not: on Linux a child started by fork/vfork + exec inherits
    the parent's high-water mark, so a subprocess of a 1.6 GB benchmark process
    reports >= 1.6 GB whatever it does. It is the fallback where /proc is missing.)
    """
    v = _proc_status_mb("VmHWM")
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 if v is None else v


# =============================================================================
# JSON lines
# =============================================================================


def plain(v):
    """numpy / JAX scalars and arrays, NaN and inf -> JSON-able Python values (NaN -> None)."""
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if isinstance(v, (np.generic, np.ndarray, jax.Array)):
        return plain(np.asarray(v).tolist())
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return v


def summary(values: Sequence[float]) -> dict[str, Any]:
    """n, median, min, max, mean of a list of numbers (NaNs where it is empty)."""
    t = [float(v) for v in values]
    if not t:
        return {"n": 0, "median": math.nan, "min": math.nan, "max": math.nan, "mean": math.nan}
    return {"n": len(t), "median": statistics.median(t), "min": min(t), "max": max(t), "mean": statistics.fmean(t)}


def parse_json_lines(text: str) -> list[dict[str, Any]]:
    """The JSON objects among the lines of ``text`` (other lines are skipped)."""
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("{"):
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if isinstance(rec, dict):
                out.append(rec)
    return out


class Emitter:
    """Writes one JSON line per measurement to ``stream`` (``None``: stdout; ``False``: no stream)
    and to ``path`` if given, and keeps the records.

    ``common`` fields are added to every line (e.g. ``{"smoke": True}``).
    """

    def __init__(self, stream=None, path: Optional[str] = None, common: Optional[dict[str, Any]] = None):
        self.stream = sys.stdout if stream is None else (stream or None)
        self.common = dict(common or {})
        self.records: list[dict[str, Any]] = []
        self._file = None
        if path:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            self._file = open(path, "w")

    def record(self, name: str, **fields) -> dict[str, Any]:
        """A free-form line: ``name``, ``fields``, the common fields, ``machine`` and ``loadavg``."""
        rec = plain({"name": name, **fields, **self.common, "machine": machine_info(), "loadavg": loadavg()})
        line = json.dumps(rec)
        if self.stream is not None:
            print(line, file=self.stream, flush=True)
        if self._file is not None:
            self._file.write(line + "\n")
            self._file.flush()
        self.records.append(rec)
        return rec

    def emit(self, name: str, values: Sequence[float], *, controller: str, implementation: str,
             unit: str = "ms", **extra) -> dict[str, Any]:
        """One measurement: ``values`` (e.g. per-state times in ``unit``) summarised, and extras."""
        return self.record(name, controller=controller, implementation=implementation, **summary(values), unit=unit,
                           **extra)

    def ratio(self, name: str, controller: str, slow: dict, fast: dict, *, target: Optional[float] = None,
              implementation: str = "scipy/jax", **extra) -> dict[str, Any]:
        """A speed-up line: ``slow`` median / ``fast`` median (``ratio_of_means`` beside it)."""
        r = slow["median"] / fast["median"]
        ex = {"ratio_of_medians": r, "ratio_of_means": slow["mean"] / fast["mean"], "of": [slow["name"], fast["name"]],
              "scipy_median": slow["median"], "jax_median": fast["median"], "timing_unit": fast["unit"]}
        if target is not None:
            ex.update(target=target, meets_target=bool(r >= target))
        ex.update(extra)
        return self.emit(name, [r], controller=controller, implementation=implementation, unit="x", **ex)

    def close(self):
        if self._file is not None:
            self._file.close()
            self._file = None


# =============================================================================
# Timing
# =============================================================================


def block(x):
    """``jax.block_until_ready`` (a no-op on numpy results)."""
    return jax.block_until_ready(x)


def time_call(f: Callable, *args, **kwargs):
    """(seconds, result) of one call, result blocked on."""
    t0 = time.perf_counter()
    r = block(f(*args, **kwargs))
    return time.perf_counter() - t0, r


def timeit(f: Callable, *args, repeats: int = 5, warmup: int = 1, **kwargs) -> list[float]:
    """Seconds of ``repeats`` calls after ``warmup`` untimed ones (results blocked on)."""
    for _ in range(warmup):
        block(f(*args, **kwargs))
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(f(*args, **kwargs))
        out.append(time.perf_counter() - t0)
    return out


class CompileTimer:
    """The seconds JAX spends tracing, lowering and compiling inside a ``with`` block.

    Sums the durations of JAX's public :mod:`jax.monitoring` events under
    ``/jax/core/compile/`` (jaxpr tracing, lowering to MLIR, backend compile).
    ``seconds`` is that total, ``backend_s`` the XLA compile part, ``compiles`` the
    number of XLA compilations, ``peak_rss_after_compile_mb`` the process's peak
    resident memory right after the last one (before the program ran).

    Example::

        with CompileTimer() as ct:
            first, _ = time_call(lj.monte_carlo, ctrl, key, n_runs=100)
        run_s = first - ct.seconds     # the first call without its compilation
    """

    PREFIX = "/jax/core/compile/"

    def __init__(self):
        self.seconds = 0.0
        self.backend_s = 0.0
        self.compiles = 0
        self.peak_rss_after_compile_mb: Optional[float] = None

    def _listener(self, event, duration, **kwargs):
        if not event.startswith(self.PREFIX):
            return
        self.seconds += float(duration)
        if event.endswith("backend_compile_duration"):
            self.backend_s += float(duration)
            self.compiles += 1
            self.peak_rss_after_compile_mb = peak_rss_mb()

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self._listener)
        return self

    def __exit__(self, *exc):
        unregister = getattr(jax.monitoring, "unregister_event_duration_listener", None)
        if unregister is not None:
            unregister(self._listener)
        else:  # pragma: no cover - an older JAX: keep the listener, stop counting
            self._listener = lambda *a, **k: None
        return False


# =============================================================================
# Closed-loop inputs
# =============================================================================


def strong_types(tree):
    """``tree`` with every array leaf's weak type made strong (same dtype and values).

    A jitted function compiles once per input signature, weak types included: a warm
    start whose fields are weakly typed (e.g. built from Python floats) and a solution
    returned by the solver would otherwise compile the same solve twice.
    """
    import jax.numpy as jnp

    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.asarray(a).dtype), tree)


def measured_states(traj) -> np.ndarray:
    """The states a controller saw in a closed loop, [steps, nx]: the plant state with the
    measured output (noisy) in place of the exact one (``Trajectory.x_seen`` without an estimator)."""
    x = np.asarray(traj.x[:-1], np.float64).copy()
    x[:, 0] = np.asarray(traj.y)
    return x


def reference_windows(u_ref, y_ref, Np: int, steps: int):
    """The reference windows ``(U, Y)`` [steps, Np] of a loop: ``U[k] = u_ref[k:k+Np]``."""
    idx = np.arange(steps)[:, None] + np.arange(Np)[None, :]
    return np.asarray(u_ref, np.float64)[idx], np.asarray(y_ref, np.float64)[idx]


# =============================================================================
# Markdown tables
# =============================================================================


def fmt_cell(v, digits: int = 4) -> str:
    """One markdown cell: floats with ``digits`` significant digits, None/NaN as ``-``, pipes escaped."""
    if v is None or (isinstance(v, (float, np.floating)) and math.isnan(v)):
        s = "-"
    elif isinstance(v, (bool, np.bool_)):
        s = "yes" if v else "no"
    elif isinstance(v, (int, np.integer)):
        s = str(int(v))
    elif isinstance(v, (float, np.floating)):
        s = "0" if v == 0 else f"{float(v):.{digits}g}"
    else:
        s = str(v)
    return s.replace("|", "\\|")


def markdown_table(header: Sequence[Any], rows: Iterable[Sequence[Any]], digits: int = 4) -> str:
    """A markdown table (no trailing newline); cells formatted by :func:`fmt_cell`."""
    lines = ["| " + " | ".join(fmt_cell(h, digits) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt_cell(v, digits) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def write_table(out: str, name: str, header: Sequence[Any], rows: Sequence[Sequence[Any]], digits: int = 4) -> str:
    """Write ``out/name.csv`` (full precision) and ``out/name.md``; return the markdown."""
    rows = [list(r) for r in rows]
    with open(os.path.join(out, name + ".csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    md = markdown_table(header, rows, digits)
    with open(os.path.join(out, name + ".md"), "w") as f:
        f.write(md + "\n")
    return md
