"""Side by side: lrmpc_jax against CasADi + IPOPT and do-mpc on the same closed loops (issue 14).

    python benchmarks/peers/run_peers.py [--smoke] [--mc-runs N] [--mc-peer-runs M] [--out results]

Needs the ``peers`` extra (``pip install -e ".[peers]"``: do-mpc, CasADi). Every closed loop, ours and the
peers', runs on the SAME plant map, the library's RK4 ``lj.step_sample`` (jitted) with the plant's theta; the peers'
inputs are driven through it (do-mpc's simulator is not used). Measurement noise is off (noise_std = 0) so the
loops are deterministic and comparable; the controllers see the exact state.

Rows (problem x loop x controller x tool): time per sample (median / max over the loop after the first sample,
which carries JAX's compilation and the peers' cold start; the first is reported apart), mean |y - y_ref|, the CSTR
soft-bound violation T_R > 140 degC (max, total), failed solves, the largest closed-loop input difference from our
controller of the same kind, and peer time / our time. Then the open-loop agreement of the formulations that
match exactly (our NMPC, the CasADi RK4 NMPC and the do-mpc discrete-RK4 NMPC; our RNMPC and the CasADi epigraph
min-max) at a handful of states with IPOPT's tolerance 1e-10, and a Monte-Carlo (``lj.draw_parameters`` with the
spread 0.3 and seed 0 of ``lrmpc montecarlo``): ours in one ``lj.monte_carlo`` call over all N plants, the peers
in their natural serial loop over the first M plants, extrapolated to N (marked in the table).

Writes ``<out>/peers.md``, ``<out>/peers.json`` and ``<out>/peers.png``; prints one JSON line per row.
``--smoke``: 3 samples, 2 Monte-Carlo plants, the Droop NMPC and the CSTR NMPC only (~50 s of CPU, mostly JAX
compilation: 74 s wall measured on the shared 2-core machine at load 9).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
if HERE not in sys.path:
    sys.path.insert(0, HERE)

import casadi as ca
import jax
from casadi_nmpc import CasadiMPC, output_index
from dompc_peer import DompcCSTR, DompcDroop, dompc_version

import lrmpc_jax as lj
from lrmpc_jax.cases import cstr as cs

T_R_SOFT = 140.0


# ----------------------------------------------------------------------------- versions
def ipopt_version() -> str:
    """IPOPT's version from its banner: a tiny ``casadi.nlpsol`` solve in a child process with the output on."""
    code = ("import casadi as ca; x = ca.SX.sym('x'); "
            "s = ca.nlpsol('s', 'ipopt', {'x': x, 'f': (x - 1)**2}, {'ipopt.print_level': 5}); s(x0=0)")
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    m = re.search(r"Ipopt version ([0-9.]+)", out)
    return m.group(1) if m else "unknown"


def versions() -> dict:
    return {"do_mpc": dompc_version(), "casadi": ca.__version__, "ipopt": ipopt_version(),
            "ipopt_how": "banner of a casadi.nlpsol('ipopt') solve with print_level 5 ('Ipopt version ...')",
            "jax": jax.__version__, "lrmpc_jax": lj.__version__, "python": platform.python_version(),
            "platform": platform.platform(), "cpu_count": os.cpu_count(), "jax_backend": jax.default_backend()}


# ----------------------------------------------------------------------------- closed loops
def make_plant(prob):
    return jax.jit(lambda x, u, th: lj.step_sample(prob.model.rhs, x, u, prob.w, th, prob.Td, prob.n_sub))


def peer_loop(peer, prob, plant, x0, U, Y, steps, theta, u_prev0):
    """The peer's closed loop on the library's plant map: states, inputs, per-sample times, failures."""
    Np = prob.Np
    if isinstance(peer, (DompcDroop, DompcCSTR)):
        peer.reset(x0, u_prev0)
    else:
        peer.reset()
    x, u_prev = np.asarray(x0, np.float64), np.asarray(u_prev0, np.float64)
    xs, us, times, fails = [x], [], [], 0
    t_loop = time.perf_counter()
    for k in range(steps):
        t0 = time.perf_counter()
        sol = peer.solve(x, U[k:k + Np], Y[k:k + Np], u_prev)
        times.append(time.perf_counter() - t0)
        u = np.asarray(sol.u, np.float64).reshape(prob.u_shape)[0]
        if not np.all(np.isfinite(u)):
            u = np.clip(np.asarray(U[k]), prob.u_min, prob.u_max)
        fails += int(not sol.success)
        x = np.asarray(plant(x, u, theta))
        xs.append(x)
        us.append(u)
        u_prev = u
    return dict(x=np.array(xs), u=np.array(us), times=np.array(times), failed=fails,
                wall_s=time.perf_counter() - t_loop)


