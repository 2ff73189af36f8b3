"""LRMPC with state constraints: robust tightening over the uncertainty ball.

References independent of the controller's code: sensitivities by jax.jacfwd of the
whole state prediction (not the package's chained substep Jacobians), sampling of the
ball, the exact worst case of tests/reference_rrls.py and scipy SLSQP on the robust
objective itself (no bilevel form, no lambda).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

import lrmpc_jax as lj
from lrmpc_jax import horizon, integrate

from . import reference_rrls as rr
from . import test_mimo as T

NP = T.NP


def _states(prob, x, z, th):
    xs, ys = integrate.rollout(prob.model, x, z.reshape(NP, 2), prob.w, th, prob.Td, prob.n_sub)
    return xs.reshape(-1)


#: the predicted states and their Jacobians w.r.t. the inputs and theta, jitted once for every case
#: (the problem and the state are arguments; op by op, each case compiled its rollouts again)
_pred = jax.jit(_states)
_pred_du = jax.jit(jax.jacfwd(_states, argnums=2))
_pred_dth = jax.jit(jax.jacfwd(_states, argnums=3))


def _data(prob, x, u_ref, y_ref, u_prev, gamma):
    """The LRMPC's linearised problem built independently: output and state sensitivities by
    jax.jacfwd of the whole rollout, the rate block, and the tightened rows x_{j,i} <= x_max_i."""
    z_ref = jnp.asarray(u_ref).reshape(-1)
    th = prob.theta_nom
    xj = jnp.asarray(x)
    X0 = np.asarray(_pred(prob, xj, z_ref, th))
    Xu = np.asarray(_pred_du(prob, xj, z_ref, th))
    Xt = np.asarray(_pred_dth(prob, xj, z_ref, th))
    # outputs are the states here (y = x)
    D, Rb = (np.asarray(a) for a in horizon.rate_matrices(prob))
    c = np.concatenate([u_prev, np.zeros(2 * NP - 2)])
    A = np.vstack([Xu, D])
    b = np.concatenate([np.asarray(y_ref).reshape(-1) - X0, c - D @ np.asarray(z_ref)])
    C = np.vstack([Xt, np.zeros((D.shape[0], 2))])
    W = np.block([[np.asarray(prob.W), np.zeros((2 * NP, 2 * NP))], [np.zeros((2 * NP, 2 * NP)), Rb]])
    xmax = np.tile(T.XMAX, NP)
    G = Xu
    h = xmax - X0 - gamma * np.linalg.norm(Xt, axis=1)
    lo = np.tile([0.0, 0.0], NP) - np.asarray(z_ref)
    hi = np.tile([0.6, 0.5], NP) - np.asarray(z_ref)
    return dict(A=A, b=b, C=C, W=W, V=np.asarray(prob.V), G=G, h=h, lo=lo, hi=hi, X0=X0, Xu=Xu, Xt=Xt, xmax=xmax)


@pytest.fixture(scope="module")
def prob():
    return T.make(R=np.diag([0.5, 0.3]), x_max=T.XMAX)


@pytest.fixture(scope="module")
def solved(prob):
    ctrl = lj.LRMPC(prob)
    gamma = float(np.linalg.norm(np.asarray(prob.dtheta_max)))
    out = []
    for x, u_ref, y_ref, u_prev in T.CON_CASES:
        sol = ctrl.solve(x, u_ref, y_ref, u_prev=u_prev)
        out.append((sol, _data(prob, x, u_ref, y_ref, u_prev, gamma), gamma, (x, u_ref, y_ref, u_prev)))
    return out


def test_tightening_holds_for_sampled_parameters(solved):
    """For 1000 dtheta in the ball (and its boundary), the linearised states stay below x_max."""
    rng = np.random.default_rng(0)
    for sol, d, gamma, (_, u_ref, _, _) in solved:
        assert bool(sol.converged), int(sol.status)
        z = np.asarray(sol.u).reshape(-1) - np.asarray(u_ref).reshape(-1)
        dirs = rng.normal(size=(1000, 2))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        radii = gamma * np.concatenate([np.ones(500), rng.uniform(size=500) ** 0.5])
        dth = dirs * radii[:, None]
        X = d["X0"][None] + (d["Xu"] @ z)[None] + dth @ d["Xt"].T
        assert np.max(X - d["xmax"][None]) <= 1e-9
        # the tightening is not conservative for the linearised model: on an active row the
        # worst-case dtheta (along the row's sensitivity) reaches the bound
        slack = d["h"] - d["G"] @ z
        k = int(np.argmin(slack))
        if slack[k] <= 1e-9:
            worst = d["X0"][k] + d["Xu"][k] @ z + gamma * np.linalg.norm(d["Xt"][k])
            assert abs(worst - d["xmax"][k]) <= 1e-8


def test_constraints_are_active_somewhere(solved):
    active = sum(bool(np.min(d["h"] - d["G"] @ (np.asarray(s.u).reshape(-1) - np.asarray(c[1]).reshape(-1))) <= 1e-8)
                 for s, d, _, c in solved)
    assert active >= 2


def _robust_reference(d, gamma, z0):
    """min_z z'Vz + max_{|xi| <= gamma} |Az - b + C xi|_W^2 over the box and G z <= h, by SLSQP
    on the robust objective itself (the exact inner max of reference_rrls.worst_case)."""
    def F(z):
        return z @ d["V"] @ z + rr.worst_case(z, d["A"], d["b"], d["C"], d["W"], gamma)

    cons = [{"type": "ineq", "fun": lambda z: d["h"] - d["G"] @ z, "jac": lambda z: -d["G"]}]
    best = None
    for start in (z0, np.zeros_like(z0), np.clip(z0, d["lo"], d["hi"]) * 0.5):
        r = minimize(F, start, method="SLSQP", bounds=list(zip(d["lo"], d["hi"])), constraints=cons,
                     options=dict(ftol=1e-15, maxiter=500))
        if best is None or r.fun < best.fun:
            best = r
    return best


def test_robust_value_matches_direct_minmax(solved):
    """The bilevel solution (lambda search + constrained QP, hard case included) reaches the
    minimum of the robust objective over the tightened set found by SLSQP, to 1e-7 relative."""
    hard = 0
    for sol, d, gamma, (_, u_ref, _, _) in solved:
        z = np.asarray(sol.u).reshape(-1) - np.asarray(u_ref).reshape(-1)
        F = z @ d["V"] @ z + rr.worst_case(z, d["A"], d["b"], d["C"], d["W"], gamma)
        ref = _robust_reference(d, gamma, z)
        assert np.all(d["G"] @ z <= d["h"] + 1e-9)
        assert F <= ref.fun * (1 + 1e-7) + 1e-12
        assert abs(float(sol.value) - F) <= 1e-7 * max(1.0, abs(F))
        rel_gap = (float(sol.lam) - float(sol.lam_min)) / float(sol.lam_min)
        hard += bool(sol.hard_case) and rel_gap < 1e-9
    assert hard >= 1  # at least one instance in the hard case lambda* = lambda_min


def test_zero_radius_is_the_linearised_nominal_constrained_qp(prob):
    """gamma = 0: the LRMPC input minimises the linearised nominal cost over the box and the
    untightened rows (an SLSQP solve of that convex QP)."""
    ctrl = lj.LRMPC(prob, gamma=0.0)
    for x, u_ref, y_ref, u_prev in T.CON_CASES[:3]:
        sol = ctrl.solve(x, u_ref, y_ref, u_prev=u_prev)
        d = _data(prob, x, u_ref, y_ref, u_prev, 0.0)
        def F(z):
            r = d["A"] @ z - d["b"]
            return z @ d["V"] @ z + r @ d["W"] @ r

        cons = [{"type": "ineq", "fun": lambda z: d["h"] - d["G"] @ z, "jac": lambda z: -d["G"]}]
        z_lr = np.asarray(sol.u).reshape(-1) - np.asarray(u_ref).reshape(-1)
        r = minimize(F, z_lr * 0.0, method="SLSQP", bounds=list(zip(d["lo"], d["hi"])), constraints=cons,
                     options=dict(ftol=1e-15, maxiter=500))
        np.testing.assert_allclose(z_lr, r.x, atol=1e-6)
        assert abs(F(z_lr) - r.fun) <= 1e-9 * max(1.0, r.fun)


def test_infeasible_tightened_constraints_are_reported(prob):
    tight = T.make(x_max=[0.3, 5.0])
    sol = lj.LRMPC(tight).solve(np.array([0.9, 1.0]), np.tile([0.35, 0.23], (NP, 1)), np.tile([1.0, 1.0], (NP, 1)))
    assert int(sol.status) == lj.RESULTS.INFEASIBLE and not bool(sol.converged)
    u = np.asarray(sol.u)
    assert np.all(np.isfinite(u)) and np.all(u >= 0) and np.all(u <= np.array([0.6, 0.5]) + 1e-12)


def test_soft_tightened_rows_equal_hard_when_feasible(prob):
    soft = T.make(R=np.diag([0.5, 0.3]), x_max=T.XMAX, x_soft=[1e5, 1e5])
    for x, u_ref, y_ref, u_prev in T.CON_CASES[:3]:
        a = lj.LRMPC(prob).solve(x, u_ref, y_ref, u_prev=u_prev)
        b = lj.LRMPC(soft).solve(x, u_ref, y_ref, u_prev=u_prev)
        assert bool(b.converged)
        np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), atol=1e-6)


def _lanes_equal_single(ctrl, xs, u_ref, y_ref, u_prev):
    """A vmapped batch of constrained solves equals the single solves lane by lane."""
    U, Y, up = jnp.asarray(u_ref), jnp.asarray(y_ref), jnp.asarray(u_prev)
    warm = ctrl.init_warm(U)
    one = lambda x: ctrl.solve_core(x, U, Y, None, warm, up)
    out = jax.jit(jax.vmap(one))(jnp.asarray(xs))
    g = jax.jit(one)
    for i, x in enumerate(xs):
        s = g(jnp.asarray(x))
        np.testing.assert_allclose(np.asarray(out.u[i]), np.asarray(s.u), rtol=0, atol=1e-9)
        assert abs(float(out.value[i]) - float(s.value)) <= 1e-9 * max(1.0, abs(float(s.value)))
        assert int(out.status[i]) == int(s.status) and int(out.iterations[i]) == int(s.iterations)
        assert bool(out.hard_case[i]) == bool(s.hard_case)
    return out


def test_vmapped_batch_equals_single_solves(prob):
    # lanes in the hard case and lanes that run the lambda search side by side
    x, u_ref, y_ref, u_prev = T.CON_CASES[0]
    rng = np.random.default_rng(3)
    xs = np.asarray(x) * (1.0 + 0.2 * rng.standard_normal((6, np.size(x))))
    out = _lanes_equal_single(lj.LRMPC(prob), xs, u_ref, y_ref, u_prev)
    assert np.all(np.isfinite(np.asarray(out.u)))


@pytest.mark.slow  # one more compilation of the CSTR LRMPC (~30 s)
def test_cstr_vmapped_batch_of_48_equals_single_solves():
    # a batch above ~40 used to stall for minutes in jaxlib's batched LAPACK kernels
    from lrmpc_jax.cases import cstr as cs

    p = cs.cstr_problem()
    u_ref, y_ref = (np.asarray(a) for a in p.references(p, 1))
    rng = np.random.default_rng(0)
    xs = np.asarray(p.x0) * (1.0 + 0.01 * rng.standard_normal((48, 4)))
    out = _lanes_equal_single(lj.LRMPC(p), xs, u_ref[:p.Np], y_ref[:p.Np], u_ref[0])
    assert np.all(np.asarray(out.status) == lj.RESULTS.SUCCESSFUL)
