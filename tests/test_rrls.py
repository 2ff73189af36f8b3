"""Tests of lrmpc_jax.solvers.rrls against the independent reference tests/reference_rrls.py.

    min_{lo <= z <= hi} max_{||xi||_2 <= gamma} ||z||_V^2 + ||A z - b + C xi||_W^2
    lj.rrls(A, b, C, V, W, gamma, lo, hi) -> (z, lam, value)

The reference solves the problem in the primal z (exact worst case by the
secular equation, multi-start L-BFGS-B, Newton polish and the exact hard-case
QP); it shares no code with lrmpc_jax. Instances are random but fixed by seed,
grouped by shape so that the jitted rrls compiles once per shape.
"""

import functools

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np
import pytest

import lrmpc_jax as lj

try:  # tests/ as a package or as a plain directory on sys.path
    from . import reference_rrls as ref
except ImportError:
    import reference_rrls as ref

VALUE_RTOL = 1e-7
Z_ATOL = 1e-5
LAM_RTOL = 1e-5
HARD_RTOL = 1e-9  # lam* within this of lambda_min: the hard case

# (kind, (n, p, m), seed). Six shapes in all; n in {2, 3, 5, 8}; (5, 5, 6) is
# the paper's LRMPC size (Np = 5, six parameters).
SHAPES = [(2, 2, 1), (3, 4, 2), (3, 2, 4), (5, 5, 6), (8, 6, 3), (8, 8, 6)]
CASES = (
    [("interior", s, k) for s in SHAPES for k in range(2)]
    + [("active", s, k) for s in SHAPES for k in range(2)]
    + [("rank_deficient", s, k) for s in SHAPES if min(s[1], s[2]) >= 2 for k in range(2)]
    + [("hard", (5, 5, 6), k) for k in range(4)]
    + [("hard", (2, 2, 1), 0), ("hard", (8, 8, 6), 0), ("hard", (8, 8, 6), 1)]
    + [("hard_large", (5, 5, 6), k) for k in range(2)]
    + [("hard_infeasible", s, 0) for s in SHAPES]
    + [("repeated", (3, 4, 2), k) for k in range(2)]
    + [("repeated", s, k) for s in [(8, 6, 3), (8, 8, 6)] for k in range(3)]
)
# Run the cases shape by shape (one compilation each).
CASES.sort(key=lambda c: SHAPES.index(c[1]))
IDS = [f"{kind}-{n}x{p}x{m}-{seed}" for kind, (n, p, m), seed in CASES]


@functools.cache
def reference(case):
    """(instance, z_ref, value_ref, info) for one case, computed once."""
    kind, (n, p, m), seed = case
    rng = np.random.default_rng([seed, n, p, m, 2024])
    inst, (z, value, info) = ref.random_instance(rng, n, p, m, kind, return_ref=True)
    return inst, z, value, info


@functools.cache
def _jitted():
    return jax.jit(lj.rrls)


def _args(inst):
    return (inst["A"], inst["b"], inst["C"], inst["V"], inst["W"], inst["gamma"],
            inst["lo"], inst["hi"])


@functools.cache
def solve(case):
    """lj.rrls on one case, as NumPy (z, lam, value), computed once."""
    inst = reference(case)[0]
    out = _jitted()(*_args(inst))
    z, lam, value = out[0], out[1], out[2]
    assert z.dtype == np.float64 and lam.dtype == np.float64 and value.dtype == np.float64
    assert z.shape == inst["lo"].shape and np.shape(lam) == () and np.shape(value) == ()
    return np.asarray(z), float(lam), float(value)


# ---------------------------------------------------------------------------
# Agreement with the reference
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_value_and_z_match_reference(case):
    _, z_ref, v_ref, info = reference(case)
    z, _, value = solve(case)
    assert abs(value - v_ref) <= VALUE_RTOL * abs(v_ref), (value, v_ref)
    np.testing.assert_allclose(z, z_ref, rtol=0, atol=Z_ATOL)


@functools.cache
def _jitted_search(search):
    return jax.jit(functools.partial(lj.rrls, search=search, full_output=True))


#: the shapes of the golden-section and grid searches: the smallest, the paper's LRMPC size and the
#: largest, the three with hard cases (the search is one-dimensional in lambda whatever the shape;
#: every shape compiles its own program per search, ~1.5 s each, and the secant search of
#: test_value_and_z_match_reference covers all six)
SEARCH_SHAPES = [(2, 2, 1), (5, 5, 6), (8, 8, 6)]
SEARCH_CASES = [c for c in CASES if c[1] in SEARCH_SHAPES]


