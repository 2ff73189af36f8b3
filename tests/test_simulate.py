"""Closed loop lj.simulate with the NMPC.

- nominal plant, no noise: X tracks X_ref = 25 to < 1e-3 after the first hour
  with the case-2 references of a time-varying target (D_ref consistent with the
  model from x0); with the constant pair (25, D_e) it does not (documented);
- theta_real: the NMPC's offset of the paper's scenario 1;
- vmap over keys and over plant parameters equals separate calls;
- a Python loop of ctrl.solve + plant steps reproduces simulate to 1e-10, and
  the plant states equal an independent numpy RK4 replay of the applied inputs
  (with the day/night light);
- the jitted simulator compiles once per shape.

Compilations are shared: one for 144-step runs without light, one for 24-step
runs with the day/night light, one for its vmap.
"""

import jax

jax.config.update("jax_enable_x64", True)

import importlib

import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj

lj_simulate = importlib.import_module("lrmpc_jax.simulate")  # the module (lj.simulate is the function)

try:
    from . import helpers
except ImportError:
    import helpers

DAY = 144
SHORT = 24
HOUR = 6  # samples


@pytest.fixture(scope="module")
def ctrl(prob):
    return lj.NMPC(prob)


@pytest.fixture(scope="module")
def refs25(prob):
    """Case 2 for the time-varying target X_ref(t) = 25 (from x0, X = 24.95)."""
    return lj.case2_references(prob, jnp.full(DAY + prob.Np, 25.0), steps=DAY)


@pytest.fixture(scope="module")
def refs1(prob):
    return lj.case1_references(prob, steps=DAY)


@pytest.fixture(scope="module")
def short_refs(prob, refs1):
    """A 24-sample window of the case-1 references around the first step up."""
    k0 = 20
    n = SHORT + prob.Np
    return refs1.u_ref[k0:k0 + n], refs1.y_ref[k0:k0 + n]


def test_nominal_tracks_25_after_first_hour(prob, ctrl, refs25):
    traj = lj.simulate(ctrl, prob.x0, refs25.u_ref, refs25.y_ref, steps=DAY, noise_std=0.0)
    assert traj.x.shape == (DAY + 1, 3) and traj.u.shape == (DAY,) and traj.t.shape == (DAY + 1,)
    X = np.asarray(traj.x[1:, 0])
    assert np.max(np.abs(X[HOUR - 1:] - 25.0)) < 1e-3  # from t = 1 h on
    # the references are consistent with the model, so the NMPC applies D_ref itself
    np.testing.assert_allclose(np.asarray(traj.u), np.asarray(refs25.u_ref[:DAY]), atol=1e-8)
    assert bool(jnp.all(traj.info.converged))
    np.testing.assert_allclose(np.asarray(traj.error), X - 25.0, atol=1e-14)


def test_constant_equilibrium_reference_is_slow(prob, ctrl):
    """Documented behaviour: with the constant pair (X_ref, D_ref) = (25, D_e), x0 is not
    the equilibrium (Q0 = 4, S0 = 0.05 vs 3.998, 0.046) and ||u - D_e||_V^2 with V = I
    keeps the input near D_e: X approaches 25 slowly, |X - 25| ~ 0.02 after one hour and
    < 1e-3 only near the end of the day. The time-varying case-2 reference above removes
    this conflict."""
    refs = lj.case2_references(prob, 25.0, steps=DAY)
    traj = lj.simulate(ctrl, prob.x0, refs.u_ref, refs.y_ref, steps=DAY, noise_std=0.0)
    e = np.abs(np.asarray(traj.x[1:, 0]) - 25.0)
    assert 1e-3 < e[HOUR - 1] < 0.05
    assert np.all(np.diff(e) < 0)  # monotone approach
    assert e[-1] < 1e-3


def test_case1_nominal_tracks_exactly(prob, ctrl, refs1):
    """Case-1 references are the nominal model's own response: zero error."""
    traj = lj.simulate(ctrl, prob.x0, refs1.u_ref, refs1.y_ref, steps=DAY, noise_std=0.0)
    assert np.max(np.abs(np.asarray(traj.error))) < 1e-9


