"""The paper's simulation study end to end: figures, tables and a JSON summary.

``lrmpc reproduce`` calls :func:`reproduce`. Every number written comes from a
run made here; the paper's values are printed beside them for comparison only.
"""

from __future__ import annotations

import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..cases.droop.light import DayNightLight
from .report import PAPER_TABLE3, machine_info, write_table

#: The paper's reported values (Table III, seconds per sample, is :data:`lrmpc_jax.app.report.PAPER_TABLE3`;
#: Table IV and section 6.3 here).
PAPER_TABLE4 = {"NMPC": (-0.07, 0.219), "LRMPC": (-0.05, 0.014)}  # mean, std of per-run mean(X - X_ref)
PAPER_LIGHT = {"NMPC": 0.8, "LRMPC": 0.3, "RNMPC": "smallest"}  # steady tracking error


#: the constant light of scenario 1 (and its integral-action rerun) as the day/night profile of amplitude 0
#: (the same plant as no profile, bit for bit): every single closed loop of a controller is then one
#: compiled program (the profile is a traced argument), not one with and one without the light
CONSTANT_LIGHT = DayNightLight(amplitude=0.0)

#: integral gain K_I (1/day) of the beyond-the-paper offset-free runs (``lj.simulate(integral_gain=...)``)
INTEGRAL_GAIN = 10.0


def _controllers(prob, quick: bool):
    import lrmpc_jax as lj

    ctrls = {"NMPC": lj.NMPC(prob), "LRMPC": lj.LRMPC(prob)}
    if hasattr(lj, "RNMPC"):
        ctrls["RNMPC"] = lj.RNMPC(prob)
    return dict(sorted(ctrls.items(), key=lambda kv: ["NMPC", "RNMPC", "LRMPC"].index(kv[0])))


def _time_solves(ctrl, xs, U, Yr):
    """Per-sample solve times (s) of ``ctrl.solve`` on recorded states, after compilation.

    Warm-started as in the closed loop (sample 0 from ``ctrl.init_warm``, then the previous
    solution), so one program per controller is compiled (a ``warm=None`` call would be another)."""
    warm = ctrl.init_warm(U[0])
    jax.block_until_ready(ctrl.solve(xs[0], U[0], Yr[0], warm=warm))  # compile
    times = []
    for k in range(xs.shape[0]):
        t0 = time.perf_counter()
        sol = ctrl.solve(xs[k], U[k], Yr[k], warm=warm)
        jax.block_until_ready(sol)
        times.append(time.perf_counter() - t0)
        warm = sol
    return np.asarray(times)


