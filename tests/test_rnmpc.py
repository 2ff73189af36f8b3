"""Tests of the min-max robust NMPC (lrmpc_jax.controllers.rnmpc).

    min_{u_min <= u <= u_max} max_i Pi(x, u, theta_i),
    Pi = ||u - u_ref||_V^2 + ||Y(x, u, theta_i) - y_ref||_W^2

The reference is scipy's SLSQP on the epigraph form (min t s.t. Pi_i(u) <= t),
multi-start, with Pi and its gradient from an independent numpy RK4
(tests/helpers.py: droop_numpy, rk4_numpy, complex-step gradients); it shares
no code with lrmpc_jax. The JAX solutions of all random cases come from one
vmapped call per scenario set (one compilation each, module-scoped).
"""

import functools

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

import lrmpc_jax as lj
from lrmpc_jax import _results as RES
from lrmpc_jax.controllers import base
from lrmpc_jax.controllers.rnmpc import RNMPC, scenario_set
from lrmpc_jax.solvers.minimax_qp import minimax_qp

try:  # tests/ as a package or as a plain directory on sys.path
    from .helpers import droop_horizon_costs, droop_numpy, rk4_numpy
except ImportError:
    from helpers import droop_horizon_costs, droop_numpy, rk4_numpy

VALUE_RTOL = 1e-6
U_ATOL = 1e-4
N_CASES = 20
N_FAST_VERTICES = 6  # vertices-vs-scipy cases run by default; the rest are @slow

PROB = lj.paper_problem()
NP_ARGS = dict(w=np.asarray(PROB.w), Td=PROB.Td, n_sub=PROB.n_sub, V=np.asarray(PROB.V), W=np.asarray(PROB.W))
LO, HI = float(PROB.u_min), float(PROB.u_max)


def _predict_numpy(x, u, theta):
    """Predicted outputs [Np] by the numpy RK4 of tests/helpers.py."""
    Y = []
    for uj in u:
        x = rk4_numpy(lambda z: droop_numpy(z, uj, NP_ARGS["w"], theta), x, NP_ARGS["Td"], NP_ARGS["n_sub"])
        Y.append(x[0])
    return np.array(Y)


def random_case(k):
    """(x, u_ref, y_ref) of case k, three kinds: 0 near an equilibrium, u_ref near
    D_e and y_ref between the extremes' predictions (two-scenario ties), 1 moderate and 2 large output
    steps from a random state (the latter drive inputs onto the bounds)."""
    rng = np.random.default_rng([k, 4242])
    kind = k % 3
    if kind == 0:
        X_e = rng.uniform(22.0, 30.0)
        x_e, D_e = lj.equilibrium(PROB, X_e)
        x = np.asarray(x_e) * (1 + rng.uniform(-0.02, 0.02, 3))
        u_ref = np.clip(float(D_e) + rng.uniform(-0.1, 0.1, 5), LO, HI)
        # y_ref in the middle of the two extremes' predictions: a tie is likely
        Y = np.mean([_predict_numpy(x, u_ref, th) for th in np.asarray(scenario_set(PROB, "extremes"))], axis=0)
        return x, u_ref, Y + rng.uniform(-0.05, 0.05, 5)
    x = np.array([rng.uniform(21.0, 31.0), rng.uniform(2.5, 5.5), rng.uniform(0.005, 0.5)])
    u_ref = rng.uniform(LO, HI, 5)
    off = rng.uniform(-3.0, 3.0) if kind == 1 else rng.choice([-1, 1]) * rng.uniform(3.0, 7.0)
    return x, u_ref, x[0] + off + rng.uniform(-0.3, 0.3, 5)


#: found by a random sweep: Q = 2.32 < K_Q^+ = 1.3 K_Q, where the monotonicity
#: argument fails (see test_extremes_differ_from_vertices_when_growth_is_negative);
#: solved in the same batch, not compared with scipy.
COUNTER_CASE = (np.array([29.28673157, 2.32340382, 0.27670613]), np.array([0.639, 1.178, 0.32, 0.187, 0.43]),
                np.array([31.09, 31.22, 31.24, 31.19, 30.86]))
