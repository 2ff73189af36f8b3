"""Old against new: the same public-API measurements on two checkouts, in alternating fresh processes.

    python benchmarks/bench_compare.py --baseline /path/to/old/checkout [--new PATH] [--rounds 3]
        [--controllers NMPC,RNMPC,LRMPC] [--runs 100] [--steps 144] [--out FILE.jsonl] [--smoke]

Each round runs one worker process per side, old then new (old, new, old, new, ...),
each a fresh ``python`` with that checkout first on ``PYTHONPATH`` (so ``import
lrmpc_jax`` is that version; the worker checks and reports ``lj.__file__``). A
worker uses only API that both versions have (``lj.paper_problem``,
``lj.case1_references``, ``lj.theta_real``, ``lj.step_sample``, ``lj.NMPC`` /
``lj.RNMPC`` / ``lj.LRMPC`` and ``ctrl.solve(x, u_ref, y_ref, warm=...)``,
``lj.monte_carlo``, ``lj.summarize``) and the timing helpers of *this* checkout's
``lrmpc_jax/app/report.py``, loaded by file path (it imports nothing else of the
package), so both sides are measured by the same code. Per controller it measures:

* ``per_sample``: a closed loop of ``--steps`` samples driven by ``ctrl.solve(x,
  u_ref window, y_ref window, warm=previous solution)`` (plant theta_real through
  ``lj.step_sample``, noise 0.1 on the measured X from numpy seed 0), after both
  variants of the solve (warm=None, warm=solution) were compiled; the median
  over the samples (ms);
* ``monte_carlo``: the wall time of ``lj.monte_carlo(ctrl, jax.random.PRNGKey(1),
  n_runs=--runs, steps=--steps)`` after a warm-up call (s);
* result numbers, to show the results are unchanged: ``lj.summarize`` mean/std of
  the per-run mean error and failed solves, and of the closed loop the sum of the
  applied inputs, the final X, the mean |X - X_ref| and the mean iterations.

Lines (JSON, one per controller and measurement): ``compare_per_sample`` and
``compare_monte_carlo`` with ``old_median`` / ``new_median`` (the median over
the rounds of each worker's value), ``ratio_new_over_old`` of those (< 1: the new
version is faster), ``speedup`` = old / new, the per-round values ``old`` and
``new``; the line's ``median/min/max`` summarise the per-round paired ratios
new/old (``unit: "x"``). ``compare_results``: the result numbers of both sides
and their largest absolute difference. ``compare_worker``: each worker's raw line.

Cost: a worker compiles every controller twice (two solve variants) and its
Monte-Carlo batch, then runs the Monte-Carlo twice; RNMPC's 100-run batch takes
minutes on a 2-core CPU, so the default 3 rounds of 3 controllers take the better
part of an hour (``--controllers`` restricts). ``--smoke``: 1 round, 5 runs of 12
samples, NMPC only unless ``--controllers`` is given; without ``--baseline`` it
compares this checkout with itself (one worker, its records on both sides: ratios 1).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
REPORT_PY = os.path.join(REPO, "lrmpc_jax", "app", "report.py")
CONTROLLERS = ("NMPC", "RNMPC", "LRMPC")


def load_report():
    """This checkout's ``lrmpc_jax/app/report.py`` as a stand-alone module (no ``lrmpc_jax`` import)."""
    spec = importlib.util.spec_from_file_location("lrmpc_bench_report", REPORT_PY)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


# =============================================================================
# Worker (runs under either version of the package)
# =============================================================================


