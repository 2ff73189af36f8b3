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


# ---------------------------------------------------------------------------------------------- several outputs

A3 = np.array([[-0.8, 0.5, 0.0], [0.0, -1.5, 0.3], [0.2, 0.0, -1.0]])
B3 = np.array([[1.0, 0.0], [0.0, 2.0], [0.0, 0.5]])
C3 = np.array([[1.0, 0.0, 0.0], [0.0, 0.5, 1.0]])


def lin3_rhs(x, u, w, theta):
    return jnp.asarray(A3) @ x + jnp.asarray(B3) @ u + w[0]


LIN3 = lj.Model(rhs=lin3_rhs, output=lambda x: jnp.asarray(C3) @ x, nx=3, nw=1, ntheta=1, nu=2, ny=2,
                measured_output_index=None, name="linear3x2")


@pytest.fixture(scope="module")
def lin3_prob():
    Np = 3
    return lj.make_problem(model=LIN3, Np=Np, Ts=0.2, Td=0.05, V=lj.problem.block_weights([0.1, 0.1], Np),
                           W=lj.problem.block_weights([1.0, 1.0], Np), u_min=[-5.0, -5.0], u_max=[5.0, 5.0],
                           theta_nom=np.array([1.0]), dtheta_max=np.array([0.1]), w=np.array([0.0]),
                           x0=np.array([1.0, -0.5, 0.3]))


def _lin3_map(prob):
    """(Phi, Gam) of the one-sample map x+ = Phi x + Gam u: a numpy RK4 applied to unit vectors."""
    from .helpers import rk4_numpy

    def g(x, u):
        return rk4_numpy(lambda v: A3 @ v + B3 @ u, np.asarray(x, float), prob.Td, prob.n_sub)

    Phi = np.column_stack([g(e, np.zeros(2)) for e in np.eye(3)])
    Gam = np.column_stack([g(np.zeros(3), e) for e in np.eye(2)])
    return Phi, Gam


R3 = np.array([[0.04, 0.01], [0.01, 0.09]])


