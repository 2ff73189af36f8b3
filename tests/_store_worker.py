"""One process of tests/test_program_store.py: run small closed loops with the program store on.

    python tests/_store_worker.py STORE_DIR OUT.npz

Runs an NMPC and an LRMPC closed loop (``lj.simulate``), an LRMPC ``ctrl.solve`` and a two-run NMPC
``lj.monte_carlo`` with ``lrmpc_jax.program_store`` enabled in STORE_DIR, and saves their inputs
and the store's counters to OUT.npz.
"""

import os
import sys

if __name__ == "__main__":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax
import numpy as np

import lrmpc_jax as lj
from lrmpc_jax import program_store

STEPS = 3


def run_all():
    """The calls of the test, as a dict of NumPy arrays."""
    prob = lj.paper_problem()
    out = {}
    for name in ("NMPC", "LRMPC"):
        c = getattr(lj, name)(prob)
        tr = lj.simulate(c, prob.x0, 0.7, 25.0, steps=STEPS, theta_plant=lj.theta_real(prob),
                         light=lj.day_night_light, key=jax.random.PRNGKey(3), noise_std=0.1)
        out[f"{name}_sim_u"] = np.asarray(tr.u)
        out[f"{name}_sim_x"] = np.asarray(tr.x)
    c = lj.LRMPC(prob)
    sol = c.solve(prob.x0, np.full(prob.Np, 0.7), np.full(prob.Np, 25.0))
    out["LRMPC_solve_u"] = np.asarray(sol.u)
    mc = lj.monte_carlo(lj.NMPC(prob), jax.random.PRNGKey(5), n_runs=2, steps=STEPS)
    out["NMPC_mc_u"] = np.asarray(mc.u)
    return out


if __name__ == "__main__":
    program_store.enable(sys.argv[1])
    res = run_all()
    st = program_store.stats()
    res.update({f"stats_{k}": np.asarray(v) for k, v in st.items()})
    np.savez(sys.argv[2], **res)
