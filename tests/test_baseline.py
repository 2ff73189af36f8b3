"""The scipy baseline (lrmpc_jax.cases.droop.scipy_baseline) against the JAX controllers.

The baseline shares no code with the JAX package (numpy RK4, finite-difference
Jacobians, scipy.optimize), so agreement here means a timing comparison of the
two compares equal work. Agreement targets: u within 1e-4, costs
within 1e-6 relative, on the same problems. Independent facts checked too:
the numpy model and integrator against the JAX ones, the finite-difference G
against jax.jacfwd (lj.linearize), the baseline's rrls against the
brute-force reference of tests/reference_rrls.py, and short closed loops
against lj.simulate.

scipy's SLSQP is slow, so the instances are few and module-scoped; the
longest checks are marked slow.
"""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax.cases.droop import scipy_baseline as sb

try:  # tests/ as a package or as a plain directory on sys.path
    from . import reference_rrls as ref
except ImportError:
    import reference_rrls as ref

U_ATOL = 1e-4
VALUE_RTOL = 1e-6

# (sample index into the case-1 references, offset of the measured X, Q): a
# few states off the reference at the step up, the plateau, the step down and
# the tail; bounds are active in some (u = 1.6 around k = 100).
INSTANCES = [(0, -0.30, 4.00), (28, 0.25, 4.05), (60, -0.10, 3.95), (100, 0.35, 4.00), (115, 0.15, 4.02)]
IDS = [f"k{k}" for k, _, _ in INSTANCES]


@pytest.fixture(scope="module")
def data(prob):
    return sb.problem_data(prob)


@pytest.fixture(scope="module")
def refs(prob):
    r = lj.case1_references(prob, steps=144)
    return np.asarray(r.u_ref), np.asarray(r.y_ref)


@pytest.fixture(scope="module")
def instances(refs):
    U, Y = refs
    out = []
    for k, dX, Q in INSTANCES:
        ur, yr = U[k:k + 5], Y[k:k + 5]
        out.append((np.array([yr[0] + dX, Q, 0.05]), ur, yr))
    return out


def _agree(sol_b, sol_j):
    u_j, v_j = np.asarray(sol_j.u), float(sol_j.value)
    assert sol_b.u.shape == u_j.shape
    np.testing.assert_allclose(sol_b.u, u_j, rtol=0, atol=U_ATOL)
    assert abs(sol_b.value - v_j) <= VALUE_RTOL * abs(v_j), (sol_b.value, v_j)


# ---------------------------------------------------------------------------
# The numpy model, integrator and finite differences
# ---------------------------------------------------------------------------