#: a non-finite measured state (u_ref above u_max): the safe input is clip(u_ref) = u_max.
NAN_CASE = (np.array([np.nan, 4.0, 0.05]), np.full(5, 1.9), np.full(5, 25.0))

CASES = [random_case(k) for k in range(N_CASES)]


def scipy_minimax(x, u_ref, y_ref, thetas, starts):
    """SLSQP on the epigraph form, best of several starts: (u, F)."""
    Np = len(u_ref)
    cache = {}

    def ev(z):
        key = z[:-1].tobytes()
        if key not in cache:
            cache[key] = droop_horizon_costs(x, np.clip(z[:-1], LO, HI), u_ref, y_ref, thetas, **NP_ARGS)
        return cache[key]

    cons = {"type": "ineq", "fun": lambda z: z[-1] - ev(z)[0],
            "jac": lambda z: np.hstack([-ev(z)[1], np.ones((len(thetas), 1))])}
    e_t = np.eye(Np + 1)[-1]
    best = None
    for u0 in starts:
        c0 = droop_horizon_costs(x, u0, u_ref, y_ref, thetas, grad=False, **NP_ARGS)
        r = minimize(lambda z: z[-1], np.append(u0, c0.max()), jac=lambda z: e_t, method="SLSQP",
                     bounds=[(LO, HI)] * Np + [(None, None)], constraints=[cons],
                     options=dict(ftol=1e-10, maxiter=150))
        u = np.clip(r.x[:-1], LO, HI)
        F = droop_horizon_costs(x, u, u_ref, y_ref, thetas, grad=False, **NP_ARGS).max()
        if best is None or F < best[1]:
            best = (u, F)
    return best


@functools.cache
def reference(k, name):
    x, u_ref, y_ref = CASES[k]
    rng = np.random.default_rng([k, 7])
    starts = [np.clip(u_ref, LO, HI), np.full(5, 0.8), rng.uniform(LO, HI, 5)]
    thetas = np.asarray(scenario_set(PROB, name))
    return scipy_minimax(x, u_ref, y_ref, thetas, starts)


@pytest.fixture(scope="module")
def ctrls():
    return {name: RNMPC(PROB, scenarios=name) for name in ("extremes", "vertices")}


@pytest.fixture(scope="module")
def batch(ctrls):
    """All random cases solved by one vmapped, jitted call per scenario set."""
    xs, urs, yrs = (jnp.asarray(np.stack(a)) for a in zip(*CASES, COUNTER_CASE, NAN_CASE))
    out = {}
    for name, c in ctrls.items():
        sol = jax.jit(jax.vmap(c.solve_core))(xs, urs, yrs)
        out[name] = jax.tree_util.tree_map(np.asarray, sol)
    return out


def _head(sol):
    """The N_CASES random cases (without COUNTER_CASE)."""
    return jax.tree_util.tree_map(lambda a: a[:N_CASES], sol)


def _case(sol, k):
    return jax.tree_util.tree_map(lambda a: a[k], sol)


# ----------------------------------------------------------------------------- against scipy


def test_horizon_cost_helper_equals_the_plain_numpy_rk4():
    """The reference's horizon costs (tests/helpers.py, lane-vectorised RK4 with complex-step
    gradients) equal the plain numpy RK4 of droop_numpy one scenario at a time, and the
    complex-step gradient equals central differences of it."""
    x, u_ref, y_ref = CASES[1]
    u = np.clip(u_ref + 0.1, LO, HI)
    thetas = np.asarray(scenario_set(PROB, "vertices"))
    c, g = droop_horizon_costs(x, u, u_ref, y_ref, thetas, **NP_ARGS)
    V, W = NP_ARGS["V"], NP_ARGS["W"]

    def plain(uu, th):
        e, r = uu - u_ref, _predict_numpy(x, uu, th) - y_ref
        return e @ V @ e + r @ W @ r

    np.testing.assert_allclose(c, [plain(u, th) for th in thetas], rtol=1e-13)
    h = 1e-6
    fd = np.array([[(plain(u + h * e, th) - plain(u - h * e, th)) / (2 * h) for e in np.eye(len(u))] for th in thetas])
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8 * np.abs(fd).max())



