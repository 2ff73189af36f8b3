"""The inequality-constrained QP solvers against independent references.

    min 1/2 z'Pz + q'z   s.t.   lo <= z <= hi,   A z <= b

- ineq_qp.solve_qp (dual active set) against a brute-force enumeration of active
  sets in numpy (every linearly independent subset of rows: its KKT system, kept
  when primal and dual feasible), on random instances incl. degenerate ones
  (duplicated / redundant rows, rows active with zero multiplier, lo == hi, rows
  equal to bounds, infinite bounds and b);
- scipy SLSQP on larger and MPC-like instances; lj.solve_box_qp on box-only ones;
- infeasible instances (reported, finite z), jit / vmap, gradients vs central
  finite differences, status codes, input validation;
- admm_qp.solve_qp_admm against the exact solver (polished and not), its
  infeasibility certificate, and jaxopt.BoxOSQP as a third opinion.
The KKT residual checked here is computed in numpy (np_kkt), not by the library.
"""

import itertools

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from lrmpc_jax import _results as RESULTS
from lrmpc_jax.solvers.admm_qp import solve_qp_admm, solve_qp_admm_core
from lrmpc_jax.solvers.ineq_qp import IneqQPSolution, active_rows, solve_qp, solve_qp_core
from lrmpc_jax.solvers.qp import solve_box_qp

from .helpers import random_ineq_qp

N_SMALL, M_SMALL = 4, 6  # one shape for all enumeration tests (one compilation)
KINDS = ["plain", "duplicate", "pinned", "inf", "weak", "bound_rows"]
SEEDS_PER_KIND = 7


# ----------------------------------------------------------------------------- references


def stacked(A, b, lo, hi):
    n = A.shape[1]
    return np.vstack([A, np.eye(n), -np.eye(n)]), np.concatenate([b, hi, -lo])


def np_kkt(P, q, A, b, lo, hi, z, y, y_lo, y_hi):
    """Scaled KKT residual (stationarity, primal, complementarity, dual) in numpy."""
    C, d = stacked(A, b, lo, hi)
    u = np.concatenate([y, y_hi, y_lo])
    g = P @ z + q + C.T @ u
    stat = np.abs(g).max() / (1 + max(np.abs(P @ z).max(), np.abs(q).max(), np.abs(C.T @ u).max()))
    fin = np.isfinite(d)
    Cz = C[fin] @ z
    s = Cz - d[fin]
    sc = 1 + np.abs(Cz) + np.abs(d[fin])
    prim = max(0.0, (s / sc).max(initial=0.0))
    comp = (np.abs(u[fin] * s) / sc).max(initial=0.0) / (1 + np.abs(u).max(initial=0.0))
    dual = max(0.0, -u.min(initial=0.0))
    assert np.all(u[~fin] == 0)
    return max(stat, prim, comp, dual)


def enumerate_qp(P, q, A, b, lo, hi, tol=1e-9):
    """Brute force: the primal- and dual-feasible KKT point over all independent active sets."""
    C, d = stacked(A, b, lo, hi)
    n = P.shape[0]
    rows = [i for i in range(len(d)) if np.isfinite(d[i])]
    best = None
    for k in range(n + 1):
        for S in itertools.combinations(rows, k):
            N = C[list(S)].T
            if k and np.linalg.matrix_rank(N, tol=1e-10) < k:
                continue
            K = np.block([[P, N], [N.T, np.zeros((k, k))]])
            sol = np.linalg.solve(K, np.concatenate([-q, d[list(S)]]))
            z, u = sol[:n], sol[n:]
            fin = np.isfinite(d)
            viol = (C[fin] @ z - d[fin]) / (1 + np.abs(C[fin] @ z) + np.abs(d[fin]))
            if viol.max(initial=-1.0) <= tol and np.all(u >= -tol * (1 + np.abs(u).max(initial=0.0))):
                obj = 0.5 * z @ P @ z + q @ z
                if best is None or obj < best[1]:
                    best = (z, obj)
    return best  # None: infeasible


