"""The do-mpc CSTR model (lrmpc_jax.cases.cstr) and the numpy/scipy NMPC reference (tests/reference_mpc.py).

- the JAX right-hand sides (physical and scaled) against the independent numpy
  transcription in reference_mpc.py;
- one sample of the package's RK4 (vector input, empty w) against solve_ivp;
- the problem data (CSTR_DATA) and the parameter-sign facts behind
  ``theta_increases_output=None``;
- the reference NMPC / min-max NMPC on the CSTR: feasible, bound-respecting,
  locally optimal, consistent derivatives.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from lrmpc_jax.cases import cstr as C
from lrmpc_jax.integrate import step_sample
from tests import reference_mpc as R

D = C.CSTR_DATA
W0 = jnp.zeros(0)  # nw = 0: the empty exogenous input


def _random_points(n, seed):
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(0.1, 2.0, n), rng.uniform(0.1, 2.0, n),
                         rng.uniform(50.0, 150.0, n), rng.uniform(50.0, 140.0, n)])
    u = np.column_stack([rng.uniform(5.0, 100.0, n), rng.uniform(-8500.0, 0.0, n)])
    th = rng.uniform(0.9, 1.1, (n, 2))
    return x, u, th


def _assert_close_terms(a, b, rtol=1e-12):
    """rtol on every entry, with an absolute floor of rtol * (typical size of that component)
    for entries that are small through cancellation."""
    a, b = np.asarray(a), np.asarray(b)
    scale = np.abs(b).max(axis=0, keepdims=True)
    err = np.abs(a - b) / (np.abs(b) + scale)
    assert a.shape == b.shape and err.max() <= rtol, f"max scaled error {err.max():.3g} > {rtol}"


# ----------------------------------------------------------------------------- right-hand sides
def test_physical_rhs_matches_numpy_transcription():
    x, u, th = _random_points(200, 0)
    got = np.asarray(jax.jit(jax.vmap(C.cstr_rhs_physical))(jnp.asarray(x), jnp.asarray(u), jnp.asarray(th)))
    want = np.array([R.cstr_rhs_np(xi, ui, ti) for xi, ui, ti in zip(x, u, th, strict=True)])
    _assert_close_terms(got, want)
    # the vectorised numpy call (used by the reference's batched rollouts) is the same function
    np.testing.assert_allclose(R.cstr_rhs_np(x.T, u.T, th.T).T, want, rtol=1e-15, atol=0)


def test_scaled_rhs_matches_numpy_and_physical():
    x, u, th = _random_points(200, 1)
    xs, us = C.scale_x(x), C.scale_u(u)
    np.testing.assert_allclose(xs[:, 2:] * 100.0, x[:, 2:], rtol=1e-15)
    np.testing.assert_allclose(us * np.array([100.0, 2000.0]), u, rtol=1e-15)
    np.testing.assert_allclose(C.unscale_x(xs), x, rtol=1e-15)
    np.testing.assert_allclose(C.unscale_u(us), u, rtol=1e-15)
    rhs = jax.jit(jax.vmap(lambda a, b, t: C.CSTR.rhs(a, b, W0, t)))
    got = np.asarray(rhs(jnp.asarray(xs), jnp.asarray(us), jnp.asarray(th)))
    want = np.array([R.cstr_rhs_np_scaled(a, b, t) for a, b, t in zip(xs, us, th, strict=True)])
    _assert_close_terms(got, want)
    phys = np.array([R.cstr_rhs_np(a, b, t) for a, b, t in zip(x, u, th, strict=True)])
    _assert_close_terms(got, phys / np.asarray(C.X_SCALE))
    # output C_b is the same entry in both variable sets
    assert float(C.CSTR.output(jnp.asarray(xs[0]))) == x[0, 1]


def test_model_sizes_empty_w_and_physical_checks():
    m = C.CSTR
    assert (m.nx, m.nu, m.ny, m.nw, m.ntheta) == (4, 2, 1, 0, 2)
    assert m.measured_output_index == 1 and m.theta_increases_output is None
    m.check_state("x0", D.x0_scaled)
    with pytest.raises(ValueError, match="non-physical"):
        m.check_state("x", np.array([-0.1, 0.5, 1.3, 1.3]))
    # jit + grad through the empty w
    f = jax.jit(lambda x, u: jnp.sum(m.rhs(x, u, W0, jnp.ones(2))))
    g = jax.grad(f, argnums=(0, 1))(jnp.asarray(D.x0_scaled), jnp.array([0.3, -3.0]))
    assert all(bool(jnp.all(jnp.isfinite(gi))) for gi in g)


# ----------------------------------------------------------------------------- one sample of RK4
_step = jax.jit(lambda x, u, th: step_sample(C.CSTR.rhs, x, u, W0, th, D.Td, D.n_sub))


@pytest.mark.parametrize("u_phys", [(30.0, -6000.0), (5.0, -8500.0), (100.0, 0.0), (60.0, -2000.0)])
def test_rk4_sample_matches_solve_ivp(u_phys):
    rng = np.random.default_rng(2)
    us = C.scale_u(np.asarray(u_phys))
    for i, x_phys in enumerate([np.asarray(D.x0), *_random_points(3, 3)[0]]):
        th = np.array([1.0, 1.0]) if i == 0 else rng.uniform(0.95, 1.1, 2)
        xs = C.scale_x(x_phys)
        got = np.asarray(_step(jnp.asarray(xs), jnp.asarray(us), jnp.asarray(th)))
        for method in ("Radau", "DOP853"):
            sol = solve_ivp(lambda t, z: R.cstr_rhs_np_scaled(z, us, th), (0.0, D.Ts), xs, method=method,
                            rtol=1e-12, atol=1e-14)
            assert sol.success
            np.testing.assert_allclose(got, sol.y[:, -1], rtol=2e-6)
        # the reference's numpy RK4 is the same discretisation to rounding
        ref = R.rk4_sample(R.cstr_rhs_np_scaled, xs, us, th, D.Ts, D.n_sub)
        np.testing.assert_allclose(got, ref, rtol=1e-12)


# ----------------------------------------------------------------------------- data and parameter signs
def test_cstr_data():
    assert D.Ts == 0.005 and D.Np == 20 and D.Ts / D.Td == D.n_sub
    assert np.all(np.asarray(D.x_min) <= np.asarray(D.x0)) and np.all(np.asarray(D.x0) <= np.asarray(D.x_max))
    np.testing.assert_allclose(D.u_min_scaled, [0.05, -4.25])
    np.testing.assert_allclose(D.u_max_scaled, [1.0, 0.0])
    np.testing.assert_allclose(D.x_soft_max_scaled[2], 1.4)
    np.testing.assert_allclose(D.soft_penalty_scaled, [0, 0, 1e4, 0])
    # do-mpc's rterm acts on its scaled inputs, which are this model's inputs
    np.testing.assert_allclose(D.rate_weight_scaled, [0.1, 1e-3])
    np.testing.assert_allclose(D.rate_weight_physical, [0.1 / 100**2, 1e-3 / 2000**2])
    np.testing.assert_array_equal(D.output_weight(4), np.eye(4))
    sc = D.scenarios()
    assert sc.shape == (9, 2) and np.array_equal(sc[0], [1.0, 1.0])
    lo = np.asarray(D.theta_nom) - np.asarray(D.dtheta_max)
    hi = np.asarray(D.theta_nom) + np.asarray(D.dtheta_max)
    np.testing.assert_allclose(sc.min(axis=0), lo)
    np.testing.assert_allclose(sc.max(axis=0), hi)


def _cb_horizon(theta, u_phys, steps=20):
    x = jnp.asarray(D.x0_scaled)
    us = jnp.asarray(C.scale_u(np.asarray(u_phys)))
    ys = []
    for _ in range(steps):
        x = _step(x, us, jnp.asarray(theta))
        ys.append(float(x[1]))
    return np.array(ys)


def test_theta_signs_depend_on_operating_point():
    """beta always raises C_b; alpha's sign flips, hence theta_increases_output=None."""
    signs = {}
    for u in [(30.0, -6000.0), (100.0, 0.0)]:
        y0 = _cb_horizon([1.0, 1.0], u)
        assert np.all(_cb_horizon([1.0, 1.1], u) > y0)
        signs[u] = np.sign(_cb_horizon([1.05, 1.0], u) - y0)
    assert np.all(signs[(30.0, -6000.0)] > 0) and np.all(signs[(100.0, 0.0)] < 0)


