"""Issue 7: time and memory of one gradient of the closed-loop objective vs the forward pass (JSON lines).

Run: python benchmarks/bench_tuning.py [--runs 100] [--steps 144]
"""

import argparse
import json
import os
import platform
import resource
import time

import jax
import numpy as np

import lrmpc_jax as lj
from lrmpc_jax.tuning import make_objective, params_from_weights


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--steps", type=int, default=144)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--controller", default="LRMPC", choices=("LRMPC", "NMPC"))
    a = ap.parse_args()
    prob = lj.paper_problem()
    ctrl = lj.LRMPC(prob) if a.controller == "LRMPC" else lj.NMPC(prob)
    loss, vg = make_objective(ctrl, jax.random.PRNGKey(0), n_runs=a.runs, steps=a.steps)
    p = params_from_weights(prob.V, prob.W)
    machine = {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
               "loadavg": list(os.getloadavg())}
    out = {}
    for name, f in (("forward", loss), ("value_and_grad", vg)):
        t0 = time.perf_counter()
        jax.block_until_ready(f(p))
        first = time.perf_counter() - t0
        ts = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(p))
            ts.append(time.perf_counter() - t0)
        out[name] = float(np.median(ts))
        print(json.dumps({"name": f"tuning_{name}", "controller": a.controller, "implementation": "jax",
                          "n": a.repeats, "n_runs": a.runs, "steps": a.steps, "median": out[name], "min": min(ts),
                          "max": max(ts), "unit": "s", "first_call_s": first,
                          "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "machine": machine}),
              flush=True)
    print(json.dumps({"name": "tuning_grad_over_forward", "controller": a.controller, "n_runs": a.runs,
                      "median": out["value_and_grad"] / out["forward"], "unit": "x", "target": 10.0,
                      "meets_target": out["value_and_grad"] / out["forward"] <= 10.0, "machine": machine}), flush=True)


if __name__ == "__main__":
    main()
