"""lj.linearize (G_nom, G_theta, G_u) against finite differences and jacfwd.

The implementation differentiates the Np samples in parallel (vmap of the
one-sample Jacobians) and chains them; here it is checked against
- central finite differences of lj.predict (steps scaled per parameter: theta
  spans 0.1 .. 2000), to <= 1e-6 relative per column;
- jax.jacfwd of lj.predict over the whole horizon, to 1e-12;
and G_nom against lj.predict and an independent numpy RK4.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj

try:
    from . import helpers
except ImportError:
    import helpers

FD_RTOL = 1e-6


@pytest.fixture(scope="module")
def predict_jit(prob):
    return jax.jit(lambda x, u, theta, w: lj.predict(prob, x, u, theta=theta, w=w))


def _cases(prob):
    rng = np.random.default_rng(7)
    out = [(np.asarray(prob.x0), np.full(prob.Np, 0.7105), None)]
    for _ in range(3):
        x = np.array([rng.uniform(20, 30), rng.uniform(3.5, 4.5), rng.uniform(0.02, 0.3)])
        out.append((x, rng.uniform(0.1, 1.5, prob.Np), None))
    out.append((np.array([26.0, 3.9, 0.06]), np.array([0.0, 1.6, 0.3, 1.2, 0.7]), np.array([80.0, 300.0])))
    return out


CASE_IDS = ["x0", "rand0", "rand1", "rand2", "other_w"]


def _rel_col_err(G, G_ref):
    """max over columns of ||G[:, j] - G_ref[:, j]|| / ||G_ref[:, j]|| (nonzero columns)."""
    num = np.linalg.norm(G - G_ref, axis=0)
    den = np.linalg.norm(G_ref, axis=0)
    assert np.all(den > 0)
    return np.max(num / den)


@pytest.fixture(scope="module")
def linearized(prob):
    out = []
    for x, u, w in _cases(prob):
        out.append((x, u, w, lj.linearize(prob, x, u, w)))
    return out


@pytest.mark.parametrize("i", range(5), ids=CASE_IDS)
def test_G_theta_matches_central_differences(prob, predict_jit, linearized, i):
    x, u, w, (G_nom, G_th, G_u) = linearized[i]
    w = prob.w if w is None else jnp.asarray(w)
    th0 = np.asarray(prob.theta_nom)
    G_fd = np.zeros((prob.Np, th0.size))
    Y = lambda th: np.asarray(predict_jit(jnp.asarray(x), jnp.asarray(u), jnp.asarray(th), w))
    for j in range(th0.size):
        h = 1e-3 * abs(th0[j])  # step relative to the parameter's own scale (0.1 .. 2000)
        e = np.zeros_like(th0)
        e[j] = h
        # fourth-order central stencil: truncation O(h^4), far below the tolerance
        G_fd[:, j] = (8 * (Y(th0 + e) - Y(th0 - e)) - (Y(th0 + 2 * e) - Y(th0 - 2 * e))) / (12 * h)
    assert G_th.shape == (prob.Np, 6)
    assert _rel_col_err(np.asarray(G_th), G_fd) <= FD_RTOL


@pytest.mark.parametrize("i", range(5), ids=CASE_IDS)
def test_G_u_matches_central_differences_and_is_lower_triangular(prob, predict_jit, linearized, i):
    x, u, w, (G_nom, G_th, G_u) = linearized[i]
    w = prob.w if w is None else jnp.asarray(w)
    G_u = np.asarray(G_u)
    G_fd = np.zeros((prob.Np, prob.Np))
    Y = lambda uu: np.asarray(predict_jit(jnp.asarray(x), jnp.asarray(uu), prob.theta_nom, w))
    h = 1e-3
    for j in range(prob.Np):
        e = np.zeros(prob.Np)
        e[j] = h
        G_fd[:, j] = (8 * (Y(u + e) - Y(u - e)) - (Y(u + 2 * e) - Y(u - 2 * e))) / (12 * h)
    assert G_u.shape == (prob.Np, prob.Np)
    # causality: exactly zero above the diagonal, nonzero (negative: more dilution, less X) on it
    assert np.all(np.triu(G_u, 1) == 0.0)
    assert np.all(np.diag(G_u) < 0)
    lower = np.tril(np.ones((prob.Np, prob.Np), bool))
    num = np.linalg.norm(np.where(lower, G_u - G_fd, 0.0), axis=0)
    den = np.linalg.norm(np.where(lower, G_fd, 0.0), axis=0)
    assert np.max(num / den) <= FD_RTOL
    # the FD upper triangle is zero to rounding (independent confirmation of causality)
    assert np.max(np.abs(np.triu(G_fd, 1))) <= 1e-9


@pytest.mark.parametrize("i", range(5), ids=CASE_IDS)
def test_G_nom_equals_predict_and_numpy(prob, predict_jit, linearized, i):
    x, u, w, (G_nom, _, _) = linearized[i]
    wj = prob.w if w is None else jnp.asarray(w)
    Y = np.asarray(predict_jit(jnp.asarray(x), jnp.asarray(u), prob.theta_nom, wj))
    np.testing.assert_allclose(np.asarray(G_nom), Y, rtol=1e-13, atol=0)
    Y_np = helpers.droop_predict_batch(x, u[None], np.asarray(wj), np.asarray(prob.theta_nom), prob.Td,
                                       prob.n_sub)[0]
    np.testing.assert_allclose(np.asarray(G_nom), Y_np, rtol=1e-12)


@pytest.fixture(scope="module")
def jacfwd_predict(prob):
    return jax.jit(jax.jacfwd(lambda x, uu, th, w: lj.predict(prob, x, uu, theta=th, w=w), argnums=(1, 2)))


@pytest.mark.parametrize("i", range(5), ids=CASE_IDS)
def test_equals_jacfwd_of_predict_over_whole_horizon(prob, linearized, jacfwd_predict, i):
    """The sample-parallel chain rule equals one jacfwd through the full rollout."""
    x, u, w, (G_nom, G_th, G_u) = linearized[i]
    wj = prob.w if w is None else jnp.asarray(w)
    J_u, J_th = (np.asarray(a) for a in jacfwd_predict(jnp.asarray(x), jnp.asarray(u), prob.theta_nom, wj))
    assert _rel_col_err(np.asarray(G_th), J_th) <= 1e-12
    assert np.max(np.abs(np.asarray(G_u) - J_u)) <= 1e-12 * np.max(np.abs(J_u))


@pytest.mark.parametrize("Np", [1])
def test_other_horizons(Np):
    prob = lj.paper_problem(Np=Np)
    u = jnp.linspace(0.5, 0.9, Np)
    G_nom, G_th, G_u = lj.linearize(prob, prob.x0, u)
    assert G_nom.shape == (Np,) and G_th.shape == (Np, 6) and G_u.shape == (Np, Np)
    J_u, J_th = jax.jacfwd(lambda uu, th: lj.predict(prob, prob.x0, uu, theta=th), argnums=(0, 1))(u, prob.theta_nom)
    np.testing.assert_allclose(np.asarray(G_u), np.asarray(J_u), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(G_th), np.asarray(J_th), rtol=1e-11, atol=1e-16)
    assert np.all(np.triu(np.asarray(G_u), 1) == 0.0)


def test_linearize_under_jit_and_vmap(prob, linearized):
    """linearize is traceable: jit/vmap over states give the same matrices."""
    xs = np.stack([c[0] for c in linearized[:4]])
    us = np.stack([c[1] for c in linearized[:4]])
    G_nom, G_th, G_u = jax.jit(jax.vmap(lambda x, u: lj.linearize(prob, x, u)))(jnp.asarray(xs), jnp.asarray(us))
    for k in range(4):
        ref = linearized[k][3]
        np.testing.assert_allclose(np.asarray(G_nom[k]), np.asarray(ref[0]), rtol=1e-13)
        np.testing.assert_allclose(np.asarray(G_th[k]), np.asarray(ref[1]), rtol=1e-11, atol=1e-16)
        np.testing.assert_allclose(np.asarray(G_u[k]), np.asarray(ref[2]), rtol=1e-11, atol=1e-16)


def test_check_grads_of_predict(prob):
    """jax.test_util.check_grads (forward and reverse mode against its own finite
    differences) on the prediction, with theta in relative units (theta = theta_nom * s)."""
    from jax.test_util import check_grads

    x = jnp.asarray(prob.x0)
    f = jax.jit(lambda u, s: lj.predict(prob, x, u, theta=prob.theta_nom * s))
    check_grads(f, (jnp.full(prob.Np, 0.7), jnp.ones(6)), order=1, modes=["fwd", "rev"], eps=1e-4,
                atol=1e-6, rtol=1e-6)