def reproduce(out: str = "results", runs: int = 100, quick: bool = False, seed: int = 0, progress: bool = True) -> dict:
    """Run the paper's scenarios 1-4 and write figures/tables/summary to ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tqdm.auto import tqdm

    import lrmpc_jax as lj

    os.makedirs(out, exist_ok=True)
    prob = lj.paper_problem()
    steps = 144
    if quick:
        runs = min(runs, 10)
    ctrls = _controllers(prob, quick)
    key = jax.random.PRNGKey(seed)
    theta_real = lj.theta_real(prob)
    ref = lj.case1_references(prob, steps)
    summary = {"settings": {"seed": seed, "runs": runs, "steps": steps, "quick": quick, "Np": prob.Np,
                            "Ts_days": prob.Ts, "Td_days": prob.Td, "noise_std": 0.1,
                            "theta_nom": np.asarray(prob.theta_nom).tolist(),
                            "theta_real": np.asarray(theta_real).tolist(),
                            "case1_D_ref": [list(p) for p in lj.CASE1_D_REF],
                            "controllers": list(ctrls), "machine": machine_info()}}
    summary["settings"]["integral_gain_beyond_paper"] = INTEGRAL_GAIN
    tasks = ["closed loops: scenarios 1, 3, 4, integral action", "scenario 2: computation time", "figures"]
    bar = tqdm(total=len(tasks) * len(ctrls), disable=not progress, desc="reproduce", unit="run")
    t_start = time.perf_counter()

    # ---------------- every closed loop of a controller in ONE batch (lj.simulate_batch: one compiled
    # program per controller): scenario 1, scenario 4 on theta_real and theta_nom, the integral-action
    # reruns of both, then the Monte-Carlo's drawn plants (scenario 3, paired draws: the same key for
    # every controller)
    bar.set_description(tasks[0])
    _, D_e = lj.equilibrium(prob, 25.0)
    k1, k4, k3 = jax.random.fold_in(key, 11), jax.random.fold_in(key, 44), jax.random.fold_in(key, 33)
    case1 = dict(u_ref=np.asarray(ref.u_ref), y_ref=np.asarray(ref.y_ref), noise_std=0.1)
    light = dict(u_ref=D_e, y_ref=25.0, light=lj.day_night_light, noise_std=0.1)
    singles = {"s1": dict(case1, theta_plant=theta_real, key=k1, light=CONSTANT_LIGHT),
               "s4_real": dict(light, theta_plant=theta_real, key=k4),
               "s4_nom": dict(light, theta_plant=prob.theta_nom, key=k4),
               "i1": dict(case1, theta_plant=theta_real, key=k1, light=CONSTANT_LIGHT, integral_gain=INTEGRAL_GAIN),
               "i4": dict(light, theta_plant=theta_real, key=k4, integral_gain=INTEGRAL_GAIN)}
    draws = [dict(case1, theta_plant=th, key=kk, light=CONSTANT_LIGHT)
             for th, kk in zip(np.asarray(lj.draw_parameters(prob, k3, runs, 0.3)), np.asarray(lj.noise_keys(k3, runs)),
                               strict=True)]
    idx = np.arange(steps)[:, None] + np.arange(prob.Np)[None, :]
    U, Yr = np.asarray(ref.u_ref)[idx], np.asarray(ref.y_ref)[idx]

    def batch(c):
        t0 = time.perf_counter()
        res = lj.simulate_batch(c, list(singles.values()) + draws, steps=steps,
                                fast_compile=quick)  # 15 runs: compiling dominates (lrmpc_jax.compile_options)
        res = jax.device_get(jax.block_until_ready(res))
        return res, time.perf_counter() - t0

    def compile_solve(c):  # the program Table III times (the same shapes and warm start as _time_solves)
        jax.block_until_ready(c.solve(jnp.asarray(np.asarray(prob.x0)), jnp.asarray(U[0]), jnp.asarray(Yr[0]),
                                      warm=c.init_warm(U[0])))

    # the controllers' programs compile two at a time (XLA compiles outside Python's lock: on two cores
    # the compiles overlap); every result is the same bit for bit as one after the other
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=2) as pool:
        jobs = {name: pool.submit(batch, c) for name, c in ctrls.items()}
        solves = [pool.submit(compile_solve, c) for c in ctrls.values()]
        loops, mc = {}, {}
        for name, job in jobs.items():
            res, dt = job.result()
            loops[name] = {label: jax.tree_util.tree_map(lambda a, i=i: a[i], lj.Trajectory(
                *(getattr(res, f) for f in lj.Trajectory._fields))) for i, label in enumerate(singles)}
            mc[name] = (jax.tree_util.tree_map(lambda a: a[len(singles):], res), dt)
            bar.update()
        for job in solves:
            job.result()

    # ---------------- scenario 1
    s1 = {n: v["s1"] for n, v in loops.items()}
    summary["scenario1"] = {n: {"mean_abs_error": float(np.mean(np.abs(t.error))),
                                "mean_error": float(np.mean(t.error)),
                                "rms_error": float(np.sqrt(np.mean(t.error ** 2))),
                                "failed_solves": int(np.sum(~np.asarray(t.info.converged)))}
                            for n, t in s1.items()}

    # ---------------- scenario 2 (Table III): per-sample time on the scenario-1 states
    bar.set_description(tasks[1])
    rows3, s2 = [], {}
    for name, c in ctrls.items():
        xs = np.asarray(s1[name].x[:-1]).copy()
        xs[:, 0] = np.asarray(s1[name].y)  # the measured state the controller saw
        n_t = 24 if quick else steps
        ts = _time_solves(c, jnp.asarray(xs[:n_t]), jnp.asarray(U[:n_t]), jnp.asarray(Yr[:n_t]))
        s2[name] = {"min_s": float(ts.min()), "mean_s": float(ts.mean()), "median_s": float(np.median(ts)),
                    "max_s": float(ts.max()), "samples": int(ts.size)}
        p = PAPER_TABLE3.get(name, (np.nan,) * 3)
        rows3.append([name, ts.min(), ts.mean(), ts.max(), p[0], p[1], p[2], p[1] / ts.mean()])
        bar.update()
    summary["table3_timing"] = s2
    t3 = write_table(out, "table3_timing", ["controller", "min [s]", "mean [s]", "max [s]", "paper min [s]",
                                             "paper mean [s]", "paper max [s]", "paper mean / ours"], rows3)

    # ---------------- scenario 3 (Table IV): Monte-Carlo, paired draws
    rows4, s3 = [], {}
    for name, (r, dt) in mc.items():
        s = lj.summarize(r)
        # the controller's whole batch (these runs and the 5 scenarios), compiled beside another controller's
        s["wall_time_s_incl_compile"] = dt
        s3[name] = s
        p = PAPER_TABLE4.get(name, (np.nan, np.nan))
        rows4.append([name, s["mean_of_mean_error"], s["std_of_mean_error"], p[0], p[1], s["failed_solves"],
                      s["total_solves"]])
    summary["table4_montecarlo"] = s3
    t4 = write_table(out, "table4_montecarlo", ["controller", "mean of mean(X-X_ref)", "std of mean(X-X_ref)",
                                                 "paper mean", "paper std", "failed solves", "solves"], rows4)
    # plant health (summarize's unhealthy_runs / unhealthy_samples keys, also in summary.json)
    t4 += "\n\nPlant health (RK4 plant): " + "; ".join(
        f"{n}: {s['unhealthy_runs']} of {s['n_runs']} runs unhealthy ({s['unhealthy_samples']} samples)"
        for n, s in s3.items()) + "."

    # ---------------- scenario 4: day/night light on the plant, model at I_opt, X_ref = 25
    s4, s4_tr = {}, {}
    for name in ctrls:
        res = {}
        for label, tr in (("theta_real", loops[name]["s4_real"]), ("theta_nom", loops[name]["s4_nom"])):
            e = np.asarray(tr.error)
            half = steps // 2
            res[label] = {"mean_abs_error_day": float(np.mean(np.abs(e))),
                          "steady_error_second_half": float(np.mean(np.abs(e[half:]))),
                          "mean_abs_error_first_half": float(np.mean(np.abs(e[:half]))),
                          "failed_solves": int(np.sum(~np.asarray(tr.info.converged)))}
        s4[name] = res
        s4_tr[name] = loops[name]["s4_real"]
    summary["scenario4_light"] = s4
    rows_l = [[n, s4[n]["theta_real"]["mean_abs_error_day"], s4[n]["theta_real"]["steady_error_second_half"],
               s4[n]["theta_nom"]["mean_abs_error_day"], str(PAPER_LIGHT.get(n, ""))] for n in ctrls]
    tl = write_table(out, "light_disturbance", ["controller", "mean |e| (theta_real)",
                                                 "mean |e| t>0.5 d (theta_real)", "mean |e| (theta_nom)",
                                                 "paper steady error"], rows_l)

    # ---------------- beyond the paper (its section 7): offset-free integral action on scenarios 1 and 4
    s5, s5_tr, rows_i = {}, {}, []
    for name in ctrls:
        tr1, tr4 = loops[name]["i1"], loops[name]["i4"]
        s5_tr[name] = tr4
        e1, e4 = np.asarray(tr1.error), np.asarray(tr4.error)
        half = steps // 2
        s5[name] = {"scenario1_mean_abs_error": float(np.mean(np.abs(e1))),
                    "scenario1_mean_abs_error_without": summary["scenario1"][name]["mean_abs_error"],
                    "light_mean_abs_error_second_half": float(np.mean(np.abs(e4[half:]))),
                    "light_mean_error_second_half": float(np.mean(e4[half:])),
                    "light_mean_abs_error_second_half_without": s4[name]["theta_real"]["steady_error_second_half"],
                    "failed_solves": int(np.sum(~np.asarray(tr1.info.converged))
                                         + np.sum(~np.asarray(tr4.info.converged)))}
        v = s5[name]
        rows_i.append([name, v["scenario1_mean_abs_error_without"], v["scenario1_mean_abs_error"],
                       v["light_mean_abs_error_second_half_without"], v["light_mean_abs_error_second_half"],
                       v["failed_solves"]])
    summary["beyond_paper_integral_action"] = s5
    ti = write_table(out, "offset_free_integral_action",
                      ["controller", "scenario 1 mean |e|", f"scenario 1, K_I = {INTEGRAL_GAIN:g}",
                       "light, mean |e| t>0.5 d", f"light, K_I = {INTEGRAL_GAIN:g}", "failed solves (with K_I)"],
                      rows_i)

    # ---------------- figures
    bar.set_description(tasks[2])
    colors = {"NMPC": "tab:red", "RNMPC": "tab:green", "LRMPC": "tab:blue"}
    t = np.asarray(s1["NMPC"].t)
    figs = {}

    def save(fig, fname):
        p = os.path.join(out, fname)
        fig.tight_layout()
        fig.savefig(p, dpi=120)
        plt.close(fig)
        figs[fname] = p

    fig, ax = plt.subplots(figsize=(7, 4))
    for n, tr in s1.items():
        ax.plot(t[1:], np.asarray(tr.x)[1:, 0], color=colors[n], label=n)
    ax.plot(t[1:], np.asarray(ref.y_ref)[:steps], "k--", label="X_ref")
    ax.set(xlabel="t [d]", ylabel="X [µm³/L]", title="Fig. 1: setpoint tracking (θ_real plant, σ = 0.1)")
    ax.legend()
    save(fig, "fig1_tracking_X.png")
    fig, ax = plt.subplots(figsize=(7, 4))
    for n, tr in s1.items():
        ax.step(t[:-1], np.asarray(tr.u), where="post", color=colors[n], label=n)
    ax.step(t[:-1], np.asarray(ref.u_ref)[:steps], "k--", where="post", label="D_ref")
    ax.set(xlabel="t [d]", ylabel="D [1/d]", title="Fig. 2: dilution rate")
    ax.legend()
    save(fig, "fig2_tracking_D.png")
    mc_names = [n for n in ("NMPC", "LRMPC") if n in mc]
    fig, axs = plt.subplots(1, len(mc_names), figsize=(10, 4), sharey=True)
    for a, n in zip(np.atleast_1d(axs), mc_names, strict=False):
        a.plot(t[1:], np.asarray(mc[n][0].error).T, color=colors[n], alpha=0.15, lw=0.7)
        a.set(title=f"Fig. 3: {n}, {runs} runs", xlabel="t [d]")
    np.atleast_1d(axs)[0].set_ylabel("X - X_ref")
    save(fig, "fig3_montecarlo_error.png")
    fig, ax = plt.subplots(figsize=(7, 4))
    for n in mc:
        ax.hist(np.asarray(mc[n][0].mean_error), bins=20, alpha=0.5, color=colors[n], label=n)
    ax.set(xlabel="per-run mean(X - X_ref)", ylabel="runs", title="Fig. 4: Monte-Carlo mean tracking error")
    ax.legend()
    save(fig, "fig4_montecarlo_hist.png")
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.plot(t, np.asarray(lj.day_night_light(jnp.asarray(t))), label="plant light")
    ax.axhline(float(prob.w[1]), color="k", ls="--", label="model light I_opt")
    ax.set(xlabel="t [d]", ylabel="I [µE m⁻² s⁻¹]", title="Fig. 5: light disturbance")
    ax.legend()
    save(fig, "fig5_light.png")
    fig, ax = plt.subplots(figsize=(7, 4))
    for n, tr in s4_tr.items():
        ax.plot(t[1:], np.asarray(tr.x)[1:, 0], color=colors[n], label=n)
    ax.axhline(25.0, color="k", ls="--", label="X_ref")
    ax.set(xlabel="t [d]", ylabel="X", title="Fig. 6: light disturbance, X (θ_real plant)")
    ax.legend()
    save(fig, "fig6_light_X.png")
    fig, ax = plt.subplots(figsize=(7, 4))
    for n, tr in s4_tr.items():
        ax.step(t[:-1], np.asarray(tr.u), where="post", color=colors[n], label=n)
    ax.set(xlabel="t [d]", ylabel="D [1/d]", title="Fig. 7: light disturbance, D")
    ax.legend()
    save(fig, "fig7_light_D.png")

    fig, ax = plt.subplots(figsize=(8, 3.5))
    for name in ctrls:
        ax.plot(t[1:], np.asarray(s4_tr[name].x[1:, 0]), color=colors.get(name), ls=":", lw=1)
        ax.plot(t[1:], np.asarray(s5_tr[name].x[1:, 0]), color=colors.get(name), label=f"{name} + integral action")
    ax.axhline(25.0, color="k", ls="--", label="X_ref")
    ax.set(xlabel="t [d]", ylabel="X", title=f"Beyond the paper: light disturbance with integral action "
                                              f"(K_I = {INTEGRAL_GAIN:g}/d; dotted: without)")
    ax.legend(fontsize=8)
    save(fig, "fig8_integral_action_X.png")
    bar.update(len(ctrls))
    bar.close()

    summary["figures"] = figs
    summary["total_wall_time_s"] = time.perf_counter() - t_start
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    report = (f"# lrmpc_jax reproduction ({'quick' if quick else 'full'})\n\n## Scenario 1 (setpoint tracking)\n\n"
              + write_table(out, "scenario1_tracking",
                            ["controller", "mean |X-X_ref|", "mean X-X_ref", "failed solves"],
                            [[n, v["mean_abs_error"], v["mean_error"], v["failed_solves"]]
                             for n, v in summary["scenario1"].items()])
              + "\n\n## Table III (per-sample time)\n\n" + t3 + "\n\n## Table IV (Monte-Carlo)\n\n" + t4
              + "\n\n## Light disturbance\n\n" + tl
              + f"\n\n## Beyond the paper: offset-free integral action (K_I = {INTEGRAL_GAIN:g} 1/d)\n\n" + ti + "\n")
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write(report)
    return summary
