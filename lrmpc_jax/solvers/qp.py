"""Exact small box-constrained QP: a primal active-set method, jitted and vmappable.

Solves::

    min_{lo <= z <= hi}  1/2 z^T P z + q^T z + 1/2 sum_i (R_i z - s_i)^2 / d_i

with P symmetric positive definite (on the box), optional penalty rows R [m, n]
with weights 1/d_i, d_i > 0. The penalty rows are what makes the LRMPC box QP
exact near lambda_min: there E(lambda) = V + A^T W(lambda) A has terms
(A^T q_i)(A^T q_i)^T / (lambda - sigma_i) whose condition number grows like
1/(lambda - lambda_min). Instead of forming E we solve the augmented
(quasi-definite) KKT system of the free variables::

    [ P_FF   R_F^T ] [z_F]   [ -q_F - P_FB z_B ]
    [ R_F    -D    ] [mu ] = [  s - R_B z_B    ],     mu_i = (R_i z - s_i)/d_i

which stays well conditioned as d -> 0 (it tends to the KKT system of the
equality-constrained QP R z = s, the lambda -> lambda_min^+ limit).

The active-set loop (Nocedal & Wright, Alg. 16.3, specialised to bounds) is
finite for strictly convex QPs; each iteration is one (n+m) linear solve. The
returned ``z`` is recomputed by one differentiable solve on the final active
set, so gradients through the QP equal implicit differentiation of its KKT
conditions (active set held fixed).

Status is reported, never raised: ``converged`` (KKT met within ``maxiter``),
``iterations``, ``kkt_error`` and ``status`` (see :mod:`lrmpc_jax._results`).
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import _checks
from .. import _results as R_
from .remat import keep

__all__ = ["QPSolution", "blocking_bound", "solve_box_qp_core", "solve_box_qp"]


class QPSolution(NamedTuple):
    """Result of :func:`solve_box_qp`.

    Attributes:
        z: [n] minimiser (within [lo, hi]).
        mu: [m] penalty multipliers (R z - s)/d at the solution.
        free: [n] bool, variables strictly inside the box.
        iterations: active-set iterations used.
        converged: bool, KKT conditions met to ``tol``.
        kkt_error: inf-norm of the projected-gradient residual.
        status: int32 status code.
    """

    z: jax.Array
    mu: jax.Array
    free: jax.Array
    iterations: jax.Array
    converged: jax.Array
    kkt_error: jax.Array
    status: jax.Array


#: KKT systems up to this size are eliminated by a Python-unrolled sequence of rank-1 updates
#: (fastest at run time); larger ones by a ``lax.fori_loop`` over the pivots: the same arithmetic
#: in the same order (bit-identical results), but one loop body in the compiled program instead
#: of n copies (with the LRMPC's augmented systems, n = 2 Np on the paper's problem, its programs
#: compile about 25 % faster this way).
UNROLL_MAX = 6


def _solve_quasidefinite(K, r):
    """Solve K x = r for a quasi-definite K = [[P, R^T], [R, -D]] (P PD, D >= 0).

    Gauss-Jordan elimination in the natural order without pivoting: for
    quasi-definite matrices every leading principal minor is non-zero, so this
    is the LDL^T factorisation (Vanderbei 1995; Gill, Saunders & Shinnerl 1996),
    and the pivots are positive on the P block and negative on the D block.
    Written as a sequence of rank-1 updates it vectorises under ``vmap``
    (where batched LAPACK LU does not). A pivot below the smallest normal number
    is replaced by it (no division by zero; the status checks downstream see the
    resulting large entries).
    """
    n = K.shape[0]
    aug = jnp.concatenate([K, r[:, None]], axis=1)
    tiny = jnp.finfo(K.dtype).tiny

    def eliminate(k, aug):
        piv = aug[k, k]
        piv = jnp.where(jnp.abs(piv) < tiny, tiny, piv)
        row = aug[k] / piv
        aug = aug - lax.dynamic_slice_in_dim(aug, k, 1, axis=1) * row[None, :]
        return aug.at[k].set(row)

    if n <= UNROLL_MAX:
        for k in range(n):
            aug = eliminate(k, aug)
    else:
        aug = lax.fori_loop(0, n, eliminate, aug)
    return aug[:, -1]


def _kkt_solve(P, q, R, s, d, free, z_fixed):
    n = P.shape[0]
    m = R.shape[0]
    f = free.astype(P.dtype)
    Pf = P * f[:, None] * f[None, :] + jnp.diag(1.0 - f)
    Rf = R * f[None, :]
    K = jnp.block([[Pf, Rf.T], [Rf, -jnp.diag(d)]]) if m > 0 else Pf
    rhs1 = f * (-q - P @ z_fixed)
    rhs = jnp.concatenate([rhs1, s - R @ z_fixed]) if m > 0 else rhs1
    sol = _solve_quasidefinite(K, rhs)
    z = f * sol[:n] + z_fixed
    mu = sol[n:]
    return z, mu


def _grad(P, q, R, z, mu):
    return P @ z + q + R.T @ mu


def blocking_bound(z, p, lo, hi, free):
    """The first bound met along ``z + alpha p`` (alpha >= 0) by a free variable.

    The ratio test of the primal active-set methods here (the box QP and the
    minimax QP). ``z`` inside [lo, hi], ``free`` [n] bool (fixed variables never
    block).

    Returns:
        ``(alpha, j, value)``: the step length to the first bound (``inf`` when
        none blocks), the index of that variable and the bound it meets.
    """
    to_lo = jnp.where(free & (p < 0), (lo - z) / jnp.where(p < 0, p, -1.0), jnp.inf)
    to_hi = jnp.where(free & (p > 0), (hi - z) / jnp.where(p > 0, p, 1.0), jnp.inf)
    ratios = jnp.maximum(jnp.minimum(to_lo, to_hi), 0.0)
    j = jnp.argmin(ratios)
    return ratios[j], j, jnp.where(to_lo[j] <= to_hi[j], lo[j], hi[j])


class _State(NamedTuple):
    z: jax.Array
    free: jax.Array
    mu: jax.Array
    it: jax.Array
    done: jax.Array


def solve_box_qp_core(P, q, lo, hi, R=None, s=None, d=None, z0=None, *, maxiter: Optional[int] = None, tol: float = 1e-11):
    """Jit-friendly :func:`solve_box_qp` (no input checks); see the module docstring."""
    n = P.shape[0]
    dtype = P.dtype
    if R is None:
        R = jnp.zeros((0, n), dtype)
        s = jnp.zeros((0,), dtype)
        d = jnp.ones((0,), dtype)
    maxiter = 4 * n + 20 if maxiter is None else maxiter
    z0 = jnp.clip(jnp.zeros(n, dtype) if z0 is None else z0, lo, hi)

    sg = lax.stop_gradient
    Ps, qs, Rs, ss, ds, los, his = (sg(a) for a in (P, q, R, s, d, lo, hi))
    finite_lo = jnp.max(jnp.abs(jnp.where(jnp.isfinite(los), los, 0.0)))
    finite_hi = jnp.max(jnp.abs(jnp.where(jnp.isfinite(his), his, 0.0)))
    scale = 1.0 + jnp.max(jnp.abs(qs)) + jnp.max(jnp.abs(Ps)) * jnp.maximum(1.0, finite_lo + finite_hi)
    gtol = tol * scale

    def cond(st):
        return (~st.done) & (st.it < maxiter)

    def body(st):
        z_fixed = jnp.where(st.free, 0.0, st.z)
        z_hat, mu = _kkt_solve(Ps, qs, Rs, ss, ds, st.free, z_fixed)
        p = z_hat - st.z
        # blocking bounds along p (free variables only)
        alpha, j, bound_val = blocking_bound(st.z, p, los, his, st.free)
        blocked = alpha < 1.0
        # blocked step: move to the first bound and fix it
        z_b = st.z + jnp.clip(alpha, 0.0, 1.0) * p
        z_b = z_b.at[j].set(bound_val)
        free_b = st.free.at[j].set(False)
        # full step: check the bound multipliers of the fixed variables
        g = _grad(Ps, qs, Rs, z_hat, mu)
        at_lo = (~st.free) & (z_hat <= los)
        lam = jnp.where(st.free, jnp.inf, jnp.where(at_lo, g, -g))
        # a variable pinned at both bounds (lo == hi) can never be freed
        lam = jnp.where((~st.free) & (los >= his), jnp.inf, lam)
        k = jnp.argmin(lam)
        optimal = lam[k] >= -gtol
        free_f = st.free.at[k].set(jnp.where(optimal, st.free[k], True))
        z_new = jnp.where(blocked, z_b, z_hat)
        free_new = jnp.where(blocked, free_b, free_f)
        done = (~blocked) & optimal
        return _State(jnp.clip(z_new, los, his), free_new, mu, st.it + 1, done)

    free0 = (z0 > lo) & (z0 < hi)
    st0 = _State(sg(z0), sg(free0), jnp.zeros(R.shape[0], dtype), jnp.asarray(0, jnp.int32), jnp.asarray(False))
    st = keep(lax.while_loop(cond, body, st0))  # stored for reverse mode (lrmpc_jax.solvers.remat)

    # Final differentiable solve on the found active set (implicit differentiation).
    at_hi = (~st.free) & (st.z >= his)
    z_fixed = jnp.where(st.free, 0.0, jnp.where(at_hi, hi, lo))
    z, mu = _kkt_solve(P, q, R, s, d, st.free, z_fixed)
    z = jnp.clip(z, lo, hi)
    g = _grad(P, q, R, z, mu)
    kkt = jnp.max(jnp.abs(sg(z) - jnp.clip(sg(z) - sg(g), los, his)))
    finite = jnp.all(jnp.isfinite(z)) & jnp.all(jnp.isfinite(mu))
    converged = st.done & finite
    status = R_.select((~finite, R_.NONFINITE), (~st.done, R_.QP_NOT_CONVERGED))
    z = jnp.where(finite, z, z0)
    mu = jnp.where(finite, mu, 0.0)
    return QPSolution(z, mu, st.free, st.it, converged, kkt, status)


_solve_box_qp_jit = jax.jit(solve_box_qp_core, static_argnames=("maxiter", "tol"))


def solve_box_qp(P, q, lo, hi, *, R=None, s=None, d=None, z0=None, maxiter: Optional[int] = None,
                 tol: float = 1e-11) -> QPSolution:
    """Solve ``min 1/2 z'Pz + q'z + 1/2 sum_i (R_i z - s_i)^2/d_i  s.t. lo <= z <= hi`` exactly.

    Args:
        P: [n, n] symmetric positive definite.
        q: [n].
        lo, hi: [n] bounds (``lo <= hi``; ``+-inf`` allowed).
        R: optional [m, n] penalty rows; s: [m]; d: [m] positive penalty widths.
        z0: optional [n] warm start (clipped to the box).
        maxiter: active-set iteration limit (default ``4 n + 20``).
        tol: relative KKT tolerance on the bound multipliers.

    Returns:
        :class:`QPSolution`.

    Examples:
        >>> import jax.numpy as jnp, lrmpc_jax as lj
        >>> sol = lj.solve_box_qp(jnp.eye(2), jnp.array([-2.0, 0.5]), jnp.zeros(2), jnp.ones(2))
        >>> sol.z.tolist(), bool(sol.converged)
        ([1.0, 0.0], True)
    """
    if _checks.is_concrete(P, q, lo, hi, R, s, d, z0):
        P = _checks.check_array("P", P, ndim=2)
        n = P.shape[0]
        _checks.check_psd("P", P, strict=True)
        _checks.check_array("q", q, (n,))
        lo_ = _checks.check_array("lo", lo, (n,), finite=False)
        hi_ = _checks.check_array("hi", hi, (n,), finite=False)
        if np.isnan(lo_).any() or np.isnan(hi_).any():
            raise ValueError("`lo` and `hi` must not contain NaN")
        _checks.check_bounds("lo", lo_, "hi", hi_, strict=False)
        if R is not None:
            R = _checks.check_array("R", R, ndim=2)
            if R.shape[1] != n:
                raise ValueError(f"`R` must have shape (m, {n}), got {R.shape}")
            m = R.shape[0]
            _checks.check_array("s", s, (m,))
            d_ = _checks.check_array("d", d, (m,))
            if (d_ <= 0).any():
                raise ValueError("`d` must be > 0 (penalty widths)")
        if z0 is not None:
            _checks.check_array("z0", z0, (n,))
    f64 = lambda a: None if a is None else jnp.asarray(a, jnp.float64)
    return _solve_box_qp_jit(f64(P), f64(q), f64(lo), f64(hi), f64(R), f64(s), f64(d), f64(z0), maxiter=maxiter, tol=tol)
