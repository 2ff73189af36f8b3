"""The minimax QP of the RNMPC's SQP step: an exact primal active-set method.

    min_{d, t}  t + 1/2 d'H d   s.t.  f_i + G_i d <= t  (i = 1..K),  lo <= d <= hi

the QP subproblem of a minimax SQP on the epigraph form (Han 1981; Zhou &
Tits 1993). We do not use ADMM (OSQP / ``jaxopt.BoxOSQP``) here: on these tiny
QPs ADMM needs hundreds of iterations for 1e-6 and polishing would rebuild this
active-set solve anyway; the tests check :func:`minimax_qp` against
``jaxopt.BoxOSQP``.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax import lax

from .qp import blocking_bound

__all__ = ["MinimaxQPSolution", "minimax_qp"]


class MinimaxQPSolution(NamedTuple):
    """Result of :func:`minimax_qp`.

    Attributes:
        d: [n] step.
        t: model value max_i (f_i + g_i'd) at the solution.
        lam: [K] scenario multipliers (>= 0, sum 1).
        free: [n] bool, strictly inside the box.
        at_hi: [n] bool, fixed at the upper bound.
        iterations: active-set iterations used.
        converged: KKT conditions met within ``maxiter``.
    """

    d: jax.Array
    t: jax.Array
    lam: jax.Array
    free: jax.Array
    at_hi: jax.Array
    iterations: jax.Array
    converged: jax.Array


class _QPState(NamedTuple):
    d: jax.Array
    t: jax.Array
    free: jax.Array
    S: jax.Array
    lam: jax.Array
    it: jax.Array
    done: jax.Array


def minimax_qp(H, f, G, lo, hi, *, maxiter: Optional[int] = None, tol: float = 1e-12) -> MinimaxQPSolution:
    """Exact solution of the minimax SQP subproblem by a primal active-set method.

        min_{d, t}  t + 1/2 d'H d   s.t.  f_i + G_i d <= t  (i = 1..K),  lo <= d <= hi

    Args:
        H: [n, n] symmetric positive definite.
        f: [K] values; G: [K, n] gradients.
        lo, hi: [n] bounds with lo <= 0 <= hi (d = 0 is feasible).
        maxiter: active-set iterations (default ``3 (n + K) + 10``).
        tol: tolerance on the multipliers (scenario multipliers are O(1); bound
            multipliers are scaled by the data).

    Working set: the fixed variables (bounds, handled by pinning them like
    :mod:`lrmpc_jax.qp`) and the active scenario rows S. The EQP on the working
    set is the square system (unknowns d, t, lam; n + 1 + K rows)::

        free j:    (H d)_j + sum_{i in S} G_ij lam_i = 0      fixed j:  d_j = d_j(current)
                   sum_{i in S} lam_i = 1
        i in S:    G_i d - t = -f_i                           i not in S:  lam_i = 0

    nonsingular while S is non-empty and its rows are independent (both kept by
    the method: the start has S = {argmax f}, a scenario with lam = 1 is never
    dropped, and a blocking row always has G_i p - p_t > 0 with p in the null
    space of the working rows).
    """
    n = H.shape[0]
    K = f.shape[0]
    dtype = H.dtype
    maxiter = 3 * (n + K) + 10 if maxiter is None else maxiter
    scale = 1.0 + jnp.max(jnp.abs(G)) + jnp.max(jnp.abs(H)) * (1.0 + jnp.max(hi - lo))
    btol = tol * scale
    eye_n = jnp.eye(n, dtype=dtype)
    eye_K = jnp.eye(K, dtype=dtype)

    def eqp(st):
        fr = st.free.astype(dtype)
        s = st.S.astype(dtype)
        top = jnp.concatenate([H * fr[:, None] + eye_n * (1.0 - fr)[:, None], jnp.zeros((n, 1), dtype),
                               G.T * fr[:, None] * s[None, :]], axis=1)
        mid = jnp.concatenate([jnp.zeros((1, n + 1), dtype), s[None, :]], axis=1)
        bot = jnp.concatenate([G * s[:, None], -s[:, None], eye_K * (1.0 - s)[:, None]], axis=1)
        M = jnp.concatenate([top, mid, bot], axis=0)
        rhs = jnp.concatenate([(1.0 - fr) * st.d, jnp.ones((1,), dtype), -f * s])
        y = jnp.linalg.solve(M, rhs)
        # fixed entries exactly at their bound (the solve returns them only to rounding)
        return jnp.where(st.free, y[:n], st.d), y[n], y[n + 1:] * s

    def body(st):
        d_hat, t_hat, lam = eqp(st)
        pd, pt = d_hat - st.d, t_hat - st.t
        # blocking bounds (free variables)
        rb, jb, bound_val = blocking_bound(st.d, pd, lo, hi, st.free)
        # blocking scenario rows (not in S): c_i + alpha a_i'p <= 0
        ap = G @ pd - pt
        c = f + G @ st.d - st.t
        pnorm = jnp.max(jnp.abs(pd)) + jnp.abs(pt)
        gnorm = jnp.max(jnp.abs(G), axis=1) + 1.0
        moving = (~st.S) & (ap > 1e-13 * gnorm * pnorm)
        rs = jnp.where(moving, jnp.maximum(-c, 0.0) / jnp.where(moving, ap, 1.0), jnp.inf)
        js = jnp.argmin(rs)
        alpha = jnp.minimum(rb, rs[js])
        blocked = alpha < 1.0
        by_bound = rb <= rs[js]
        a = jnp.clip(alpha, 0.0, 1.0)
        d_b = st.d + a * pd
        t_b = st.t + a * pt
        d_b = jnp.where(by_bound, d_b.at[jb].set(bound_val), d_b)
        free_b = jnp.where(by_bound, st.free.at[jb].set(False), st.free)
        S_b = jnp.where(by_bound, st.S, st.S.at[js].set(True))
        # full step: multipliers of the working set
        g = H @ d_hat + G.T @ lam
        at_lo = (~st.free) & (st.d <= lo)
        mb = jnp.where(st.free, jnp.inf, jnp.where(at_lo, g, -g)) / scale
        mb = jnp.where((~st.free) & (lo >= hi), jnp.inf, mb)
        ms = jnp.where(st.S, lam, jnp.inf)
        kb, ks = jnp.argmin(mb), jnp.argmin(ms)
        optimal = (mb[kb] >= -btol / scale) & (ms[ks] >= -tol)
        drop_bound = mb[kb] <= ms[ks]
        free_f = jnp.where(optimal | ~drop_bound, st.free, st.free.at[kb].set(True))
        S_f = jnp.where(optimal | drop_bound, st.S, st.S.at[ks].set(False))
        d_new = jnp.clip(jnp.where(blocked, d_b, d_hat), lo, hi)
        return _QPState(d_new, jnp.where(blocked, t_b, t_hat), jnp.where(blocked, free_b, free_f),
                        jnp.where(blocked, S_b, S_f), lam, st.it + 1, (~blocked) & optimal)

    d0 = jnp.zeros(n, dtype)
    free0 = (lo < 0) & (hi > 0)
    S0 = jnp.arange(K) == jnp.argmax(f)
    st0 = _QPState(d0, jnp.max(f), free0, S0, S0.astype(dtype), jnp.asarray(0, jnp.int32), jnp.asarray(False))
    st = lax.while_loop(lambda s: (~s.done) & (s.it < maxiter), body, st0)
    at_hi = (~st.free) & (st.d >= hi)
    # t is the model value at d (equal to the EQP's t on convergence)
    t = jnp.max(f + G @ st.d)
    return MinimaxQPSolution(st.d, t, st.lam, st.free, at_hi, st.it, st.done)
