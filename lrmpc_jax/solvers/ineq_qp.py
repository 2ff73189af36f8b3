"""Exact dense QP with box bounds and linear inequalities: a dual active-set method.

Solves::

    min_z  1/2 z^T P z + q^T z    s.t.   lo <= z <= hi,   A z <= b

with P [n, n] symmetric positive definite, A [m, n]; ``lo``/``hi`` may be
``-inf``/``+inf`` and entries of ``b`` may be ``+inf`` (the row is then inactive).
This is the QP subproblem of MPC with state / output constraints (condensed
formulation: z the stacked inputs, A z <= b the predicted state constraints).

Method (Goldfarb & Idnani 1983, "A numerically stable dual method for solving
strictly convex quadratic programs", Math. Prog. 27). All constraints are
stacked as rows ``c_i^T z <= d_i`` of ``C = [A; I; -I]``, ``d = [b; hi; -lo]``
(M = m + 2n rows). With the Cholesky factor P = L L^T and w = L^T z the problem
becomes ``min 1/2 |w|^2 + qh^T w`` s.t. ``ch_i^T w <= d_i`` with qh = L^-1 q,
ch_i = L^-1 c_i. The iterate (w, u) is always optimal for the sub-problem of its
active set S (stationarity w + qh + N_S u_S = 0, u_S >= 0, N_S linearly
independent columns ch_i, i in S); the method starts at the unconstrained
minimiser w = -qh, S = {} (no feasible start needed) and repeats:

1. pick the most violated row p (largest s_p / |ch_p|, s_p = ch_p^T w - d_p);
   none violated: optimal, stop;
2. with the QR factorisation N_S = Q_1 R, the primal direction is
   dw = -Q_2 Q_2^T ch_p (p's normal projected on the null space of N_S^T) and the
   dual direction dr = -R^-1 Q_1^T ch_p;
3. the full step t2 = s_p / |Q_2^T ch_p|^2 makes row p active; the partial step
   t1 = min_{i: dr_i < 0} u_i / (-dr_i) keeps u >= 0;
4. step t = min(t1, t2): w += t dw, u_S += t dr, u_p += t. If t = t2, add p to S;
   else drop the blocking row (and continue with the same p). If dw = 0 (ch_p is
   a combination of the active normals) and no dr_i < 0, the dual is unbounded:
   the constraints are **infeasible**.

The dual objective increases strictly on every step with t > 0, so (in exact
arithmetic) the method is finite. Linearly dependent (redundant, duplicated)
rows and lo == hi bounds are handled by the dependency test of step 4: a row
whose normal lies in the span of the active ones is never added alongside them.
The factorisation N_S = Q [R; 0] of the active normals is updated, not
recomputed: adding a row is one Householder reflection of Q's trailing columns
(O(n^2), vectorised); dropping one re-triangularises the shifted (Hessenberg) R
by one n x n QR factorisation, Q <- Q Q~ (Goldfarb & Idnani's J = L^-T Q).

The loop is a ``lax.while_loop`` over fixed-size arrays (an ordered list of at
most n active rows), so the solver is jittable and vmappable; on CPU a ``vmap``
runs the lanes' loops one after the other (see :func:`sequential_vmap`). The returned ``z``
and multipliers are recomputed by one differentiable KKT solve on the final
active set::

    [ P     N_S ] [ z   ]   [ -q  ]
    [ N_S^T  0  ] [ u_S ] = [ d_S ]

solved by the search's own factors (P = L L^T and the QR factors of L^-1 N_S give the
Schur complement N_S^T P^-1 N_S = R^T R: four n x n triangular solves, no factorisation
of the KKT matrix) with one step of iterative refinement. The solve is a
``lax.custom_linear_solve`` of this system, so gradients through the solver equal implicit differentiation of the KKT
conditions with the active set held fixed (as :func:`lrmpc_jax.solvers.qp.solve_box_qp`).

Status is reported, never raised: ``converged``, ``infeasible``, ``iterations``,
``kkt_error`` (see :func:`kkt_residual`) and ``status`` (:mod:`lrmpc_jax._results`:
SUCCESSFUL, MAX_STEPS_REACHED, NONFINITE, INFEASIBLE). When infeasible, ``z`` is
the last iterate clipped to the box (finite, not a solution).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.scipy.linalg import solve_triangular

from .. import _checks
from .. import _results as R_
from .batching import lanes_vmap

__all__ = ["IneqQPSolution", "stack_constraints", "kkt_residual", "sequential_vmap", "solve_qp_core", "validate_qp",
    "solve_qp", "active_rows"]


class IneqQPSolution(NamedTuple):
    """Result of :func:`solve_qp` (and of :func:`lrmpc_jax.solvers.admm_qp.solve_qp_admm`).

    Attributes:
        z: [n] minimiser.
        y: [m] multipliers of the rows ``A z <= b`` (>= 0).
        y_lo: [n] multipliers of ``z >= lo`` (>= 0).
        y_hi: [n] multipliers of ``z <= hi`` (>= 0).
            Stationarity: ``P z + q + A^T y + y_hi - y_lo = 0``.
        active: [m] bool, rows of A in the final active set.
        active_lo: [n] bool, lower bounds in the final active set.
        active_hi: [n] bool, upper bounds in the final active set.
        iterations: iterations used (active-set changes, or ADMM iterations).
        converged: bool, solved to tolerance (and feasible).
        infeasible: bool, the constraints were detected to be infeasible.
        kkt_error: scaled KKT residual, see :func:`kkt_residual`.
        status: int32 status code (:mod:`lrmpc_jax._results`).
    """

    z: jax.Array
    y: jax.Array
    y_lo: jax.Array
    y_hi: jax.Array
    active: jax.Array
    active_lo: jax.Array
    active_hi: jax.Array
    iterations: jax.Array
    converged: jax.Array
    infeasible: jax.Array
    kkt_error: jax.Array
    status: jax.Array


def stack_constraints(A, b, lo, hi):
    """All constraints as rows ``C z <= d``: ``C = [A; I; -I]``, ``d = [b; hi; -lo]``."""
    n = A.shape[1]
    eye = jnp.eye(n, dtype=A.dtype)
    return jnp.concatenate([A, eye, -eye], axis=0), jnp.concatenate([b, hi, -lo])


def kkt_residual(P, q, A, b, lo, hi, z, y, y_lo, y_hi):
    """Scaled KKT residual of ``(z, y, y_lo, y_hi)``: the max of four relative terms.

    - stationarity ``|P z + q + A^T y + y_hi - y_lo|_inf / (1 + max(|Pz|, |q|, |A^T y|, |y_hi - y_lo|)_inf)``;
    - primal feasibility ``max_i max(0, c_i z - d_i) / (1 + |c_i z| + |d_i|)`` over all rows
      ``C = [A; I; -I]``, ``d = [b; hi; -lo]`` (rows with infinite ``d`` are skipped);
    - complementarity ``max_i u_i |c_i z - d_i| / ((1 + |u|_inf)(1 + |c_i z| + |d_i|))``;
    - dual feasibility ``max(0, -min u) / (1 + |u|_inf)``, u = [y; y_hi; y_lo].
    """
    # the rows [A; I; -I] z <= [b; hi; -lo] without forming the stacked matrix
    d = jnp.concatenate([b, hi, -lo])
    u = jnp.concatenate([y, y_hi, y_lo])
    Pz = P @ z
    Aty = A.T @ y
    dy = y_hi - y_lo
    g = Pz + q + Aty + dy
    ninf = lambda v: jnp.max(jnp.abs(v), initial=0.0)
    stat = ninf(g) / (1.0 + jnp.maximum(jnp.maximum(ninf(Pz), ninf(q)), jnp.maximum(ninf(Aty), ninf(dy))))
    fin = jnp.isfinite(d)
    Cz = jnp.concatenate([A @ z, z, -z])
    d0 = jnp.where(fin, d, 0.0)
    s = jnp.where(fin, Cz - d0, 0.0)
    rs = 1.0 + jnp.abs(Cz) + jnp.abs(d0)
    prim = jnp.max(jnp.maximum(s, 0.0) / rs, initial=0.0)
    unorm = 1.0 + ninf(u)
    comp = jnp.max(jnp.abs(u * s) / rs, initial=0.0) / unorm
    dual = jnp.maximum(0.0, -jnp.min(u, initial=0.0)) / unorm
    return jnp.maximum(jnp.maximum(stat, prim), jnp.maximum(comp, dual))


class _State(NamedTuple):
    w: jax.Array  # [n] iterate in w = L^T z coordinates
    act: jax.Array  # [n] int, active rows in slot order, -1 padding
    u: jax.Array  # [n] multipliers of the active slots
    k: jax.Array  # number of active rows
    p: jax.Array  # row being added (-1: none)
    up: jax.Array  # its partial multiplier
    Q: jax.Array  # [n, n] orthogonal, N_S = Q[:, :k] R[:k, :k] (N_S: active normals in w coordinates)
    R: jax.Array  # [n, n] upper triangular, columns >= k zero
    Ri: jax.Array  # [n, n] inverse of R on the active slots with a unit diagonal elsewhere
    it: jax.Array
    done: jax.Array
    infeasible: jax.Array
    aside: jax.Array  # [M] bool, rows set aside: violated by rounding only, dependent on the active ones


def _gather_rows(A, b, lo, hi, idx):
    """Rows ``idx`` of ``C = [A; I; -I]``, ``d = [b; hi; -lo]`` (see :func:`stack_constraints`),
    gathered without forming C."""
    A, b, lo, hi = (jnp.asarray(v) for v in (A, b, lo, hi))
    m, n = A.shape
    i_b = jnp.clip(idx - m, 0, 2 * n - 1)
    j = jnp.where(i_b < n, i_b, i_b - n)  # the bounded entry
    sign = jnp.where(i_b < n, 1.0, -1.0)
    rows_b = sign[:, None] * (jnp.arange(n)[None, :] == j[:, None])
    d_b = jnp.where(i_b < n, hi[j], -lo[j])
    if m == 0:
        return rows_b.astype(A.dtype), d_b
    i_a = jnp.clip(idx, 0, m - 1)
    is_a = idx < m
    return jnp.where(is_a[:, None], A[i_a], rows_b), jnp.where(is_a, b[i_a], d_b)


def _kkt_active(P, q, CS, dS, slot, factors, run=None):
    """Differentiable solve of the equality-constrained KKT system of the active slots
    (``CS`` [n, n]: row j the normal of slot j, ``dS`` its right-hand side; ``slot`` the used slots;
    ``factors`` = (L, Q, R) of the search, see :func:`_kkt_factored_impl`;
    ``run`` False: the factorisation is skipped and the solution is zero)."""
    n = P.shape[0]
    N = jnp.where(slot[None, :], CS.T, 0.0)  # [n, n], column j = c_{act[j]}
    dS = jnp.where(slot, dS, 0.0)
    dd = jnp.where(slot, 0.0, 1.0)  # K = [[P, N], [N^T, -diag(dd)]]
    rhs = jnp.concatenate([-q, dS])
    run = jnp.asarray(True) if run is None else run
    L, Qf, Rf = (lax.stop_gradient(f) for f in factors)

    def matvec(v):
        return jnp.concatenate([P @ v[:n] + N @ v[n:], N.T @ v[:n] - dd * v[n:]])

    # the derivative is the implicit one, d sol = K^-1 (d rhs - dK sol) (custom_linear_solve);
    # K^-1 by the search's factors lane by lane under vmap (see _kkt_factored), K is symmetric
    def solve(_, r):
        return _kkt_factored(P, N, dd, L, Qf, Rf, slot, r, run)

    sol = lax.custom_linear_solve(matvec, rhs, solve=solve, transpose_solve=solve)
    return sol[:n], jnp.where(slot, sol[n:], 0.0)


class _Search(NamedTuple):
    act: jax.Array
    k: jax.Array
    it: jax.Array
    done: jax.Array
    infeasible: jax.Array
    z_last: jax.Array
    chol_ok: jax.Array
    L: jax.Array  # Cholesky factor of P
    Q: jax.Array  # the active normals' QR factors in w coordinates (see _State)
    R: jax.Array


def active_rows(sol: IneqQPSolution):
    """The [m + 2n] bool mask of the active rows of ``[A; I; -I]`` (general rows, upper, lower
    bounds) of a solution: the ``warm_active`` argument of :func:`solve_qp_core`."""
    return jnp.concatenate([sol.active, sol.active_hi, sol.active_lo])


def _warm_start(st0, ch_rows, qh, d, nrm, guess, dep_tol, rounds: int = 4):
    """A dual-feasible start from a guessed active set (Goldfarb & Idnani's method may start at
    the minimiser of any active set whose multipliers are >= 0).

    For the guessed rows S (normals N = Ch_S^T, in w coordinates) the equality-constrained
    minimiser of 1/2 |w|^2 + qh'w s.t. N^T w = d_S is w = -qh - N u with
    N^T N u = -N^T qh - d_S; with N = Q R: u = R^-1 (-Q_1^T qh - R^-T d_S). Rows with a
    negative multiplier or a normal dependent on the earlier ones are dropped and the rest
    recomputed, up to ``rounds`` times; a guess that still fails (or is empty) gives the
    cold start ``st0`` (the unconstrained minimiser). The factorisation is one n x n QR.
    """
    n = qh.shape[0]
    ar = jnp.arange(n)
    idx = jnp.nonzero(guess, size=n, fill_value=-1)[0].astype(st0.act.dtype)

    def attempt(act, keep):
        # compact the kept slots to the front (their order preserved)
        order = jnp.argsort(~keep, stable=True)
        act = jnp.where(keep[order], act[order], -1)
        k = jnp.sum(keep).astype(st0.k.dtype)
        slot = ar < k
        safe = jnp.where(slot, act, 0)
        N = jnp.where(slot[None, :], ch_rows(safe).T, 0.0)
        Q, Rm = jnp.linalg.qr(N)
        Rm = jnp.where(slot[None, :], Rm, 0.0)
        rdiag = jnp.abs(jnp.diag(Rm))
        indep = ~slot | (rdiag > dep_tol * nrm[safe])
        Rs = jnp.where(slot[:, None] & slot[None, :] & indep[None, :] & indep[:, None], Rm, 0.0) \
            + jnp.diag(jnp.where(slot & indep, 0.0, 1.0))
        dS = jnp.where(slot & indep, d[safe], 0.0)
        v = solve_triangular(Rs.T, dS, lower=True)
        u = solve_triangular(Rs, jnp.where(slot & indep, -(Q.T @ qh) - v, 0.0), lower=False)
        u = jnp.where(slot, u, 0.0)
        utol = 1e-13 * (1.0 + jnp.max(jnp.abs(u)))
        good = slot & indep & (u >= -utol) & jnp.all(jnp.isfinite(u))
        ok = jnp.all(good | ~slot)
        return act, k, Q, Rm, jnp.maximum(u, 0.0) * slot, good, ok

    def cond(c):
        return (~c[-1]) & (c[0] < rounds)

    def body(c):
        r, act, keep, *_ = c
        act, k, Q, Rm, u, good, ok = attempt(act, keep)
        return r + 1, act, good, k, Q, Rm, u, ok

    c0 = (jnp.asarray(0), idx, idx >= 0, st0.k, st0.Q, st0.R, st0.u, jnp.asarray(False))
    _, act, _, k, Q, Rm, u, ok = lax.while_loop(cond, body, c0)
    ok = ok & (k > 0)
    slot = ar < k
    w = -qh - ch_rows(jnp.where(slot, act, 0)).T @ u
    sel = lambda a, b: jnp.where(ok, a, b)
    return st0._replace(w=sel(w, st0.w), act=sel(act, st0.act), u=sel(u, st0.u), k=sel(k, st0.k),
                        Q=sel(Q, st0.Q), R=sel(Rm, st0.R), Ri=sel(_unit_inverse(Rm, slot), st0.Ri))


def _diag_start(st0, qh, sd, lo, hi, m):
    """The cold start for a trailing diagonal block (``n_diag = sd.size`` variables uncoupled in P,
    ``sd = sqrt(p_22)``): every such variable whose unconstrained minimiser violates one of its
    bounds starts with that bound active.

    Uncoupled in P, the minimiser of that active set keeps the others at the unconstrained
    minimiser and these at their bounds, and the bound's multiplier is the violation times p_jj
    (>= 0): a dual-feasible start of Goldfarb & Idnani's method, with the factorisation known in
    closed form (in w = L^T z the active normals are +-e_j / sd_j, so Q is a signed permutation and
    R = diag(1 / sd_j)). For slacks of soft constraints (cost rho' eps, a vanishing curvature, so
    an unconstrained minimiser eps_j = -rho_j / p_jj far below 0) this saves one active-set
    iteration per slack; the minimiser is the same.
    """
    n, nd = qh.shape[0], sd.shape[0]
    n1 = n - nd
    ar = jnp.arange(n)
    wu = -qh[n1:]  # the unconstrained minimiser (w coordinates) of the diagonal block
    lo_d, hi_d = lo[n1:], hi[n1:]
    up = wu > sd * hi_d  # upper bound violated (False for hi = +inf)
    dn = wu < sd * lo_d  # lower bound violated (False for lo = -inf)
    on = jnp.concatenate([jnp.zeros(n1, bool), up | dn])
    sign = jnp.concatenate([jnp.ones(n1), jnp.where(up, 1.0, -1.0)])  # row normal sign e_j / sd_j
    bound = jnp.concatenate([jnp.zeros(n1), jnp.where(up, hi_d, jnp.where(dn, lo_d, 0.0))])
    sdf = jnp.concatenate([jnp.ones(n1), sd])
    k = jnp.sum(on).astype(st0.k.dtype)
    order = jnp.argsort(~on, stable=True)  # the activated coordinates first (slot order), then the rest
    slot = ar < k
    j = order
    row = jnp.where(sign[j] > 0, m + j, m + n + j).astype(st0.act.dtype)  # rows of [A; I; -I]
    act = jnp.where(slot, row, -1)
    w = jnp.where(on, sdf * bound, -qh)
    # stationarity w + qh + N u = 0 on coordinate j: u = -sign sd_j (w_j + qh_j)
    u = jnp.where(slot, -sign[j] * sdf[j] * (w[j] + qh[j]), 0.0)
    Q = jnp.zeros((n, n), qh.dtype).at[j, ar].set(jnp.where(slot, sign[j], 1.0))
    Rm = jnp.diag(jnp.where(slot, 1.0 / sdf[j], 0.0))
    Ri = jnp.diag(jnp.where(slot, sdf[j], 1.0))
    return st0._replace(w=w, act=act, u=jnp.maximum(u, 0.0), k=k, Q=Q, R=Rm, Ri=Ri)


def _unit_inverse(Rm, slot):
    """The inverse of the upper triangular ``Rm`` on the ``slot`` block, with a unit diagonal elsewhere."""
    n = Rm.shape[0]
    Rs = jnp.where(slot[:, None] & slot[None, :], Rm, 0.0) + jnp.diag(jnp.where(slot, 0.0, 1.0))
    return solve_triangular(Rs, jnp.eye(n, dtype=Rm.dtype), lower=False)


def sequential_vmap(fun, batch_mode: str = "auto"):
    """``fun`` (positional array arguments) whose ``jax.vmap`` runs the lanes one after the other.

    A ``lax.while_loop`` under ``vmap`` runs every lane until the slowest one has
    finished, and a ``lax.cond`` inside becomes a ``select`` that evaluates both
    branches. For iterative solvers on CPU, running the lanes in sequence
    (``lax.map``) is then faster: each lane does its own iterations and branches.
    ``batch_mode``: ``"map"`` (sequential lanes), ``"vmap"`` (plain batching, lanes
    in lock-step: the better choice on GPU) or ``"auto"`` (``"map"`` when the default
    backend is CPU). Only for functions that need no derivatives (call them on
    ``stop_gradient`` values).
    """
    if batch_mode not in ("auto", "map", "vmap"):
        raise ValueError(f"`batch_mode` must be 'auto', 'map' or 'vmap', got {batch_mode!r}")
    if batch_mode == "vmap":
        return fun
    return lanes_vmap(fun, batch_mode)  # the custom_vmap rule shared with sequential_lanes


def _kkt_factored_impl(P, N, dd, L, Qf, Rf, slot, r, run):
    """[[P, N], [N^T, -diag(dd)]]^-1 r for one lane from the search's factors, without factorising K.

    With P = L L^T and the active normals in w coordinates L^-1 N = Qf[:, :k] R (the search's
    QR factors, slot order), the Schur complement N^T P^-1 N is R^T R, so
    y = (R^T R)^-1 (R^T Qf^T L^-1 r1 - r2) on the slots (y = -r2 on the unused ones) and
    x = L^-T (L^-1 r1 - Qf R y): four n x n triangular solves instead of an LU of the 2n x 2n K.
    One step of iterative refinement with K itself (``run`` False: zeros, nothing solved).
    """
    n = P.shape[0]
    Rm = jnp.where(slot[:, None] & slot[None, :], Rf, 0.0)
    Rs = Rm + jnp.diag(jnp.where(slot, 0.0, 1.0))

    def apply_inv(r):
        r1, r2 = r[:n], r[n:]
        a = solve_triangular(L, r1, lower=True)
        ry = jnp.where(slot, Rm.T @ (Qf.T @ a), 0.0) - r2
        y = solve_triangular(Rs, solve_triangular(Rs, ry, lower=False, trans=1), lower=False)
        x = solve_triangular(L, a - Qf @ (Rm @ jnp.where(slot, y, 0.0)), lower=True, trans=1)
        return jnp.concatenate([x, y])

    def solve(_):
        sol = apply_inv(r)
        Ks = jnp.concatenate([P @ sol[:n] + N @ sol[n:], N.T @ sol[:n] - dd * sol[n:]])
        return sol + apply_inv(r - Ks)

    return lax.cond(run, solve, lambda _: jnp.zeros_like(r), None)


#: under vmap, one lane at a time (lax.map on CPU): jaxlib 0.10's batched LAPACK kernels (trsm)
#: fan the batch out over XLA's intra-op thread pool and wait on it, which stalls (minutes) when
#: several such calls run at once from the pool's own threads (a vmapped batch of ~40+ solves)
_kkt_factored = sequential_vmap(_kkt_factored_impl)


def solve_qp_core(P, q, A, b, lo, hi, *, maxiter: Optional[int] = None, tol: float = 1e-12,
                  batch_mode: str = "auto", run=None, warm_active=None, n_diag: int = 0):
    """Jit/vmap-friendly :func:`solve_qp` (no input checks); see the module docstring.

    ``A`` may have zero rows (box-only QP). ``maxiter`` defaults to ``3 (m + 2n) + 20``.
    ``batch_mode`` says how ``jax.vmap`` batches the active-set loop (see
    :func:`sequential_vmap`; default: lanes in sequence on CPU, in lock-step elsewhere).
    ``run``: optional traced bool; ``False`` skips the search and the final factorisation (the
    result is then not a solution: ``z`` = 0 clipped to the box, ``converged = False``): for a
    lane whose result a vmapped ``lax.cond`` (a ``select``) will discard anyway.
    ``warm_active``: optional [m + 2n] bool guess of the active rows of ``[A; I; -I]`` (e.g.
    :func:`active_rows` of a neighbouring QP's solution, as in an SQP loop): the search then
    starts from the equality-constrained minimiser of those rows (see :func:`_warm_start`)
    instead of the unconstrained one. The minimiser is the same (P is positive definite);
    only the number of iterations changes.
    ``n_diag``: static; the last ``n_diag`` variables have a diagonal Hessian block uncoupled from
    the others (``P = blockdiag(P_11, diag(p_22))``, e.g. slack variables). The factorisation then
    works block by block (an ``(n - n_diag)``-sized Cholesky factor instead of an n-sized one);
    the entries of P outside the two blocks are not read, so they must be zero.
    """
    n = P.shape[0]
    m = A.shape[0]
    n_diag = int(n_diag)
    if not 0 <= n_diag < n:
        raise ValueError(f"`n_diag` must be in [0, {n}) (the trailing diagonal block of P), got {n_diag}")
    M = m + 2 * n
    dtype = P.dtype
    maxiter = 3 * M + 20 if maxiter is None else int(maxiter)
    sg = lax.stop_gradient
    Ps, qs, As, bs, los, his = (sg(x) for x in (P, q, A, b, lo, hi))
    run_ = jnp.asarray(True) if run is None else sg(jnp.asarray(run, bool))
    warm_ = jnp.zeros(M, bool) if warm_active is None else sg(jnp.asarray(warm_active, bool))

    def search(Ps, qs, As, bs, los, his, run_, warm_):  # the active-set loop (no derivatives needed)
        # every row scaled to a unit largest entry: a row and c * row (c > 0) are one constraint, and the
        # search's thresholds (dependency, ratio test) then do not depend on how a row was scaled (rows of
        # norm 1e-160 or 1e160 used to underflow/overflow them). Only the active set leaves the search; the
        # final KKT solve below uses the rows as given.
        # (the bound rows +-e_j have unit largest entry already)
        amax = jnp.max(jnp.abs(As), axis=1, initial=0.0)
        ascale = jnp.where(amax > 0, amax, 1.0)
        d = jnp.concatenate([bs / ascale, his, -los])
        # [M, n] rows L^-1 c_i, as C L^-T: one n x n triangular solve and a matmul (a triangular
        # solve with M right-hand sides costs ~10x more on CPU); the bound rows' L^-1 (+-e_j) are
        # +-columns of L^-1, so only A needs the matmul; only the active set leaves the search
        Asc = As / ascale[:, None]
        if n_diag:
            # P = blockdiag(P_11, diag(p_22)): L and L^-1 block by block, and A L^-T as
            # [A_1 L_11^-T, A_2 / sqrt(p_22)] (the trailing variables' columns only scaled)
            n1 = n - n_diag
            L1 = jnp.linalg.cholesky(Ps[:n1, :n1])
            sd = jnp.sqrt(jnp.diagonal(Ps)[n1:])
            L1inv = solve_triangular(L1, jnp.eye(n1, dtype=dtype), lower=True)
            blockdiag = lambda a, v: jnp.zeros((n, n), dtype).at[:n1, :n1].set(a).at[n1:, n1:].set(jnp.diag(v))
            L, Linv = blockdiag(L1, sd), blockdiag(L1inv, 1.0 / sd)
            Cha = jnp.concatenate([Asc[:, :n1] @ L1inv.T, Asc[:, n1:] / sd], axis=1)
        else:
            L = jnp.linalg.cholesky(Ps)
            Linv = solve_triangular(L, jnp.eye(n, dtype=dtype), lower=True)
            Cha = Asc @ Linv.T
        LinvT = Linv.T
        qh = Linv @ qs
        nrm_b = jnp.linalg.norm(LinvT, axis=1)  # the bound rows +-e_j: norms of the rows of L^-T
        nrm = jnp.concatenate([jnp.linalg.norm(Cha, axis=1), nrm_b, nrm_b])

        def ch_rows(idx):
            """Rows ``idx`` of Ch = [Cha; L^-T; -L^-T] (the normals in w coordinates), not formed."""
            i_b = jnp.clip(idx - m, 0, 2 * n - 1)
            j = jnp.where(i_b < n, i_b, i_b - n)
            sign = jnp.where(i_b < n, 1.0, -1.0)
            rows_a = Cha[jnp.clip(idx, 0, max(m - 1, 0))] if m else jnp.zeros_like(LinvT[j])
            return jnp.where((idx < m)[..., None], rows_a, sign[..., None] * LinvT[j])
        nrm_safe = jnp.where(nrm > 0, nrm, 1.0)
        dabs = jnp.where(jnp.isfinite(d), jnp.abs(d), jnp.inf)
        eps = jnp.finfo(dtype).eps
        dep_tol = 1e-11
        ar = jnp.arange(n)

        def cond(st):
            return (~st.done) & (st.it < maxiter) & run_

        def body(st):
            slot = ar < st.k
            is_act = jnp.zeros(M, bool).at[jnp.where(slot, st.act, M)].set(True, mode="drop")
            # 1. choose the row to add (or continue with the one in progress)
            zw = LinvT @ st.w  # the bound rows' values (z itself): no product with their rows of Ch
            s = jnp.concatenate([Cha @ st.w, zw, -zw]) - d
            thr = tol * (nrm * (1.0 + jnp.linalg.norm(st.w)) + dabs)
            viol = (s > thr) & ~is_act & ~st.aside
            score = jnp.where(viol, s / nrm_safe, -jnp.inf)
            p_new = jnp.argmax(score).astype(st.p.dtype)
            need_new = st.p < 0
            finished = need_new & ~jnp.any(viol)
            p = jnp.where(need_new, p_new, st.p)
            up = jnp.where(need_new, 0.0, st.up)
            # 2. directions from the QR factorisation of the active normals
            cp = ch_rows(p)
            Q, Rm = st.Q, st.R
            dv = Q.T @ cp
            d2 = jnp.where(slot, 0.0, dv)
            dw = -(Q @ d2)
            dr = -jnp.where(slot, st.Ri @ jnp.where(slot, dv, 0.0), 0.0)  # -R^-1 dv on the slots
            nz = d2 @ d2
            dependent = jnp.sqrt(nz) <= dep_tol * nrm[p]
            # 3. step lengths
            t2 = jnp.where(dependent, jnp.inf, s[p] / jnp.where(dependent, 1.0, nz))
            rtol = 100.0 * eps * (1.0 + jnp.max(jnp.abs(dr)))
            block = slot & (dr < -rtol)
            ratios = jnp.where(block, st.u / jnp.where(block, -dr, 1.0), jnp.inf)
            l = jnp.argmin(ratios).astype(st.p.dtype)
            t1 = ratios[l]
            unblocked = (~finished) & dependent & ~jnp.isfinite(t1)
            # a fresh row whose normal lies in the active span (so the active rows fix its value), violated
            # only at rounding level (the iterate inherits rounding ~ eps x the size of earlier violations,
            # large after a start far outside, e.g. slacks with a vanishing curvature): set aside. Neither
            # a proof of infeasibility nor worth the (huge, ill-conditioned) dual step of a drop
            rounding = s[p] <= 1e-8 * (nrm[p] * (1.0 + jnp.linalg.norm(st.w)) + dabs[p])
            set_aside = (~finished) & dependent & rounding & (up <= 0.0)
            infeasible = unblocked & ~set_aside
            full = t2 <= t1
            t = jnp.minimum(t1, t2)
            t = jnp.where(finished | unblocked | set_aside, 0.0, t)
            # 4. take the step, then add p or drop l
            w = st.w + jnp.where(dependent, 0.0, t) * dw
            u = jnp.maximum(st.u + t * dr, 0.0) * slot
            up = up + t
            # add
            kk = jnp.minimum(st.k, n - 1)
            act_add = st.act.at[kk].set(p)
            u_add = u.at[kk].set(up)
            # drop (shift the slots after l one to the left)
            src = jnp.where(ar >= l, ar + 1, ar)
            act_drop = jnp.where(src < n, st.act[jnp.minimum(src, n - 1)], -1)
            u_drop = jnp.where(src < n, u[jnp.minimum(src, n - 1)], 0.0)
            moving = ~(finished | unblocked | set_aside)
            add = moving & full
            drop = moving & ~full
            act = jnp.where(add, act_add, jnp.where(drop, act_drop, st.act))
            u = jnp.where(add, u_add, jnp.where(drop, u_drop, u))
            k = st.k + add.astype(st.k.dtype) - drop.astype(st.k.dtype)
            # update the factorisation (one branch per step: nothing, add or drop).
            def grow(QR):
                # add: one Householder reflection zeroes dv[k+1:]; R gains column k, and its inverse
                # the column (e_k - R^-1 r) / alpha (r = dv[:k])
                Q, Rm, Ri = QR
                xn = jnp.sqrt(nz)
                alpha = -jnp.where(d2[kk] >= 0, 1.0, -1.0) * xn
                v = d2 - alpha * (ar == kk)
                vv = v @ v
                vv = jnp.where(vv > 0, vv, 1.0)
                # Q v = Q d2 - alpha Q e_k = -dw - alpha Q[:, k]; R^-1 r = -dr (an add has k < n, so
                # r = dv on the slots, and R^-1 is the identity off them): no new matrix-vector product
                Q_add = Q - (2.0 / vv) * jnp.outer(-dw - alpha * Q[:, kk], v)
                a_safe = jnp.where(alpha != 0, alpha, 1.0)
                Ri_add = Ri.at[:, kk].set(((ar == kk) + dr) / a_safe)
                return Q_add, Rm.at[:, kk].set(jnp.where(ar < kk, dv, jnp.where(ar == kk, alpha, 0.0))), Ri_add

            def redo(QR):
                # drop: remove column l of R (upper Hessenberg after the shift), re-triangularise by QR
                Q, Rm, _ = QR
                Rsh = jnp.where((src < n)[None, :], Rm[:, jnp.minimum(src, n - 1)], 0.0)
                Qt, Rt = jnp.linalg.qr(Rsh)
                Rt = jnp.triu(Rt)
                return Q @ Qt, Rt, _unit_inverse(Rt, ar < k)

            branch = jnp.where(add, 1, jnp.where(drop, 2, 0))
            Q, Rm, Ri = lax.switch(branch, (lambda QR: QR, grow, redo), (Q, Rm, st.Ri))
            p_next = jnp.where(add | ~moving, -1, p)
            up_next = jnp.where(add | ~moving, 0.0, up)
            aside = st.aside.at[jnp.where(set_aside, p, M)].set(True, mode="drop")
            return _State(w, act, u, k, p_next, up_next, Q, Rm, Ri, st.it + (moving | set_aside).astype(st.it.dtype),
                          finished | infeasible, infeasible, aside)

        i32 = jnp.int32
        st0 = _State(-qh, -jnp.ones(n, i32), jnp.zeros(n, dtype), jnp.asarray(0, i32), jnp.asarray(-1, i32),
                     jnp.asarray(0.0, dtype), jnp.eye(n, dtype=dtype), jnp.zeros((n, n), dtype), jnp.eye(n, dtype=dtype),
                     jnp.asarray(0, i32),
                     jnp.asarray(False), jnp.asarray(False), jnp.zeros(M, bool))
        if n_diag:
            st0 = _diag_start(st0, qh, sd, los, his, m)
        if warm_active is not None:  # a failed guess falls back to st0
            st0 = _warm_start(st0, ch_rows, qh, d, nrm, warm_ & jnp.isfinite(d) & run_, dep_tol)
        st = lax.while_loop(cond, body, st0)
        z_last = jnp.clip(solve_triangular(L.T, st.w, lower=False), los, his)
        z_last = jnp.where(jnp.isfinite(z_last), z_last, jnp.clip(jnp.zeros(n, dtype), los, his))
        chol_ok = jnp.all(jnp.isfinite(L)) & (jnp.all(sd > 0) if n_diag else True)
        return _Search(st.act, st.k, st.it, st.done, st.infeasible, z_last, chol_ok, L, st.Q, st.R)

    def search_or_skip(Ps, qs, As, bs, los, his, run_, warm_):
        # a lane that is not run skips the whole search (factorisations included): with lanes in
        # sequence this cond is a real branch, so a vmapped select that discards the lane costs ~nothing
        def skip(_):
            i32 = jnp.int32
            eye = jnp.eye(n, dtype=dtype)
            return _Search(-jnp.ones(n, i32), jnp.asarray(0, i32), jnp.asarray(0, i32), jnp.asarray(False),
                           jnp.asarray(False), jnp.clip(jnp.zeros(n, dtype), los, his), jnp.asarray(True), eye, eye,
                           jnp.zeros((n, n), dtype))

        return lax.cond(run_, lambda _: search(Ps, qs, As, bs, los, his, run_, warm_), skip, None)

    st = sequential_vmap(search_or_skip if run is not None else search, batch_mode)(Ps, qs, As, bs, los, his, run_,
                                                                                      warm_)

    # Final differentiable KKT solve on the active set (implicit differentiation).
    slot = jnp.arange(n) < st.k
    CS, dS = _gather_rows(A, b, lo, hi, jnp.where(slot, st.act, 0))  # the active rows of [A; I; -I]
    cmax = sg(jnp.max(jnp.abs(CS), axis=1))  # the search's row scaling (constant for the derivatives)
    cscale = jnp.where(cmax > 0, cmax, 1.0)
    z, uS = _kkt_active(P, q, CS / cscale[:, None], dS / cscale, slot, (st.L, st.Q, st.R),
                        None if run is None else run_)
    uS = uS / cscale  # multipliers of the rows as given
    uM = jnp.zeros(M, dtype).at[jnp.where(slot, st.act, M)].add(uS, mode="drop")
    actM = jnp.zeros(M, bool).at[jnp.where(slot, st.act, M)].set(True, mode="drop")
    act_hi, act_lo = actM[m:m + n], actM[m + n:]
    z = jnp.where(act_hi, hi, jnp.where(act_lo, lo, jnp.clip(z, lo, hi)))
    y, y_hi, y_lo = (jnp.maximum(v, 0.0) for v in (uM[:m], uM[m:m + n], uM[m + n:]))

    # a failed Cholesky factorisation (P not positive definite, or NaN inputs) is reported as NONFINITE
    finite = jnp.all(jnp.isfinite(z)) & jnp.all(jnp.isfinite(uM)) & st.chol_ok
    bad = st.infeasible | ~finite
    z = jnp.where(bad, st.z_last, z)
    y, y_lo, y_hi = (jnp.where(bad, jnp.zeros_like(v), v) for v in (y, y_lo, y_hi))
    kkt = kkt_residual(Ps, qs, As, bs, los, his, sg(z), sg(y), sg(y_lo), sg(y_hi))
    converged = st.done & ~st.infeasible & finite
    status = R_.select((st.infeasible, R_.INFEASIBLE), (~finite, R_.NONFINITE), (~st.done, R_.MAX_STEPS_REACHED))
    return IneqQPSolution(z, y, y_lo, y_hi, actM[:m], act_lo, act_hi, st.it, converged, st.infeasible, kkt, status)


_solve_qp_jit = jax.jit(solve_qp_core, static_argnames=("maxiter", "tol", "batch_mode", "n_diag"))


def validate_qp(P, q, A, b, lo, hi):
    """Check concrete inputs of the QP; return them as float64 arrays (A, b: empty when None).

    Raises:
        ValueError: naming the argument (shape, NaN, P not symmetric positive definite,
            ``-inf`` in ``b``, ``lo > hi``, ``lo = +inf`` or ``hi = -inf``).
    """
    P_ = _checks.check_array("P", P, ndim=2)
    n = P_.shape[0]
    if P_.shape != (n, n):
        raise ValueError(f"`P` must be a square matrix, got shape {P_.shape}")
    _checks.check_psd("P", P_, strict=True)
    q_ = _checks.check_array("q", q, (n,))
    if A is None:
        if b is not None:
            raise ValueError("`b` given without `A`")
        A_, b_ = np.zeros((0, n)), np.zeros(0)
    else:
        A_ = _checks.check_array("A", A, ndim=2)
        if A_.shape[1] != n:
            raise ValueError(f"`A` must have shape (m, {n}), got {A_.shape}")
        b_ = _checks.check_array("b", b, (A_.shape[0],), finite=False)
        if np.isnan(b_).any() or (b_ == -np.inf).any():
            raise ValueError("`b` must not contain NaN or -inf (+inf marks an inactive row)")
    lo_ = -np.full(n, np.inf) if lo is None else _checks.check_array("lo", lo, (n,), finite=False)
    hi_ = np.full(n, np.inf) if hi is None else _checks.check_array("hi", hi, (n,), finite=False)
    if np.isnan(lo_).any() or (lo_ == np.inf).any():
        raise ValueError("`lo` must not contain NaN or +inf")
    if np.isnan(hi_).any() or (hi_ == -np.inf).any():
        raise ValueError("`hi` must not contain NaN or -inf")
    _checks.check_bounds("lo", lo_, "hi", hi_, strict=False)
    return P_, q_, A_, b_, lo_, hi_


def _as_f64(P, q, A, b, lo, hi):
    n = jnp.shape(P)[0]
    f = lambda a: jnp.asarray(a, jnp.float64)
    A = jnp.zeros((0, n)) if A is None else f(A)
    b = jnp.zeros((A.shape[0],)) if b is None else f(b)
    lo = jnp.full(n, -jnp.inf) if lo is None else f(lo)
    hi = jnp.full(n, jnp.inf) if hi is None else f(hi)
    return f(P), f(q), A, b, lo, hi


def solve_qp(P, q, A=None, b=None, lo=None, hi=None, *, maxiter: Optional[int] = None,
             tol: float = 1e-12, n_diag: int = 0) -> IneqQPSolution:
    """Solve ``min 1/2 z'Pz + q'z  s.t.  lo <= z <= hi, A z <= b`` exactly (dual active set).

    Args:
        P: [n, n] symmetric positive definite.
        q: [n].
        A: [m, n] constraint rows (``None``: box-only QP); b: [m] (``+inf``: row inactive).
        lo, hi: [n] bounds (``lo <= hi``; ``-inf``/``+inf`` allowed; ``None``: unbounded).
        maxiter: active-set iteration limit (default ``3 (m + 2n) + 20``).
        tol: relative tolerance on the constraint violation.
        n_diag: the last ``n_diag`` variables have a diagonal Hessian block uncoupled from the
            others (e.g. slacks of soft constraints): factorised block by block, and started at
            the bounds their unconstrained minimiser violates (see :func:`solve_qp_core`).

    Returns:
        :class:`IneqQPSolution`. Inputs are validated when concrete (``ValueError``
        naming the argument); under ``jit``/``vmap`` use :func:`solve_qp_core`.

    Examples:
        >>> import jax.numpy as jnp
        >>> from lrmpc_jax.solvers.ineq_qp import solve_qp
        >>> sol = solve_qp(jnp.eye(2), jnp.array([-2.0, -2.0]), jnp.array([[1.0, 1.0]]), jnp.array([1.0]))
        >>> sol.z.tolist(), sol.y.tolist(), int(sol.status)
        ([0.5, 0.5], [1.5], 0)
    """
    n = np.shape(P)[0]
    if not (isinstance(n_diag, (int, np.integer)) and 0 <= n_diag < n):
        raise ValueError(f"`n_diag` must be an integer in [0, {n}), got {n_diag!r}")
    if _checks.is_concrete(P, q, A, b, lo, hi):
        P, q, A, b, lo, hi = validate_qp(P, q, A, b, lo, hi)
        if n_diag:
            n1 = n - int(n_diag)
            off = np.abs(P[:n1, n1:]).max() + np.abs(P[n1:, n1:] - np.diag(np.diag(P)[n1:])).max()
            if off > 0:
                raise ValueError(f"`n_diag` = {n_diag}: P's last {n_diag} rows and columns must be zero outside "
                                 "its diagonal (a diagonal block uncoupled from the other variables)")
    return _solve_qp_jit(*_as_f64(P, q, A, b, lo, hi), maxiter=maxiter, tol=tol, n_diag=int(n_diag))