# ----------------------------------------------------------------------------- the numpy/scipy reference
def _spec(Np, **kw):
    base = dict(f=R.cstr_rhs_np_scaled, Ts=D.Ts, n_sub=D.n_sub, Np=Np, nu=2, nx=4,
                u_min=D.u_min_scaled, u_max=D.u_max_scaled, x_min=D.x_min_scaled, x_max=D.x_max_scaled,
                output=lambda x: x[1], ny=1, W=D.output_weight(Np), R=D.rate_weight_scaled,
                x_soft_max=D.x_soft_max_scaled, soft_penalty=D.soft_penalty_scaled,
                derivative="complex", vectorized=True)
    base.update(kw)
    return R.NMPCSpec(**base)


U_PREV = C.scale_u(np.array([30.0, -6000.0]))


def test_reference_derivatives_central_vs_complex():
    rng = np.random.default_rng(4)
    u = np.tile(U_PREV, 5) + 0.05 * rng.standard_normal(10)
    pc = R._Predictor(_spec(5), D.x0_scaled, [1.0, 1.0])
    pf = R._Predictor(_spec(5, derivative="central", vectorized=False), D.x0_scaled, [1.0, 1.0])
    Xc, Yc, JXc, JYc = pc.jac(u)
    Xf, Yf, JXf, JYf = pf.jac(u)
    np.testing.assert_allclose(Xc, Xf, rtol=1e-14)
    np.testing.assert_allclose(JXc, JXf, rtol=1e-7, atol=1e-9 * np.abs(JXc).max())
    np.testing.assert_allclose(JYc, JYf, rtol=1e-7, atol=1e-9 * np.abs(JYc).max())


