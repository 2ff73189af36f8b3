"""Benchmark of the min-max robust NMPC (RNMPC): solve time and closed-loop accuracy.

Prints one JSON line per measurement.

Timing lines (``unit = "s"``; median/min/max over ``n`` calls, each call timed
with ``block_until_ready`` after a warm-up call; compile time separately):

* ``rnmpc_compile``: trace + XLA compilation of one solve (``scenarios`` =
  extremes / vertices).
* ``rnmpc_solve``: one cold solve (no warm start) at the paper's settings:
  x(0), case-1 reference window of sample 0, repeated ``--repeats`` times.
* ``rnmpc_solve_closed_loop``: the per-sample solve time along the paper's
  scenario-1 closed loop (144 samples, warm start from the previous optimum as
  in Remark 3), the analogue of the paper's Table III. ``paper_mean_s`` = 1.85 s
  (MATLAB) and ``speedup_vs_paper_mean`` = 1.85 / our mean.

Closed-loop lines (``name = "closed_loop"``): mean |X - X_ref| over one day for
NMPC, RNMPC (extremes, vertices) and LRMPC when the package has it, on
scenario 1 (case-1 references, plant theta_real, noise 0.1, key 0) and on a
noise-free constant X_ref = 25 run (u_ref = D_e(25), plant theta_real).

Usage: ``python benchmarks/bench_rnmpc.py [--repeats N] [--no-closed-loop]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import lrmpc_jax as lj
from lrmpc_jax.controllers.rnmpc import RNMPC

PAPER_RNMPC_MEAN_S = 1.85  # Table III, MATLAB on a PC
PAPER_RNMPC_MAX_S = 19.31


def emit(**fields):
    print(json.dumps(fields), flush=True)


def timing_line(name, controller, times, **extra):
    emit(name=name, controller=controller, implementation="jax", n=len(times),
         median=statistics.median(times), min=min(times), max=max(times), mean=statistics.fmean(times),
         unit="s", **extra)


def bench_solve(prob, scenarios, repeats, refs):
    ctrl = RNMPC(prob, scenarios=scenarios)
    x = prob.x0
    u_ref, y_ref = refs.u_ref[: prob.Np], refs.y_ref[: prob.Np]
    solve = jax.jit(ctrl.solve_core)

    t0 = time.perf_counter()
    compiled = solve.lower(x, u_ref, y_ref).compile()
    t_compile = time.perf_counter() - t0
    emit(name="rnmpc_compile", controller=f"RNMPC-{scenarios}", implementation="jax", n=1,
         median=t_compile, min=t_compile, max=t_compile, unit="s", n_scenarios=ctrl.n_scenarios)

    sol = jax.block_until_ready(compiled(x, u_ref, y_ref))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sol = jax.block_until_ready(compiled(x, u_ref, y_ref))
        times.append(time.perf_counter() - t0)
    timing_line("rnmpc_solve", f"RNMPC-{scenarios}", times, n_scenarios=ctrl.n_scenarios,
                iterations=int(sol.iterations), qp_iterations=int(sol.qp_iterations),
                converged_fraction=float(sol.converged), value=float(sol.value),
                speedup_vs_paper_mean=PAPER_RNMPC_MEAN_S / statistics.median(times))
    return ctrl


def bench_closed_loop_solves(prob, ctrl, scenarios, refs, key):
    """Per-sample solve times along the scenario-1 closed loop (warm-started)."""
    traj = lj.simulate(ctrl, prob.x0, refs.u_ref, refs.y_ref, steps=144, theta_plant=lj.theta_real(prob),
                       key=key, noise_std=0.1)
    X = np.asarray(traj.x)
    y = np.asarray(traj.y)
    Np = prob.Np
    step = jax.jit(ctrl.solve_core)
    # the warm start of sample 0, as lj.simulate builds it
    warm = step(prob.x0, refs.u_ref[:Np], refs.y_ref[:Np], None, None)
    warm = warm._replace(u=jnp.concatenate([refs.u_ref[:1], refs.u_ref[: Np - 1]]))
    x_meas = jnp.asarray(X[0]).at[0].set(y[0])
    jax.block_until_ready(step(x_meas, refs.u_ref[:Np], refs.y_ref[:Np], None, warm))  # compile
    times, its, conv = [], [], []
    for k in range(144):
        x_meas = jnp.asarray(X[k]).at[0].set(y[k])
        ur, yr = refs.u_ref[k:k + Np], refs.y_ref[k:k + Np]
        t0 = time.perf_counter()
        sol = jax.block_until_ready(step(x_meas, ur, yr, None, warm))
        times.append(time.perf_counter() - t0)
        its.append(int(sol.iterations))
        conv.append(bool(sol.converged))
        warm = sol
    mean = statistics.fmean(times)
    timing_line("rnmpc_solve_closed_loop", f"RNMPC-{scenarios}", times, n_scenarios=ctrl.n_scenarios,
                iterations_mean=float(np.mean(its)), iterations_max=int(np.max(its)),
                converged_fraction=float(np.mean(conv)), paper_mean_s=PAPER_RNMPC_MEAN_S,
                paper_max_s=PAPER_RNMPC_MAX_S, speedup_vs_paper_mean=PAPER_RNMPC_MEAN_S / mean,
                speedup_vs_paper_max=PAPER_RNMPC_MAX_S / max(times))


def closed_loop(prob, ctrls, refs, key):
    theta_plant = lj.theta_real(prob)
    _, D_e = lj.equilibrium(prob, 25.0)
    runs = {
        "scenario1": dict(u_ref=refs.u_ref, y_ref=refs.y_ref, noise_std=0.1),
        "constant_X25_noise_free": dict(u_ref=float(D_e), y_ref=25.0, noise_std=0.0),
    }
    for run, opts in runs.items():
        for name, ctrl in ctrls.items():
            t0 = time.perf_counter()
            traj = lj.simulate(ctrl, prob.x0, opts["u_ref"], opts["y_ref"], steps=144, theta_plant=theta_plant,
                               key=key, noise_std=opts["noise_std"])
            err = np.asarray(jax.block_until_ready(traj.error))
            wall = time.perf_counter() - t0
            info = traj.info
            line = dict(name="closed_loop", run=run, controller=name, implementation="jax", steps=144,
                        plant="theta_real", noise_std=opts["noise_std"],
                        mean_abs_error=float(np.mean(np.abs(err))), mean_error=float(np.mean(err)),
                        mean_abs_error_last_half=float(np.mean(np.abs(err[72:]))),
                        max_abs_error=float(np.max(np.abs(err))),
                        converged_fraction=float(np.mean(np.asarray(info.converged))),
                        wall_s_first_call=wall)
            if hasattr(info, "iterations"):
                line["iterations_mean"] = float(np.mean(np.asarray(info.iterations)))
            if isinstance(ctrl, RNMPC) and ctrl.n_scenarios >= 2:
                th = np.asarray(ctrl.scenarios)
                i_real = int(np.argmin(np.abs(th - np.asarray(theta_plant)).sum(1)))
                i_mir = int(np.argmin(np.abs(th - np.asarray(lj.theta_mirror(prob))).sum(1)))
                act = np.asarray(info.active_set)
                line.update(worst_is_theta_real_only=float(np.mean(act[:, i_real] & ~act[:, i_mir])),
                            worst_is_theta_mirror_only=float(np.mean(act[:, i_mir] & ~act[:, i_real])),
                            worst_is_tie=float(np.mean(act[:, i_real] & act[:, i_mir])))
            emit(**line)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=200, help="timed calls per solve measurement")
    p.add_argument("--no-closed-loop", action="store_true", help="skip the closed-loop runs")
    args = p.parse_args(argv)

    prob = lj.paper_problem()
    refs = lj.case1_references(prob)
    key = jax.random.PRNGKey(0)
    emit(name="environment", jax=jax.__version__, backend=jax.default_backend(),
         devices=[str(d) for d in jax.devices()], cpu_count=__import__("os").cpu_count())
    rn = {}
    for scenarios in ("extremes", "vertices"):
        rn[scenarios] = bench_solve(prob, scenarios, args.repeats, refs)
        bench_closed_loop_solves(prob, rn[scenarios], scenarios, refs, key)
    if not args.no_closed_loop:
        ctrls = {"NMPC": lj.NMPC(prob), "RNMPC-extremes": rn["extremes"], "RNMPC-vertices": rn["vertices"]}
        if hasattr(lj, "LRMPC"):
            ctrls["LRMPC"] = lj.LRMPC(prob)
        closed_loop(prob, ctrls, refs, key)


if __name__ == "__main__":
    main()