def random_qp(rng, n=N_SMALL, m=M_SMALL, kind="plain"):
    P, q, A, b, lo, hi = random_ineq_qp(rng, n, m)
    if kind == "duplicate":  # duplicated and scaled copies of a row
        A[1], b[1] = A[0], b[0]
        A[2], b[2] = 2 * A[0], 2 * b[0]
        A[3], b[3] = A[0] + 1e-3 * A[3], b[0] + 1.0
    elif kind == "pinned":  # lo == hi
        i = rng.integers(n)
        lo[i] = hi[i] = rng.uniform(-0.5, 0.5)
    elif kind == "inf":
        lo[rng.random(n) < 0.4] = -np.inf
        hi[rng.random(n) < 0.4] = np.inf
        b[rng.random(m) < 0.3] = np.inf
    elif kind == "weak":  # a row through the box-only solution: active with (near) zero multiplier
        zb = np.asarray(solve_box_qp(P, q, lo, hi).z)
        b = A @ zb + rng.uniform(0.2, 1.0, m)
        b[0] = A[0] @ zb
        A[1], b[1] = -A[0], -b[0]  # and its mirror: an equality through that point
    elif kind == "bound_rows":  # rows of A equal to (or tighter than) box bounds
        A[0] = 0.0
        A[0, 0], b[0] = 1.0, hi[0]
        A[1] = 0.0
        A[1, 1], b[1] = -1.0, -lo[1] - 0.1
    return P, q, A, b, lo, hi


def objective(P, q, z):
    return 0.5 * z @ P @ z + q @ z


def j(*xs):
    return tuple(jnp.asarray(x) for x in xs)


def check_solution(sol, P, q, A, b, lo, hi, tol=1e-9):
    z, y, ylo, yhi = (np.asarray(v) for v in (sol.z, sol.y, sol.y_lo, sol.y_hi))
    assert int(sol.status) == RESULTS.SUCCESSFUL and bool(sol.converged) and not bool(sol.infeasible)
    assert (y >= 0).all() and (ylo >= 0).all() and (yhi >= 0).all()
    assert (z >= lo).all() and (z <= hi).all()
    assert np_kkt(P, q, A, b, lo, hi, z, y, ylo, yhi) <= tol
    assert float(sol.kkt_error) <= tol


def check_against(sol, inst, ref, atol=1e-8):
    """``sol`` against the brute force ``ref`` (None: infeasible, then reported as such with a finite z)."""
    if ref is None:
        assert bool(sol.infeasible) and int(sol.status) == RESULTS.INFEASIBLE
        assert np.isfinite(np.asarray(sol.z)).all()
        return False
    check_solution(sol, *inst)
    np.testing.assert_allclose(np.asarray(sol.z), ref[0], atol=atol, rtol=0)
    return True


_exact = jax.jit(solve_qp_core)


# ----------------------------------------------------------------------------- exact solver


@pytest.mark.parametrize("kind", KINDS)
def test_exact_vs_enumeration(kind):
    rng = np.random.default_rng(100 + KINDS.index(kind))
    n_feasible = 0
    for _ in range(SEEDS_PER_KIND):
        inst = random_qp(rng, kind=kind)
        ref = enumerate_qp(*inst)
        sol = _exact(*j(*inst))
        if not check_against(sol, inst, ref):
            continue
        n_feasible += 1
        obj = objective(inst[0], inst[1], np.asarray(sol.z))
        assert abs(obj - ref[1]) <= 1e-10 * (1 + abs(ref[1]))
    assert n_feasible >= 5  # >= 30 feasible instances over the 6 kinds (40 with these seeds)


def test_degenerate_special_cases():
    rng = np.random.default_rng(7)
    P, q, A, b, lo, hi = random_qp(rng)
    # every variable pinned: z = lo = hi, whatever A (b loose)
    lo2 = rng.uniform(-0.5, 0.5, N_SMALL)
    sol = _exact(*j(P, q, A, np.abs(A) @ np.ones(N_SMALL) + 1.0, lo2, lo2))
    np.testing.assert_array_equal(np.asarray(sol.z), lo2)
    check_solution(sol, P, q, A, np.abs(A) @ np.ones(N_SMALL) + 1.0, lo2, lo2)
    # all rows of A identical: only one can be active, the result is the single-row solution
    A6 = np.tile(A[:1], (M_SMALL, 1))
    b6 = np.full(M_SMALL, -0.3)
    sol6 = _exact(*j(P, q, A6, b6, lo, hi))
    check_solution(sol6, P, q, A6, b6, lo, hi)
    ref = enumerate_qp(P, q, A6[:1], b6[:1], lo, hi)
    np.testing.assert_allclose(np.asarray(sol6.z), ref[0], atol=1e-10)
    assert int(np.asarray(sol6.active).sum()) <= 1
    # zero rows: b >= 0 harmless
    A0 = A.copy()
    A0[2] = 0.0
    b0 = b.copy()
    b0[2] = 0.0
    check_solution(_exact(*j(P, q, A0, b0, lo, hi)), P, q, A0, b0, lo, hi)
    # unconstrained (all b = inf, infinite box): z = -P^-1 q, 0 iterations
    inf = np.full(N_SMALL, np.inf)
    solu = _exact(*j(P, q, A, np.full(M_SMALL, np.inf), -inf, inf))
    np.testing.assert_allclose(np.asarray(solu.z), -np.linalg.solve(P, q), rtol=1e-12)
    assert int(solu.iterations) == 0


