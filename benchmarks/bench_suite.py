"""The benchmark suite: every controller, JAX against the scipy baseline in the same run.

    python benchmarks/bench_suite.py [--quick | --smoke] [--out FILE.jsonl] [--md FILE.md] [--only NAME[,NAME..]]

One JSON line per measurement on stdout, a progress bar on stderr. NAME is a
benchmark (per_sample, closed_loop, monte_carlo, scaling_np, scaling_ntheta,
scaling_mc) and/or a controller (NMPC, RNMPC, LRMPC). A thin wrapper around
:mod:`lrmpc_jax.app.bench` (also ``lrmpc bench``); see benchmarks/README.md.
``--smoke``: every benchmark at tiny sizes, NMPC and LRMPC (checks that it runs).
"""

import sys

from lrmpc_jax.app.bench import main

if __name__ == "__main__":
    sys.exit(main())