def ours_loop(ctrl, prob, x0, U, Y, steps, theta):
    """``lj.simulate`` (noise 0), then the public ``ctrl.solve`` replayed along its states (warm-started from the
    previous solution, u_prev the applied input, as in the loop) for the time per sample."""
    tr = lj.simulate(ctrl, x0, U, Y, steps=steps, theta_plant=theta, noise_std=0.0)
    jax.block_until_ready(tr.x)
    xs, us = np.asarray(tr.x), np.asarray(tr.u)
    Np = prob.Np
    warm, times = ctrl.init_warm(U[:Np]), []
    for k in range(steps):
        u_prev = us[k - 1] if k else np.clip(np.asarray(U[0]), prob.u_min, prob.u_max)
        t0 = time.perf_counter()
        sol = ctrl.solve(xs[k], U[k:k + Np], Y[k:k + Np], warm=warm, u_prev=u_prev)
        jax.block_until_ready(sol.u)
        times.append(time.perf_counter() - t0)
        warm = sol
    return dict(x=xs, u=us, times=np.array(times), failed=int(np.sum(~np.asarray(tr.info.converged))))


def metrics(prob, res, Y, steps):
    yi = output_index(prob)
    x = res["x"]
    out = {"mean_abs_error": float(np.mean(np.abs(x[1:steps + 1, yi] - np.asarray(Y)[:steps]))),
           "failed_solves": int(res["failed"])}
    t = 1e3 * res["times"]
    t_after = t[1:] if t.size > 1 else t
    out.update(median_ms=float(np.median(t_after)), max_ms=float(np.max(t_after)), first_solve_ms=float(t[0]),
               n_timed=int(t_after.size))
    if prob.model.name == "cstr":
        T_R = cs.unscale_x(x)[1:, 2]
        v = np.maximum(T_R - T_R_SOFT, 0.0)
        out.update(max_T_R=float(T_R.max()), max_T_R_violation=float(v.max()), total_T_R_violation=float(v.sum()))
    return out


# ----------------------------------------------------------------------------- set-ups
def droop_loops(prob, steps):
    ref = lj.case1_references(prob, steps=steps)
    _, D_e = lj.equilibrium(prob, 25.0)
    n = steps + prob.Np
    return {
        "scenario 1 (theta_real plant)": (np.asarray(prob.x0), np.asarray(ref.u_ref), np.asarray(ref.y_ref),
                                          np.asarray(lj.theta_real(prob))),
        "constant X_ref = 25 (nominal plant)": (np.asarray(prob.x0), np.full(n, float(D_e)), np.full(n, 25.0),
                                                np.asarray(prob.theta_nom)),
    }


def droop_controllers(prob, smoke, vertices):
    ext = np.asarray(lj.growth_extremes(prob))
    # (kind, tool, formulation, ours?, factory)
    out = [
        ("NMPC", "lrmpc_jax", "Gauss-Newton SQP, RK4 (ours)", lambda: lj.NMPC(prob)),
        ("NMPC", "CasADi+IPOPT", "same NLP: RK4 single shooting", lambda: CasadiMPC(prob)),
        ("NMPC", "do-mpc (discrete RK4)", "same NLP: discrete model = RK4 map", lambda: DompcDroop(prob, "rk4")),
        ("NMPC", "do-mpc (collocation)", "do-mpc default: Radau deg 2, 1 element/sample",
         lambda: DompcDroop(prob, "collocation")),
    ]
    if smoke:
        return out
    out += [
        ("RNMPC (2 extremes)", "lrmpc_jax", "min-max SQP over theta_real, theta_mirror (ours)",
         lambda: lj.RNMPC(prob)),
        ("RNMPC (2 extremes)", "CasADi+IPOPT", "same NLP: epigraph min-max, RK4 single shooting",
         lambda: CasadiMPC(prob, scenarios=ext)),
        ("RNMPC (2 extremes)", "do-mpc multi-stage (discrete RK4)",
         "average cost, n_robust=1 (recourse), s in {1, 0}", lambda: DompcDroop(prob, "rk4", "extremes")),
        ("RNMPC (2 extremes)", "do-mpc multi-stage (collocation)",
         "average cost, n_robust=1 (recourse), s in {1, 0}", lambda: DompcDroop(prob, "collocation", "extremes")),
    ]
    if vertices:
        out += [
            ("RNMPC (64 vertices)", "lrmpc_jax", "min-max SQP over the 64 box corners (ours)",
             lambda: lj.RNMPC(prob, scenarios="vertices")),
            ("RNMPC (64 vertices)", "do-mpc multi-stage (collocation)",
             "average cost, n_robust=1, each theta_i in {nom +- 30 %}",
             lambda: DompcDroop(prob, "collocation", "vertices")),
        ]
    out += [("LRMPC", "lrmpc_jax", "linearised min-max, ball (ours)", lambda: lj.LRMPC(prob))]
    return out