def test_box_only_vs_solve_box_qp():
    rng = np.random.default_rng(3)
    for _ in range(4):
        P, q, _, _, lo, hi = random_qp(rng, n=6)
        sol = solve_qp(P, q, lo=lo, hi=hi)
        ref = solve_box_qp(P, q, lo, hi)
        np.testing.assert_allclose(np.asarray(sol.z), np.asarray(ref.z), atol=1e-12)
        check_solution(sol, P, q, np.zeros((0, 6)), np.zeros(0), lo, hi)


def _slsqp(P, q, A, b, lo, hi):
    fin = np.isfinite(b)
    cons = [{"type": "ineq", "fun": lambda z: b[fin] - A[fin] @ z, "jac": lambda z: -A[fin]}]
    bounds = [(None if not np.isfinite(a) else a, None if not np.isfinite(c) else c) for a, c in zip(lo, hi)]
    z0 = np.clip(np.zeros(len(q)), lo, hi)
    r = minimize(lambda z: objective(P, q, z), z0, jac=lambda z: P @ z + q, method="SLSQP", bounds=bounds,
                 constraints=cons, options={"ftol": 1e-12, "maxiter": 1000})
    assert r.success, r.message
    return r.x


def mpc_qp(rng, Np=10, nu=2, nx=4, margin=0.6):
    """Condensed MPC QP: z the stacked inputs in [-1, 1]; A z <= b the state bounds over the horizon."""
    Ad = rng.normal(size=(nx, nx))
    Ad = 0.95 * Ad / np.abs(np.linalg.eigvals(Ad)).max() + 0.05 * np.eye(nx)
    Bd = rng.normal(size=(nx, nu))
    x0 = 2.0 * rng.normal(size=nx)
    Phi = np.zeros((Np * nx, nx))
    Gam = np.zeros((Np * nx, Np * nu))
    Ak = np.eye(nx)
    for k in range(Np):
        Ak = Ad @ Ak
        Phi[k * nx:(k + 1) * nx] = Ak
        for i in range(k + 1):
            Gam[k * nx:(k + 1) * nx, i * nu:(i + 1) * nu] = np.linalg.matrix_power(Ad, k - i) @ Bd
    P = Gam.T @ Gam + 0.1 * np.eye(Np * nu)
    P = 0.5 * (P + P.T)
    q = Gam.T @ (Phi @ x0 - np.tile(rng.normal(size=nx), Np))
    xf = Gam @ rng.uniform(-0.5, 0.5, Np * nu)  # a feasible trajectory (minus the free response)
    A = np.vstack([Gam, -Gam])
    b = np.concatenate([xf + rng.uniform(0.05, margin, Np * nx), -xf + rng.uniform(0.05, margin, Np * nx)])
    return P, q, A, b, -np.ones(Np * nu), np.ones(Np * nu)


def test_exact_vs_scipy_larger():
    rng = np.random.default_rng(11)
    insts = []
    for kind in ("plain", "inf"):
        P, q, A, b, lo, hi = random_qp(rng, n=12, m=30, kind=kind)
        zf = 0.5 * np.clip(rng.uniform(-1, 1, 12), lo, hi)  # feasible by construction
        b = np.where(np.isfinite(b), A @ zf + rng.uniform(0.0, 1.0, 30), np.inf)
        insts.append((P, q, A, b, lo, hi))
    insts += [mpc_qp(rng) for _ in range(2)]
    for inst in insts:
        sol = solve_qp(*inst)
        check_solution(sol, *inst)
        zs = _slsqp(*inst)
        z = np.asarray(sol.z)
        np.testing.assert_allclose(z, zs, atol=1e-5)
        # the exact solution is at least as good as SLSQP's (which may be slightly infeasible)
        assert objective(inst[0], inst[1], z) <= objective(inst[0], inst[1], zs) + 1e-7
        assert int(np.asarray(sol.active).sum()) > 0  # the rows matter


_exact_warm = jax.jit(lambda P, q, A, b, lo, hi, g: solve_qp_core(P, q, A, b, lo, hi, warm_active=g))


