"""Benchmark of the min-max robust NMPC (RNMPC): solve time and closed-loop accuracy (JSON lines).

    python benchmarks/bench_rnmpc.py [--repeats N] [--no-closed-loop] [--smoke]

Timing lines (``unit = "s"``; median/min/max/mean over ``n`` calls, each call
timed with ``block_until_ready`` after a warm-up call; compile time separately).
The solve is ``jax.jit(ctrl.solve_core)`` (the public, jittable solve without
the input checks):

* ``rnmpc_compile``: trace + XLA compilation of one solve (``scenarios`` =
  extremes / vertices).
* ``rnmpc_solve``: one cold solve (no warm start) at the paper's settings:
  x(0), case-1 reference window of sample 0, repeated ``--repeats`` times.
* ``rnmpc_solve_closed_loop``: the per-sample solve time along the paper's
  scenario-1 closed loop (144 samples, warm start from the previous optimum as
  in Remark 3; at sample 0 ``ctrl.init_warm``, as ``lj.simulate``), the analogue
  of the paper's Table III. ``paper_mean_s`` = 1.85 s (MATLAB) and
  ``speedup_vs_paper_mean`` = 1.85 / our mean.

Closed-loop lines (``name = "closed_loop"``): mean |X - X_ref| over one day for
NMPC, RNMPC (extremes, vertices) and LRMPC, on scenario 1 (case-1 references,
plant theta_real, noise 0.1, key 0) and on a noise-free constant X_ref = 25 run
(u_ref = D_e(25), plant theta_real).

``--smoke``: the "extremes" scenarios only, 3 repeats, 6 samples, the closed
loops of RNMPC only (seconds; the numbers mean nothing).
"""

from __future__ import annotations

import argparse
import os
import statistics

import jax
import jax.numpy as jnp
import numpy as np
from _common import PAPER_TABLE3, CompileTimer, Emitter, add_smoke, smoke_fields, strong_types, time_call, timeit

import lrmpc_jax as lj

PAPER_RNMPC_MIN_S, PAPER_RNMPC_MEAN_S, PAPER_RNMPC_MAX_S = PAPER_TABLE3["RNMPC"]  # Table III, MATLAB on a PC


def bench_solve(em, prob, scenarios, repeats, refs):
    ctrl = lj.RNMPC(prob, scenarios=scenarios)
    x = prob.x0
    u_ref, y_ref = refs.u_ref[: prob.Np], refs.y_ref[: prob.Np]
    solve = jax.jit(ctrl.solve_core)
    with CompileTimer() as ct:
        first, sol = time_call(solve, x, u_ref, y_ref)
    em.emit("rnmpc_compile", [ct.seconds], controller=f"RNMPC-{scenarios}", implementation="jax", unit="s",
            first_call_s=first, n_scenarios=ctrl.n_scenarios)
    times = timeit(solve, x, u_ref, y_ref, repeats=repeats, warmup=0)
    em.emit("rnmpc_solve", times, controller=f"RNMPC-{scenarios}", implementation="jax", unit="s",
            n_scenarios=ctrl.n_scenarios, iterations=int(sol.iterations),
            qp_iterations=int(getattr(sol, "qp_iterations", -1)),
            converged_fraction=float(sol.converged), value=float(sol.value),
            speedup_vs_paper_mean=PAPER_RNMPC_MEAN_S / statistics.median(times))
    return ctrl


def bench_closed_loop_solves(em, prob, ctrl, scenarios, refs, key, steps):
    """Per-sample solve times along the scenario-1 closed loop (warm-started)."""
    traj = lj.simulate(ctrl, prob.x0, refs.u_ref, refs.y_ref, steps=steps, theta_plant=lj.theta_real(prob),
                       key=key, noise_std=0.1)
    X = np.asarray(traj.x_seen)
    Np = prob.Np
    step = jax.jit(ctrl.solve_core)
    # the warm start of sample 0, as lj.simulate builds it (strong types: the same compiled solve as a solution's)
    warm = strong_types(ctrl.init_warm(refs.u_ref[:Np]))
    time_call(step, jnp.asarray(X[0]), refs.u_ref[:Np], refs.y_ref[:Np], None, warm)  # compile
    times, its, conv = [], [], []
    for k in range(steps):
        ur, yr = refs.u_ref[k:k + Np], refs.y_ref[k:k + Np]
        dt, sol = time_call(step, jnp.asarray(X[k]), ur, yr, None, warm)
        times.append(dt)
        its.append(int(sol.iterations))
        conv.append(bool(sol.converged))
        warm = sol
    mean = statistics.fmean(times)
    em.emit("rnmpc_solve_closed_loop", times, controller=f"RNMPC-{scenarios}", implementation="jax", unit="s",
            n_scenarios=ctrl.n_scenarios, steps=steps, iterations_mean=float(np.mean(its)),
            iterations_max=int(np.max(its)), converged_fraction=float(np.mean(conv)), paper_mean_s=PAPER_RNMPC_MEAN_S,
            paper_max_s=PAPER_RNMPC_MAX_S, speedup_vs_paper_mean=PAPER_RNMPC_MEAN_S / mean,
            speedup_vs_paper_max=PAPER_RNMPC_MAX_S / max(times))