def cstr_controllers(prob, smoke):
    scen9 = cs.CSTR_DATA.scenarios()
    out = [
        ("NMPC", "lrmpc_jax", "Gauss-Newton SQP + dual active-set QP, RK4 (ours)", lambda: lj.NMPC(prob)),
        ("NMPC", "CasADi+IPOPT", "same NLP: RK4 multiple shooting, slack soft bound",
         lambda: CasadiMPC(prob, shooting="multiple")),
    ]
    if smoke:
        return out
    out += [
        ("NMPC", "do-mpc (discrete RK4)", "do-mpc example set-up (nominal), RK4 map; soft bound at x_0..x_N-1",
         lambda: DompcCSTR("rk4", robust=False)),
        ("NMPC", "do-mpc (collocation)", "do-mpc example set-up (nominal), its collocation",
         lambda: DompcCSTR("collocation", robust=False)),
        ("RNMPC (9 scenarios)", "lrmpc_jax", "min-max over do-mpc's 9 (alpha, beta) (ours)",
         lambda: lj.RNMPC(prob, scenarios=scen9)),
        ("RNMPC (9 scenarios)", "CasADi+IPOPT", "same NLP: epigraph min-max, RK4 multiple shooting",
         lambda: CasadiMPC(prob, scenarios=scen9, shooting="multiple")),
        ("RNMPC (9 scenarios)", "do-mpc multi-stage (collocation)",
         "do-mpc's robust example: average of 9, n_robust=1", lambda: DompcCSTR("collocation", robust=True)),
        ("LRMPC", "lrmpc_jax", "linearised min-max, ball (ours)", lambda: lj.LRMPC(prob)),
    ]
    return out


def run_rows(problem, prob, loops, controllers, emit):
    plant = make_plant(prob)
    rows, ours = [], {}
    for kind, tool, form, factory in controllers:
        t0 = time.perf_counter()
        obj = factory()
        setup_s = time.perf_counter() - t0
        for loop, (x0, U, Y, theta) in loops.items():
            steps = len(U) - prob.Np
            u_prev0 = np.clip(np.asarray(U[0]), prob.u_min, prob.u_max)
            if tool == "lrmpc_jax":
                res = ours_loop(obj, prob, x0, U, Y, steps, theta)
                ours[(kind, loop)] = res
            else:
                res = peer_loop(obj, prob, plant, x0, U, Y, steps, theta, u_prev0)
            row = dict(name="peers_closed_loop", problem=problem, loop=loop, controller=kind, tool=tool,
                       formulation=form, steps=steps, setup_s=setup_s, **metrics(prob, res, Y, steps))
            ref = ours.get((kind, loop))
            if ref is not None and tool != "lrmpc_jax":
                row["ratio_time_vs_ours"] = row["median_ms"] / metrics(prob, ref, Y, steps)["median_ms"]
                row["max_du_vs_ours"] = float(np.max(np.abs(res["u"] - ref["u"])))
            rows.append(row)
            emit(row)
    return rows, ours


# ----------------------------------------------------------------------------- open-loop agreement
#: IPOPT settings of the agreement check: the brief's tol 1e-10, and a tight one (the barrier parameter driven
#: to ~1e-20: at 1e-10 IPOPT's final barrier term moves inputs in flat directions of the cost by up to ~1e-4)
AGREEMENT_TOLS = {"1e-10": (1e-10, {"ipopt.bound_relax_factor": 0.0}),
                  "1e-14, mu_min 1e-20": (1e-14, {"ipopt.bound_relax_factor": 0.0, "ipopt.mu_min": 1e-20,
                                                  "ipopt.mu_strategy": "adaptive"})}
