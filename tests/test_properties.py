"""Property-based tests (Hypothesis) of the numerical kernels against independent references.

Each property draws its instances freely (numbers) from a small set of shapes (every shape is
one XLA compilation of the kernel) and compares with a reference that shares no code with
lrmpc_jax:

- ``solve_box_qp``: exact enumeration of the 3^n active sets (tests/helpers.enumerate_box_qp)
  and scipy ``lsq_linear`` (BVLS on the Cholesky factor), projected-gradient KKT residual in numpy;
- ``ineq_qp.solve_qp``: enumeration of the linearly independent active sets and the numpy KKT
  residual of tests/test_ineq_qp.py, on feasible, degenerate (duplicated / scaled / mirrored /
  zero rows, rows active at the drawn feasible point) and infeasible instances;
- ``rrls``: the primal brute force of tests/reference_rrls.py (exact worst case, multi-start
  L-BFGS-B, Newton polish, hard-case kink QP), incl. near-hard instances (lambda* - lambda_min
  tiny) and the MPC-like hard case;
- ``linearize``: 4th-order central differences of a numpy RK4 rollout of random polynomial /
  tanh models (the same formula evaluated with numpy);
- Droop ``equilibrium``: the numpy right-hand side at the returned point, scipy ``brentq`` on
  the scalar steady-state equation in Q, and the feasibility condition S_in > K_Q X_e;
- ``NMPC.solve`` / ``LRMPC.solve`` on random admissible states of the paper's problem: bounds,
  status, the numpy cost, first-order optimality by finite differences and scipy SLSQP.

Settings: the profile ``lrmpc-properties`` (derandomized, no deadline, no example database);
``LRMPC_HYPOTHESIS_EXAMPLES=<n>`` raises every test's example count (default: the per-test
counts below, sized so that the file runs in well under 3 minutes on 2 CPU cores).
"""

from __future__ import annotations

import functools
import os

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

import lrmpc_jax as lj
from lrmpc_jax import RESULTS
from lrmpc_jax.solvers.ineq_qp import solve_qp

try:
    from . import helpers
    from . import reference_rrls as ref
    from . import strategies as sts
    from .test_ineq_qp import enumerate_qp, np_kkt
except ImportError:
    import helpers
    import reference_rrls as ref
    import strategies as sts
    from test_ineq_qp import enumerate_qp, np_kkt

EPS = np.finfo(np.float64).eps
STATUS_CODES = {RESULTS.SUCCESSFUL, RESULTS.MAX_STEPS_REACHED, RESULTS.NONFINITE, RESULTS.QP_NOT_CONVERGED,
                RESULTS.LINESEARCH_FAILED, RESULTS.INFEASIBLE}

settings.register_profile(
    "lrmpc-properties",
    derandomize=True,
    deadline=None,
    database=None,
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)
_PROFILE = settings.get_profile("lrmpc-properties")
_EXAMPLES = os.environ.get("LRMPC_HYPOTHESIS_EXAMPLES")


def examples(default: int):
    """The profile with ``default`` examples (``LRMPC_HYPOTHESIS_EXAMPLES`` overrides it)."""
    return settings(_PROFILE, max_examples=int(_EXAMPLES) if _EXAMPLES else default)


floats, arrays = sts.floats, sts.arrays


# =============================================================================== box QP

BOX_N = (2, 3, 5)


@st.composite
def box_qps(draw):
    n = draw(st.sampled_from(BOX_N))
    H, cond = draw(sts.spd(n, max_cond=1e6))
    g = np.asarray(draw(arrays((n,), -10.0, 10.0)))
    lo, hi = draw(sts.box_bounds(n))
    return H, g, lo, hi, cond


def _bvls(H, g, lo, hi):
    """scipy lsq_linear (BVLS) on 1/2 |L'z + L^-1 g|^2 (H = L L'); variables with lo == hi eliminated."""
    fixed = lo == hi
    z = np.where(fixed, lo, 0.0)
    F = ~fixed
    if not F.any():
        return z
    HF = H[np.ix_(F, F)]
    gF = g[F] + H[np.ix_(F, fixed)] @ z[fixed]
    L = np.linalg.cholesky(HF)
    r = scipy.optimize.lsq_linear(L.T, -np.linalg.solve(L, gF), bounds=(lo[F], hi[F]), method="bvls", tol=1e-15)
    z[F] = np.clip(r.x, lo[F], hi[F])
    return z


