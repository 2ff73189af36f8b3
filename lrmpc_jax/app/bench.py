"""Benchmark suite: every JAX controller against the scipy baseline, side by side.

Run it as ``lrmpc bench [--quick | --smoke] [--out DIR]`` (writes ``DIR/bench.jsonl``
and ``DIR/bench.md``) or ``python benchmarks/bench_suite.py [--quick | --smoke]
[--out FILE.jsonl] [--md FILE.md] [--only NAME]``. One JSON line per measurement
goes to stdout, the progress bar to stderr.

Every line has ``name, controller, implementation ("jax" | "scipy" | "scipy/jax"
for ratios), n, median, min, max, mean, unit, machine`` (platform, processor,
cpu_count, affinity, jax version, backend, device) plus ``loadavg`` (1/5/15-minute
load when the line was written) and extras (iterations, converged fraction,
compile_s, agreement with the other implementation, ...). Timings are wall clock,
after compilation (compile time is its own field), every JAX result blocked on
with ``jax.block_until_ready``.

Only the public API is used: ``import lrmpc_jax as lj`` (``ctrl.solve``,
``ctrl.solve_core``, ``ctrl.init_warm``, ``lj.simulate``, ``lj.monte_carlo``, ...),
the case study's :mod:`lrmpc_jax.cases.droop.scipy_baseline`, and the shared
helpers of :mod:`lrmpc_jax.app.report`. The library never imports this module.

Measurements (``--only`` takes these names and/or controller names, comma-separated):

``per_sample``
    one solve of each controller (public ``ctrl.solve`` of both implementations)
    on the states of a real closed loop: the JAX scenario-1 loop of that
    controller (theta_real plant, noise 0.1, seed 0), measured state
    [y_k, Q_k, S_k] (``Trajectory.x_seen``), reference windows and the warm start
    the loop used (the solution of sample k-1; at k = 0 ``ctrl.init_warm``). JAX:
    per state the median of ``repeats`` calls after a warm-up call; scipy: one
    call per state. min/mean/max over the states (the paper's Table III layout),
    beside the paper's MATLAB values.
``closed_loop``
    one 144-sample closed loop (scenario 1): ``lj.simulate`` against
    ``simulate_scipy`` replaying the same noise (read back from the JAX trajectory).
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
    compile time from JAX's compile events (:class:`~lrmpc_jax.app.report.CompileTimer`)
    of the first call.

Speed-up lines (``implementation: "scipy/jax"``, ``unit: "x"``) give scipy's
median over JAX's median (``ratio_of_means`` too) and the speed-up target:
LRMPC per-sample >= 50x, NMPC and RNMPC >= 20x, 100-run Monte-Carlo >= 500x.

``--smoke`` runs every benchmark at tiny sizes (a couple of states and runs;
unless ``--only`` names controllers, NMPC for the per-controller benchmarks and
LRMPC, on the NMPC loop's states, for the scaling ones): a check that the suite
works, in well under a minute of CPU; its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import statistics
import subprocess
import sys
import time
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .report import (
    PAPER_TABLE3,
    CompileTimer,
    Emitter,
    fmt_cell,
    machine_info,
    markdown_table,
    paper_table3_ms,
    peak_rss_mb,
    pin_to_core,
    plain,
    rss_mb,
    strong_types,
    summary,
    time_call,
    timeit,
)

__all__ = ["BENCHES", "CONTROLLERS", "PAPER_TABLE3", "TARGETS", "main", "markdown", "parse_only", "pin_to_core",
           "run_suite"]

STEPS = 144
BENCHES = ("per_sample", "closed_loop", "monte_carlo", "scaling_np", "scaling_ntheta", "scaling_mc")
CONTROLLERS = ("NMPC", "RNMPC", "LRMPC")
#: --smoke without controllers named: NMPC for the per-controller benchmarks, LRMPC for the scaling ones
SMOKE_CONTROLLERS = ("NMPC", "LRMPC")

#: speed-up targets of the project (scipy / jax).
TARGETS = {("per_sample", "LRMPC"): 50.0, ("per_sample", "NMPC"): 20.0, ("per_sample", "RNMPC"): 20.0,
           ("monte_carlo", "NMPC"): 500.0, ("monte_carlo", "RNMPC"): 500.0, ("monte_carlo", "LRMPC"): 500.0}


@dataclasses.dataclass(frozen=True)
class Sizes:
    """How much each benchmark does, by mode ("full", "quick", "smoke")."""

    mode: str
    reps: int  # timed calls per state (per_sample)
    j_states: tuple[int, ...]  # states timed on the JAX side (per_sample)
    s_states: tuple[int, ...]  # states timed on the scipy side (per_sample)
    loop_reps: int  # timed closed loops (closed_loop)
    s_steps: int  # samples of the scipy closed loops (closed_loop, monte_carlo)
    mc_runs: int
    mc_scipy_runs: int
    mc_python_loop_runs: int
    scale_reps: int
    scale_states: tuple[int, ...]
    nps: tuple[int, ...]
    nthetas: tuple[int, ...]
    mc_sizes: tuple[tuple[int, Optional[int]], ...]  # (runs, chunk_size)

    @staticmethod
    def of(mode: str) -> Sizes:
        all_states = tuple(range(STEPS))
        if mode == "full":
            return Sizes(mode, 7, all_states, all_states, 5, STEPS, 100, 2, 10, 5, tuple(range(0, STEPS, 6)),
                         (5, 10, 20, 40), (1, 2, 4, 6),
                         ((1, None), (10, None), (100, None), (1000, None), (10000, None), (10000, 100)))
        if mode == "quick":
            return Sizes(mode, 3, tuple(range(0, STEPS, 4)), tuple(range(0, STEPS, 12)), 3, 36, 20, 1, 3, 3,
                         tuple(range(0, STEPS, 18)), (5, 10, 20, 40), (1, 6), ((1, None), (10, None), (100, None)))
        if mode == "smoke":
            return Sizes(mode, 1, (0, 1, 2), (1,), 1, 3, 2, 1, 1, 1, (0, 72), (5,), (1,), ((3, 2),))
        raise ValueError(f"unknown mode {mode!r}")


# =============================================================================
# Problem set-up shared by the benchmarks
# =============================================================================


def jax_controller(name: str, prob):
    import lrmpc_jax as lj

    return {"NMPC": lj.NMPC, "LRMPC": lj.LRMPC, "RNMPC": lj.RNMPC}[name](prob)


def scipy_controller(name: str, prob):
    from ..cases.droop import scipy_baseline as sb

    return {"NMPC": sb.ScipyNMPC, "LRMPC": sb.ScipyLRMPC, "RNMPC": sb.ScipyRNMPC}[name](prob)


def _tree_index(tree, k):
    return jax.tree_util.tree_map(lambda a: a[k], tree)


def _measured_output_noise(traj) -> np.ndarray:
    """The measurement noise of a closed loop, read back: y_k - X_k."""
    return np.asarray(traj.y) - np.asarray(traj.x)[..., :-1, 0]


class Context:
    """Lazily built, cached inputs shared by the benchmarks (problem, references, closed loops)."""

    def __init__(self, sizes: Sizes, seed: int = 0):
        import lrmpc_jax as lj

        self.sizes = sizes
        self.quick = sizes.mode != "full"
        self.seed = seed
        self.prob = lj.paper_problem()
        self.refs = lj.case1_references(self.prob, steps=STEPS)
        self.theta_real = lj.theta_real(self.prob)
        self._jax: dict[str, Any] = {}
        self._loops: dict[str, Any] = {}

    def ctrl(self, name):
        if name not in self._jax:
            self._jax[name] = jax_controller(name, self.prob)
        return self._jax[name]

    def simulate_kwargs(self):
        return dict(steps=STEPS, theta_plant=self.theta_real, key=jax.random.PRNGKey(self.seed), noise_std=0.1)

    def loop(self, name):
        """(trajectory, compile+first-call seconds) of the scenario-1 JAX closed loop of ``name``."""
        import lrmpc_jax as lj

        if name not in self._loops:
            dt, tr = time_call(lj.simulate, self.ctrl(name), self.prob.x0, self.refs.u_ref, self.refs.y_ref,
                               **self.simulate_kwargs())
            self._loops[name] = (tr, dt)
        return self._loops[name]

    def states(self, name):
        """Measured states [y_k, Q_k, S_k] and reference windows of the loop of ``name``: X [144, 3], U, Y [144, Np]."""
        tr, _ = self.loop(name)
        return np.asarray(tr.x_seen), self.windows(self.prob.Np)

    def scaling_states(self):
        """States for the scaling benchmarks: those of the LRMPC loop (``--smoke``: of a loop already run,
        which saves compiling the LRMPC loop)."""
        name = "LRMPC"
        if self.sizes.mode == "smoke" and name not in self._loops and self._loops:
            name = next(iter(self._loops))
        return self.states(name)

    def windows(self, Np):
        import lrmpc_jax as lj

        from .report import reference_windows

        refs = self.refs if Np == self.prob.Np else lj.case1_references(lj.paper_problem(Np=Np), steps=STEPS)
        return reference_windows(refs.u_ref, refs.y_ref, Np, STEPS)


# =============================================================================
# The benchmarks
# =============================================================================


def _solve_stats(sols):
    conv = [bool(np.all(np.asarray(s.converged))) for s in sols]
    it = [float(np.asarray(getattr(s, "iterations", getattr(s, "nit", np.nan)))) for s in sols]
    return {"converged_fraction": float(np.mean(conv)) if conv else None,
            "iterations_mean": float(np.nanmean(it)) if it else None}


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
    from ..cases.droop.scipy_baseline import BaselineSolution

    sz = ctx.sizes
    j_states, s_states = list(sz.j_states), list(sz.s_states)
    for name in controllers:
        _status(pbar, f"per_sample {name}")
        cj = ctx.ctrl(name)
        cs = scipy_controller(name, ctx.prob)
        tr, _ = ctx.loop(name)
        X, (U, Y) = ctx.states(name)
        info = tr.info
        # what lj.simulate passes at sample 0 (strong types: the same compiled solve as a solution's)
        warm0 = strong_types(cj.init_warm(jnp.asarray(U[0])))

        def warm_j(k, info=info, warm0=warm0):
            return warm0 if k == 0 else _tree_index(info, k - 1)

        def warm_s(k, info=info, warm0=warm0):
            u = warm0.u if k == 0 else info.u[k - 1]
            return BaselineSolution(u=np.asarray(u), value=float("nan"), converged=True)

        # compile ctrl.solve with a warm start (every state has one)
        a0 = (jnp.asarray(X[0]), jnp.asarray(U[0]), jnp.asarray(Y[0]))
        with CompileTimer() as ct:
            first, _ = time_call(cj.solve, *a0, warm=warm_j(1))
            time_call(cj.solve, *a0, warm=warm_j(0))  # no second compile (strong types)
        # the jitted core alone (no public input checks), for reference, interleaved with the rest
        core = jax.jit(lambda x, u, y, w, cj=cj: cj.solve_core(x, u, y, None, w))
        cmed: dict[int, float] = {}
        jmed, jraw, jsols, smed, ssols, du = _time_states(cj, cs, j_states, X, U, Y, warm_j, warm_s, sz.reps,
                                                          s_states, core=core, cmed=cmed)
        core_med = list(cmed.values())
        paper = paper_table3_ms(name)
        rj = em.emit("per_sample", list(jmed.values()), controller=name, implementation="jax", unit="ms",
                     n_states=len(j_states), repeats_per_state=sz.reps, compile_s=ct.seconds, first_call_s=first,
                     max_single_call=max(jraw), core_median=statistics.median(core_med),
                     core_mean=statistics.fmean(core_med), core_n_states=len(core_med),
                     paper_matlab_ms=paper, **_solve_stats(list(jsols.values())),
                     note="public ctrl.solve (input checks + jitted solve); core_*: the jitted solve_core alone")
        rs = em.emit("per_sample", list(smed.values()), controller=name, implementation="scipy", unit="ms",
                     n_states=len(s_states), repeats_per_state=1, max_abs_u_diff_vs_jax=max(du),
                     paper_matlab_ms=paper, **_solve_stats(ssols))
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

    from ..cases.droop.scipy_baseline import simulate_scipy

    sz = ctx.sizes
    s_steps = sz.s_steps
    for name in controllers:
        _status(pbar, f"closed_loop {name}")
        cj = ctx.ctrl(name)
        args = (cj, ctx.prob.x0, ctx.refs.u_ref, ctx.refs.y_ref)
        tr, first = ctx.loop(name)
        t = timeit(lj.simulate, *args, repeats=sz.loop_reps, warmup=0, **ctx.simulate_kwargs())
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
                            noise=_measured_output_noise(tr)[:s_steps])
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

    from ..cases.droop.scipy_baseline import simulate_scipy

    sz = ctx.sizes
    n_runs, n_scipy, s_steps, n_loop = sz.mc_runs, sz.mc_scipy_runs, sz.s_steps, sz.mc_python_loop_runs
    key = jax.random.PRNGKey(ctx.seed)
    loop_keys = jax.random.split(jax.random.fold_in(key, 7), n_loop + 1)
    for name in controllers:
        _status(pbar, f"monte_carlo {name} ({n_runs} runs)")
        cj = ctx.ctrl(name)
        with CompileTimer() as ct:
            first, mc = time_call(lj.monte_carlo, cj, key, n_runs=n_runs)
        reps = 1 if (ctx.quick or name == "RNMPC") else 2
        t = timeit(lj.monte_carlo, cj, key, n_runs=n_runs, repeats=reps, warmup=0)
        med = statistics.median(t)
        s = lj.summarize(mc)
        rj = em.emit("monte_carlo", t, controller=name, implementation="jax", unit="s", n_runs=n_runs,
                     steps=STEPS, per_run_ms=1e3 * med / n_runs, compile_s=ct.seconds, first_call_s=first,
                     converged_fraction=1.0 - s["failed_solves"] / s["total_solves"],
                     failed_solves=s["failed_solves"], std_of_mean_error=s["std_of_mean_error"],
                     mean_of_mean_error=s["mean_of_mean_error"], variant="one vmapped, jitted call")
        # the JAX Python loop of lj.simulate over a few of the same parameter draws (compiled by closed_loop)
        thetas = np.asarray(mc.theta)
        tl = []
        for i in range(n_loop + 1):
            dt, _ = time_call(lj.simulate, cj, ctx.prob.x0, ctx.refs.u_ref, ctx.refs.y_ref, steps=STEPS,
                              theta_plant=jnp.asarray(thetas[i % n_runs]), key=loop_keys[i], noise_std=0.1)
            tl.append(dt)
        tl = tl[1:]  # the first may compile
        em.emit("monte_carlo_python_loop", [v * n_runs for v in tl], controller=name, implementation="jax", unit="s",
                n_runs=n_runs, steps=STEPS, per_run_ms=1e3 * statistics.median(tl),
                extrapolated_from={"runs": n_loop, "of": n_runs},
                variant="Python loop of jitted lj.simulate (reference for the vmapped call)")
        # scipy: the same draws and noise (read back from the JAX runs), a subset of the runs
        cs = scipy_controller(name, ctx.prob)
        n = s_steps + ctx.prob.Np
        noise = _measured_output_noise(mc)
        per_run, dme = [], []
        for i in range(n_scipy):
            _status(pbar, f"monte_carlo {name}: scipy run {i + 1}/{n_scipy}")
            t0 = time.perf_counter()
            ts = simulate_scipy(cs, np.asarray(ctx.prob.x0), np.asarray(ctx.refs.u_ref)[:n],
                                np.asarray(ctx.refs.y_ref)[:n], s_steps, theta_plant=thetas[i],
                                noise=noise[i, :s_steps])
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


@functools.cache
def _reduced_problem(k: int):
    """The paper's problem with the Droop model whose parameter vector is theta[:k] (the rest fixed at nominal)."""
    import lrmpc_jax as lj

    from ..cases.droop.model import DROOP, DROOP_THETA_NOM, droop_rhs

    p = lj.paper_problem()
    if k == p.model.ntheta:
        return p
    full = jnp.asarray(DROOP_THETA_NOM, jnp.float64)

    def rhs(x, u, w, th):
        return droop_rhs(x, u, w, full.at[:k].set(th))

    model = dataclasses.replace(DROOP, rhs=rhs, ntheta=k, theta_names=DROOP.theta_names[:k],
                                theta_increases_output=DROOP.theta_increases_output[:k], name=f"droop_theta{k}")
    return lj.make_problem(model=model, Np=p.Np, Ts=p.Ts, Td=p.Td, V=p.V, W=p.W, u_min=p.u_min, u_max=p.u_max,
                           theta_nom=p.theta_nom[:k], dtheta_max=p.dtheta_max[:k], w=p.w, x0=p.x0)