def _check_bounds(spec, sol, x_min, x_max):
    U, X = sol.u, sol.x
    assert np.all(U >= spec.u_min - 1e-12) and np.all(U <= spec.u_max + 1e-12)
    assert np.all(X >= x_min - 1e-9) and np.all(X <= x_max + 1e-9)


def _perturbation_check(spec, sol, x0, theta, y_ref, u_prev, n=30, seed=5):
    """No small feasible perturbation of the reference optimum lowers the cost."""
    rng = np.random.default_rng(seed)
    J0 = R.nmpc_cost(spec, x0, sol.u, theta, 0.0, y_ref, u_prev)
    for _ in range(n):
        U = np.clip(sol.u + 1e-3 * rng.standard_normal(sol.u.shape), spec.u_min, spec.u_max)
        if R.constraint_violation(spec, x0, U, [theta]) > 0:
            continue
        assert R.nmpc_cost(spec, x0, U, theta, 0.0, y_ref, u_prev) >= J0 - 1e-12 * max(J0, 1.0)


def test_reference_nmpc_on_cstr_from_x0():
    spec = _spec(5)
    x0, th = D.x0_scaled, np.array([1.0, 1.0])
    sol = R.solve_nmpc(spec, x0, th, u_ref=0.0, y_ref=D.y_ref, u_prev=U_PREV, n_random=0)
    assert sol.status == "optimal", sol.runs
    assert sol.max_violation <= 1e-12 and sol.n_at_best >= 2
    _check_bounds(spec, sol, D.x_min_scaled, D.x_max_scaled)
    np.testing.assert_allclose(sol.cost, R.nmpc_cost(spec, x0, sol.u, th, 0.0, D.y_ref, U_PREV), rtol=1e-14)
    X, Y = R.predict(spec, x0, sol.u, th)
    np.testing.assert_allclose(sol.x, X)
    np.testing.assert_allclose(Y[:, 0], X[:, 1])
    # tracking improves on holding u_prev
    assert sol.cost < R.nmpc_cost(spec, x0, np.tile(U_PREV, (5, 1)), th, 0.0, D.y_ref, U_PREV)
    _perturbation_check(spec, sol, x0, th, D.y_ref, U_PREV)


def test_reference_nmpc_active_soft_and_hard_constraints():
    """T_R starts at 141 degC with the soft bound moved to 136 and T_K <= 129: the slack is
    active (penalty in the cost) and the hard bound is respected."""
    x_max = D.x_max_scaled.copy()
    x_max[3] = 1.29
    soft = D.x_soft_max_scaled.copy()
    soft[2] = 1.36
    spec = _spec(4, x_max=x_max, x_soft_max=soft)
    x0 = C.scale_x(np.array([0.8, 0.5, 141.0, 128.0]))
    th = np.array([1.0, 1.0])
    sol = R.solve_nmpc(spec, x0, th, 0.0, D.y_ref, U_PREV, n_random=0)
    assert sol.status == "optimal", sol.runs
    _check_bounds(spec, sol, D.x_min_scaled, x_max)
    viol = np.maximum(sol.x[:, 2] - 1.36, 0.0)
    assert viol[0] > 1e-3  # the first prediction cannot get below 136 degC
    no_pen = _spec(4, x_max=x_max, x_soft_max=None, soft_penalty=None)
    J_track = R.nmpc_cost(no_pen, x0, sol.u, th, 0.0, D.y_ref, U_PREV)
    np.testing.assert_allclose(sol.cost - J_track, 1e4 * viol.sum(), rtol=1e-10)
    _perturbation_check(spec, sol, x0, th, D.y_ref, U_PREV, n=20)


