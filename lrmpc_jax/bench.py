"""Benchmark suite: every JAX controller against the scipy baseline, side by side.

Run it as ``lrmpc bench [--quick] [--out DIR]`` (writes ``DIR/bench.jsonl`` and
``DIR/bench.md``) or ``python benchmarks/bench_suite.py [--quick] [--out FILE.jsonl]
[--only NAME]``. One JSON line per measurement goes to stdout, the progress bar
to stderr.

Every line has ``name, controller, implementation ("jax" | "scipy" | "scipy/jax"
for ratios), n, median, min, max, mean, unit, machine`` (platform, processor,
cpu_count, jax version, backend, device) plus ``loadavg`` (1/5/15-minute load
when the line was written) and extras (iterations, converged fraction,
compile_s, agreement with the other implementation, ...). Timings are wall
clock, after compilation (compile time is its own field), every JAX result
blocked on with ``jax.block_until_ready``.

Measurements (``--only`` takes these names and/or controller names, comma-separated):

``per_sample``
    one solve of each controller (public ``ctrl.solve`` of both implementations)
    on the states of a real closed loop: the JAX scenario-1 loop of that
    controller (theta_real plant, noise 0.1, seed 0), measured state
    [y_k, Q_k, S_k], reference windows and the warm start the loop used
    (the solution of sample k-1). JAX: per state the median of ``repeats``
    calls after a warm-up call; scipy: one call per state. min/mean/max over
    the states (the paper's Table III layout), beside the paper's MATLAB values.
``closed_loop``
    one 144-sample closed loop (scenario 1): ``lj.simulate`` against
    ``simulate_scipy`` replaying the same noise.
``monte_carlo``
    ``lj.monte_carlo`` (one vmapped call) of 100 runs (``--quick``: 20) against
    the scipy closed loop on a subset of the same draws and noise, extrapolated
    per run (field ``extrapolated_from``); also the JAX Python loop of
    ``lj.simulate`` over a few runs, for reference.
``scaling_np``
    LRMPC per-sample time against Np in {5, 10, 20, 40} (``lj.paper_problem(Np=..)``),
    JAX and scipy on the same states.
``scaling_ntheta``
    LRMPC per-sample time against the number k of uncertain parameters: "C
    restricted", i.e. only the first k parameters of theta = [rho_m, K_s,
    mu_bar, K_Q, K_sI, K_iI] are uncertain (ball radius ||dtheta_max[:k]||,
    C = G_theta[:, :k]); on the JAX side that is a model whose parameter vector
    has k entries (the other parameters are constants), so G_theta really is
    Np x k; the scipy side finite-differences all 6 and keeps k columns.
``scaling_mc``
    ``lj.monte_carlo`` of LRMPC against runs in {1, 10, 100, 1000, 10000}
    (``--quick``: {1, 10, 100}), and 10000 runs with ``chunk_size=100``, each in
    its own subprocess so that its peak resident memory (``VmHWM``) is its own;
    compile time from ``lower().compile()`` of the batch.

Speed-up lines (``implementation: "scipy/jax"``, ``unit: "x"``) give scipy's
median over JAX's median (``ratio_of_means`` too) and the issue-6 target:
LRMPC per-sample >= 50x, NMPC and RNMPC >= 20x, 100-run Monte-Carlo >= 500x.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

STEPS = 144
BENCHES = ("per_sample", "closed_loop", "monte_carlo", "scaling_np", "scaling_ntheta", "scaling_mc")
CONTROLLERS = ("NMPC", "RNMPC", "LRMPC")

#: Table III of the paper (MATLAB on a PC), seconds: min, mean, max.
PAPER_TABLE3 = {"NMPC": (1e-5, 0.014, 0.29), "RNMPC": (0.55, 1.85, 19.31), "LRMPC": (1e-5, 0.01, 0.09)}
#: issue 6 targets (scipy / jax).
TARGETS = {("per_sample", "LRMPC"): 50.0, ("per_sample", "NMPC"): 20.0, ("per_sample", "RNMPC"): 20.0,
           ("monte_carlo", "NMPC"): 500.0, ("monte_carlo", "RNMPC"): 500.0, ("monte_carlo", "LRMPC"): 500.0}


# =============================================================================
# JSON-line emitter and timing helpers (re-exported by benchmarks/_common.py)
# =============================================================================


@functools.lru_cache(maxsize=1)
def pin_to_core(core: int) -> None:
    """Pin this process to one CPU core, before JAX starts its CPU backend.

    XLA:CPU sizes its thread pool by the cores the process may use. For the
    small, latency-bound solves of MPC (hundreds of tiny kernels per solve) a
    single-threaded, pinned process is about 2x faster than the default one, as a
    real-time controller would be deployed (``taskset -c 0``); large vmapped
    batches, on the other hand, profit from the second core. The benchmarks
    report which setting produced each number (``machine.affinity``).
    """
    from jax._src import xla_bridge

    if xla_bridge._backends:  # the caller used JAX already: the pool is sized
        raise RuntimeError("pin_to_core must be called before JAX initialises its backend")
    os.sched_setaffinity(0, {int(core)})


def machine_info() -> Dict[str, Any]:
    """Where the numbers come from."""
    import scipy

    dev = jax.devices()[0]
    try:
        affinity = sorted(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        affinity = None
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "affinity": affinity, "python": platform.python_version(),
            "jax": jax.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "backend": jax.default_backend(), "device": str(dev), "n_devices": len(jax.devices())}


def loadavg() -> List[float]:
    """1, 5 and 15-minute load averages (``uptime``), or [] where unavailable."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover
        return []


