"""LRMPC benchmarks: one JSON line per measurement on stdout.

    python benchmarks/bench_lrmpc.py [--reps 7] [--quick] [--pin-core N] [--no-pinned-child] [--smoke]

Every line has ``name, controller, implementation, n, median, min, max, mean,
unit, machine, loadavg`` plus extras. Timings are wall-clock after compilation
(warm-up calls first, ``jax.block_until_ready`` on every result), in
milliseconds unless the unit says otherwise. Public API only
(``lj.LRMPC(prob).solve`` / ``.solve_core``, ``lj.simulate``,
``lrmpc_jax.sensitivity.linearize_core``, ``lrmpc_jax.solvers.rrls.rrls_core`` and
``rrls_lower_level``).

Measurements
  compile_*            first-call (trace + compile) times, seconds
  lrmpc_solve          one jitted LRMPC solve (``jax.jit`` of ``ctrl.solve_core``) at the
                       paper's settings (Np = 5, Td = 12 s), over the 144 measured states /
                       reference windows of one scenario-1 closed loop (hard and interior
                       cases mixed); per state the median of ``--reps`` calls; the line's
                       median/min/max are across states. Targets: median <= 0.3 ms,
                       max <= 2 ms; the paper's MATLAB (Table III): mean 10 ms, max 90 ms.
  lrmpc_solve_pinned   the same in a child process pinned to core 0 (XLA:CPU then
                       runs single-threaded: for these tiny kernels ~2x faster;
                       how a real-time controller is deployed, ``taskset -c 0``)
  lrmpc_solve_public   the same through ``ctrl.solve`` (input checks + dispatch)
  lrmpc_batch100       100 solves in one ``jax.vmap`` call (target <= 15 ms)
  lrmpc_part_*         the pieces, each jitted on its own: linearisation
                       (``linearize_core``), the rrls preparation (eigendecomposition of
                       C^T W C and the QP data, written here with jnp), the lambda search
                       (``rrls_core`` less the lower level at lambda*) and the final QP
                       (``rrls_lower_level`` at lambda* less the preparation); shares of their sum
  lrmpc_closed_loop    144-sample ``lj.simulate`` per variant: secant (default) vs
                       golden vs grid search, warm_qp True vs False (time, mean J
                       evaluations and mean final-QP iterations)

``--smoke``: 8 samples, 1 rep; no pinned child, no batch, the closed-loop variants
built but not run (a few tens of seconds, mostly compilation; the numbers mean nothing).
"""

from __future__ import annotations

import os
import sys

if "--pin-core" in sys.argv:  # before JAX starts its CPU backend (see lrmpc_jax.app.report.pin_to_core)
    os.sched_setaffinity(0, {int(sys.argv[sys.argv.index("--pin-core") + 1])})

import argparse
import dataclasses
import inspect
import json
import statistics
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
from _common import PAPER_TABLE3, CompileTimer, Emitter, add_smoke, smoke_fields, time_call, timeit

import lrmpc_jax as lj
from lrmpc_jax.sensitivity import linearize_core
from lrmpc_jax.solvers.rrls import rrls_core, rrls_lower_level

_, PAPER_MEAN_S, PAPER_MAX_S = PAPER_TABLE3["LRMPC"]  # Table III, LRMPC, MATLAB
PAPER_MEAN_MS, PAPER_MAX_MS = 1e3 * PAPER_MEAN_S, 1e3 * PAPER_MAX_S


def ms(f, *args, reps):
    """Wall times in ms of ``reps`` calls (no warm-up; result blocked on)."""
    return [1e3 * t for t in timeit(f, *args, repeats=reps, warmup=0)]


def median_or_nan(v):
    return statistics.median(v) if len(v) else float("nan")


def lrmpc_with_limit(prob, *, search, warm_qp, limit):
    """``lj.LRMPC`` with the search-iteration limit under its current option name (``maxiter``, formerly
    ``iterations``)."""
    names = {f.name for f in dataclasses.fields(lj.LRMPC)}
    return lj.LRMPC(prob, search=search, warm_qp=warm_qp, **{"maxiter" if "maxiter" in names else "iterations": limit})


def rrls_options(ctrl):
    """The keyword options ``ctrl.solve_core`` passes to ``rrls_core`` (search and its iteration limit)."""
    params = inspect.signature(rrls_core).parameters
    limit = next((getattr(ctrl, a) for a in ("n_iterations", "maxiter", "iterations")
                  if getattr(ctrl, a, None) is not None), None)
    kw = {"search": ctrl.search}
    if limit is not None:
        kw["maxiter" if "maxiter" in params else "iterations"] = limit
    if "tol" in params and getattr(ctrl, "tol", None) is not None:
        kw["tol"] = ctrl.tol
    return kw


