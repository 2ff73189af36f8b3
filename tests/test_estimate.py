"""lj.EKF, the soft sensor (beyond the paper).

- On a linear model the EKF is the Kalman filter: compared step by step with an independent numpy
  Kalman filter whose transition matrix is the closed-form RK4 amplification polynomial;
- on the Droop plant with the nominal parameters, from a prior 30 % off in Q and S, the estimate the
  controller sees converges (S within ~1 % in a few hours, Q steadily) and the closed loop tracks;
- in lj.monte_carlo every run equals lj.simulate with the same estimator;
- bad input is refused at the boundary, naming the argument.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj

A_LIN = np.array([[-0.8, 0.5], [0.0, -1.5]])
B_LIN = np.array([0.0, 2.0])


def lin_rhs(x, u, w, theta):
    A = jnp.array([[-theta[0], 0.5], [0.0, -1.5]])
    return A @ x + jnp.array([0.0, 2.0]) * u + w[0]


LIN = lj.Model(rhs=lin_rhs, output=lambda x: x[0], nx=2, nw=1, ntheta=1, name="linear2")


@pytest.fixture(scope="module")
def lin_prob():
    return lj.make_problem(model=LIN, Np=3, Ts=0.2, Td=0.05, V=0.1 * np.eye(3), W=np.eye(3), u_min=-5.0, u_max=5.0,
                           theta_nom=np.array([0.8]), dtheta_max=np.array([0.1]), w=np.array([0.0]),
                           x0=np.array([1.0, -0.5]))


def test_linear_model_equals_kalman_filter(lin_prob):
    prob = lin_prob
    Qw = np.array([[1e-3, 2e-4], [2e-4, 5e-3]])
    r = 0.04
    ekf = lj.EKF.make(prob, Qw, r, x0=np.array([0.5, 0.5]), P0=np.diag([0.3, 0.6]))
    h, n = prob.Td, prob.n_sub
    hA = h * A_LIN
    M = np.eye(2) + hA + hA @ hA / 2 + hA @ hA @ hA / 6 + hA @ hA @ hA @ hA / 24  # RK4 amplification
    Phi = np.linalg.matrix_power(M, n)
    # the input enters affinely: the RK4 map of x' = A x + B u at x = 0
    Nb = (np.eye(2) + hA / 2 + hA @ hA / 6 + hA @ hA @ hA / 24) * h
    gam_sub = Nb @ B_LIN
    Gam = sum(np.linalg.matrix_power(M, k) for k in range(n)) @ gam_sub
    H = np.array([1.0, 0.0])
    rng = np.random.default_rng(0)
    us, ys = rng.normal(size=12), rng.normal(size=12)
    x, P = np.array([0.5, 0.5]), np.diag([0.3, 0.6])
    s = ekf.init()
    step = jax.jit(lambda s, u, y: ekf.update(ekf.predict(s, u), y))
    for k in range(12):
        x, P = Phi @ x + Gam * us[k], Phi @ P @ Phi.T + Qw
        K = P @ H / (H @ P @ H + r)
        x, P = x + K * (ys[k] - H @ x), (np.eye(2) - np.outer(K, H)) @ P
        s = step(s, us[k], ys[k])
        np.testing.assert_allclose(np.asarray(s.x), x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(s.P), P, rtol=1e-9, atol=1e-13)
        assert bool(s.ok)
    # the filter's covariance is below the prior's and the open-loop prediction's (it learned something)
    assert np.trace(np.asarray(s.P)) < np.trace(Phi @ np.diag([0.3, 0.6]) @ Phi.T + Qw)


@pytest.fixture(scope="module")
def droop_runs():
    prob = lj.paper_problem()
    prior = np.asarray(prob.x0) * np.array([1.0, 1.3, 0.7])
    ekf = lj.EKF.default(prob, x0=prior)
    ctrl = lj.NMPC(prob)
    key = jax.random.PRNGKey(1)
    with_ekf = lj.simulate(ctrl, prob.x0, 0.71, 25.0, steps=144, noise_std=0.1, estimator=ekf, key=key)
    full = lj.simulate(ctrl, prob.x0, 0.71, 25.0, steps=144, noise_std=0.1, key=key)
    return prob, ekf, with_ekf, full


def test_droop_estimate_converges_and_loop_tracks(droop_runs):
    prob, ekf, tr, full = droop_runs
    seen, true = np.asarray(tr.x_seen), np.asarray(tr.x[:-1])
    rel = np.abs(seen - true) / np.abs(true)
    assert rel[0, 1] > 0.25 and rel[0, 2] > 0.25          # the prior is 30 % off in Q and S
    assert np.max(rel[24:, 2]) < 0.02                      # S: within 2 % after 4 hours
    assert rel[-1, 1] < 0.1 and rel[-1, 1] < 0.3 * rel[0, 1]  # Q (weakly observable from X): steadily better
    assert np.all(np.diff(rel[::24, 1]) < 0)
    # the full-state run sees [y, Q, S]: only the output is noisy
    np.testing.assert_allclose(np.asarray(full.x_seen)[:, 1:], np.asarray(full.x[:-1])[:, 1:], rtol=1e-15)
    assert bool(jnp.all(tr.info.converged))
    e_ekf, e_full = np.abs(np.asarray(tr.error[72:])), np.abs(np.asarray(full.error[72:]))
    assert e_ekf.mean() < 0.05 and e_ekf.mean() < 3 * e_full.mean()


def test_monte_carlo_with_estimator_equals_simulate(droop_runs):
    prob, ekf, _, _ = droop_runs
    ctrl = lj.NMPC(prob)
    key = jax.random.PRNGKey(4)
    ref = lj.case1_references(prob, 6)
    mc = lj.monte_carlo(ctrl, key, n_runs=2, steps=6, u_ref=ref.u_ref, y_ref=ref.y_ref, estimator=ekf)
    thetas = lj.draw_parameters(prob, key, 2, 0.3)
    keys = lj.montecarlo.noise_keys(key, 2)
    for i in range(2):
        tr = lj.simulate(ctrl, prob.x0, ref.u_ref, ref.y_ref, steps=6, theta_plant=thetas[i], key=keys[i],
                         estimator=ekf)
        np.testing.assert_allclose(mc.u[i], tr.u, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(mc.x_seen[i], tr.x_seen, rtol=1e-10, atol=1e-10)


def test_bad_input(droop_runs, lin_prob):
    prob = droop_runs[0]
    with pytest.raises(ValueError, match="meas_var"):
        lj.EKF.make(prob, np.eye(3) * 1e-4, 0.0)
    with pytest.raises(ValueError, match="meas_std"):
        lj.EKF.default(prob, meas_std=-1.0)
    with pytest.raises(ValueError, match="process_cov"):
        lj.EKF.make(prob, -np.eye(3), 0.01)
    with pytest.raises(ValueError, match="P0"):
        lj.EKF.make(prob, np.eye(3) * 1e-4, 0.01, P0=np.eye(2))
    with pytest.raises(ValueError, match="x0"):
        lj.EKF.make(prob, np.eye(3) * 1e-4, 0.01, x0=np.array([25.0, -1.0, 0.05]))
    with pytest.raises(ValueError, match="estimator"):
        lj.simulate(lj.NMPC(prob), prob.x0, 0.71, 25.0, steps=2, estimator="ekf")
    with pytest.raises(ValueError, match="estimator"):
        lj.simulate(lj.NMPC(prob), prob.x0, 0.71, 25.0, steps=2, estimator=lj.EKF.default(lin_prob))