def closed_loop(em, prob, ctrls, refs, key, steps):
    theta_plant = lj.theta_real(prob)
    _, D_e = lj.equilibrium(prob, 25.0)
    runs = {
        "scenario1": dict(u_ref=refs.u_ref, y_ref=refs.y_ref, noise_std=0.1),
        "constant_X25_noise_free": dict(u_ref=float(D_e), y_ref=25.0, noise_std=0.0),
    }
    half = steps // 2
    for run, opts in runs.items():
        for name, ctrl in ctrls.items():
            wall, traj = time_call(lj.simulate, ctrl, prob.x0, opts["u_ref"], opts["y_ref"], steps=steps,
                                   theta_plant=theta_plant, key=key, noise_std=opts["noise_std"])
            err = np.asarray(traj.error)
            info = traj.info
            line = dict(run=run, controller=name, implementation="jax", steps=steps, plant="theta_real",
                        noise_std=opts["noise_std"], mean_abs_error=float(np.mean(np.abs(err))),
                        mean_error=float(np.mean(err)), mean_abs_error_last_half=float(np.mean(np.abs(err[half:]))),
                        max_abs_error=float(np.max(np.abs(err))),
                        converged_fraction=float(np.mean(np.asarray(info.converged))),
                        iterations_mean=float(np.mean(np.asarray(info.iterations))), wall_s_first_call=wall)
            if isinstance(ctrl, lj.RNMPC) and ctrl.n_scenarios >= 2:
                th = np.asarray(ctrl.scenarios)
                i_real = int(np.argmin(np.abs(th - np.asarray(theta_plant)).sum(1)))
                i_mir = int(np.argmin(np.abs(th - np.asarray(lj.theta_mirror(prob))).sum(1)))
                act = np.asarray(info.active_set)
                line.update(worst_is_theta_real_only=float(np.mean(act[:, i_real] & ~act[:, i_mir])),
                            worst_is_theta_mirror_only=float(np.mean(act[:, i_mir] & ~act[:, i_real])),
                            worst_is_tie=float(np.mean(act[:, i_real] & act[:, i_mir])))
            em.record("closed_loop", **line)


def main(argv=None):
    p = add_smoke(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    p.add_argument("--repeats", type=int, default=200, help="timed calls per solve measurement")
    p.add_argument("--no-closed-loop", action="store_true", help="skip the closed-loop runs")
    args = p.parse_args(argv)
    steps = 6 if args.smoke else 144
    repeats = 3 if args.smoke else args.repeats
    em = Emitter(common=smoke_fields(args))

    prob = lj.paper_problem()
    refs = lj.case1_references(prob, steps)
    key = jax.random.PRNGKey(0)
    em.record("environment", jax=jax.__version__, backend=jax.default_backend(),
              devices=[str(d) for d in jax.devices()], cpu_count=os.cpu_count())
    rn = {}
    for scenarios in (("extremes",) if args.smoke else ("extremes", "vertices")):
        rn[scenarios] = bench_solve(em, prob, scenarios, repeats, refs)
        bench_closed_loop_solves(em, prob, rn[scenarios], scenarios, refs, key, steps)
    if not args.no_closed_loop:
        ctrls = {f"RNMPC-{s}": c for s, c in rn.items()}
        if not args.smoke:
            ctrls = {"NMPC": lj.NMPC(prob), **ctrls, "LRMPC": lj.LRMPC(prob)}
        closed_loop(em, prob, ctrls, refs, key, steps)


if __name__ == "__main__":
    main()