@pytest.mark.parametrize("kind", KINDS)
def test_warm_start_vs_enumeration(kind):
    """A guessed active set (the exact one, a random one, its complement, a neighbouring QP's)
    changes the iterations, never the minimiser: each warm solve equals the brute-force
    enumeration; the exact guess needs no active-set change."""
    rng = np.random.default_rng(300 + KINDS.index(kind))
    checked = 0
    for _ in range(SEEDS_PER_KIND):
        inst = random_qp(rng, kind=kind)
        ref = enumerate_qp(*inst)
        cold = _exact(*j(*inst))
        mask = np.asarray(active_rows(cold))
        P, q, A, b, lo, hi = inst
        near = _exact(*j(P, q + 0.3 * rng.normal(size=q.shape), A, b, lo, hi))  # a neighbouring QP
        guesses = [mask, ~mask, rng.random(mask.size) < 0.5, np.ones_like(mask), np.asarray(active_rows(near))]
        for g in guesses:
            checked += check_against(_exact_warm(*j(*inst), jnp.asarray(g)), inst, ref)
        if ref is not None:
            assert int(_exact_warm(*j(*inst), jnp.asarray(mask)).iterations) <= 1
    assert checked >= 15  # >= 3 feasible instances x 5 guesses per kind


def test_warm_start_infeasible():
    for inst in infeasible_instances():
        n = inst[0].shape[0]
        for g in (np.ones(inst[2].shape[0] + 2 * n, bool), np.zeros(inst[2].shape[0] + 2 * n, bool)):
            sol = _exact_warm(*j(*inst), jnp.asarray(g))
            assert bool(sol.infeasible) and int(sol.status) == RESULTS.INFEASIBLE
            assert np.isfinite(np.asarray(sol.z)).all()


def infeasible_instances():
    rng = np.random.default_rng(5)
    P, q, A, b, lo, hi = random_qp(rng)
    out = []
    A1, b1 = A.copy(), b.copy()  # a z <= -1 and -a z <= -1 (a z >= 1)
    A1[1], b1[0], b1[1] = -A1[0], -1.0, -1.0
    out.append((P, q, A1, b1, lo, hi))
    A2, b2 = A.copy(), b.copy()  # sum z >= n + 1 with z <= 1
    A2[0], b2[0] = -np.ones(N_SMALL), -(N_SMALL + 1.0)
    out.append((P, q, A2, b2, lo, np.ones(N_SMALL)))
    A3, b3 = A.copy(), b.copy()  # a zero row with b < 0
    A3[3], b3[3] = 0.0, -1e-3
    out.append((P, q, A3, b3, lo, hi))
    A4, b4 = A.copy(), np.full(M_SMALL, np.inf)  # pinned variable against a row
    lo4, hi4 = lo.copy(), hi.copy()
    lo4[0] = hi4[0] = 0.5
    A4[2] = 0.0
    A4[2, 0], b4[2] = 1.0, 0.4
    out.append((P, q, A4, b4, lo4, hi4))
    return out


def test_infeasible():
    for inst in infeasible_instances():
        assert enumerate_qp(*inst) is None
        sol = solve_qp(*inst)
        z = np.asarray(sol.z)
        assert bool(sol.infeasible) and not bool(sol.converged)
        assert int(sol.status) == RESULTS.INFEASIBLE
        assert np.isfinite(z).all() and (z >= inst[4]).all() and (z <= inst[5]).all()
        for v in (sol.y, sol.y_lo, sol.y_hi, sol.kkt_error):
            assert np.isfinite(np.asarray(v)).all()
        sa = solve_qp_admm(*inst)
        assert bool(sa.infeasible) and int(sa.status) == RESULTS.INFEASIBLE
        assert np.isfinite(np.asarray(sa.z)).all()
    assert "infeasible" in RESULTS.message(RESULTS.INFEASIBLE)


N_DIAG = 2  # trailing diagonal block of the n_diag tests (N_SMALL variables in all)
_exact_diag = jax.jit(lambda P, q, A, b, lo, hi: solve_qp_core(P, q, A, b, lo, hi, n_diag=N_DIAG))
_exact_diag_warm = jax.jit(lambda P, q, A, b, lo, hi, g: solve_qp_core(P, q, A, b, lo, hi, warm_active=g,
                                                                        n_diag=N_DIAG))


