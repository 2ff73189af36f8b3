"""lj.NMPC against scipy.optimize.minimize (SLSQP, multi-start) on an independent numpy cost.

    min_{0 <= u <= 1.6}  ||u - u_ref||_V^2 + ||Y(x, u, theta_nom) - y_ref||_W^2

The reference cost is tests/helpers.nmpc_cost_batch (numpy RK4 of the Droop
model written again from the paper's equations, vectorised over a batch of input sequences);
its gradient is a fourth-order central difference evaluated in the same batch.
24 random states/references: 8 with the optimum inside the box, 16 with
references far enough above/below the state that the bounds are active on part
of the horizon.
"""

import functools

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import lrmpc_jax as lj
from lrmpc_jax import RESULTS

try:
    from . import helpers
except ImportError:
    import helpers

N_CASES = 24
U_ATOL = 1e-5
COST_RTOL = 1e-8


@pytest.fixture(scope="module")
def ctrl(prob):
    return lj.NMPC(prob)


def make_case(prob, k):
    """State, u_ref, y_ref of case k (kind = k % 3: interior, lower bound active, upper bound active)."""
    rng = np.random.default_rng([k, 2019])
    Np = prob.Np
    x = np.array([rng.uniform(20.0, 30.0), rng.uniform(3.5, 4.5), rng.uniform(0.02, 0.2)])
    u_ref = rng.uniform(0.3, 1.2, Np)
    kind = k % 3
    ramp = np.arange(1, Np + 1) / Np
    if kind == 0:
        y_ref = x[0] + rng.normal(0.0, 0.3, Np)
    elif kind == 1:  # well above the state: D = 0 on the first samples
        y_ref = x[0] + rng.uniform(0.5, 2.0) * ramp * 2 + 0.2
    else:  # well below: D = D_max on the first samples
        y_ref = x[0] - rng.uniform(1.0, 3.0) * ramp * 2 - 0.5
    return x, u_ref, y_ref


def _numpy_cost_and_grad(prob, x, u_ref, y_ref):
    fg = helpers.nmpc_cost_and_fd_grad(prob, x, u_ref, y_ref)
    V, W = np.asarray(prob.V), np.asarray(prob.W)
    w, th = np.asarray(prob.w), np.asarray(prob.theta_nom)

    def cost(u):
        return helpers.nmpc_cost_batch(x, np.atleast_2d(u), u_ref, y_ref, V, W, w, th, prob.Td, prob.n_sub)[0]

    return fg, cost


@functools.cache
def scipy_reference(k):
    """Best of three SLSQP runs (from clip(u_ref), the box centre and a random point)."""
    prob = lj.paper_problem()
    x, u_ref, y_ref = make_case(prob, k)
    fg, _ = _numpy_cost_and_grad(prob, x, u_ref, y_ref)
    rng = np.random.default_rng([k, 7])
    lo, hi = float(prob.u_min), float(prob.u_max)
    best = None
    for u0 in (np.clip(u_ref, lo, hi), np.full(prob.Np, 0.5 * (lo + hi)), rng.uniform(lo, hi, prob.Np)):
        r = scipy.optimize.minimize(fg, u0, jac=True, method="SLSQP", bounds=[(lo, hi)] * prob.Np,
                                    options={"ftol": 1e-14, "maxiter": 200})
        if best is None or r.fun < best.fun:
            best = r
    return np.clip(best.x, lo, hi), float(best.fun)


@pytest.fixture(scope="module")
def solutions(prob, ctrl):
    out = {}
    for k in range(N_CASES):
        x, u_ref, y_ref = make_case(prob, k)
        out[k] = ctrl.solve(x, u_ref, y_ref)
    return out


@pytest.mark.parametrize("k", range(N_CASES))
def test_optimum_matches_scipy(prob, solutions, k):
    x, u_ref, y_ref = make_case(prob, k)
    sol = solutions[k]
    u = np.asarray(sol.u)
    u_sp, c_sp = scipy_reference(k)
    _, cost = _numpy_cost_and_grad(prob, x, u_ref, y_ref)
    c = cost(u)
    assert bool(sol.converged) and int(sol.status) == RESULTS.SUCCESSFUL and not bool(sol.fallback)
    assert np.max(np.abs(u - u_sp)) <= U_ATOL, (u, u_sp)
    assert c <= c_sp * (1 + COST_RTOL)  # never worse than scipy
    assert abs(c - c_sp) <= COST_RTOL * c_sp
    # the reported value is the cost at the returned u (independent numpy evaluation)
    assert abs(float(sol.value) - c) <= 1e-10 * c


@pytest.mark.parametrize("k", range(N_CASES))
def test_bounds_hold_exactly(prob, solutions, k):
    u = np.asarray(solutions[k].u)
    lo, hi = float(prob.u_min), float(prob.u_max)
    assert np.all(u >= lo) and np.all(u <= hi)
    # where scipy's optimum sits on a bound, the NMPC's is exactly on it
    u_sp, _ = scipy_reference(k)
    on_lo, on_hi = u_sp <= lo + 1e-7, u_sp >= hi - 1e-7
    assert np.all(u[on_lo] == lo) and np.all(u[on_hi] == hi)


