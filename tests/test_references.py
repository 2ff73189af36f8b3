"""Reference generators (lrmpc_jax.cases.droop.references) against independent numpy/scipy.

Alignment (module docstring of references.py): sequences have length
steps + Np; u_ref[j] is the input over [t_j, t_{j+1}) and y_ref[j] the target of
the output at t_{j+1}. ``X_ref(t)`` below is the value at the nearest sample
time t_k, k = round(t / Ts), i.e. y_ref[k - 1]. (The switch times of
CASE1_D_REF, 0.2/0.4/0.65/0.8 d, are not multiples of Ts = 1/144 d: a switch at
time s takes effect at the first sample t_j >= s.)
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import lrmpc_jax as lj

try:
    from . import helpers
except ImportError:
    import helpers


@pytest.fixture(scope="module")
def case1(prob):
    return lj.case1_references(prob, steps=144)


def _X_at(prob, y_ref, t):
    return float(y_ref[round(t / prob.Ts) - 1])


def _d_ref_numpy(t):
    """The documented CASE1_D_REF table, evaluated independently."""
    out = np.empty_like(t)
    for i, tt in enumerate(t):
        out[i] = [v for s, v in lj.CASE1_D_REF if tt >= s - 1e-12][-1]
    return out


# ---------------------------------------------------------------- case 1


def test_case1_shapes_and_input_table(prob, case1):
    n = 144 + prob.Np
    assert case1.u_ref.shape == (n,) and case1.y_ref.shape == (n,) and case1.t.shape == (n,)
    t = prob.Ts * np.arange(n)
    np.testing.assert_allclose(np.asarray(case1.t), t, rtol=1e-15)
    np.testing.assert_array_equal(np.asarray(case1.u_ref), _d_ref_numpy(t))
    assert np.all((np.asarray(case1.u_ref) >= prob.u_min) & (np.asarray(case1.u_ref) <= prob.u_max))


def test_case1_rises_to_28_and_returns_to_25(prob, case1):
    y = np.asarray(case1.y_ref)
    t_next = prob.Ts * (np.arange(y.size) + 1)  # y[j] is at t_{j+1}
    assert abs(y[0] - 25.0) < 0.06  # starts at ~25 (x0 has X = 24.95)
    assert np.all(np.abs(y[t_next <= 0.2] - 25.0) < 0.06)  # flat until 0.2 d
    assert abs(_X_at(prob, y, 0.4) - 28.0) <= 0.01  # up to 28 at 0.4 d
    assert abs(_X_at(prob, y, 0.8) - 25.0) <= 0.01  # back to 25 at 0.8 d
    assert abs(y.max() - 28.0) <= 0.01
    rise = y[(t_next > 0.21) & (t_next <= 0.4)]
    assert np.all(np.diff(rise) > 0)  # monotone rise
    assert np.all(np.abs(y[(t_next > 0.41) & (t_next <= 0.65)] - 28.0) < 0.05)  # plateau at 28
    fall = y[(t_next > 0.66) & (t_next <= 0.8)]
    assert np.all(np.diff(fall) < 0)  # monotone fall
    assert np.all(np.abs(y[t_next > 0.81] - 25.0) < 0.15)  # then ~25 (settles near 24.9)


def test_case1_equals_numpy_rk4_of_droop(prob, case1):
    """X_ref is the Droop model's response to D_ref (numpy RK4, same Td)."""
    x = np.asarray(prob.x0)
    th, w = np.asarray(prob.theta_nom), np.asarray(prob.w)
    D = _d_ref_numpy(prob.Ts * np.arange(case1.y_ref.shape[0]))
    y_np = []
    for Dj in D:
        x = helpers.droop_sample_scalar(x, Dj, w, th, prob.Td, prob.n_sub)
        y_np.append(x[0])
    np.testing.assert_allclose(np.asarray(case1.y_ref), np.array(y_np), rtol=1e-12)


