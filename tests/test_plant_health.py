"""Plant health (always recorded), the adaptive plant against scipy, and Monte-Carlo determinism."""

import jax
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import lrmpc_jax as lj
from lrmpc_jax.integrate import adaptive_sample
from lrmpc_jax.montecarlo import draw_parameters
from lrmpc_jax.simulate import PLANT_MESSAGES

from . import helpers

STEPS = 72
N_SCREEN = 400


@pytest.fixture(scope="module")
def refs(prob):  # `prob` (the paper's problem) and `ctrl` (its NMPC): conftest
    return helpers.case1_arrays(prob, STEPS)


@pytest.fixture(scope="module")
def thetas(prob):
    """A constructed fast-uptake plant at the edge of +-90 % (rho_m x 1.9, K_s x 0.1), then +-90 % draws
    (fixed key) screened by a numpy RK4 at a constant input: the one whose S dips lowest and the two
    whose S stays highest."""
    th = np.asarray(draw_parameters(prob, jax.random.PRNGKey(0), N_SCREEN, 0.9))
    x = np.broadcast_to(np.asarray(prob.x0), (N_SCREEN, 3)).copy()
    min_s = np.full(N_SCREEN, np.inf)
    f = lambda x: helpers.droop_numpy(x.T, 0.71, np.asarray(prob.w), th.T).T  # vectorised over the draws
    with np.errstate(all="ignore"):
        for _ in range(STEPS):
            x = helpers.rk4_numpy(f, x, prob.Td, prob.n_sub)
            min_s = np.fmin(min_s, np.where(np.isfinite(x).all(1), x[:, 2], -np.inf))
    order = np.argsort(min_s)
    made = np.asarray(prob.theta_nom) * np.array([1.9, 0.1, 1.0, 1.0, 1.0, 1.0])
    return np.concatenate([made[None], th[np.r_[order[:1], order[-2:]]]])


@pytest.fixture(scope="module")
def runs(prob, ctrl, refs, thetas):
    u_ref, y_ref = refs
    kw = dict(thetas=thetas, steps=STEPS, u_ref=u_ref, y_ref=y_ref)
    rk4 = lj.monte_carlo(ctrl, jax.random.PRNGKey(7), **kw)
    ada = lj.monte_carlo(ctrl, jax.random.PRNGKey(7), plant="adaptive", **kw)
    return rk4, ada