def test_cases_exercise_active_bounds(prob):
    """The set includes optima with no active bound, with some and with mixed ones."""
    n_act = []
    for k in range(N_CASES):
        u_sp, _ = scipy_reference(k)
        n_act.append(int(np.sum((u_sp <= 1e-7) | (u_sp >= float(prob.u_max) - 1e-7))))
    n_act = np.array(n_act)
    assert np.sum(n_act == 0) >= 6
    assert np.sum(n_act > 0) >= 12
    assert np.sum((n_act > 0) & (n_act < prob.Np)) >= 6  # partly active horizons


def test_warm_start_from_optimum(prob, ctrl, solutions):
    """warm = the optimum itself (an [Np] array, used as given): the same answer, no more
    iterations."""
    for k in range(0, N_CASES, 2):
        x, u_ref, y_ref = make_case(prob, k)
        cold = solutions[k]
        warm = ctrl.solve(x, u_ref, y_ref, warm=np.asarray(cold.u))
        np.testing.assert_allclose(np.asarray(warm.u), np.asarray(cold.u), atol=1e-8)
        assert int(warm.iterations) <= int(cold.iterations)
        assert bool(warm.converged)


def test_solve_with_other_light_matches_scipy(prob, ctrl):
    """The model's w can be overridden per solve (here a lower light)."""
    x, u_ref, y_ref = make_case(prob, 0)
    w = np.array([100.0, 400.0])
    sol = ctrl.solve(x, u_ref, y_ref, w=w)
    fg, cost = _numpy_cost_and_grad(prob.replace(w=w), x, u_ref, y_ref)
    r = scipy.optimize.minimize(fg, np.clip(u_ref, 0, 1.6), jac=True, method="SLSQP", bounds=[(0.0, 1.6)] * 5,
                                options={"ftol": 1e-14, "maxiter": 200})
    assert bool(sol.converged)
    assert np.max(np.abs(np.asarray(sol.u) - r.x)) <= U_ATOL
    assert abs(cost(np.asarray(sol.u)) - r.fun) <= COST_RTOL * r.fun
    assert np.max(np.abs(np.asarray(sol.u) - np.asarray(ctrl.solve(x, u_ref, y_ref).u))) > 1e-3
    # w = prob.w given explicitly is the default
    same = ctrl.solve(x, u_ref, y_ref, w=np.asarray(prob.w))
    np.testing.assert_array_equal(np.asarray(same.u), np.asarray(ctrl.solve(x, u_ref, y_ref).u))


def test_warm_start_from_previous_sample(prob, ctrl, solutions):
    """Next sample of a closed loop: warm = previous solution (shifted) gives the cold answer
    with fewer or equal iterations."""
    th, w = np.asarray(prob.theta_nom), np.asarray(prob.w)
    fewer = 0
    for k in range(N_CASES):
        x, u_ref, y_ref = make_case(prob, k)
        prev = solutions[k]
        x1 = helpers.droop_sample_scalar(x, float(prev.u[0]), w, th, prob.Td, prob.n_sub)
        u_ref1 = np.concatenate([u_ref[1:], u_ref[-1:]])
        y_ref1 = np.concatenate([y_ref[1:], y_ref[-1:]])
        cold = ctrl.solve(x1, u_ref1, y_ref1)
        warm = ctrl.solve(x1, u_ref1, y_ref1, warm=prev)
        assert bool(cold.converged) and bool(warm.converged)
        np.testing.assert_allclose(np.asarray(warm.u), np.asarray(cold.u), atol=1e-7)
        assert int(warm.iterations) <= int(cold.iterations), k
        fewer += int(warm.iterations) < int(cold.iterations)
    assert fewer >= 1


def test_vmap_and_jit_equal_single_solves(prob, ctrl, solutions):
    ks = [0, 1, 2, 3]
    xs, urs, yrs = (np.stack([make_case(prob, k)[i] for k in ks]) for i in range(3))
    batched = jax.jit(jax.vmap(lambda x, ur, yr: ctrl.solve(x, ur, yr)))(jnp.asarray(xs), jnp.asarray(urs),
                                                                         jnp.asarray(yrs))
    for i, k in enumerate(ks):
        np.testing.assert_allclose(np.asarray(batched.u[i]), np.asarray(solutions[k].u), atol=1e-10)
        assert bool(batched.converged[i])


@pytest.mark.slow  # one more compilation (maxiter is static)
def test_maxiter_one_reports_not_converged(prob):
    x, u_ref, y_ref = make_case(prob, 0)
    sol = lj.NMPC(prob, maxiter=1).solve(x, u_ref, y_ref)
    assert not bool(sol.converged)
    assert int(sol.status) == RESULTS.MAX_STEPS_REACHED
    u = np.asarray(sol.u)
    assert np.all(u >= 0.0) and np.all(u <= 1.6)