def test_baseline_imports_no_jax():
    """The baseline shares no code with the JAX package: it imports numpy, scipy and the stdlib only."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(sb))
    mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {(n.module or "").split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level == 0}
    relative = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level > 0]
    assert mods <= {"__future__", "collections", "dataclasses", "itertools", "time", "typing", "numpy", "scipy"}, mods
    assert not relative, relative


def test_problem_data_reads_the_problem(prob, data):
    assert (data.Np, data.n_sub) == (5, 50)
    np.testing.assert_array_equal(data.theta_nom, np.asarray(prob.theta_nom))
    np.testing.assert_allclose(data.theta_real, np.asarray(lj.theta_real(prob)), rtol=1e-15)
    np.testing.assert_allclose(data.theta_mirror, np.asarray(lj.theta_mirror(prob)), rtol=1e-15)


def test_droop_rhs_matches_model(prob):
    rng = np.random.default_rng(1)
    xs = np.column_stack([rng.uniform(5, 40, 6), rng.uniform(2, 6, 6), rng.uniform(0, 2, 6)])
    us = rng.uniform(0, 1.6, 6)
    ths = np.asarray(prob.theta_nom) * rng.uniform(0.7, 1.3, (6, 6))
    w = np.asarray(prob.w)
    batched = sb.droop_rhs(xs, us, w, ths)
    for i in range(6):
        want = np.asarray(prob.model.rhs(xs[i], us[i], w, ths[i]))
        np.testing.assert_allclose(batched[i], want, rtol=1e-13, atol=1e-13)


def test_predict_matches_jax_batched(prob, data):
    """One batched numpy integration of several (x, U, theta) rows equals lj.predict row by row."""
    rng = np.random.default_rng(2)
    k = 4
    xs = np.column_stack([rng.uniform(20, 30, k), rng.uniform(3.5, 4.5, k), rng.uniform(0.01, 0.1, k)])
    Us = rng.uniform(0, 1.6, (k, 5))
    ths = np.asarray(prob.theta_nom) * rng.uniform(0.7, 1.3, (k, 6))
    Y = sb.predict_outputs(data, xs, Us, ths)
    assert Y.shape == (k, 5)
    for i in range(k):
        want = np.asarray(lj.predict(prob, xs[i], Us[i], ths[i]))
        np.testing.assert_allclose(Y[i], want, rtol=1e-13)


@pytest.mark.parametrize("fd, rtol", [("central", 1e-6), ("forward", 1e-5)])
def test_fd_jacobians_match_jacfwd(prob, data, instances, fd, rtol):
    """Finite-difference G_u, G_theta (one batched integration) against lj.linearize (jacfwd)."""
    for x, ur, _ in instances:
        G_nom, G_t, G_u = (np.asarray(a) for a in lj.linearize(prob, x, ur))
        g_nom, g_t, g_u = sb.fd_linearize(data, x, ur, fd=fd)
        np.testing.assert_allclose(g_nom, G_nom, rtol=1e-13)
        assert np.abs(g_u - G_u).max() <= rtol * np.abs(G_u).max()
        assert np.abs(g_t - G_t).max() <= rtol * np.abs(G_t).max()
        assert np.all(np.triu(g_u, 1) == 0.0)  # causality holds exactly
        if fd == "central":
            # column by column too: the four parameters the output is sensitive to
            # to ~1e-8, the two tiny columns (rho_m, K_s ~ 1e-6 and 1e-4) to 1e-4
            col = np.abs(g_t - G_t).max(axis=0) / np.abs(G_t).max(axis=0)
            assert np.all(col[2:] <= rtol), col
            assert np.all(col <= 1e-4), col


def test_plant_step_with_light_matches_jax(prob, data):
    from lrmpc_jax.integrate import step_sample

    th = np.asarray(lj.theta_real(prob))
    x0 = np.asarray(prob.x0)
    got = sb.plant_step(data, x0, 0.7, th, t0=0.2, light=lambda t: float(lj.day_night_light(t)))
    want = step_sample(prob.model.rhs, prob.x0, 0.7, prob.w, th, prob.Td, prob.n_sub, t0=0.2,
                       light=lj.day_night_light)
    np.testing.assert_allclose(got, np.asarray(want), rtol=1e-13)


# ---------------------------------------------------------------------------
# NMPC
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def nmpc_pair(prob):
    return lj.NMPC(prob), sb.ScipyNMPC(prob)


@pytest.mark.parametrize("i", range(len(INSTANCES)), ids=IDS)
def test_nmpc_agrees(nmpc_pair, instances, i):
    jc, bc = nmpc_pair
    x, ur, yr = instances[i]
    sj, sb_ = jc.solve(x, ur, yr), bc.solve(x, ur, yr)
    assert bool(sj.converged) and sb_.converged, sb_.message
    _agree(sb_, sj)
    assert np.all(sb_.u >= 0.0) and np.all(sb_.u <= 1.6)
    assert sb_.value == pytest.approx(bc.cost(x, sb_.u, ur, yr), rel=1e-12)


def test_nmpc_warm_start_conventions(prob, instances):
    bc = sb.ScipyNMPC(prob)
    x, ur, yr = instances[1]
    cold = bc.solve(x, ur, yr)
    from_array = bc.solve(x, ur, yr, warm=cold.u)
    from_prev = bc.solve(x, ur, yr, warm=cold)  # shifted one sample
    for s in (from_array, from_prev):
        np.testing.assert_allclose(s.u, cold.u, atol=U_ATOL)
    assert from_array.nit <= cold.nit
    np.testing.assert_array_equal(sb._warm_u(cold, ur, 0.0, 1.6), np.r_[cold.u[1:], cold.u[-1]])
    np.testing.assert_array_equal(sb._warm_u(None, ur + 5.0, 0.0, 1.6), np.full(5, 1.6))


def test_nmpc_closed_loop_matches_simulate(prob, refs):
    """A few closed-loop samples (theta_real plant, lj.simulate's noise replayed) agree with lj.simulate."""
    U, Y = refs
    steps = 4
    ur, yr = U[26:26 + steps + 5], Y[26:26 + steps + 5]
    th = np.asarray(lj.theta_real(prob))
    key = jax.random.PRNGKey(3)
    noise = 0.1 * np.asarray(jax.random.normal(key, (steps,), dtype=np.float64))
    tj = lj.simulate(lj.NMPC(prob), prob.x0, ur, yr, steps=steps, theta_plant=th, key=key, noise_std=0.1)
    tb = sb.simulate_scipy(sb.ScipyNMPC(prob), prob.x0, ur, yr, steps, theta_plant=th, noise=noise)
    np.testing.assert_allclose(tb.t, np.asarray(tj.t), rtol=1e-15)
    # each state relative to its own scale (S ~ 0.03 is the most sensitive to u)
    xj = np.asarray(tj.x)
    assert np.all(np.abs(tb.x - xj).max(axis=0) <= 1e-6 * np.abs(xj).max(axis=0)), tb.x - xj
    np.testing.assert_allclose(tb.y, np.asarray(tj.y), rtol=1e-6)
    np.testing.assert_allclose(tb.u, np.asarray(tj.u), rtol=0, atol=1e-5)
    np.testing.assert_allclose(tb.error, np.asarray(tj.error), rtol=0, atol=1e-5)
    assert all(s.converged for s in tb.info)
    assert tb.solve_time.shape == (steps,) and np.all(tb.solve_time > 0)


# ---------------------------------------------------------------------------
# LRMPC and its robust least squares
# ---------------------------------------------------------------------------


@pytest.fixture(scope="module", params=["ball", "ellipsoid"])
def lrmpc_results(request, prob, instances):
    """Both implementations on every instance, computed once per uncertainty set."""
    unc = request.param
    jc, bc = lj.LRMPC(prob, uncertainty=unc), sb.ScipyLRMPC(prob, uncertainty=unc)
    return unc, [(jc.solve(x, ur, yr), bc.solve(x, ur, yr)) for x, ur, yr in instances]


def test_lrmpc_agrees(lrmpc_results):
    unc, pairs = lrmpc_results
    for sj, sb_ in pairs:
        assert bool(sj.converged) and sb_.converged, (unc, sb_.message)
        _agree(sb_, sj)
        assert abs(sb_.lam - float(sj.lam)) <= 1e-5 * float(sj.lam), (sb_.lam, float(sj.lam))
        assert sb_.lam_min == pytest.approx(float(sj.lam_min), rel=1e-6)
        assert sb_.hard == bool(sj.hard_case)


def test_lrmpc_instances_cover_both_cases(lrmpc_results):
    """The instances hold hard-case (lam* = lam_min) and interior solves for each set."""
    unc, pairs = lrmpc_results
    hard = [sb_.hard for _, sb_ in pairs]
    assert any(hard) and not all(hard), (unc, hard)
    for _, s in pairs:
        if s.hard:
            assert s.lam == s.lam_min and s.on_edge  # the search ran into its left edge
        else:
            assert s.lam > s.lam_min * (1 + 1e-6)


def test_lrmpc_uncertainty_sets(prob, data, instances):
    x, ur, yr = instances[0]
    A, b, C, gamma, lo, hi = sb.ScipyLRMPC(prob).linear_data(x, ur, yr)
    _, _, Ce, ge, _, _ = sb.ScipyLRMPC(prob, uncertainty="ellipsoid").linear_data(x, ur, yr)
    assert gamma == pytest.approx(np.linalg.norm(data.dtheta_max))
    assert ge == 1.0
    np.testing.assert_allclose(Ce, C * data.dtheta_max, rtol=1e-15)
    np.testing.assert_allclose(lo, 0.0 - ur)
    np.testing.assert_allclose(hi, 1.6 - ur)


# (kind, (n, p, m), seed) instances of the independent brute-force reference
RRLS_CASES = [("interior", (5, 5, 6), 0), ("active", (5, 5, 6), 0), ("hard", (5, 5, 6), 0),
              ("hard", (5, 5, 6), 1), ("hard_infeasible", (5, 5, 6), 0), ("rank_deficient", (5, 5, 6), 0),
              ("repeated", (8, 6, 3), 0)]


@pytest.mark.parametrize("case", RRLS_CASES, ids=[f"{k}-{'x'.join(map(str, s))}-{i}" for k, s, i in RRLS_CASES])
def test_rrls_scipy_matches_bruteforce(case):
    """The baseline's bilevel rrls against the primal brute force of tests/reference_rrls.py."""
    kind, (n, p, m), seed = case
    rng = np.random.default_rng([seed, n, p, m, 2024])
    inst, (z_ref, v_ref, info) = ref.random_instance(rng, n, p, m, kind, return_ref=True)
    r = sb.rrls_scipy(**inst)
    assert r.converged
    assert abs(r.value - v_ref) <= 1e-9 * abs(v_ref), (r.value, v_ref)
    np.testing.assert_allclose(r.z, z_ref, rtol=0, atol=1e-6)
    assert r.lam == pytest.approx(info["lam"], rel=1e-6)
    assert r.hard == info["hard"]
    assert np.all(r.z >= inst["lo"]) and np.all(r.z <= inst["hi"])
    if r.hard:
        # the limit lambda -> lambda_min+ and the interior search's best agree
        # (J is flat to ~delta_lo there), and the search ended on its left edge
        assert r.hard_value <= r.interior_value <= r.hard_value * (1 + 1e-9)
        assert r.on_edge == "left"
    elif kind == "hard_infeasible":
        assert r.hard_value == np.inf  # the hard-case equality has no solution in the box


# ---------------------------------------------------------------------------
# RNMPC
# ---------------------------------------------------------------------------


def test_rnmpc_scenario_sets(data):
    ext = sb.scenario_set(data, "extremes")
    np.testing.assert_array_equal(ext, np.stack([data.theta_real, data.theta_mirror]))
    vert = sb.scenario_set(data, "vertices")
    assert vert.shape == (64, 6) and len({tuple(v) for v in vert}) == 64
    for t in ext:
        assert np.any(np.all(vert == t, axis=1))
    with pytest.raises(ValueError, match="scenarios"):
        sb.scenario_set(data, "corners")
    with pytest.raises(ValueError, match="scenarios"):
        sb.scenario_set(data, np.ones((2, 5)))


def test_rnmpc_gradients_match_fd_of_costs(prob, instances):
    """The batched scenario gradients against a plain difference quotient of the costs."""
    bc = sb.ScipyRNMPC(prob)
    x, ur, yr = instances[1]
    u = np.clip(ur + 0.05, 0, 1.6)
    c, g = bc.costs_and_grads(x, u, ur, yr)
    np.testing.assert_allclose(c, bc.costs(x, u, ur, yr), rtol=1e-14)
    h = 1e-5
    for j in range(5):
        e = np.zeros(5)
        e[j] = h
        fd = (bc.costs(x, u + e, ur, yr) - bc.costs(x, u - e, ur, yr)) / (2 * h)
        np.testing.assert_allclose(g[:, j], fd, rtol=1e-5)


@pytest.fixture(scope="module")
def rnmpc_extremes(prob):
    return lj.RNMPC(prob, scenarios="extremes"), sb.ScipyRNMPC(prob, scenarios="extremes")


@pytest.mark.parametrize("i", range(len(INSTANCES)), ids=IDS)
def test_rnmpc_extremes_agrees(rnmpc_extremes, instances, i):
    jc, bc = rnmpc_extremes
    x, ur, yr = instances[i]
    sj, sb_ = jc.solve(x, ur, yr), bc.solve(x, ur, yr)
    assert bool(sj.converged) and sb_.converged, sb_.message
    _agree(sb_, sj)
    assert sb_.value == pytest.approx(np.max(sb_.scenario_values), rel=1e-15)


@pytest.mark.slow
@pytest.mark.parametrize("i", [0, 3], ids=[IDS[0], IDS[3]])
def test_rnmpc_vertices_agrees(prob, instances, i):
    jc, bc = lj.RNMPC(prob, scenarios="vertices"), sb.ScipyRNMPC(prob, scenarios="vertices")
    x, ur, yr = instances[i]
    sj, sb_ = jc.solve(x, ur, yr), bc.solve(x, ur, yr)
    assert bool(sj.converged) and sb_.converged, sb_.message
    _agree(sb_, sj)


def test_rnmpc_user_scenarios_single_nominal_is_nmpc(prob, instances):
    """One user scenario at theta_nom: the epigraph problem is the NMPC problem."""
    x, ur, yr = instances[2]
    s_rn = sb.ScipyRNMPC(prob, scenarios=np.asarray(prob.theta_nom)[None]).solve(x, ur, yr)
    s_n = sb.ScipyNMPC(prob).solve(x, ur, yr)
    np.testing.assert_allclose(s_rn.u, s_n.u, atol=U_ATOL)
    assert s_rn.value == pytest.approx(s_n.value, rel=VALUE_RTOL)


# ---------------------------------------------------------------------------
# Closed loops of the robust controllers, bad input
# ---------------------------------------------------------------------------


@pytest.mark.slow
def test_lrmpc_closed_loop_matches_simulate(prob, refs):
    U, Y = refs
    steps = 4
    ur, yr = U[26:26 + steps + 5], Y[26:26 + steps + 5]
    th = np.asarray(lj.theta_real(prob))
    key = jax.random.PRNGKey(4)
    noise = 0.1 * np.asarray(jax.random.normal(key, (steps,), dtype=np.float64))
    tj = lj.simulate(lj.LRMPC(prob), prob.x0, ur, yr, steps=steps, theta_plant=th, key=key, noise_std=0.1)
    tb = sb.simulate_scipy(sb.ScipyLRMPC(prob), prob.x0, ur, yr, steps, theta_plant=th, noise=noise)
    np.testing.assert_allclose(tb.x, np.asarray(tj.x), rtol=1e-8)
    np.testing.assert_allclose(tb.u, np.asarray(tj.u), rtol=0, atol=1e-6)


def test_bad_input(prob):
    with pytest.raises(ValueError, match="uncertainty"):
        sb.ScipyLRMPC(prob, uncertainty="box")
    with pytest.raises(ValueError, match="fd"):
        sb.ScipyNMPC(prob, fd="backward")
    with pytest.raises(ValueError, match="x \\[3\\]"):
        sb.ScipyNMPC(prob).solve(np.ones(2), np.ones(5), np.ones(5))
    with pytest.raises(ValueError, match="gamma"):
        sb.rrls_scipy(np.eye(2), np.ones(2), np.ones((2, 1)), np.eye(2), np.eye(2), -1.0, -np.ones(2), np.ones(2))
    other = lj.Model(rhs=prob.model.rhs, output=prob.model.output, nx=3, nw=2, ntheta=6, name="other")
    with pytest.raises(ValueError, match="Droop"):
        sb.problem_data(prob.replace(model=other))
    with pytest.raises(ValueError, match="u_ref"):
        sb.simulate_scipy(sb.ScipyNMPC(prob), prob.x0, np.ones(3), 25.0, 4)
