"""The benchmark suite: every controller, JAX against the scipy baseline in the same run.

    python benchmarks/bench_suite.py [--quick] [--out FILE.jsonl] [--md FILE.md] [--only NAME[,NAME..]]

One JSON line per measurement on stdout, a progress bar on stderr. NAME is a
benchmark (per_sample, closed_loop, monte_carlo, scaling_np, scaling_ntheta,
scaling_mc) and/or a controller (NMPC, RNMPC, LRMPC). A thin wrapper around
:mod:`lrmpc_jax.bench` (also ``lrmpc bench``); see benchmarks/README.md.
"""

import sys

from lrmpc_jax.bench import main

if __name__ == "__main__":
    sys.exit(main())
