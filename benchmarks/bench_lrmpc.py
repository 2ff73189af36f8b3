"""LRMPC benchmarks (issue 3, "Speed"): one JSON line per measurement on stdout.

    python benchmarks/bench_lrmpc.py [--reps 7] [--quick] [--pin-core N] [--no-pinned-child]

Every line has ``name, controller, implementation, n, median, min, max, unit,
machine`` plus extras. Timings are wall-clock after compilation (warm-up calls
first, ``jax.block_until_ready`` on every result), in milliseconds unless the
unit says otherwise.

Measurements
  compile_*            first-call (trace + compile) times, seconds
  lrmpc_solve          one jitted LRMPC solve at the paper's settings (Np = 5,
                       Td = 12 s), over the 144 measured states / reference windows
                       of one scenario-1 closed loop (hard and interior cases
                       mixed); per state the median of ``--reps`` calls; the line's
                       median/min/max are across states. Targets: median <= 0.3 ms,
                       max <= 2 ms; the paper's MATLAB: mean 10 ms, max 90 ms.
  lrmpc_solve_pinned   the same in a child process pinned to core 0 (XLA:CPU then
                       runs single-threaded: for these tiny kernels ~2x faster;
                       how a real-time controller is deployed, ``taskset -c 0``)
  lrmpc_solve_public   the same through ``ctrl.solve`` (input checks + dispatch)
  lrmpc_batch100       100 solves in one ``jax.vmap`` call (target <= 15 ms)
  lrmpc_part_*         the pieces, each jitted on its own: linearisation
                       (``sensitivity.linearize_core``), the rrls preparation
                       (eigendecomposition), the lambda search, and the final QP
                       at lambda*; shares of their sum
  lrmpc_closed_loop    144-sample ``lj.simulate`` per variant: secant (default) vs
                       golden vs grid search, warm_qp True vs False (time, mean J
                       evaluations and mean final-QP iterations)
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import statistics
import time

import sys

if "--pin-core" in sys.argv:  # before JAX starts its CPU backend (see lrmpc_jax.bench.pin_to_core)
    os.sched_setaffinity(0, {int(sys.argv[sys.argv.index("--pin-core") + 1])})

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import lrmpc_jax as lj  # noqa: E402
from lrmpc_jax.sensitivity import linearize_core  # noqa: E402

rrls_mod = importlib.import_module("lrmpc_jax.rrls")  # the module (lj.rrls is the function)

PAPER_MEAN_MS = 10.0  # Table III, LRMPC, MATLAB
PAPER_MAX_MS = 90.0
STEPS = 144

MACHINE = {
    "platform": platform.platform(),
    "processor": platform.processor() or platform.machine(),
    "cpu_count": os.cpu_count(),
    "jax": jax.__version__,
    "backend": jax.default_backend(),
    "device": str(jax.devices()[0]),
    "affinity": sorted(os.sched_getaffinity(0)),
}


def machine():
    """MACHINE plus the current load average (the benchmark machine may be shared)."""
    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = None
    return {**MACHINE, "loadavg_1_5_15": load}


def emit(name, times, *, unit="ms", controller="LRMPC", implementation="jax-jit", **extra):
    """Print one JSON line; ``times`` is a list of values in ``unit``."""
    t = [float(v) for v in times]
    rec = {"name": name, "controller": controller, "implementation": implementation, "n": len(t),
           "median": statistics.median(t), "min": min(t), "max": max(t), "unit": unit, "machine": machine()}
    rec.update(extra)
    print(json.dumps(rec), flush=True)
    return rec


def timeit(f, *args, reps=7):
    """Wall times in ms of ``reps`` calls (result blocked on)."""
    out = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        out.append(1e3 * (time.perf_counter() - t0))
    return out


def first_call(f, *args):
    t0 = time.perf_counter()
    r = jax.block_until_ready(f(*args))
    return time.perf_counter() - t0, r


def closed_loop_states(prob, ctrl):
    """Measured states [y_k, Q_k, S_k] and windows of one scenario-1 loop (SPEC 5.1)."""
    refs = lj.case1_references(prob, steps=STEPS)
    t0 = time.perf_counter()
    tr = jax.block_until_ready(lj.simulate(ctrl, prob.x0, refs.u_ref, refs.y_ref, steps=STEPS,
                                           theta_plant=lj.theta_real(prob), key=jax.random.PRNGKey(0),
                                           noise_std=0.1))
    emit("compile_lrmpc_simulate", [time.perf_counter() - t0], unit="s", steps=STEPS,
         note="first lj.simulate call of the default LRMPC (trace + compile + one run)")
    xm = np.asarray(tr.x[:-1]).copy()
    xm[:, 0] = np.asarray(tr.y)
    Np = prob.Np
    U = np.stack([np.asarray(refs.u_ref[k:k + Np]) for k in range(STEPS)])
    Y = np.stack([np.asarray(refs.y_ref[k:k + Np]) for k in range(STEPS)])
    return jnp.asarray(xm), jnp.asarray(U), jnp.asarray(Y), refs, np.asarray(tr.info.hard_case)


def per_state(f, args_list, reps):
    """Median over ``reps`` calls for each state (after one warm-up pass); and all raw times."""
    for a in args_list:
        jax.block_until_ready(f(*a))
    meds, mins, raw = [], [], []
    for a in args_list:
        t = timeit(f, *a, reps=reps)
        meds.append(statistics.median(t))
        mins.append(min(t))
        raw.extend(t)
    return meds, raw, mins


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=7, help="timed calls per state / per batch (default 7)")
    ap.add_argument("--quick", action="store_true", help="skip the closed-loop variant comparison")
    ap.add_argument("--pin-core", type=int, default=None,
                    help="pin the process to one CPU core (single-threaded XLA; the lowest latency)")
    ap.add_argument("--no-pinned-child", action="store_true",
                    help="do not repeat the one-solve timing in a child process pinned to core 0")
    ap.add_argument("--latency-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    reps = args.reps

    prob = lj.paper_problem()
    ctrl = lj.LRMPC(prob)
    X, U, Y, refs, hard = closed_loop_states(prob, ctrl)
    n = X.shape[0]

    # ------------------------------------------------------------ compile times
    solve = jax.jit(lambda x, u, y: ctrl.solve_core(x, u, y))
    t0 = time.perf_counter()
    lowered = solve.lower(X[0], U[0], Y[0])
    t_lower = time.perf_counter() - t0
    t0 = time.perf_counter()
    lowered.compile()
    t_comp = time.perf_counter() - t0
    t_first, _ = first_call(solve, X[0], U[0], Y[0])
    emit("compile_lrmpc_solve", [t_lower + t_comp], unit="s", trace_lower_s=t_lower, compile_s=t_comp,
         first_call_s=t_first)

    # ------------------------------------------------------------ one solve over the closed-loop states
    states = [(X[k], U[k], Y[k]) for k in range(n)]
    meds, raw, mins = per_state(solve, states, reps)
    med = statistics.median(meds)
    mx = max(meds)
    emit("lrmpc_solve", meds, n_states=n, reps_per_state=reps, max_single_call=max(raw),
         median_of_per_state_min=statistics.median(mins), max_of_per_state_min=max(mins),
         mean=statistics.fmean(meds), median_hard=statistics.median([m for m, h in zip(meds, hard) if h]),
         median_interior=statistics.median([m for m, h in zip(meds, hard) if not h] or [float("nan")]),
         hard_fraction=float(hard.mean()), target_median_ms=0.3, target_max_ms=2.0,
         meets_target=bool(med <= 0.3 and mx <= 2.0),
         paper_matlab_mean_ms=PAPER_MEAN_MS, paper_matlab_max_ms=PAPER_MAX_MS,
         speedup_vs_paper_mean=PAPER_MEAN_MS / statistics.fmean(meds), speedup_vs_paper_max=PAPER_MAX_MS / mx)

    if args.latency_only:
        return
    if args.pin_core is None and not args.no_pinned_child and hasattr(os, "sched_setaffinity"):
        # the same measurement in a process pinned to one core (single-threaded XLA)
        import subprocess

        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--pin-core", "0", "--latency-only",
                              "--reps", str(reps)], capture_output=True, text=True)
        for line in out.stdout.splitlines():
            if line.startswith("{"):
                rec = json.loads(line)
                if rec["name"] in ("lrmpc_solve", "compile_lrmpc_solve"):
                    rec["name"] += "_pinned"
                    rec["implementation"] += " (process pinned to core 0)"
                    print(json.dumps(rec), flush=True)

    Xn, Un, Yn = np.asarray(X), np.asarray(U), np.asarray(Y)
    pub = [(Xn[k], Un[k], Yn[k]) for k in range(0, n, 4)]
    meds_p, _, _ = per_state(ctrl.solve, pub, reps)
    emit("lrmpc_solve_public", meds_p, implementation="ctrl.solve (checks + jit)", n_states=len(pub),
         reps_per_state=reps)

    # ------------------------------------------------------------ batch of 100 under vmap
    idx = np.linspace(0, n - 1, 100).round().astype(int)
    Xb, Ub, Yb = X[idx], U[idx], Y[idx]
    vsolve = jax.jit(jax.vmap(lambda x, u, y: ctrl.solve_core(x, u, y)))
    t_c, _ = first_call(vsolve, Xb, Ub, Yb)
    emit("compile_lrmpc_batch100", [t_c], unit="s")
    jax.block_until_ready(vsolve(Xb, Ub, Yb))
    tb = timeit(vsolve, Xb, Ub, Yb, reps=max(reps, 15))
    emit("lrmpc_batch100", tb, implementation="jax-jit-vmap", batch=100,
         hard_fraction=float(hard[idx].mean()), target_ms=15.0,
         meets_target=bool(statistics.median(tb) <= 15.0), per_solve_ms=statistics.median(tb) / 100)

    # ------------------------------------------------------------ pieces
    lin = jax.jit(lambda x, u: linearize_core(prob, x, u))

    def rrls_data(x, u, y):
        G_nom, G_th, G_u = linearize_core(prob, x, u)
        C, gamma = ctrl.robust_data(G_th)
        return G_u, y - G_nom, C, prob.V, prob.W, gamma, prob.u_min - u, prob.u_max - u

    data_j = jax.jit(rrls_data)
    rr = jax.jit(lambda *a: rrls_mod.rrls_core(*a, iterations=ctrl.n_iterations, search=ctrl.search))

    # the batch of 100, split: vmapped linearisation and vmapped rrls_core
    vlin = jax.jit(jax.vmap(lambda x, u: linearize_core(prob, x, u)))
    vrr = jax.jit(jax.vmap(lambda *a: rrls_mod.rrls_core(*a, iterations=ctrl.n_iterations, search=ctrl.search)))
    Db = jax.block_until_ready(jax.jit(jax.vmap(rrls_data))(Xb, Ub, Yb))
    for f, a in ((vlin, (Xb, Ub)), (vrr, Db)):
        jax.block_until_ready(f(*a))
    tl = timeit(vlin, Xb, Ub, reps=max(reps, 15))
    tr_ = timeit(vrr, *Db, reps=max(reps, 15))
    emit("lrmpc_batch100_part_linearize", tl, implementation="jax-jit-vmap (piece alone)", batch=100,
         share_of_batch_median=statistics.median(tl) / statistics.median(tb))
    emit("lrmpc_batch100_part_rrls", tr_, implementation="jax-jit-vmap (piece alone)", batch=100,
         share_of_batch_median=statistics.median(tr_) / statistics.median(tb))
    prep_j = jax.jit(rrls_mod._prepare)

    def final_qp(prep, lo, hi, t):
        return rrls_mod._lower_level(prep, lo, hi, t, None, None)[1]

    fq = jax.jit(final_qp)
    t_lin, t_prep, t_rr, t_fq = [], [], [], []
    for k in range(n):
        x, u, y = states[k]
        d = jax.block_until_ready(data_j(x, u, y))
        A, b, C, V, W, gamma, lo, hi = d
        prep = jax.block_until_ready(prep_j(A, b, C, V, W, gamma))
        sol = jax.block_until_ready(rr(*d))
        # t of lambda*: lambda = sigma_1 + scale e^t (hard case: the bracket's lower end)
        if bool(sol.hard_case):
            t_star = jnp.log(rrls_mod.HARD_CASE_EPS)
        else:
            t_star = jnp.log((sol.lam - prep.sigma1) / prep.scale)
        for f, a, acc in ((lin, (x, u), t_lin), (prep_j, (A, b, C, V, W, gamma), t_prep), (rr, d, t_rr),
                          (fq, (prep, lo, hi, t_star), t_fq)):
            jax.block_until_ready(f(*a))
            acc.append(statistics.median(timeit(f, *a, reps=reps)))
    t_search = [max(r - p - q, 0.0) for r, p, q in zip(t_rr, t_prep, t_fq)]
    tot = [a + r for a, r in zip(t_lin, t_rr)]
    m_tot = statistics.median(tot)
    parts = {"linearize": t_lin, "rrls_prepare": t_prep, "lambda_search": t_search, "final_qp": t_fq}
    for name, ts in parts.items():
        emit(f"lrmpc_part_{name}", ts, implementation="jax-jit (piece alone)", n_states=n,
             share_of_median_total=statistics.median(ts) / m_tot,
             median_hard=statistics.median([v for v, h in zip(ts, hard) if h]),
             median_interior=statistics.median([v for v, h in zip(ts, hard) if not h] or [float("nan")]),
             note=("lambda_search = rrls_core - prepare - final_qp (rrls_core timed alone)"
                   if name == "lambda_search" else ""))
    emit("lrmpc_part_rrls_core", t_rr, implementation="jax-jit (piece alone)", n_states=n)
    emit("lrmpc_parts_sum", tot, implementation="linearize + rrls_core, each jitted", n_states=n,
         vs_fused_solve_median=statistics.median(meds) / m_tot)

    # ------------------------------------------------------------ closed-loop variants
    if args.quick:
        return
    th = lj.theta_real(prob)
    variants = [
        ("secant", True, 40), ("secant", False, 40), ("golden", True, 40), ("golden", False, 40),
        ("grid", True, 12), ("grid", False, 12),
    ]
    for search, warm, iters in variants:
        c = lj.LRMPC(prob, search=search, warm_qp=warm, iterations=iters)

        def run(key, c=c):
            return lj.simulate(c, prob.x0, refs.u_ref, refs.y_ref, steps=STEPS, theta_plant=th, key=key,
                               noise_std=0.1)

        key = jax.random.PRNGKey(0)
        t_c, tr = first_call(run, key)
        ts = timeit(run, key, reps=max(3, reps // 2))
        info = tr.info
        it, hc = np.asarray(info.iterations), np.asarray(info.hard_case)
        emit("lrmpc_closed_loop", ts, implementation=f"lj.simulate, search={search}, warm_qp={warm}",
             search=search, warm_qp=warm, iterations_option=iters, steps=STEPS, first_call_s=t_c,
             note="the default variant (secant, warm_qp) was compiled by compile_lrmpc_simulate"
             if (search, warm, iters) == ("secant", True, 40) else "",
             per_sample_ms=statistics.median(ts) / STEPS,
             mean_J_evaluations=float(jnp.mean(info.iterations)),
             mean_J_evaluations_interior=float(it[~hc].mean()) if (~hc).any() else None,
             hard_fraction=float(hc.mean()),
             mean_final_qp_iterations=float(jnp.mean(info.qp_iterations)),
             mean_abs_error=float(jnp.mean(jnp.abs(tr.error))),
             all_converged=bool(jnp.all(info.converged)))


if __name__ == "__main__":
    main()
