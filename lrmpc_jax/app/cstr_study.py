"""The CSTR study (``lrmpc cstr``): do-mpc's robust CSTR example with the three controllers.

Closed loops of ``steps`` samples (default 50, 0.25 h) from do-mpc's x0 on the
alpha = beta = 1 plant and on the harshest corner of the box, noise-free, full
state feedback, tracking C_b = 0.6 under the hard bounds and the soft
T_R <= 140. Controllers: NMPC (nominal), RNMPC over do-mpc's 9 scenarios
(alpha in {1, 1.05, 0.95} x beta in {1, 1.1, 0.9}), RNMPC over the 4 box
vertices, and LRMPC (ball). Per controller: C_b tracking error, T_R violation
(max and total over the run), hard-bound violations, failed solves and the
time per sample (median and max of the public ``solve`` replayed along the
loop, after compilation). Writes ``cstr_summary.json``, ``cstr_table.md/.csv``
and ``fig_cstr_*.png`` to ``out``.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

__all__ = ["cstr_study", "CONTROLLERS"]

#: (label, constructor(prob)) of the study's controllers
CONTROLLERS = (
    ("NMPC", lambda lj, prob, cs: lj.NMPC(prob)),
    ("RNMPC (9 scenarios)", lambda lj, prob, cs: lj.RNMPC(prob, scenarios=cs.CSTR_DATA.scenarios())),
    ("RNMPC (4 vertices)", lambda lj, prob, cs: lj.RNMPC(prob, scenarios="vertices")),
    ("LRMPC", lambda lj, prob, cs: lj.LRMPC(prob)),
)


def _timing(ctrl, traj, u_ref, y_ref, Np, repeats=1):
    """Median / max seconds of ctrl.solve along the loop's states (warm-started as in the loop)."""
    import jax

    xs = np.asarray(traj.x[:-1])
    us = np.asarray(traj.u)
    times = []
    warm = ctrl.init_warm(u_ref[:Np])  # the loop's own first warm start (one compiled signature)
    for k in range(xs.shape[0]):
        U, Y = u_ref[k:k + Np], y_ref[k:k + Np]
        u_prev = us[k - 1] if k > 0 else np.asarray(u_ref[0])
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            sol = ctrl.solve(xs[k], U, Y, warm=warm, u_prev=u_prev)
            jax.block_until_ready(sol.u)
            best = min(best, time.perf_counter() - t0)
        times.append(best)
        warm = sol
    # the first call compiles
    return float(np.median(times[1:] if len(times) > 1 else times)), float(np.max(times[1:] or times))


def cstr_study(out: str = "results/cstr", steps: int = 50, progress: bool = True, only=None) -> dict:
    """Run the study and write its files; returns the summary dict (see the module docstring)."""
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tqdm.auto import tqdm

    import lrmpc_jax as lj
    from lrmpc_jax.cases import cstr as cs

    from .report import machine_info, write_table

    os.makedirs(out, exist_ok=True)
    t_start = time.perf_counter()
    prob = cs.cstr_problem()
    u_ref, y_ref = (np.asarray(a) for a in prob.references(prob, steps))
    plants = {"nominal (alpha = beta = 1)": np.array([1.0, 1.0]), "corner (alpha = 0.95, beta = 1.1)":
              np.array([0.95, 1.1])}
    T_R_soft = 140.0
    x_lo, x_hi = np.asarray(cs.CSTR_DATA.x_min), np.asarray(cs.CSTR_DATA.x_max)
    ctrls = [(name, make(lj, prob, cs)) for name, make in CONTROLLERS if only is None or name in only]
    results, trajs = [], {}
    bar = tqdm(total=len(ctrls) * len(plants), desc="cstr", disable=not progress)
    for name, ctrl in ctrls:
        for plant, theta in plants.items():
            t0 = time.perf_counter()
            tr = lj.simulate(ctrl, prob.x0, u_ref, y_ref, steps=steps, theta_plant=theta, noise_std=0.0)
            jax.block_until_ready(tr.x)
            first = time.perf_counter() - t0
            X = cs.unscale_x(np.asarray(tr.x))
            U = cs.unscale_u(np.asarray(tr.u))
            viol_soft = np.maximum(X[1:, 2] - T_R_soft, 0.0)
            viol_hard = np.maximum(np.maximum(x_lo - X[1:], X[1:] - x_hi), 0.0)
            med, mx = _timing(ctrl, tr, u_ref, y_ref, prob.Np, repeats=2) if plant.startswith("nominal") else (np.nan, np.nan)
            status = np.asarray(tr.info.status)
            results.append(dict(controller=name, plant=plant, mean_abs_error_Cb=float(np.mean(np.abs(X[1:, 1] - 0.6))),
                                final_error_Cb=float(X[-1, 1] - 0.6), max_T_R=float(X[:, 2].max()),
                                max_T_R_violation=float(viol_soft.max()), total_T_R_violation=float(viol_soft.sum()),
                                max_hard_violation=float(viol_hard.max()),
                                failed_solves=int(np.sum(~np.asarray(tr.info.converged))),
                                infeasible_solves=int(np.sum(status == lj.RESULTS.INFEASIBLE)),
                                median_solve_ms=1e3 * med, max_solve_ms=1e3 * mx,
                                first_loop_s_incl_compile=first))
            trajs[(name, plant)] = (X, U)
            bar.update()
    bar.close()
    header = ["controller", "plant", "mean |C_b - 0.6|", "max T_R [degC]", "max T_R - 140", "total T_R - 140",
              "hard violation", "failed solves", "median solve [ms]", "max solve [ms]"]
    rows = [[r["controller"], r["plant"], r["mean_abs_error_Cb"], r["max_T_R"], r["max_T_R_violation"],
             r["total_T_R_violation"], r["max_hard_violation"], r["failed_solves"], r["median_solve_ms"],
             r["max_solve_ms"]] for r in results]
    md = write_table(out, "cstr_table", header, rows)
    t = prob.Ts * np.arange(steps + 1)
    for plant in plants:
        fig, ax = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
        for name, _ in ctrls:
            X, U = trajs[(name, plant)]
            ax[0, 0].plot(t, X[:, 1], label=name)
            ax[0, 1].plot(t, X[:, 2], label=name)
            ax[1, 0].step(t[:-1], U[:, 0], where="post", label=name)
            ax[1, 1].step(t[:-1], U[:, 1], where="post", label=name)
        ax[0, 0].axhline(0.6, color="k", ls="--", lw=0.8)
        ax[0, 1].axhline(T_R_soft, color="r", ls=":", lw=0.8, label="soft T_R <= 140")
        ax[0, 0].set(ylabel="C_b [mol/l]")
        ax[0, 1].set(ylabel="T_R [degC]")
        ax[1, 0].set(ylabel="F [1/h]", xlabel="t [h]")
        ax[1, 1].set(ylabel="Q_dot [kJ/h]", xlabel="t [h]")
        ax[0, 0].legend(fontsize=7)
        fig.suptitle(f"CSTR, {plant} plant")
        fig.tight_layout()
        tag = "nominal" if plant.startswith("nominal") else "corner"
        fig.savefig(os.path.join(out, f"fig_cstr_{tag}.png"), dpi=110)
        plt.close(fig)
    summary = dict(steps=steps, Ts_h=prob.Ts, Np=prob.Np, results=results, machine=machine_info(),
                   total_wall_time_s=time.perf_counter() - t_start)
    with open(os.path.join(out, "cstr_summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    with open(os.path.join(out, "cstr_report.md"), "w") as f:
        f.write("# CSTR study (do-mpc's robust example)\n\n" + md + "\n")
    return summary