def test_mimo_linear_model_equals_kalman_filter(lin3_prob):
    prob = lin3_prob
    Phi, Gam = _lin3_map(prob)
    Qw = np.array([[1e-3, 2e-4, 0.0], [2e-4, 5e-3, 1e-4], [0.0, 1e-4, 2e-3]])
    x0, P0 = np.array([0.5, 0.5, 0.0]), np.diag([0.3, 0.6, 0.4])
    ekf = lj.EKF.make(prob, Qw, R3, x0=x0, P0=P0)
    s = ekf.init()
    assert s.innovation.shape == (2,)
    rng = np.random.default_rng(0)
    us, ys = rng.normal(size=(12, 2)), rng.normal(size=(12, 2))
    step = jax.jit(lambda s, u, y: ekf.update(ekf.predict(s, u), y))
    x, P = x0, P0
    for k in range(12):
        x, P = Phi @ x + Gam @ us[k], Phi @ P @ Phi.T + Qw
        S = C3 @ P @ C3.T + R3
        K = P @ C3.T @ np.linalg.inv(S)
        nu = ys[k] - C3 @ x
        x, P = x + K @ nu, (np.eye(3) - K @ C3) @ P
        s = step(s, us[k], ys[k])
        assert s.innovation.shape == (2,) and s.x.shape == (3,) and s.P.shape == (3, 3)
        np.testing.assert_allclose(np.asarray(s.innovation), nu, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(s.x), x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(s.P), P, rtol=1e-9, atol=1e-13)
        assert bool(s.ok) and not bool(s.rejected)
    # predict alone is the textbook time update
    p = ekf.predict(s, us[0])
    np.testing.assert_allclose(np.asarray(p.x), Phi @ x + Gam @ us[0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(p.P), Phi @ P @ Phi.T + Qw, rtol=1e-10, atol=1e-13)
    # one output missing (valid mask): the Kalman filter of the other output alone
    xm, Pm = np.asarray(p.x), np.asarray(p.P)
    yk = np.array([0.3, 7.0])
    c, r = C3[:1], R3[:1, :1]
    K = Pm @ c.T / (c @ Pm @ c.T + r)
    m = ekf.update(p, np.array([0.3, np.nan]), valid=np.array([True, False]))
    np.testing.assert_allclose(np.asarray(m.x), xm + (K @ (yk[:1] - c @ xm)), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(m.P), (np.eye(3) - K @ c) @ Pm, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(np.asarray(m.innovation), [yk[0] - C3[0] @ xm, 0.0], rtol=1e-12, atol=1e-14)


def test_mimo_meas_var_forms(lin3_prob):
    prob, Qw = lin3_prob, 1e-3 * np.eye(3)
    full = lj.EKF.make(prob, Qw, np.diag([0.04, 0.04]))
    for mv in (0.04, np.array([0.04, 0.04])):
        np.testing.assert_array_equal(np.asarray(lj.EKF.make(prob, Qw, mv).meas_var), np.asarray(full.meas_var))
    np.testing.assert_allclose(np.asarray(lj.EKF.default(prob, meas_std=[0.1, 0.3]).meas_var),
                               np.diag([0.01, 0.09]), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(lj.EKF.default(prob).meas_var), 0.01 * np.eye(2), rtol=1e-15)


def test_mimo_gate_rejects_an_outlier_on_one_output(lin3_prob):
    prob = lin3_prob
    gate = 11.83  # chi-square, 2 degrees of freedom, 99.73 % (3 sigma)
    ekf = lj.EKF.make(prob, 1e-3 * np.eye(3), R3, gate=gate)
    free = lj.EKF.make(prob, 1e-3 * np.eye(3), R3)
    p = ekf.predict(ekf.init(), np.array([0.2, -0.1]))
    xm, Pm = np.asarray(p.x), np.asarray(p.P)
    S = C3 @ Pm @ C3.T + R3
    y_clean = C3 @ xm + np.array([0.1, -0.2])
    y_out = y_clean + np.array([0.0, 20.0 * np.sqrt(S[1, 1])])  # an outlier on the second output only
    for y, reject in ((y_clean, False), (y_out, True)):
        nu = y - C3 @ xm
        nis = nu @ np.linalg.solve(S, nu)
        assert (nis > gate) == reject
        np.testing.assert_allclose(float(ekf.normalised_innovation(p, y)), nis, rtol=1e-10)
        s = ekf.update(p, y)
        assert bool(s.rejected) == reject and bool(s.ok)
        np.testing.assert_allclose(np.asarray(s.innovation), nu, rtol=1e-12, atol=1e-14)
        if reject:  # the state stays the prediction
            np.testing.assert_array_equal(np.asarray(s.x), xm)
            np.testing.assert_array_equal(np.asarray(s.P), Pm)
        else:  # accepted: the ungated update
            np.testing.assert_allclose(np.asarray(s.x), np.asarray(free.update(p, y).x), rtol=1e-14)
    # a NaN measurement is rejected too
    assert bool(ekf.update(p, np.array([np.nan, 0.0])).rejected)


def tanks3_rhs(x, u, w, theta):
    """Three tanks, inputs into tanks 1 and 3: h1' = q1 - a1 s1 + w, h2' = a1 s1 - a2 s2, h3' = q2 + a2 s2 - a3 s3."""
    s = jnp.sqrt(jnp.maximum(x, 0.0))
    return jnp.stack([u[0] - theta[0] * s[0] + w[0], theta[0] * s[0] - theta[1] * s[1],
                      u[1] + theta[1] * s[1] - theta[2] * s[2]])


# the middle tank is not measured: the EKF estimates it from the third tank's level
TANKS3 = lj.Model(rhs=tanks3_rhs, output=lambda x: x[jnp.array([0, 2])], nx=3, nw=1, ntheta=3, nu=2, ny=2,
                  state_names=("h1", "h2", "h3"), state_lower=(0.0, 0.0, 0.0), measured_output_index=(0, 2),
                  theta_positive=True, name="tanks3")


@pytest.fixture(scope="module")
def tanks3_loop():
    Np = 4
    prob = lj.make_problem(model=TANKS3, Np=Np, Ts=0.5, Td=0.1, V=lj.problem.block_weights([0.2, 0.1], Np),
                           W=lj.problem.block_weights([1.0, 2.0], Np), u_min=[0.0, 0.0], u_max=[0.6, 0.5],
                           theta_nom=np.array([0.4, 0.5, 0.6]), dtheta_max=0.1 * np.array([0.4, 0.5, 0.6]),
                           w=np.array([0.05]), x0=np.array([0.8, 0.9, 0.7]))
    ctrl = lj.NMPC(prob)
    # steady state of y = [1.0, 1.1]: q1 = 0.4 - 0.05, q2 = 0.6 sqrt(1.1) - 0.4, h2 = 0.64
    u_ref, y_ref = np.array([0.35, 0.6 * np.sqrt(1.1) - 0.4]), np.array([1.0, 1.1])
    prior = np.array([0.8, 0.9 * 1.4, 0.7])  # 40 % off in the unmeasured level
    ekf = lj.EKF.default(prob, meas_std=0.01, x0=prior)
    tr = lj.simulate(ctrl, prob.x0, u_ref, y_ref, steps=40, noise_std=0.01, estimator=ekf,
                     key=jax.random.PRNGKey(3))
    return prob, ctrl, ekf, u_ref, y_ref, tr


def test_mimo_closed_loop_with_ekf_converges_and_estimate_tracks(tanks3_loop):
    prob, _, _, _, y_ref, tr = tanks3_loop
    assert tr.y.shape == (40, 2) and tr.y_used.shape == (40, 2) and tr.x_seen.shape == (40, 3)
    assert bool(jnp.all(tr.info.converged)) and bool(jnp.all(tr.plant_ok))
    err = np.abs(np.asarray(tr.x_seen) - np.asarray(tr.x[:-1]))  # estimate the controller saw vs the truth
    assert err[0, 1] > 0.3
    assert np.max(err[-10:, 1]) < 0.1 * err[0, 1]          # the unmeasured level: learned from h3
    assert np.max(err[-10:]) < 0.05
    assert np.mean(err[20:, 1]) < np.mean(err[:10, 1])
    np.testing.assert_array_equal(np.asarray(tr.y_used), np.asarray(tr.y))  # no faults: the measurement itself
    e = np.abs(np.asarray(tr.error))
    assert np.all(e[-1] < 0.05) and np.all(e[-1] < 0.3 * np.abs(np.asarray(prob.x0)[[0, 2]] - y_ref))


def test_mimo_closed_loop_with_faults_and_gate(tanks3_loop):
    prob, ctrl, _, u_ref, y_ref, ref_tr = tanks3_loop
    prior = np.array([0.8, 0.9 * 1.4, 0.7])
    ekf = lj.EKF.default(prob, meas_std=0.01, x0=prior, gate=11.83)
    mf = lj.MeasurementFaults(p_missing=0.2, p_spike=0.1, spike_size=1.0)
    tr = lj.simulate(ctrl, prob.x0, u_ref, y_ref, steps=40, noise_std=0.01, estimator=ekf,
                     key=jax.random.PRNGKey(3), measurement_faults=mf)
    fl = tr.flags
    missing, spike, rejected = (np.asarray(a) for a in (fl.missing, fl.spike, fl.rejected))
    assert missing.shape == rejected.shape == (40, 2)
    assert missing.any() and (~missing).any() and (spike & ~missing).any()
    y, y_used = np.asarray(tr.y), np.asarray(tr.y_used)
    assert np.all(np.isnan(y[missing])) and np.all(np.isfinite(y_used))
    assert not np.any(rejected & missing)
    assert np.all(rejected[spike & ~missing])               # every 1.0-sized spike (100 sigma) is rejected
    np.testing.assert_array_equal(y_used[~missing & ~rejected], y[~missing & ~rejected])
    assert bool(jnp.all(tr.info.converged)) and bool(jnp.all(tr.plant_ok))
    err = np.abs(np.asarray(tr.x_seen) - np.asarray(tr.x[:-1]))
    assert np.max(err[-10:]) < 0.05                          # the estimate still tracks


def test_mimo_bad_input(lin3_prob):
    prob, Qw = lin3_prob, 1e-3 * np.eye(3)
    for mv in (np.ones(3), np.eye(3), np.array([0.04, -0.01]), np.array([[0.04, 0.05], [0.05, 0.04]]),
               np.array([0.04, np.nan]), 0.0, np.array([[0.04, 0.0], [0.01, 0.04]])):
        with pytest.raises(ValueError, match="meas_var"):
            lj.EKF.make(prob, Qw, mv)
    with pytest.raises(ValueError, match="meas_std"):
        lj.EKF.default(prob, meas_std=[0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="meas_std"):
        lj.EKF.default(prob, meas_std=[0.1, 0.0])


def test_mimo_monte_carlo_with_estimator_equals_simulate(tanks3_loop):
    prob, ctrl, ekf, u_ref, y_ref, _ = tanks3_loop
    key = jax.random.PRNGKey(5)
    mc = lj.monte_carlo(ctrl, key, n_runs=2, spread=0.1, steps=5, u_ref=u_ref, y_ref=y_ref, noise_std=0.01,
                        estimator=ekf)
    assert mc.x_seen.shape == (2, 5, 3) and mc.y_used.shape == (2, 5, 2)
    keys = lj.montecarlo.noise_keys(key, 2)
    for i in range(2):
        tr = lj.simulate(ctrl, prob.x0, u_ref, y_ref, steps=5, theta_plant=mc.theta[i], key=keys[i], noise_std=0.01,
                         estimator=ekf)
        np.testing.assert_allclose(mc.u[i], tr.u, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(mc.x_seen[i], tr.x_seen, rtol=1e-10, atol=1e-12)