def _check_vs_scipy(batch, k, name):
    sol = _case(batch[name], k)
    u_ref_np, F_ref = reference(k, name)
    x, u_r, y_r = CASES[k]
    assert sol.converged and sol.status == RES.SUCCESSFUL and not sol.fallback
    # bounds hold exactly
    assert np.all(sol.u >= LO) and np.all(sol.u <= HI)
    # the reported worst case is the worst case of the numpy model at sol.u
    F_np = droop_horizon_costs(x, sol.u, u_r, y_r, np.asarray(scenario_set(PROB, name)), grad=False, **NP_ARGS)
    np.testing.assert_allclose(sol.costs, F_np, rtol=1e-10)
    np.testing.assert_allclose(sol.value, F_ref, rtol=VALUE_RTOL)
    np.testing.assert_allclose(sol.u, u_ref_np, atol=U_ATOL)
    # the inputs scipy puts on a bound are exactly on it
    assert np.all(sol.u[u_ref_np <= LO + 1e-7] == LO) and np.all(sol.u[u_ref_np >= HI - 1e-7] == HI)


@pytest.mark.parametrize("k", range(N_CASES))
def test_extremes_vs_scipy(batch, k):
    _check_vs_scipy(batch, k, "extremes")


@pytest.mark.parametrize("k", [pytest.param(k, marks=pytest.mark.slow) if k >= N_FAST_VERTICES else k
                               for k in range(N_CASES)])
def test_vertices_vs_scipy(batch, k):
    _check_vs_scipy(batch, k, "vertices")


def test_cases_cover_bounds_and_ties(batch):
    """The random set exercises active bounds and two-scenario ties."""
    e = _head(batch["extremes"])
    at_bound = (e.u == LO) | (e.u == HI)
    assert at_bound.any(axis=1).sum() >= 5
    assert (e.active_set.sum(axis=1) == 2).sum() >= 3


# ----------------------------------------------------------------------------- extremes vs vertices


def test_extremes_equal_vertices(batch):
    """Paper's monotonicity argument: on the 20 cases (Q > K_Q^+), the 64 vertices
    have the same min-max optimum as the two extremes, attained at theta_real
    and/or theta_mirror."""
    e, v = _head(batch["extremes"]), _head(batch["vertices"])
    np.testing.assert_allclose(v.value, e.value, rtol=1e-9)
    np.testing.assert_allclose(v.u, e.u, atol=1e-6)
    signs = np.array(PROB.model.theta_increases_output)
    i_real = int(np.sum((signs > 0) * 2 ** np.arange(5, -1, -1)))  # itertools.product order
    i_mirror = 63 - i_real
    assert np.all(np.isin(v.active, [i_real, i_mirror]))
    assert set(np.flatnonzero(v.active_set.any(axis=0))) <= {i_real, i_mirror}


def test_extremes_differ_from_vertices_when_growth_is_negative(batch):
    """Where the monotonicity argument fails: with Q below K_Q^+ = 1.3 K_Q the
    growth rate of some scenarios is negative and X then *falls* with mu_bar, so
    a vertex other than theta_real/theta_mirror is the worst case and the two
    scenario sets give different optima (COUNTER_CASE, found by a random sweep)."""
    e, v = _case(batch["extremes"], N_CASES), _case(batch["vertices"], N_CASES)
    assert e.converged and v.converged
    assert float(v.value) > float(e.value) * (1 + 1e-4)
    assert int(v.active) not in (22, 41)
    assert np.abs(v.u - e.u).max() > 1e-4


# ----------------------------------------------------------------------------- QP subproblem