def diag_block(inst, rng, slack=False):
    """``inst`` with P = blockdiag(P_11, diag(p_22)) over its last N_DIAG variables; ``slack``: those
    are slacks of soft rows (a vanishing curvature, a positive linear cost, eps >= 0)."""
    P, q, A, b, lo, hi = (np.array(v, float) for v in inst)
    n1 = P.shape[0] - N_DIAG
    P[:n1, n1:] = P[n1:, :n1] = 0.0
    P[n1:, n1:] = np.diag(np.full(N_DIAG, 1e-9) if slack else rng.uniform(0.05, 3.0, N_DIAG))
    if slack:
        q[n1:], lo[n1:], hi[n1:] = rng.uniform(1.0, 10.0, N_DIAG), 0.0, np.inf
    return P, q, A, b, lo, hi


@pytest.mark.parametrize("kind", KINDS)
def test_diagonal_block_vs_enumeration(kind):
    """``n_diag``: the block factorisation and the start with the diagonal variables' violated bounds
    active give the brute-force minimiser (and report infeasibility), cold and warm-started."""
    rng = np.random.default_rng(700 + KINDS.index(kind))
    checked = 0
    for i in range(SEEDS_PER_KIND):
        inst = diag_block(random_qp(rng, kind=kind), rng, slack=i % 3 == 2)
        ref = enumerate_qp(*inst)
        plain = _exact(*j(*inst))
        guess = np.asarray(active_rows(plain)) if ref is not None else rng.random(M_SMALL + 2 * N_SMALL) < 0.5
        for sol in (_exact_diag(*j(*inst)), _exact_diag_warm(*j(*inst), jnp.asarray(guess))):
            if check_against(sol, inst, ref):
                np.testing.assert_allclose(np.asarray(sol.z), np.asarray(plain.z), atol=1e-9, rtol=0)
                checked += 1
    assert checked >= 8


def test_tiny_curvature_rounding_not_infeasible():
    """Instances of test_diagonal_block_vs_enumeration with a 1e-9 (slack-like) curvature on which the
    solver used to report a feasible QP INFEASIBLE: the start (cold: eps ~ -1e9; warm: the guessed
    rows' minimiser) leaves a row whose normal is the negative of an active one violated by rounding
    (~1e-7 against a 1e-7 threshold), and the dual step then found no blocking row. Such rows are now
    set aside; the brute force confirms each minimiser."""
    for kind, seed_i, warm in (("weak", 5, False), ("pinned", 5, True), ("weak", 2, True)):
        rng = np.random.default_rng(700 + KINDS.index(kind))
        for i in range(seed_i + 1):
            inst = diag_block(random_qp(rng, kind=kind), rng, slack=i % 3 == 2)
        ref = enumerate_qp(*inst)
        assert ref is not None
        if warm:
            guess = np.asarray(active_rows(_exact_diag(*j(*inst))))
            sols = [_exact_warm(*j(*inst), jnp.asarray(guess)), _exact_diag_warm(*j(*inst), jnp.asarray(guess))]
        else:
            sols = [_exact(*j(*inst))]
        for sol in sols:
            assert check_against(sol, inst, ref)