@examples(60)
@given(box_qps())
def test_box_qp_matches_enumeration_and_bvls(inst):
    """Solution and value equal the exact enumeration; KKT residual at rounding level.

    Tolerances: the residual of a backward-stable solve is O(eps |H| |z|) whatever the
    conditioning (1e-12 relative leaves a ~50x margin at n = 5); z itself is accurate to
    O(cond eps) relative (both the kernel and the reference), hence 100 cond eps + 1e-13.
    """
    H, g, lo, hi, cond = inst
    event(f"cond {'<= 1e3' if cond <= 1e3 else '> 1e3'}")
    sol = lj.solve_box_qp(H, g, lo, hi)
    z = np.asarray(sol.z)
    assert bool(sol.converged) and int(sol.status) == RESULTS.SUCCESSFUL
    assert np.all(np.isfinite(z)) and np.all(z >= lo) and np.all(z <= hi)
    assert np.all(z[lo == hi] == lo[lo == hi])
    scale = 1.0 + np.abs(g).max() + np.abs(H).max() * np.abs(z).max()
    grad = H @ z + g
    assert np.max(np.abs(z - np.clip(z - grad, lo, hi))) <= 1e-12 * scale
    assert float(sol.kkt_error) <= 1e-12 * scale
    z_ref, f_ref = helpers.enumerate_box_qp(H, g, lo, hi)
    ztol = (100.0 * cond * EPS + 1e-13) * (1.0 + np.abs(z_ref).max())
    np.testing.assert_allclose(z, z_ref, rtol=0, atol=ztol)
    f = 0.5 * z @ H @ z + g @ z
    fscale = 1.0 + abs(0.5 * z @ H @ z) + abs(g @ z)
    assert f <= f_ref + 1e-13 * fscale, (f, f_ref)
    if cond <= 1e3:  # BVLS works on the factor (condition sqrt(cond)); its stopping test is looser
        np.testing.assert_allclose(z, _bvls(H, g, lo, hi), rtol=0, atol=1e-8 * (1.0 + np.abs(z_ref).max()))


# =============================================================================== inequality QP

INEQ_SHAPES = ((2, 3), (4, 6))  # (n, m)


@st.composite
def ineq_qps(draw, kind="feasible"):
    """min 1/2 z'Pz + q'z s.t. lo <= z <= hi, A z <= b, built around a drawn feasible point z_f.

    kind "feasible": b = A z_f + slack (slack 0: the row is active at z_f; some rows b = inf);
    "degenerate": also copies, positive multiples, mirrors (-a z <= -a z_f: an equality through
    z_f) and zero rows; "infeasible": a row and its mirror shifted apart (a z <= b0, a z >= b0 + gap).
    """
    n, m = draw(st.sampled_from(INEQ_SHAPES))
    P, _ = draw(sts.spd(n, max_cond=1e4, scale=(0.1, 5.0)))
    q = np.asarray(draw(arrays((n,), -5.0, 5.0)))
    lo, hi = draw(sts.box_bounds(n, width=(0.05, 3.0)))
    zf = draw(sts.point_in_box(lo, hi))
    # rows with O(1) entries (or exact zeros): both the kernel's and the reference's tolerances are
    # relative to O(1) row norms (row scaling is tested separately below)
    A = np.array(draw(arrays((m, n), -2.0, 2.0, min_abs=1e-3)))
    slack = np.asarray(draw(arrays((m,), 0.0, 2.0)))
    row = draw(st.lists(st.sampled_from(("active", "loose", "loose", "inf")), min_size=m, max_size=m))
    b = A @ zf + np.where(np.array(row) == "active", 0.0, slack)
    b[np.array(row) == "inf"] = np.inf
    if kind == "degenerate":
        for j in range(1, m):
            op = draw(st.sampled_from(("keep", "copy", "scaled", "mirror", "zero")))
            i = draw(st.integers(0, j - 1))
            if op == "copy":
                A[j], b[j] = A[i], b[i]
            elif op == "scaled":
                c = draw(floats(0.1, 10.0))
                A[j], b[j] = c * A[i], c * b[i]
            elif op == "mirror":
                A[j] = -A[i]
                b[i], b[j] = A[i] @ zf, -(A[i] @ zf)
            elif op == "zero":
                A[j], b[j] = 0.0, slack[j]
    elif kind == "infeasible":
        if np.linalg.norm(A[0]) < 0.1:
            A[0, 0] = 1.0
        c = draw(floats(0.1, 10.0))
        gap = draw(floats(0.05, 2.0)) * (1.0 + np.abs(A[0]).sum())
        b[0] = A[0] @ zf + slack[0]
        A[1], b[1] = -c * A[0], -c * (b[0] + gap)
    return P, q, A, b, lo, hi


