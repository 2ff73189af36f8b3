"""Exact (dual active set) vs ADMM (OSQP-style) QP solvers: one JSON line per measurement.

    python benchmarks/bench_qp.py [--smoke] [--instances 20] [--reps 20] [--pin-core N]

Random condensed-MPC instances ``min 1/2 z'Pz + q'z  s.t. -1 <= z <= 1, A z <= b``:
z stacks Np inputs of nu = 2, A z <= b are upper and lower bounds on the nx = 4
predicted states (m = 2 nx Np rows), built around a feasible trajectory so that
a good share of the rows is active. Sizes: n = 20 (Np = 10), m = 80 and n = 40
(Np = 20), m = 160, and the box-only QPs of the same P, q (m = 0); and the paper problem's
own subproblems (``droop_np5_box``: the Droop NMPC's Gauss-Newton step QPs, n = 5, box only,
along the scenario-1 closed loop; see :func:`droop_qps`).

Lines (times in ms, after compilation, results blocked on):
  qp_single_<size>_<solver>   one jitted solve per instance: the median of ``--reps``
                              calls; median/min/max across instances; extras:
                              kkt_max, iterations_mean, max_dz (|z_exact - z_admm|_inf
                              over the instances), compile_s
  qp_batch100_<size>_<solver> one ``jax.vmap`` call over 100 instances (``--reps``
                              repeats); extras as above for the batch
``--smoke``: the n = 20, m = 80 size and the Droop QPs only, 2 instances, 3 repeats, a batch of 8 (a few
seconds plus the four compilations).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

if "--pin-core" in sys.argv:  # before JAX starts its CPU backend (XLA:CPU then runs single-threaded)
    os.sched_setaffinity(0, {int(sys.argv[sys.argv.index("--pin-core") + 1])})

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from lrmpc_jax.solvers.admm_qp import solve_qp_admm_core
from lrmpc_jax.solvers.ineq_qp import solve_qp_core

try:  # shared helpers of benchmarks/ (JSON emitter, machine info, timing)
    from _common import Emitter, timeit
except ImportError:  # minimal local fallback
    import platform

    class Emitter:
        def emit(self, name, values, *, controller, implementation, unit="ms", **extra):
            t = [float(v) for v in values]
            rec = {"name": name, "controller": controller, "implementation": implementation, "n": len(t),
                   "median": statistics.median(t), "min": min(t), "max": max(t), "mean": statistics.fmean(t),
                   "unit": unit, **extra,
                   "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(),
                               "affinity": sorted(os.sched_getaffinity(0)), "jax": jax.__version__,
                               "backend": jax.default_backend()}}
            print(json.dumps(rec), flush=True)
            return rec

    def timeit(f, *args, repeats=5, warmup=1):
        for _ in range(warmup):
            jax.block_until_ready(f(*args))
        out = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            out.append(time.perf_counter() - t0)
        return out


def mpc_qp(rng, Np=10, nu=2, nx=4, margin=0.6, box_only=False):
    """A random condensed MPC QP (P, q, A, b, lo, hi); see the module docstring."""
    Ad = rng.normal(size=(nx, nx))
    Ad = 0.95 * Ad / np.abs(np.linalg.eigvals(Ad)).max() + 0.05 * np.eye(nx)
    Bd = rng.normal(size=(nx, nu))
    x0 = 2.0 * rng.normal(size=nx)
    Phi = np.zeros((Np * nx, nx))
    Gam = np.zeros((Np * nx, Np * nu))
    Ak = np.eye(nx)
    for k in range(Np):
        Ak = Ad @ Ak
        Phi[k * nx:(k + 1) * nx] = Ak
        for i in range(k + 1):
            Gam[k * nx:(k + 1) * nx, i * nu:(i + 1) * nu] = np.linalg.matrix_power(Ad, k - i) @ Bd
    P = Gam.T @ Gam + 0.1 * np.eye(Np * nu)
    P = 0.5 * (P + P.T)
    q = Gam.T @ (Phi @ x0 - np.tile(rng.normal(size=nx), Np))
    xf = Gam @ rng.uniform(-0.5, 0.5, Np * nu)
    A = np.vstack([Gam, -Gam])
    b = np.concatenate([xf + rng.uniform(0.05, margin, Np * nx), -xf + rng.uniform(0.05, margin, Np * nx)])
    if box_only:
        A, b = np.zeros((0, Np * nu)), np.zeros(0)
    return P, q, A, b, -np.ones(Np * nu), np.ones(Np * nu)


def droop_qps(count, seed=0):
    """The paper problem's own subproblems: Gauss-Newton QPs of the Droop NMPC (Np = 5, box 0 <= D <= 1.6).

    At ``count`` states of the scenario-1 closed loop (NMPC, theta_real plant) with the biomass X
    scaled by U(0.6, 1.4) (so that some bounds bind at the optimum), linearised at the
    clipped reference window perturbed by U(-0.4, 0.4): the step
    QP ``min g'd + 1/2 d'Hd, u_min - u <= d <= u_max - u`` the NMPC solves, in the (P, q, A, b, lo, hi)
    form with no general rows."""
    import lrmpc_jax as lj
    from lrmpc_jax.controllers.nmpc import gauss_newton_terms
    from lrmpc_jax.integrate import predict

    prob = lj.paper_problem()
    ref = lj.case1_references(prob, 144)
    traj = lj.simulate(lj.NMPC(prob), prob.x0, ref.u_ref, ref.y_ref, steps=144, theta_plant=lj.theta_real(prob),
                       noise_std=0.0)
    rng = np.random.default_rng(seed)
    Np = prob.Np
    lo_u, hi_u = np.full(Np, float(prob.u_min)), np.full(Np, float(prob.u_max))
    out = []
    for k in np.linspace(0, 143, count).astype(int):
        x = traj.x[k] * jnp.asarray([rng.uniform(0.6, 1.4), 1.0, 1.0])  # X off its trajectory: bounds bind
        u_ref = jnp.asarray(ref.u_ref[k:k + Np])
        y_ref = jnp.asarray(ref.y_ref[k:k + Np])
        u = jnp.clip(u_ref + rng.uniform(-0.4, 0.4, Np), prob.u_min, prob.u_max)
        fY = lambda v, x=x: predict(prob, x, v, prob.theta_nom, None)
        J = jax.jacfwd(fY)(u)
        g, H = gauss_newton_terms(prob, u, u_ref, fY(u) - y_ref, J)
        out.append((np.asarray(H), np.asarray(g), np.zeros((0, Np)), np.zeros(0), lo_u - np.asarray(u),
                    hi_u - np.asarray(u)))
    return out


SIZES = [("n20_m80", 10, False), ("n40_m160", 20, False), ("n20_box", 10, True), ("n40_box", 20, True),
         ("droop_np5_box", None, True)]


def _stack(insts):
    return tuple(jnp.asarray(np.stack(x)) for x in zip(*insts))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true", help="tiny repeat counts (a few seconds + compilation)")
    ap.add_argument("--instances", type=int, default=20)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--pin-core", type=int, default=None, help="run pinned to this core (set before JAX starts)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    n_inst, reps, batch = (2, 3, 8) if args.smoke else (args.instances, args.reps, args.batch)
    em = Emitter()
    solvers = {"exact": jax.jit(solve_qp_core), "admm": jax.jit(solve_qp_admm_core)}
    vsolvers = {k: jax.jit(jax.vmap(f)) for k, f in (("exact", solve_qp_core), ("admm", solve_qp_admm_core))}
    for size, Np, box in [SIZES[0], SIZES[-1]] if args.smoke else SIZES:
        rng = np.random.default_rng(args.seed)
        if Np is None:  # the paper's problem
            insts = droop_qps(max(n_inst, batch), args.seed)
        else:
            insts = [mpc_qp(rng, Np=Np, box_only=box) for _ in range(max(n_inst, batch))]
        n, m = insts[0][0].shape[0], insts[0][2].shape[0]
        # single solves
        sols, times, compile_s = {}, {}, {}
        for name, f in solvers.items():
            a0 = tuple(jnp.asarray(x) for x in insts[0])
            t0 = time.perf_counter()
            jax.block_until_ready(f(*a0))
            compile_s[name] = time.perf_counter() - t0
            sols[name], times[name] = [], []
            for inst in insts[:n_inst]:
                a = tuple(jnp.asarray(x) for x in inst)
                times[name].append(1e3 * statistics.median(timeit(f, *a, repeats=reps)))
                sols[name].append(f(*a))
        dz = max(float(jnp.max(jnp.abs(se.z - sa.z))) for se, sa in zip(sols["exact"], sols["admm"]))
        for name in solvers:
            ss = sols[name]
            em.emit(f"qp_single_{size}_{name}", times[name], controller="QP", implementation=f"jax-{name}",
                    unit="ms", n_var=n, m_rows=m, instances=n_inst, reps=reps,
                    kkt_max=max(float(s.kkt_error) for s in ss),
                    iterations_mean=statistics.fmean(int(s.iterations) for s in ss),
                    iterations_max=max(int(s.iterations) for s in ss),
                    n_active_mean=statistics.fmean(int(s.active.sum() + s.active_lo.sum() + s.active_hi.sum())
                                                   for s in ss),
                    all_successful=all(int(s.status) == 0 for s in ss), max_dz=dz,
                    compile_s=round(compile_s[name], 3))
        # vmapped batch
        ab = _stack(insts[:batch])
        bsol, btimes, bcompile = {}, {}, {}
        for name, f in vsolvers.items():
            t0 = time.perf_counter()
            bsol[name] = jax.block_until_ready(f(*ab))
            bcompile[name] = time.perf_counter() - t0
            btimes[name] = [1e3 * t for t in timeit(f, *ab, repeats=max(2, reps // 4))]
        bdz = float(jnp.max(jnp.abs(bsol["exact"].z - bsol["admm"].z)))
        for name in vsolvers:
            s = bsol[name]
            em.emit(f"qp_batch{batch}_{size}_{name}", btimes[name], controller="QP", implementation=f"jax-{name}",
                    unit="ms", n_var=n, m_rows=m, batch=batch, kkt_max=float(jnp.max(s.kkt_error)),
                    iterations_mean=float(jnp.mean(s.iterations)), iterations_max=int(jnp.max(s.iterations)),
                    all_successful=bool(jnp.all(s.status == 0)), max_dz=bdz,
                    per_problem_ms=statistics.median(btimes[name]) / batch, compile_s=round(bcompile[name], 3))


if __name__ == "__main__":
    main()