def test_diagonal_block_soft_rows_start():
    """Soft state rows of an MPC QP through slacks (eps >= 0, cost rho'eps): with ``n_diag`` the slacks
    start at their bound, saving one active-set iteration each; same minimiser as without (and as
    SLSQP), and the same Jacobian with respect to q."""
    rng = np.random.default_rng(31)
    P, q, A, b, lo, hi = mpc_qp(rng, Np=6, nu=2, nx=2)
    ns = 8
    soft = rng.choice(A.shape[0], ns, replace=False)
    n = P.shape[0]
    Ps = np.block([[P, np.zeros((n, ns))], [np.zeros((ns, n)), 1e-9 * np.eye(ns)]])
    E = np.zeros((A.shape[0], ns))
    E[soft, np.arange(ns)] = -1.0
    As = np.hstack([A, E])
    bs = b.copy()
    bs[soft] -= 0.5  # tighter: some soft rows end up violated
    qs = np.concatenate([q, rng.uniform(0.5, 5.0, ns)])
    los, his = np.concatenate([lo, np.zeros(ns)]), np.concatenate([hi, np.full(ns, np.inf)])
    inst = (Ps, qs, As, bs, los, his)
    plain = solve_qp(*inst)
    solve_nd = jax.jit(lambda *a: solve_qp_core(*a, n_diag=ns))
    fast = solve_nd(*j(*inst))
    check_solution(plain, *inst)
    check_solution(fast, *inst)
    np.testing.assert_allclose(np.asarray(fast.z), np.asarray(plain.z), atol=1e-9)
    np.testing.assert_allclose(np.asarray(fast.z)[:n], _slsqp(*inst)[:n], atol=1e-5)
    assert int(fast.iterations) < int(plain.iterations)
    jq = [jax.jit(jax.jacfwd(lambda qq: solve_qp_core(*j(Ps), qq, *j(As, bs, los, his), n_diag=nd).z))(jnp.asarray(qs))
          for nd in (0, ns)]
    np.testing.assert_allclose(np.asarray(jq[1]), np.asarray(jq[0]), atol=1e-9)
    pub = solve_qp(*inst, n_diag=ns)
    np.testing.assert_allclose(np.asarray(pub.z), np.asarray(fast.z), atol=1e-12)
    assert int(pub.iterations) == int(fast.iterations)
    for bad in (-1, n + ns):
        with pytest.raises(ValueError, match="n_diag"):
            solve_qp_core(*j(*inst), n_diag=bad)
        with pytest.raises(ValueError, match="n_diag"):
            solve_qp(*inst, n_diag=bad)
    Pc = Ps.copy()
    Pc[-1, -1], Pc[0, -1], Pc[-1, 0] = 1.0, 1e-3, 1e-3  # couples a slack to an input (P still definite)
    with pytest.raises(ValueError, match="n_diag"):
        solve_qp(Pc, qs, As, bs, los, his, n_diag=ns)
    # a zero curvature in the diagonal block is not positive definite: reported, never NaN
    Pz = Ps.copy()
    Pz[-1, -1] = 0.0
    sz = solve_nd(*j(Pz, qs, As, bs, los, his))
    assert int(sz.status) == RESULTS.NONFINITE and np.isfinite(np.asarray(sz.z)).all()


def test_jit_vmap_batch():
    rng = np.random.default_rng(21)
    insts = [random_qp(rng, kind=KINDS[i % len(KINDS)]) for i in range(7)] + infeasible_instances()[:1]
    batch = [np.stack(x) for x in zip(*insts)]
    sb = jax.jit(jax.vmap(solve_qp_core))(*j(*batch))
    assert isinstance(sb, IneqQPSolution)
    for i, inst in enumerate(insts):
        s1 = solve_qp(*inst)
        for name in ("z", "y", "y_lo", "y_hi"):
            np.testing.assert_allclose(np.asarray(getattr(sb, name)[i]), np.asarray(getattr(s1, name)), atol=1e-12)
        for name in ("active", "active_lo", "active_hi", "iterations", "status", "infeasible"):
            np.testing.assert_array_equal(np.asarray(getattr(sb, name)[i]), np.asarray(getattr(s1, name)))
    assert bool(sb.infeasible[-1]) and np.isfinite(np.asarray(sb.z)).all()
    # lanes in lock-step (plain vmap of the while_loop, the GPU default) give the same
    sv = jax.jit(jax.vmap(lambda *a: solve_qp_core(*a, batch_mode="vmap")))(*j(*batch))
    for name in IneqQPSolution._fields:
        np.testing.assert_allclose(np.asarray(getattr(sv, name)), np.asarray(getattr(sb, name)), atol=1e-12)
    with pytest.raises(ValueError, match="batch_mode"):
        solve_qp_core(*j(*insts[0]), batch_mode="parallel")


def test_gradient_vs_finite_differences():
    rng = np.random.default_rng(4)
    P, q, A, b, lo, hi = random_qp(rng)
    sol = solve_qp(P, q, A, b, lo, hi)
    check_solution(sol, P, q, A, b, lo, hi)
    # a margin from active-set changes: active rows have clear multipliers, inactive clear slack
    C, d = stacked(A, b, lo, hi)
    u = np.concatenate([sol.y, sol.y_hi, sol.y_lo])
    act = np.concatenate([sol.active, sol.active_hi, sol.active_lo])
    slack = d - C @ np.asarray(sol.z)
    assert act.any() and (u[act] > 1e-2).all() and (slack[~act] > 1e-2).all()
    w = rng.normal(size=N_SMALL)

    def f(q_, b_, lo_, hi_):
        z = solve_qp_core(P, q_, A, b_, lo_, hi_).z
        return w @ z + 0.5 * z @ z

    vg = jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2, 3)))  # one compilation for both
    grads = vg(*j(q, b, lo, hi))[1]
    fj = lambda *a: vg(*a)[0]
    h = 1e-6
    args = [q, b, lo, hi]
    for k, g in enumerate(grads):
        fd = np.zeros_like(args[k])
        for i in range(len(fd)):
            e = np.zeros_like(args[k])
            e[i] = h
            ap = [a + e if t == k else a for t, a in enumerate(args)]
            am = [a - e if t == k else a for t, a in enumerate(args)]
            fd[i] = (float(fj(*j(*ap))) - float(fj(*j(*am)))) / (2 * h)
        np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-6, atol=1e-8)
    assert np.abs(np.asarray(grads[1])).max() > 1e-3  # some active row of A contributes


