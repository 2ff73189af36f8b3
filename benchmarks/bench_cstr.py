"""CSTR speed (do-mpc's robust example, Np = 20, nu = 2): one solve per controller and QP solver, a batch.

    python benchmarks/bench_cstr.py [--smoke]

Along the 50-sample nominal closed loop of ``lrmpc cstr`` (alpha = beta = 1), the
public ``ctrl.solve`` is timed at every sample, warm-started from the previous
solution as in the loop (median / max after compilation, ms), for NMPC, RNMPC
(do-mpc's 9 scenarios; the 4 box vertices) and LRMPC, each constrained
controller with the exact dual active-set QP and the NMPC also with ADMM (``qp="admm"``;
the RNMPC too with ``--rnmpc-admm``). For
the ADMM variants the closed loop is run too and its largest input difference
from the exact one is reported. Then a vmapped batch of 100 LRMPC solves at 100
states (the loop's states, perturbed) in one jitted call (``--batch``), with the largest
difference of its lanes from the single solves of the same states (``max_du_vs_single``,
``same_status``). ``--smoke``: 6 samples, the NMPC loop only, a batch of 4 LRMPC solves.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import Emitter, add_smoke, block, smoke_fields

import lrmpc_jax as lj
from lrmpc_jax.cases import cstr as cs


def per_sample(ctrl, traj, u_ref, y_ref, Np, repeats=2):
    xs, us = np.asarray(traj.x[:-1]), np.asarray(traj.u)
    warm, times = ctrl.init_warm(u_ref[:Np]), []
    for k in range(xs.shape[0]):
        u_prev = us[k - 1] if k else u_ref[0]
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            sol = block(ctrl.solve(xs[k], u_ref[k:k + Np], y_ref[k:k + Np], warm=warm, u_prev=u_prev))
            best = min(best, time.perf_counter() - t0)
        times.append(1e3 * best)
        warm = sol
    return times[1:]  # the first call compiles


def main():
    ap = add_smoke(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--rnmpc-admm", action="store_true", help="also the 9-scenario RNMPC with ADMM (slow)")
    ap.add_argument("--batch", type=int, default=None, help="size of the vmapped LRMPC batch (default 100; smoke 4)")
    args = ap.parse_args()
    em = Emitter(common=smoke_fields(args))
    steps = 6 if args.smoke else 50
    prob = cs.cstr_problem()
    u_ref, y_ref = (np.asarray(a) for a in prob.references(prob, steps))
    scen9 = cs.CSTR_DATA.scenarios()
    ctrls = [("NMPC", "exact", lj.NMPC(prob))]
    if not args.smoke:
        ctrls += [("LRMPC", "exact", lj.LRMPC(prob)),("NMPC", "admm", lj.NMPC(prob, qp="admm")),
                  ("RNMPC-9", "exact", lj.RNMPC(prob, scenarios=scen9)),
                  ("RNMPC-vertices", "exact", lj.RNMPC(prob, scenarios="vertices"))]
        if args.rnmpc_admm:  # minutes: ADMM on the 9-scenario QPs (~1400 rows)
            ctrls.append(("RNMPC-9", "admm", lj.RNMPC(prob, scenarios=scen9, qp="admm")))
    loops = {}
    for name, qp, ctrl in ctrls:
        tr = block(lj.simulate(ctrl, prob.x0, u_ref, y_ref, steps=steps, noise_std=0.0))
        loops[(name, qp)] = tr
        t = per_sample(ctrl, tr, u_ref, y_ref, prob.Np)
        extra = {}
        if qp == "admm":
            ref = loops[(name, "exact")]
            extra["closed_loop_max_du_vs_exact"] = float(np.max(np.abs(np.asarray(tr.u) - np.asarray(ref.u))))
        X = cs.unscale_x(np.asarray(tr.x))
        em.emit("cstr_solve", t, controller=name, implementation=f"jax-{qp}", unit="ms", steps=steps,
                mean_abs_error_Cb=float(np.mean(np.abs(X[1:, 1] - 0.6))), max_T_R=float(X[:, 2].max()),
                failed=int(np.sum(~np.asarray(tr.info.converged))), **extra)
    # vmapped batch of LRMPC solves
    n_b = args.batch if args.batch is not None else (4 if args.smoke else 100)
    tr = loops[("LRMPC", "exact") if ("LRMPC", "exact") in loops else ("NMPC", "exact")]
    rng = np.random.default_rng(0)
    base = np.asarray(tr.x[:-1])[rng.integers(0, steps, n_b)]
    xs = base * (1.0 + 0.01 * rng.standard_normal(base.shape))
    ctrl = lj.LRMPC(prob)
    U, Y = jnp.asarray(u_ref[:prob.Np]), jnp.asarray(y_ref[:prob.Np])
    warm = ctrl.init_warm(U)
    f = jax.jit(jax.vmap(lambda x: ctrl.solve_core(x, U, Y, None, warm, U[0])))
    block(f(xs))
    times = []
    for _ in range(3 if args.smoke else 7):
        t0 = time.perf_counter()
        out = block(f(xs))
        times.append(1e3 * (time.perf_counter() - t0))
    g = jax.jit(lambda x: ctrl.solve_core(x, U, Y, None, warm, U[0]))
    singles = [block(g(x)) for x in xs]
    du = max(float(np.max(np.abs(np.asarray(s.u) - np.asarray(out.u[i])))) for i, s in enumerate(singles))
    same = all(int(s.status) == int(out.status[i]) for i, s in enumerate(singles))
    em.emit("cstr_lrmpc_batch", times, controller="LRMPC", implementation="jax-exact", unit="ms", batch=n_b,
            converged=int(np.sum(np.asarray(out.converged))), max_du_vs_single=du, same_status=same)


if __name__ == "__main__":
    main()