@pytest.mark.parametrize("search", ["golden", "grid"])
@pytest.mark.parametrize("case", SEARCH_CASES, ids=[IDS[CASES.index(c)] for c in SEARCH_CASES])
def test_other_searches_match_reference(case, search):
    """The paper's golden-section search and the parallel grid meet the same
    contract as the default secant search (every kind of case, on SEARCH_SHAPES)."""
    inst, z_ref, v_ref, info = reference(case)
    sol = _jitted_search(search)(*_args(inst))
    assert bool(sol.converged)
    assert abs(float(sol.value) - v_ref) <= VALUE_RTOL * abs(v_ref), (float(sol.value), v_ref)
    np.testing.assert_allclose(np.asarray(sol.z), z_ref, rtol=0, atol=Z_ATOL)
    assert abs(float(sol.lam) - info["lam"]) <= LAM_RTOL * info["lam"]


def test_secant_uses_few_evaluations():
    """On the interior-case instances the secant search stops after a handful of
    J(lambda) evaluations (the golden section always spends its 40 iterations and more)."""
    evals = []
    for case in CASES:
        if reference(case)[3]["lam_rel_gap"] > 1e-6:
            evals.append(int(_jitted_search("secant")(*_args(reference(case)[0])).evaluations))
    assert len(evals) >= 10
    assert np.median(evals) <= 15 and max(evals) <= 40, evals


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_z_within_bounds(case):
    inst = reference(case)[0]
    z, _, _ = solve(case)
    assert np.all(np.isfinite(z))
    assert np.all(z >= inst["lo"]) and np.all(z <= inst["hi"]), (z, inst["lo"], inst["hi"])


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_lambda(case):
    """lam >= lambda_min (up to eigenvalue rounding) and lam matches the
    reference (lam* = lambda_min in the hard case)."""
    _, _, _, info = reference(case)
    _, lam, _ = solve(case)
    lam_min = info["lam_min"]
    assert lam >= lam_min * (1 - 1e-12), (lam, lam_min)
    assert abs(lam - info["lam"]) <= LAM_RTOL * info["lam"], (lam, info["lam"], lam_min)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_value_is_robust_objective_at_z(case):
    """value equals ||z||_V^2 + max_xi ||A z - b + C xi||_W^2 at the returned z."""
    inst = reference(case)[0]
    z, _, value = solve(case)
    Fz = float(z @ inst["V"] @ z) + ref.worst_case(
        z, inst["A"], inst["b"], inst["C"], inst["W"], inst["gamma"])
    assert abs(value - Fz) <= VALUE_RTOL * abs(Fz), (value, Fz)


def test_instance_classes_present():
    """The set holds both hard-case (lam* = lambda_min) and interior-case
    (lam* > lambda_min) instances, each kind as designed."""
    infos = {case: reference(case)[3] for case in CASES}
    hard = [c for c, i in infos.items() if i["lam_rel_gap"] <= HARD_RTOL]
    interior = [c for c, i in infos.items() if i["lam_rel_gap"] > 1e-6]
    assert len(CASES) >= 50
    assert len(hard) >= 10, len(hard)
    assert len(interior) >= 10, len(interior)
    for case, info in infos.items():
        if case[0] in ("hard", "hard_large"):
            assert info["lam_rel_gap"] <= HARD_RTOL, case
        if case[0] == "hard_infeasible":
            assert not info["kink_feasible"] and info["lam_rel_gap"] > 1e-6, case
        if case[0] == "interior":
            assert info["n_active"] == 0, case
        if case[0] == "active":
            assert info["n_active"] > 0, case
    # Interior-case instances with free variables (not only box corners).
    assert any(i["n_active"] < c[1][0] for c, i in infos.items() if c in interior)
    # Hard-case instances with the paper's size, and with a repeated top
    # eigenvalue of C^T W C (the hard-case equality is then a system of
    # U_top^T C^T W (A z - b) = 0, one row per top eigenvector).
    assert sum(c[1] == (5, 5, 6) for c in hard) >= 4
    assert sum(c[0] == "repeated" for c in hard) >= 2


# ---------------------------------------------------------------------------
# The dual function J(lam), computed with NumPy (tests/reference_rrls.py)
# ---------------------------------------------------------------------------

J_CASES = [c for c in CASES if (c[0], c[2]) in {
    ("hard", 0), ("hard", 1), ("interior", 0), ("active", 1), ("hard_infeasible", 0)}
    and c[1] in {(5, 5, 6), (3, 4, 2), (2, 2, 1)}]


