"""lj.solve_box_qp against exact enumeration, jaxopt.BoxCDQP, KKT and finite differences.

    min_{lo <= z <= hi}  1/2 z'Pz + q'z + 1/2 sum_i (R_i z - s_i)^2 / d_i

- without penalty rows, and with them (d in {1, 1e-3, 1e-6}) against
  tests/helpers.enumerate_box_qp (all 3^n active sets) of the folded problem
  P + R'D^-1 R, q - R'D^-1 s;
- tiny d (1e-12) against the equality-constrained limit R z = s, also solved by
  enumeration (helpers.enumerate_box_qp_eq);
- a few well-conditioned instances against jaxopt.BoxCDQP;
- KKT residual, status on maxiter=1, gradient through the QP, vmap.
"""

import importlib

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import jaxopt
import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax import RESULTS

try:
    from . import helpers
except ImportError:
    import helpers

N_SEEDS = 8
KINDS = ["box", "shifted", "inf", "pinned"]
# (n, m) shapes with penalty rows (one compilation each, shared by the tests)
PENALTY_SHAPES = [(3, 1), (4, 2), (6, 3)]


def random_qp(rng, n, kind="box"):
    """A random strictly convex box QP; ``kind`` picks the box."""
    M = rng.normal(size=(n, n))
    P = M @ M.T + 0.1 * np.eye(n)
    q = rng.normal(scale=3.0, size=n)
    lo = -rng.uniform(0.1, 1.5, n)
    hi = rng.uniform(0.1, 1.5, n)
    if kind == "shifted":  # the box need not contain 0
        c = rng.uniform(-2.0, 2.0, n)
        lo, hi = lo + c, hi + c
    elif kind == "inf":  # some one-sided / free variables
        lo[rng.random(n) < 0.4] = -np.inf
        hi[rng.random(n) < 0.4] = np.inf
    elif kind == "pinned":  # one variable with lo == hi
        k = rng.integers(n)
        lo[k] = hi[k] = rng.uniform(-1.0, 1.0)
    return P, q, lo, hi


def penalty_rows(rng, n, m, lo, hi):
    """R [m, n] and s = R z_feas with z_feas inside the box (so R z = s is feasible)."""
    R = rng.normal(size=(m, n))
    lo_f = np.where(np.isfinite(lo), lo, -1.0)
    hi_f = np.where(np.isfinite(hi), hi, 1.0)
    z_feas = lo_f + rng.uniform(0.2, 0.8, n) * (hi_f - lo_f)
    return R, R @ z_feas


def kkt_residual(P, q, lo, hi, z, R=None, mu=None):
    """inf-norm of z - clip(z - grad, lo, hi) with grad = Pz + q + R'mu."""
    g = P @ z + q
    if R is not None:
        g = g + R.T @ mu
    return np.max(np.abs(z - np.clip(z - g, lo, hi)))


def _check_solution(sol, P, q, lo, hi, z_ref, f_ref, R=None, s=None, d=None, ztol=1e-9):
    z = np.asarray(sol.z)
    assert bool(sol.converged) and int(sol.status) == RESULTS.SUCCESSFUL
    assert np.all(z >= lo) and np.all(z <= hi)  # exactly inside the box
    scale = 1.0 + np.max(np.abs(z_ref))
    assert np.max(np.abs(z - z_ref)) <= ztol * scale, (z, z_ref)
    if R is None:
        f = 0.5 * z @ P @ z + q @ z
        assert abs(f - f_ref) <= 1e-11 * (1.0 + abs(f_ref))
        assert kkt_residual(P, q, lo, hi, z) <= 1e-9 * (1.0 + np.abs(q).max())
    else:
        mu = np.asarray(sol.mu)
        # the multipliers are the penalty residuals (R z - s)/d
        np.testing.assert_allclose(mu * d, R @ z - s, atol=1e-12 * (1 + np.abs(s).max()))
        assert kkt_residual(P, q, lo, hi, z, R, mu) <= 1e-9 * (1.0 + np.abs(q).max() + np.abs(mu).max())
    assert float(sol.kkt_error) <= 1e-9 * (1.0 + np.abs(q).max())


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6])
@pytest.mark.parametrize("kind", KINDS)
def test_matches_enumeration(n, kind):
    for seed in range(N_SEEDS):
        rng = np.random.default_rng([n, seed, KINDS.index(kind)])
        P, q, lo, hi = random_qp(rng, n, kind)
        z_ref, f_ref = helpers.enumerate_box_qp(P, q, lo, hi)
        sol = lj.solve_box_qp(P, q, lo, hi)
        _check_solution(sol, P, q, lo, hi, z_ref, f_ref)


