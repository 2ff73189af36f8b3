"""Stress: many closed loops per controller, wide parameter boxes, faults; count everything that went wrong.

    python benchmarks/bench_stress.py [--smoke] [--runs 10000] [--runs-wide 1000] [--runs-faults 1000]
                                      [--controllers NMPC,RNMPC,LRMPC] [--steps 144] [--out results]

Rows (the paper problem, case-1 references, 144 samples, measurement noise 0.1, one
``lj.monte_carlo`` call per row, chunked):

* ``box50``: ``--runs`` plants at +-50 % (each controller), then the same with the
  EKF soft sensor in the loop (``box50_ekf``) and with integral action K_I = 10
  (``box50_integral``);
* ``box90_rk4`` / ``box90_adaptive``: ``--runs-wide`` plants at +-90 %, the paper's
  fixed-step RK4 plant and the adaptive (diffrax) plant;
* ``faults``: ``--runs-faults`` plants at +-30 % with measurement faults (10 %
  missing samples, 5 % spikes of 5 units, a bias of 0.5) and actuator faults (a
  saturation at 1.2 instead of 1.6, a rate limit of 0.3 per sample, stuck between
  samples 60 and 80), the EKF with an innovation gate of 9.

Per row, one JSON line: ``nan_count`` (non-finite entries of the applied inputs, the
plant states and the solution values), ``input_bound_violations`` (applied and
commanded inputs outside [u_min, u_max]), ``unhealthy_runs`` / ``unhealthy_samples``
(plant health), ``failed_solves`` (not converged), ``fallbacks``, ``total_solves``,
``mean_abs_error`` over the healthy runs, ``wall_s`` (including compilation, one
program per row) and ``runs_per_s``. ``--out`` also writes ``stress.md`` (a table)
and ``stress.jsonl``.

``--smoke``: 4 runs per row, 6 samples, NMPC, the rows box50, box90_adaptive and faults.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np
from _common import Emitter, add_smoke, smoke_fields

import lrmpc_jax as lj


def counts(mc, prob):
    """What went wrong in a Monte-Carlo result (see the module docstring)."""
    u, ucmd = np.asarray(mc.u), np.asarray(mc.u_cmd)
    lo, hi = float(np.min(prob.u_min)), float(np.max(prob.u_max))
    nan = int((~np.isfinite(u)).sum() + (~np.isfinite(np.asarray(mc.x))).sum()
              + (~np.isfinite(np.asarray(mc.info.value))).sum())
    viol = int(((u < lo - 1e-12) | (u > hi + 1e-12)).sum() + ((ucmd < lo - 1e-12) | (ucmd > hi + 1e-12)).sum())
    s = lj.summarize(mc)
    return {"nan_count": nan, "input_bound_violations": viol, "unhealthy_runs": s["unhealthy_runs"],
            "unhealthy_samples": s["unhealthy_samples"], "failed_solves": s["failed_solves"],
            "fallbacks": s["fallbacks"], "total_solves": s["total_solves"],
            "mean_abs_error_healthy": s["mean_abs_error"], "runs_in_statistics": s["runs_in_statistics"]}


def main():
    ap = add_smoke(argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    ap.add_argument("--runs", type=int, default=10_000, help="runs of the +-50 %% rows (default 10000)")
    ap.add_argument("--runs-wide", type=int, default=1000, help="runs of the +-90 %% rows (default 1000)")
    ap.add_argument("--runs-faults", type=int, default=1000, help="runs of the fault rows (default 1000)")
    ap.add_argument("--controllers", default="NMPC,RNMPC,LRMPC")
    ap.add_argument("--steps", type=int, default=144)
    ap.add_argument("--rows", default=None, help="comma list of rows to run (default: all)")
    ap.add_argument("--out", default=None, help="folder for stress.md and stress.jsonl")
    args = ap.parse_args()
    if args.smoke:
        n50 = n90 = nf = 4
        steps, names = 6, ["NMPC"]
    else:
        n50, n90, nf, steps, names = args.runs, args.runs_wide, args.runs_faults, args.steps, args.controllers.split(",")
    em = Emitter(common=smoke_fields(args), path=os.path.join(args.out, "stress.jsonl") if args.out else None)
    prob = lj.paper_problem()
    ekf = lj.EKF.default(prob)
    ekf_gated = lj.EKF.default(prob, gate=9.0)
    mf = lj.MeasurementFaults(p_missing=0.1, p_spike=0.05, spike_size=5.0, bias=0.5)
    af = lj.ActuatorFaults(u_max=1.2, rate_max=0.3, stuck_from=60, stuck_until=80)
    rows = {
        "box50": dict(n_runs=n50, spread=0.5),
        "box50_ekf": dict(n_runs=n50, spread=0.5, estimator=ekf),
        "box50_integral": dict(n_runs=n50, spread=0.5, integral_gain=10.0),
        "box90_rk4": dict(n_runs=n90, spread=0.9),
        "box90_adaptive": dict(n_runs=n90, spread=0.9, plant="adaptive"),
        "faults": dict(n_runs=nf, spread=0.3, estimator=ekf_gated, measurement_faults=mf, actuator_faults=af),
    }
    if args.rows or args.smoke:
        rows = {k: rows[k] for k in (args.rows.split(",") if args.rows else ["box50", "box90_adaptive", "faults"])}
    ctors = {"NMPC": lj.NMPC, "RNMPC": lj.RNMPC, "LRMPC": lj.LRMPC}
    table = []
    for row, kw in rows.items():
        for name in names:
            ctrl = ctors[name](prob)
            t0 = time.perf_counter()
            mc = lj.monte_carlo(ctrl, jax.random.PRNGKey(0), steps=steps, **kw)
            jax.block_until_ready(mc.u)
            wall = time.perf_counter() - t0
            c = counts(mc, prob)
            rec = em.record(f"stress_{row}", controller=name, runs=kw["n_runs"], spread=kw["spread"], steps=steps,
                            wall_s=wall, runs_per_s=kw["n_runs"] / wall, **c)
            table.append(rec)
    if args.out:
        cols = ["row", "controller", "runs", "nan", "bound viol.", "unhealthy runs", "unhealthy samples",
                "failed solves", "fallbacks", "solves", "mean |e| (healthy)", "wall [s]"]
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for r in table:
            lines.append("| " + " | ".join(str(v) for v in [
                r["name"].removeprefix("stress_"), r["controller"], r["runs"], r["nan_count"],
                r["input_bound_violations"], r["unhealthy_runs"], r["unhealthy_samples"], r["failed_solves"],
                r["fallbacks"], r["total_solves"], f"{r['mean_abs_error_healthy']:.4g}", f"{r['wall_s']:.1f}"]) + " |")
        with open(os.path.join(args.out, "stress.md"), "w") as f:
            f.write("\n".join(lines) + "\n")
        print(json.dumps({"wrote": os.path.join(args.out, "stress.md")}))


if __name__ == "__main__":
    main()