def closed_loop_states(em, prob, ctrl, steps):
    """Measured states [y_k, Q_k, S_k] and windows of one loop of the paper's scenario 1."""
    refs = lj.case1_references(prob, steps=steps)
    with CompileTimer() as ct:
        t, tr = time_call(lj.simulate, ctrl, prob.x0, refs.u_ref, refs.y_ref, steps=steps,
                          theta_plant=lj.theta_real(prob), key=jax.random.PRNGKey(0), noise_std=0.1)
    em.emit("compile_lrmpc_simulate", [t], controller="LRMPC", implementation="jax-jit", unit="s", steps=steps,
            compile_s=ct.seconds, note="first lj.simulate call of the default LRMPC (trace + compile + one run)")
    Np = prob.Np
    U = np.stack([np.asarray(refs.u_ref[k:k + Np]) for k in range(steps)])
    Y = np.stack([np.asarray(refs.y_ref[k:k + Np]) for k in range(steps)])
    return jnp.asarray(tr.x_seen), jnp.asarray(U), jnp.asarray(Y), refs, np.asarray(tr.info.hard_case)


def per_state(f, args_list, reps):
    """Median over ``reps`` calls for each state (after one warm-up pass); all raw times; per-state minima."""
    for a in args_list:
        jax.block_until_ready(f(*a))
    meds, mins, raw = [], [], []
    for a in args_list:
        t = ms(f, *a, reps=reps)
        meds.append(statistics.median(t))
        mins.append(min(t))
        raw.extend(t)
    return meds, raw, mins