def test_theta_real_shows_nmpc_offset(prob, ctrl, refs1):
    """The paper's scenario 1: on the worst-case plant the nominal NMPC tracks with an offset (X above X_ref:
    the real plant grows faster than the model)."""
    th = lj.theta_real(prob)
    traj = lj.simulate(ctrl, prob.x0, refs1.u_ref, refs1.y_ref, steps=DAY, theta_plant=th, noise_std=0.0)
    err = np.asarray(traj.error)
    assert np.mean(np.abs(err)) > 0.5  # ~0.99 here: clearly more than 0.1
    assert np.mean(err) > 0.5
    assert bool(jnp.all(traj.info.converged))
    # the same with measurement noise (sigma = 0.1)
    noisy = lj.simulate(ctrl, prob.x0, refs1.u_ref, refs1.y_ref, steps=DAY, theta_plant=th,
                        key=jax.random.PRNGKey(3), noise_std=0.1)
    assert np.mean(np.abs(np.asarray(noisy.error))) > 0.5
    # y is the noisy X at the sample: y_k - X_k ~ N(0, 0.1^2)
    e = np.asarray(noisy.y) - np.asarray(noisy.x[:-1, 0])
    assert 0.07 < np.std(e) < 0.13 and abs(np.mean(e)) < 0.04
    assert np.all(np.asarray(noisy.u) >= 0.0) and np.all(np.asarray(noisy.u) <= 1.6)


def test_compiles_once_per_shape(prob, ctrl, refs1, refs25):
    """New values of the same shapes reuse the compiled closed loop."""
    lj.simulate(ctrl, prob.x0, refs1.u_ref, refs1.y_ref, steps=DAY, noise_std=0.0)
    n0 = lj_simulate._simulate_jit._cache_size()
    lj.simulate(ctrl, jnp.array([25.3, 3.9, 0.06]), refs25.u_ref, refs25.y_ref, steps=DAY,
                theta_plant=lj.theta_mirror(prob), key=jax.random.PRNGKey(9), noise_std=0.05)
    lj.simulate(lj.NMPC(prob), prob.x0, 0.71, 25.0, steps=DAY)  # scalars broadcast; a new, equal controller
    assert lj_simulate._simulate_jit._cache_size() == n0


