"""lj.simulate_batch: different closed loops in one program equal lj.simulate run by run and
lj.monte_carlo on the same draws; chunks compile once; bad runs are refused by name.

The references are independent code paths: the unbatched ``lj.simulate`` of each run (its own
compiled program) and ``lj.monte_carlo`` (vmapped over the plant draws only).
"""

import jax
import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax.app.compile_stats import CompileStats
from lrmpc_jax.montecarlo import draw_parameters, noise_keys

STEPS = 6


@pytest.fixture(scope="module")
def setup(prob):
    ref = lj.case1_references(prob, STEPS)
    _, D_e = lj.equilibrium(prob, 25.0)
    theta_real = lj.theta_real(prob)
    key = jax.random.PRNGKey(7)
    singles = [  # every per-run key different from one run to the next
        dict(u_ref=ref.u_ref, y_ref=ref.y_ref, theta_plant=theta_real, key=jax.random.fold_in(key, 1),
             light=lj.DayNightLight(amplitude=0.0)),
        dict(u_ref=D_e, y_ref=25.0, key=jax.random.fold_in(key, 2), light=lj.day_night_light, noise_std=0.05,
             integral_gain=10.0, x0=np.asarray(prob.x0) * np.array([1.1, 0.9, 1.0])),
        dict(u_ref=D_e, y_ref=24.0, key=jax.random.fold_in(key, 3), light=lj.DayNightLight(amplitude=150.0),
             noise_std=0.0),
    ]
    return prob, ref, singles, key


def test_each_run_equals_simulate_and_the_draws_equal_monte_carlo(setup, ctrl):
    prob, ref, singles, key = setup
    thetas, keys = draw_parameters(prob, key, 3, 0.3), noise_keys(key, 3)
    draws = [dict(u_ref=ref.u_ref, y_ref=ref.y_ref, theta_plant=t, key=k, light=lj.DayNightLight(amplitude=0.0))
             for t, k in zip(np.asarray(thetas), np.asarray(keys), strict=True)]
    res = lj.simulate_batch(ctrl, singles + draws, steps=STEPS)
    assert res.x.shape == (6, STEPS + 1, 3) and res.mean_error.shape == (6,)
    moved = 0.0
    for i, run in enumerate(singles):
        kw = {k: v for k, v in run.items() if k not in ("x0", "u_ref", "y_ref")}
        tr = lj.simulate(ctrl, run.get("x0", prob.x0), run["u_ref"], run["y_ref"], steps=STEPS, **kw)
        np.testing.assert_allclose(res.x[i], tr.x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(res.u[i], tr.u, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(res.y[i], tr.y, rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(res.info.converged[i], tr.info.converged)
        moved = max(moved, float(np.abs(np.asarray(res.u[i]) - np.asarray(res.u[0])).max()))
    assert moved > 1e-3  # the runs are different closed loops, not copies of one
    mc = lj.monte_carlo(ctrl, key, n_runs=3, steps=STEPS, u_ref=ref.u_ref, y_ref=ref.y_ref)
    tail = jax.tree_util.tree_map(lambda a: a[len(singles):], res)
    np.testing.assert_allclose(tail.theta, mc.theta, rtol=0, atol=0)
    np.testing.assert_allclose(tail.x, mc.x, rtol=1e-10, atol=1e-12)
    a, b = lj.summarize(tail), lj.summarize(mc)
    for k in ("mean_of_mean_error", "std_of_mean_error", "mean_rms_error", "max_abs_error"):
        np.testing.assert_allclose(a[k], b[k], rtol=1e-9, err_msg=k)
    assert a["total_solves"] == b["total_solves"] == 3 * STEPS


def test_chunks_compile_once_and_equal_one_call(setup, ctrl):
    prob, ref, singles, key = setup
    stats = CompileStats.start()
    name = "jit(_run_scenarios)"
    n0 = stats.by_function[name][0]
    whole = lj.simulate_batch(ctrl, singles, steps=STEPS, chunk_size=None)
    chunked = lj.simulate_batch(ctrl, singles, steps=STEPS, chunk_size=2)  # 2 + 1 (padded to 2) runs
    np.testing.assert_allclose(chunked.x, whole.x, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(chunked.failures, whole.failures)
    assert chunked.x.shape[0] == 3
    # at most one program per batch shape (3 runs, 2 runs); the padded last chunk reuses the 2-run one.
    # (The 3-run program may already exist from the test above: then only the 2-run one is new.)
    assert 1 <= stats.by_function[name][0] - n0 <= 2
    n1 = stats.by_function[name][0]
    lj.simulate_batch(ctrl, [dict(singles[1], integral_gain=3.0), singles[0]], steps=STEPS)  # new numbers only
    assert stats.by_function[name][0] == n1


@pytest.mark.parametrize("runs,match", [
    ([], "non-empty list"),
    ({"u_ref": 0.7, "y_ref": 25.0}, "non-empty list"),
    ([dict(u_ref=0.7, y_ref=25.0, theta=1.0)], r"runs\[0\].*unknown key"),
    ([dict(u_ref=0.7)], r"runs\[0\].*'u_ref' and 'y_ref'"),
    ([dict(u_ref=0.7, y_ref=25.0), dict(u_ref=0.7, y_ref=25.0, x0=[1.0, 2.0])], r"runs\[1\]\['x0'\]"),
    ([dict(u_ref=np.ones(3), y_ref=25.0)], r"runs\[0\]\['u_ref'\].*shape"),
    ([dict(u_ref=0.7, y_ref=25.0, noise_std=-1.0)], r"runs\[0\]\['noise_std'\]"),
    ([dict(u_ref=0.7, y_ref=25.0, integral_gain=-2.0)], r"runs\[0\]\['integral_gain'\]"),
    ([dict(u_ref=0.7, y_ref=25.0, key=np.zeros(3))], r"runs\[0\]\['key'\]"),
    ([dict(u_ref=0.7, y_ref=25.0, theta_plant="negative")], r"runs\[0\]\['theta_plant'\]"),
    ([dict(u_ref=0.7, y_ref=25.0), dict(u_ref=0.7, y_ref=25.0, light=lj.day_night_light)], "same kind of `light`"),
    ([dict(u_ref=0.7, y_ref=25.0, light=3.0)], r"runs\[0\]\['light'\]"),
    ([3.0], r"runs\[0\]` must be a mapping"),
])
def test_bad_runs_are_refused_by_name(prob, ctrl, runs, match):
    if isinstance(runs, list) and runs and isinstance(runs[0], dict) and runs[0].get("theta_plant") == "negative":
        runs = [dict(runs[0], theta_plant=-np.asarray(prob.theta_nom))]
    with pytest.raises(ValueError, match=match):
        lj.simulate_batch(ctrl, runs, steps=STEPS)


def test_bad_arguments_are_refused_by_name(ctrl):
    run = [dict(u_ref=0.7, y_ref=25.0)]
    with pytest.raises(ValueError, match="`ctrl`"):
        lj.simulate_batch("NMPC", run, steps=STEPS)
    with pytest.raises(ValueError, match="`steps`"):
        lj.simulate_batch(ctrl, run, steps=0)
    with pytest.raises(ValueError, match="`fallback`"):
        lj.simulate_batch(ctrl, run, steps=STEPS, fallback="zero")
    with pytest.raises(ValueError, match="`chunk_size`"):
        lj.simulate_batch(ctrl, run, steps=STEPS, chunk_size=0)
    with pytest.raises(ValueError, match="`fast_compile`"):
        lj.simulate_batch(ctrl, run, steps=STEPS, fast_compile="yes")
