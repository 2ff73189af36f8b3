"""lj.monte_carlo: equals a loop of lj.simulate on the same draws; paired draws; sharding."""

import importlib
import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax.montecarlo import draw_parameters, noise_keys

STEPS = 8


@pytest.fixture(scope="module")
def setup():
    prob = lj.paper_problem()
    ref = lj.case1_references(prob, STEPS)
    return prob, ref, {"NMPC": lj.NMPC(prob), "LRMPC": lj.LRMPC(prob)}


@pytest.fixture(scope="module")
def mc_pair(setup):
    prob, ref, ctrls = setup
    key = jax.random.PRNGKey(3)
    return key, lj.monte_carlo(ctrls, key, n_runs=3, steps=STEPS, u_ref=ref.u_ref, y_ref=ref.y_ref)


def test_equals_python_loop_of_simulate(setup, mc_pair):
    prob, ref, ctrls = setup
    key, res = mc_pair
    thetas = draw_parameters(prob, key, 3, 0.3)
    keys = noise_keys(key, 3)
    for name, ctrl in ctrls.items():
        mc = res[name]
        for i in range(3):
            tr = lj.simulate(ctrl, prob.x0, ref.u_ref, ref.y_ref, steps=STEPS, theta_plant=thetas[i], key=keys[i])
            np.testing.assert_allclose(mc.x[i], tr.x, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(mc.u[i], tr.u, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(mc.error[i], tr.error, rtol=1e-10, atol=1e-10)
            assert mc.mean_error[i] == pytest.approx(float(np.mean(tr.error)), rel=1e-10, abs=1e-12)


def test_draws_are_paired_uniform_and_within_spread(setup, mc_pair):
    prob, _, _ = setup
    key, res = mc_pair
    np.testing.assert_array_equal(res["NMPC"].theta, res["LRMPC"].theta)
    big = np.asarray(draw_parameters(prob, key, 4000, 0.3)) / np.asarray(prob.theta_nom)
    assert big.min() >= 0.7 and big.max() <= 1.3
    # uniform on [0.7, 1.3]: mean 1, variance 0.6^2/12
    np.testing.assert_allclose(big.mean(0), 1.0, atol=0.01)
    np.testing.assert_allclose(big.var(0), 0.36 / 12, rtol=0.08)
    # parameters drawn independently
    assert np.abs(np.corrcoef(big.T) - np.eye(6)).max() < 0.06


def test_summaries_and_failure_counts(mc_pair):
    _, res = mc_pair
    mc = res["LRMPC"]
    e = np.asarray(mc.error)
    np.testing.assert_allclose(mc.rms_error, np.sqrt((e ** 2).mean(1)), rtol=1e-12)
    np.testing.assert_allclose(mc.max_abs_error, np.abs(e).max(1), rtol=1e-12)
    np.testing.assert_array_equal(mc.failures, (~np.asarray(mc.info.converged)).sum(1))
    s = lj.summarize(mc)
    assert s["total_solves"] == 3 * STEPS
    assert s["std_of_mean_error"] == pytest.approx(float(np.std(np.asarray(mc.mean_error), ddof=1)))


def test_explicit_thetas_and_chunking(setup):
    prob, ref, ctrls = setup
    th = np.stack([np.asarray(lj.theta_real(prob)), np.asarray(prob.theta_nom), np.asarray(lj.theta_mirror(prob))])
    key = jax.random.PRNGKey(0)
    a = lj.monte_carlo(ctrls["NMPC"], key, thetas=th, steps=STEPS, u_ref=ref.u_ref, y_ref=ref.y_ref)
    b = lj.monte_carlo(ctrls["NMPC"], key, thetas=th, steps=STEPS, u_ref=ref.u_ref, y_ref=ref.y_ref, chunk_size=2)
    np.testing.assert_allclose(a.x, b.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(a.theta, th)
    # chunk_size="auto" (the default) splits studies above AUTO_CHUNK runs; same results
    mc_mod = importlib.import_module("lrmpc_jax.montecarlo")
    old = mc_mod.AUTO_CHUNK
    try:
        mc_mod.AUTO_CHUNK = 2
        c = lj.monte_carlo(ctrls["NMPC"], key, thetas=th, steps=STEPS, u_ref=ref.u_ref, y_ref=ref.y_ref)
    finally:
        mc_mod.AUTO_CHUNK = old
    np.testing.assert_allclose(a.x, c.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(a.failures), np.asarray(c.failures))


def test_integral_action_equals_simulate(setup):
    """integral_gain passes through: each run equals lj.simulate with the same gain (1e-10), and
    the action changes the runs (it is not silently dropped)."""
    prob, ref, ctrls = setup
    key = jax.random.PRNGKey(3)
    thetas = draw_parameters(prob, key, 3, 0.3)
    keys = noise_keys(key, 3)
    mc = lj.monte_carlo(ctrls["NMPC"], key, n_runs=3, steps=STEPS, u_ref=ref.u_ref, y_ref=ref.y_ref,
                        integral_gain=50.0)
    plain = lj.monte_carlo(ctrls["NMPC"], key, n_runs=3, steps=STEPS, u_ref=ref.u_ref, y_ref=ref.y_ref)
    for i in range(3):
        tr = lj.simulate(ctrls["NMPC"], prob.x0, ref.u_ref, ref.y_ref, steps=STEPS, theta_plant=thetas[i],
                         key=keys[i], integral_gain=50.0)
        np.testing.assert_allclose(mc.u[i], tr.u, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(mc.y_ref_shift[i], tr.y_ref_shift, rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(np.asarray(mc.u) - np.asarray(plain.u))) > 1e-6
    with pytest.raises(ValueError, match="integral_gain"):
        lj.monte_carlo(ctrls["NMPC"], key, n_runs=2, steps=2, integral_gain=-1.0)


def test_bad_input(setup):
    prob, ref, ctrls = setup
    c = ctrls["NMPC"]
    k = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="thetas"):
        lj.monte_carlo(c, k, thetas=np.ones((2, 5)), steps=2)
    with pytest.raises(ValueError, match="n_runs"):
        lj.monte_carlo(c, k, n_runs=0, steps=2)
    with pytest.raises(ValueError, match="spread"):
        lj.monte_carlo(c, k, n_runs=2, spread=1.5, steps=2)
    with pytest.raises(ValueError, match="steps"):
        lj.monte_carlo(c, k, n_runs=2, steps=0)
    with pytest.raises(ValueError, match="u_ref"):
        lj.monte_carlo(c, k, n_runs=2, steps=2, u_ref=0.7)
    for bad in ("big", 0, 1.5):
        with pytest.raises(ValueError, match="chunk_size"):
            lj.monte_carlo(c, k, n_runs=2, steps=2, chunk_size=bad)


SHARD_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    import lrmpc_jax as lj
    assert len(jax.devices()) == 4, jax.devices()
    prob = lj.paper_problem()
    mc = lj.monte_carlo(lj.LRMPC(prob), jax.random.PRNGKey(5), n_runs=6, steps=4)
    shard = mc.x.sharding
    print(json.dumps({"x": np.asarray(mc.x).tolist(), "u": np.asarray(mc.u).tolist(),
                      "n_devices": len(jax.devices()), "sharded": len(shard.device_set)}))
    """
)


@pytest.mark.slow
def test_sharded_over_4_host_devices_equals_single_device():
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip(),
               JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["n_devices"] == 4 and res["sharded"] == 4
    prob = lj.paper_problem()
    mc = lj.monte_carlo(lj.LRMPC(prob), jax.random.PRNGKey(5), n_runs=6, steps=4)
    np.testing.assert_allclose(np.asarray(res["x"]), mc.x, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(np.asarray(res["u"]), mc.u, rtol=1e-10, atol=1e-10)
