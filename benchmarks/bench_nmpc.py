"""NMPC speed: compile times, one solve per sample, a 144-step closed loop (JSON lines).

    python benchmarks/bench_nmpc.py [--repeats N] [--smoke]

Lines (public API only: ``lj.NMPC(prob).solve``, ``lj.simulate``):

  compile_nmpc_solve        trace + lower + XLA compile of ``ctrl.solve`` (s; JAX's compile events of
                            the first call, ``first_call_s`` beside it); target <= 20 s
  compile_nmpc_closed_loop  the same for the 144-step ``lj.simulate`` closed loop; target <= 20 s
  nmpc_solve                one ``ctrl.solve`` (warm=None) on each measured state [y_k, Q_k, S_k] and
                            reference window of the scenario-1 loop (theta_real plant, noise 0.1,
                            key 0); per state the min of 3 calls; median/min/max/mean across the
                            states (ms); target median <= 1 ms
  nmpc_closed_loop_144      the whole ``lj.simulate`` loop, ``--repeats`` calls (s); target <= 0.3 s

``--smoke``: 12 samples, 2 repeats (seconds; the numbers mean nothing).
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from _common import CompileTimer, Emitter, add_smoke, reference_windows, smoke_fields, time_call, timeit

import lrmpc_jax as lj


def main(argv=None):
    ap = add_smoke(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--repeats", type=int, default=20, help="timed closed loops (default 20)")
    a = ap.parse_args(argv)
    steps = 12 if a.smoke else 144
    repeats = 2 if a.smoke else a.repeats
    em = Emitter(common=smoke_fields(a))

    prob = lj.paper_problem()
    ctrl = lj.NMPC(prob)
    ref = lj.case1_references(prob, steps)
    U, Y = reference_windows(ref.u_ref, ref.y_ref, prob.Np, steps)
    kw = dict(steps=steps, theta_plant=lj.theta_real(prob), key=jax.random.PRNGKey(0), noise_std=0.1)

    # compile: one solve, one closed loop (JAX's compile events of the first calls)
    with CompileTimer() as ct:
        first, _ = time_call(ctrl.solve, prob.x0, jnp.asarray(U[0]), jnp.asarray(Y[0]))
    em.emit("compile_nmpc_solve", [ct.seconds], controller="NMPC", implementation="jax", unit="s",
            first_call_s=first, target="<= 20")
    with CompileTimer() as ct:
        first, tr = time_call(lj.simulate, ctrl, prob.x0, ref.u_ref, ref.y_ref, **kw)
    em.emit("compile_nmpc_closed_loop", [ct.seconds], controller="NMPC", implementation="jax", unit="s",
            first_call_s=first, steps=steps, target="<= 20")

    # per-sample solves on the states of a real closed loop
    xs = np.asarray(tr.x_seen)
    per = []
    for k in range(steps):
        args = (jnp.asarray(xs[k]), jnp.asarray(U[k]), jnp.asarray(Y[k]))
        per.append(min(timeit(ctrl.solve, *args, repeats=3, warmup=0)))
    em.emit("nmpc_solve", [1e3 * v for v in per], controller="NMPC", implementation="jax", unit="ms",
            target="median <= 1", warm="none", steps=steps,
            mean_iterations=float(np.mean(np.asarray(tr.info.iterations))))

    ts = timeit(lj.simulate, ctrl, prob.x0, ref.u_ref, ref.y_ref, repeats=repeats, warmup=0, **kw)
    em.emit("nmpc_closed_loop_144", ts, controller="NMPC", implementation="jax", unit="s", steps=steps,
            target="<= 0.3")


if __name__ == "__main__":
    main()