def test_case1_other_start_and_length(prob):
    refs = lj.case1_references(prob, steps=20, x0=jnp.array([25.0, 3.99815309, 0.0461727]))
    assert refs.y_ref.shape == (20 + prob.Np,)
    # from the equilibrium with D_ref = 0.7105 ~ D_e(25) = 0.71045 the reference stays
    # at 25 until 0.2 d (drifting by ~1e-5 per sample: the table's D is rounded)
    np.testing.assert_allclose(np.asarray(refs.y_ref), 25.0, atol=1e-3)


# ---------------------------------------------------------------- case 2


def test_case2_constant_target_uses_equilibrium(prob):
    refs = lj.case2_references(prob, 25.0, steps=10)
    _, D_e = lj.equilibrium(prob, 25.0)
    assert refs.u_ref.shape == (10 + prob.Np,)
    np.testing.assert_array_equal(np.asarray(refs.u_ref), float(D_e))
    np.testing.assert_array_equal(np.asarray(refs.y_ref), 25.0)


STEPS2 = 30


@pytest.fixture(scope="module")
def case2_tv(prob):
    """A time-varying X_ref: hold, reachable ramp, unreachable jump up, jump down."""
    n = STEPS2 + prob.Np
    X = np.empty(n)
    X[:5] = 25.0
    X[5:15] = np.linspace(25.06, 25.6, 10)  # +0.06 per sample: reachable
    X[15:22] = 27.0  # +1.4 at once: needs several samples at D = 0
    X[22:] = 25.5  # down at once: several samples at D = D_max
    return X, lj.case2_references(prob, jnp.asarray(X), steps=STEPS2)


def test_case2_time_varying_reproduces_reachable_target(prob, case2_tv):
    X_ref, refs = case2_tv
    D = np.asarray(refs.u_ref)
    np.testing.assert_array_equal(np.asarray(refs.y_ref), X_ref)
    assert np.all((D >= prob.u_min) & (D <= prob.u_max))
    th, w = np.asarray(prob.theta_nom), np.asarray(prob.w)
    x = np.asarray(prob.x0)
    n_free = n_lo = n_hi = 0
    for j in range(D.size):
        x = helpers.droop_sample_scalar(x, D[j], w, th, prob.Td, prob.n_sub)  # model response to D_ref
        if 1e-9 < D[j] < prob.u_max - 1e-9:
            assert abs(x[0] - X_ref[j]) <= 1e-9, j  # reached
            n_free += 1
        elif D[j] <= 1e-9:
            assert x[0] < X_ref[j]  # even D = 0 grows too slowly
            n_lo += 1
        else:
            assert x[0] > X_ref[j]  # even D_max dilutes too slowly
            n_hi += 1
    assert n_free >= 15 and n_lo >= 3 and n_hi >= 3  # the instance exercises all three


def test_case2_time_varying_matches_minimize_scalar_per_sample(prob, case2_tv):
    """Eq. (82) sample by sample: D_ref(t_j) = argmin_{0<=D<=D_max} (X(t_{j+1}) - X_ref)^2."""
    X_ref, refs = case2_tv
    D = np.asarray(refs.u_ref)
    th, w = np.asarray(prob.theta_nom), np.asarray(prob.w)
    x = np.asarray(prob.x0)
    for j in range(D.size):
        def obj(d):
            return (helpers.droop_sample_scalar(x, d, w, th, prob.Td, prob.n_sub)[0] - X_ref[j]) ** 2

        res = scipy.optimize.minimize_scalar(obj, bounds=(0.0, 1.6), method="bounded", options={"xatol": 1e-12})
        assert abs(D[j] - res.x) <= 1e-6, (j, D[j], res.x)
        assert obj(D[j]) <= obj(res.x) + 1e-12
        x = helpers.droop_sample_scalar(x, D[j], w, th, prob.Td, prob.n_sub)