@pytest.mark.parametrize("n, m", PENALTY_SHAPES)
def test_penalty_rows_match_enumeration(n, m):
    for seed in range(N_SEEDS):
        rng = np.random.default_rng([n, m, seed, 17])
        P, q, lo, hi = random_qp(rng, n, "box")
        R, s = penalty_rows(rng, n, m, lo, hi)
        s = s + rng.normal(scale=0.5, size=m)  # the penalised residual need not vanish
        for d0 in (1.0, 1e-3, 1e-6):
            d = d0 * rng.uniform(0.5, 2.0, m)
            H = P + R.T @ (R / d[:, None])
            g = q - R.T @ (s / d)
            z_ref, f_ref = helpers.enumerate_box_qp(H, g, lo, hi)
            sol = lj.solve_box_qp(P, q, lo, hi, R=R, s=s, d=d)
            _check_solution(sol, P, q, lo, hi, z_ref, f_ref, R, s, d, ztol=1e-8)


@pytest.mark.parametrize("n, m", PENALTY_SHAPES)
def test_tiny_penalty_width_tends_to_equality_constrained_qp(n, m):
    """d = 1e-12: the solution is the box QP with the equality R z = s (to O(d))."""
    for seed in range(N_SEEDS):
        rng = np.random.default_rng([n, m, seed, 99])
        P, q, lo, hi = random_qp(rng, n, "box")
        R, s = penalty_rows(rng, n, m, lo, hi)
        z_eq, f_eq = helpers.enumerate_box_qp_eq(P, q, lo, hi, R, s)
        assert z_eq is not None
        for d0 in (1e-9, 1e-12):
            d = np.full(m, d0)
            sol = lj.solve_box_qp(P, q, lo, hi, R=R, s=s, d=d)
            z = np.asarray(sol.z)
            assert bool(sol.converged)
            assert np.all(z >= lo) and np.all(z <= hi)
            assert np.max(np.abs(z - z_eq)) <= 1e-7, (d0, z, z_eq)
            assert np.max(np.abs(R @ z - s)) <= 1e-7
            f = 0.5 * z @ P @ z + q @ z
            assert abs(f - f_eq) <= 1e-7 * (1.0 + abs(f_eq))
            # KKT with the solver's multipliers (forming (Rz - s)/d would lose all digits)
            mu = np.asarray(sol.mu)
            assert kkt_residual(P, q, lo, hi, z, R, mu) <= 1e-9 * (1.0 + np.abs(q).max() + np.abs(mu).max())


@pytest.mark.parametrize("seed", range(4))
def test_matches_jaxopt_boxcdqp(seed):
    """Well-conditioned instances (eigenvalues in [0.5, 2]) against jaxopt's coordinate descent."""
    n = 5
    rng = np.random.default_rng([seed, 5])
    Qm, _ = np.linalg.qr(rng.normal(size=(n, n)))
    P = Qm @ np.diag(rng.uniform(0.5, 2.0, n)) @ Qm.T
    q = rng.normal(scale=2.0, size=n)
    lo, hi = -np.ones(n), np.ones(n)
    ref = jaxopt.BoxCDQP(tol=1e-13, maxiter=20000).run(jnp.zeros(n), params_obj=(jnp.asarray(P), jnp.asarray(q)),
                                                         params_ineq=(jnp.asarray(lo), jnp.asarray(hi))).params
    sol = lj.solve_box_qp(P, q, lo, hi)
    assert bool(sol.converged)
    np.testing.assert_allclose(np.asarray(sol.z), np.asarray(ref), atol=1e-9)