def test_status_codes():
    rng = np.random.default_rng(6)
    inst = mpc_qp(rng)
    sol = solve_qp(*inst, maxiter=1)
    assert int(sol.status) == RESULTS.MAX_STEPS_REACHED and not bool(sol.converged)
    assert np.isfinite(np.asarray(sol.z)).all()
    # under jit there are no checks: NaN inputs and a non-positive-definite P -> NONFINITE, finite z
    P, q, A, b, lo, hi = random_qp(rng)
    qn = q.copy()
    qn[0] = np.nan
    for args in ((P, qn, A, b, lo, hi), (-P, q, A, b, lo, hi)):
        s = _exact(*j(*args))
        assert int(s.status) == RESULTS.NONFINITE and not bool(s.converged)
        assert np.isfinite(np.asarray(s.z)).all()


# ----------------------------------------------------------------------------- ADMM
# (few distinct shapes / static settings: every one is a compilation)

ADMM_TIGHT = dict(polish=False, eps_abs=1e-8, eps_rel=1e-8, maxiter=20000)


def test_admm_vs_exact():
    rng = np.random.default_rng(8)
    insts = [random_qp(rng, kind=KINDS[i % len(KINDS)]) for i in range(12)]
    n_checked = 0
    for inst in insts:
        se = _exact(*j(*inst))
        if bool(se.infeasible):
            continue
        n_checked += 1
        sp = solve_qp_admm(*inst)  # polished: exact
        assert int(sp.status) == RESULTS.SUCCESSFUL
        np.testing.assert_allclose(np.asarray(sp.z), np.asarray(se.z), atol=1e-8)
        assert np_kkt(*inst, *(np.asarray(v) for v in (sp.z, sp.y, sp.y_lo, sp.y_hi))) <= 1e-9
        sn = solve_qp_admm(*inst, **ADMM_TIGHT)  # unpolished, to its tolerance
        assert int(sn.status) == RESULTS.SUCCESSFUL
        np.testing.assert_allclose(np.asarray(sn.z), np.asarray(se.z), atol=1e-5)
        assert float(sn.kkt_error) <= 1e-6
    assert n_checked >= 8
    # not converged within maxiter
    sm = solve_qp_admm(*insts[0], **{**ADMM_TIGHT, "maxiter": 25})
    assert int(sm.status) == RESULTS.MAX_STEPS_REACHED and not bool(sm.converged)
    assert np.isfinite(np.asarray(sm.z)).all()


def test_admm_mpc_and_warm_start():
    rng = np.random.default_rng(10)
    for _ in range(2):
        inst = mpc_qp(rng)
        se, sa = solve_qp(*inst), solve_qp_admm(*inst)
        assert int(sa.status) == RESULTS.SUCCESSFUL
        np.testing.assert_allclose(np.asarray(sa.z), np.asarray(se.z), atol=1e-8)
        assert float(sa.kkt_error) <= 1e-9
    # warm start from the solution of a perturbed problem: fewer iterations
    inst2 = (inst[0], inst[1] + 1e-3 * rng.normal(size=len(inst[1]))) + inst[2:]
    s2 = solve_qp_admm(*inst2)
    y0 = np.concatenate([sa.y, sa.y_hi - sa.y_lo])
    sw = solve_qp_admm(*inst2, x0=sa.z, y0=y0)
    assert int(sw.status) == RESULTS.SUCCESSFUL and int(sw.iterations) <= int(s2.iterations)
    np.testing.assert_allclose(np.asarray(sw.z), np.asarray(solve_qp(*inst2).z), atol=1e-8)


