"""A resumable study in a child process, slowed down so that tests/test_study.py can SIGKILL it mid-run.

    python tests/_study_worker.py DIR DELAY_S [--resume]

Runs ``lj.monte_carlo(LRMPC, ..., out=DIR)`` with the settings of tests/test_study.py; after each chunk
file and its log line are written it sleeps DELAY_S (a stand-in for a long chunk) and prints the chunk's file name.
"""

import os
import sys
import time

if __name__ == "__main__":  # a worker: CPU (the tests set it too); imported by the tests for constants only
    os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax

import lrmpc_jax as lj
from lrmpc_jax import study

N_RUNS, STEPS, CHUNK, SEED = 7, 6, 2, 21


def main(argv):
    out, delay = argv[0], float(argv[1])
    log = study._log

    def slow_log(out, rec):
        log(out, rec)
        if rec.get("event") == "chunk":
            print(f"chunk {rec['index']} written", flush=True)
            time.sleep(delay)

    study._log = slow_log
    lj.monte_carlo(lj.LRMPC(lj.paper_problem()), jax.random.PRNGKey(SEED), n_runs=N_RUNS, steps=STEPS,
                   chunk_size=CHUNK, out=out, resume="--resume" in argv, progress=False)
    print("done", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