def test_maxiter_reached_is_reported():
    """All n bounds must be activated one per iteration from z0 = 0: maxiter=1 cannot finish."""
    n = 4
    P, q, lo, hi = np.eye(n), -10.0 * np.arange(1, n + 1), -np.ones(n), np.ones(n)
    sol = lj.solve_box_qp(P, q, lo, hi, maxiter=1)
    assert not bool(sol.converged)
    assert int(sol.status) == RESULTS.QP_NOT_CONVERGED
    assert int(sol.iterations) == 1
    z = np.asarray(sol.z)
    assert np.all(np.isfinite(z)) and np.all(z >= lo) and np.all(z <= hi)
    full = lj.solve_box_qp(P, q, lo, hi)
    assert bool(full.converged) and int(full.status) == RESULTS.SUCCESSFUL
    np.testing.assert_array_equal(np.asarray(full.z), hi)
    assert int(full.iterations) > 1


def test_warm_start_gives_same_answer():
    rng = np.random.default_rng(3)
    for _ in range(5):
        P, q, lo, hi = random_qp(rng, 5)
        cold = lj.solve_box_qp(P, q, lo, hi)
        warm = lj.solve_box_qp(P, q, lo, hi, z0=np.asarray(cold.z))
        np.testing.assert_allclose(np.asarray(warm.z), np.asarray(cold.z), atol=1e-12)
        assert int(warm.iterations) <= int(cold.iterations)
        # from a random point (outside the box too: clipped)
        other = lj.solve_box_qp(P, q, lo, hi, z0=rng.normal(scale=3.0, size=5))
        np.testing.assert_allclose(np.asarray(other.z), np.asarray(cold.z), atol=1e-12)


def _strictly_complementary_instance(rng, n):
    """An instance whose active set survives small perturbations of q."""
    while True:
        P, q, lo, hi = random_qp(rng, n)
        z, _ = helpers.enumerate_box_qp(P, q, lo, hi)
        g = P @ z + q
        free = (z > lo + 1e-3) & (z < hi - 1e-3)
        at_bound = ~free
        if free.any() and at_bound.any() and np.all(np.abs(g[at_bound]) > 1e-2) and \
                np.all(np.isclose(z[at_bound], lo[at_bound]) | np.isclose(z[at_bound], hi[at_bound])):
            return P, q, lo, hi, z, free


def test_gradient_wrt_q_matches_finite_differences():
    rng = np.random.default_rng(11)
    n = 5
    P, q, lo, hi, z_star, free = _strictly_complementary_instance(rng, n)
    f = lambda qq: lj.solve_box_qp(P, qq, lo, hi).z
    J = np.asarray(jax.jacobian(f)(jnp.asarray(q)))
    h = 1e-6
    J_fd = np.stack([(np.asarray(f(q + h * e)) - np.asarray(f(q - h * e))) / (2 * h) for e in np.eye(n)], axis=1)
    np.testing.assert_allclose(J, J_fd, atol=1e-7)
    # closed form with the active set fixed: dz_F/dq_F = -P_FF^{-1}, zero on the bound rows/columns
    J_cf = np.zeros((n, n))
    J_cf[np.ix_(free, free)] = -np.linalg.inv(P[np.ix_(free, free)])
    np.testing.assert_allclose(J, J_cf, atol=1e-12)


def test_gradient_wrt_penalty_data_matches_finite_differences():
    rng = np.random.default_rng(12)
    n, m = 4, 2
    P, q, lo, hi, _, _ = _strictly_complementary_instance(rng, n)
    R, s = penalty_rows(rng, n, m, lo, hi)
    d = np.array([0.3, 0.05])

    def f(ss, dd):
        return lj.solve_box_qp(P, q, lo, hi, R=R, s=ss, d=dd).z

    z0 = np.asarray(f(s, d))
    Js, Jd = (np.asarray(a) for a in jax.jacobian(f, argnums=(0, 1))(jnp.asarray(s), jnp.asarray(d)))
    h = 1e-6
    for k in range(m):
        e = np.eye(m)[k]
        np.testing.assert_allclose(Js[:, k], (np.asarray(f(s + h * e, d)) - np.asarray(f(s - h * e, d))) / (2 * h),
                                   atol=1e-7)
        np.testing.assert_allclose(Jd[:, k], (np.asarray(f(s, d + h * e)) - np.asarray(f(s, d - h * e))) / (2 * h),
                                   atol=1e-6)
    assert np.all(np.isfinite(z0))


