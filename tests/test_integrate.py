"""RK4 integrator (lrmpc_jax.integrate) against scipy and closed forms.

- one sample g(x, u, theta) of the Droop model (n_sub = Ts/Td RK4 steps with u
  held) agrees with scipy's solve_ivp (DOP853, rtol 1e-12) to <= 1e-8 relative,
  from several states, inputs and parameter vectors, also with a time-varying
  plant light;
- the observed order of RK4 is ~4 on a linear ODE solved exactly by expm;
- predict has shape (Np,) and equals Np chained samples.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import lrmpc_jax as lj

try:
    from . import helpers
except ImportError:
    import helpers


@pytest.fixture(scope="module")
def sample_fn(prob):
    """Jitted one-sample map of the paper's problem (u, theta, w traced)."""

    @jax.jit
    def g(x, u, w, theta):
        return lj.step_sample(prob.model.rhs, x, u, w, theta, prob.Td, prob.n_sub)

    return g


def _scipy_sample(x, u, w, theta, T, light=None, t0=0.0):
    def f(t, y):
        ww = w if light is None else np.array([w[0], float(light(t))])
        return helpers.droop_numpy(y, u, ww, theta)

    sol = scipy.integrate.solve_ivp(f, (t0, t0 + T), np.asarray(x, float), method="DOP853",
                                    rtol=1e-12, atol=1e-16)
    assert sol.success
    return sol.y[:, -1]


# Operating-region states (around the X_e = 20..30 equilibria) and off-region ones.
STATES = [
    (24.95, 4.0, 0.05),  # the paper's x(0)
    (25.0, 3.99815309, 0.0461727),  # the X_e = 25 equilibrium
    (25.5, 3.9, 0.08),
    (24.0, 4.1, 0.04),
    (27.0, 3.95, 0.1),
    (28.0, 4.05, 0.03),
    (20.0, 3.5, 0.3),
    (30.0, 3.8, 0.2),
    (22.0, 4.2, 0.02),
    (5.0, 8.0, 40.0),  # far from equilibrium, substrate in excess
]
INPUTS = [0.0, 0.2, 0.7105, 1.6]


def _theta(prob, which):
    return {"nom": prob.theta_nom, "real": lj.theta_real(prob), "mirror": lj.theta_mirror(prob)}[which]


@pytest.mark.parametrize("x", STATES)
@pytest.mark.parametrize("which", ["nom", "real", "mirror"])
def test_one_sample_matches_solve_ivp(prob, sample_fn, x, which):
    """||g_RK4 - g_exact|| <= 1e-8 ||g_exact||, and X, Q each to 1e-8 relative.

    (S alone is not held to 1e-8 relative: when D = 0 it falls to ~1e-8 within
    the sample and the RK4's absolute error there, ~1e-11, is a large fraction
    of it. Its absolute error is still covered by the norm-wise bound.)
    """
    theta = _theta(prob, which)
    for u in INPUTS:
        got = np.asarray(sample_fn(jnp.asarray(x), u, prob.w, theta))
        ref = _scipy_sample(x, u, np.asarray(prob.w), np.asarray(theta), prob.Ts)
        assert np.linalg.norm(got - ref) <= 1e-8 * np.linalg.norm(ref), (u, got, ref)
        rel = np.abs(got - ref)[:2] / np.abs(ref)[:2]
        assert rel.max() <= 1e-8, (u, got, ref, rel)


@pytest.mark.parametrize("x, u", [((30.0, 5.0, 2.0), 0.2), ((30.0, 5.0, 2.0), 0.0), ((20.0, 3.5, 0.3), 0.0)])
def test_stiff_substrate_transient_is_rk4_discretisation_error(prob, x, u):
    """Far from the operating point with theta_real, the substrate is depleted
    within a sample (uptake time constant K_s / (rho_m X) ~ 30 s, comparable to
    Td = 12 s): RK4 at the paper's Td is then less accurate than 1e-8. The error
    is the scheme's own (fourth order): halving Td divides it by ~16."""
    theta = lj.theta_real(prob)
    ref = _scipy_sample(x, u, np.asarray(prob.w), np.asarray(theta), prob.Ts)
    errs = []
    for k in (1, 2, 4):
        got = lj.step_sample(prob.model.rhs, jnp.asarray(x), u, prob.w, theta, prob.Td / k, prob.n_sub * k)
        errs.append(np.max(np.abs(np.asarray(got) - ref) / np.abs(ref)))
    assert errs[0] > 1e-6  # the case really is outside the 1e-8 regime
    for e1, e2 in zip(errs[:-1], errs[1:]):
        assert 12.0 <= e1 / e2 <= 24.0, errs


def test_one_sample_time_varying_light_matches_solve_ivp(prob):
    """With ``light`` the RK4 stages see I(t) (the plant's day/night light)."""
    theta = lj.theta_real(prob)
    x = (24.95, 4.0, 0.05)
    for t0 in (0.1, 0.25, 0.4):  # rising, peak and falling light
        got = np.asarray(lj.step_sample(prob.model.rhs, jnp.asarray(x), 0.8, prob.w, theta, prob.Td,
                                        prob.n_sub, t0=t0, light=lj.day_night_light))
        light = lambda t: 280.0 * max(0.0, np.sin(2 * np.pi * t)) ** 2 + np.sqrt(150.0 * 2000.0)
        ref = _scipy_sample(x, 0.8, np.asarray(prob.w), np.asarray(theta), prob.Ts, light=light, t0=t0)
        assert np.max(np.abs(got - ref) / np.abs(ref)) <= 1e-8
        # and it differs from the constant-light sample (the light is really used)
        const = np.asarray(lj.step_sample(prob.model.rhs, jnp.asarray(x), 0.8, prob.w, theta, prob.Td, prob.n_sub))
        assert np.max(np.abs(const - got)) > 1e-6