def _check_feasible_qp(inst):
    P, q, A, b, lo, hi = inst
    sol = solve_qp(P, q, A, b, lo, hi)
    z, y, ylo, yhi = (np.asarray(v) for v in (sol.z, sol.y, sol.y_lo, sol.y_hi))
    assert int(sol.status) == RESULTS.SUCCESSFUL and bool(sol.converged) and not bool(sol.infeasible)
    assert np.all(np.isfinite(z)) and np.all(z >= lo) and np.all(z <= hi)
    assert (y >= 0).all() and (ylo >= 0).all() and (yhi >= 0).all()
    assert np_kkt(P, q, A, b, lo, hi, z, y, ylo, yhi) <= 1e-9  # scaled KKT residual in numpy
    assert float(sol.kkt_error) <= 1e-9
    best = enumerate_qp(P, q, A, b, lo, hi)
    assert best is not None  # feasible by construction: the reference must find a point
    z_ref, f_ref = best
    f = 0.5 * z @ P @ z + q @ z
    # the kernel's point is (KKT-)optimal: its value is the reference's to rounding, and by
    # strong convexity |z - z_ref|_P^2 <= 2 |f - f_ref| + rounding: z agrees to ~1e-8
    assert abs(f - f_ref) <= 1e-10 * (1.0 + abs(f_ref) + abs(q @ z)), (f, f_ref)
    np.testing.assert_allclose(z, z_ref, rtol=0, atol=1e-7 * (1.0 + np.abs(z_ref).max()))


@examples(40)
@given(ineq_qps("feasible"))
def test_ineq_qp_feasible_matches_enumeration(inst):
    _check_feasible_qp(inst)


@examples(40)
@given(ineq_qps("degenerate"))
def test_ineq_qp_degenerate_matches_enumeration(inst):
    _check_feasible_qp(inst)


@examples(25)
@given(ineq_qps("infeasible"))
def test_ineq_qp_infeasible_is_reported_never_nan(inst):
    P, q, A, b, lo, hi = inst
    assert enumerate_qp(P, q, A, b, lo, hi) is None  # the reference agrees: no feasible point
    sol = solve_qp(P, q, A, b, lo, hi)
    assert bool(sol.infeasible) and not bool(sol.converged)
    assert int(sol.status) == RESULTS.INFEASIBLE
    z = np.asarray(sol.z)
    assert np.all(np.isfinite(z)) and np.all(z >= lo) and np.all(z <= hi)
    for v in (sol.y, sol.y_lo, sol.y_hi, sol.kkt_error):
        assert np.all(np.isfinite(np.asarray(v)))


@examples(25)
@given(ineq_qps("feasible"), st.data())
def test_ineq_qp_is_invariant_to_row_scaling(inst, data):
    """Scaling a row (a_i, b_i) by c_i > 0 leaves the QP unchanged: the same z (1e-9) and the same
    force of the rows A'y (metamorphic property; c_i = 10^k, k in [-12, 12]; the extremes in the
    minimal examples below)."""
    P, q, A, b, lo, hi = inst
    c = 10.0 ** np.asarray(data.draw(arrays((A.shape[0],), -12.0, 12.0)))
    s1 = solve_qp(P, q, A, b, lo, hi)
    s2 = solve_qp(P, q, c[:, None] * A, c * b, lo, hi)
    assert int(s1.status) == int(s2.status) == RESULTS.SUCCESSFUL
    z1, z2 = np.asarray(s1.z), np.asarray(s2.z)
    np.testing.assert_allclose(z2, z1, rtol=0, atol=1e-9 * (1.0 + np.abs(z1).max()))
    # the multipliers of duplicated rows are not unique; their combined force A'y is
    y1, y2 = np.asarray(s1.y), np.asarray(s2.y)
    f1, f2 = A.T @ y1, (c[:, None] * A).T @ y2
    np.testing.assert_allclose(f2, f1, rtol=1e-7, atol=1e-9 * (1.0 + np.abs(f1).max()))


