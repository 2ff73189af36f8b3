"""One process of a local multi-process JAX run (started by tests/test_distributed.py).

    python tests/_dist_worker.py COORDINATOR NUM_PROCESSES PROCESS_ID OUTDIR [--mc] [--study DIR] [--grad nmpc|lrmpc]

Initialises ``jax.distributed`` on CPU; ``--mc``: a small LRMPC Monte-Carlo study (n_runs
not a multiple of the process count: padded chunks), gathering all and summaries only;
``--study``: the same as a resumable study in DIR; ``--grad``: the tuning gradient of that
controller on a one-state tank (:func:`grad_problem`). Writes what it got to OUTDIR/result_<PROCESS_ID>.npz.
"""

import os
import sys

if __name__ == "__main__":  # a worker: CPU (the tests set it too); imported by the tests for constants only
    os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax

from lrmpc_jax import distributed

N_RUNS, STEPS, CHUNK, N_GRAD = 7, 3, 4, 5


def grad_problem():
    """The gradient test's problem: a first-order tank dx/dt = -a x + b u + c (theta = [a, b]), Np = 4.
    What is tested is how the runs and the gradient are split over the processes, which does not depend
    on the model; the tank's closed-loop gradient compiles in about a third of the time of the paper
    problem's (that compile is paid once in each worker process of the gradient groups)."""
    import jax.numpy as jnp
    import numpy as np

    import lrmpc_jax as lj

    def rhs(x, u, w, theta):
        return jnp.stack([-theta[0] * x[0] + theta[1] * u + w[0]])

    def references(prob, steps):
        n = steps + prob.Np
        return jnp.full(n, 1.0), 0.5 + 0.1 * jnp.sin(0.3 * jnp.arange(n))

    tank = lj.Model(rhs=rhs, output=lambda x: x[0], nx=1, nw=1, ntheta=2, state_names=("h",), theta_names=("a", "b"),
                    w_names=("q_in",), theta_increases_output=(-1, 1), name="tank")
    return lj.make_problem(model=tank, Np=4, Ts=0.5, Td=0.05, V=0.1 * np.eye(4), W=np.eye(4), u_min=0.0, u_max=2.0,
                           theta_nom=np.array([1.0, 0.5]), dtheta_max=np.array([0.2, 0.1]), w=np.array([0.1]),
                           x0=np.array([0.3]), references=references)


def grad_controller(name, prob):
    import lrmpc_jax as lj

    return {"nmpc": lj.NMPC, "lrmpc": lj.LRMPC}[name](prob)


def main(argv):
    coord, n, i, outdir = argv[0], int(argv[1]), int(argv[2]), argv[3]
    distributed.initialize(coord, n, i, initialization_timeout=60, heartbeat_timeout_seconds=20)
    print(f"process {i}: initialized jax.distributed", flush=True)
    import numpy as np

    import lrmpc_jax as lj
    from lrmpc_jax.tuning import make_objective, params_from_weights

    assert jax.process_count() == n and jax.process_index() == i
    assert len(jax.devices()) == n * len(jax.local_devices())
    prob = lj.paper_problem()
    ctrl = lj.LRMPC(prob)
    key = jax.random.PRNGKey(11)
    res = {"n_devices": np.array(len(jax.devices())), "main": np.array(distributed.is_main_process())}
    if "--mc" in argv:
        mc = lj.monte_carlo(ctrl, key, n_runs=N_RUNS, steps=STEPS, chunk_size=CHUNK)
        res.update(x=np.asarray(mc.x), u=np.asarray(mc.u), mean_error=np.asarray(mc.mean_error),
                   failures=np.asarray(mc.failures), status=np.asarray(mc.info.status))
        mcs = lj.monte_carlo(ctrl, key, n_runs=N_RUNS, steps=STEPS, chunk_size=CHUNK, gather="summary")
        assert mcs.x is None and mcs.info is None
        res.update(rms_summary=np.asarray(mcs.rms_error), theta_summary=np.asarray(mcs.theta))
    if "--study" in argv:
        d = argv[argv.index("--study") + 1]
        st = lj.monte_carlo(ctrl, key, n_runs=N_RUNS, steps=STEPS, chunk_size=CHUNK, out=d, progress=False)
        res.update(x_study=np.asarray(st.x))
    if "--grad" in argv:
        gprob = grad_problem()
        gctrl = grad_controller(argv[argv.index("--grad") + 1], gprob)
        _, vg = make_objective(gctrl, key, n_runs=N_GRAD, steps=STEPS)
        val, g = vg(params_from_weights(gprob.V, gprob.W))
        res.update(loss=np.asarray(val), grad_V=np.asarray(g["V"]), grad_W=np.asarray(g["W"]))
    tmp = os.path.join(outdir, f".result_{i}.npz")
    np.savez(tmp, **res)
    os.replace(tmp, os.path.join(outdir, f"result_{i}.npz"))
    print(f"process {i}/{n} done", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
