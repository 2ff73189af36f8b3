"""lj.equilibrium (paper (74)-(81)) against the ODE itself, numpy roots and scipy fsolve."""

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


def _thetas(prob):
    return {"nom": np.asarray(prob.theta_nom), "real": np.asarray(lj.theta_real(prob)),
            "mirror": np.asarray(lj.theta_mirror(prob))}


@pytest.mark.parametrize("X_e", [20.0, 25.0, 28.0])
@pytest.mark.parametrize("which", ["nom", "real", "mirror"])
def test_rhs_vanishes_at_equilibrium(prob, X_e, which):
    theta = _thetas(prob)[which]
    x_e, D_e = lj.equilibrium(prob, X_e, theta=None if which == "nom" else theta)
    x_e, D_e = np.asarray(x_e), float(D_e)
    assert x_e[0] == X_e
    f = helpers.droop_numpy(x_e, D_e, np.asarray(prob.w), theta)  # independent numpy rhs
    assert np.max(np.abs(f)) <= 1e-10, f
    f_lj = np.asarray(lj.droop_rhs(jnp.asarray(x_e), D_e, prob.w, jnp.asarray(theta)))
    assert np.max(np.abs(f_lj)) <= 1e-10
    assert prob.u_min < D_e < prob.u_max


@pytest.mark.parametrize("w", [(100.0, 300.0), (80.0, 547.7), (150.0, 1000.0)])
def test_rhs_vanishes_for_other_exogenous_inputs(prob, w):
    for X_e in (20.0, 25.0, 28.0):
        x_e, D_e = lj.equilibrium(prob, X_e, w=jnp.asarray(w))
        f = helpers.droop_numpy(np.asarray(x_e), float(D_e), np.asarray(w), np.asarray(prob.theta_nom))
        assert np.max(np.abs(f)) <= 1e-10


def test_paper_operating_point(prob):
    """The paper's equilibrium (77)-(81): X_e = 25 at I_opt gives Q_e ~ 3.998, S_e ~ 0.046, D_e ~ 0.7105."""
    x_e, D_e = lj.equilibrium(prob, 25.0)
    X, Q, S = (float(v) for v in x_e)
    assert X == 25.0
    assert abs(Q - 3.998) <= 5e-4
    assert abs(S - 0.046) <= 5e-4
    assert abs(float(D_e) - 0.7105) <= 5e-5
    # consistent with the paper's x(0) = [24.95, 4, 0.05]
    assert abs(Q - 4.0) < 0.01 and abs(S - 0.05) < 0.01


@pytest.mark.parametrize("X_e", [20.0, 25.0, 28.0])
def test_matches_fsolve_and_rejects_the_other_root(prob, X_e):
    """Both roots of (77) by numpy; exactly one is physical, and it is the one returned.

    The steady state is also found independently by scipy.optimize.fsolve on
    f(X_e, Q, S, D) = 0 started near the answer.
    """
    th = np.asarray(prob.theta_nom)
    rho_m, K_s, mu_bar, K_Q, K_sI, K_iI = th
    S_in, I = np.asarray(prob.w)
    a = mu_bar * I / (I + K_sI + I**2 / K_iI)
    coeffs = [a * X_e, -((S_in + K_s) * a + (rho_m + a * K_Q) * X_e), (rho_m + a * K_Q) * S_in + a * K_Q * K_s]
    roots = np.sort(np.roots(coeffs).real)
    physical = [(K_Q < Q) and (S_in - Q * X_e > 0) for Q in roots]
    assert sum(physical) == 1  # one root only
    Q_phys = roots[physical.index(True)]
    Q_other = roots[physical.index(False)]
    x_e, D_e = lj.equilibrium(prob, X_e)
    assert abs(float(x_e[1]) - Q_phys) <= 1e-10 * Q_phys
    assert abs(float(x_e[1]) - Q_other) > 1e-3
    # the other root is a non-physical "steady state": S < 0 or Q <= K_Q
    S_other = S_in - Q_other * X_e
    assert S_other <= 0 or Q_other <= K_Q

    def F(v):
        Q, S, D = v
        return helpers.droop_numpy(np.array([X_e, Q, S]), D, (S_in, I), th)

    sol, info, ier, msg = scipy.optimize.fsolve(F, [4.0, 0.05, 0.7], xtol=1e-13, full_output=True)
    assert ier in (1, 3), msg  # 3: converged to the rounding limit
    assert np.max(np.abs(F(sol))) <= 1e-10
    np.testing.assert_allclose(np.asarray(x_e)[1:], sol[:2], rtol=1e-9)
    np.testing.assert_allclose(float(D_e), sol[2], rtol=1e-9)


def test_infeasible_target_rejected(prob):
    """X_e too large for the inlet substrate (S_e = S_in - Q_e X_e > 0 fails for both roots)."""
    with pytest.raises(ValueError, match="X_e"):
        lj.equilibrium(prob, 60.0)


def test_equilibrium_is_traceable(prob):
    """Under jit/vmap the checks are skipped and the same values come out."""
    Xs = jnp.array([20.0, 25.0, 28.0])
    x_b, D_b = jax.jit(jax.vmap(lambda X: lj.equilibrium(prob, X)))(Xs)
    for k, X in enumerate([20.0, 25.0, 28.0]):
        x_e, D_e = lj.equilibrium(prob, X)
        np.testing.assert_allclose(np.asarray(x_b[k]), np.asarray(x_e), rtol=1e-11)
        np.testing.assert_allclose(float(D_b[k]), float(D_e), rtol=1e-12)
    # an infeasible target under jit is reported as NaN, not as a wrong number
    x_bad, D_bad = jax.jit(lambda X: lj.equilibrium(prob, X))(60.0)
    assert np.all(np.isnan(np.asarray(x_bad)[1:])) and np.isnan(float(D_bad))


def test_equilibrium_is_stable_steady_state(prob):
    """Holding D_e from x_e the model stays at x_e (numpy RK4 over a day)."""
    x_e, D_e = lj.equilibrium(prob, 25.0)
    x = helpers.droop_rk4_batch(np.asarray(x_e), float(D_e), np.asarray(prob.w), np.asarray(prob.theta_nom),
                                prob.Td, 7200)
    np.testing.assert_allclose(x, np.asarray(x_e), rtol=1e-9)