@pytest.mark.parametrize("case", ["underflow", "overflow", "dependent_small"])
def test_ineq_qp_row_scale_minimal_examples(case):
    """Minimal examples found by the two properties above (all feasible; the answers hold for every
    row scale s > 0). They failed before the search scaled its rows: rows of norm < ~1e-154 (squared
    norms underflow) were reported INFEASIBLE, > ~1e154 (overflow) SUCCESSFUL at an infeasible z, and a
    dependent row of norm ~1e-14 was taken for infeasible (the ratio test's absolute threshold).

    underflow / overflow: min 1/2|z|^2 on [-0.5, 0.5]^2 s.t. s (z1 + z2) <= -s (three copies), i.e.
    z1 + z2 <= -1, s = 1e-160 / 1e160: z = (-0.5, -0.5) (s in 1e-150 .. 1e150 works).
    dependent_small: min 1/2 z'diag(1, 10)z on [-0.5, 0.5] x [-2.5, -1.5] s.t. s (z1 + z2) <= -3 s (x3),
    s = 1e-14: the only feasible point, the box corner z = (-0.5, -2.5) (s >= 1e-13 works).
    """
    if case == "dependent_small":
        P, A, b = np.diag([1.0, 10.0]), np.full((3, 2), 1e-14), np.full(3, -3e-14)  # three copies: shape (2, 3)
        lo, hi, z_star = np.array([-0.5, -2.5]), np.array([0.5, -1.5]), [-0.5, -2.5]
    else:
        s = 1e-160 if case == "underflow" else 1e160
        P, A, b = np.eye(2), np.full((3, 2), s), np.full(3, -s)
        lo, hi, z_star = -0.5 * np.ones(2), 0.5 * np.ones(2), [-0.5, -0.5]
    sol = solve_qp(P, np.zeros(2), A, b, lo, hi)
    assert int(sol.status) == RESULTS.SUCCESSFUL
    np.testing.assert_allclose(np.asarray(sol.z), z_star, atol=1e-12)


# =============================================================================== rrls

RRLS_SHAPES = ((2, 2, 1), (4, 4, 3))  # (n, p, m); p == n allows the MPC-like instances


@st.composite
def rrls_instances(draw, kind):
    """min_{lo<=z<=hi} max_{|xi|<=gamma} |z|_V^2 + |Az - b + C xi|_W^2.

    kind "random": random data and box; "mpc": the paper's structure (A lower triangular, C
    nearly rank one growing along the horizon, box from input bounds; mostly the hard case
    lambda* = lambda_min); "near_hard": the box placed beside the hard-case hyperplane
    q_1'(Az - b) = 0, missing it by a relative margin drawn in [1e-9, 1e-2], with gamma large
    enough, so that lambda* - lambda_min is tiny but positive (relative gaps 1e-10 .. 1e-3).
    """
    n, p, m = draw(st.sampled_from(RRLS_SHAPES))
    V, _ = draw(sts.spd(n, max_cond=10.0, scale=(0.2, 2.0)))
    W, _ = draw(sts.spd(p, max_cond=10.0, scale=(0.2, 2.0)))
    if kind == "mpc":
        t = np.arange(1, n + 1, dtype=float)
        a0 = draw(floats(0.1, 0.3))
        f = np.asarray(draw(arrays((n, n), 0.9, 1.1)))
        A = np.tril(a0 * (1.0 + 0.1 * (t[:, None] - t[None, :])) * f)
        cs = np.array(draw(arrays((m,), 0.02, 0.1)))
        cs[draw(st.integers(0, m - 1))] *= draw(floats(10.0, 30.0))
        C = t[:, None] * cs[None, :] * (1.0 + 0.05 * np.asarray(draw(arrays((n, m)))))
        gamma = 10.0 ** draw(floats(-1.5, 1.0))
        b = np.asarray(draw(arrays((n,)))) * t / n
        u_ref = np.asarray(draw(arrays((n,), 0.4, 1.2)))
        lo, hi = -u_ref, 1.6 - u_ref
    else:
        A = np.asarray(draw(arrays((p, n), -2.0, 2.0))) + np.eye(p, n)  # (shrinking otherwise makes A = 0)
        C = np.array(draw(arrays((p, m))))
        C[0, 0] += 0.5  # C != 0 (the nominal case C = 0 has its own test in test_rrls.py)
        b = np.asarray(draw(arrays((p,), -2.0, 2.0)))
        gamma = draw(floats(0.1, 2.0))
        if kind == "random":
            c = np.asarray(draw(arrays((n,))))
            w = np.asarray(draw(arrays((n,), 0.1, 1.5)))
        else:  # near_hard, the construction of reference_rrls' "hard_infeasible" with a tiny margin
            pb = ref.RobustLS(A, b, C, V, W, gamma)
            P1, q1 = pb.P[0], pb.q[0]
            assume(np.linalg.norm(P1) > 1e-2)
            w = np.asarray(draw(arrays((n,), 0.3, 1.0)))
            reach = float(np.abs(P1) @ w)
            margin = 10.0 ** draw(floats(-9.0, -2.0))
            # the l1-like kink term 2 gamma |q_1'(Az - b)| must dominate the O(10) smooth gradient for
            # the optimum to sit on the face next to the hyperplane (then lambda* - lambda_min ~ margin)
            gamma = draw(floats(0.3, 10.0)) * 10.0 / float(np.linalg.norm(P1))
            target = draw(st.sampled_from((-1.0, 1.0))) * (reach + margin * (1.0 + reach))
            c = P1 * (target + q1) / float(P1 @ P1)  # P1 c - q1 = target
        lo, hi = c - w, c + w
    return dict(A=A, b=b, C=C, V=V, W=W, gamma=float(gamma), lo=lo, hi=hi)


