"""Controllers and simulator on a user's own ODE (not Droop): a first-order tank.

dx/dt = -a x + b u + c w,  y = x;  theta = [a, b], w = [c].  Its exact one-sample map
is affine, so the NMPC optimum is a box QP we can solve independently.
"""

import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj
from tests.helpers import enumerate_box_qp


def tank_rhs(x, u, w, theta):
    return jnp.stack([-theta[0] * x[0] + theta[1] * u + w[0]])


TANK = lj.Model(rhs=tank_rhs, output=lambda x: x[0], nx=1, nw=1, ntheta=2, state_names=("h",),
                theta_names=("a", "b"), w_names=("q_in",), theta_increases_output=(-1, 1), name="tank")


@pytest.fixture(scope="module")
def prob():
    return lj.make_problem(model=TANK, Np=4, Ts=0.5, Td=0.05, V=0.1 * np.eye(4), W=np.eye(4), u_min=0.0, u_max=2.0,
                           theta_nom=np.array([1.0, 0.5]), dtheta_max=np.array([0.2, 0.1]), w=np.array([0.1]),
                           x0=np.array([0.3]))


def test_nmpc_on_user_model_matches_exact_affine_qp(prob):
    x = jnp.array([0.3])
    u_ref = jnp.full(4, 1.0)
    y_ref = jnp.array([0.5, 0.7, 0.8, 0.8])
    sol = lj.NMPC(prob).solve(x, u_ref, y_ref)
    # exact discretisation (the RK4 error at a*Td = 0.05 is ~1e-8; compare at 1e-5)
    a, b, c = 1.0, 0.5, 0.1
    Ad = np.exp(-a * 0.5)
    Bd = (1 - Ad) / a
    G = np.array([[Ad ** (i - j) * Bd * b if j <= i else 0.0 for j in range(4)] for i in range(4)])
    f = np.array([Ad ** (i + 1) * 0.3 + sum(Ad ** k for k in range(i + 1)) * Bd * c for i in range(4)])
    H = 2 * (0.1 * np.eye(4) + G.T @ G)
    g = -2 * (0.1 * np.asarray(u_ref) + G.T @ (np.asarray(y_ref) - f))
    z, _ = enumerate_box_qp(H, g, np.zeros(4), 2 * np.ones(4))
    assert bool(sol.converged)
    np.testing.assert_allclose(sol.u, z, atol=1e-5)


@pytest.mark.parametrize("make", [lambda p: lj.NMPC(p), lambda p: lj.LRMPC(p), lambda p: lj.LRMPC(p, uncertainty="ellipsoid"),
                                  lambda p: lj.RNMPC(p)])
def test_closed_loop_on_user_model(prob, make):
    ctrl = make(prob)
    tr = lj.simulate(ctrl, prob.x0, 1.0, 0.6, steps=20, theta_plant=jnp.array([1.2, 0.45]), noise_std=0.0)
    assert tr.x.shape == (21, 1)
    assert bool(jnp.all(tr.info.converged))
    # settles to a steady offset (plant != model, input penalty toward u_ref)
    assert float(jnp.ptp(tr.error[-5:])) < 1e-3
    assert float(jnp.abs(tr.error[-5:]).max()) < 0.2
    assert bool(jnp.all((tr.u >= 0) & (tr.u <= 2)))


def test_user_model_linearize_matches_finite_differences(prob):
    x = jnp.array([0.3])
    u = jnp.array([0.5, 1.0, 1.5, 0.2])
    G_nom, G_th, G_u = lj.linearize(prob, x, u)
    h = 1e-6
    fd_u = np.stack([(lj.predict(prob, x, u.at[j].add(h)) - lj.predict(prob, x, u.at[j].add(-h))) / (2 * h)
                     for j in range(4)], 1)
    th = prob.theta_nom
    fd_th = np.stack([(lj.predict(prob, x, u, th.at[j].add(h)) - lj.predict(prob, x, u, th.at[j].add(-h))) / (2 * h)
                      for j in range(2)], 1)
    np.testing.assert_allclose(G_u, fd_u, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(G_th, fd_th, rtol=1e-6, atol=1e-9)
