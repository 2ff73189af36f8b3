"""Robust regularised least squares with box constraints (Sayed et al. 2002; paper (52)-(66)).

Solves exactly::

    min_{lo <= z <= hi}  max_{||xi||_2 <= gamma}  ||z||_V^2 + ||A z - b + C xi||_W^2

by the paper's bilevel method. With M = C^T W C = sum_i sigma_i v_i v_i^T,
lambda_min = sigma_1 = ||M||_2 and q_i = W C v_i::

    W(lambda) = W + W C (lambda I - M)^+ C^T W = W + sum_i q_i q_i^T / (lambda - sigma_i)
    J(lambda) = min_{lo <= z <= hi} ||z||_V^2 + ||A z - b||_{W(lambda)}^2 + lambda gamma^2   (box QP)
    lambda*   = argmin_{lambda > lambda_min} J(lambda),   value = J(lambda*)

J is convex in lambda (it is the partial minimum of a jointly convex
matrix-fractional function), hence unimodal in t = log(lambda - lambda_min).
The eigendecomposition of M is done once per call; each trial lambda then
costs one small box QP. Three searches find lambda*:

* ``"secant"`` (default): the envelope theorem gives the derivative for free,
  dJ/dlambda = gamma^2 - |mu|^2/4 with mu the QP's penalty multipliers, so
  lambda* is the root of psi = 1/|mu| - 1/(2 gamma) (increasing, nearly affine:
  the Moré-Sorensen form of the trust-region secular equation), found by a
  bracketed Illinois secant in a ``while_loop``: 2-8 QPs on the paper's problem
  (a vmapped batch runs its largest count; hard-case lanes none);
* ``"golden"``: the paper's golden-section search on t, a fixed 40 steps;
* ``"grid"``: 8 candidates per round, vmapped.

All three agree to the tests' tolerances (tests/test_rrls.py, test_lrmpc.py).

The hard case. On the paper's problem lambda* is usually
lambda_min itself: the term (q_1^T (A z - b))^2 / (lambda - sigma_1) forces
q_1^T (A z - b) = 0 as lambda -> lambda_min^+. Forming E(lambda) = V + A^T W(lambda) A
there is hopeless (condition ~ 1/(lambda - lambda_min)); instead each term is a
penalty row of :func:`lrmpc_jax.solvers.qp.solve_box_qp_core`, whose augmented KKT system
stays well conditioned and tends to the equality-constrained QP in the limit.
The bracket's lower end is lambda_min (1 + 1e-13): J there equals the limit
J(lambda_min^+) to ~1e-13 relative, and ``hard_case`` reports that the minimum
sits there. The upper end lambda_hi = J(lambda_0) / gamma^2 is rigorous, since
J(lambda) >= lambda gamma^2. Repeated top eigenvalues need nothing special (each
direction has its own row). When gamma = 0 or C = 0 the problem is the nominal
one and lambda = lambda_min is returned.

A literal pseudo-inverse *at* lambda_min drops the top directions and gives the
nominal (non-robust) controller; :func:`rrls_lower_level` with
``literal_pinv=True`` reproduces it for comparison.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import _checks
from .. import _results as RES
from .batching import sequential_lanes
from .linesearch import GoldenResult, golden_section, grid_search
from .qp import QPSolution, solve_box_qp_core
from .remat import keep

__all__ = ["HARD_CASE_EPS", "RRLSSolution", "SEARCHES", "rrls_core", "rrls", "rrls_lower_level"]

#: relative offset of the bracket's lower end above lambda_min
HARD_CASE_EPS = 1e-13


class RRLSSolution(NamedTuple):
    """Full result of :func:`rrls_core`.

    Attributes:
        z: [n] robust minimiser.
        lam: optimal multiplier lambda* (>= lam_min).
        value: robust (min-max) value J(lambda*).
        lam_min: ||C^T W C||_2.
        hard_case: bool, lambda* at lambda_min^+ (the equality-constrained limit).
        at_upper: bool, lambda* at the upper bracket end (should not happen).
        converged: bool, every QP converged and lambda* not at the upper end.
        evaluations: number of J(lambda) evaluations.
        qp_iterations: active-set iterations of the QP at lambda* (the search's point; the
            answer is that QP moved along its tangent by the Newton refinement, see ``_rrls_core``).
        kkt_error: KKT residual of that QP.
        status: int32 status code.
    """

    z: jax.Array
    lam: jax.Array
    value: jax.Array
    lam_min: jax.Array
    hard_case: jax.Array
    at_upper: jax.Array
    converged: jax.Array
    evaluations: jax.Array
    qp_iterations: jax.Array
    kkt_error: jax.Array
    status: jax.Array


class _Prepared(NamedTuple):
    P: jax.Array
    q: jax.Array
    R: jax.Array
    s: jax.Array
    sigma: jax.Array
    keep: jax.Array
    sigma1: jax.Array
    scale: jax.Array
    const: jax.Array
    gamma2: jax.Array
    G: Optional[jax.Array] = None  # [mc, n] general rows G z <= h (robustly tightened constraints)
    h: Optional[jax.Array] = None
    soft: Optional[np.ndarray] = None  # [mc] bool (static): soft rows, with slacks
    rho: Optional[jax.Array] = None  # [n_soft] their l1 weights
    cqp: Optional[tuple] = None  # the constrained lower-level QP's lambda-independent data (see _constrained_qp_data)


def _prepare(A, b, C, V, W, gamma):
    M = C.T @ W @ C
    M = 0.5 * (M + M.T)
    sigma, U = jnp.linalg.eigh(M)
    sigma = jnp.maximum(sigma, 0.0)
    sigma1 = sigma[-1]
    Qd = W @ C @ U  # q_i as columns
    # directions with a negligible eigenvalue carry q_i ~ 0: drop them
    keep = sigma > 1e-13 * jnp.maximum(sigma1, jnp.finfo(A.dtype).tiny)
    degenerate = (gamma * gamma * sigma1) <= 0.0
    keep = keep & ~degenerate
    R = jnp.where(keep[:, None], Qd.T @ A, 0.0)
    s = jnp.where(keep, Qd.T @ b, 0.0)
    P = 2.0 * (V + A.T @ W @ A)
    P = 0.5 * (P + P.T)
    q = -2.0 * (A.T @ (W @ b))
    scale = jnp.where(sigma1 > 0, sigma1, 1.0)
    return _Prepared(P, q, R, s, sigma, keep, sigma1, scale, b @ W @ b, gamma * gamma)


def _widths(prep, t):
    """d_i = (lambda - sigma_i)/2 with lambda = sigma_1 + scale e^t, computed without cancellation."""
    gap = prep.scale * jnp.exp(t)  # lambda - sigma_1
    d = 0.5 * ((prep.sigma1 - prep.sigma) + gap)
    return jnp.where(prep.keep, d, 1.0), prep.sigma1 + gap


def _constrained_qp(prep, lo, hi, d, maxiter, run=None):
    """The lower-level QP with general rows, exact also as d -> 0 (the hard case).

    Each penalty term (R_i z - s_i)^2 / d_i becomes v_i^2 / d_i with the equality
    R_i z - v_i = s_i (two inequality rows), soft rows get slacks eps >= 0 with
    linear cost rho'eps (and a vanishing curvature, for the Cholesky factor):

        min 1/2 z'Pz + q'z + 1/2 sum v_i^2/d_i + rho'eps
        s.t. R z - v = s,  G_h z <= h_h,  G_s z - eps <= h_s,  lo <= z <= hi, eps >= 0,

    solved by the dual active-set method of :mod:`lrmpc_jax.solvers.ineq_qp`. In
    its scaled coordinates the equality rows tend to R z = s as d -> 0 (their v
    part is multiplied by sqrt(d)), the limit problem of the hard case. The
    penalty multipliers mu_i = (R_i z - s_i)/d_i are the equality rows' multipliers.
    """
    from .ineq_qp import solve_qp_core

    n, k = prep.P.shape[0], prep.R.shape[0]
    P0, q, A, b, qlo, qhi = _constrained_qp_data(prep, lo, hi) if prep.cqp is None else prep.cqp
    nv = P0.shape[0]
    P = P0.at[n:n + k, n:n + k].set(jnp.diag(1.0 / d))  # the only lambda-dependent block
    # bounded active-set work per QP (a cycling lane would otherwise hold a whole vmapped batch)
    # P = blockdiag(P_zz, diag(1/d), mu_eps I): the QP factorises the z block only
    sol = solve_qp_core(P, q, A, b, qlo, qhi, maxiter=4 * nv + 40 if maxiter is None else maxiter, run=run,
                        n_diag=nv - n)
    mu = sol.y[:k] - sol.y[k:2 * k]
    z = sol.z[:n]
    free = ~(sol.active_lo[:n] | sol.active_hi[:n])
    extra = 0.5 * jnp.sum((prep.R @ z - prep.s) * mu) + (0.0 if prep.rho is None else prep.rho @ sol.z[n + k:])
    return QPSolution(z, mu, free, sol.iterations, sol.converged, sol.kkt_error, sol.status), extra


def _constrained_qp_data(prep, lo, hi):
    """(P without its penalty block, q, A, b, lo, hi) of :func:`_constrained_qp`: built once per
    solve (they do not depend on lambda), not once per trial lambda."""
    n, k = prep.P.shape[0], prep.R.shape[0]
    soft = np.zeros(prep.G.shape[0], bool) if prep.soft is None else prep.soft
    hard_i, soft_i = np.flatnonzero(~soft), np.flatnonzero(soft)
    ns = soft_i.size
    nv = n + k + ns
    mu_eps = 1e-9 * (1.0 + jnp.trace(prep.P) / n)
    P = jnp.zeros((nv, nv)).at[:n, :n].set(prep.P)
    P = P.at[n + k:, n + k:].set(mu_eps * jnp.eye(ns))
    q = jnp.concatenate([prep.q, jnp.zeros(k), jnp.zeros(ns) if prep.rho is None else prep.rho])
    eye_k = jnp.eye(k)
    rows = [jnp.concatenate([prep.R, -eye_k, jnp.zeros((k, ns))], axis=1),
            jnp.concatenate([-prep.R, eye_k, jnp.zeros((k, ns))], axis=1),
            jnp.concatenate([prep.G[hard_i], jnp.zeros((hard_i.size, k + ns))], axis=1),
            jnp.concatenate([prep.G[soft_i], jnp.zeros((ns, k)), -jnp.eye(ns)], axis=1)]
    A = jnp.concatenate(rows)
    b = jnp.concatenate([prep.s, -prep.s, prep.h[hard_i], prep.h[soft_i]])
    qlo = jnp.concatenate([lo, jnp.full(k, -jnp.inf), jnp.zeros(ns)])
    qhi = jnp.concatenate([hi, jnp.full(k, jnp.inf), jnp.full(ns, jnp.inf)])
    return P, q, A, b, qlo, qhi


def _lower_level(prep, lo, hi, t, z0, maxiter, run=None):
    """J(lambda) by one QP; ``run=False`` (constrained QP only): skip its active-set loop (a lane
    whose result a vmapped ``lax.cond``/``while_loop`` discards)."""
    d, lam = _widths(prep, t)
    if prep.G is not None:
        qp, extra = _constrained_qp(prep, lo, hi, d, maxiter, run)
        z = qp.z
        J = 0.5 * z @ prep.P @ z + prep.q @ z + extra + prep.const + lam * prep.gamma2
        return qp, J, lam
    qp = solve_box_qp_core(prep.P, prep.q, lo, hi, prep.R, prep.s, d, z0, maxiter=maxiter)
    z = qp.z
    obj = 0.5 * z @ prep.P @ z + prep.q @ z + 0.5 * jnp.sum((prep.R @ z - prep.s) * qp.mu)
    J = obj + prep.const + lam * prep.gamma2
    return qp, J, lam


def _mu_sq(prep, qp):
    """|mu|^2 over the kept directions; dJ/dlambda = gamma^2 - |mu|^2 / 4 (envelope theorem)."""
    return jnp.sum(jnp.where(prep.keep, qp.mu, 0.0) ** 2)


def _mu_norm(prep, qp):
    return jnp.sqrt(_mu_sq(prep, qp))


def _secant_search(prep, lo, hi, g_lo, g_hi, psi_lo, z_lo, start_done, *, maxiter, qp_maxiter, rtol=1e-12):
    """Root of psi(g) = 1/|mu(g)| - 1/(2 gamma) on [g_lo, g_hi], g = lambda - lambda_min.

    Returns a :class:`~lrmpc_jax.linesearch.GoldenResult` in t = log(g / scale)
    (``f`` is not computed: NaN).

    By the envelope theorem dJ/dlambda = gamma^2 - |mu|^2/4, so psi has the sign of
    dJ/dlambda and is increasing (J is convex in lambda); its root is lambda*.
    The reciprocal form is the Moré-Sorensen trick of trust-region solvers: with a
    fixed active set and one penalty row, 1/|mu| is exactly affine in g, so the
    secant steps converge in a few iterations. Illinois-modified regula falsi keeps
    the root bracketed (superlinear convergence); a step that falls outside the
    bracket by rounding is replaced by a bisection.
    The loop is a ``while_loop`` (under ``vmap`` it runs the batch's largest
    iteration count; lanes with ``start_done`` never evaluate anything).
    """
    inv2g = 0.5 / jnp.sqrt(prep.gamma2)

    def psi_at(g, z_prev, run):
        qp, _, _ = _lower_level(prep, lo, hi, jnp.log(g / prep.scale), z_prev, qp_maxiter, run)
        m = _mu_norm(prep, qp)
        return 1.0 / jnp.maximum(m, jnp.finfo(m.dtype).tiny) - inv2g, lax.stop_gradient(qp.z)

    class S(NamedTuple):
        a: jax.Array
        fa: jax.Array
        b: jax.Array
        fb: jax.Array
        have_b: jax.Array
        side: jax.Array  # +1: the last update moved b (kept a), -1: moved a (Illinois)
        z: jax.Array
        best: jax.Array
        best_abs_psi: jax.Array
        it: jax.Array
        done: jax.Array

    def cond(s):
        return (~s.done) & (s.it < maxiter)

    def body(s):
        sec = s.b - s.fb * (s.b - s.a) / (s.fb - s.fa)
        geo = jnp.sqrt(s.a * s.b)
        ok = jnp.isfinite(sec) & (sec > s.a) & (sec < s.b)
        # bisection (geometric while the bracket spans decades) when the secant step
        # is not strictly inside the bracket (rounding)
        mid = jnp.where(s.b > 1e3 * s.a, geo, 0.5 * (s.a + s.b))
        c = jnp.where(s.have_b, jnp.where(ok, sec, mid), s.b)
        fc, zc = psi_at(c, s.z, ~s.done)  # under vmap the finished lanes skip their QP
        fc = jnp.where(jnp.isnan(fc), jnp.inf, fc)
        first = ~s.have_b
        right = fc >= 0  # root in [a, c]
        # Illinois: halve the stale end's value when the same end is kept twice
        fa_keep = jnp.where(s.side == 1, 0.5 * s.fa, s.fa)
        fb_keep = jnp.where(s.side == -1, 0.5 * s.fb, s.fb)
        a = jnp.where(first | right, s.a, c)
        fa = jnp.where(first, s.fa, jnp.where(right, fa_keep, fc))
        b = jnp.where(first | right, c, s.b)
        fb = jnp.where(first, fc, jnp.where(right, fc, fb_keep))
        side = jnp.where(first, 0, jnp.where(right, 1, -1)).astype(jnp.int32)
        better = first | (jnp.abs(fc) <= s.best_abs_psi)
        best = jnp.where(better, c, s.best)
        best_abs_psi = jnp.where(better, jnp.abs(fc), s.best_abs_psi)
        conv = (jnp.abs(fc) <= rtol * inv2g) | ((b - a) <= rtol * b)
        # after the first evaluation (psi at g_hi) stop only if psi(g_hi) < 0 (at_upper)
        return S(a, fa, b, fb, jnp.asarray(True), side, zc, best, best_abs_psi, s.it + 1,
                 jnp.where(first, fc < 0, conv))

    s0 = S(g_lo, psi_lo, g_hi, jnp.asarray(jnp.inf, g_lo.dtype), jnp.asarray(False), jnp.asarray(0, jnp.int32),
           z_lo, g_lo, jnp.asarray(jnp.inf, g_lo.dtype), jnp.asarray(0, jnp.int32), start_done)
    s = lax.while_loop(cond, body, s0)
    # psi(g_hi) < 0: the root lies beyond the rigorous upper bound (cannot happen in
    # exact arithmetic); reported as at_upper
    at_upper = s.have_b & (s.fb < 0) & (s.b >= g_hi)
    x = jnp.where(at_upper, s.b, s.best)
    t = jnp.log(x / prep.scale)
    return GoldenResult(t, jnp.asarray(jnp.nan, g_lo.dtype), jnp.log(s.a / prep.scale), jnp.log(s.b / prep.scale),
                        jnp.asarray(False), at_upper, s.it.astype(jnp.int32))


SEARCHES = ("secant", "golden", "grid")


def rrls_core(A, b, C, V, W, gamma, lo, hi, z0=None, *, iterations: Optional[int] = 40, search: str = "secant",
              qp_maxiter=None, tol: float = 1e-12, G=None, h=None, soft=None, rho=None) -> RRLSSolution:
    """Jit/vmap-friendly robust regularised least squares (no input checks).

    Args:
        A: [p, n]; b: [p]; C: [p, m]; V: [n, n] PSD; W: [p, p] SPD; gamma >= 0;
        lo, hi: [n] bounds; z0: optional [n] QP warm start.
        iterations: for "golden", the golden-section iterations (static); for
            "secant", the iteration limit; for "grid", the rounds (8 candidates each).
        search: "secant" (default: safeguarded secant on the optimality condition
            dJ/dlambda = 0, a few QPs), "golden" (the paper's golden-section search
            on log(lambda - lambda_min)) or "grid" (parallel: 8 candidates per
            iteration, vmapped).
        tol: relative tolerance of the secant search (on psi and on the bracket).
        G, h: optional general rows ``G z <= h`` [mc, n], [mc] (e.g. robustly tightened
            state constraints): the lower-level QP is then solved by
            :func:`_constrained_qp` (exact in the hard case too).
        soft: optional static [mc] bool mask of soft rows (``G_i z - eps_i <= h_i``,
            eps >= 0, cost ``rho'eps``); rho: [n_soft] weights.

    Returns:
        :class:`RRLSSolution`.
    """
    if search not in SEARCHES:
        raise ValueError(f"`search` must be one of {SEARCHES}, got {search!r}")
    if G is None:
        return _rrls_core(A, b, C, V, W, gamma, lo, hi, z0, iterations=iterations, search=search,
                          qp_maxiter=qp_maxiter, tol=tol)
    # with general rows, a vmapped batch runs its lanes in sequence on CPU (each lane only its
    # own active-set iterations and its own branch: hard-case lanes skip the search); the
    # derivatives are those of the vectorised function (see lrmpc_jax.solvers.batching)
    soft_ = None if soft is None else np.asarray(soft, bool)
    z0 = jnp.zeros(A.shape[1], jnp.result_type(A)) if z0 is None else z0

    def lane_with(branch):
        def lane(A, b, C, V, W, gamma, lo, hi, z0, G, h, rho):
            return _rrls_core(A, b, C, V, W, gamma, lo, hi, z0, iterations=iterations, search=search,
                              qp_maxiter=qp_maxiter, tol=tol, G=G, h=h, soft=soft_, rho=rho, branch=branch)
        return lane

    # derivatives: by the select form (a cond with a batched predicate would put stop_gradient on
    # tangents when JAX batches the linearised rule, which reverse mode cannot transpose)
    return sequential_lanes(lane_with("cond"), diff_fun=lane_with("select"))(
        A, b, C, V, W, jnp.asarray(gamma), lo, hi, z0, G, h, rho)


def _rrls_core(A, b, C, V, W, gamma, lo, hi, z0=None, *, iterations, search, qp_maxiter, tol, G=None, h=None,
               soft=None, rho=None, branch: str = "cond") -> RRLSSolution:
    """:func:`rrls_core` for one problem (the vectorised implementation); ``branch="select"``: the
    hard-case / interior choice as a select of both branches instead of a ``lax.cond``."""
    if iterations is None:
        iterations = 12 if search == "grid" else 40
    n = A.shape[1]
    z0 = jnp.clip(jnp.zeros(n, A.dtype) if z0 is None else z0, lo, hi)
    prep = _prepare(A, b, C, V, W, gamma)
    if G is not None:
        prep = prep._replace(G=G, h=h, soft=None if soft is None else np.asarray(soft, bool), rho=rho)
        prep = prep._replace(cqp=_constrained_qp_data(prep, lo, hi))
    t_lo = jnp.log(HARD_CASE_EPS)
    tiny = jnp.finfo(A.dtype).tiny

    # Hard-case test at the lower end: by the envelope theorem
    # dJ/dlambda = gamma^2 - sum_i (q_i^T r)^2/(lambda - sigma_i)^2 = gamma^2 - |mu|^2/4,
    # and J is convex, so dJ/dlambda >= 0 at lambda_min^+ means lambda* = lambda_min^+.
    qp_lo, J_lo, lam_lo = _lower_level(prep, lo, hi, t_lo, z0, qp_maxiter)
    slope_lo = prep.gamma2 - 0.25 * _mu_sq(prep, qp_lo)
    degenerate = ~jnp.any(prep.keep)
    skip = (slope_lo >= 0.0) | degenerate
    z_lo = lax.stop_gradient(qp_lo.z)

    def edge():
        return GoldenResult(t_lo, lax.stop_gradient(J_lo), t_lo, t_lo, jnp.asarray(True), jnp.asarray(False),
                            jnp.asarray(0, jnp.int32))

    # the search only locates lambda* (its result enters below through stop_gradient only): it runs
    # on constants, so no tangent is carried through its loops (same values, same derivatives)
    sg = lax.stop_gradient
    prep_s = prep._replace(**{f: sg(getattr(prep, f)) for f in prep._fields if f != "soft"})
    if search == "secant":
        # rigorous upper end: J(lambda) >= lambda gamma^2 and J(lambda*) <= J(lambda_lo)
        g_lo = prep.scale * HARD_CASE_EPS
        lam_hi = lax.stop_gradient(J_lo) / jnp.maximum(prep.gamma2, tiny)
        g_hi = jnp.maximum((lam_hi - prep.sigma1) * (1.0 + 1e-9), 4.0 * g_lo)
        g_hi = jnp.where(jnp.isfinite(g_hi), g_hi, prep.scale * 1e300)
        m_lo = _mu_norm(prep, qp_lo)
        psi_lo = 1.0 / jnp.maximum(m_lo, tiny) - 0.5 / jnp.sqrt(jnp.maximum(prep.gamma2, tiny))
        sr = _secant_search(prep_s, sg(lo), sg(hi), lax.stop_gradient(g_lo), lax.stop_gradient(g_hi),
                            lax.stop_gradient(psi_lo), z_lo, skip, maxiter=iterations, qp_maxiter=qp_maxiter,
                            rtol=tol)
        res = GoldenResult(jnp.where(skip, t_lo, sr.x), jnp.asarray(jnp.nan), jnp.where(skip, t_lo, sr.lower),
                           jnp.where(skip, t_lo, sr.upper), skip, sr.at_upper & ~skip, sr.evaluations)
    else:
        lo_s, hi_s, z0_s = sg(lo), sg(hi), sg(z0)
        # rigorous upper bracket: J(lambda) >= lambda gamma^2  =>  lambda* <= J(lambda_0)/gamma^2
        _, J0, lam0 = _lower_level(prep_s, lo_s, hi_s, jnp.asarray(0.0), z0_s, qp_maxiter)
        lam_hi = J0 / jnp.maximum(prep_s.gamma2, tiny)
        t_hi = jnp.log(jnp.maximum((lam_hi - prep_s.sigma1) / prep_s.scale, 1.0)) + 1e-3
        t_hi = jnp.where(jnp.isfinite(t_hi), jnp.minimum(t_hi, 700.0), 700.0)

        def f(t):
            return _lower_level(prep_s, lo_s, hi_s, t, z0_s, qp_maxiter)[1]

        def search_fn():
            if search == "golden":
                # thread the QP solution through the search: neighbouring lambdas share
                # their active set, so each warm-started QP takes ~1 iteration
                def f_warm(t, z_prev):
                    qp, J, _ = _lower_level(prep_s, lo_s, hi_s, t, z_prev, qp_maxiter)
                    return J, lax.stop_gradient(qp.z)

                return golden_section(f_warm, t_lo, t_hi, iterations=iterations, f_lower=sg(J_lo), carry=z_lo)
            return grid_search(f, t_lo, t_hi, iterations=iterations)

        res = lax.cond(skip, edge, search_fn)
        res = res._replace(evaluations=res.evaluations + 1)  # J(lambda_0)

    res = keep(res)  # the search's result: stored for reverse mode (lrmpc_jax.solvers.remat)
    hard = res.at_lower | degenerate
    # Differentiable lambda*: the search's comparisons carry no derivative, so in the
    # interior case t* is refined by one Newton step on dJ/dt = 0 whose derivative is
    # the implicit-function-theorem one, dt*/dp = -(d J_t/dp) / J_tt (value unchanged
    # to first order, since J_t(t*) ~ 0). In the hard case t* = t_lo is a constant and
    # the QP at the lower end is the answer (both branches are differentiable).
    t_star = lax.stop_gradient(res.x)

    def interior():
        # under vmap this branch is a select evaluated for every lane: hard-case lanes skip their QPs
        def dJ_dt(t):
            qp_t, J_t, _ = _lower_level(prep, lo, hi, t, z_lo, qp_maxiter, ~hard)
            return (prep.gamma2 - 0.25 * _mu_sq(prep, qp_t)) * prep.scale * jnp.exp(t), (qp_t, J_t)

        # one QP at t*: its value, and (forward mode in t) its slope and the tangents of z and mu
        (d1, (qp_s, J_s)), (d2, (qp_dot, _)) = jax.jvp(dJ_dt, (t_star,), (jnp.ones_like(t_star),))
        d2 = lax.stop_gradient(d2)
        z_dot, mu_dot = (jnp.where(jnp.isfinite(v), v, 0.0) for v in (qp_dot.z, qp_dot.mu))
        newton = (~res.at_upper) & (d2 > 0) & jnp.isfinite(d1) & jnp.isfinite(d2)
        step = jnp.where(newton, d1 / jnp.where(newton, d2, 1.0), 0.0)
        # keep the Newton step only when it stays inside the final bracket (it then also
        # refines t* quadratically, which makes the closed loop smooth in the data)
        width = lax.stop_gradient(res.upper - res.lower)
        step = jnp.where(jnp.abs(lax.stop_gradient(step)) <= width + 1e-12, step, lax.stop_gradient(step) * 0.0)
        dt = -step  # t_use = t* - step; derivative: dt*/dp = -(dJ_t/dp) / J_tt
        # the QP at t_use to first order in the step (the active set of t* held; the step is at the
        # search's tolerance, so the second-order term is below rounding): no second QP solve
        qp = qp_s._replace(z=qp_s.z + z_dot * dt, mu=qp_s.mu + mu_dot * dt)
        return qp, J_s + d1 * dt, _widths(prep, t_star + dt)[1]

    def at_edge():
        return qp_lo, J_lo, lam_lo

    if branch == "cond":
        qp, J, lam = lax.cond(hard, at_edge, interior)
    else:  # both branches and a select (what vmap makes of the cond), see rrls_core
        qp, J, lam = jax.tree_util.tree_map(lambda a, b: jnp.where(hard, a, b), at_edge(), interior())
    lam = jnp.where(hard, prep.sigma1, lam)
    at_upper = res.at_upper & ~degenerate
    finite = jnp.all(jnp.isfinite(qp.z)) & jnp.isfinite(J)
    status = RES.select((~finite, RES.NONFINITE), (qp.status == RES.INFEASIBLE, RES.INFEASIBLE),
                        (~qp.converged, RES.QP_NOT_CONVERGED), (at_upper, RES.LINESEARCH_FAILED))
    converged = finite & qp.converged & ~at_upper
    n_eval = res.evaluations + 1 + jnp.where(hard, 0, 1)  # lower end; the QP at t* (Newton step and answer)
    return RRLSSolution(qp.z, lam, J, prep.sigma1, hard, at_upper, converged, n_eval.astype(jnp.int32),
                        qp.iterations, qp.kkt_error, status)


def _check_rrls_inputs(A, b, C, V, W, gamma, lo, hi):
    A = _checks.check_array("A", A, ndim=2)
    p, n = A.shape
    _checks.check_array("b", b, (p,))
    C = _checks.check_array("C", C, ndim=2)
    if C.shape[0] != p:
        raise ValueError(f"`C` must have {p} rows (like A), got shape {C.shape}")
    _checks.check_array("V", V, (n, n))
    _checks.check_array("W", W, (p, p))
    _checks.check_psd("V", V, strict=False)
    _checks.check_psd("W", W, strict=True)
    _checks.check_array("gamma", gamma, ())
    if float(gamma) < 0:
        raise ValueError(f"`gamma` must be >= 0, got {float(gamma)}")
    lo = _checks.check_array("lo", lo, (n,), finite=False)
    hi = _checks.check_array("hi", hi, (n,), finite=False)
    if np.isnan(lo).any() or np.isnan(hi).any():
        raise ValueError("`lo` and `hi` must not contain NaN")
    _checks.check_bounds("lo", lo, "hi", hi, strict=False)
    Vn = np.asarray(V)
    H = Vn + np.asarray(A).T @ np.asarray(W) @ np.asarray(A)
    if np.linalg.eigvalsh(0.5 * (H + H.T)).min() <= 1e-14 * max(1.0, np.abs(H).max()):
        raise ValueError("`V + A^T W A` must be positive definite (the problem must be strictly convex)")


_rrls_jit = jax.jit(rrls_core, static_argnames=("iterations", "search", "qp_maxiter"))


def rrls(A, b, C, V, W, gamma, lo, hi, *, iterations: int = 40, search: str = "secant", full_output: bool = False):
    """Exact box-constrained robust regularised least squares (paper (52)-(66)).

    ``min_{lo <= z <= hi} max_{||xi|| <= gamma} ||z||_V^2 + ||A z - b + C xi||_W^2``

    Args:
        A: [p, n]; b: [p]; C: [p, m]; V: [n, n] PSD; W: [p, p] SPD;
        gamma: ball radius (>= 0); lo, hi: [n] bounds with lo <= hi.
        iterations: golden-section iterations on log(lambda - lambda_min) for
            "golden"; the iteration limit for "secant"; rounds for "grid".
        search: "secant" (default), "golden" (the paper's) or "grid" (vmapped
            candidates); all three find the same lambda* (J is convex in lambda).
        full_output: return the :class:`RRLSSolution` (status, hard-case flag, ...).

    Returns:
        ``(z, lam, value)``, or the :class:`RRLSSolution` if ``full_output``.

    Raises:
        ValueError: wrong shapes, NaN/inf, gamma < 0, lo > hi, V not PSD, W not SPD.

    Examples:
        >>> import jax.numpy as jnp, lrmpc_jax as lj
        >>> z, lam, value = lj.rrls(jnp.eye(2), jnp.ones(2), jnp.eye(2), jnp.eye(2), jnp.eye(2),
        ...                         0.1, -jnp.ones(2), jnp.ones(2))
        >>> z.shape
        (2,)
    """
    if _checks.is_concrete(A, b, C, V, W, gamma, lo, hi):
        _check_rrls_inputs(A, b, C, V, W, gamma, lo, hi)
    f64 = lambda a: jnp.asarray(a, jnp.float64)
    sol = _rrls_jit(f64(A), f64(b), f64(C), f64(V), f64(W), f64(gamma), f64(lo), f64(hi),
                    iterations=iterations, search=search)
    return sol if full_output else (sol.z, sol.lam, sol.value)


@partial(jax.jit, static_argnames=("literal_pinv",))
def _lower_level_at(A, b, C, V, W, gamma, lo, hi, lam, literal_pinv):
    prep = _prepare(A, b, C, V, W, gamma)
    gap = lam - prep.sigma1
    t = jnp.log(jnp.maximum(gap, 0.0) / prep.scale)
    if literal_pinv:
        # (lambda I - M)^+ literally: directions with lambda - sigma_i ~ 0 are dropped
        d_raw = lam - prep.sigma
        drop = jnp.abs(d_raw) <= 1e-12 * prep.scale
        prep = prep._replace(keep=prep.keep & ~drop)
        t = jnp.where(gap <= 1e-12 * prep.scale, 0.0, t)  # widths of dropped rows are irrelevant
        d = jnp.where(prep.keep, 0.5 * d_raw, 1.0)
        qp = solve_box_qp_core(prep.P, prep.q, lo, hi, jnp.where(prep.keep[:, None], prep.R, 0.0),
                               jnp.where(prep.keep, prep.s, 0.0), d, None)
        z = qp.z
        obj = 0.5 * z @ prep.P @ z + prep.q @ z + 0.5 * jnp.sum((prep.R @ z - prep.s) * qp.mu * prep.keep)
        return z, obj + prep.const + lam * prep.gamma2
    qp, J, _ = _lower_level(prep, lo, hi, t, None, None)
    return qp.z, J


def rrls_lower_level(A, b, C, V, W, gamma, lo, hi, lam, *, literal_pinv: bool = False):
    """The lower level at a given lambda: ``(z(lambda), J(lambda))``.

    With ``literal_pinv=True`` the pseudo-inverse (lambda I - C^T W C)^+ is taken
    literally, so at lambda = lambda_min the top eigen-directions are dropped:
    this is the (non-robust) answer the hard case warns about.
    """
    if _checks.is_concrete(A, b, C, V, W, gamma, lo, hi):
        _check_rrls_inputs(A, b, C, V, W, gamma, lo, hi)
    f64 = lambda a: jnp.asarray(a, jnp.float64)
    return _lower_level_at(f64(A), f64(b), f64(C), f64(V), f64(W), f64(gamma), f64(lo), f64(hi), f64(lam),
                           literal_pinv)