def _check_rrls(inst):
    """lj.rrls against the primal brute force.

    Tolerances are those of tests/test_rrls.py (value 1e-7 relative, z 1e-5, lambda 1e-5
    relative): the reference's own certificates are at 1e-10 (smooth) / 1e-8 (kink) and the
    bilevel search stops on lambda, where J is flat (an error d in lambda costs ~d^2 in value).
    """
    try:
        z_ref, v_ref, info = ref.classify(inst)
    except RuntimeError:  # the reference's active-set QP cycles on some degenerate draws (rank-1 A, ...)
        event("rejected: reference failed")
        assume(False)
    gap = info["lam_rel_gap"]
    event("hard" if gap <= 1e-9 else ("near-hard (gap <= 1e-4)" if gap <= 1e-4 else "interior"))
    sol = lj.rrls(*(inst[k] for k in ("A", "b", "C", "V", "W", "gamma", "lo", "hi")), full_output=True)
    z, value, lam = np.asarray(sol.z), float(sol.value), float(sol.lam)
    assert bool(sol.converged) and int(sol.status) == RESULTS.SUCCESSFUL
    assert np.all(np.isfinite(z)) and np.all(z >= inst["lo"]) and np.all(z <= inst["hi"])
    Fz = ref.RobustLS(**inst).F(z)[0]  # exact robust objective at the kernel's z
    assert abs(value - Fz) <= 1e-7 * abs(Fz), (value, Fz)
    assert Fz <= v_ref * (1 + 1e-7), (Fz, v_ref)  # not worse than the reference
    assert value >= v_ref * (1 - 1e-7), (value, v_ref)  # and no better than the optimum
    np.testing.assert_allclose(z, z_ref, rtol=0, atol=1e-5)
    assert lam >= info["lam_min"] * (1 - 1e-12)
    assert abs(lam - info["lam"]) <= 1e-5 * info["lam"], (lam, info["lam"], info["lam_min"])


@examples(25)
@given(rrls_instances("random"))
def test_rrls_random_matches_reference(inst):
    _check_rrls(inst)


@examples(25)
@given(rrls_instances("mpc"))
def test_rrls_mpc_like_matches_reference(inst):
    _check_rrls(inst)


@examples(25)
@given(rrls_instances("near_hard"))
def test_rrls_near_hard_case_matches_reference(inst):
    _check_rrls(inst)


# =============================================================================== linearize

LIN_SHAPES = ((1, 1, 1), (2, 2, 3), (4, 1, 2))  # (nx, nu, ntheta)
LIN_NP, LIN_TS, LIN_TD = 3, 0.2, 0.05


def _nw(nx, nu, nth):
    return nx * nx + nx * nu + nx * nth + nx


def _rhs_factory(xp, nx, nu, nth):
    """A random smooth model dx/dt = f(x, u, theta); its coefficients are the exogenous input w
    (data, not part of the static model: one compilation per shape). Written once for numpy and
    jax.numpy (``xp``)."""

    def rhs(x, u, w, theta):
        u = xp.reshape(u, (nu,))
        i = 0
        A = xp.reshape(w[i:i + nx * nx], (nx, nx))
        i += nx * nx
        B = xp.reshape(w[i:i + nx * nu], (nx, nu))
        i += nx * nu
        T = xp.reshape(w[i:i + nx * nth], (nx, nth))
        i += nx * nth
        e = w[i:i + nx]
        s = T @ theta
        return (-(1.0 + 0.5 * xp.tanh(s) ** 2) * x + A @ xp.tanh(x) + (1.0 + 0.3 * xp.tanh(s)) * (B @ u)
                + 0.2 * e * x * x - 0.05 * x ** 3 + 0.1 * s * xp.tanh(u[0]))

    return rhs


def _output(xp):
    return lambda x: x[0] + 0.25 * xp.tanh(x[-1])


@functools.cache
def _lin_model(nx, nu, nth):
    return lj.Model(rhs=_rhs_factory(jnp, nx, nu, nth), output=_output(jnp), nx=nx, nw=_nw(nx, nu, nth), ntheta=nth,
                    nu=nu, measured_output_index=0, name=f"random-{nx}-{nu}-{nth}")


