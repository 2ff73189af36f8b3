"""Measurement and actuator faults in the closed loop, each against an independent expectation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax.faults import ActuatorFaults, MeasurementFaults
from lrmpc_jax.montecarlo import noise_keys

from . import helpers

STEPS = 16
NOISE = 0.1


@pytest.fixture(scope="module")
def refs(prob):  # `prob` (the paper's problem) and `ctrl` (its NMPC): conftest
    return helpers.case1_arrays(prob, STEPS)


def _sim(prob, ctrl, refs, key=3, **kw):
    u_ref, y_ref = refs
    return lj.simulate(ctrl, prob.x0, u_ref, y_ref, steps=STEPS, key=jax.random.PRNGKey(key), noise_std=NOISE,
                       theta_plant=lj.theta_real(prob), **kw)


def _noise(key):
    return NOISE * np.asarray(jax.random.normal(jax.random.PRNGKey(key), (STEPS,), dtype=jnp.float64))


def _all_finite(tr):
    for a in (tr.x_seen, tr.u_cmd, tr.u, tr.y_used, tr.x, tr.info.u):
        assert np.isfinite(np.asarray(a)).all()


def _plant_replay(prob, tr):
    """The plant integrates the applied input: a numpy RK4 replay from the recorded states."""
    w, th = np.asarray(prob.w), np.asarray(lj.theta_real(prob))
    for k in range(STEPS):
        x = helpers.droop_rk4_batch(np.asarray(tr.x[k]), float(tr.u[k]), w, th, prob.Td, prob.n_sub)
        np.testing.assert_allclose(np.asarray(tr.x[k + 1]), x, rtol=1e-11)


# ---------------------------------------------------------------- measurement faults


def test_missing_measurements_hold_the_last_valid_one(prob, ctrl, refs):
    tr = _sim(prob, ctrl, refs, measurement_faults=MeasurementFaults(p_missing=0.4))
    y, miss = np.asarray(tr.y), np.asarray(tr.flags.missing)
    assert 0 < miss.sum() < STEPS
    np.testing.assert_array_equal(np.isnan(y), miss)
    # the samples that arrived are the noisy output, exactly
    y_true = np.asarray(tr.x[:-1, 0]) + _noise(3)
    np.testing.assert_array_equal(y[~miss], y_true[~miss])
    last = float(prob.x0[0])  # before the first valid sample: the initial state's output
    for k in range(STEPS):
        if not miss[k]:
            last = y[k]
        assert float(tr.y_used[k]) == last
        assert float(tr.x_seen[k, 0]) == last
    np.testing.assert_array_equal(np.asarray(tr.x_seen[:, 1:]), np.asarray(tr.x[:-1, 1:]))
    _all_finite(tr)


def test_bias_drift_and_stuck_sensor(prob, ctrl, refs):
    tr = _sim(prob, ctrl, refs, measurement_faults=MeasurementFaults(bias=0.5, drift=3.0, stuck_from=9))
    t = prob.Ts * np.arange(STEPS)
    y_sensor = np.asarray(tr.x[:-1, 0]) + _noise(3) + 0.5 + 3.0 * t
    y = np.asarray(tr.y)
    np.testing.assert_allclose(y[:10], y_sensor[:10], rtol=1e-15, atol=1e-14)
    np.testing.assert_array_equal(y[10:], y[9])  # stuck: repeats its reading at sample 9
    np.testing.assert_array_equal(np.asarray(tr.flags.sensor_stuck), np.arange(STEPS) > 9)
    np.testing.assert_array_equal(np.asarray(tr.y_used), y)


def test_spikes_pass_without_a_gate(prob, ctrl, refs):
    tr = _sim(prob, ctrl, refs, measurement_faults=MeasurementFaults(p_spike=0.3, spike_size=4.0))
    sp = np.asarray(tr.flags.spike)
    assert 0 < sp.sum() < STEPS
    d = np.asarray(tr.y) - (np.asarray(tr.x[:-1, 0]) + _noise(3))
    np.testing.assert_allclose(np.abs(d[sp]), 4.0, rtol=1e-12)
    np.testing.assert_allclose(d[~sp], 0.0, atol=1e-13)


def _ekf_replay(ekf, tr, *, skip):
    """The EKF run by hand: predict with the applied input, update unless ``skip[k]`` (a Python loop of
    the filter's own steps, each jitted once: op by op, the RK4 loop in ``predict`` compiled anew per call)."""
    predict, update = jax.jit(ekf.predict), jax.jit(ekf.update)
    s = ekf.init()
    for k in range(STEPS):
        if k > 0:
            s = predict(s, tr.u[k - 1])
        if not skip[k]:
            s = update(s, tr.y[k])
        np.testing.assert_allclose(np.asarray(tr.x_seen[k]), np.asarray(s.x), rtol=1e-9, atol=1e-12)
    return s


def test_ekf_predicts_without_updating_on_missing_samples(prob, ctrl, refs):
    ekf = lj.EKF.default(prob, gate=1e12)  # a gate that never rejects: the same compiled loop as the gate test
    tr = _sim(prob, ctrl, refs, estimator=ekf, measurement_faults=MeasurementFaults(p_missing=0.4))
    miss = np.asarray(tr.flags.missing)
    assert 0 < miss.sum() < STEPS
    assert not np.asarray(tr.flags.rejected).any()
    _ekf_replay(lj.EKF.default(prob), tr, skip=miss)
    # on a missing sample the controller used the EKF's predicted output
    np.testing.assert_allclose(np.asarray(tr.y_used)[miss], np.asarray(tr.x_seen[miss, 0]), rtol=1e-15)
    _all_finite(tr)


def test_ekf_gate_rejects_outliers(prob, ctrl, refs):
    P0 = np.diag((0.01 * np.asarray(prob.x0)) ** 2)  # a confident prior: the gate is sharp from the start
    ekf = lj.EKF.default(prob, gate=9.0, P0=P0)
    tr = _sim(prob, ctrl, refs, estimator=ekf, measurement_faults=MeasurementFaults(p_spike=0.3, spike_size=5.0))
    sp, rej = np.asarray(tr.flags.spike), np.asarray(tr.flags.rejected)
    assert sp.sum() > 0
    assert rej[sp].all()  # every 50-sigma outlier is rejected
    assert rej.sum() <= sp.sum() + 1  # and hardly anything else
    _ekf_replay(lj.EKF.default(prob, P0=P0), tr, skip=rej)  # a rejected sample is a pure prediction
    # the ungated filter follows the outliers
    tr0 = _sim(prob, ctrl, refs, estimator=lj.EKF.default(prob, P0=P0, gate=1e12),
               measurement_faults=MeasurementFaults(p_spike=0.3, spike_size=5.0))
    err_gated = np.abs(np.asarray(tr.x_seen[:, 0]) - np.asarray(tr.x[:-1, 0]))
    err_open = np.abs(np.asarray(tr0.x_seen[:, 0]) - np.asarray(tr0.x[:-1, 0]))
    assert err_gated[sp].max() < 0.5 < err_open[sp].max()


def test_ekf_gate_off_is_todays_filter(prob):
    ekf, ekf_g = lj.EKF.default(prob), lj.EKF.default(prob, gate=1e12)
    s, sg = ekf.update(ekf.init(), 25.3), ekf_g.update(ekf_g.init(), 25.3)
    np.testing.assert_array_equal(np.asarray(s.x), np.asarray(sg.x))
    np.testing.assert_array_equal(np.asarray(s.P), np.asarray(sg.P))
    assert not bool(sg.rejected) and bool(ekf_g.update(ekf_g.init(), 1e9).rejected)


# ---------------------------------------------------------------- actuator faults


def test_stuck_actuator_applies_the_stuck_value(prob, ctrl, refs):
    tr = _sim(prob, ctrl, refs, actuator_faults=ActuatorFaults(stuck_from=4, stuck_until=9, stuck_value=0.3))
    u, uc = np.asarray(tr.u), np.asarray(tr.u_cmd)
    k = np.arange(STEPS)
    stuck = (k >= 4) & (k < 9)
    np.testing.assert_array_equal(u[stuck], 0.3)
    np.testing.assert_array_equal(u[~stuck], uc[~stuck])
    np.testing.assert_array_equal(np.asarray(tr.flags.actuator_stuck), stuck)
    _plant_replay(prob, tr)
    # stuck at the last applied input
    tr2 = _sim(prob, ctrl, refs, actuator_faults=ActuatorFaults(stuck_from=4, stuck_until=9))
    np.testing.assert_array_equal(np.asarray(tr2.u)[stuck], np.asarray(tr2.u)[3])


def test_rate_limit_and_saturation_equal_a_numpy_recomputation(prob, ctrl, refs):
    u_ref = refs[0]
    af = ActuatorFaults(u_min=0.2, u_max=1.0, rate_max=0.05)
    tr = _sim(prob, ctrl, refs, actuator_faults=af)
    u, uc = np.asarray(tr.u), np.asarray(tr.u_cmd)
    prev = np.clip(u_ref[0], float(prob.u_min), float(prob.u_max))  # the loop's initial input
    expect = np.empty(STEPS)
    for k in range(STEPS):
        v = np.clip(uc[k], 0.2, 1.0)
        expect[k] = np.clip(v, prev - 0.05, prev + 0.05)
        prev = expect[k]
    np.testing.assert_array_equal(u, expect)
    assert np.all(np.abs(np.diff(np.r_[np.clip(u_ref[0], 0.0, 1.6), u])) <= 0.05 + 1e-15)
    assert np.asarray(tr.flags.rate_limited).any()
    _plant_replay(prob, tr)


def test_delay_applies_the_previous_command(prob, ctrl, refs):
    u_ref = refs[0]
    tr = _sim(prob, ctrl, refs, actuator_faults=ActuatorFaults(delay=1))
    u, uc = np.asarray(tr.u), np.asarray(tr.u_cmd)
    assert u[0] == np.clip(u_ref[0], float(prob.u_min), float(prob.u_max))
    np.testing.assert_array_equal(u[1:], uc[:-1])
    _plant_replay(prob, tr)


def test_controller_sees_the_applied_input(prob, refs):
    """A python loop of solve(..., u_prev = the APPLIED input) reproduces the commands
    (the input-rate penalty R makes u_prev matter)."""
    p = prob.replace(R=np.array([[5.0]]))
    c = lj.NMPC(p)
    u_ref, y_ref = refs
    steps = 5
    tr = lj.simulate(c, p.x0, u_ref[:steps + p.Np], y_ref[:steps + p.Np], steps=steps, key=jax.random.PRNGKey(3), noise_std=NOISE,
                     actuator_faults=ActuatorFaults(rate_max=0.02))
    warm = c.init_warm(u_ref[:p.Np])
    for k in range(steps):
        u_prev = np.clip(u_ref[0], 0.0, 1.6) if k == 0 else tr.u[k - 1]
        sol = c.solve(tr.x_seen[k], u_ref[k:k + p.Np], y_ref[k:k + p.Np], warm=warm, u_prev=u_prev)
        np.testing.assert_allclose(float(sol.u[0]), float(tr.u_cmd[k]), rtol=1e-9, atol=1e-12)
        warm = sol


# ---------------------------------------------------------------- checks, reproducibility


@pytest.mark.parametrize("kw, match", [
    (dict(measurement_faults=MeasurementFaults(p_missing=-0.1)), "measurement_faults.p_missing"),
    (dict(measurement_faults=MeasurementFaults(p_spike=1.5)), "measurement_faults.p_spike"),
    (dict(measurement_faults=MeasurementFaults(spike_size=-1.0)), "measurement_faults.spike_size"),
    (dict(measurement_faults=MeasurementFaults(bias=float("nan"))), "measurement_faults.bias"),
    (dict(measurement_faults=MeasurementFaults(drift=[1.0, 2.0])), "measurement_faults.drift"),
    (dict(measurement_faults=MeasurementFaults(stuck_from=-2)), "measurement_faults.stuck_from"),
    (dict(measurement_faults={"p_missing": 0.1}), "measurement_faults"),
    (dict(actuator_faults=ActuatorFaults(delay=2)), "actuator_faults.delay"),
    (dict(actuator_faults=ActuatorFaults(delay=-1)), "actuator_faults.delay"),
    (dict(actuator_faults=ActuatorFaults(rate_max=-0.1)), "actuator_faults.rate_max"),
    (dict(actuator_faults=ActuatorFaults(u_min=1.0, u_max=0.5)), "actuator_faults.u_min"),
    (dict(actuator_faults=ActuatorFaults(stuck_value=float("nan"))), "actuator_faults.stuck_value"),
    (dict(actuator_faults=ActuatorFaults(u_max=[1.0, 2.0])), "actuator_faults.u_max"),
    (dict(actuator_faults=(0.1, 0.2)), "actuator_faults"),
])
def test_bad_fault_specs(prob, ctrl, kw, match):
    with pytest.raises(ValueError, match=match):
        lj.simulate(ctrl, prob.x0, 0.71, 25.0, steps=2, **kw)
    with pytest.raises(ValueError, match=match):
        lj.monte_carlo(ctrl, jax.random.PRNGKey(0), n_runs=2, steps=2, **kw)


def test_ekf_bad_gate(prob):
    for g in (0.0, -1.0, float("nan"), "9"):
        with pytest.raises(ValueError, match="`gate`"):
            lj.EKF.default(prob, gate=g)


def test_monte_carlo_faults_reproducible_and_chunk_independent(prob, ctrl, refs):
    """Same key -> bit-identical trajectories whatever the chunking (chunk_size=None vs 2,
    the last chunk padded); each run equals simulate on its noise key (the faults are drawn from it)."""
    u_ref, y_ref = refs
    steps = 8
    u_ref, y_ref = u_ref[:steps + prob.Np], y_ref[:steps + prob.Np]
    mf = MeasurementFaults(p_missing=0.3, p_spike=0.2, spike_size=2.0)
    af = ActuatorFaults(rate_max=0.1)
    kw = dict(n_runs=3, spread=0.3, steps=steps, u_ref=u_ref, y_ref=y_ref, measurement_faults=mf, actuator_faults=af)
    key = jax.random.PRNGKey(11)
    a = lj.monte_carlo(ctrl, key, chunk_size=None, **kw)
    b = lj.monte_carlo(ctrl, key, chunk_size=2, **kw)
    for f in ("x", "u", "u_cmd", "y", "y_used", "error", "x_seen", "plant_err", "plant_ok", "mean_error"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), err_msg=f)
    for f in a.flags._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a.flags, f)), np.asarray(getattr(b.flags, f)), err_msg=f)
    assert np.asarray(a.flags.missing).any() and np.asarray(a.flags.spike).any()
    th = np.asarray(a.theta)
    keys = noise_keys(key, 3)
    tr = lj.simulate(ctrl, prob.x0, u_ref, y_ref, steps=steps, theta_plant=th[2], key=keys[2],
                     measurement_faults=mf, actuator_faults=af)
    np.testing.assert_array_equal(np.asarray(tr.flags.missing), np.asarray(a.flags.missing[2]))
    np.testing.assert_array_equal(np.asarray(tr.flags.spike), np.asarray(a.flags.spike[2]))
    np.testing.assert_allclose(np.asarray(tr.x), np.asarray(a.x[2]), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(tr.u), np.asarray(a.u[2]), rtol=1e-10)