def agreement(problem, prob, ours_ctrl, peers, loop, U, Y, idx, judge, tol_label, emit):
    """At the states ``loop["x"][idx]`` of our closed loop: ours (started from the reference, tol 1e-10) against
    each peer (cold start from the reference, IPOPT settings ``AGREEMENT_TOLS[tol_label]``).

    ``judge``: a CasadiMPC whose ``costs`` evaluates the library's cost definition; the relative cost difference
    is |J(u_peer) - J(u_ours)| / |J(u_ours)|, J the worst case over the scenarios for a min-max; its sign says which
    side reached the lower cost."""
    Np = prob.Np
    out = []
    for tool, peer in peers:
        du, dJ, dJ_signed, dval, fails, dJdef, dJabs = 0.0, 0.0, 0.0, 0.0, 0, 0.0, 0.0
        for k in idx:
            x, Uw, Yw = loop["x"][k], np.asarray(U[k:k + Np]), np.asarray(Y[k:k + Np])
            u_prev = loop["u"][k - 1] if k else np.clip(np.asarray(U[0]), prob.u_min, prob.u_max)
            o = ours_ctrl.solve(x, Uw, Yw, warm=ours_ctrl.init_warm(Uw), u_prev=u_prev)
            uo = np.asarray(o.u)
            if isinstance(peer, DompcDroop):
                peer.reset(x, Uw[0])
            else:
                peer.reset()
            p = peer.solve(x, Uw, Yw, u_prev)
            fails += int(not p.success) + int(not bool(o.converged))
            Jo = float(np.max(judge.costs(x, uo, Uw, Yw, u_prev)))
            Jp = float(np.max(judge.costs(x, p.u, Uw, Yw, u_prev)))
            den = max(abs(Jo), 1e-12)
            du = max(du, float(np.max(np.abs(np.asarray(p.u) - uo))))
            dJabs = max(dJabs, abs(Jp - Jo))
            if abs(Jp - Jo) / den >= dJ:
                dJ, dJ_signed = abs(Jp - Jo) / den, (Jp - Jo) / den
            dJdef = max(dJdef, abs(Jo - float(o.value)) / den)  # our reported value vs the CasADi expression of it
            if np.isfinite(p.value):
                dval = max(dval, abs(p.value - float(o.value)) / den)
        ns = np.shape(getattr(ours_ctrl, "scenarios", np.zeros((1,))))[0]
        row = dict(name="peers_open_loop_agreement", problem=problem,
                   controller=type(ours_ctrl).__name__ + (f" ({ns} scenarios)" if hasattr(ours_ctrl, "scenarios") else ""),
                   tool=tool, ipopt_tol=tol_label, states=[int(k) for k in idx], max_abs_du=du, max_rel_cost_diff=dJ,
                   rel_cost_diff_peer_minus_ours_at_max=dJ_signed, max_abs_cost_diff=dJabs,
                   max_rel_reported_value_diff=(dval if dval else None), cost_definition_rel_diff=dJdef,
                   failed=fails, horizon=Np)
        out.append(row)
        emit(row)
    return out