def _predict_np(shape, x0, U, w, theta):
    """numpy RK4 rollout of the same model: outputs after each of the Np samples."""
    nx, nu, nth = shape
    f = _rhs_factory(np, nx, nu, nth)
    out = _output(np)
    n_sub = int(round(LIN_TS / LIN_TD))
    x, ys = np.array(x0, float), []
    for k in range(LIN_NP):
        x = helpers.rk4_numpy(lambda xx: f(xx, U[k], w, theta), x, LIN_TD, n_sub)
        ys.append(out(x))
    return np.array(ys)


@st.composite
def lin_cases(draw):
    shape = draw(st.sampled_from(LIN_SHAPES))
    nx, nu, nth = shape
    x = np.asarray(draw(arrays((nx,), -2.0, 2.0)))
    U = np.asarray(draw(arrays((LIN_NP, nu), -1.5, 1.5)))
    w = np.asarray(draw(arrays((_nw(nx, nu, nth),))))
    theta = np.asarray(draw(arrays((nth,))))
    return shape, x, U, w, theta


def _fd(fun, v0, h):
    """4th-order central differences of fun (vector valued) at v0, one column per entry."""
    cols = []
    for j in range(v0.size):
        e = np.zeros_like(v0)
        e[j] = h
        cols.append((8.0 * (fun(v0 + e) - fun(v0 - e)) - (fun(v0 + 2 * e) - fun(v0 - 2 * e))) / (12.0 * h))
    return np.stack(cols, axis=1)


@examples(30)
@given(lin_cases())
def test_linearize_matches_central_differences(case):
    """G_nom = the numpy rollout (1e-12); G_u, G_theta = 4th-order central differences of it.

    Step h = 1e-3 on O(1) inputs and parameters: truncation ~h^4 |Y^(5)| / 30 ~ 1e-13 and rounding
    ~eps |Y| / h ~ 1e-13 for these smooth O(1) models; the tolerance 1e-8 (relative to the
    largest entry, + 1e-10) keeps a ~1e4 margin. G_u is block lower triangular exactly.
    """
    shape, x, U, w, theta = case
    nx, nu, nth = shape
    prob = lj.make_problem(model=_lin_model(*shape), Np=LIN_NP, Ts=LIN_TS, Td=LIN_TD, V=np.eye(LIN_NP * nu),
                           W=np.eye(LIN_NP), u_min=-2.0, u_max=2.0, theta_nom=theta, dtheta_max=0.1 * np.ones(nth),
                           w=w, x0=x)
    u_arg = U[:, 0] if nu == 1 else U
    G_nom, G_th, G_u = (np.asarray(a) for a in lj.linearize(prob, x, u_arg, w))
    assert G_th.shape == (LIN_NP, nth) and G_u.shape == (LIN_NP, LIN_NP * nu)
    Y0 = _predict_np(shape, x, U, w, theta)
    assert np.all(np.isfinite(Y0))
    np.testing.assert_allclose(G_nom, Y0, rtol=1e-12, atol=1e-12)
    h = 1e-3
    Gu_fd = _fd(lambda v: _predict_np(shape, x, v.reshape(LIN_NP, nu), w, theta), U.reshape(-1), h)
    Gt_fd = _fd(lambda v: _predict_np(shape, x, U, w, v), theta, h)
    for G, G_fd in ((G_u, Gu_fd), (G_th, Gt_fd)):
        np.testing.assert_allclose(G, G_fd, rtol=0, atol=1e-8 * np.abs(G_fd).max() + 1e-10)
    stage = np.repeat(np.arange(LIN_NP), nu)  # stage of each flat (stage-major) input column
    assert np.all(G_u[stage[None, :] > np.arange(LIN_NP)[:, None]] == 0.0)  # causality, exactly


# =============================================================================== Droop equilibrium


@functools.cache
def _paper():
    return lj.paper_problem()


@st.composite
def droop_targets(draw, feasible=True):
    """theta within the +-30 % box, w = [S_in, I] and X_e as a fraction of S_in / K_Q: the
    equilibrium exists iff S_in > K_Q X_e (see the test), so the fraction decides feasibility."""
    th = np.asarray(_paper().theta_nom) * np.asarray(draw(arrays((6,), 0.7, 1.3)))
    w = np.array([draw(floats(50.0, 200.0)), draw(floats(20.0, 2000.0))])
    frac = draw(floats(1e-3, 0.999)) if feasible else draw(floats(1.001, 3.0))
    return th, w, frac * w[0] / th[3]


def _droop_terms(x, D, w, th):
    X, Q, S = x
    S_in, I = w
    rho_m, K_s, mu_bar, K_Q, K_sI, K_iI = th
    rho = rho_m * S / (S + K_s)
    mu = mu_bar * (1 - K_Q / Q) * I / (I + K_sI + I ** 2 / K_iI)
    return np.abs([mu * X, D * X, rho, mu * Q, S_in * D, S * D, rho * X])