def _restricted_scipy_lrmpc(prob, k):
    from ..cases.droop.scipy_baseline import ScipyLRMPC

    class RestrictedScipyLRMPC(ScipyLRMPC):
        """ScipyLRMPC with only the first k parameters uncertain (C = G_theta[:, :k])."""

        def __init__(self, prob):
            super().__init__(prob)
            self.gamma = float(np.linalg.norm(self.data.dtheta_max[:k]))

        def linear_data(self, x, u_ref, y_ref, w=None):
            A, b, C, gamma, lo, hi = super().linear_data(x, u_ref, y_ref, w)
            return A, b, C[:, :k], self.gamma, lo, hi

    return RestrictedScipyLRMPC(prob)


def _scaling_point(ctx, em, label, cj, cs, X, U, Y, j_states, s_states, reps, **extra):
    a0 = (jnp.asarray(X[j_states[0]]), jnp.asarray(U[j_states[0]]), jnp.asarray(Y[j_states[0]]))
    with CompileTimer() as ct:
        first, _ = time_call(cj.solve, *a0)
    none = lambda k: None
    jmed, jraw, jsols, smed, ssols, du = _time_states(cj, cs, j_states, X, U, Y, none, none, reps, s_states)
    rj = em.emit(label, list(jmed.values()), controller="LRMPC", implementation="jax", unit="ms",
                 n_states=len(j_states), repeats_per_state=reps, compile_s=ct.seconds, first_call_s=first,
                 compile_note="JAX compile events of the first call; ~0 when the same shapes were compiled earlier "
                              "in this run",
                 hard_case_fraction=float(np.mean([bool(np.asarray(s.hard_case)) for s in jsols.values()])),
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
    sz = ctx.sizes
    j_states = list(sz.scale_states)
    s_states = j_states[::2]
    X, _ = ctx.scaling_states()
    for Np in sz.nps:
        _status(pbar, f"scaling_np Np={Np}")
        p = lj.paper_problem(Np=Np)
        U, Y = ctx.windows(Np)
        _scaling_point(ctx, em, "scaling_np", lj.LRMPC(p), scipy_controller("LRMPC", p), X, U, Y,
                       j_states, s_states, sz.scale_reps, Np=Np,
                       note="states of the Np=5 scenario-1 loop, references of length Np; warm=None")
        _tick(pbar)


def bench_scaling_ntheta(ctx: Context, em: Emitter, controllers, pbar=None):
    """LRMPC per-sample time against the number k of uncertain parameters (C restricted to theta[:k])."""
    import lrmpc_jax as lj

    if "LRMPC" not in controllers:
        return
    sz = ctx.sizes
    j_states = list(sz.scale_states)
    s_states = j_states[::2]
    X, (U, Y) = ctx.scaling_states()
    names = ctx.prob.model.theta_names
    for k in sz.nthetas:
        _status(pbar, f"scaling_ntheta k={k}")
        _scaling_point(ctx, em, "scaling_ntheta", lj.LRMPC(_reduced_problem(k)), _restricted_scipy_lrmpc(ctx.prob, k),
                       X, U, Y, j_states, s_states, sz.scale_reps, n_uncertain=k, uncertain=list(names[:k]),
                       method="C restricted: only theta[:k] uncertain, gamma = ||dtheta_max[:k]|| (ball); JAX: a model "
                              "with k parameters (G_theta is Np x k); scipy: FD of all 6, C = G_theta[:, :k]")
        _tick(pbar)


# --------------------------------------------------------------------- Monte-Carlo scaling (subprocesses)


def mc_worker(n_runs: int, repeats: int, chunk_size: Optional[int], seed: int = 0) -> dict[str, Any]:
    """Run in its own process: LRMPC Monte-Carlo of ``n_runs``; times and memory.

    ``repeats`` = 0: time only the first call, less its compilation (JAX's compile
    events), for the sizes where a second call would take minutes.
    """
    import lrmpc_jax as lj

    prob = lj.paper_problem()
    ctrl = lj.LRMPC(prob)
    key = jax.random.PRNGKey(seed)
    rss0 = rss_mb()
    with CompileTimer() as ct:
        first, mc = time_call(lj.monte_carlo, ctrl, key, n_runs=n_runs, chunk_size=chunk_size)
    peak_first = peak_rss_mb()
    result_mb = sum(np.asarray(a).nbytes for a in jax.tree_util.tree_leaves(mc)) / 2 ** 20
    del mc
    if repeats > 0:
        times = timeit(lj.monte_carlo, ctrl, key, n_runs=n_runs, chunk_size=chunk_size, repeats=repeats, warmup=0)
        method = f"{repeats} timed call(s) after the first"
    else:
        times = [max(first - ct.seconds, 0.0)]
        method = "the first call less its compile time (JAX compile events)"
    peak = peak_rss_mb()
    stats = None
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # pragma: no cover - not every backend has memory stats
        pass
    return {"n_runs": n_runs, "times": times, "time_method": method, "first_call_s": first,
            "compile_s": ct.seconds, "xla_compiles": ct.compiles, "rss_before_mb": rss0,
            "maxrss_after_compile_mb": ct.peak_rss_after_compile_mb,
            "maxrss_after_first_call_mb": peak_first, "maxrss_mb": peak, "result_mb": result_mb,
            "chunk_size": chunk_size, "jax_memory_stats": stats}


def bench_scaling_mc(ctx: Context, em: Emitter, controllers, pbar=None, chunk_size=None):
    """LRMPC Monte-Carlo time and peak memory against the number of runs (one subprocess per size)."""
    if "LRMPC" not in controllers:
        return
    for n, chunk in ctx.sizes.mc_sizes:
        _status(pbar, f"scaling_mc {n} runs" + (f" (chunk_size {chunk})" if chunk else ""))
        reps = 0 if n >= 1000 else (1 if ctx.quick else 3)  # 0: the first call less its compile time
        if chunk is None and chunk_size and n > chunk_size:
            chunk = chunk_size
        cmd = [sys.executable, "-m", "lrmpc_jax.app.bench", "--mc-worker", str(n), "--repeats", str(reps),
               "--seed", str(ctx.seed)] + (["--chunk", str(chunk)] if chunk else [])
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0:
            em.emit("scaling_mc", [float("nan")], controller="LRMPC", implementation="jax", unit="s", n_runs=n,
                    error=p.stderr[-2000:], returncode=p.returncode)
            _tick(pbar)
            continue
        r = json.loads(p.stdout.strip().splitlines()[-1])
        med = statistics.median(r["times"])
        em.emit("scaling_mc", r["times"], controller="LRMPC", implementation="jax", unit="s", n_runs=n, steps=STEPS,
                per_run_ms=1e3 * med / n, runs_per_s=n / med, compile_s=r["compile_s"],
                compile_method="JAX compile events (trace + lower + XLA compile) of the first call",
                time_method=r["time_method"], xla_compiles=r["xla_compiles"],
                peak_rss_after_compile_mb=r["maxrss_after_compile_mb"],
                first_call_s=r["first_call_s"], peak_rss_mb=r["maxrss_mb"],
                peak_rss_after_first_call_mb=r["maxrss_after_first_call_mb"], rss_before_mb=r["rss_before_mb"],
                result_mb=r["result_mb"], chunk_size=r["chunk_size"], jax_memory_stats=r["jax_memory_stats"],
                memory_note="peak_rss_mb: VmHWM (peak resident memory) of a fresh process per size, import + "
                            "compile included; peak_rss_after_compile_mb: the same right after the XLA compile; "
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


def parse_only(only, default_controllers=CONTROLLERS) -> tuple[list[str], list[str]]:
    """``--only`` (comma-separated bench and/or controller names) -> (benches, controllers)."""
    if not only:
        return list(BENCHES), list(default_controllers)
    items = [s.strip() for s in (",".join(only) if isinstance(only, (list, tuple)) else only).split(",") if s.strip()]
    bad = [s for s in items if s not in BENCHES and s.upper() not in CONTROLLERS]
    if bad:
        raise ValueError(f"--only: unknown name(s) {bad}; known: {list(BENCHES) + list(CONTROLLERS)}")
    b = [s for s in BENCHES if s in items] or list(BENCHES)
    c = [s for s in CONTROLLERS if s in [i.upper() for i in items]] or list(default_controllers)
    return b, c


def run_suite(quick: bool = False, only=None, jsonl: Optional[str] = None, progress: bool = True,
              stream=None, seed: int = 0, mc_chunk: Optional[int] = None, smoke: bool = False) -> list[dict[str, Any]]:
    """Run the benchmarks; return the records (also printed as JSON lines to ``stream``, default stdout)."""
    from tqdm import tqdm

    mode = "smoke" if smoke else ("quick" if quick else "full")
    sizes = Sizes.of(mode)
    benches, ctrls = parse_only(only, SMOKE_CONTROLLERS if smoke else CONTROLLERS)
    named = parse_only(only, ())[1]  # the controllers --only names
    per_ctrls = [c for c in ctrls if c == "NMPC"] if (smoke and not named) else ctrls
    ctx = Context(sizes, seed)
    em = Emitter(stream, jsonl, common={"smoke": True} if smoke else None)
    per_ctrl = {"per_sample", "closed_loop", "monte_carlo"}
    fixed = {"scaling_np": len(sizes.nps), "scaling_ntheta": len(sizes.nthetas), "scaling_mc": len(sizes.mc_sizes)}
    total = sum(len(per_ctrls) if b in per_ctrl else (fixed[b] if "LRMPC" in ctrls else 0) for b in benches)
    pbar = tqdm(total=total, file=sys.stderr, disable=not progress, unit="task", dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        cache_dir = jax.config.jax_compilation_cache_dir
    except AttributeError:  # pragma: no cover
        cache_dir = None
    em.emit("suite_start", [0.0], controller="-", implementation="-", unit="s", quick=quick, mode=mode,
            benches=benches, controllers=ctrls, persistent_compilation_cache=cache_dir or None)
    try:
        for b in benches:
            if b == "scaling_mc":
                bench_scaling_mc(ctx, em, ctrls, pbar, chunk_size=mc_chunk)
            else:
                _FUNCS[b](ctx, em, per_ctrls if b in per_ctrl else ctrls, pbar)
    finally:
        pbar.close()
        em.emit("suite_wall_time", [time.perf_counter() - t0], controller="-", implementation="-", unit="s",
                quick=quick, mode=mode)
        em.close()
    return em.records


def _section(title: str, header, rows, notes=()) -> list[str]:
    return [f"## {title}", "", markdown_table(header, rows, digits=3), "", *[n + "\n" for n in notes]]


def markdown(records: list[dict[str, Any]]) -> str:
    """The records as markdown tables (:func:`lrmpc_jax.app.report.markdown_table`)."""
    def by(name, impl=None):
        return [r for r in records if r["name"] == name and (impl is None or r["implementation"] == impl)]

    def find(name, ctrl, impl, **kw):
        return next((r for r in records if r["name"] == name and r["controller"] == ctrl
                     and r["implementation"] == impl and all(r.get(k) == v for k, v in kw.items())), None)

    m = records[0]["machine"] if records else machine_info()
    start = next((r for r in records if r["name"] == "suite_start"), None)
    end = next((r for r in records if r["name"] == "suite_wall_time"), None)
    mode = (start or {}).get("mode") or ("quick" if (start or {}).get("quick") else "full")
    out = ["# lrmpc_jax benchmarks: JAX against the scipy baseline", ""]
    out.append(f"Machine: {m['platform']}, {m['processor']}, {m['cpu_count']} CPUs; jax {m['jax']} "
               f"({m['backend']}, {m['device']}), numpy {m.get('numpy', '?')}, scipy {m.get('scipy', '?')}.")
    if start:
        out.append(f"Load average (1/5/15 min) at start {start['loadavg']}"
                   + (f", at end {end['loadavg']}; suite wall time {end['median']:.0f} s" if end else "")
                   + (f" (`--{mode}`)." if mode != "full" else "."))
    if mode == "smoke":
        out.append("**Smoke run** (`--smoke`): tiny sizes, a check that the suite runs; the numbers mean nothing.")
    if start and start.get("persistent_compilation_cache"):
        out.append(f"JAX's persistent compilation cache was on ({start['persistent_compilation_cache']}): compile "
                   "times may be cache loads (unset `LRMPC_CACHE_DIR` to measure real compiles; the "
                   "Monte-Carlo scaling subprocesses always compile).")
    out.append("All times after compilation (compile time in its own column); JAX: median of repeated calls per "
               "state; ratios: scipy / JAX of the medians measured in the same run on the same inputs.")
    out.append("")
    rows = by("per_sample")
    if rows:
        out += _section(
            "Per-sample solve time (paper Table III layout, ms)",
            ["controller", "implementation", "min", "mean", "max", "median", "jitted core median", "states",
             "compile [s]", "converged", "paper MATLAB min / mean / max"],
            [[r["controller"], r["implementation"], r["min"], r["mean"], r["max"], r["median"], r.get("core_median"),
              r["n_states"], r.get("compile_s"), r.get("converged_fraction"),
              " / ".join(fmt_cell(v, 3) for v in (r.get("paper_matlab_ms") or {}).values())] for r in rows])
    rows = by("closed_loop")
    if rows:
        out += _section(
            "One 144-sample closed loop (scenario 1, s)",
            ["controller", "implementation", "median", "min", "max", "per sample [ms]", "compile [s]", "note"],
            [[r["controller"], r["implementation"], r["median"], r["min"], r["max"], r["per_sample_ms"],
              r.get("compile_s"),
              f"extrapolated from {r['extrapolated_from']['steps']} samples" if r.get("extrapolated_from") else ""]
             for r in rows])
    rows = by("monte_carlo") + by("monte_carlo_python_loop")
    if rows:
        body = []
        for r in sorted(rows, key=lambda r: CONTROLLERS.index(r["controller"])):
            ex = r.get("extrapolated_from")
            note = ""
            if ex:
                note = f"extrapolated from {ex['runs']} run(s)" + (f" of {ex['steps']} samples" if "steps" in ex
                                                                   and ex["steps"] != STEPS else "")
            var = ("vmapped lj.monte_carlo" if r["name"] == "monte_carlo" else "loop of jitted lj.simulate") \
                if r["implementation"] == "jax" else "loop of simulate_scipy"
            body.append([r["controller"], r["implementation"], var, r["n_runs"], r["median"], r["per_run_ms"],
                         r.get("compile_s"), note])
        out += _section("Monte-Carlo (s for all runs)",
                        ["controller", "implementation", "variant", "runs", "time", "per run [ms]", "compile [s]",
                         "note"], body)
    for label, key, title in (("scaling_np", "Np", "LRMPC per-sample time against Np (ms)"),
                              ("scaling_ntheta", "n_uncertain",
                               "LRMPC per-sample time against the number of uncertain parameters (ms, C restricted)")):
        rows = by(label, "jax")
        if rows:
            body = []
            for r in rows:
                s = find(label, "LRMPC", "scipy", **{key: r[key]}) or {}
                q = find("speedup_" + label, "LRMPC", "scipy/jax", **{key: r[key]}) or {}
                body.append([r[key], r["median"], r["max"], s.get("median"), s.get("max"), q.get("median"),
                             r.get("compile_s"), r.get("hard_case_fraction"), s.get("max_abs_u_diff_vs_jax")])
            out += _section(title, [key, "JAX median", "JAX max", "scipy median", "scipy max", "scipy/JAX",
                                    "JAX compile [s]", "hard case", "max abs u diff"], body)
    rows = by("scaling_mc")
    if rows:
        out += _section(
            "LRMPC Monte-Carlo against the number of runs (one vmapped call, fresh process per size)",
            ["runs", "chunk_size", "time [s]", "per run [ms]", "runs/s", "compile [s]", "peak RSS after compile [MB]",
             "peak RSS [MB]", "result [MB]"],
            [[r["n_runs"], r.get("chunk_size"), r["median"], r.get("per_run_ms"), r.get("runs_per_s"),
              r.get("compile_s"), r.get("peak_rss_after_compile_mb"), r.get("peak_rss_mb"), r.get("result_mb")]
             for r in rows],
            notes=["Peak RSS: `VmHWM` of a fresh process per size (import and compile included; about 210 MB after "
                   "`import lrmpc_jax`)."])
    rows = [r for r in records if r["implementation"] == "scipy/jax"]
    if rows:
        body = []
        for r in rows:
            what = r["name"].replace("speedup_", "")
            if "Np" in r:
                what += f" Np={r['Np']}"
            if "n_uncertain" in r:
                what += f" k={r['n_uncertain']}"
            tgt = r.get("target")
            note = ""
            if "ratio_core" in r:
                note = f"against the jitted core: {fmt_cell(r['ratio_core'], 3)}"
            elif r["name"] == "speedup_monte_carlo":
                note = "scipy extrapolated per run"
            elif r["name"] == "speedup_closed_loop":
                s_rec = find("closed_loop", r["controller"], "scipy")
                if s_rec and s_rec.get("extrapolated_from"):
                    note = "scipy extrapolated from part of the loop"
            met = "" if tgt is None else ("yes" if r["meets_target"] else "**no**")
            body.append([what, r["controller"], r["ratio_of_medians"], r["ratio_of_means"],
                         f">= {fmt_cell(tgt, 3)}" if tgt else "", met, note])
        out += _section("Speed-ups (scipy / JAX)", ["measurement", "controller", "ratio of medians", "ratio of means",
                                                    "target", "met", "note"], body)
    return "\n".join(out)


def build_parser(prog="bench_suite.py"):
    ap = argparse.ArgumentParser(prog=prog, description="lrmpc_jax benchmark suite: JAX against scipy, JSON lines "
                                 "on stdout (see lrmpc_jax/app/bench.py for what each measures)")
    ap.add_argument("--quick", action="store_true", help="fewer repeats, states, runs and sizes (a few minutes)")
    ap.add_argument("--smoke", action="store_true",
                    help="tiny sizes (NMPC, and LRMPC for the scaling benchmarks): checks that the suite runs")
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
        print(json.dumps(plain(mc_worker(args.mc_worker, args.repeats, args.chunk, args.seed))), flush=True)
        return 0
    try:
        parse_only(args.only)
    except ValueError as e:
        print(str(e), file=sys.stderr)
        return 2
    recs = run_suite(quick=args.quick, only=args.only, jsonl=args.out, progress=not args.no_progress,
                     seed=args.seed, mc_chunk=args.mc_chunk, smoke=args.smoke)
    if args.md:
        with open(args.md, "w") as f:
            f.write(markdown(recs) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