# ----------------------------------------------------------------------------- Monte-Carlo
def monte_carlo_rows(prob, n_runs, n_peer, steps, smoke, emit):
    key = jax.random.PRNGKey(0)
    thetas = np.asarray(lj.draw_parameters(prob, key, n_runs, 0.3))
    ref = lj.case1_references(prob, steps=steps)
    U, Y = np.asarray(ref.u_ref), np.asarray(ref.y_ref)
    ext = np.asarray(lj.growth_extremes(prob))
    plant = make_plant(prob)
    kinds = [("NMPC", lambda: lj.NMPC(prob), [("CasADi+IPOPT", lambda: CasadiMPC(prob)),
                                               ("do-mpc (collocation)", lambda: DompcDroop(prob, "collocation"))])]
    if not smoke:
        kinds += [("RNMPC (2 extremes)", lambda: lj.RNMPC(prob),
                   [("CasADi+IPOPT", lambda: CasadiMPC(prob, scenarios=ext)),
                    ("do-mpc multi-stage (collocation)", lambda: DompcDroop(prob, "collocation", "extremes"))]),
                  ("LRMPC", lambda: lj.LRMPC(prob), [])]
    rows = []
    yi = output_index(prob)
    for kind, make_ours, peers in kinds:
        ctrl = make_ours()
        t0 = time.perf_counter()
        mc = lj.monte_carlo(ctrl, key, thetas=thetas, steps=steps, u_ref=U, y_ref=Y, noise_std=0.0)
        jax.block_until_ready(mc.x)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        mc = lj.monte_carlo(ctrl, key, thetas=thetas, steps=steps, u_ref=U, y_ref=Y, noise_std=0.0)
        jax.block_until_ready(mc.x)
        wall = time.perf_counter() - t0
        err = np.abs(np.asarray(mc.error))
        ours_row = dict(name="peers_monte_carlo", problem=f"Droop Monte-Carlo (case-1 refs, {steps} samples)",
                        controller=kind, tool="lrmpc_jax", n_plants=n_runs, n_plants_measured=n_runs,
                        wall_s_measured=wall, wall_s_for_N=wall, wall_s_first_call_incl_compile=first,
                        extrapolated=False, mean_abs_error=float(err.mean()),
                        mean_abs_error_on_peer_subset=float(err[:n_peer].mean()),
                        failed_solves=int(np.asarray(mc.failures).sum()), steps=steps)
        rows.append(ours_row)
        emit(ours_row)
        for tool, make_peer in peers:
            peer = make_peer()
            t0 = time.perf_counter()
            errs, fails = [], 0
            for i in range(n_peer):
                res = peer_loop(peer, prob, plant, np.asarray(prob.x0), U, Y, steps, thetas[i],
                                np.clip(U[0], prob.u_min, prob.u_max))
                errs.append(np.abs(res["x"][1:, yi] - Y[:steps]))
                fails += res["failed"]
            wall_p = time.perf_counter() - t0
            wall_N = wall_p * n_runs / n_peer
            row = dict(name="peers_monte_carlo", problem=ours_row["problem"], controller=kind, tool=tool,
                       n_plants=n_runs, n_plants_measured=n_peer, wall_s_measured=wall_p, wall_s_for_N=wall_N,
                       extrapolated=n_peer < n_runs, mean_abs_error_on_peer_subset=float(np.mean(errs)),
                       failed_solves=fails, steps=steps, ratio_time_vs_ours=wall_N / wall,
                       ratio_time_vs_ours_incl_compile=wall_N / first)
            rows.append(row)
            emit(row)
    return rows


# ----------------------------------------------------------------------------- report
def _f(v, nd=3):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    if isinstance(v, (int, np.integer)):
        return str(v)
    return f"{v:.{nd}g}"