def _plain(v):
    """numpy / jax scalars and arrays -> JSON-able Python values."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, (np.generic, jax.Array, np.ndarray)):
        a = np.asarray(v)
        return a.item() if a.ndim == 0 else a.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return v


def summary(values: Sequence[float]) -> Dict[str, float]:
    """n, median, min, max, mean of a list of numbers."""
    t = [float(v) for v in values]
    return {"n": len(t), "median": statistics.median(t), "min": min(t), "max": max(t), "mean": statistics.fmean(t)}


class Emitter:
    """Writes one JSON line per measurement to ``stream`` (and ``path`` if given) and keeps them."""

    def __init__(self, stream=None, path: Optional[str] = None):
        self.stream = sys.stdout if stream is None else stream
        self.records: List[Dict[str, Any]] = []
        self._file = None
        if path:
            d = os.path.dirname(os.path.abspath(path))
            os.makedirs(d, exist_ok=True)
            self._file = open(path, "w")

    def emit(self, name: str, values: Sequence[float], *, controller: str, implementation: str,
             unit: str = "ms", **extra) -> Dict[str, Any]:
        """One measurement: ``values`` (e.g. per-state times in ``unit``) and extras."""
        rec = {"name": name, "controller": controller, "implementation": implementation, **summary(values),
               "unit": unit}
        rec.update(extra)
        rec["machine"] = machine_info()
        rec["loadavg"] = loadavg()
        rec = _plain(rec)
        line = json.dumps(rec)
        if self.stream is not None:
            print(line, file=self.stream, flush=True)
        if self._file is not None:
            self._file.write(line + "\n")
            self._file.flush()
        self.records.append(rec)
        return rec

    def ratio(self, name: str, controller: str, scipy_rec: Dict, jax_rec: Dict, *, target: Optional[float] = None,
              **extra) -> Dict[str, Any]:
        """A speed-up line: scipy median / jax median (ratio_of_means beside it)."""
        r = scipy_rec["median"] / jax_rec["median"]
        rm = scipy_rec["mean"] / jax_rec["mean"]
        ex = {"ratio_of_medians": r, "ratio_of_means": rm, "of": [scipy_rec["name"], jax_rec["name"]],
              "scipy_median": scipy_rec["median"], "jax_median": jax_rec["median"], "timing_unit": jax_rec["unit"]}
        if target is not None:
            ex.update(target=target, meets_target=bool(r >= target))
        ex.update(extra)
        return self.emit(name, [r], controller=controller, implementation="scipy/jax", unit="x", **ex)

    def close(self):
        if self._file is not None:
            self._file.close()
            self._file = None


def block(x):
    """``jax.block_until_ready`` (a no-op on numpy results)."""
    return jax.block_until_ready(x)


def time_call(f: Callable, *args, **kwargs):
    """(seconds, result) of one call, result blocked on."""
    t0 = time.perf_counter()
    r = block(f(*args, **kwargs))
    return time.perf_counter() - t0, r


def timeit(f: Callable, *args, repeats: int = 5, warmup: int = 1, **kwargs) -> List[float]:
    """Seconds of ``repeats`` calls after ``warmup`` untimed ones (results blocked on)."""
    for _ in range(warmup):
        block(f(*args, **kwargs))
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(f(*args, **kwargs))
        out.append(time.perf_counter() - t0)
    return out


# =============================================================================
# Problem set-up shared by the benchmarks
# =============================================================================


def _rnmpc_class():
    import lrmpc_jax as lj

    cls = getattr(lj, "RNMPC", None)
    if cls is None:
        from .controllers.rnmpc import RNMPC as cls
    return cls


def jax_controller(name: str, prob):
    import lrmpc_jax as lj

    return {"NMPC": lj.NMPC, "LRMPC": lj.LRMPC, "RNMPC": _rnmpc_class()}[name](prob)


def scipy_controller(name: str, prob):
    from .baselines import scipy_baseline as sb

    return {"NMPC": sb.ScipyNMPC, "LRMPC": sb.ScipyLRMPC, "RNMPC": sb.ScipyRNMPC}[name](prob)


def _tree_index(tree, k):
    return jax.tree_util.tree_map(lambda a: a[k], tree)


class Context:
    """Lazily built, cached inputs shared by the benchmarks (problem, references, closed loops)."""

    def __init__(self, quick: bool, seed: int = 0):
        import lrmpc_jax as lj

        self.quick = quick
        self.seed = seed
        self.prob = lj.paper_problem()
        self.refs = lj.case1_references(self.prob, steps=STEPS)
        self.theta_real = lj.theta_real(self.prob)
        self._jax = {}
        self._loops = {}

    def ctrl(self, name):
        if name not in self._jax:
            self._jax[name] = jax_controller(name, self.prob)
        return self._jax[name]

    def noise(self, key=None, steps=STEPS):
        """The measurement noise lj.simulate draws from ``key`` (to replay it in the scipy loop)."""
        key = jax.random.PRNGKey(self.seed) if key is None else key
        return np.asarray(0.1 * jax.random.normal(key, (steps,), dtype=jnp.float64))

    def loop(self, name):
        """(trajectory, compile+first-call seconds) of the scenario-1 JAX closed loop of ``name``."""
        import lrmpc_jax as lj

        if name not in self._loops:
            dt, tr = time_call(lj.simulate, self.ctrl(name), self.prob.x0, self.refs.u_ref, self.refs.y_ref,
                               steps=STEPS, theta_plant=self.theta_real, key=jax.random.PRNGKey(self.seed),
                               noise_std=0.1)
            self._loops[name] = (tr, dt)
        return self._loops[name]

    def states(self, name):
        """Measured states [y_k, Q_k, S_k] and reference windows of the loop of ``name``: X [144, 3], U, Y [144, Np]."""
        tr, _ = self.loop(name)
        X = np.asarray(tr.x[:-1]).copy()
        X[:, 0] = np.asarray(tr.y)
        return X, self.windows(self.prob.Np)

    def windows(self, Np, refs=None):
        if refs is None:
            import lrmpc_jax as lj

            refs = self.refs if Np == self.prob.Np else lj.case1_references(lj.paper_problem(Np=Np), steps=STEPS)
        u, y = np.asarray(refs.u_ref), np.asarray(refs.y_ref)
        idx = np.arange(STEPS)[:, None] + np.arange(Np)[None, :]
        return u[idx], y[idx]


# =============================================================================
# The benchmarks
# =============================================================================


def _solve_stats(sols):
    conv = [bool(np.all(np.asarray(s.converged))) for s in sols]
    it = [float(np.asarray(getattr(s, "iterations", getattr(s, "nit", np.nan)))) for s in sols]
    return {"converged_fraction": float(np.mean(conv)), "iterations_mean": float(np.nanmean(it)) if it else None}


def _time_states(ctrl_j, ctrl_s, states, X, U, Y, warms_j, warms_s, reps, scipy_states, core=None, cmed=None):
    """Per-state JAX medians (ms) over ``states``; scipy single calls (ms) over ``scipy_states``.

    The two are interleaved state by state (JAX then scipy on the same state), so
    that on a loaded, shared machine both sides of a ratio see the same load.
    """
    jmed, jraw, jsols, smed, ssols, du = {}, [], {}, {}, [], []
    scipy_states = set(scipy_states)
    for k in states:
        args = (jnp.asarray(X[k]), jnp.asarray(U[k]), jnp.asarray(Y[k]))
        t = timeit(ctrl_j.solve, *args, warm=warms_j(k), repeats=reps, warmup=1)
        jmed[k] = 1e3 * statistics.median(t)
        jraw.extend(1e3 * v for v in t)
        jsols[k] = ctrl_j.solve(*args, warm=warms_j(k))
        if core is not None:
            cmed[k] = 1e3 * statistics.median(timeit(core, *args, warms_j(k), repeats=reps, warmup=1))
        if k in scipy_states:
            t0 = time.perf_counter()
            s = ctrl_s.solve(X[k], U[k], Y[k], warm=warms_s(k))
            smed[k] = 1e3 * (time.perf_counter() - t0)
            ssols.append(s)
            du.append(float(np.max(np.abs(np.asarray(s.u) - np.asarray(jsols[k].u)))))
    return jmed, jraw, jsols, smed, ssols, du


def bench_per_sample(ctx: Context, em: Emitter, controllers, pbar=None):
    """Table III: per-sample solve time on the states of a real closed loop, JAX against scipy."""
    from .baselines.scipy_baseline import BaselineSolution

    reps = 3 if ctx.quick else 7
    j_states = list(range(0, STEPS, 4)) if ctx.quick else list(range(STEPS))
    s_states = list(range(0, STEPS, 12)) if ctx.quick else list(range(STEPS))
    for name in controllers:
        _status(pbar, f"per_sample {name}")
        cj = ctx.ctrl(name)
        cs = scipy_controller(name, ctx.prob)
        tr, _ = ctx.loop(name)
        X, (U, Y) = ctx.states(name)
        info = tr.info

        def warm_j(k):
            return None if k == 0 else _tree_index(info, k - 1)

        def warm_s(k):
            return None if k == 0 else BaselineSolution(u=np.asarray(info.u[k - 1]), value=float("nan"),
                                                        converged=True)

        # compile: the warm=None and the warm=<solution> variants of ctrl.solve
        a0 = (jnp.asarray(X[0]), jnp.asarray(U[0]), jnp.asarray(Y[0]))
        c1, _ = time_call(cj.solve, *a0)
        c2, _ = time_call(cj.solve, *a0, warm=warm_j(1))
        # the jitted core alone (no public input checks), for reference, interleaved with the rest
        core = jax.jit(lambda x, u, y, w: cj.solve_core(x, u, y, None, w))
        cmed = {}
        jmed, jraw, jsols, smed, ssols, du = _time_states(cj, cs, j_states, X, U, Y, warm_j, warm_s, reps, s_states,
                                                          core=core, cmed=cmed)
        core_med = list(cmed.values())
        pmin, pmean, pmax = PAPER_TABLE3[name]
        rj = em.emit("per_sample", list(jmed.values()), controller=name, implementation="jax", unit="ms",
                     n_states=len(j_states), repeats_per_state=reps, compile_s=c1 + c2,
                     max_single_call=max(jraw), core_median=statistics.median(core_med),
                     core_mean=statistics.fmean(core_med), core_n_states=len(core_med),
                     paper_matlab_ms={"min": 1e3 * pmin, "mean": 1e3 * pmean, "max": 1e3 * pmax},
                     **_solve_stats(list(jsols.values())),
                     note="public ctrl.solve (input checks + jitted solve); core_*: the jitted solve_core alone")
        rs = em.emit("per_sample", list(smed.values()), controller=name, implementation="scipy", unit="ms",
                     n_states=len(s_states), repeats_per_state=1, max_abs_u_diff_vs_jax=max(du),
                     paper_matlab_ms={"min": 1e3 * pmin, "mean": 1e3 * pmean, "max": 1e3 * pmax},
                     **_solve_stats(ssols))
        # paired: JAX on exactly the scipy states
        rjp = summary([jmed[k] for k in s_states])
        per_state = [smed[k] / jmed[k] for k in s_states]
        em.ratio("speedup_per_sample", name, rs, {**rj, **rjp}, target=TARGETS[("per_sample", name)],
                 paired_states=len(s_states), per_state_ratio_median=statistics.median(per_state),
                 per_state_ratio_min=min(per_state),
                 ratio_core=rs["median"] / statistics.median([cmed[k] for k in s_states]),
                 ratio_core_note="scipy median / median of the jitted solve_core (no public-API checks) on the "
                                 "same states")
        _tick(pbar)


def bench_closed_loop(ctx: Context, em: Emitter, controllers, pbar=None):
    """One 144-sample closed loop: lj.simulate against simulate_scipy (same plant, noise, references)."""
    import lrmpc_jax as lj
    from .baselines.scipy_baseline import simulate_scipy

    reps = 3 if ctx.quick else 5
    s_steps = 36 if ctx.quick else STEPS
    for name in controllers:
        _status(pbar, f"closed_loop {name}")
        cj = ctx.ctrl(name)
        args = (cj, ctx.prob.x0, ctx.refs.u_ref, ctx.refs.y_ref)
        kw = dict(steps=STEPS, theta_plant=ctx.theta_real, key=jax.random.PRNGKey(ctx.seed), noise_std=0.1)
        tr, first = ctx.loop(name)
        t = timeit(lj.simulate, *args, repeats=reps, warmup=0, **kw)
        med = statistics.median(t)
        rj = em.emit("closed_loop", t, controller=name, implementation="jax", unit="s", steps=STEPS,
                     compile_s=max(first - med, 0.0), first_call_s=first, per_sample_ms=1e3 * med / STEPS,
                     failed_solves=int(np.sum(~np.asarray(tr.info.converged))),
                     mean_abs_error=float(np.mean(np.abs(np.asarray(tr.error)))))
        cs = scipy_controller(name, ctx.prob)
        n = s_steps + ctx.prob.Np
        t0 = time.perf_counter()
        ts = simulate_scipy(cs, np.asarray(ctx.prob.x0), np.asarray(ctx.refs.u_ref)[:n],
                            np.asarray(ctx.refs.y_ref)[:n], s_steps, theta_plant=np.asarray(ctx.theta_real),
                            noise=ctx.noise(steps=s_steps))
        wall = time.perf_counter() - t0
        scale = STEPS / s_steps
        dx = float(np.max(np.abs(ts.x[:, 0] - np.asarray(tr.x[: s_steps + 1, 0]))))
        ex = {"extrapolated_from": {"steps": s_steps, "of": STEPS}} if s_steps < STEPS else {}
        rs = em.emit("closed_loop", [wall * scale], controller=name, implementation="scipy", unit="s", steps=STEPS,
                     measured_s=wall, measured_steps=s_steps, per_sample_ms=1e3 * wall / s_steps,
                     failed_solves=int(sum(not s.converged for s in ts.info)),
                     max_abs_X_diff_vs_jax=dx, **ex)
        em.ratio("speedup_closed_loop", name, rs, rj)
        _tick(pbar)


def bench_monte_carlo(ctx: Context, em: Emitter, controllers, pbar=None):
    """lj.monte_carlo (one vmapped call) against the scipy closed loop on a subset of runs, extrapolated per run."""
    import lrmpc_jax as lj
    from .baselines.scipy_baseline import simulate_scipy
    from .montecarlo import draw_parameters, noise_keys

    n_runs = 20 if ctx.quick else 100
    n_scipy = 1 if ctx.quick else 2
    s_steps = 36 if ctx.quick else STEPS
    n_loop = 3 if ctx.quick else 10
    key = jax.random.PRNGKey(ctx.seed)
    thetas = draw_parameters(ctx.prob, key, n_runs)
    keys = noise_keys(key, n_runs)
    for name in controllers:
        _status(pbar, f"monte_carlo {name} ({n_runs} runs)")
        cj = ctx.ctrl(name)
        first, mc = time_call(lj.monte_carlo, cj, key, n_runs=n_runs)
        reps = 1 if (ctx.quick or name == "RNMPC") else 2
        t = timeit(lj.monte_carlo, cj, key, n_runs=n_runs, repeats=reps, warmup=0)
        med = statistics.median(t)
        s = lj.summarize(mc)
        rj = em.emit("monte_carlo", t, controller=name, implementation="jax", unit="s", n_runs=n_runs,
                     steps=STEPS, per_run_ms=1e3 * med / n_runs, compile_s=max(first - med, 0.0), first_call_s=first,
                     converged_fraction=1.0 - s["failed_solves"] / s["total_solves"],
                     failed_solves=s["failed_solves"], std_of_mean_error=s["std_of_mean_error"],
                     mean_of_mean_error=s["mean_of_mean_error"], variant="one vmapped, jitted call")
        # the JAX Python loop of lj.simulate over a few of the same runs (compiled in the closed-loop bench)
        tl = []
        for i in range(n_loop + 1):
            dt, _ = time_call(lj.simulate, cj, ctx.prob.x0, ctx.refs.u_ref, ctx.refs.y_ref, steps=STEPS,
                              theta_plant=thetas[i], key=keys[i], noise_std=0.1)
            tl.append(dt)
        tl = tl[1:]  # the first may compile
        em.emit("monte_carlo_python_loop", [v * n_runs for v in tl], controller=name, implementation="jax", unit="s",
                n_runs=n_runs, steps=STEPS, per_run_ms=1e3 * statistics.median(tl),
                extrapolated_from={"runs": n_loop, "of": n_runs},
                variant="Python loop of jitted lj.simulate (reference for the vmapped call)")
        # scipy: the same draws and noise, a subset of the runs
        cs = scipy_controller(name, ctx.prob)
        n = s_steps + ctx.prob.Np
        per_run, dme = [], []
        for i in range(n_scipy):
            _status(pbar, f"monte_carlo {name}: scipy run {i + 1}/{n_scipy}")
            t0 = time.perf_counter()
            ts = simulate_scipy(cs, np.asarray(ctx.prob.x0), np.asarray(ctx.refs.u_ref)[:n],
                                np.asarray(ctx.refs.y_ref)[:n], s_steps, theta_plant=np.asarray(thetas[i]),
                                noise=ctx.noise(keys[i], steps=s_steps))
            per_run.append((time.perf_counter() - t0) * STEPS / s_steps)
            if s_steps == STEPS:
                dme.append(abs(float(np.mean(ts.error)) - float(mc.mean_error[i])))
        ex = {"max_abs_mean_error_diff_vs_jax": max(dme)} if dme else {}
        rs = em.emit("monte_carlo", [v * n_runs for v in per_run], controller=name, implementation="scipy", unit="s",
                     n_runs=n_runs, steps=STEPS, per_run_ms=1e3 * statistics.median(per_run),
                     extrapolated_from={"runs": n_scipy, "steps": s_steps, "of_runs": n_runs, "of_steps": STEPS},
                     note="scipy closed loops (simulate_scipy) on the first runs' draws and noise, "
                          "time per run x n_runs", **ex)
        em.ratio("speedup_monte_carlo", name, rs, rj, target=TARGETS[("monte_carlo", name)],
                 note="throughput ratio (runs per second), JAX vmapped call vs extrapolated scipy loop")
        _tick(pbar)


def _reduced_model(k: int):
    """The Droop model whose parameter vector is theta[:k] (the other parameters fixed at nominal)."""
    from .model import DROOP, DROOP_THETA_NOM, droop_rhs

    return _reduced_model_cached(k, DROOP, DROOP_THETA_NOM, droop_rhs)


@functools.lru_cache(maxsize=None)
def _reduced_model_cached(k, DROOP, theta_nom, droop_rhs):
    import dataclasses

    full = jnp.asarray(theta_nom, jnp.float64)

    def rhs(x, u, w, th):
        return droop_rhs(x, u, w, full.at[:k].set(th))

    signs = DROOP.theta_increases_output[:k]
    return dataclasses.replace(DROOP, rhs=rhs, ntheta=k, theta_names=DROOP.theta_names[:k],
                               theta_increases_output=signs, name=f"droop_theta{k}")


def _reduced_problem(k: int):
    import lrmpc_jax as lj

    p = lj.paper_problem()
    if k == p.model.ntheta:
        return p
    return lj.make_problem(model=_reduced_model(k), Np=p.Np, Ts=p.Ts, Td=p.Td, V=p.V, W=p.W, u_min=p.u_min,
                           u_max=p.u_max, theta_nom=p.theta_nom[:k], dtheta_max=p.dtheta_max[:k], w=p.w, x0=p.x0)


def _restricted_scipy_lrmpc(prob, k):
    from .baselines.scipy_baseline import ScipyLRMPC

    class RestrictedScipyLRMPC(ScipyLRMPC):
        """ScipyLRMPC with only the first k parameters uncertain (C = G_theta[:, :k])."""

        def __init__(self, prob):
            super().__init__(prob)
            self.gamma = float(np.linalg.norm(self.data.dtheta_max[:k]))

        def linear_data(self, x, u_ref, y_ref, w=None):
            A, b, C, gamma, lo, hi = super().linear_data(x, u_ref, y_ref, w)
            return A, b, C[:, :k], self.gamma, lo, hi

    return RestrictedScipyLRMPC(prob)


def _scaling_point(ctx, em, label, value, cj, cs, X, U, Y, j_states, s_states, reps, **extra):
    a0 = (jnp.asarray(X[j_states[0]]), jnp.asarray(U[j_states[0]]), jnp.asarray(Y[j_states[0]]))
    first, _ = time_call(cj.solve, *a0)
    none = lambda k: None  # noqa: E731
    jmed, jraw, jsols, smed, ssols, du = _time_states(cj, cs, j_states, X, U, Y, none, none, reps, s_states)
    comp = max(first - 1e-3 * jmed[j_states[0]], 0.0)
    rj = em.emit(label, list(jmed.values()), controller="LRMPC", implementation="jax", unit="ms", n_states=len(j_states),
                 repeats_per_state=reps, compile_s=comp, compile_note="first call minus a timed call; ~0 when "
                 "the same shapes were compiled earlier in this run", hard_case_fraction=float(np.mean(
                     [bool(np.asarray(s.hard_case)) for s in jsols.values()])),
                 **_solve_stats(list(jsols.values())), **extra)
    rs = em.emit(label, list(smed.values()), controller="LRMPC", implementation="scipy", unit="ms",
                 n_states=len(s_states), repeats_per_state=1, max_abs_u_diff_vs_jax=max(du),
                 **_solve_stats(ssols), **extra)
    em.ratio("speedup_" + label, "LRMPC", rs, {**rj, **summary([jmed[k] for k in s_states])},
             paired_states=len(s_states), **extra)


def bench_scaling_np(ctx: Context, em: Emitter, controllers, pbar=None):
    """LRMPC per-sample time against the horizon Np (warm=None; states of the Np = 5 loop)."""
    import lrmpc_jax as lj

    if "LRMPC" not in controllers:
        return
    reps = 3 if ctx.quick else 5
    j_states = list(range(0, STEPS, 18)) if ctx.quick else list(range(0, STEPS, 6))
    s_states = j_states[::2] if ctx.quick else j_states[::2]
    X, _ = ctx.states("LRMPC")
    for Np in (5, 10, 20, 40):
        _status(pbar, f"scaling_np Np={Np}")
        p = lj.paper_problem(Np=Np)
        U, Y = ctx.windows(Np)
        _scaling_point(ctx, em, "scaling_np", Np, lj.LRMPC(p), scipy_controller("LRMPC", p), X, U, Y,
                       j_states, s_states, reps, Np=Np,
                       note="states of the Np=5 scenario-1 loop, references of length Np; warm=None")
        _tick(pbar)


def bench_scaling_ntheta(ctx: Context, em: Emitter, controllers, pbar=None):
    """LRMPC per-sample time against the number k of uncertain parameters (C restricted to theta[:k])."""
    import lrmpc_jax as lj

    if "LRMPC" not in controllers:
        return
    reps = 3 if ctx.quick else 5
    j_states = list(range(0, STEPS, 18)) if ctx.quick else list(range(0, STEPS, 6))
    s_states = j_states[::2]
    X, (U, Y) = ctx.states("LRMPC")
    names = lj.paper_problem().model.theta_names
    for k in ((1, 6) if ctx.quick else (1, 2, 4, 6)):
        _status(pbar, f"scaling_ntheta k={k}")
        p = _reduced_problem(k)
        _scaling_point(ctx, em, "scaling_ntheta", k, lj.LRMPC(p), _restricted_scipy_lrmpc(ctx.prob, k), X, U, Y,
                       j_states, s_states, reps, n_uncertain=k, uncertain=list(names[:k]),
                       method="C restricted: only theta[:k] uncertain, gamma = ||dtheta_max[:k]|| (ball); JAX: a model "
                              "with k parameters (G_theta is Np x k); scipy: FD of all 6, C = G_theta[:, :k]")
        _tick(pbar)


# --------------------------------------------------------------------- Monte-Carlo scaling (subprocesses)


def _proc_status_mb(field):
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:  # pragma: no cover
        pass
    return None


def _rss_mb():
    """Current resident memory (MB)."""
    v = _proc_status_mb("VmRSS")
    return float("nan") if v is None else v


def _peak_rss_mb():
    """Peak resident memory of this process image (MB): ``VmHWM``, which starts afresh at exec.

    (``ru_maxrss`` does not: on Linux a child started by fork/vfork + exec inherits
    the parent's high-water mark, so a subprocess of a 1.6 GB benchmark process
    reports >= 1.6 GB whatever it does. It is the fallback where /proc is missing.)
    """
    v = _proc_status_mb("VmHWM")
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0 if v is None else v


def _aot_compile_mc(ctrl, key, n):
    """Seconds to lower + compile the batch that ``lj.monte_carlo(ctrl, key, n_runs=n)`` runs (None if the
    library's internals differ from what this expects). The executable is cached, so the next call reuses it."""
    try:
        from .montecarlo import _run_batch_jit, draw_parameters, noise_keys
        from .references import case1_references

        prob = ctrl.prob
        ref = case1_references(prob, STEPS)
        args = (ctrl, jnp.asarray(prob.x0, jnp.float64), ref.u_ref, ref.y_ref, draw_parameters(prob, key, n),
                noise_keys(key, n), jnp.asarray(0.1, jnp.float64))
        t0 = time.perf_counter()
        _run_batch_jit.lower(*args, STEPS, None, "nonfinite", jnp.asarray(0.0, jnp.float64)).compile()
        return time.perf_counter() - t0
    except Exception:  # pragma: no cover - a changed internal signature: fall back to first-call timing
        return None


def mc_worker(n_runs: int, repeats: int, chunk_size: Optional[int], seed: int = 0) -> Dict[str, Any]:
    """Run in its own process: LRMPC Monte-Carlo of ``n_runs``; times and memory."""
    import lrmpc_jax as lj

    prob = lj.paper_problem()
    ctrl = lj.LRMPC(prob)
    key = jax.random.PRNGKey(seed)
    rss0 = _rss_mb()
    aot = _aot_compile_mc(ctrl, key, n_runs if chunk_size is None else min(chunk_size, n_runs))
    peak_compile = _peak_rss_mb()
    first, mc = time_call(lj.monte_carlo, ctrl, key, n_runs=n_runs, chunk_size=chunk_size)
    peak_first = _peak_rss_mb()
    result_mb = sum(np.asarray(a).nbytes for a in jax.tree_util.tree_leaves(mc)) / 2 ** 20
    del mc
    if repeats > 0:
        times = timeit(lj.monte_carlo, ctrl, key, n_runs=n_runs, chunk_size=chunk_size, repeats=repeats, warmup=0)
    elif aot is not None:  # compiled ahead of time: the first call was already a run
        times = [first]
    else:
        times = timeit(lj.monte_carlo, ctrl, key, n_runs=n_runs, chunk_size=chunk_size, repeats=1, warmup=0)
    peak = _peak_rss_mb()
    stats = None
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # pragma: no cover
        pass
    return {"n_runs": n_runs, "times": times, "first_call_s": first, "aot_compile_s": aot, "rss_before_mb": rss0,
            "maxrss_after_compile_mb": peak_compile,
            "maxrss_after_first_call_mb": peak_first, "maxrss_mb": peak, "result_mb": result_mb,
            "chunk_size": chunk_size, "jax_memory_stats": stats}


def bench_scaling_mc(ctx: Context, em: Emitter, controllers, pbar=None, chunk_size=None):
    """LRMPC Monte-Carlo time and peak memory against the number of runs (one subprocess per size)."""
    if "LRMPC" not in controllers:
        return
    sizes = [(1, None), (10, None), (100, None)]
    if not ctx.quick:
        sizes += [(1000, None), (10000, None), (10000, 100)]
    for n, chunk in sizes:
        _status(pbar, f"scaling_mc {n} runs" + (f" (chunk_size {chunk})" if chunk else ""))
        reps = 0 if n >= 1000 else (1 if ctx.quick else 3)  # 0: the first call after the AOT compile is the run
        if chunk is None and chunk_size and n > chunk_size:
            chunk = chunk_size
        cmd = [sys.executable, "-m", "lrmpc_jax.bench", "--mc-worker", str(n), "--repeats", str(reps),
               "--seed", str(ctx.seed)] + (["--chunk", str(chunk)] if chunk else [])
        p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if p.returncode != 0:
            em.emit("scaling_mc", [float("nan")], controller="LRMPC", implementation="jax", unit="s", n_runs=n,
                    error=p.stderr[-2000:], returncode=p.returncode)
            _tick(pbar)
            continue
        r = json.loads(p.stdout.strip().splitlines()[-1])
        med = statistics.median(r["times"])
        em.emit("scaling_mc", r["times"], controller="LRMPC", implementation="jax", unit="s", n_runs=n, steps=STEPS,
                per_run_ms=1e3 * med / n, runs_per_s=n / med,
                compile_s=r["aot_compile_s"] if r.get("aot_compile_s") is not None else max(r["first_call_s"] - med, 0.0),
                compile_method="lower().compile() of the batch" if r.get("aot_compile_s") is not None
                else "first call minus timed call",
                peak_rss_after_compile_mb=r.get("maxrss_after_compile_mb"),
                first_call_s=r["first_call_s"], peak_rss_mb=r["maxrss_mb"],
                peak_rss_after_first_call_mb=r["maxrss_after_first_call_mb"], rss_before_mb=r["rss_before_mb"],
                result_mb=r["result_mb"], chunk_size=r["chunk_size"], jax_memory_stats=r["jax_memory_stats"],
                memory_note="peak_rss_mb: VmHWM (peak resident memory) of a fresh process per size, import + "
                            "compile included; peak_rss_after_compile_mb: the same before the first run; "
                            "rss_before_mb: after import; result_mb: bytes of the returned pytree")
        _tick(pbar)


# =============================================================================
# Driver, markdown and command line
# =============================================================================

_FUNCS = {"per_sample": bench_per_sample, "closed_loop": bench_closed_loop, "monte_carlo": bench_monte_carlo,
          "scaling_np": bench_scaling_np, "scaling_ntheta": bench_scaling_ntheta, "scaling_mc": bench_scaling_mc}


def _status(pbar, text):
    if pbar is not None:
        pbar.set_description(text)
        pbar.refresh()


def _tick(pbar):
    if pbar is not None:
        pbar.update(1)


def parse_only(only) -> Tuple[List[str], List[str]]:
    """``--only`` (comma-separated bench and/or controller names) -> (benches, controllers)."""
    if not only:
        return list(BENCHES), list(CONTROLLERS)
    items = [s.strip() for s in (",".join(only) if isinstance(only, (list, tuple)) else only).split(",") if s.strip()]
    bad = [s for s in items if s not in BENCHES and s.upper() not in CONTROLLERS]
    if bad:
        raise ValueError(f"--only: unknown name(s) {bad}; known: {list(BENCHES) + list(CONTROLLERS)}")
    b = [s for s in BENCHES if s in items] or list(BENCHES)
    c = [s for s in CONTROLLERS if s in [i.upper() for i in items]] or list(CONTROLLERS)
    return b, c


def run_suite(quick: bool = False, only=None, jsonl: Optional[str] = None, progress: bool = True,
              stream=None, seed: int = 0, mc_chunk: Optional[int] = None) -> List[Dict[str, Any]]:
    """Run the benchmarks; return the records (also printed as JSON lines to ``stream``, default stdout)."""
    from tqdm import tqdm

    benches, ctrls = parse_only(only)
    ctx = Context(quick, seed)
    em = Emitter(stream, jsonl)
    per_ctrl = {"per_sample", "closed_loop", "monte_carlo"}
    fixed = {"scaling_np": 4, "scaling_ntheta": 2 if quick else 4, "scaling_mc": 3 if quick else 6}
    total = sum(len(ctrls) if b in per_ctrl else (fixed[b] if "LRMPC" in ctrls else 0) for b in benches)
    pbar = tqdm(total=total, file=sys.stderr, disable=not progress, unit="task", dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        cache_dir = jax.config.jax_compilation_cache_dir
    except AttributeError:  # pragma: no cover
        cache_dir = None
    em.emit("suite_start", [0.0], controller="-", implementation="-", unit="s", quick=quick, benches=benches,
            controllers=ctrls, persistent_compilation_cache=cache_dir or None)
    try:
        for b in benches:
            if b == "scaling_mc":
                bench_scaling_mc(ctx, em, ctrls, pbar, chunk_size=mc_chunk)
            else:
                _FUNCS[b](ctx, em, ctrls, pbar)
    finally:
        pbar.close()
        em.emit("suite_wall_time", [time.perf_counter() - t0], controller="-", implementation="-", unit="s",
                quick=quick)
        em.close()
    return em.records


def _g(v, d=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(v)
    v = float(v)
    if v == 0:
        return "0"
    return f"{v:.{d}g}" if 1e-3 <= abs(v) < 1e5 else f"{v:.{d - 1}e}"


def markdown(records: List[Dict[str, Any]]) -> str:
    """The records as markdown tables."""
    by = lambda name, impl=None: [r for r in records if r["name"] == name  # noqa: E731
                                  and (impl is None or r["implementation"] == impl)]
    find = lambda name, ctrl, impl, **kw: next((r for r in records if r["name"] == name  # noqa: E731
                                                 and r["controller"] == ctrl and r["implementation"] == impl
                                                 and all(r.get(k) == v for k, v in kw.items())), None)
    m = records[0]["machine"] if records else machine_info()
    start = next((r for r in records if r["name"] == "suite_start"), None)
    end = next((r for r in records if r["name"] == "suite_wall_time"), None)
    out = ["# lrmpc_jax benchmarks: JAX against the scipy baseline", ""]
    out.append(f"Machine: {m['platform']}, {m['processor']}, {m['cpu_count']} CPUs; jax {m['jax']} "
               f"({m['backend']}, {m['device']}), numpy {m.get('numpy', '?')}, scipy {m.get('scipy', '?')}.")
    if start:
        out.append(f"Load average (1/5/15 min) at start {start['loadavg']}"
                   + (f", at end {end['loadavg']}; suite wall time {end['median']:.0f} s" if end else "")
                   + (" (`--quick`)." if start.get("quick") else "."))
    if start and start.get("persistent_compilation_cache"):
        out.append(f"JAX's persistent compilation cache was on ({start['persistent_compilation_cache']}): compile "
                   "times may be cache loads (unset `LRMPC_CACHE_DIR` to measure real compiles; the "
                   "Monte-Carlo scaling subprocesses always compile).")
    out.append("All times after compilation (compile time in its own column); JAX: median of repeated calls per "
               "state; ratios: scipy / JAX of the medians measured in the same run on the same inputs.")
    out.append("")
    rows = by("per_sample")
    if rows:
        out += ["## Per-sample solve time (paper Table III layout, ms)", "",
                "| controller | implementation | min | mean | max | median | jitted core median | states | "
                "compile [s] | converged | paper MATLAB min / mean / max |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            p = r.get("paper_matlab_ms", {})
            out.append(f"| {r['controller']} | {r['implementation']} | {_g(r['min'])} | {_g(r['mean'])} | "
                       f"{_g(r['max'])} | {_g(r['median'])} | {_g(r.get('core_median'))} | {r['n_states']} | "
                       f"{_g(r.get('compile_s'))} | "
                       f"{_g(r.get('converged_fraction'))} | "
                       f"{_g(p.get('min'))} / {_g(p.get('mean'))} / {_g(p.get('max'))} |")
        out.append("")
    rows = by("closed_loop")
    if rows:
        out += ["## One 144-sample closed loop (scenario 1, s)", "",
                "| controller | implementation | median | min | max | per sample [ms] | compile [s] | note |",
                "|---|---|---|---|---|---|---|---|"]
        for r in rows:
            ex = r.get("extrapolated_from")
            note = f"extrapolated from {ex['steps']} samples" if ex else ""
            out.append(f"| {r['controller']} | {r['implementation']} | {_g(r['median'])} | {_g(r['min'])} | "
                       f"{_g(r['max'])} | {_g(r['per_sample_ms'])} | {_g(r.get('compile_s'))} | {note} |")
        out.append("")
    rows = by("monte_carlo") + by("monte_carlo_python_loop")
    if rows:
        out += ["## Monte-Carlo (s for all runs)", "",
                "| controller | implementation | variant | runs | time | per run [ms] | compile [s] | note |",
                "|---|---|---|---|---|---|---|---|"]
        for r in sorted(rows, key=lambda r: CONTROLLERS.index(r["controller"])):
            ex = r.get("extrapolated_from")
            note = ""
            if ex:
                note = f"extrapolated from {ex['runs']} run(s)" + (f" of {ex['steps']} samples" if "steps" in ex
                                                                   and ex["steps"] != STEPS else "")
            var = ("vmapped lj.monte_carlo" if r["name"] == "monte_carlo" else "loop of jitted lj.simulate") \
                if r["implementation"] == "jax" else "loop of simulate_scipy"
            out.append(f"| {r['controller']} | {r['implementation']} | {var} | {r['n_runs']} | {_g(r['median'])} | "
                       f"{_g(r['per_run_ms'])} | {_g(r.get('compile_s'))} | {note} |")
        out.append("")
    for label, key, title in (("scaling_np", "Np", "LRMPC per-sample time against Np (ms)"),
                              ("scaling_ntheta", "n_uncertain",
                               "LRMPC per-sample time against the number of uncertain parameters (ms, C restricted)")):
        rows = by(label, "jax")
        if rows:
            out += [f"## {title}", "", f"| {key} | JAX median | JAX max | scipy median | scipy max | scipy/JAX | "
                    "JAX compile [s] | hard case | max abs u diff |", "|---|---|---|---|---|---|---|---|---|"]
            for r in rows:
                s = find(label, "LRMPC", "scipy", **{key: r[key]})
                q = find("speedup_" + label, "LRMPC", "scipy/jax", **{key: r[key]})
                out.append(f"| {r[key]} | {_g(r['median'])} | {_g(r['max'])} | {_g(s and s['median'])} | "
                           f"{_g(s and s['max'])} | {_g(q and q['median'])} | {_g(r.get('compile_s'))} | "
                           f"{_g(r.get('hard_case_fraction'))} | {_g(s and s.get('max_abs_u_diff_vs_jax'))} |")
            out.append("")
    rows = by("scaling_mc")
    if rows:
        out += ["## LRMPC Monte-Carlo against the number of runs (one vmapped call, fresh process per size)", "",
                "| runs | chunk_size | time [s] | per run [ms] | runs/s | compile [s] | peak RSS after compile [MB] | "
                "peak RSS [MB] | result [MB] |", "|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            out.append(f"| {r['n_runs']} | {r.get('chunk_size') or '-'} | {_g(r['median'])} | "
                       f"{_g(r.get('per_run_ms'))} | {_g(r.get('runs_per_s'))} | {_g(r.get('compile_s'))} | "
                       f"{_g(r.get('peak_rss_after_compile_mb'))} | {_g(r.get('peak_rss_mb'))} | "
                       f"{_g(r.get('result_mb'))} |")
        out.append("")
        out.append("Peak RSS: `VmHWM` of a fresh process per size (import and compile included; about 210 MB after "
                   "`import lrmpc_jax`).")
        out.append("")
    rows = [r for r in records if r["implementation"] == "scipy/jax"]
    if rows:
        out += ["## Speed-ups (scipy / JAX)", "",
                "| measurement | controller | ratio of medians | ratio of means | target | met | note |",
                "|---|---|---|---|---|---|---|"]
        for r in rows:
            what = r["name"].replace("speedup_", "")
            if "Np" in r:
                what += f" Np={r['Np']}"
            if "n_uncertain" in r:
                what += f" k={r['n_uncertain']}"
            tgt = r.get("target")
            met = "" if tgt is None else ("yes" if r["meets_target"] else "**no**")
            note = ""
            if "ratio_core" in r:
                note = f"against the jitted core: {_g(r['ratio_core'])}"
            elif r["name"] == "speedup_monte_carlo":
                note = "scipy extrapolated per run"
            elif r["name"] == "speedup_closed_loop" and r.get("of"):
                s_rec = find("closed_loop", r["controller"], "scipy")
                if s_rec and s_rec.get("extrapolated_from"):
                    note = "scipy extrapolated from part of the loop"
            out.append(f"| {what} | {r['controller']} | {_g(r['ratio_of_medians'])} | {_g(r['ratio_of_means'])} | "
                       f"{'>= ' + _g(tgt) if tgt else ''} | {met} | {note} |")
        out.append("")
    return "\n".join(out)


def build_parser(prog="bench_suite.py"):
    ap = argparse.ArgumentParser(prog=prog, description="lrmpc_jax benchmark suite: JAX against scipy, JSON lines "
                                 "on stdout (see lrmpc_jax/bench.py for what each measures)")
    ap.add_argument("--quick", action="store_true", help="fewer repeats, states, runs and sizes (a few minutes)")
    ap.add_argument("--out", default=None, help="also write the JSON lines to this file (FILE.jsonl)")
    ap.add_argument("--md", default=None, help="also write the markdown tables to this file")
    ap.add_argument("--only", action="append", default=None,
                    help=f"comma-separated benchmarks {list(BENCHES)} and/or controllers {list(CONTROLLERS)}")
    ap.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    ap.add_argument("--mc-chunk", type=int, default=None, help="chunk_size for the Monte-Carlo scaling sizes above it")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--pin-core", type=int, default=None,
                    help="pin the process to this CPU core (single-threaded XLA: lowest per-solve latency)")
    ap.add_argument("--mc-worker", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--repeats", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--chunk", type=int, default=None, help=argparse.SUPPRESS)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.pin_core is not None:
        pin_to_core(args.pin_core)
    if args.mc_worker is not None:
        print(json.dumps(_plain(mc_worker(args.mc_worker, args.repeats, args.chunk, args.seed))), flush=True)
        return 0
    try:
        parse_only(args.only)
    except ValueError as e:
        print(str(e), file=sys.stderr)
        return 2
    recs = run_suite(quick=args.quick, only=args.only, jsonl=args.out, progress=not args.no_progress,
                     seed=args.seed, mc_chunk=args.mc_chunk)
    if args.md:
        with open(args.md, "w") as f:
            f.write(markdown(recs) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