@examples(60)
@given(droop_targets(feasible=True))
def test_equilibrium_is_a_steady_state(case):
    """At a feasible target: the numpy ODE right-hand side vanishes (relative to the size of its
    terms, 1e-12), K_Q < Q_e, S_e > 0, and Q_e equals the unique root of the scalar steady-state
    equation found by brentq.

    With X = X_e, dX/dt = 0 gives D = mu(Q), dQ/dt + dS/dt = 0 gives S = S_in - Q X_e, and
    g(Q) = rho(S_in - Q X_e) - a (Q - K_Q) = 0 remains: g is strictly decreasing on
    (K_Q, S_in / X_e), positive at K_Q iff S_in > K_Q X_e and negative at S_in / X_e.
    """
    th, w, X_e = case
    prob = _paper()
    x_e, D_e = lj.equilibrium(prob, X_e, w=w, theta=th)
    x_e, D_e = np.asarray(x_e), float(D_e)
    assert np.all(np.isfinite(x_e)) and np.isfinite(D_e)
    assert x_e[0] == X_e and x_e[1] > th[3] and x_e[2] > 0 and D_e > 0
    f = helpers.droop_numpy(x_e, D_e, w, th)
    rho_m, K_s, mu_bar, K_Q, K_sI, K_iI = th
    a = mu_bar * w[1] / (w[1] + K_sI + w[1] ** 2 / K_iI)
    # residual budget: rounding of the terms, plus the propagation of a root Q_e accurate to a few
    # ulps through S_e = S_in - Q_e X_e (absolute error ~eps S_in: S_e << S_in is ill-conditioned)
    # and D_e = a (1 - K_Q / Q_e), by the Jacobian of f in (Q, S, D)
    X, Q, S = x_e
    mu, mu_Q = a * (1 - K_Q / Q), a * K_Q / Q ** 2
    rho_S = rho_m * K_s / (S + K_s) ** 2
    dQ = 16 * EPS * Q
    dS = 4 * EPS * w[0] + X * dQ
    dD = 4 * EPS * D_e + mu_Q * dQ
    J_Q = np.abs([mu_Q * X, mu_Q * Q + mu, 0.0])
    J_S = np.abs([0.0, rho_S, D_e + rho_S * X])
    J_D = np.abs([X, 0.0, w[0] - S])
    budget = 1e-13 * _droop_terms(x_e, D_e, w, th).max() + J_Q * dQ + J_S * dS + J_D * dD
    assert np.all(np.abs(f) <= budget), (f, budget)

    def g(Q):
        S = w[0] - Q * X_e
        return rho_m * S / (S + K_s) - a * (Q - K_Q)

    Q_ref = scipy.optimize.brentq(g, K_Q, w[0] / X_e, xtol=1e-15, rtol=4 * EPS, maxiter=500)
    # brentq's own accuracy is ~4 eps Q; the closed form's root is exact to a few eps of its
    # (well-separated) coefficients
    assert abs(x_e[1] - Q_ref) <= 1e-11 * Q_ref, (x_e[1], Q_ref)


@examples(20)
@given(droop_targets(feasible=False))
def test_equilibrium_infeasible_target_raises(case):
    th, w, X_e = case
    try:
        lj.equilibrium(_paper(), X_e, w=w, theta=th)
    except ValueError as err:
        assert "X_e" in str(err)
    else:
        raise AssertionError(f"no error for the infeasible target X_e = {X_e} > S_in / K_Q = {w[0] / th[3]}")


# =============================================================================== controllers


@functools.cache
def _controllers():
    prob = _paper()
    return lj.NMPC(prob), lj.LRMPC(prob)


@st.composite
def paper_states(draw):
    """A physical state near the operating point (X in [15, 35], Q in [2.5, 6] > K_Q, S in
    [0.005, 1]) with input references in [0.2, 1.4] and output references X + [-3, 3]."""
    Np = _paper().Np
    x = np.array([draw(floats(15.0, 35.0)), draw(floats(2.5, 6.0)), draw(floats(0.005, 1.0))])
    u_ref = np.asarray(draw(arrays((Np,), 0.2, 1.4)))
    y_ref = x[0] + np.asarray(draw(arrays((Np,), -3.0, 3.0)))
    return x, u_ref, y_ref


def _check_common(sol, prob):
    u = np.asarray(sol.u)
    assert u.shape == (prob.Np,) and np.all(np.isfinite(u))
    assert np.all(u >= float(prob.u_min)) and np.all(u <= float(prob.u_max))
    status = int(sol.status)
    assert status in STATUS_CODES
    assert bool(sol.converged) == (status == RESULTS.SUCCESSFUL)
    assert np.isfinite(float(sol.value))
    return u, status


