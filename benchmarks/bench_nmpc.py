"""Issue 2 speed targets: one NMPC solve, a 144-step NMPC closed loop, compile times (JSON lines).

Run: python benchmarks/bench_nmpc.py [--repeats N]
"""

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import lrmpc_jax as lj
from lrmpc_jax.controllers.base import _jit_solve
from lrmpc_jax.simulate import _simulate_jit


def machine():
    return {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
            "backend": jax.default_backend(), "loadavg": list(os.getloadavg())}


def emit(**kw):
    print(json.dumps(kw | {"machine": machine()}), flush=True)


def timed(f, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f())
        ts.append(time.perf_counter() - t0)
    return np.asarray(ts)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=20)
    a = ap.parse_args()
    prob = lj.paper_problem()
    ctrl = lj.NMPC(prob)
    ref = lj.case1_references(prob, 144)
    th = lj.theta_real(prob)
    # compile: one solve, one closed loop
    t0 = time.perf_counter()
    jax.block_until_ready(_jit_solve.lower(ctrl, prob.x0, ref.u_ref[:5], ref.y_ref[:5], None, None).compile())
    emit(name="compile_nmpc_solve", controller="NMPC", implementation="jax", n=1, median=time.perf_counter() - t0, unit="s", target="<= 20")
    key = jax.random.PRNGKey(0)
    args = (ctrl, prob.x0, ref.u_ref, ref.y_ref, th, key, jnp.asarray(0.1))
    t0 = time.perf_counter()
    jax.block_until_ready(_simulate_jit(*args, steps=144, light=None, fallback="nonfinite"))
    emit(name="compile_nmpc_closed_loop", controller="NMPC", implementation="jax", n=1,
         median=time.perf_counter() - t0, unit="s", target="<= 20")
    # per-sample solves on the states of a real closed loop
    tr = _simulate_jit(*args, steps=144, light=None, fallback="nonfinite")
    xs = np.asarray(tr.x[:-1]).copy()
    xs[:, 0] = np.asarray(tr.y)
    idx = np.arange(144)[:, None] + np.arange(5)[None, :]
    U, Y = jnp.asarray(np.asarray(ref.u_ref)[idx]), jnp.asarray(np.asarray(ref.y_ref)[idx])
    xs = jnp.asarray(xs)
    per = []
    for k in range(144):
        per.append(np.min(timed(lambda: _jit_solve(ctrl, xs[k], U[k], Y[k], None, None), 3)))
    per = np.asarray(per)
    emit(name="nmpc_solve", controller="NMPC", implementation="jax", n=int(per.size), median=float(np.median(per)) * 1e3,
         min=float(per.min()) * 1e3, max=float(per.max()) * 1e3, mean=float(per.mean()) * 1e3, unit="ms", target="median <= 1",
         mean_iterations=float(np.mean(np.asarray(tr.info.iterations))))
    ts = timed(lambda: _simulate_jit(*args, steps=144, light=None, fallback="nonfinite"), a.repeats)
    emit(name="nmpc_closed_loop_144", controller="NMPC", implementation="jax", n=a.repeats, median=float(np.median(ts)),
         min=float(ts.min()), max=float(ts.max()), unit="s", target="<= 0.3")


if __name__ == "__main__":
    main()