def worker(args) -> int:
    import jax
    import numpy as np

    rp = load_report()
    import lrmpc_jax as lj

    jax.config.update("jax_enable_x64", True)
    prob = lj.paper_problem()
    steps, Np = args.steps, prob.Np
    refs = lj.case1_references(prob, steps)
    U, Y = rp.reference_windows(refs.u_ref, refs.y_ref, Np, steps)
    theta = lj.theta_real(prob)
    plant = jax.jit(lambda x, u: lj.step_sample(prob.model.rhs, x, u, prob.w, theta, prob.Td, prob.n_sub))
    noise = 0.1 * np.random.default_rng(0).standard_normal(steps)
    for name in args.controllers.split(","):
        ctrl = getattr(lj, name)(prob)
        # compile both variants of the solve (warm=None, warm=a solution)
        x0 = np.asarray(prob.x0, np.float64)
        with rp.CompileTimer() as ct:
            t_first, sol = rp.time_call(ctrl.solve, x0, U[0], Y[0])
            rp.time_call(ctrl.solve, x0, U[0], Y[0], warm=sol)
        rp.time_call(plant, x0, sol.u[0])
        # the closed loop, driven by ctrl.solve with warm starts
        x, prev, times, us, err, its, conv = x0, None, [], [], [], [], []
        for k in range(steps):
            xm = x.copy()
            xm[0] += noise[k]
            dt, sol = rp.time_call(ctrl.solve, xm, U[k], Y[k], warm=prev)
            times.append(1e3 * dt)
            u = float(sol.u[0])
            x = np.asarray(plant(x, u), np.float64)
            us.append(u)
            err.append(abs(x[0] - Y[k, 0]))
            its.append(float(np.asarray(sol.iterations)))
            conv.append(bool(sol.converged))
            prev = sol
        # Monte-Carlo: a warm-up call, then the timed one(s)
        key = jax.random.PRNGKey(1)
        with rp.CompileTimer() as mct:
            mc_first, mc = rp.time_call(lj.monte_carlo, ctrl, key, n_runs=args.runs, steps=steps)
        mc_times = rp.timeit(lj.monte_carlo, ctrl, key, n_runs=args.runs, steps=steps, repeats=args.mc_repeats,
                             warmup=0)
        s = lj.summarize(mc)
        rec = {"name": "compare_worker", "side": args.side, "controller": name, "lj_file": lj.__file__,
               "lj_version": getattr(lj, "__version__", None), "steps": steps, "n_runs": args.runs,
               "per_sample_ms": rp.summary(times), "solve_compile_s": ct.seconds, "solve_first_call_s": t_first,
               "monte_carlo_s": mc_times, "monte_carlo_first_call_s": mc_first, "monte_carlo_compile_s": mct.seconds,
               "results": {"mc_mean_of_mean_error": s["mean_of_mean_error"],
                           "mc_std_of_mean_error": s["std_of_mean_error"], "mc_failed_solves": s["failed_solves"],
                           "loop_sum_u": float(np.sum(us)), "loop_final_X": float(x[0]),
                           "loop_mean_abs_error": float(np.mean(err)), "loop_mean_iterations": float(np.mean(its)),
                           "loop_converged_fraction": float(np.mean(conv))},
               "machine": rp.machine_info(), "loadavg": rp.loadavg()}
        print(json.dumps(rp.plain(rec)), flush=True)
    return 0


# =============================================================================
# Driver
# =============================================================================