def main(argv=None):
    ap = add_smoke(argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    ap.add_argument("--reps", type=int, default=7, help="timed calls per state / per batch (default 7)")
    ap.add_argument("--quick", action="store_true", help="skip the closed-loop variant comparison")
    ap.add_argument("--pin-core", type=int, default=None,
                    help="pin the process to one CPU core (single-threaded XLA; the lowest latency)")
    ap.add_argument("--no-pinned-child", action="store_true",
                    help="do not repeat the one-solve timing in a child process pinned to core 0")
    ap.add_argument("--latency-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    smoke = args.smoke
    reps = 1 if smoke else args.reps
    steps = 8 if smoke else 144
    em = Emitter(common=smoke_fields(args))
    impl = "jax-jit" + (f" (process pinned to core {args.pin_core})" if args.pin_core is not None else "")

    prob = lj.paper_problem()
    ctrl = lj.LRMPC(prob)
    X, U, Y, refs, hard = closed_loop_states(em, prob, ctrl, steps)
    n = X.shape[0]

    # ------------------------------------------------------------ compile times (public JAX AOT API)
    solve = jax.jit(lambda x, u, y: ctrl.solve_core(x, u, y))
    t_lower, lowered = time_call(solve.lower, X[0], U[0], Y[0])
    t_comp, _ = time_call(lowered.compile)
    t_first, _ = time_call(solve, X[0], U[0], Y[0])
    em.emit("compile_lrmpc_solve", [t_lower + t_comp], controller="LRMPC", implementation=impl, unit="s",
            trace_lower_s=t_lower, compile_s=t_comp, first_call_s=t_first)

    # ------------------------------------------------------------ one solve over the closed-loop states
    states = [(X[k], U[k], Y[k]) for k in range(n)]
    meds, raw, mins = per_state(solve, states, reps)
    med, mx = statistics.median(meds), max(meds)
    em.emit("lrmpc_solve", meds, controller="LRMPC", implementation=impl, unit="ms", n_states=n,
            reps_per_state=reps, max_single_call=max(raw), median_of_per_state_min=statistics.median(mins),
            max_of_per_state_min=max(mins),
            median_hard=median_or_nan([m for m, h in zip(meds, hard, strict=True) if h]),
            median_interior=median_or_nan([m for m, h in zip(meds, hard, strict=True) if not h]),
            hard_fraction=float(hard.mean()), target_median_ms=0.3, target_max_ms=2.0,
            meets_target=bool(med <= 0.3 and mx <= 2.0),
            paper_matlab_mean_ms=PAPER_MEAN_MS, paper_matlab_max_ms=PAPER_MAX_MS,
            speedup_vs_paper_mean=PAPER_MEAN_MS / statistics.fmean(meds), speedup_vs_paper_max=PAPER_MAX_MS / mx)

    if args.latency_only:
        return
    if args.pin_core is None and not args.no_pinned_child and not smoke and hasattr(os, "sched_setaffinity"):
        # the same measurement in a process pinned to one core (single-threaded XLA)
        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--pin-core", "0", "--latency-only",
                              "--reps", str(reps)], capture_output=True, text=True)
        for line in out.stdout.splitlines():
            if line.startswith("{"):
                rec = json.loads(line)
                if rec["name"] in ("lrmpc_solve", "compile_lrmpc_solve"):
                    rec["name"] += "_pinned"
                    print(json.dumps(rec), flush=True)

    Xn, Un, Yn = np.asarray(X), np.asarray(U), np.asarray(Y)
    pub = [(Xn[k], Un[k], Yn[k]) for k in range(0, n, 4)]
    meds_p, _, _ = per_state(ctrl.solve, pub, reps)
    em.emit("lrmpc_solve_public", meds_p, controller="LRMPC", implementation="ctrl.solve (checks + jit)",
            unit="ms", n_states=len(pub), reps_per_state=reps)

    # ------------------------------------------------------------ pieces
    opts = rrls_options(ctrl)
    lin = jax.jit(lambda x, u: linearize_core(prob, x, u))

    def robust_data(G_theta):
        if hasattr(ctrl, "robust_data"):
            return ctrl.robust_data(G_theta)
        return G_theta, jnp.linalg.norm(prob.dtheta_max)  # the default "ball" uncertainty

    def rrls_data(x, u, y):
        G_nom, G_th, G_u = linearize_core(prob, x, u)
        C, gamma = robust_data(G_th)
        return G_u, y - G_nom, C, prob.V, prob.W, gamma, prob.u_min - u, prob.u_max - u

    def prepare(A, b, C, V, W, gamma):
        """The rrls preparation, written with jnp: eigendecomposition of C^T W C and the QP data."""
        M = C.T @ W @ C
        sigma, Ev = jnp.linalg.eigh(0.5 * (M + M.T))
        Qd = W @ C @ Ev
        P = 2.0 * (V + A.T @ W @ A)
        return sigma, Qd.T @ A, Qd.T @ b, 0.5 * (P + P.T), -2.0 * (A.T @ (W @ b)), gamma * gamma

    data_j = jax.jit(rrls_data)
    rr = jax.jit(lambda *a: rrls_core(*a, **opts))
    prep_j = jax.jit(prepare)
    lower_j = jax.jit(lambda A, b, C, V, W, gamma, lo, hi, lam: rrls_lower_level(A, b, C, V, W, gamma, lo, hi, lam))

    # ------------------------------------------------------------ batch of 100 under vmap
    if not smoke:  # (--smoke: no batch, it would only compile the same solver once more)
        batch = 100
        idx = np.linspace(0, n - 1, batch).round().astype(int)
        Xb, Ub, Yb = X[idx], U[idx], Y[idx]
        vsolve = jax.jit(jax.vmap(lambda x, u, y: ctrl.solve_core(x, u, y)))
        t_c, _ = time_call(vsolve, Xb, Ub, Yb)
        em.emit("compile_lrmpc_batch100", [t_c], controller="LRMPC", implementation="jax-jit-vmap", unit="s")
        tb = ms(vsolve, Xb, Ub, Yb, reps=max(reps, 15))
        em.emit("lrmpc_batch100", tb, controller="LRMPC", implementation="jax-jit-vmap", unit="ms", batch=batch,
                hard_fraction=float(hard[idx].mean()), target_ms=15.0, meets_target=bool(statistics.median(tb) <= 15.0),
                per_solve_ms=statistics.median(tb) / batch)

        # the batch, split: vmapped linearisation and vmapped rrls_core
        vlin = jax.jit(jax.vmap(lambda x, u: linearize_core(prob, x, u)))
        vrr = jax.jit(jax.vmap(lambda *a: rrls_core(*a, **opts)))
        Db = jax.block_until_ready(jax.jit(jax.vmap(rrls_data))(Xb, Ub, Yb))
        for f, a in ((vlin, (Xb, Ub)), (vrr, Db)):
            jax.block_until_ready(f(*a))
        breps = max(reps, 15)
        tl = ms(vlin, Xb, Ub, reps=breps)
        tr_ = ms(vrr, *Db, reps=breps)
        em.emit("lrmpc_batch100_part_linearize", tl, controller="LRMPC",
                implementation="jax-jit-vmap (piece alone)", unit="ms", batch=batch,
                share_of_batch_median=statistics.median(tl) / statistics.median(tb))
        em.emit("lrmpc_batch100_part_rrls", tr_, controller="LRMPC", implementation="jax-jit-vmap (piece alone)",
                unit="ms", batch=batch, share_of_batch_median=statistics.median(tr_) / statistics.median(tb))

    t_lin, t_prep, t_rr, t_low = [], [], [], []
    for k in range(n):
        x, u, y = states[k]
        d = jax.block_until_ready(data_j(x, u, y))
        A, b, C, V, W, gamma, lo, hi = d
        sol = jax.block_until_ready(rr(*d))
        for f, a, acc in ((lin, (x, u), t_lin), (prep_j, (A, b, C, V, W, gamma), t_prep), (rr, d, t_rr),
                          (lower_j, (*d, sol.lam), t_low)):
            jax.block_until_ready(f(*a))
            acc.append(statistics.median(ms(f, *a, reps=reps)))
    t_fq = [max(q - p, 0.0) for q, p in zip(t_low, t_prep, strict=True)]
    t_search = [max(r - q, 0.0) for r, q in zip(t_rr, t_low, strict=True)]
    tot = [a + r for a, r in zip(t_lin, t_rr, strict=True)]
    m_tot = statistics.median(tot)
    parts = {"linearize": t_lin, "rrls_prepare": t_prep, "lambda_search": t_search, "final_qp": t_fq}
    notes = {"rrls_prepare": "eigendecomposition of C^T W C and the QP data, written in the benchmark with jnp",
             "lambda_search": "rrls_core - rrls_lower_level(lambda*) (each timed alone)",
             "final_qp": "rrls_lower_level(lambda*) - rrls_prepare (each timed alone)"}
    for name, ts in parts.items():
        em.emit(f"lrmpc_part_{name}", ts, controller="LRMPC", implementation="jax-jit (piece alone)", unit="ms",
                n_states=n, share_of_median_total=statistics.median(ts) / m_tot,
                median_hard=median_or_nan([v for v, h in zip(ts, hard, strict=True) if h]),
                median_interior=median_or_nan([v for v, h in zip(ts, hard, strict=True) if not h]),
                note=notes.get(name, ""))
    em.emit("lrmpc_part_rrls_core", t_rr, controller="LRMPC", implementation="jax-jit (piece alone)", unit="ms",
            n_states=n)
    em.emit("lrmpc_part_lower_level_at_lambda", t_low, controller="LRMPC", implementation="jax-jit (piece alone)",
            unit="ms", n_states=n, note="rrls_lower_level at lambda* (preparation + one box QP)")
    em.emit("lrmpc_parts_sum", tot, controller="LRMPC", implementation="linearize + rrls_core, each jitted",
            unit="ms", n_states=n, vs_fused_solve_median=statistics.median(meds) / m_tot)

    # ------------------------------------------------------------ closed-loop variants
    if args.quick:
        return
    th = lj.theta_real(prob)
    variants = [
        ("secant", True, 40), ("secant", False, 40), ("golden", True, 40), ("golden", False, 40),
        ("grid", True, 12), ("grid", False, 12),
    ]
    if smoke:  # build the variants (their options), run none: each would compile another closed loop
        for search, warm, iters in variants:
            lrmpc_with_limit(prob, search=search, warm_qp=warm, limit=iters)
        return
    for search, warm, iters in variants:
        c = lrmpc_with_limit(prob, search=search, warm_qp=warm, limit=iters)

        def run(key, c=c):
            return lj.simulate(c, prob.x0, refs.u_ref, refs.y_ref, steps=steps, theta_plant=th, key=key,
                               noise_std=0.1)

        key = jax.random.PRNGKey(0)
        t_c, tr = time_call(run, key)
        ts = ms(run, key, reps=1 if smoke else max(3, reps // 2))
        info = tr.info
        it, hc = np.asarray(info.iterations), np.asarray(info.hard_case)
        qp_it = getattr(info, "final_qp_iterations", getattr(info, "qp_iterations", None))
        em.emit("lrmpc_closed_loop", ts, controller="LRMPC",
                implementation=f"lj.simulate, search={search}, warm_qp={warm}", unit="ms",
                search=search, warm_qp=warm, iterations_option=iters, steps=steps, first_call_s=t_c,
                note="the default variant (secant, warm_qp) was compiled by compile_lrmpc_simulate"
                if (search, warm, iters) == ("secant", True, 40) else "",
                per_sample_ms=statistics.median(ts) / steps,
                mean_J_evaluations=float(np.mean(it)),
                mean_J_evaluations_interior=float(it[~hc].mean()) if (~hc).any() else None,
                hard_fraction=float(hc.mean()),
                mean_final_qp_iterations=None if qp_it is None else float(np.mean(np.asarray(qp_it))),
                mean_abs_error=float(np.mean(np.abs(np.asarray(tr.error)))),
                all_converged=bool(np.all(np.asarray(info.converged))))


if __name__ == "__main__":
    main()