def test_vmap_over_a_batch_equals_loop():
    rng = np.random.default_rng(21)
    n, m, B = 4, 2, 12
    inst = [random_qp(rng, n) for _ in range(B)]
    Ps, qs, los, his = (np.stack([a[i] for a in inst]) for i in range(4))
    Rs = rng.normal(size=(B, m, n))
    ss = rng.normal(size=(B, m))
    ds = np.exp(rng.uniform(np.log(1e-10), 0.0, size=(B, m)))
    batched = jax.vmap(lambda P, q, lo, hi, R, s, d: lj.solve_box_qp(P, q, lo, hi, R=R, s=s, d=d))(
        *(jnp.asarray(a) for a in (Ps, qs, los, his, Rs, ss, ds)))
    plain = jax.vmap(lambda P, q, lo, hi: lj.solve_box_qp(P, q, lo, hi))(*(jnp.asarray(a) for a in (Ps, qs, los, his)))
    for b in range(B):
        one = lj.solve_box_qp(Ps[b], qs[b], los[b], his[b], R=Rs[b], s=ss[b], d=ds[b])
        np.testing.assert_allclose(np.asarray(batched.z[b]), np.asarray(one.z), atol=1e-12)
        assert bool(batched.converged[b]) == bool(one.converged)
        assert int(batched.iterations[b]) == int(one.iterations)
        one_p = lj.solve_box_qp(Ps[b], qs[b], los[b], his[b])
        np.testing.assert_allclose(np.asarray(plain.z[b]), np.asarray(one_p.z), atol=1e-12)
    assert bool(jnp.all(batched.converged)) and bool(jnp.all(plain.converged))


def test_failure_cases_under_jit_report_status():
    """Inside jit no check runs: a singular P (a linear direction) still gives the exact
    minimiser, a NaN in the data gives status NONFINITE and a finite z in the box."""
    core = jax.jit(importlib.import_module("lrmpc_jax.solvers.qp").solve_box_qp_core)
    lo, hi = -jnp.ones(2), jnp.ones(2)
    # min 1/2 z0^2 + 0.5 z0 + z1 on the box: z = (-0.5, -1)
    sol = core(jnp.diag(jnp.array([1.0, 0.0])), jnp.array([0.5, 1.0]), lo, hi)
    np.testing.assert_allclose(np.asarray(sol.z), [-0.5, -1.0], atol=1e-14)
    assert bool(sol.converged)
    # P = 0: a linear program on the box, solved at a vertex
    sol = core(jnp.zeros((2, 2)), jnp.array([1.0, -1.0]), lo, hi)
    np.testing.assert_allclose(np.asarray(sol.z), [-1.0, 1.0])
    bad = core(jnp.eye(2), jnp.array([jnp.nan, 0.0]), lo, hi)
    assert not bool(bad.converged) and int(bad.status) == RESULTS.NONFINITE
    assert np.all(np.isfinite(np.asarray(bad.z))) and np.all(np.abs(np.asarray(bad.z)) <= 1.0)


@pytest.mark.parametrize("n, m", [(3, 2), (6, 3), (10, 5)])  # below and above UNROLL_MAX (unrolled / fori_loop)
def test_quasidefinite_elimination_matches_numpy(n, m):
    from lrmpc_jax.solvers.qp import UNROLL_MAX, _solve_quasidefinite

    assert (n + m <= UNROLL_MAX) == (n == 3)  # the shapes reach both code paths

    rng = np.random.default_rng(7 + n)
    B = 5
    Ks, rs = [], []
    for _ in range(B):
        L = rng.normal(size=(n, n))
        P = L @ L.T + 0.1 * np.eye(n)
        R = rng.normal(size=(m, n))
        D = np.diag(np.exp(rng.uniform(np.log(1e-8), 0.0, size=m)))
        Ks.append(np.block([[P, R.T], [R, -D]]))
        rs.append(rng.normal(size=n + m))
    Ks, rs = np.stack(Ks), np.stack(rs)
    ref = np.linalg.solve(Ks, rs[..., None])[..., 0]
    batched = np.asarray(jax.jit(jax.vmap(_solve_quasidefinite))(Ks, rs))
    for b in range(B):
        one = np.asarray(jax.jit(_solve_quasidefinite)(Ks[b], rs[b]))
        scale = np.abs(ref[b]).max() * np.linalg.cond(Ks[b])
        np.testing.assert_allclose(one, ref[b], atol=1e-13 * scale)
        np.testing.assert_array_equal(batched[b], one)  # vmapped: the same arithmetic per instance