def write_report(out, rows, agree, mc, info, args, total_s):
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "peers.json"), "w") as f:
        json.dump(dict(closed_loop=rows, open_loop_agreement=agree, monte_carlo=mc, versions=info,
                       settings=vars(args), total_wall_s=total_s), f, indent=2)
    L = ["# lrmpc_jax against CasADi + IPOPT and do-mpc", "",
         f"Machine: {info['platform']}, {info['cpu_count']} CPU cores (this process on cores {info.get('affinity')}), "
         f"JAX backend {info['jax_backend']} (no GPU). "
         f"Load average (1/5/15 min) at start {info['loadavg_start']}, at end {info['loadavg_end']} (the machine is "
         "shared). "
         f"do-mpc {info['do_mpc']}, CasADi {info['casadi']}, IPOPT {info['ipopt']} (MUMPS), JAX {info['jax']}. "
         f"Noise-free loops (noise_std = 0), every loop on the library's RK4 plant map. Total run {total_s:.0f} s"
         + (" (SMOKE: tiny sizes, the numbers mean nothing)." if args.smoke else "."), "",
         "## Closed loops: time per sample (after the first sample) and tracking", "",
         "| problem | loop | controller | tool | formulation | median [ms] | max [ms] | first [ms] | peer / ours "
         "(median) | mean \\|y - y_ref\\| | T_R > 140: max / total [K] | failed solves | max \\|u - u_ours\\| |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        tr = f"{_f(r['max_T_R_violation'])} / {_f(r['total_T_R_violation'])}" if "max_T_R_violation" in r else "-"
        L.append(f"| {r['problem']} | {r['loop']} | {r['controller']} | {r['tool']} | {r['formulation']} | "
                 f"{_f(r['median_ms'])} | {_f(r['max_ms'])} | {_f(r['first_solve_ms'])} | "
                 f"{_f(r.get('ratio_time_vs_ours'))} | {_f(r['mean_abs_error'], 4)} | {tr} | {r['failed_solves']} | "
                 f"{_f(r.get('max_du_vs_ours'), 2)} |")
    L += ["", "## Open-loop agreement (same NLP, at states of our scenario-1 / CSTR loop; ours tol 1e-10)", "",
          "| problem | controller | tool | IPOPT tol | states k | max \\|u_ours - u_peer\\| | max rel. cost diff "
          "(J(u_peer) - J(u_ours)) / J(u_ours) | max \\|J(u_peer) - J(u_ours)\\| | max rel. diff of the reported "
          "optimum | failed |", "|---|---|---|---|---|---|---|---|---|---|"]
    for a in agree:
        L.append(f"| {a['problem']} | {a['controller']} | {a['tool']} | {a['ipopt_tol']} | "
                 f"{','.join(map(str, a['states']))} | {_f(a['max_abs_du'], 2)} | "
                 f"{_f(a['rel_cost_diff_peer_minus_ours_at_max'], 2)} | {_f(a.get('max_abs_cost_diff'), 2)} | "
                 f"{_f(a['max_rel_reported_value_diff'], 2)} | "
                 f"{a['failed']} |")
    if mc:
        L += ["", "## Monte-Carlo (Droop, case-1 references, plants from lj.draw_parameters(spread 0.3, seed 0))", "",
              "| controller | tool | plants (measured / N) | wall [s] measured | wall [s] for N | peer / ours (N) | "
              "ours incl. compile [s] | mean \\|e\\| on the peer subset | failed solves |",
              "|---|---|---|---|---|---|---|---|---|"]
        for r in mc:
            ext = " (extrapolated)" if r["extrapolated"] else ""
            L.append(f"| {r['controller']} | {r['tool']} | {r['n_plants_measured']} / {r['n_plants']} | "
                     f"{_f(r['wall_s_measured'])} | {_f(r['wall_s_for_N'])}{ext} | {_f(r.get('ratio_time_vs_ours'))} | "
                     f"{_f(r.get('wall_s_first_call_incl_compile'))} | {_f(r['mean_abs_error_on_peer_subset'], 4)} | "
                     f"{r['failed_solves']} |")
    with open(os.path.join(out, "peers.md"), "w") as f:
        f.write("\n".join(L) + "\n")
    _figure(out, rows)


def _figure(out, rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{r['problem']} | {r['loop'].split(' (')[0][:16]} | {r['controller']} | {r['tool']}" for r in rows]
    med = np.array([r["median_ms"] for r in rows])
    mx = np.array([r["max_ms"] for r in rows])
    err = np.array([r["mean_abs_error"] for r in rows])
    ours = np.array([r["tool"] == "lrmpc_jax" for r in rows])
    yy = np.arange(len(rows))
    fig, ax = plt.subplots(1, 2, figsize=(15, 0.32 * len(rows) + 1.5), sharey=True,
                           gridspec_kw={"width_ratios": [1.4, 1]})
    col = np.where(ours, "tab:blue", "tab:orange")
    ax[0].barh(yy, med, color=col)
    ax[0].errorbar(med, yy, xerr=[np.zeros_like(med), mx - med], fmt="none", ecolor="k", lw=0.8, capsize=2)
    ax[0].set_xscale("log")
    ax[0].set_xlabel("time per sample [ms] (median, bar to max; log)")
    ax[0].set_yticks(yy)
    ax[0].set_yticklabels(labels, fontsize=6)
    ax[0].invert_yaxis()
    ax[1].barh(yy, np.maximum(err, 1e-6), color=col)
    ax[1].set_xscale("log")
    ax[1].set_xlabel("mean |y - y_ref| over the loop (log)")
    ax[0].set_title("blue: lrmpc_jax, orange: CasADi+IPOPT / do-mpc", fontsize=8)
    fig.subplots_adjust(left=0.33, right=0.98, wspace=0.05, top=0.97, bottom=0.3 / max(len(rows) * 0.32, 1.0) + 0.02)
    fig.savefig(os.path.join(out, "peers.png"), dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny sizes: checks that the script runs")
    ap.add_argument("--mc-runs", type=int, default=None, help="Monte-Carlo plants N (default 100; smoke 2)")
    ap.add_argument("--mc-peer-runs", type=int, default=None,
                    help="plants the peers' serial loop measures (default min(N, 20); extrapolated to N)")
    ap.add_argument("--no-vertices", action="store_true", help="skip the 64-vertex Droop RNMPC rows")
    ap.add_argument("--out", default="results", help="output folder (default results)")
    ap.add_argument("--pin-core", type=int, default=None,
                    help="pin the whole process (ours and the peers) to this CPU core first: single-threaded XLA, "
                         "as lrmpc bench --pin-core; IPOPT/MUMPS run on one thread either way")
    args = ap.parse_args(argv)
    if args.pin_core is not None:
        from lrmpc_jax.app.report import pin_to_core

        pin_to_core(args.pin_core)
    t_start = time.perf_counter()
    smoke = args.smoke
    steps_d = 3 if smoke else 144
    steps_c = 3 if smoke else 50
    n_mc = args.mc_runs if args.mc_runs is not None else (2 if smoke else 100)
    n_peer = min(n_mc, args.mc_peer_runs if args.mc_peer_runs is not None else 20)

    def emit(row):
        print(json.dumps({**row, **({"smoke": True} if smoke else {})}), flush=True)

    info = versions()
    info["loadavg_start"] = [round(v, 2) for v in os.getloadavg()]
    info["affinity"] = sorted(os.sched_getaffinity(0))
    rows, agree = [], []
    # ---- Droop
    prob = lj.paper_problem()
    loops = droop_loops(prob, steps_d)
    if smoke:
        loops = dict(list(loops.items())[:1])
    r, ours = run_rows("Droop", prob, loops, droop_controllers(prob, smoke, not args.no_vertices), emit)
    rows += r
    loop1 = "scenario 1 (theta_real plant)"
    _, U, Y, _ = loops[loop1]
    idx = [1, 2] if smoke else [10, 30, 50, 70, 90, 110]
    for label, (tol, extra) in AGREEMENT_TOLS.items():
        if smoke and label != "1e-10":
            continue
        judge = CasadiMPC(prob, tol=tol, ipopt=extra)
        peers = [("CasADi+IPOPT", judge)]
        if not smoke:
            peers.append(("do-mpc (discrete RK4)", DompcDroop(prob, "rk4", tol=tol, ipopt=extra)))
        agree += agreement("Droop", prob, lj.NMPC(prob), peers, ours[("NMPC", loop1)], U, Y, idx, judge, label, emit)
        if not smoke:
            ext = np.asarray(lj.growth_extremes(prob))
            judge_r = CasadiMPC(prob, scenarios=ext, tol=tol, ipopt=extra)
            agree += agreement("Droop", prob, lj.RNMPC(prob), [("CasADi+IPOPT", judge_r)],
                               ours[("RNMPC (2 extremes)", loop1)], U, Y, idx, judge_r, label, emit)
    # ---- CSTR
    cprob = cs.cstr_problem()
    u_ref, y_ref = (np.asarray(a) for a in cprob.references(cprob, steps_c))
    cl = "smoke" if smoke else "50 samples from do-mpc's x0 (alpha = beta = 1 plant)"
    cloops = {cl: (np.asarray(cprob.x0), u_ref, y_ref, np.array([1.0, 1.0]))}
    r, cours = run_rows("CSTR", cprob, cloops, cstr_controllers(cprob, smoke), emit)
    rows += r
    cidx = [1, 2] if smoke else [0, 5, 10, 20, 30, 40]
    for label, (tol, extra) in AGREEMENT_TOLS.items():
        if smoke and label != "1e-10":
            continue
        cjudge = CasadiMPC(cprob, shooting="multiple", tol=tol, ipopt=extra)
        agree += agreement("CSTR", cprob, lj.NMPC(cprob), [("CasADi+IPOPT", cjudge)], cours[("NMPC", cl)], u_ref,
                           y_ref, cidx, cjudge, label, emit)
    # ---- Monte-Carlo
    mc = monte_carlo_rows(prob, n_mc, n_peer, steps_d, smoke, emit)
    total = time.perf_counter() - t_start
    info["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    write_report(args.out, rows, agree, mc, info, args, total)
    print(json.dumps({"name": "peers_total", "wall_s": total, "out": args.out, **({"smoke": True} if smoke else {})}))
    return dict(closed_loop=rows, open_loop_agreement=agree, monte_carlo=mc, versions=info)


if __name__ == "__main__":
    main()
