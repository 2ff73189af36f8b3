"""Scaling of LRMPC Monte-Carlo studies: one JSON line per measurement on stdout.

    python benchmarks/bench_scale.py [--steps 144] [--budget-s 120] [--processes] [--runs-mp 1000] [--smoke]

Measurements (LRMPC on the paper's problem, on whatever devices JAX sees)
  scale_batch        one ``lj.monte_carlo(..., chunk_size=None)`` call of B runs (B = 10, 100,
                     1000, 1e4, 1e5): wall time after compilation (``unit: s``), ``runs_per_s``,
                     ``result_bytes_per_run`` (the MonteCarloResult's arrays / B), the process's
                     peak RSS so far and the compile time. A size whose predicted time (from the
                     last measured runs/s) exceeds ``--budget-s`` is not run: a ``scale_batch_skipped``
                     line says so, with the prediction.
  scale_processes    with ``--processes``: ``--runs-mp`` runs (default 1000) on 1 process and on 2
                     processes (``jax.distributed`` on localhost, gloo, one CPU device each): wall
                     time of the study (second call, after compilation) and each process's peak RSS.
                     On a 2-core machine the two processes share the cores with XLA's own threads, so
                     this measures the overhead of the distribution more than a speed-up.

``--smoke``: 4 samples, batches 10 and 20 (the process comparison only with ``--processes``: the
multi-process path is tested in tests/test_distributed.py); seconds, the numbers mean nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _worker(argv):
    """``--worker COORD N I RUNS STEPS``: one process of the process comparison (prints one JSON line)."""
    coord, n, i, runs, steps = argv[0], int(argv[1]), int(argv[2]), int(argv[3]), int(argv[4])
    from lrmpc_jax import distributed

    if n > 1:
        distributed.initialize(coord, n, i, initialization_timeout=120)
    import jax

    import lrmpc_jax as lj
    from lrmpc_jax.app.report import peak_rss_mb

    ctrl = lj.LRMPC(lj.paper_problem())
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    mc = lj.monte_carlo(ctrl, key, n_runs=runs, steps=steps)
    jax.block_until_ready(mc)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    mc = lj.monte_carlo(ctrl, key, n_runs=runs, steps=steps)
    jax.block_until_ready(mc)
    wall = time.perf_counter() - t0
    print(json.dumps({"process": i, "processes": n, "devices": len(jax.devices()), "first_call_s": first,
                      "wall_s": wall, "peak_rss_mb": peak_rss_mb(),
                      "mean_of_mean_error": float(lj.summarize(mc)["mean_of_mean_error"])}), flush=True)


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _group(n, runs, steps, timeout):
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="")
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, os.path.abspath(__file__), "--worker", f"localhost:{port}", str(n),
                               str(i), str(runs), str(steps)], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(n)]
    try:
        outs = [p.communicate(timeout=timeout) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    recs = []
    for p, (o, e) in zip(procs, outs):
        if p.returncode:
            raise RuntimeError(f"worker failed ({p.returncode}): {e[-2000:]}")
        recs.append(json.loads(o.strip().splitlines()[-1]))
    return recs


def main():
    if "--worker" in sys.argv:
        return _worker(sys.argv[sys.argv.index("--worker") + 1:])
    sys.path.insert(0, HERE)
    from _common import Emitter, add_smoke, peak_rss_mb, smoke_fields

    ap = add_smoke(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--steps", type=int, default=144, help="samples per run (default 144, one paper day)")
    ap.add_argument("--budget-s", type=float, default=120.0, help="skip batch sizes predicted to take longer")
    ap.add_argument("--sizes", default="10,100,1000,10000,100000", help="comma list of batch sizes")
    ap.add_argument("--processes", action="store_true", help="also 1 vs 2 processes (jax.distributed, localhost)")
    ap.add_argument("--runs-mp", type=int, default=1000, help="runs of the process comparison (default 1000)")
    args = ap.parse_args()
    em = Emitter(common=smoke_fields(args))
    steps = 4 if args.smoke else args.steps
    sizes = [10, 20] if args.smoke else [int(s) for s in args.sizes.split(",")]

    import jax

    import lrmpc_jax as lj

    ctrl = lj.LRMPC(lj.paper_problem())
    key = jax.random.PRNGKey(0)
    rate = None
    for b in sizes:
        if rate is not None and b / rate > args.budget_s:
            em.record("scale_batch_skipped", controller="LRMPC", implementation="jax", n=b, steps=steps,
                      predicted_s=b / rate, budget_s=args.budget_s,
                      reason=f"predicted {b / rate:.0f} s from the last measured {rate:.1f} runs/s > budget")
            continue
        t0 = time.perf_counter()
        mc = jax.block_until_ready(lj.monte_carlo(ctrl, key, n_runs=b, steps=steps, chunk_size=None))
        first = time.perf_counter() - t0
        nbytes = sum(int(getattr(a, "nbytes", 0)) for a in jax.tree_util.tree_leaves(mc))
        del mc
        t0 = time.perf_counter()
        jax.block_until_ready(lj.monte_carlo(ctrl, key, n_runs=b, steps=steps, chunk_size=None))
        wall = time.perf_counter() - t0
        rate = b / wall
        em.emit("scale_batch", [wall], controller="LRMPC", implementation="jax", unit="s", batch=b, steps=steps,
                devices=len(jax.devices()), runs_per_s=rate, us_per_run_step=1e6 * wall / (b * steps),
                result_bytes_per_run=nbytes / b, peak_rss_mb=peak_rss_mb(), first_call_s=first,
                compile_s_est=max(0.0, first - wall))
    if args.processes:
        runs = 20 if args.smoke else args.runs_mp
        for n in (1, 2):
            recs = _group(n, runs, steps, timeout=600)
            em.emit("scale_processes", [max(r["wall_s"] for r in recs)], controller="LRMPC", implementation="jax",
                    unit="s", processes=n, runs=runs, steps=steps, devices=recs[0]["devices"],
                    runs_per_s=runs / max(r["wall_s"] for r in recs),
                    first_call_s=max(r["first_call_s"] for r in recs),
                    peak_rss_mb_per_process=[r["peak_rss_mb"] for r in recs],
                    mean_of_mean_error=recs[0]["mean_of_mean_error"])


if __name__ == "__main__":
    main()