def git_state(root):
    try:
        head = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=30).stdout.strip()
        dirty = subprocess.run(["git", "-C", root, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=30).stdout.strip() != ""
        return {"commit": head or None, "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def run_worker(side, root, args, timeout):
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--side", side, "--controllers", args.controllers,
           "--runs", str(args.runs), "--steps", str(args.steps), "--mc-repeats", str(args.mc_repeats)]
    p = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"the {side} worker ({root}) failed with exit code {p.returncode}:\n{p.stderr[-3000:]}")
    recs = [r for r in load_report().parse_json_lines(p.stdout) if r.get("name") == "compare_worker"]
    for r in recs:
        if not os.path.abspath(r["lj_file"]).startswith(os.path.abspath(root) + os.sep):
            raise RuntimeError(f"the {side} worker imported {r['lj_file']}, not the package under {root}: "
                               "is that checkout's package importable with it first on PYTHONPATH?")
    return recs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default=None, help="root of the old checkout (its package first on PYTHONPATH)")
    ap.add_argument("--new", default=REPO, help="root of the new checkout (default: this one)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating old/new worker pairs (default 3)")
    ap.add_argument("--controllers", default=None, help="comma-separated, from NMPC, RNMPC, LRMPC (default all)")
    ap.add_argument("--runs", type=int, default=100, help="Monte-Carlo runs (default 100)")
    ap.add_argument("--steps", type=int, default=144, help="closed-loop samples (default 144)")
    ap.add_argument("--mc-repeats", type=int, default=1, help="timed Monte-Carlo calls per worker (default 1)")
    ap.add_argument("--timeout", type=float, default=7200.0, help="seconds allowed per worker (default 7200)")
    ap.add_argument("--out", default=None, help="also write the JSON lines to this file")
    ap.add_argument("--smoke", action="store_true", help="1 round, 5 runs of 12 samples, NMPC only: checks that it runs")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--side", default="new", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.smoke:
        args.rounds, args.runs, args.steps = 1, 5, 12
        args.controllers = args.controllers or "NMPC"
    args.controllers = args.controllers or ",".join(CONTROLLERS)
    bad = [c for c in args.controllers.split(",") if c not in CONTROLLERS]
    if bad:
        ap.error(f"--controllers: unknown {bad}; choose from {list(CONTROLLERS)}")
    if args.worker:
        return worker(args)
    if args.baseline is None:
        if not args.smoke:
            ap.error("--baseline PATH is required (the root of the old checkout)")
        args.baseline = REPO  # smoke: this checkout against itself
    roots = {"old": os.path.abspath(args.baseline), "new": os.path.abspath(args.new)}
    for side, root in roots.items():
        if not os.path.isfile(os.path.join(root, "lrmpc_jax", "__init__.py")):
            ap.error(f"--{'baseline' if side == 'old' else 'new'} {root}: no lrmpc_jax/__init__.py there")

    rp = load_report()
    em = rp.Emitter(path=args.out, common={"smoke": True} if args.smoke else None)
    em.record("compare_start", controller="-", implementation="-", rounds=args.rounds, runs=args.runs,
              steps=args.steps, controllers=args.controllers.split(","),
              old={"root": roots["old"], **git_state(roots["old"])}, new={"root": roots["new"], **git_state(roots["new"])})
    t0 = time.perf_counter()
    got = {"old": [], "new": []}
    # smoke without --baseline: this checkout against itself, one worker whose records serve both sides
    itself = args.smoke and roots["old"] == roots["new"]
    for r in range(args.rounds):
        for side in (("new",) if itself else ("old", "new")):
            print(f"round {r + 1}/{args.rounds}: {side} ({roots[side]})", file=sys.stderr, flush=True)
            for rec in run_worker(side, roots[side], args, args.timeout):
                rec["round"] = r
                got[side].append(rec)
                em.record("compare_worker", **{k: v for k, v in rec.items() if k not in ("name", "machine",
                                                                                                "loadavg")})
    if itself:
        got["old"] = [dict(rec, side="old") for rec in got["new"]]

    for name in args.controllers.split(","):
        old = sorted((x for x in got["old"] if x["controller"] == name), key=lambda x: x["round"])
        new = sorted((x for x in got["new"] if x["controller"] == name), key=lambda x: x["round"])
        for label, unit, get in (("per_sample", "ms", lambda x: x["per_sample_ms"]["median"]),
                                 ("monte_carlo", "s", lambda x: statistics.median(x["monte_carlo_s"]))):
            o, n = [get(x) for x in old], [get(x) for x in new]
            om, nm = statistics.median(o), statistics.median(n)
            em.emit(f"compare_{label}", [b / a for a, b in zip(o, n, strict=True)], controller=name,
                    implementation="new/old", unit="x", timing_unit=unit, old_median=om, new_median=nm,
                    ratio_new_over_old=nm / om, speedup=om / nm, old=o, new=n, rounds=len(o),
                    steps=args.steps, n_runs=args.runs if label == "monte_carlo" else None,
                    what=("median over the loop's samples of ctrl.solve(x, u_ref, y_ref, warm=prev), per worker"
                          if label == "per_sample" else
                          f"lj.monte_carlo(ctrl, PRNGKey(1), n_runs={args.runs}) after a warm-up call, per worker"))
        ro, rn = old[-1]["results"], new[-1]["results"]
        diff = {k: abs(rn[k] - ro[k]) for k in ro if k in rn}
        em.record("compare_results", controller=name, implementation="new vs old", old=ro, new=rn, abs_diff=diff,
                  max_abs_diff=max(diff.values()) if diff else None,
                  old_compile_s=old[-1]["solve_compile_s"], new_compile_s=new[-1]["solve_compile_s"],
                  old_mc_compile_s=old[-1]["monte_carlo_compile_s"], new_mc_compile_s=new[-1]["monte_carlo_compile_s"])
    em.record("compare_wall_time", controller="-", implementation="-", seconds=time.perf_counter() - t0)
    em.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
