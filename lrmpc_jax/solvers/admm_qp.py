"""OSQP-style ADMM for the dense QP of :mod:`lrmpc_jax.solvers.ineq_qp`, jitted and vmappable.

Solves the same problem::

    min_x  1/2 x^T P x + q^T x    s.t.   lo <= x <= hi,   A x <= b

written as in OSQP (Stellato, Banjac, Goulart, Bemporad & Boyd 2020, "OSQP: an
operator splitting solver for quadratic programs", Math. Prog. Comp. 12) with
one constraint matrix and two-sided bounds::

    l <= C x <= u,    C = [A; I],   l = [-inf; lo],   u = [b; hi].

Iteration (scaled problem, relaxation alpha, step sizes sigma and rho_i; rho_i
is ``1e3 rho`` on equality rows l_i = u_i and ``1e-6`` on free rows)::

    (P + sigma I + C^T diag(rho) C) xt = sigma x - q + C^T (rho z - y)   (inverse formed once)
    zt = C xt
    x  <- alpha xt + (1 - alpha) x
    zr  = alpha zt + (1 - alpha) z
    z  <- clip(zr + y / rho, l, u)
    y  <- y + rho (zr - z)

with OSQP's safeguards:

- Ruiz equilibration of [[P, C^T], [C, 0]] and cost scaling (``scaling`` passes);
- termination on the unscaled residuals ``|Cx - z|_inf <= eps_abs + eps_rel max(|Cx|, |z|)``
  and ``|Px + q + C^T y|_inf <= eps_abs + eps_rel max(|Px|, |C^T y|, |q|)``, checked
  every ``check_every`` iterations (the loop is a ``lax.while_loop`` over blocks of
  ``check_every`` iterations);
- primal infeasibility certificate on dy = y_k - y_{k-1} (projected on the polar of the
  recession cone of [l, u]): ``|C^T dy|_inf <= eps_pinf |dy|_inf`` and
  ``u^T max(dy, 0) + l^T min(dy, 0) < -eps_pinf |dy|_inf`` -> status INFEASIBLE
  (P is positive definite, so the problem is never dual infeasible);
- adaptive rho (at each check: rho <- rho sqrt((r_prim / max_prim) / (r_dual / max_dual)),
  refactored when it changes by more than 5x);
- polishing: on the active set guessed from (z, y) (lower: ``z_i - l_i < -y_i``, upper:
  ``u_i - z_i < y_i``) the equality-constrained QP is solved with the regularised
  quasi-definite KKT system (delta = 1e-7) and iterative refinement; the polished
  point is kept when its KKT residual is smaller.

Results are :class:`~lrmpc_jax.solvers.ineq_qp.IneqQPSolution` (status SUCCESSFUL when
the residual tolerance was met, MAX_STEPS_REACHED otherwise, INFEASIBLE, NONFINITE).
Unlike :func:`~lrmpc_jax.solvers.ineq_qp.solve_qp` the result is not meant to be
differentiated (reverse mode through the ``while_loop`` is unsupported; use the
exact solver for derivatives). Under ``jax.vmap`` on CPU the lanes run one after
the other, each to its own iteration count (see ``sequential_vmap``).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.scipy.linalg import cho_factor, cho_solve

from .. import _checks
from .. import _results as R_
from .ineq_qp import IneqQPSolution, _as_f64, kkt_residual, sequential_vmap, validate_qp

_MIN_SCALE, _MAX_SCALE = 1e-4, 1e4
_RHO_MIN, _RHO_MAX = 1e-6, 1e6
_RHO_EQ = 1e3


def _ninf(v, axis=None):
    return jnp.max(jnp.abs(v), axis=axis, initial=0.0)


def _ruiz(P, q, C, l, u, iters):
    """Ruiz equilibration of [[P, C^T], [C, 0]] plus cost scaling (OSQP, section 5.1)."""
    n = P.shape[0]
    D = jnp.ones(n, P.dtype)
    E = jnp.ones(C.shape[0], P.dtype)
    c = jnp.asarray(1.0, P.dtype)

    def one_pass(_, carry):
        Ps, qs, Cs, D, E, c = carry
        dcol = jnp.maximum(_ninf(Ps, 0), _ninf(Cs, 0))
        ecol = _ninf(Cs, 1)
        dt = jnp.where(dcol > 0, 1.0 / jnp.sqrt(jnp.clip(dcol, _MIN_SCALE, _MAX_SCALE)), 1.0)
        et = jnp.where(ecol > 0, 1.0 / jnp.sqrt(jnp.clip(ecol, _MIN_SCALE, _MAX_SCALE)), 1.0)
        Ps = dt[:, None] * Ps * dt[None, :]
        qs = dt * qs
        Cs = et[:, None] * Cs * dt[None, :]
        ct = 1.0 / jnp.clip(jnp.maximum(jnp.mean(_ninf(Ps, 0)), _ninf(qs)), _MIN_SCALE, _MAX_SCALE)
        return ct * Ps, ct * qs, Cs, D * dt, E * et, c * ct

    Ps, qs, Cs, D, E, c = lax.fori_loop(0, iters, one_pass, (P, q, C, D, E, c))
    return Ps, qs, Cs, E * l, E * u, D, E, c


class _State(NamedTuple):
    x: jax.Array
    z: jax.Array
    y: jax.Array
    rho: jax.Array
    kinv: jax.Array  # inverse of P + sigma I + C^T diag(rho) C
    it: jax.Array
    converged: jax.Array
    infeasible: jax.Array


def _polish(P, q, C, l, u, x, z, y, delta=1e-7, refine=5):
    """Equality-constrained QP on the active set guessed from (z, y); regularised KKT + refinement."""
    lo_act = (z - l < -y) & jnp.isfinite(l)
    hi_act = (u - z < y) & jnp.isfinite(u)
    act = lo_act | hi_act
    v = jnp.where(lo_act, jnp.where(jnp.isfinite(l), l, 0.0), jnp.where(hi_act, jnp.where(jnp.isfinite(u), u, 0.0), 0.0))
    Ca = jnp.where(act[:, None], C, 0.0)
    n = P.shape[0]
    Kd = cho_factor(P + delta * jnp.eye(n, dtype=P.dtype) + Ca.T @ Ca / delta, lower=True)

    def solve_reg(r1, r2):  # [[P + dI, Ca^T], [Ca, -dI]] [dx; dy] = [r1; r2]   (dy = 0 off the active set)
        dx = cho_solve(Kd, r1 + Ca.T @ r2 / delta)
        return dx, jnp.where(act, (Ca @ dx - r2) / delta, 0.0)

    def refine_step(_, xy):  # iterative refinement on the exact (unregularised) KKT system
        xp, yp = xy
        dx, dy = solve_reg(-q - P @ xp - Ca.T @ yp, jnp.where(act, v - Ca @ xp, 0.0))
        return xp + dx, yp + dy

    xp, yp = lax.fori_loop(0, refine, refine_step, solve_reg(-q, v))
    return xp, yp, lo_act, hi_act


def solve_qp_admm_core(P, q, A, b, lo, hi, x0=None, y0=None, *, rho: float = 0.1, sigma: float = 1e-6,
                       alpha: float = 1.6, eps_abs: float = 1e-6, eps_rel: float = 1e-6, eps_pinf: float = 1e-7,
                       maxiter: int = 4000, check_every: int = 25, adaptive_rho: bool = True, polish: bool = True,
                       scaling: int = 10, batch_mode: str = "auto"):
    """Jit/vmap-friendly :func:`solve_qp_admm` (no input checks); see the module docstring.

    ``x0`` [n] and ``y0`` [m + n] (multipliers of the rows [A; I], OSQP sign convention:
    > 0 on upper, < 0 on lower bounds) warm-start the iteration (default: zeros).
    ``batch_mode``: how ``jax.vmap`` batches the solver, see
    :func:`lrmpc_jax.solvers.ineq_qp.sequential_vmap` (default: lanes in sequence on CPU,
    so that each lane stops at its own iteration count).
    """
    n, m = P.shape[0], A.shape[0]
    x0 = jnp.zeros(n, P.dtype) if x0 is None else x0
    y0 = jnp.zeros(m + n, P.dtype) if y0 is None else y0
    impl = partial(_admm, rho=rho, sigma=sigma, alpha=alpha, eps_abs=eps_abs, eps_rel=eps_rel, eps_pinf=eps_pinf,
                   maxiter=maxiter, check_every=check_every, adaptive_rho=adaptive_rho, polish=polish, scaling=scaling)
    return sequential_vmap(impl, batch_mode)(P, q, A, b, lo, hi, x0, y0)


def _admm(P, q, A, b, lo, hi, x0, y0, *, rho, sigma, alpha, eps_abs, eps_rel, eps_pinf, maxiter, check_every,
          adaptive_rho, polish, scaling):
    n = P.shape[0]
    m = A.shape[0]
    dtype = P.dtype
    eye = jnp.eye(n, dtype=dtype)
    C0 = jnp.concatenate([A, eye], axis=0)
    l0 = jnp.concatenate([jnp.full(m, -jnp.inf, dtype), lo])
    u0 = jnp.concatenate([b, hi])
    Ps, qs, C, l, u, D, E, c = _ruiz(P, q, C0, l0, u0, scaling)
    lfin, ufin = jnp.isfinite(l), jnp.isfinite(u)
    eq = lfin & ufin & (u - l <= 1e-4 * jnp.maximum(1.0, jnp.abs(u)))
    free = ~lfin & ~ufin

    def rho_vec(r):
        return jnp.where(free, _RHO_MIN, jnp.where(eq, _RHO_EQ * r, r))

    def factor(r):  # the inverse of the (SPD, well-conditioned) ADMM matrix: one matvec per iteration
        rv = rho_vec(r)
        L = jnp.linalg.cholesky(Ps + sigma * eye + C.T @ (rv[:, None] * C))
        return cho_solve((L, True), eye)

    Dinv, Einv = 1.0 / D, 1.0 / E

    def residuals(x, z, y):
        Cx, Px, Cty = C @ x, Ps @ x, C.T @ y
        r_prim = _ninf(Einv * (Cx - z))
        r_dual = _ninf(Dinv * (Px + qs + Cty)) / c
        max_prim = jnp.maximum(_ninf(Einv * Cx), _ninf(Einv * z))
        max_dual = jnp.maximum(jnp.maximum(_ninf(Dinv * Px), _ninf(Dinv * Cty)), _ninf(Dinv * qs)) / c
        return r_prim, r_dual, max_prim, max_dual

    def admm_step(carry, _):
        x, z, y, rv, Kinv = carry
        xt = Kinv @ (sigma * x - qs + C.T @ (rv * z - y))
        zt = C @ xt
        x = alpha * xt + (1.0 - alpha) * x
        zr = alpha * zt + (1.0 - alpha) * z
        z_new = jnp.clip(zr + y / rv, l, u)
        y_new = y + rv * (zr - z_new)
        return (x, z_new, y_new, rv, Kinv), None

    def cond(st):
        return (~st.converged) & (~st.infeasible) & (st.it < maxiter)

    def body(st):
        rv = rho_vec(st.rho)
        (x, z, y_prev, _, _), _ = lax.scan(admm_step, (st.x, st.z, st.y, rv, st.kinv), None, length=check_every - 1)
        (x, z, y, _, _), _ = admm_step((x, z, y_prev, rv, st.kinv), None)
        r_prim, r_dual, max_prim, max_dual = residuals(x, z, y)
        converged = (r_prim <= eps_abs + eps_rel * max_prim) & (r_dual <= eps_abs + eps_rel * max_dual)
        # primal infeasibility certificate (dy projected on the polar of the recession cone of [l, u])
        dy = y - y_prev
        dy = jnp.where(ufin, jnp.where(lfin, dy, jnp.maximum(dy, 0.0)), jnp.where(lfin, jnp.minimum(dy, 0.0), 0.0))
        ndy = _ninf(E * dy)
        support = jnp.sum(jnp.where(dy > 0, jnp.where(ufin, u, 0.0) * dy, jnp.where(lfin, l, 0.0) * dy))
        infeasible = (ndy > 0) & (_ninf(Dinv * (C.T @ dy)) <= eps_pinf * ndy) & (support < -eps_pinf * ndy)
        infeasible = infeasible & ~converged
        rho, kinv = st.rho, st.kinv
        if adaptive_rho:
            ratio = jnp.sqrt((r_prim / (max_prim + 1e-30)) / (r_dual / (max_dual + 1e-30) + 1e-30))
            rho_new = jnp.clip(st.rho * ratio, _RHO_MIN, _RHO_MAX)
            rho_new = jnp.where(jnp.isfinite(rho_new), rho_new, st.rho)
            change = (rho_new > 5.0 * st.rho) | (rho_new < 0.2 * st.rho)
            rho = jnp.where(change, rho_new, st.rho)
            kinv = lax.cond(change, factor, lambda _: st.kinv, rho)
        return _State(x, z, y, rho, kinv, st.it + check_every, converged, infeasible)

    rho0 = jnp.asarray(rho, dtype)
    xs0 = Dinv * x0
    ys0 = c * Einv * y0
    zs0 = jnp.clip(C @ xs0, l, u)
    i32 = jnp.int32
    st0 = _State(xs0, zs0, ys0, rho0, factor(rho0), jnp.asarray(0, i32), jnp.asarray(False), jnp.asarray(False))
    st = lax.while_loop(cond, body, st0)

    # unscale: x = D xs, y = E ys / c
    x = D * st.x
    y = E * st.y / c
    z_rows = Einv * st.z
    lo_act = (z_rows - l0 < -y) & jnp.isfinite(l0)
    hi_act = (u0 - z_rows < y) & jnp.isfinite(u0)

    def split(x, y):
        yA = jnp.maximum(y[:m], 0.0)
        yb = y[m:]
        return jnp.clip(x, lo, hi), yA, jnp.maximum(-yb, 0.0), jnp.maximum(yb, 0.0)

    z_out, yA, ylo, yhi = split(x, y)
    kkt = kkt_residual(P, q, A, b, lo, hi, z_out, yA, ylo, yhi)
    if polish:
        xp, yp, plo, phi = _polish(Ps, qs, C, l, u, st.x, st.z, st.y)
        zp, yAp, ylop, yhip = split(D * xp, E * yp / c)
        kkt_p = kkt_residual(P, q, A, b, lo, hi, zp, yAp, ylop, yhip)
        use = jnp.isfinite(kkt_p) & (kkt_p < kkt) & ~st.infeasible
        z_out, yA, ylo, yhi, kkt = (jnp.where(use, a1, a0) for a1, a0 in
                                    ((zp, z_out), (yAp, yA), (ylop, ylo), (yhip, yhi), (kkt_p, kkt)))
        lo_act = jnp.where(use, plo, lo_act)
        hi_act = jnp.where(use, phi, hi_act)
    finite = jnp.all(jnp.isfinite(z_out)) & jnp.all(jnp.isfinite(yA)) & jnp.all(jnp.isfinite(ylo - yhi))
    z_safe = jnp.clip(jnp.zeros(n, dtype), lo, hi)
    z_out = jnp.where(finite, z_out, z_safe)
    converged = st.converged & finite
    status = R_.select((~finite, R_.NONFINITE), (st.infeasible, R_.INFEASIBLE), (~st.converged, R_.MAX_STEPS_REACHED))
    return IneqQPSolution(z_out, yA, ylo, yhi, hi_act[:m], lo_act[m:], hi_act[m:], st.it, converged,
                          st.infeasible, kkt, status)


_STATIC = ("rho", "sigma", "alpha", "eps_abs", "eps_rel", "eps_pinf", "maxiter", "check_every", "adaptive_rho",
           "polish", "scaling", "batch_mode")
_solve_admm_jit = jax.jit(solve_qp_admm_core, static_argnames=_STATIC)


def solve_qp_admm(P, q, A=None, b=None, lo=None, hi=None, x0=None, y0=None, *, rho: float = 0.1,
                  sigma: float = 1e-6, alpha: float = 1.6, eps_abs: float = 1e-6, eps_rel: float = 1e-6,
                  eps_pinf: float = 1e-7, maxiter: int = 4000, check_every: int = 25, adaptive_rho: bool = True,
                  polish: bool = True, scaling: int = 10) -> IneqQPSolution:
    """Solve ``min 1/2 x'Px + q'x  s.t.  lo <= x <= hi, A x <= b`` with OSQP-style ADMM.

    Args:
        P, q, A, b, lo, hi: as :func:`lrmpc_jax.solvers.ineq_qp.solve_qp`.
        x0: optional [n] primal warm start; y0: optional [m + n] multipliers of [A; I]
            (> 0 upper, < 0 lower).
        rho, sigma, alpha: ADMM step sizes and relaxation (OSQP defaults except
            ``eps``: 1e-6 here).
        eps_abs, eps_rel: residual tolerances; eps_pinf: infeasibility certificate tolerance.
        maxiter: iteration limit (rounded up to a multiple of ``check_every``).
        check_every: iterations between termination / infeasibility / rho checks.
        adaptive_rho: OSQP's rho update at each check.
        polish: solve the equality-constrained QP on the detected active set at the end.
        scaling: Ruiz equilibration passes (0: none).

    Returns:
        :class:`~lrmpc_jax.solvers.ineq_qp.IneqQPSolution`; ``iterations`` counts ADMM iterations.
    """
    if _checks.is_concrete(P, q, A, b, lo, hi, x0, y0):
        P, q, A, b, lo, hi = validate_qp(P, q, A, b, lo, hi)
        n, m = P.shape[0], A.shape[0]
        if x0 is not None:
            x0 = _checks.check_array("x0", x0, (n,))
        if y0 is not None:
            y0 = _checks.check_array("y0", y0, (m + n,))
        for name, val in (("rho", rho), ("sigma", sigma), ("eps_abs", eps_abs), ("eps_rel", eps_rel)):
            if not val > 0:
                raise ValueError(f"`{name}` must be > 0, got {val}")
        if not 0 < alpha < 2:
            raise ValueError(f"`alpha` must be in (0, 2), got {alpha}")
        if int(check_every) < 1:
            raise ValueError(f"`check_every` must be >= 1, got {check_every}")
    P, q, A, b, lo, hi = _as_f64(P, q, A, b, lo, hi)
    n, m = P.shape[0], A.shape[0]
    # zeros = the cold start: one compiled program for warm and cold starts
    x0 = jnp.zeros(n) if x0 is None else jnp.asarray(x0, jnp.float64)
    y0 = jnp.zeros(m + n) if y0 is None else jnp.asarray(y0, jnp.float64)
    return _solve_admm_jit(P, q, A, b, lo, hi, x0, y0, rho=rho, sigma=sigma, alpha=alpha,
                           eps_abs=eps_abs, eps_rel=eps_rel, eps_pinf=eps_pinf, maxiter=maxiter,
                           check_every=check_every, adaptive_rho=adaptive_rho, polish=polish, scaling=scaling)


__all__ = ["solve_qp_admm", "solve_qp_admm_core", "IneqQPSolution"]
