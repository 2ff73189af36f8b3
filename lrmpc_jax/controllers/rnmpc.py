"""Min-max robust NMPC over parameter scenarios (paper (8)-(10), (80)).

    min_{u_min <= u <= u_max}  F(u) = max_{i = 1..n_s} Pi(x_k, u, theta_i),
    Pi(x, u, theta) = ||u - u_ref||_V^2 + ||Y(x, u, theta) - y_ref||_W^2

Scenario sets: ``"extremes"`` = [theta_real, theta_mirror], the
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
exactly by a small primal active-set method (:func:`lrmpc_jax.solvers.minimax_qp.minimax_qp`): its feasible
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
from .. import constraints as con
from ..horizon import input_cost
from ..integrate import predict
from ..problem import Problem, growth_extremes
from ..sensitivity import chain_sensitivities, sample_jacobians, substep_states
from ..solvers.admm_qp import solve_qp_admm_core
from ..solvers.ineq_qp import active_rows, solve_qp_core
from ..solvers.minimax_qp import minimax_qp
from ..solvers.sqp import Step, sqp
from .base import Controller, check_options, fallback, warm_from_reference, warm_u

__all__ = ["ACTIVE_RTOL", "RNMPCSolution", "scenario_set", "RNMPC"]

#: relative tie tolerance defining ``active_set`` (scenarios at the worst-case cost).
ACTIVE_RTOL = 1e-7


class RNMPCSolution(NamedTuple):
    """Solution of :class:`RNMPC`.

    Attributes:
        u: [Np] optimal input sequence, inside [u_min, u_max].
        value: worst-case cost F(u) = max_i Pi(x, u, theta_i).
        converged: the SQP stopped on its tolerance (QPs and line search fine).
        status: int32 code of :mod:`lrmpc_jax._results`.
        fallback: the safe input clip(u_ref) was applied (non-finite solve).
        iterations: minimax SQP iterations.
        costs: [n_s] cost Pi(x, u, theta_i) of every scenario at ``u``.
        active: int32 index of the worst scenario (argmax of ``costs``).
        active_set: [n_s] bool, scenarios whose cost is within ``ACTIVE_RTOL``
            (relative) of the worst case.
        multipliers: [n_s] scenario multipliers (>= 0, sum 1) of the last QP.
        qp_iterations: active-set iterations of the minimax QPs, summed.
        predicted_decrease: the last predicted decrease of the max-function
            (0 at a KKT point).
    """

    u: jax.Array
    value: jax.Array
    converged: jax.Array
    status: jax.Array
    fallback: jax.Array
    iterations: jax.Array
    costs: jax.Array
    active: jax.Array
    active_set: jax.Array
    multipliers: jax.Array
    qp_iterations: jax.Array
    predicted_decrease: jax.Array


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
            return jnp.stack(growth_extremes(prob))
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


# ----------------------------------------------------------------------------- controller


def _scenario_costs(prob, x, z, z_ref, y_ref, w, thetas, u_prev=None):
    """[n_s] costs Pi(x, u, theta_i), one vmapped prediction (z, z_ref flat)."""
    u = z.reshape(prob.u_shape)
    R = (jax.vmap(lambda th: predict(prob, x, u, th, w))(thetas) - y_ref).reshape(thetas.shape[0], -1)
    if prob.R is None:
        e = z - z_ref
        ci = e @ prob.V @ e
    else:
        ci = input_cost(prob, z, z_ref, u_prev)[0]
    return ci + jnp.einsum("si,ij,sj->s", R, prob.W, R)


#: QP solvers of the constrained SQP step (``qp=`` option): the exact dual active-set method
#: (default: exact and faster on these sizes, see benchmarks/bench_qp.py) or OSQP-style ADMM
_QP_SOLVERS = {"exact": solve_qp_core, "admm": solve_qp_admm_core}


@dataclasses.dataclass(frozen=True)
class RNMPC(Controller):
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
        qp: QP solver of the constrained step: ``"exact"`` (default) or ``"admm"``.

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
    qp: str = "exact"

    def __post_init__(self):
        # Runs again whenever JAX unflattens the pytree (with arrays, tracers or
        # placeholders): only strings and concrete array-likes are resolved/checked.
        sc = self.scenarios
        if isinstance(sc, (str, list, tuple, np.ndarray, jax.Array)) and not isinstance(sc, jax.core.Tracer):
            if not isinstance(self.prob, Problem):
                raise ValueError(f"`prob` must be a lrmpc_jax Problem, got {type(self.prob).__name__}")
            object.__setattr__(self, "scenarios", scenario_set(self.prob, sc))
        check_options(self, ints=("maxiter", "ls_maxiter", "n_linearized"))
        if self.qp not in _QP_SOLVERS:
            raise ValueError(f"`qp` must be one of {tuple(_QP_SOLVERS)}, got {self.qp!r}")

    def _qp(self, P, q, A, b, lo, hi, warm_active, n_diag=0):
        """The constrained step's QP; the exact solver starts from the previous QP's active rows
        (``n_diag``: the trailing diagonal block of P, the epigraph variable and the slacks)."""
        if self.qp == "exact":
            return solve_qp_core(P, q, A, b, lo, hi, warm_active=warm_active, n_diag=n_diag)
        return _QP_SOLVERS[self.qp](P, q, A, b, lo, hi)

    @property
    def n_scenarios(self) -> int:
        return int(np.shape(self.scenarios)[0])

    def _n_lin(self) -> int:
        n_s = self.n_scenarios
        k = self.n_linearized
        return min(n_s, self.prob.Np + 3) if k is None else min(n_s, int(k))

    def init_warm(self, u_ref):
        """The loop's first warm start: ``u`` from the reference and all-zero
        ``multipliers``, which carry no information (the first Hessian then uses the
        worst scenario at the start point, as a cold start does)."""
        n_s = self.n_scenarios
        zero = jnp.asarray(0, jnp.int32)
        return RNMPCSolution(**self._common(warm_from_reference(u_ref), jnp.inf, False, RES.SUCCESSFUL, False, 0),
                             costs=jnp.zeros(n_s, jnp.float64), active=zero, active_set=jnp.zeros(n_s, bool),
                             multipliers=jnp.zeros(n_s, jnp.float64), qp_iterations=zero,
                             predicted_decrease=jnp.asarray(jnp.inf, jnp.float64))

    def solve_core(self, x, u_ref, y_ref, w=None, warm=None, u_prev=None):
        prob = self.prob
        V, W = prob.V, prob.W
        lo, hi = prob.u_lo, prob.u_hi
        thetas = jnp.asarray(self.scenarios, jnp.float64)
        n_s = thetas.shape[0]
        K = self._n_lin()
        dtype = thetas.dtype
        tol = self.tol
        z_ref, r_ref = u_ref.reshape(-1), y_ref.reshape(-1)
        Np = z_ref.shape[0]  # flat length Np nu
        if prob.R is not None:
            u_prev = z_ref[:prob.model.nu] if u_prev is None else jnp.reshape(u_prev, (prob.model.nu,))
        if prob.constrained:
            return self._solve_constrained(x, u_ref, y_ref, w, warm, u_prev)

        def evaluate(z):
            c = _scenario_costs(prob, x, z, z_ref, y_ref, w, thetas, u_prev)
            return jnp.max(c), c

        def models(z, idx):
            def one(th):
                Y, xs, A, B, T = sample_jacobians(prob, x, z.reshape(prob.u_shape), w, th, wrt_theta=False)
                J, _ = chain_sensitivities(prob, xs, A, B, T)
                return Y.reshape(-1), J

            Y, J = jax.vmap(one)(thetas[idx])  # [K, Np ny], [K, Np ny, Np nu]
            R = Y - r_ref
            WR = R @ W  # W symmetric
            if prob.R is None:
                e = z - z_ref
                f = e @ V @ e + jnp.sum(WR * R, axis=1)
                g = 2.0 * (V @ e + jnp.einsum("kij,ki->kj", J, WR))
                Hs = 2.0 * (V + jnp.einsum("kij,il,klm->kjm", J, W, J))
            else:
                ci, gi, Hi = input_cost(prob, z, z_ref, u_prev)
                f = ci + jnp.sum(WR * R, axis=1)
                g = gi + 2.0 * jnp.einsum("kij,ki->kj", J, WR)
                Hs = Hi + 2.0 * jnp.einsum("kij,il,klm->kjm", J, W, J)
            # rounding level of the costs: the outputs carry ~1e-14 relative error
            # after Np * n_sub RK4 steps, which enters Pi through 2 r'W dY
            fmax = jnp.max(jnp.abs(f))
            noise = 1e-13 * (1.0 + fmax + jnp.sqrt(fmax * jnp.trace(W)) * jnp.max(jnp.abs(Y)))
            return f, g, Hs, noise

        def step(u, F, costs, lam):
            idx = jnp.arange(n_s) if K == n_s else lax.top_k(costs, K)[1]
            f, g, Hs, noise = models(u, idx)
            lamK = lam[idx]
            tot = jnp.sum(lamK)
            lamK = jnp.where(tot > 0.5, lamK / jnp.where(tot > 0, tot, 1.0),
                             (jnp.arange(K) == jnp.argmax(f)).astype(dtype))
            H = jnp.einsum("k,kij->ij", lamK, Hs)
            H = 0.5 * (H + H.T) + 1e-12 * jnp.trace(H) / Np * jnp.eye(Np, dtype=dtype)
            qp = minimax_qp(H, f - jnp.max(f), g, lo - u, hi - u)
            d = qp.d
            dec = jnp.maximum(-qp.t, 0.0)  # predicted decrease of the max-function model
            # snap bound-fixed entries exactly onto the bounds on a full step
            u_full = jnp.where(qp.free, u + d, jnp.where(qp.at_hi, hi, lo))
            qp_ok = qp.converged & jnp.all(jnp.isfinite(d)) & jnp.isfinite(qp.t)
            # an unconverged QP still returns a feasible descent step (the active-set
            # iterates are feasible and decrease the QP objective): take it, but
            # only a converged QP can certify optimality
            small = qp_ok & (jnp.max(jnp.abs(d)) <= tol * (1.0 + jnp.max(jnp.abs(u))))
            tiny = qp_ok & (dec <= noise)
            lam_full = jnp.zeros(n_s, dtype).at[idx].set(qp.lam)
            return Step(d, u_full, dec, dec > noise, small | tiny, qp_ok, qp.iterations,
                        jnp.where(jnp.isfinite(dec), dec, jnp.inf), jnp.where(qp_ok, lam_full, lam))

        u0 = warm_u(warm, u_ref, prob.u_min, prob.u_max).reshape(-1)
        c0 = evaluate(u0)[1]
        lam_w = getattr(warm, "multipliers", None)
        lam_max = (jnp.arange(n_s) == jnp.argmax(c0)).astype(dtype)
        if lam_w is not None and jnp.shape(lam_w) == (n_s,):
            lam0 = jnp.where(jnp.isfinite(lam_w) & (lam_w >= 0), lam_w, 0.0)
            # all-zero multipliers (init_warm) carry no information
            lam0 = jnp.where(jnp.sum(lam0) > 0, lam0, lam_max)
        else:
            lam0 = lam_max
        s = sqp(evaluate, step, u0, lam0, lo, hi, maxiter=self.maxiter, ls_maxiter=self.ls_maxiter)

        ok = jnp.all(jnp.isfinite(s.u)) & jnp.all(jnp.isfinite(s.aux))
        u = fallback(ok, s.u.reshape(prob.u_shape), u_ref, prob.u_min, prob.u_max)
        status = jnp.where(ok, s.status, RES.NONFINITE)
        F = s.merit
        costs = s.aux
        active_set = costs >= F - ACTIVE_RTOL * (1.0 + jnp.abs(F))
        return RNMPCSolution(**self._common(u, F, ok & s.success, status, ~ok, s.iterations), costs=costs,
                             active=jnp.argmax(costs).astype(jnp.int32), active_set=active_set,
                             multipliers=s.carry, qp_iterations=s.qp_iterations, predicted_decrease=s.kkt)


    def _solve_constrained(self, x, u_ref, y_ref, w, warm, u_prev):
        """Minimax SQP with every scenario's linearised state/output rows (robust constraints).

        QP in (d, t, eps): min t + rho'eps + 1/2 d'Hd (+ vanishing curvatures on t, eps)
        s.t. f_i + g_i'd <= t, r_h,i + G_h,i d <= 0, r_s,i + G_s,i d - eps <= 0 for every
        scenario i, eps >= 0 and the input box (dual active-set QP). One slack per soft
        row is shared by the scenarios: it covers the worst scenario's violation, whose
        penalty is counted once (the robust soft constraint). The minimised value is
        max_i Pi_i + sum_rows rho max_i max(0, r_i).
        Merit: that value + nu * sum_i hard violation_i.
        """
        prob = self.prob
        V, W = prob.V, prob.W
        w_ = prob.w if w is None else w
        lo, hi = prob.u_lo, prob.u_hi
        thetas = jnp.asarray(self.scenarios, jnp.float64)
        n_s = thetas.shape[0]
        z_ref, r_ref = u_ref.reshape(-1), y_ref.reshape(-1)
        n = z_ref.shape[0]
        Rs = con.rows(prob)  # state/output rows
        Rw = con.with_rate_rows(prob, Rs)  # ... followed by the input-rate rows (the same in every scenario)
        hard_i, soft_i = np.flatnonzero(Rw.hard), np.flatnonzero(Rw.soft)
        nh, ns = hard_i.size, soft_i.size
        rho = jnp.asarray(Rw.weight[soft_i])
        if prob.du_max is not None and u_prev is None:
            u_prev = z_ref[:prob.model.nu]
        lo_b, hi_b = jnp.broadcast_to(lo, (n,)), jnp.broadcast_to(hi, (n,))
        tol = self.tol

        def input_part(z):
            if prob.R is None:
                e = z - z_ref
                return e @ V @ e, 2.0 * (V @ e), 2.0 * V
            return input_cost(prob, z, z_ref, u_prev)

        def one_scenario(z, th):
            xs, _ = substep_states(prob.model, x, z.reshape(prob.u_shape), w_, th, prob.Td, prob.n_sub)
            ys = jax.vmap(prob.model.output)(xs)
            rows = con.values(prob, Rs, xs, ys)
            if prob.du_max is not None:
                rows = jnp.concatenate([rows, con.rate_values(prob, z, u_prev)])
            hsum, _, hmax = con.violations(Rw, rows)
            r = ys.reshape(-1) - r_ref
            return r @ W @ r, hsum, hmax, rows

        def evaluate(z):
            ci = input_part(z)[0]
            c, hsum, hmax, rows = jax.vmap(lambda th: one_scenario(z, th))(thetas)
            costs = ci + c
            spen = jnp.sum(rho * jnp.max(jnp.maximum(rows[:, soft_i], 0.0), axis=0, initial=0.0))
            return jnp.max(costs) + spen, (costs, jnp.sum(hsum), jnp.max(hmax), rows, spen)

        def merit(aux, carry):
            return jnp.max(aux[0]) + aux[4] + carry[1] * aux[1]

        def step(z, m, aux, carry):
            lam, nu, act = carry
            costs, hsum, _, rows, spen = aux
            ci, gi, Hi = input_part(z)

            def lin(th):
                Y, xs, A, B, T = sample_jacobians(prob, x, z.reshape(prob.u_shape), w_, th, wrt_theta=False)
                J, _, Xu, _ = chain_sensitivities(prob, xs, A, B, T, states=True)
                Gr = con.jacobian(Rs, Xu, J)
                if prob.du_max is not None:
                    Gr = jnp.concatenate([Gr, con.rate_jacobian(prob)])
                return Y.reshape(-1), J, Gr

            Y, J, Gr = jax.vmap(lin)(thetas)  # [n_s, Np ny], [n_s, Np ny, n], [n_s, m, n]
            Rr = Y - r_ref
            WR = Rr @ W
            f = ci + jnp.sum(WR * Rr, axis=1)  # each scenario's cost
            g = gi[None, :] + 2.0 * jnp.einsum("kij,ki->kj", J, WR)
            Hs = Hi[None] + 2.0 * jnp.einsum("kij,il,klm->kjm", J, W, J)
            tot = jnp.sum(lam)
            lamn = jnp.where(tot > 0.5, lam / jnp.where(tot > 0, tot, 1.0),
                             (jnp.arange(n_s) == jnp.argmax(costs)).astype(z.dtype))
            H = jnp.einsum("k,kij->ij", lamn, Hs)
            H = 0.5 * (H + H.T) + 1e-12 * jnp.trace(H) / n * jnp.eye(n)
            mu = 1e-9 * (1.0 + jnp.trace(H) / n)
            ne = ns
            nv = n + 1 + ne
            P = jnp.zeros((nv, nv)).at[:n, :n].set(H).at[n:, n:].set(mu * jnp.eye(1 + ne))
            q = jnp.concatenate([jnp.zeros(n), jnp.ones(1), rho])
            Fm = jnp.max(costs)
            sc_rows = jnp.concatenate([g, -jnp.ones((n_s, 1)), jnp.zeros((n_s, ne))], axis=1)
            sc_b = -(f - Fm)
            Gh = Gr[:, hard_i, :].reshape(n_s * nh, n)
            h_rows = jnp.concatenate([Gh, jnp.zeros((n_s * nh, 1 + ne))], axis=1)
            h_b = -rows[:, hard_i].reshape(-1)
            Gs = Gr[:, soft_i, :].reshape(n_s * ns, n)
            s_rows = jnp.concatenate([Gs, jnp.zeros((n_s * ns, 1)), -jnp.tile(jnp.eye(ns), (n_s, 1))], axis=1)
            s_b = -rows[:, soft_i].reshape(-1)
            A_qp = jnp.concatenate([sc_rows, h_rows, s_rows])
            b_qp = jnp.concatenate([sc_b, h_b, s_b])
            qlo = jnp.concatenate([lo_b - z, jnp.array([-jnp.inf]), jnp.zeros(ne)])
            qhi = jnp.concatenate([hi_b - z, jnp.array([jnp.inf]), jnp.full(ne, jnp.inf)])
            qp = self._qp(P, q, A_qp, b_qp, qlo, qhi, act, n_diag=1 + ne)  # P = blockdiag(H, mu I)
            d, t, eps = qp.z[:n], qp.z[n], qp.z[n + 1:]
            y_sc, y_h = qp.y[:n_s], qp.y[n_s:n_s + n_s * nh]
            nu_new = jnp.maximum(nu, 2.0 * jnp.max(y_h, initial=0.0))
            lin_h = jnp.sum(jnp.maximum(rows[:, hard_i].reshape(-1) + Gh @ d, 0.0))
            # the model of the merit at d: Fm + t + rho'eps + 1/2 d'Hd
            model_now = jnp.max(f) - Fm + spen + nu_new * hsum
            model_new = t + rho @ eps + 0.5 * d @ H @ d + nu_new * lin_h
            dec = jnp.maximum(model_now - model_new, 0.0)
            m_new = jnp.max(costs) + spen + nu_new * hsum
            resolvable = dec > 1e-12 * (1.0 + jnp.abs(m_new))
            small = jnp.max(jnp.abs(d)) <= tol * (1.0 + jnp.max(jnp.abs(z)))
            stop = (small | ~resolvable) & qp.converged
            lam_new = jnp.where(qp.converged, y_sc, lam)
            act_new = jnp.where(qp.converged, active_rows(qp), act)  # the next QP's warm start
            return Step(d, jnp.clip(z + d, lo, hi), dec, resolvable, stop, qp.converged | qp.infeasible,
                        qp.iterations, qp.kkt_error, (lam_new, nu_new, act_new))

        z0 = warm_u(warm, u_ref, prob.u_min, prob.u_max).reshape(-1)
        lam_w = getattr(warm, "multipliers", None)
        lam0 = jnp.zeros(n_s)
        if lam_w is not None and jnp.shape(lam_w) == (n_s,):
            lam0 = jnp.where(jnp.isfinite(lam_w) & (lam_w >= 0), lam_w, 0.0)
        m_qp = n_s + n_s * (nh + ns) + 2 * (n + 1 + ns)  # rows of [A_qp; I; -I]
        s = sqp(evaluate, step, z0, (lam0, jnp.asarray(1.0), jnp.zeros(m_qp, bool)), lo, hi, maxiter=self.maxiter,
                ls_maxiter=self.ls_maxiter, merit=merit)
        costs, _, hmax, rows, spen = s.aux
        ok = jnp.all(jnp.isfinite(s.u)) & jnp.all(jnp.isfinite(costs))
        scale = 1.0 + jnp.max(jnp.abs(jnp.where(jnp.isfinite(rows), rows, 0.0)))
        feasible = hmax <= 1e-7 * scale
        status = RES.select((~ok, RES.NONFINITE), (~feasible, RES.INFEASIBLE), default=s.status)
        u = fallback(ok, s.u.reshape(prob.u_shape), u_ref, prob.u_min, prob.u_max)
        F = jnp.max(costs)
        active_set = costs >= F - ACTIVE_RTOL * (1.0 + jnp.abs(F))
        return RNMPCSolution(**self._common(u, F + spen, ok & s.success & feasible, status, ~ok, s.iterations), costs=costs,
                             active=jnp.argmax(costs).astype(jnp.int32), active_set=active_set,
                             multipliers=s.carry[0], qp_iterations=s.qp_iterations, predicted_decrease=s.kkt)


jax.tree_util.register_dataclass(RNMPC, data_fields=["prob", "scenarios"],
                                 meta_fields=["maxiter", "tol", "n_linearized", "ls_maxiter", "qp"])