def test_light_profile_is_traced(prob, ctrl, short_refs):
    """A DayNightLight is a traced argument: amplitude 0 is bit-for-bit the run without a light,
    other numbers reuse the same compiled loop, and the profile equals the same formula given
    as a plain (static) function."""
    u_ref, y_ref = short_refs
    th = lj.theta_real(prob)
    kw = dict(steps=SHORT, theta_plant=th, key=jax.random.PRNGKey(5), noise_std=0.1)
    none = lj.simulate(ctrl, prob.x0, u_ref, y_ref, **kw)
    flat = lj.simulate(ctrl, prob.x0, u_ref, y_ref, light=lj.DayNightLight(amplitude=0.0), **kw)
    for a, b in zip(jax.tree_util.tree_leaves(none), jax.tree_util.tree_leaves(flat)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    n0 = lj_simulate._simulate_jit._cache_size()
    dn = lj.simulate(ctrl, prob.x0, u_ref, y_ref, light=lj.DayNightLight(amplitude=150.0, base=500.0), **kw)
    assert lj_simulate._simulate_jit._cache_size() == n0  # new numbers, same program
    fn = lj.simulate(ctrl, prob.x0, u_ref, y_ref,
                     light=lambda t: 150.0 * jnp.maximum(0.0, jnp.sin(2.0 * jnp.pi * t)) ** 2 + 500.0, **kw)
    assert lj_simulate._simulate_jit._cache_size() == n0 + 1  # a plain function is static: its own program
    np.testing.assert_allclose(np.asarray(dn.x), np.asarray(fn.x), rtol=1e-13)
    assert np.max(np.abs(np.asarray(dn.x) - np.asarray(none.x))) > 1e-3  # the light acts


# ---------------------------------------------------------------- short runs with the day/night light


@pytest.fixture(scope="module")
def short_run(prob, ctrl, short_refs):
    u_ref, y_ref = short_refs
    th = lj.theta_real(prob)
    traj = lj.simulate(ctrl, prob.x0, u_ref, y_ref, steps=SHORT, theta_plant=th, light=lj.day_night_light,
                       key=jax.random.PRNGKey(5), noise_std=0.1)
    return traj, th


def test_plant_replay_with_numpy_rk4(prob, short_run):
    """The plant states are the RK4 of the Droop model with theta_plant and the light I(t)
    at the stage times, driven by the applied inputs (independent numpy replay)."""
    traj, th = short_run
    light = lambda t: 280.0 * max(0.0, np.sin(2 * np.pi * t)) ** 2 + np.sqrt(150.0 * 2000.0)
    x = np.asarray(prob.x0)
    for k in range(SHORT):
        x = helpers.droop_rk4_batch(x, float(traj.u[k]), np.asarray(prob.w), np.asarray(th), prob.Td, prob.n_sub,
                                    t0=k * prob.Ts, light=light)
        np.testing.assert_allclose(np.asarray(traj.x[k + 1]), x, rtol=1e-11)
    np.testing.assert_allclose(np.asarray(traj.t), prob.Ts * np.arange(SHORT + 1), rtol=1e-15)


def test_python_loop_reproduces_simulate(prob, ctrl, short_refs, short_run):
    """ctrl.solve on [y_k, Q_k, S_k] with the Np-ahead reference windows and the previous
    solution as warm start, then one plant sample: the same trajectory to 1e-10."""
    traj, th = short_run
    u_ref, y_ref = (np.asarray(a) for a in short_refs)
    Np = prob.Np
    noise = np.asarray(traj.y) - np.asarray(traj.x[:-1, 0])  # reuse the run's measurement noise
    x = jnp.asarray(prob.x0)
    # simulate's documented initial warm start: a "previous solution" whose shift is ~u_ref[0:Np]
    warm = jnp.concatenate([jnp.asarray(u_ref[:Np - 1]), jnp.asarray(u_ref[Np - 2:Np - 1])])
    plant = jax.jit(lambda x, u, t0: lj.step_sample(prob.model.rhs, x, u, prob.w, th, prob.Td, prob.n_sub, t0=t0,
                                                    light=lj.day_night_light))
    for k in range(SHORT):
        y = float(x[0]) + noise[k]
        sol = ctrl.solve(x.at[0].set(y), u_ref[k:k + Np], y_ref[k:k + Np], warm=warm)
        u = sol.u[0]
        x = plant(x, u, k * prob.Ts)
        warm = jnp.concatenate([sol.u[1:], sol.u[-1:]])  # the shifted previous optimum
        assert abs(float(u) - float(traj.u[k])) <= 1e-10, k
        np.testing.assert_allclose(np.asarray(x), np.asarray(traj.x[k + 1]), rtol=1e-10)
        assert bool(sol.converged) == bool(traj.info.converged[k])


@pytest.fixture(scope="module")
def vmapped(prob, ctrl, short_refs):
    u_ref, y_ref = short_refs

    def run(key, theta):
        return lj.simulate(ctrl, prob.x0, u_ref, y_ref, steps=SHORT, theta_plant=theta, light=lj.day_night_light,
                           key=key, noise_std=0.1)

    return jax.jit(jax.vmap(run)), run


def test_vmap_over_keys_equals_separate_calls(prob, vmapped):
    batched, run = vmapped
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    th = lj.theta_real(prob)
    out = batched(keys, jnp.tile(th, (4, 1)))
    assert out.x.shape == (4, SHORT + 1, 3)
    for i in range(4):
        one = run(keys[i], th)
        np.testing.assert_allclose(np.asarray(out.x[i]), np.asarray(one.x), rtol=1e-10)
        np.testing.assert_allclose(np.asarray(out.u[i]), np.asarray(one.u), atol=1e-10)
        np.testing.assert_allclose(np.asarray(out.y[i]), np.asarray(one.y), rtol=1e-12)
    # different keys, different noise
    assert np.std(np.asarray(out.y[:, 0])) > 1e-3


def test_vmap_over_plant_parameters(prob, vmapped):
    batched, run = vmapped
    thetas = jnp.stack([prob.theta_nom, lj.theta_real(prob), lj.theta_mirror(prob),
                        prob.theta_nom * jnp.array([1.1, 0.9, 1.05, 0.95, 1.2, 0.8])])
    key = jax.random.PRNGKey(4)
    out = batched(jnp.stack([key] * 4), thetas)
    for i in range(4):
        one = run(key, thetas[i])
        np.testing.assert_allclose(np.asarray(out.x[i]), np.asarray(one.x), rtol=1e-10)
    # the plants differ: the faster-growing plant ends higher
    X_end = np.asarray(out.x[:, -1, 0])
    assert X_end[1] > X_end[0] > X_end[2]


# ---------------------------------------------------------------- offset-free integral action (the paper's section 7 proposal)


def test_integral_action_removes_the_offset(prob, ctrl):
    """theta_real plant, constant reference (X, D) = (25, 0.71), no noise: the NMPC's steady
    offset (~0.8, the paper's scenario 1) is removed by the integral action, and K_I = 0 is the default loop
    exactly. Same shapes as the other 144-step runs: no new compilation."""
    th = lj.theta_real(prob)
    base = lj.simulate(ctrl, prob.x0, 0.71, 25.0, steps=DAY, theta_plant=th, noise_std=0.0)
    zero = lj.simulate(ctrl, prob.x0, 0.71, 25.0, steps=DAY, theta_plant=th, noise_std=0.0, integral_gain=0.0)
    np.testing.assert_array_equal(np.asarray(base.u), np.asarray(zero.u))
    assert np.all(np.asarray(zero.y_ref_shift) == 0.0)
    pi = lj.simulate(ctrl, prob.x0, 0.71, 25.0, steps=DAY, theta_plant=th, noise_std=0.0, integral_gain=10.0)
    e0, e1 = np.asarray(base.error), np.asarray(pi.error)
    assert np.mean(e0[-24:]) > 0.7                      # the offset without integral action
    assert abs(np.mean(e1[-24:])) < 2e-3 and np.max(np.abs(e1[-24:])) < 5e-3
    assert np.mean(np.abs(e1)) < 0.2 * np.mean(np.abs(e0))
    # the setpoint shift converges to minus the offset the controller would otherwise leave
    assert float(pi.y_ref_shift[-1]) == pytest.approx(-np.mean(e0[-24:]), rel=0.1)
    assert bool(jnp.all(pi.info.converged))


def test_integral_action_antiwindup(prob, ctrl):
    """An unreachable reference drives D to its lower bound: the integrator is frozen there
    (conditional integration), so the shift stays 0 instead of winding up."""
    th = lj.theta_real(prob)
    tr = lj.simulate(ctrl, prob.x0, 0.71, 60.0, steps=DAY, theta_plant=th, noise_std=0.0, integral_gain=10.0)
    u = np.asarray(tr.u)
    assert np.all(u <= prob.u_min + 1e-9)
    assert np.all(np.asarray(tr.y_ref_shift) == 0.0)


def test_python_loop_with_integral_action(prob, ctrl, short_refs):
    """An independent loop of ctrl.solve with the documented integral law
    z_k = z_{k-1} + Ts (y_ref[k-1] - y_k) (frozen while the last input is saturated) and the
    reference shifted by K_I z_k reproduces simulate to 1e-10 (noisy, day/night light)."""
    u_ref, y_ref = (np.asarray(a) for a in short_refs)
    th = lj.theta_real(prob)
    kI = 10.0
    traj = lj.simulate(ctrl, prob.x0, u_ref, y_ref, steps=SHORT, theta_plant=th, light=lj.day_night_light,
                       key=jax.random.PRNGKey(5), noise_std=0.1, integral_gain=kI)
    Np = prob.Np
    noise = np.asarray(traj.y) - np.asarray(traj.x[:-1, 0])
    x = jnp.asarray(prob.x0)
    warm = jnp.concatenate([jnp.asarray(u_ref[:Np - 1]), jnp.asarray(u_ref[Np - 2:Np - 1])])
    plant = jax.jit(lambda x, u, t0: lj.step_sample(prob.model.rhs, x, u, prob.w, th, prob.Td, prob.n_sub, t0=t0,
                                                    light=lj.day_night_light))
    z, u_prev = 0.0, float(np.clip(u_ref[0], prob.u_min, prob.u_max))
    shifts = []
    for k in range(SHORT):
        y = float(x[0]) + noise[k]
        span = max(abs(prob.u_max - prob.u_min), 1.0)
        if k > 0 and prob.u_min + 1e-9 * span < u_prev < prob.u_max - 1e-9 * span:
            z += prob.Ts * (y_ref[k - 1] - y)
        shifts.append(kI * z)
        sol = ctrl.solve(x.at[0].set(y), u_ref[k:k + Np], y_ref[k:k + Np] + kI * z, warm=warm)
        u = sol.u[0]
        u_prev = float(u)
        x = plant(x, u, k * prob.Ts)
        warm = jnp.concatenate([sol.u[1:], sol.u[-1:]])
        assert abs(float(u) - float(traj.u[k])) <= 1e-10, k
        np.testing.assert_allclose(np.asarray(x), np.asarray(traj.x[k + 1]), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(traj.y_ref_shift), shifts, rtol=1e-10, atol=1e-13)
    assert np.max(np.abs(shifts)) > 1e-3  # the integral action did act


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), [1.0, 2.0]])
def test_integral_gain_bad_input(prob, ctrl, bad):
    with pytest.raises(ValueError, match="integral_gain"):
        lj.simulate(ctrl, prob.x0, 0.71, 25.0, steps=DAY, integral_gain=bad)