def test_one_sample_equals_numpy_rk4(prob, sample_fn):
    """Same scheme, same steps: agreement to rounding with the numpy RK4."""
    x = np.array([24.95, 4.0, 0.05])
    got = np.asarray(sample_fn(jnp.asarray(x), 0.3, prob.w, prob.theta_nom))
    ref = helpers.droop_rk4_batch(x, 0.3, prob.w, prob.theta_nom, prob.Td, prob.n_sub)
    np.testing.assert_allclose(got, ref, rtol=1e-13)


# ---------------------------------------------------------------- order of convergence

A_LIN = np.array([[-1.0, 2.0], [-2.0, -0.5]])  # damped oscillator
B_LIN = np.array([0.5, 1.0])


def _linear_rhs(x, u, w, theta):
    return theta[0] * (jnp.asarray(A_LIN) @ x) + jnp.asarray(B_LIN) * (u + w[0])


LINEAR = lj.Model(rhs=_linear_rhs, output=lambda x: x[0], nx=2, nw=1, ntheta=1,
                  state_names=("a", "b"), name="linear2")


def _linear_exact(x0, u, w, theta, T):
    """x(T) of x' = theta A x + B (u + w), by the augmented-matrix exponential."""
    M = np.zeros((3, 3))
    M[:2, :2] = theta * A_LIN
    M[:2, 2] = B_LIN * (u + w)
    return (scipy.linalg.expm(M * T) @ np.array([*x0, 1.0]))[:2]


def test_rk4_order_is_four():
    x0, u, w, theta, T = np.array([1.0, -0.5]), 0.3, 0.2, 1.5, 1.0
    exact = _linear_exact(x0, u, w, theta, T)
    ns = [4, 8, 16, 32, 64]
    errs = []
    for n in ns:
        xT = lj.step_sample(LINEAR.rhs, jnp.asarray(x0), u, jnp.array([w]), jnp.array([theta]), T / n, n)
        errs.append(np.max(np.abs(np.asarray(xT) - exact)))
    errs = np.array(errs)
    assert errs[-1] > 1e-13  # still above rounding: the slope is meaningful
    slope = np.polyfit(np.log(T / np.array(ns)), np.log(errs), 1)[0]
    assert 3.8 <= slope <= 4.2, (slope, errs)
    # successive ratios ~ 2^4
    ratios = errs[:-1] / errs[1:]
    assert np.all((ratios > 12) & (ratios < 21)), ratios


def test_user_model_problem_and_predict():
    """A user's own ODE goes through make_problem and predict like Droop."""
    Np = 4
    prob = lj.make_problem(model=LINEAR, Np=Np, Ts=0.2, Td=0.002, V=np.eye(Np), W=np.eye(Np), u_min=-1.0,
                           u_max=1.0, theta_nom=np.array([1.5]), dtheta_max=np.array([0.1]), w=np.array([0.2]),
                           x0=np.array([1.0, -0.5]))
    assert prob.n_sub == 100
    u = np.array([0.3, -0.2, 0.9, 0.0])
    Y = np.asarray(lj.predict(prob, prob.x0, jnp.asarray(u)))
    assert Y.shape == (Np,)
    x = np.asarray(prob.x0)
    for j in range(Np):
        x = _linear_exact(x, u[j], 0.2, 1.5, 0.2)
        assert abs(Y[j] - x[0]) <= 1e-10 * max(1.0, abs(x[0]))


# ---------------------------------------------------------------- predict


@pytest.mark.parametrize("Np", [1, 5, 8])
def test_predict_shape_and_chaining(Np):
    prob = lj.paper_problem(Np=Np)
    rng = np.random.default_rng(Np)
    u = rng.uniform(0.0, 1.6, Np)
    Y = lj.predict(prob, prob.x0, jnp.asarray(u))
    assert Y.shape == (Np,) and Y.dtype == jnp.float64
    Y_np = helpers.droop_predict_batch(np.asarray(prob.x0), u[None], prob.w, prob.theta_nom, prob.Td, prob.n_sub)[0]
    np.testing.assert_allclose(np.asarray(Y), Y_np, rtol=1e-12)


def test_predict_theta_and_w_arguments():
    prob = lj.paper_problem()
    u = jnp.full(5, 0.7)
    th = lj.theta_real(prob)
    w = jnp.array([80.0, 300.0])
    Y = np.asarray(lj.predict(prob, prob.x0, u, theta=th, w=w))
    Y_np = helpers.droop_predict_batch(np.asarray(prob.x0), np.full((1, 5), 0.7), w, th, prob.Td, prob.n_sub)[0]
    np.testing.assert_allclose(Y, Y_np, rtol=1e-12)
    assert np.max(np.abs(Y - np.asarray(lj.predict(prob, prob.x0, u)))) > 1e-3