@pytest.mark.parametrize("case", J_CASES, ids=[IDS[CASES.index(c)] for c in J_CASES])
def test_J_unimodal_and_bounds_value(case):
    """J(lam) = min_box ||z||_V^2 + lam gamma^2 + ||Az - b||^2_{W(lam)} is convex in
    lam (so unimodal on a log-grid of lam - lambda_min); by the S-lemma every
    J(lam) >= the min-max value, with equality in the limit inf_lam J."""
    inst, _, v_ref, info = reference(case)
    _, _, value = solve(case)
    lam_min = info["lam_min"]
    deltas = lam_min * np.logspace(-10, 6, 161)
    J = np.array([ref.J_of_lambda(d, **inst) for d in deltas])
    noise = 1e-12 * np.maximum(np.abs(J[1:]), np.abs(J[:-1]))  # relative, per step
    k = int(np.argmin(J))
    assert np.all(np.diff(J)[:k] <= noise[:k]), "J not decreasing before its minimum"
    assert np.all(np.diff(J)[k:] >= -noise[k:]), "J not increasing after its minimum"
    assert J.min() >= value * (1 - 1e-9), (J.min(), value)  # weak duality
    assert J.min() >= v_ref * (1 - 1e-12)
    if info["lam_rel_gap"] <= HARD_RTOL:  # hard case: J increases from lambda_min on
        assert J[0] <= J.min() * (1 + 1e-12)
    # Strong duality: the minimum of J over lam is the returned value.
    lo_t = np.log(deltas[max(k - 1, 0)] / lam_min)
    hi_t = np.log(deltas[min(k + 1, deltas.size - 1)] / lam_min)
    res = ref.scipy.optimize.minimize_scalar(
        lambda t: ref.J_of_lambda(lam_min * np.exp(t), **inst), bounds=(lo_t, hi_t),
        method="bounded", options=dict(xatol=1e-10))
    assert abs(min(res.fun, J.min()) - value) <= VALUE_RTOL * abs(value)


# ---------------------------------------------------------------------------
# Edge cases of the contract (gamma = 0, C = 0)
# ---------------------------------------------------------------------------


def _nominal(inst):
    pb = ref.RobustLS(**inst)
    z = pb.nominal()
    r = inst["A"] @ z - inst["b"]
    return z, float(z @ inst["V"] @ z + r @ inst["W"] @ r)


def test_gamma_zero_is_nominal():
    inst = dict(reference(("active", (3, 4, 2), 0))[0])
    inst["gamma"] = 0.0
    z_nom, v_nom = _nominal(inst)
    z, lam, value = (np.asarray(o) for o in lj.rrls(*_args(inst))[:3])
    assert abs(float(value) - v_nom) <= VALUE_RTOL * v_nom
    np.testing.assert_allclose(z, z_nom, rtol=0, atol=Z_ATOL)


def test_zero_C_is_nominal():
    inst = dict(reference(("active", (3, 4, 2), 0))[0])
    inst["C"] = np.zeros_like(inst["C"])
    z_nom, v_nom = _nominal(inst)
    z, lam, value = (np.asarray(o) for o in lj.rrls(*_args(inst))[:3])
    assert abs(float(value) - v_nom) <= VALUE_RTOL * v_nom
    np.testing.assert_allclose(z, z_nom, rtol=0, atol=Z_ATOL)
    assert float(lam) >= 0.0


# ---------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------


def _good():
    rng = np.random.default_rng(7)
    n, p, m = 3, 3, 2
    return dict(A=rng.standard_normal((p, n)), b=rng.standard_normal(p),
                C=rng.standard_normal((p, m)), V=np.eye(n), W=np.eye(p), gamma=0.5,
                lo=-np.ones(n), hi=np.ones(n))


def _bad(name):
    d = _good()
    if name == "A_1d":
        d["A"] = d["A"][0]
    elif name == "A_cols":
        d["A"] = np.ones((3, 4))
    elif name == "b_length":
        d["b"] = np.ones(4)
    elif name == "C_rows":
        d["C"] = np.ones((4, 2))
    elif name == "V_shape":
        d["V"] = np.eye(2)
    elif name == "W_shape":
        d["W"] = np.eye(4)
    elif name == "lo_shape":
        d["lo"] = -np.ones(2)
    elif name == "hi_shape":
        d["hi"] = np.ones(4)
    elif name == "gamma_vector":
        d["gamma"] = np.array([0.5, 0.5])
    elif name == "b_nan":
        d["b"][1] = np.nan
    elif name == "gamma_negative":
        d["gamma"] = -0.1
    elif name == "lo_gt_hi":
        d["lo"][0] = d["hi"][0] + 1.0
    elif name == "V_not_psd":
        d["V"] = np.diag([1.0, -1.0, 1.0])
    elif name == "W_not_psd":
        d["W"] = np.diag([1.0, 1.0, -0.5])
    else:
        raise AssertionError(name)
    return d


BAD = ["A_1d", "A_cols", "b_length", "C_rows", "V_shape", "W_shape", "lo_shape",
       "hi_shape", "gamma_vector", "b_nan", "gamma_negative", "lo_gt_hi", "V_not_psd",
       "W_not_psd"]


def test_good_input_accepted():
    z, lam, value = lj.rrls(*_args(_good()))[:3]
    assert np.all(np.isfinite(np.asarray(z)))


@pytest.mark.parametrize("name", BAD)
def test_bad_input_raises(name):
    """Checked eagerly (concrete NumPy inputs, outside jit)."""
    with pytest.raises(ValueError):
        lj.rrls(*_args(_bad(name)))
