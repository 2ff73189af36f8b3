"""Multi-process JAX (jax.distributed, gloo on CPU): monte_carlo on 3 local processes and the
tuning gradient on 2 (one CPU device each, runs not a multiple of the process count) equal the
one-process results of this test process."""

import os
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax import distributed
from lrmpc_jax.tuning import make_objective, params_from_weights

HERE = os.path.dirname(os.path.abspath(__file__))
WORKER = os.path.join(HERE, "_dist_worker.py")
sys.path.insert(0, HERE)
import _dist_worker as W

TIMEOUT_S = 300  # a whole group, compilation included (the machine may be shared)
GRAD_CTRL = "nmpc"  # the gradient test's controller, on W.grad_problem() (LRMPC's gradient compiles longer)
GRAD_SIZES = (2,)  # process counts of the gradient groups
# process counts of the Monte-Carlo groups: 3 (7 runs over 3 devices: uneven shares and padding). A
# second group of 2 processes ran the same code on a split of the same kind (7 runs over 2, padded to
# 8), each process compiling the LRMPC's batch programs (~12 CPU-s for the group); two processes stay
# checked by the gradient group
MC_SIZES = (3,)


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _start_group(n, outdir, extra=()):
    port = _free_port()
    # one CPU device per process (no device-count flag); the suite's compile flags (conftest) stay
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f)
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags, PYTHONUNBUFFERED="1")
    env.pop("LRMPC_COORDINATOR", None)
    procs = []
    for i in range(n):
        log = open(os.path.join(outdir, f"log_{i}.txt"), "w")
        procs.append((subprocess.Popen([sys.executable, WORKER, f"localhost:{port}", str(n), str(i), outdir, *extra],
                                       env=env, stdout=log, stderr=subprocess.STDOUT), log))
    return procs