def _osqp_reference(H, f, G, lo, hi):
    from jaxopt import BoxOSQP

    n, K = H.shape[0], f.shape[0]
    Q = jnp.zeros((n + 1, n + 1)).at[:n, :n].set(H)
    c = jnp.zeros(n + 1).at[n].set(1.0)
    A = jnp.block([[G, -jnp.ones((K, 1))], [jnp.eye(n), jnp.zeros((n, 1))]])
    lower = jnp.concatenate([jnp.full(K, -jnp.inf), lo])
    upper = jnp.concatenate([-f, hi])
    sol = BoxOSQP(tol=1e-10, maxiter=200000, check_primal_dual_infeasability=False).run(
        params_obj=(Q, c), params_eq=A, params_ineq=(lower, upper)).params
    return sol.primal[0][:n], sol.dual_ineq[0][:K]  # multipliers of the upper sides A v <= upper


def _random_qp(seed, n=5, K=6):
    rng = np.random.default_rng([seed, 99])
    L = rng.normal(size=(n, n))
    H = L @ L.T + 0.5 * np.eye(n)
    f = -rng.uniform(0, 2, K)
    f[0] = 0.0
    # the first instances have few relevant rows (far below the max): like K = 2
    f[2:] -= 10.0 * (seed < 2)
    G = rng.normal(size=(K, n)) * 3
    lo = -rng.uniform(0.0, 1.0, n)
    lo[0] = 0.0
    hi = rng.uniform(0.0, 1.0, n)
    return H, f, G, lo, hi