def test_reference_minmax_on_cstr():
    Np = 3
    spec = _spec(Np)
    x0 = D.x0_scaled
    thetas = np.array([[1.05, 1.1], [0.95, 0.9]])
    starts = [np.tile(U_PREV, (Np, 1)), np.tile(0.5 * (spec.u_min + spec.u_max), (Np, 1))]
    mm = R.solve_minmax(spec, x0, thetas, 0.0, D.y_ref, U_PREV, starts=starts)
    assert mm.status == "optimal", mm.runs
    _check_bounds(spec, mm, D.x_min_scaled, D.x_max_scaled)
    assert R.constraint_violation(spec, x0, mm.u, thetas) <= 1e-12
    np.testing.assert_allclose(mm.cost, R.minmax_cost(spec, x0, mm.u, thetas, 0.0, D.y_ref, U_PREV), rtol=1e-14)
    np.testing.assert_allclose(mm.scenario_costs.max(), mm.cost)
    for th in thetas:
        nom = R.solve_nmpc(spec, x0, th, 0.0, D.y_ref, U_PREV, starts=starts)
        assert nom.status == "optimal"
        # lower bound: no input does better on scenario th than its own optimum
        assert mm.cost >= nom.cost - 1e-12
        # the min-max input is at least as good in the worst case as each nominal one
        assert mm.cost <= R.minmax_cost(spec, x0, nom.u, thetas, 0.0, D.y_ref, U_PREV) + 1e-12


def test_reference_nmpc_matches_least_squares_on_linear_mimo_model():
    """A linear 2-input 2-output model, bounds inactive: the optimum solves the normal equations
    (checks the time-major weights, the rate penalty with u_prev and the generic, non-vectorised,
    finite-difference path)."""
    A = np.array([[-1.0, 0.3], [0.0, -2.0]])
    B = np.array([[1.0, 0.2], [0.0, 0.5]])
    Cm = np.array([[1.0, 0.0], [0.5, 1.0]])
    Np, nu = 3, 2
    f = lambda x, u, th: A @ x + th[0] * (B @ u)
    rng = np.random.default_rng(6)
    Vd = np.kron(np.eye(Np), np.diag([0.1, 0.3]))
    Wd = np.kron(np.diag([1.0, 2.0, 3.0]), np.diag([1.0, 0.5]))
    Rr = np.array([0.2, 0.05])
    spec = R.NMPCSpec(f=f, Ts=0.2, n_sub=4, Np=Np, nu=nu, nx=2, u_min=[-50.0, -50.0], u_max=[50.0, 50.0],
                      output=lambda x: Cm @ x, ny=2, V=Vd, W=Wd, R=Rr, derivative="central")
    x0, th = np.array([0.3, -0.2]), np.array([1.2])
    u_ref, y_ref, u_prev = rng.standard_normal((Np, nu)), rng.standard_normal((Np, 2)), np.array([0.4, -0.1])
    sol = R.solve_nmpc(spec, x0, th, u_ref, y_ref, u_prev, starts=[np.zeros((Np, nu))])
    assert sol.status == "optimal"
    # Y = G vec(U) + y_free (affine: RK4 of a linear ODE)
    y_free = R.predict(spec, x0, np.zeros((Np, nu)), th)[1].reshape(-1)
    G = np.column_stack([R.predict(spec, x0, e.reshape(Np, nu), th)[1].reshape(-1) - y_free for e in np.eye(Np * nu)])
    Dm = np.kron(np.eye(Np) - np.eye(Np, k=-1), np.eye(nu))
    d0 = np.concatenate([u_prev, np.zeros((Np - 1) * nu)])
    Rt = np.diag(np.tile(Rr, Np))
    H = Vd + G.T @ Wd @ G + Dm.T @ Rt @ Dm
    g = Vd @ u_ref.reshape(-1) + G.T @ Wd @ (y_ref.reshape(-1) - y_free) + Dm.T @ Rt @ d0
    u_star = np.linalg.solve(H, g)
    # SLSQP stops on the cost (ftol 1e-14): the cost is exact to ~1e-14, u to ~sqrt of that
    np.testing.assert_allclose(sol.u.reshape(-1), u_star, rtol=1e-6, atol=1e-7)
    J_star = R.nmpc_cost(spec, x0, u_star.reshape(Np, nu), th, u_ref, y_ref, u_prev)
    assert J_star * (1.0 - 1e-14) <= sol.cost <= J_star * (1.0 + 1e-12)
    assert np.all(np.abs(sol.u) < 50.0)