def _wait_group(procs, outdir, deadline):
    """Wait for every process (kill all on timeout/failure); the results, or skip when the
    platform cannot run jax.distributed."""
    try:
        for p, _ in procs:
            p.wait(timeout=max(1.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        pytest.fail(f"multi-process group timed out; logs in {outdir}:\n" + _logs(procs, outdir))
    finally:
        for p, log in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=30)
            log.close()
    codes = [p.returncode for p, _ in procs]
    if any(codes):
        text = _logs(procs, outdir)
        if text.count("initialized jax.distributed") < len(procs):  # failed inside jax.distributed.initialize
            pytest.skip(f"jax.distributed unusable on this platform (exit codes {codes}):\n{text[-2000:]}")
        pytest.fail(f"exit codes {codes}:\n{text}")
    return [dict(np.load(os.path.join(outdir, f"result_{i}.npz"))) for i in range(len(procs))]


def _logs(procs, outdir):
    out = []
    for i in range(len(procs)):
        with open(os.path.join(outdir, f"log_{i}.txt")) as f:
            out.append(f"--- process {i} ---\n" + "\n".join(f.read().splitlines()[-30:]))
    return "\n".join(out)


def _skip_if_unusable():
    if not hasattr(jax, "distributed") or not hasattr(jax, "make_array_from_callback"):
        pytest.skip("this JAX has no jax.distributed / make_array_from_callback")


def _run_groups(tmp_path_factory, flags, reference, sizes):
    """Start a group of processes per entry of ``sizes``, compute the one-process reference meanwhile, collect."""
    _skip_if_unusable()
    dirs = {n: tmp_path_factory.mktemp(f"dist{n}") for n in sizes}
    started = {}
    try:
        for n in sizes:
            started[n] = _start_group(n, str(dirs[n]), flags(n))
        ref = reference()
        deadline = time.monotonic() + TIMEOUT_S
        res = {n: _wait_group(started[n], str(dirs[n]), deadline) for n in sizes}
    finally:
        for procs in started.values():
            for p, _ in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait(timeout=30)
    return ref, res


@pytest.fixture(scope="module")
def groups(tmp_path_factory):
    """monte_carlo on 3 processes (which also run a study in a shared folder)."""
    study = tmp_path_factory.mktemp("dist_study") / "s"
    ref, res = _run_groups(tmp_path_factory, lambda n: ("--mc", "--study", str(study)), _reference_mc, sizes=MC_SIZES)
    return ref, res, study


@pytest.fixture(scope="module")
def grad_groups(tmp_path_factory):
    """The tuning gradient on 2 processes (5 runs padded to 6: a weight-0 copy). The sum over the
    processes is one collective whatever their number; the 3-process case of the split and the
    padding is the Monte-Carlo's (``groups``), so a second gradient group of 3 processes (each
    compiling the closed-loop gradient, ~18 CPU-s) is not run."""
    return _run_groups(tmp_path_factory, lambda n: ("--grad", GRAD_CTRL), _reference_grad, sizes=GRAD_SIZES)


def _reference_mc():
    ctrl = lj.LRMPC(lj.paper_problem())
    mc = lj.monte_carlo(ctrl, jax.random.PRNGKey(11), n_runs=W.N_RUNS, steps=W.STEPS, chunk_size=W.CHUNK)
    return {"x": np.asarray(mc.x), "u": np.asarray(mc.u), "mean_error": np.asarray(mc.mean_error),
            "rms": np.asarray(mc.rms_error), "theta": np.asarray(mc.theta), "failures": np.asarray(mc.failures),
            "status": np.asarray(mc.info.status)}


def _reference_grad():
    prob = W.grad_problem()
    _, vg = make_objective(W.grad_controller(GRAD_CTRL, prob), jax.random.PRNGKey(11), n_runs=W.N_GRAD,
                           steps=W.STEPS)
    val, g = vg(params_from_weights(prob.V, prob.W))
    return {"loss": float(val), "grad_V": np.asarray(g["V"]), "grad_W": np.asarray(g["W"])}


def _maxdiff(a, b):
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


@pytest.mark.parametrize("n", MC_SIZES)
def test_monte_carlo_on_n_processes_equals_one_process(groups, n):
    ref, res, _ = groups
    for i, r in enumerate(res[n]):
        assert int(r["n_devices"]) == n and bool(r["main"]) == (i == 0)
        assert r["x"].shape == ref["x"].shape  # the whole study on every process, padding removed
        d = {k: _maxdiff(r[k], ref[k]) for k in ("x", "u", "mean_error")}
        print(f"{n} processes, process {i}: max |diff| vs one process {d}")
        for k, v in d.items():
            assert v <= 1e-12 * max(1.0, float(np.abs(ref[k]).max())), (k, v)
        np.testing.assert_array_equal(r["failures"], ref["failures"])
        np.testing.assert_array_equal(r["status"], ref["status"])
        # gather="summary": the per-run summaries only
        assert _maxdiff(r["rms_summary"], ref["rms"]) <= 1e-12
        np.testing.assert_array_equal(r["theta_summary"], ref["theta"])
    # every process holds the same numbers
    for r in res[n][1:]:
        np.testing.assert_array_equal(r["x"], res[n][0]["x"])


@pytest.mark.slow
@pytest.mark.parametrize("n", GRAD_SIZES)
def test_tuning_gradient_over_all_processes(grad_groups, n):
    """The loss and gradient are over all runs of all processes (5 runs, padded to 6 on 2 devices with a
    weight-0 copy): equal to the one-process gradient, on every process (the NMPC on a one-state tank:
    a gradient through the closed loop compiles in each process, the tank's in a few seconds)."""
    ref, res = grad_groups
    assert min(np.abs(ref["grad_V"]).max(), np.abs(ref["grad_W"]).max()) > 0  # a gradient that is there to compare
    for r in res[n]:
        assert abs(float(r["loss"]) - ref["loss"]) <= 1e-12 * abs(ref["loss"])
        for k in ("grad_V", "grad_W"):
            print(f"{n} processes: max |{k} diff| vs one process {_maxdiff(r[k], ref[k]):.3g}")
            assert _maxdiff(r[k], ref[k]) <= 1e-10 * np.abs(ref[k]).max(), (k, _maxdiff(r[k], ref[k]))


def test_study_written_by_process_0_equals_one_process(groups):
    ref, res, study = groups
    for r in res[MC_SIZES[0]]:
        assert _maxdiff(r["x_study"], ref["x"]) <= 1e-12 * np.abs(ref["x"]).max()
    assert sorted(os.listdir(study)) == ["chunk_000000.npz", "chunk_000001.npz", "manifest.json", "study_log.jsonl"]
    # the files are the same study a one-process run would resume
    mc = lj.monte_carlo(lj.LRMPC(lj.paper_problem()), jax.random.PRNGKey(11), n_runs=W.N_RUNS, steps=W.STEPS,
                        chunk_size=W.CHUNK, out=str(study), resume=True, progress=False)
    np.testing.assert_array_equal(np.asarray(mc.x), res[MC_SIZES[0]][0]["x_study"])


def test_initialize_arguments(monkeypatch):
    """Single process: no arguments and no environment is a no-op; malformed ones are ValueErrors naming them."""
    for v in (distributed.ENV_COORDINATOR, distributed.ENV_NUM_PROCESSES, distributed.ENV_PROCESS_ID):
        monkeypatch.delenv(v, raising=False)
    assert distributed.initialize() is False
    assert distributed.initialize(num_processes=1) is False
    assert distributed.is_main_process() and not distributed.is_multiprocess()
    with pytest.raises(ValueError, match="num_processes"):
        distributed.initialize("localhost:1234", "two", 0)
    monkeypatch.setenv(distributed.ENV_NUM_PROCESSES, "x")
    with pytest.raises(ValueError, match="LRMPC_NUM_PROCESSES"):
        distributed.initialize()
    monkeypatch.setenv(distributed.ENV_NUM_PROCESSES, "2")
    with pytest.raises(ValueError, match="process_id"):
        distributed.initialize()  # coordinator and process id missing
    with pytest.raises(ValueError, match="process_id"):
        distributed.initialize("localhost:1234", 2, 2)
    with pytest.raises(ValueError, match="coordinator"):
        distributed.initialize("localhost", 2, 0)
    with pytest.raises(ValueError, match="gather"):
        lj.monte_carlo(lj.NMPC(lj.paper_problem()), jax.random.PRNGKey(0), n_runs=2, steps=2, gather="some")


def test_gather_and_shard_one_process():
    x = np.arange(12.0).reshape(6, 2)
    a = distributed.shard_batch(x)
    np.testing.assert_array_equal(distributed.gather({"a": a})["a"], x)
    assert distributed.global_mesh().devices.size == len(jax.devices())