def _np_cost_and_grad(prob, x, u_ref, y_ref, h=1e-3):
    """The nominal cost with the independent numpy Droop RK4 and its finite-difference gradient."""
    return helpers.nmpc_cost_and_fd_grad(prob, x, u_ref, y_ref, h)


@examples(15)
@given(paper_states())
def test_nmpc_solve_is_a_kkt_point_not_worse_than_slsqp(case):
    """NMPC.solve: finite input inside the bounds, status reported; converged; the reported value
    is the numpy cost at u (1e-10); the projected finite-difference gradient vanishes (first-order
    optimality on the box) and SLSQP started from the NMPC's answer and from clip(u_ref) finds no
    lower cost (1e-8 relative).

    The projected gradient is compared at 1e-6 (1 + |grad|): the SQP stops when the predicted
    decrease falls below 1e-12 of the cost (unresolvable in float64), which leaves a gradient of
    up to ~sqrt(1e-12 c |H|) ~ 1e-5 |grad| in the worst case; the FD error is ~1e-10.
    """
    x, u_ref, y_ref = case
    prob = _paper()
    nmpc, _ = _controllers()
    sol = nmpc.solve(x, u_ref, y_ref)
    u, status = _check_common(sol, prob)
    assert status == RESULTS.SUCCESSFUL and not bool(sol.fallback)
    fg = _np_cost_and_grad(prob, x, u_ref, y_ref)
    c, g = fg(u)
    assert abs(float(sol.value) - c) <= 1e-10 * c, (float(sol.value), c)
    lo, hi = float(prob.u_min), float(prob.u_max)
    pg = np.max(np.abs(u - np.clip(u - g, lo, hi)))
    assert pg <= 1e-6 * (1.0 + np.abs(g).max()), (pg, g)
    best = np.inf
    for u0 in (u, np.clip(u_ref, lo, hi)):
        r = scipy.optimize.minimize(fg, u0, jac=True, method="SLSQP", bounds=[(lo, hi)] * prob.Np,
                                    options={"ftol": 1e-14, "maxiter": 200})
        best = min(best, fg(np.clip(r.x, lo, hi))[0])
    assert c <= best * (1 + 1e-8), (c, best)


@examples(15)
@given(paper_states())
def test_lrmpc_solve_is_finite_bounded_and_robust(case):
    """LRMPC.solve: finite input inside the bounds, status reported, lambda* >= lambda_min; the
    robust value bounds the linearised nominal cost at u from above (xi = 0 is one of the
    parameter deviations the max runs over); and u, value equal the primal brute force of
    tests/reference_rrls.py on the same linearised min-max problem (the paper's raw-unit ball,
    gamma = |dtheta_max| ~ 600: values ~1e2-1e8, mostly the hard case), to the tolerances of
    tests/test_rrls.py (value 1e-7 relative, u 1e-5)."""
    x, u_ref, y_ref = case
    prob = _paper()
    _, lrmpc = _controllers()
    sol = lrmpc.solve(x, u_ref, y_ref)
    u, status = _check_common(sol, prob)
    assert status == RESULTS.SUCCESSFUL and not bool(sol.fallback)
    assert float(sol.lam) >= float(sol.lam_min) * (1 - 1e-12)
    G_nom, G_th, G_u = (np.asarray(a) for a in lj.linearize(prob, x, u_ref))
    e = u - u_ref
    r = G_nom + G_u @ e - y_ref
    nominal_lin = e @ np.asarray(prob.V) @ e + r @ np.asarray(prob.W) @ r
    assert float(sol.value) >= nominal_lin * (1 - 1e-10), (float(sol.value), nominal_lin)
    inst = dict(A=G_u, b=y_ref - G_nom, C=G_th, V=np.asarray(prob.V),
                W=np.asarray(prob.W), gamma=float(np.linalg.norm(np.asarray(prob.dtheta_max))),
                lo=float(prob.u_min) - u_ref, hi=float(prob.u_max) - u_ref)
    try:
        z_ref, v_ref, info = ref.classify(inst)
    except RuntimeError:  # the reference's active-set QP cycles on some degenerate draws
        event("rejected: reference failed")
        assume(False)
    event("hard" if info["lam_rel_gap"] <= 1e-9 else "interior")
    assert abs(float(sol.value) - v_ref) <= 1e-7 * v_ref, (float(sol.value), v_ref)
    np.testing.assert_allclose(u, u_ref + z_ref, rtol=0, atol=1e-5)
