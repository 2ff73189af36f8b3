"""Min-max robust NMPC over parameter scenarios (paper (8)-(10), (80)).

    min_{u_min <= u <= u_max}  F(u) = max_{i = 1..n_s} Pi(x_k, u, theta_i),
    Pi(x, u, theta) = ||u - u_ref||_V^2 + ||Y(x, u, theta) - y_ref||_W^2

Scenario sets (SPEC section 3): ``"extremes"`` = [theta_real, theta_mirror], the
two growth-extreme corners the paper uses (its monotonicity argument);
``"vertices"`` = all 2^ntheta corners of the box [theta_nom -+ dtheta_max]; or
any user array [n_s, ntheta].

Method: a minimax SQP on the epigraph form (Han 1981; Zhou & Tits 1993)

    min_{u, t} t   s.t.  Pi_i(u) <= t,  u_min <= u <= u_max.

At the iterate u each iteration solves, for the step d, the QP

    min_{d, t} t + 1/2 d'H d   s.t.  f_i + g_i'd <= t  (i in the working scenarios),
                                     u_min - u <= d <= u_max - u,

with f_i = Pi_i(u), g_i = grad Pi_i(u) (Gauss-Newton: J_i = dY/du at theta_i)
and H = sum_i lambda_i 2 (V + J_i'W J_i), the Gauss-Newton Hessian of the
Lagrangian, lambda the scenario multipliers of the previous QP. Predictions and
Jacobians of all working scenarios come from ONE vmapped call
(:func:`lrmpc_jax.sensitivity.sample_jacobians` per scenario). The QP is solved
exactly by a small primal active-set method (:func:`minimax_qp`): its feasible
start (d = 0, t = max f) is known, the working set never loses its last scenario
row (that multiplier is 1), and each iteration is one dense (n + 1 + K) KKT
solve. We do not use ADMM (OSQP / ``jaxopt.BoxOSQP``) here: on these tiny QPs
ADMM needs hundreds of iterations for 1e-6 and polishing would rebuild this
active-set solve anyway; the tests check :func:`minimax_qp` against
``jaxopt.BoxOSQP``. The step is globalised by an Armijo backtracking line search
on the true max-function F over *all* scenarios, with the decrease
Delta = F(u) - max_i (f_i + g_i'd) >= 1/2 d'H d predicted by the QP.

Working scenarios: for large scenario sets (the 64 vertices) only the
``n_linearized`` scenarios of highest cost at u are linearised each iteration
(default ``min(n_s, Np + 3)``; a minimax solution has at most Np + 1 active
pieces generically). This is exact at convergence: the other scenarios have a
cost below the worst case, so their multipliers are zero, and the line search
always evaluates every scenario, so F decreases monotonically.

Stopping: the step is below ``tol`` (relative) or the predicted decrease is at
the rounding level of F (about 1e-13 (1 + F + sqrt(F tr W) max|Y|): the RK4
outputs carry ~1e-14 relative error; below that the line search cannot resolve
a decrease). Warm start (Remark 3 of the paper): from a previous
solution, the shifted optimum and its scenario multipliers (for the first
Hessian); see :mod:`lrmpc_jax.controllers.base`.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import _checks
from .. import _results as RES
from ..integrate import predict
from ..problem import Problem, theta_mirror, theta_real
from ..sensitivity import chain_sensitivities, sample_jacobians
from .base import ControllerMixin, fallback, warm_u

#: relative tie tolerance defining ``active_set`` (scenarios at the worst-case cost).
ACTIVE_RTOL = 1e-7


class RNMPCSolution(NamedTuple):
    """Solution of :class:`RNMPC`.

    Attributes:
        u: [Np] optimal input sequence, inside [u_min, u_max].
        converged: bool, the SQP stopped on its tolerance (QPs and line search fine).
        value: worst-case cost F(u) = max_i Pi(x, u, theta_i).
        costs: [n_s] cost Pi(x, u, theta_i) of every scenario at ``u``.
        active: int32 index of the worst scenario (argmax of ``costs``).
        active_set: [n_s] bool, scenarios whose cost is within ``ACTIVE_RTOL``
            (relative) of the worst case.
        multipliers: [n_s] scenario multipliers (>= 0, sum 1) of the last QP.
        iterations: SQP iterations.
        qp_iterations: total active-set iterations of the QPs.
        kkt_error: last predicted decrease of the max-function (0 at a KKT point).
        status: int32 code of :mod:`lrmpc_jax._results`.
        fallback: the safe input clip(u_ref) was applied (non-finite solve).
    """

    u: jax.Array
    converged: jax.Array
    value: jax.Array
    costs: jax.Array
    active: jax.Array
    active_set: jax.Array
    multipliers: jax.Array
    iterations: jax.Array
    qp_iterations: jax.Array
    kkt_error: jax.Array
    status: jax.Array
    fallback: jax.Array


# ----------------------------------------------------------------------------- scenario sets


def scenario_set(prob: Problem, scenarios="extremes"):
    """The scenario array [n_s, ntheta] for a name or a user array.

    ``"extremes"``: [theta_real, theta_mirror]; ``"vertices"``: the 2^ntheta box
    corners theta_nom + s * dtheta_max, s in {-1, +1}^ntheta (row order of
    ``itertools.product((-1, 1), repeat=ntheta)``); an array: validated and returned.

    Raises:
        ValueError: unknown name, wrong shape, empty or non-finite array.
    """
    nth = prob.model.ntheta
    if isinstance(scenarios, str):
        if scenarios == "extremes":
            return jnp.stack([theta_real(prob), theta_mirror(prob)])
        if scenarios == "vertices":
            if nth > 12:
                raise ValueError(f"`scenarios='vertices'` would give 2^{nth} scenarios; pass an array instead")
            signs = np.array(list(itertools.product((-1.0, 1.0), repeat=nth)))
            return prob.theta_nom[None, :] + jnp.asarray(signs) * prob.dtheta_max[None, :]
        raise ValueError(f"`scenarios` must be 'extremes', 'vertices' or an array (n_s, {nth}), got {scenarios!r}")
    if _checks.is_concrete(scenarios):
        a = _checks.check_array("scenarios", scenarios, ndim=2)
        if a.shape[1] != nth or a.shape[0] < 1:
            raise ValueError(f"`scenarios` must have shape (n_s, {nth}) with n_s >= 1, got {a.shape}")
        return jnp.asarray(a, jnp.float64)
    return scenarios


# ----------------------------------------------------------------------------- the epigraph QP


class MinimaxQPSolution(NamedTuple):
    """Result of :func:`minimax_qp`.

    Attributes:
        d: [n] step; t: model value max_i (f_i + g_i'd) at the solution;
        lam: [K] scenario multipliers (>= 0, sum 1); free: [n] bool (strictly
        inside the box); at_hi: [n] bool (fixed at the upper bound);
        iterations; converged (KKT met within ``maxiter``).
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
        to_lo = jnp.where(st.free & (pd < 0), (lo - st.d) / jnp.where(pd < 0, pd, -1.0), jnp.inf)
        to_hi = jnp.where(st.free & (pd > 0), (hi - st.d) / jnp.where(pd > 0, pd, 1.0), jnp.inf)
        rb = jnp.maximum(jnp.minimum(to_lo, to_hi), 0.0)
        jb = jnp.argmin(rb)
        # blocking scenario rows (not in S): c_i + alpha a_i'p <= 0
        ap = G @ pd - pt
        c = f + G @ st.d - st.t
        pnorm = jnp.max(jnp.abs(pd)) + jnp.abs(pt)
        gnorm = jnp.max(jnp.abs(G), axis=1) + 1.0
        moving = (~st.S) & (ap > 1e-13 * gnorm * pnorm)
        rs = jnp.where(moving, jnp.maximum(-c, 0.0) / jnp.where(moving, ap, 1.0), jnp.inf)
        js = jnp.argmin(rs)
        alpha = jnp.minimum(rb[jb], rs[js])
        blocked = alpha < 1.0
        by_bound = rb[jb] <= rs[js]
        a = jnp.clip(alpha, 0.0, 1.0)
        d_b = st.d + a * pd
        t_b = st.t + a * pt
        bound_val = jnp.where(to_lo[jb] <= to_hi[jb], lo[jb], hi[jb])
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


# ----------------------------------------------------------------------------- controller


def _scenario_costs(prob, x, u, u_ref, y_ref, w, thetas):
    """[n_s] costs Pi(x, u, theta_i), one vmapped prediction."""
    e = u - u_ref
    R = jax.vmap(lambda th: predict(prob, x, u, th, w))(thetas) - y_ref
    return e @ prob.V @ e + jnp.einsum("si,ij,sj->s", R, prob.W, R)


@dataclasses.dataclass(frozen=True)
class RNMPC(ControllerMixin):
    """Min-max robust NMPC over a parameter scenario set (paper (8)-(10), (80)).

    Args:
        prob: the :class:`~lrmpc_jax.problem.Problem`.
        scenarios: ``"extremes"`` (default, [theta_real, theta_mirror]),
            ``"vertices"`` (all 2^ntheta box corners) or an array [n_s, ntheta].
            Stored as the resolved array (a pytree leaf).
        maxiter: SQP iteration limit.
        tol: relative tolerance on the SQP step.
        n_linearized: scenarios linearised per iteration, those of highest cost
            (default ``min(n_s, Np + 3)``; see the module docstring).
        ls_maxiter: backtracking halvings of the line search.

    Raises:
        ValueError: unknown scenario name, wrong shape or non-finite scenario
            array, or bad options.

    Examples:
        >>> import lrmpc_jax as lj, jax.numpy as jnp
        >>> prob = lj.paper_problem()
        >>> sol = lj.RNMPC(prob).solve(prob.x0, jnp.full(5, 0.71), jnp.full(5, 25.0))
        >>> bool(sol.converged), sol.u.shape, sol.costs.shape
        (True, (5,), (2,))
    """

    prob: Problem
    scenarios: Any = "extremes"
    maxiter: int = 30
    tol: float = 1e-10
    n_linearized: Optional[int] = None
    ls_maxiter: int = 30

    def __post_init__(self):
        # Runs again whenever JAX unflattens the pytree (with arrays, tracers or
        # placeholders): only strings and concrete array-likes are resolved/checked.
        sc = self.scenarios
        if isinstance(sc, (str, list, tuple, np.ndarray, jax.Array)) and not isinstance(sc, jax.core.Tracer):
            if not isinstance(self.prob, Problem):
                raise ValueError(f"`prob` must be a lrmpc_jax Problem, got {type(self.prob).__name__}")
            object.__setattr__(self, "scenarios", scenario_set(self.prob, sc))
        for name in ("maxiter", "ls_maxiter"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"`{name}` must be an integer >= 1, got {v!r}")
        if not isinstance(self.tol, (int, float)) or not self.tol > 0:
            raise ValueError(f"`tol` must be a positive number, got {self.tol!r}")
        k = self.n_linearized
        if k is not None and (not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 1):
            raise ValueError(f"`n_linearized` must be None or an integer >= 1, got {k!r}")

    @property
    def n_scenarios(self) -> int:
        return int(np.shape(self.scenarios)[0])

    def _n_lin(self) -> int:
        n_s = self.n_scenarios
        k = self.n_linearized
        return min(n_s, self.prob.Np + 3) if k is None else min(n_s, int(k))

    def solve_core(self, x, u_ref, y_ref, w=None, warm=None):
        prob = self.prob
        V, W = prob.V, prob.W
        Np = prob.Np
        lo, hi = prob.u_min, prob.u_max
        thetas = jnp.asarray(self.scenarios, jnp.float64)
        n_s = thetas.shape[0]
        K = self._n_lin()
        dtype = thetas.dtype

        def costs_at(u):
            return _scenario_costs(prob, x, u, u_ref, y_ref, w, thetas)

        def models(u, idx):
            def one(th):
                Y, xs, A, B, T = sample_jacobians(prob, x, u, w, th, wrt_theta=False)
                J, _ = chain_sensitivities(prob, xs, A, B, T)
                return Y, J

            Y, J = jax.vmap(one)(thetas[idx])  # [K, Np], [K, Np, Np]
            e = u - u_ref
            R = Y - y_ref
            WR = R @ W  # W symmetric
            f = e @ V @ e + jnp.sum(WR * R, axis=1)
            g = 2.0 * (V @ e + jnp.einsum("kij,ki->kj", J, WR))
            Hs = 2.0 * (V + jnp.einsum("kij,il,klm->kjm", J, W, J))
            # rounding level of the costs: the outputs carry ~1e-14 relative error
            # after Np * n_sub RK4 steps, which enters Pi through 2 r'W dY
            fmax = jnp.max(jnp.abs(f))
            noise = 1e-13 * (1.0 + fmax + jnp.sqrt(fmax * jnp.trace(W)) * jnp.max(jnp.abs(Y)))
            return f, g, Hs, noise

        class S(NamedTuple):
            u: jax.Array
            F: jax.Array
            costs: jax.Array
            lam: jax.Array
            it: jax.Array
            qp_it: jax.Array
            dec: jax.Array
            done: jax.Array
            success: jax.Array
            qp_ok: jax.Array

        def body(s):
            if K == n_s:
                idx = jnp.arange(n_s)
            else:
                idx = lax.top_k(s.costs, K)[1]
            f, g, Hs, noise = models(s.u, idx)
            lamK = s.lam[idx]
            tot = jnp.sum(lamK)
            lamK = jnp.where(tot > 0.5, lamK / jnp.where(tot > 0, tot, 1.0),
                             (jnp.arange(K) == jnp.argmax(f)).astype(dtype))
            H = jnp.einsum("k,kij->ij", lamK, Hs)
            H = 0.5 * (H + H.T) + 1e-12 * jnp.trace(H) / Np * jnp.eye(Np, dtype=dtype)
            Fm = jnp.max(f)
            qp = minimax_qp(H, f - Fm, g, lo - s.u, hi - s.u)
            d = qp.d
            dec = jnp.maximum(-qp.t, 0.0)  # predicted decrease of the max-function model
            # snap bound-fixed entries exactly onto the bounds on a full step
            u_full = jnp.where(qp.free, s.u + d, jnp.where(qp.at_hi, hi, lo))

            def trial(alpha):
                return jnp.where(alpha >= 1.0, u_full, jnp.clip(s.u + alpha * d, lo, hi))

            # Below the rounding level of the costs the Armijo test cannot decide
            # (it would backtrack on noise; under vmap one such lane would make the
            # whole batch run every halving): the full step is tried once, and the
            # iteration stops on ``tiny`` below.
            resolvable = dec > noise

            def ls_cond(a):
                alpha, _, c = a
                armijo = jnp.max(c) <= s.F - 1e-4 * alpha * dec + 1e-15 * jnp.abs(s.F)
                return resolvable & (~armijo) & (alpha > 2.0 ** -self.ls_maxiter)

            def ls_body(a):
                alpha = 0.5 * a[0]
                u_t = trial(alpha)
                return alpha, u_t, costs_at(u_t)

            c1 = costs_at(u_full)
            alpha, u_t, c_t = lax.while_loop(ls_cond, ls_body, (jnp.asarray(1.0, dtype), u_full, c1))
            F_t = jnp.max(c_t)
            accept = (F_t <= s.F + 1e-15 * jnp.abs(s.F)) & jnp.all(jnp.isfinite(c_t))
            qp_ok = qp.converged & jnp.all(jnp.isfinite(d)) & jnp.isfinite(qp.t)
            # an unconverged QP still returns a feasible descent step (the active-set
            # iterates are feasible and decrease the QP objective): take it, but
            # only a converged QP can certify optimality
            small = qp_ok & (jnp.max(jnp.abs(d)) <= self.tol * (1.0 + jnp.max(jnp.abs(s.u))))
            tiny = qp_ok & (dec <= noise)
            lam_full = jnp.zeros(n_s, dtype).at[idx].set(qp.lam)
            success = small | tiny
            return S(jnp.where(accept, u_t, s.u), jnp.where(accept, F_t, s.F), jnp.where(accept, c_t, s.costs),
                     jnp.where(qp_ok, lam_full, s.lam), s.it + 1, s.qp_it + qp.iterations,
                     jnp.where(jnp.isfinite(dec), dec, jnp.inf), success | ~accept, success, qp_ok)

        u0 = warm_u(warm, u_ref, lo, hi)
        c0 = costs_at(u0)
        lam_w = getattr(warm, "multipliers", None)
        lam_max = (jnp.arange(n_s) == jnp.argmax(c0)).astype(dtype)
        if lam_w is not None and jnp.shape(lam_w) == (n_s,):
            lam0 = jnp.where(jnp.isfinite(lam_w) & (lam_w >= 0), lam_w, 0.0)
            # an all-zero warm start (e.g. the simulator's first sample) carries no information
            lam0 = jnp.where(jnp.sum(lam0) > 0, lam0, lam_max)
        else:
            lam0 = lam_max
        zero = jnp.asarray(0, jnp.int32)
        s0 = S(u0, jnp.max(c0), c0, lam0, zero, zero, jnp.asarray(jnp.inf, dtype), jnp.asarray(False),
               jnp.asarray(False), jnp.asarray(True))
        s0 = s0._replace(done=~jnp.all(jnp.isfinite(c0)))
        s = lax.while_loop(lambda s: (~s.done) & (s.it < self.maxiter), body, s0)

        ok = jnp.all(jnp.isfinite(s.u)) & jnp.all(jnp.isfinite(s.costs))
        u = fallback(ok, s.u, u_ref, lo, hi)
        status = jnp.where(~ok, RES.NONFINITE,
                           jnp.where(s.success, RES.SUCCESSFUL,
                                     jnp.where(~s.done, RES.MAX_STEPS_REACHED,
                                               jnp.where(~s.qp_ok, RES.QP_NOT_CONVERGED, RES.LINESEARCH_FAILED))))
        F = s.F
        active_set = s.costs >= F - ACTIVE_RTOL * (1.0 + jnp.abs(F))
        return RNMPCSolution(u, ok & s.success, F, s.costs, jnp.argmax(s.costs).astype(jnp.int32), active_set,
                             s.lam, s.it, s.qp_it, s.dec, status.astype(jnp.int32), ~ok)


jax.tree_util.register_dataclass(RNMPC, data_fields=["prob", "scenarios"],
                                 meta_fields=["maxiter", "tol", "n_linearized", "ls_maxiter"])