def test_admm_vmap():
    rng = np.random.default_rng(9)
    insts = [random_qp(rng) for _ in range(4)]
    P, q, A, b, lo, hi = random_qp(rng)
    q[0] = np.nan  # a NaN lane: NONFINITE there, the others unaffected
    batch = [np.stack(x) for x in zip(*insts, (P, q, A, b, lo, hi))]
    sb = jax.jit(jax.vmap(solve_qp_admm_core))(*j(*batch))
    assert int(sb.status[-1]) == RESULTS.NONFINITE and np.isfinite(np.asarray(sb.z)).all()
    for i, inst in enumerate(insts):
        se = _exact(*j(*inst))
        assert bool(sb.infeasible[i]) == bool(se.infeasible)
        if not bool(se.infeasible):
            np.testing.assert_allclose(np.asarray(sb.z[i]), np.asarray(se.z), atol=1e-8)
            np.testing.assert_allclose(np.asarray(sb.z[i]), np.asarray(solve_qp_admm(*inst).z), atol=1e-12)


def test_admm_vs_jaxopt_boxosqp():
    jaxopt = pytest.importorskip("jaxopt")
    rng = np.random.default_rng(12)
    n, m = N_SMALL, M_SMALL
    P, q, A, b, lo, hi = random_qp(rng)
    C = np.vstack([A, np.eye(n)])
    lvec = np.concatenate([np.full(m, -np.inf), lo])
    uvec = np.concatenate([b, hi])
    osqp = jaxopt.BoxOSQP(tol=1e-9, maxiter=20000)
    ref = osqp.run(params_obj=(jnp.asarray(P), jnp.asarray(q)), params_eq=jnp.asarray(C),
                   params_ineq=(jnp.asarray(lvec), jnp.asarray(uvec))).params.primal[0]
    se = solve_qp(P, q, A, b, lo, hi)
    sa = solve_qp_admm(P, q, A, b, lo, hi)
    assert bool(se.converged)
    np.testing.assert_allclose(np.asarray(se.z), np.asarray(ref), atol=1e-6)
    np.testing.assert_allclose(np.asarray(sa.z), np.asarray(ref), atol=1e-6)


# ----------------------------------------------------------------------------- validation


def _bad_cases():
    P, q, A, b, lo, hi = random_qp(np.random.default_rng(0))
    Pn = P.copy()
    Pn[0, 0] = np.nan
    qn = q.copy()
    qn[1] = np.nan
    An = A.copy()
    An[0, 0] = np.nan
    bm = b.copy()
    bm[0] = -np.inf
    bn = b.copy()
    bn[0] = np.nan
    lo_bad = lo.copy()
    lo_bad[0] = hi[0] + 1.0
    lo_inf = lo.copy()
    lo_inf[0] = np.inf
    hi_inf = hi.copy()
    hi_inf[0] = -np.inf
    Pnsym = P.copy()
    Pnsym[0, 1] += 1.0
    return [
        ("P", (P[:3], q, A, b, lo, hi)),
        ("P", (Pn, q, A, b, lo, hi)),
        ("P", (-P, q, A, b, lo, hi)),
        ("P", (Pnsym, q, A, b, lo, hi)),
        ("P", (np.zeros((N_SMALL, N_SMALL)), q, A, b, lo, hi)),
        ("q", (P, q[:3], A, b, lo, hi)),
        ("q", (P, qn, A, b, lo, hi)),
        ("A", (P, q, A[:, :3], b, lo, hi)),
        ("A", (P, q, An, b, lo, hi)),
        ("b", (P, q, A, b[:3], lo, hi)),
        ("b", (P, q, A, bm, lo, hi)),
        ("b", (P, q, A, bn, lo, hi)),
        ("b", (P, q, None, b, lo, hi)),
        ("lo", (P, q, A, b, lo[:2], hi)),
        ("lo", (P, q, A, b, lo_bad, hi)),
        ("lo", (P, q, A, b, lo_inf, hi)),
        ("hi", (P, q, A, b, lo, hi_inf)),
    ]


@pytest.mark.parametrize("solver", [solve_qp, solve_qp_admm])
def test_bad_input_raises(solver):
    for name, args in _bad_cases():
        with pytest.raises(ValueError, match=f"`{name}`"):
            solver(*args)
    P, q, A, b, lo, hi = random_qp(np.random.default_rng(0))
    if solver is solve_qp_admm:
        for kw in ({"rho": 0.0}, {"alpha": 2.0}, {"sigma": -1.0}, {"check_every": 0}):
            with pytest.raises(ValueError, match=f"`{next(iter(kw))}`"):
                solver(P, q, A, b, lo, hi, **kw)
        with pytest.raises(ValueError, match="`x0`"):
            solver(P, q, A, b, lo, hi, x0=np.zeros(2))
        with pytest.raises(ValueError, match="`y0`"):
            solver(P, q, A, b, lo, hi, y0=np.zeros(2))