def _numpy_health(x_next):
    """Finite and physical (X >= 0, Q > 0, S >= 0), recomputed from the recorded states."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(x_next).all(-1) & (x_next[..., 0] >= 0) & (x_next[..., 1] > 0) & (x_next[..., 2] >= 0)


def test_health_flags_count_the_rk4_failures(runs):
    rk4, _ = runs
    x = np.asarray(rk4.x)
    ok = _numpy_health(x[:, 1:])
    np.testing.assert_array_equal(np.asarray(rk4.plant_ok), ok)
    np.testing.assert_array_equal(np.asarray(rk4.unhealthy), (~ok).sum(1))
    np.testing.assert_array_equal(np.asarray(rk4.healthy), ok.all(1))
    st = np.asarray(rk4.plant_status)
    assert set(np.unique(st)) <= {0, 2, 3} and all(int(c) in PLANT_MESSAGES for c in np.unique(st))
    np.testing.assert_array_equal(st == 2, ~np.isfinite(x[:, 1:]).all(-1))
    # the screened fast-uptake plants go non-physical in the closed loop too (S strongly negative),
    # the others do not
    h = np.asarray(rk4.healthy)
    assert not h[0] and h[2:].all()
    with np.errstate(invalid="ignore"):
        assert np.nanmin(x[:2, :, 2]) < -1.0
    # every solve still reported converged: only the health record tells
    assert np.asarray(rk4.info.converged).all()
    # the error estimate is small for the tame plants and large in a failing one (it is a local
    # estimate from each sample's start: a plant that fails within its first sample, like the
    # constructed one, is caught by the health flags alone)
    err = np.asarray(rk4.plant_err)
    assert err[2:].max() < 1e-2 and err[~h].max() > 1.0


def test_summary_excludes_unhealthy_runs(runs):
    rk4, _ = runs
    s = lj.summarize(rk4)
    h = np.asarray(rk4.healthy)
    assert s["n_runs"] == 4 and s["unhealthy_runs"] == int((~h).sum()) >= 1
    assert s["unhealthy_samples"] == int((~np.asarray(rk4.plant_ok)).sum())
    assert s["runs_in_statistics"] == int(h.sum())
    me = np.asarray(rk4.mean_error)[h]
    assert s["mean_of_mean_error"] == pytest.approx(float(me.mean()), rel=1e-12)
    assert s["std_of_mean_error"] == pytest.approx(float(me.std(ddof=1)), rel=1e-12)
    assert s["max_abs_error"] == pytest.approx(float(np.abs(np.asarray(rk4.error)[h]).max()), rel=1e-12)
    assert s["total_solves"] == 4 * STEPS
    s_all = lj.summarize(rk4, exclude_unhealthy=False)
    assert s_all["runs_in_statistics"] == 4 and s_all["unhealthy_runs"] == s["unhealthy_runs"]


def test_adaptive_plant_stays_physical_and_matches_solve_ivp(prob, runs, thetas):
    """The adaptive plant replayed by scipy's LSODA (stiff/non-stiff switching, rtol 1e-11; Radau
    agrees as well and takes 1.5x longer) from x0, driven by the
    same applied inputs (held per sample): <= 1e-6 relative everywhere."""
    _, ada = runs
    assert np.asarray(ada.healthy).all() and (np.asarray(ada.plant_status) == 0).all()
    x = np.asarray(ada.x)
    assert _numpy_health(x[:, 1:]).all()
    w = np.asarray(prob.w)
    for i in np.where(~np.asarray(runs[0].healthy))[0]:  # the plants the RK4 loses
        th, u = thetas[i], np.asarray(ada.u[i])
        xs = np.asarray(prob.x0, float)
        for k in range(STEPS):
            sol = solve_ivp(lambda t, y: helpers.droop_numpy(y, u[k], w, th), (0.0, prob.Ts), xs, method="LSODA",
                            rtol=1e-11, atol=1e-14)
            assert sol.success
            xs = sol.y[:, -1]
            np.testing.assert_allclose(x[i, k + 1], xs, rtol=1e-6, atol=1e-12, err_msg=f"run {i} sample {k}")


def test_adaptive_with_light_and_step_limit(prob, ctrl, refs, thetas):
    u_ref, y_ref = refs
    steps = 6
    light = lj.day_night_light
    tr = lj.simulate(ctrl, prob.x0, u_ref[:steps + prob.Np], y_ref[:steps + prob.Np], steps=steps,
                     theta_plant=thetas[2], light=light, plant="adaptive", key=jax.random.PRNGKey(1), noise_std=0.0)
    assert np.asarray(tr.plant_ok).all()
    lam = lambda t: 280.0 * max(0.0, np.sin(2 * np.pi * t)) ** 2 + np.sqrt(150.0 * 2000.0)
    w = np.asarray(prob.w)
    for k in range(steps):
        f = lambda t, y: helpers.droop_numpy(y, float(tr.u[k]), np.array([w[0], lam(t)]), thetas[2])
        sol = solve_ivp(f, (k * prob.Ts, (k + 1) * prob.Ts), np.asarray(tr.x[k]), method="LSODA", rtol=1e-11,
                        atol=1e-14)
        np.testing.assert_allclose(np.asarray(tr.x[k + 1]), sol.y[:, -1], rtol=1e-7)
    # a step limit too small: reported as a code (then recorded per sample as unhealthy, status 1), never raised
    x1, code, n = jax.jit(lambda x: adaptive_sample(prob.model.rhs, x, 0.7, prob.w, thetas[0], 0.0, prob.Ts,
                                                    max_steps=2))(prob.x0)
    assert int(code) == 1 and int(n) == 2


def test_rk4_default_error_estimate_is_small_and_matches_numpy(prob, ctrl, refs):
    u_ref, y_ref = refs
    steps = 6
    tr = lj.simulate(ctrl, prob.x0, u_ref[:steps + prob.Np], y_ref[:steps + prob.Np], steps=steps)
    assert np.asarray(tr.plant_ok).all() and (np.asarray(tr.plant_status) == 0).all()
    w, th = np.asarray(prob.w), np.asarray(prob.theta_nom)
    for k in range(steps):
        xk, u = np.asarray(tr.x[k]), float(tr.u[k])
        a = helpers.rk4_numpy(lambda x: helpers.droop_numpy(x, u, w, th), xk, prob.Td, 1)
        b = helpers.rk4_numpy(lambda x: helpers.droop_numpy(x, u, w, th), xk, prob.Td / 2, 2)
        e = prob.n_sub * 16.0 / 15.0 * np.abs(a - b)
        expect = np.max(e / (np.abs(np.asarray(tr.x[k + 1])) + 1e-6))
        assert float(tr.plant_err[k]) == pytest.approx(expect, rel=1e-6, abs=1e-14)
    assert float(np.max(tr.plant_err)) < 1e-4


@pytest.mark.parametrize("bad, match", [
    (dict(plant="euler"), "`plant`"),
    (dict(plant="adaptive", plant_rtol=-1.0), "`plant_rtol`"),
    (dict(plant="adaptive", plant_atol=float("nan")), "`plant_atol`"),
    (dict(plant="adaptive", plant_max_steps=0), "`plant_max_steps`"),
])
def test_plant_bad_input(prob, ctrl, bad, match):
    with pytest.raises(ValueError, match=match):
        lj.simulate(ctrl, prob.x0, 0.71, 25.0, steps=2, **bad)
    with pytest.raises(ValueError, match=match):
        lj.monte_carlo(ctrl, jax.random.PRNGKey(0), n_runs=2, steps=2, **bad)