def test_minimax_qp_vs_boxosqp():
    """The exact active-set QP against jaxopt's OSQP (ADMM) at tight tolerance,
    eight random instances in one vmapped call each."""
    inst = [jnp.asarray(np.stack(a)) for a in zip(*(_random_qp(s) for s in range(8)))]
    qp = jax.jit(jax.vmap(minimax_qp))(*inst)
    d_ref, lam_ref = jax.jit(jax.vmap(_osqp_reference))(*inst)
    H, f, G, lo, hi = inst
    assert np.all(qp.converged)
    np.testing.assert_allclose(qp.d, d_ref, atol=1e-6)
    np.testing.assert_allclose(qp.lam, lam_ref, atol=1e-5)
    assert np.all(qp.lam >= 0)
    np.testing.assert_allclose(jnp.sum(qp.lam, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(qp.t, jnp.max(f + jnp.einsum("bkn,bn->bk", G, qp.d), axis=1), rtol=1e-12)
    assert np.all(qp.d >= lo) and np.all(qp.d <= hi)
    # the set exercises bound-active variables and several active scenario rows
    assert np.any(~qp.free) and np.any(np.sum(qp.lam > 1e-9, axis=1) >= 3)


# ----------------------------------------------------------------------------- status, fallback, vmap


@pytest.mark.parametrize("name", ["extremes", "vertices"])
def test_nonfinite_falls_back(batch, name):
    sol = _case(batch[name], N_CASES + 1)  # NAN_CASE, solved inside the vmapped batch
    assert bool(sol.fallback) and not bool(sol.converged)
    assert int(sol.status) == RES.NONFINITE
    np.testing.assert_array_equal(sol.u, np.full(5, HI))
    # the NaN case did not disturb its neighbours in the batch
    assert np.all(_head(batch[name]).converged)


def test_nonconvergence_is_reported(ctrls):
    x, u_ref, y_ref = CASES[1]
    sol = RNMPC(PROB, maxiter=1).solve(x, u_ref, y_ref)
    assert not sol.converged and not sol.fallback
    assert int(sol.status) == RES.MAX_STEPS_REACHED and int(sol.iterations) == 1
    assert np.all(np.isfinite(sol.u)) and np.all(sol.u >= LO) and np.all(sol.u <= HI)
    full = ctrls["extremes"].solve(x, u_ref, y_ref)
    assert full.converged and int(full.iterations) > 1 and float(full.value) <= float(sol.value)


def test_vmap_equals_loop(ctrls, batch):
    c = ctrls["extremes"]
    for k in range(0, N_CASES, 4):
        one = c.solve(*CASES[k])
        np.testing.assert_allclose(one.u, batch["extremes"].u[k], rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(one.value, batch["extremes"].value[k], rtol=1e-12)
        assert int(one.iterations) == int(batch["extremes"].iterations[k])


@pytest.mark.slow
def test_single_nominal_scenario_is_nmpc():
    x, u_ref, y_ref = CASES[4]
    r = RNMPC(PROB, scenarios=np.asarray(PROB.theta_nom)[None]).solve(x, u_ref, y_ref)
    n = lj.NMPC(PROB).solve(x, u_ref, y_ref)
    assert r.converged and n.converged
    np.testing.assert_allclose(r.value, n.value, rtol=1e-10)
    np.testing.assert_allclose(r.u, n.u, atol=1e-6)


def test_compiles_once_per_shape(ctrls):
    c = ctrls["extremes"]
    x, u_ref, y_ref = CASES[2]
    c.solve(x, u_ref, y_ref)
    n0 = base._jit_solve._cache_size()
    again = c.solve(np.asarray(x) + 0.01, u_ref + 0.01, y_ref)  # new values, same shapes
    other = RNMPC(PROB, scenarios="extremes").solve(x, u_ref, y_ref)  # an equal controller
    assert base._jit_solve._cache_size() == n0 and again.converged and other.converged


@pytest.mark.parametrize("bad, match", [
    ("corners", "must be 'extremes', 'vertices'"),
    (np.ones((3, 5)), r"shape \(n_s, 6\)"),
    (np.ones(6), "2 dimension"),
    (np.full((2, 6), np.nan), "finite"),
    (np.ones((0, 6)), "n_s >= 1"),
])
def test_bad_scenarios_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        RNMPC(PROB, scenarios=bad)


def test_bad_options_raise():
    with pytest.raises(ValueError, match="maxiter"):
        RNMPC(PROB, maxiter=0)
    with pytest.raises(ValueError, match="n_linearized"):
        RNMPC(PROB, n_linearized=0)


# ----------------------------------------------------------------------------- closed loop


def test_closed_loop_in_simulate(ctrls):
    c = ctrls["extremes"]
    _, D_e = lj.equilibrium(PROB, 25.0)
    steps = 8
    traj = lj.simulate(c, PROB.x0, float(D_e), 25.5, steps=steps, theta_plant=lj.theta_real(PROB),
                       key=jax.random.PRNGKey(3), noise_std=0.1)
    assert traj.x.shape == (steps + 1, 3) and traj.u.shape == (steps,)
    assert traj.info.u.shape == (steps, PROB.Np) and traj.info.costs.shape == (steps, 2)
    assert np.all(np.asarray(traj.info.converged)) and np.all(np.isfinite(np.asarray(traj.x)))
    assert np.all((traj.u >= LO) & (traj.u <= HI))
    # the first applied input is the optimum at the measured first state
    x_meas = np.asarray(PROB.x0).copy()
    x_meas[0] = float(traj.y[0])
    first = c.solve(x_meas, jnp.full(5, D_e), jnp.full(5, 25.5))
    np.testing.assert_allclose(traj.u[0], first.u[0], atol=1e-6)


@pytest.mark.slow
def test_nonconvergence_reported_and_simulator_fallback():
    """maxiter=1: every solve reports MAX_STEPS_REACHED (converged False, finite u
    in the bounds); with fallback='unconverged' the simulator applies u_ref[k]."""
    ctrl = RNMPC(PROB, maxiter=1)
    traj = lj.simulate(ctrl, PROB.x0, 0.5, 27.0, steps=3, noise_std=0.0, fallback="unconverged")
    info = traj.info
    assert not np.any(np.asarray(info.converged)) and not np.any(np.asarray(info.fallback))
    assert np.all(np.asarray(info.status) == RES.MAX_STEPS_REACHED)
    assert np.all(np.asarray(info.iterations) == 1)
    assert np.all((info.u >= LO) & (info.u <= HI)) and np.all(np.isfinite(np.asarray(info.u)))
    np.testing.assert_array_equal(traj.u, np.full(3, 0.5))
