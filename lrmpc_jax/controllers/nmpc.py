"""Nominal NMPC (paper (79)): Gauss-Newton SQP with an exact box-QP subproblem.

    min_{u_min <= u <= u_max}  ||u - u_ref||_V^2 + ||Y(x_k, u, theta_nom) - y_ref||_W^2

Each iteration linearises Y at the current u with ``jax.jacfwd``, solves the
Gauss-Newton box QP in the step d (:func:`lrmpc_jax.qp.solve_box_qp_core`) and
backtracks on the true cost (Armijo). A fixed point of the iteration is a KKT
point of the nonlinear problem; it stops when the step or the projected
gradient is below tolerance.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .. import _results as RES
from ..integrate import predict
from ..problem import Problem
from ..qp import solve_box_qp_core
from ..sensitivity import chain_sensitivities, jacobians_along, substep_states
from ..implicit import implicit_box_argmin
from .base import ControllerMixin, fallback, warm_u


class NMPCSolution(NamedTuple):
    """Attributes: u [Np]; converged; value (cost at u); iterations (Gauss-Newton);
    qp_iterations (total active-set iterations); kkt_error (projected gradient);
    status (int32, :mod:`lrmpc_jax._results`); fallback (safe input applied)."""

    u: jax.Array
    converged: jax.Array
    value: jax.Array
    iterations: jax.Array
    qp_iterations: jax.Array
    kkt_error: jax.Array
    status: jax.Array
    fallback: jax.Array


def tracking_cost(prob, x, u, u_ref, y_ref, w, theta=None):
    """Pi(x, u, theta) = ||u - u_ref||_V^2 + ||Y - y_ref||_W^2 (paper (10))."""
    e = u - u_ref
    r = predict(prob, x, u, theta, w) - y_ref
    return e @ prob.V @ e + r @ prob.W @ r


def gauss_newton_sqp(prob, evaluate, model, x, u0, *, maxiter, tol):
    """Generic Gauss-Newton SQP on a box, shared by NMPC (and usable by others).

    ``evaluate(u) -> (cost, aux)``: the true cost at u and whatever the rollout
    behind it produced (a pytree, e.g. the recorded substep states);
    ``model(u, aux) -> (g, H)``: the cost gradient and a PSD Gauss-Newton
    Hessian at u, from that aux. The line search's accepted trial point is the
    next iterate, so its aux is carried over and each iteration integrates the
    model only in the line search (one rollout per iteration when the full step
    is accepted, the usual case).
    """
    lo, hi = prob.u_min, prob.u_max
    Np = prob.Np

    class S(NamedTuple):
        u: jax.Array
        cost: jax.Array
        aux: object
        it: jax.Array
        qp_it: jax.Array
        done: jax.Array
        kkt: jax.Array
        ls_failed: jax.Array

    def body(s):
        c = s.cost
        g, H = model(s.u, s.aux)
        kkt = jnp.max(jnp.abs(s.u - jnp.clip(s.u - g, lo, hi)))
        qp = solve_box_qp_core(H, g, lo - s.u, hi - s.u, z0=jnp.zeros(Np))
        d = qp.z
        slope = g @ d

        # The cost carries rounding noise of ~1e-13 relative (Np * n_sub RK4 steps).
        # Below a predicted decrease of 1e-12 relative the Armijo test cannot decide
        # (it would accept or reject at random): there the Gauss-Newton step is
        # taken in full, without line search (the local model is accurate that
        # close), and the iteration stops.
        resolvable = -slope > 1e-12 * (1.0 + jnp.abs(c))

        def trial(alpha):
            u_t = jnp.clip(s.u + alpha * d, lo, hi)
            return (alpha, u_t) + evaluate(u_t)

        def ls_cond(a):
            alpha, _, c_new, _ = a
            return resolvable & (c_new > c + 1e-4 * alpha * slope + 1e-15 * jnp.abs(c)) & (alpha > 1e-6)

        def ls_body(a):
            return trial(0.5 * a[0])

        alpha, u_t, c_new, aux_t = lax.while_loop(ls_cond, ls_body, trial(jnp.asarray(1.0)))
        accept = (c_new <= c + 1e-15 * jnp.abs(c) + 1e-300) | ~resolvable
        u_new = jnp.where(accept, u_t, s.u)
        aux_new = jax.tree_util.tree_map(lambda a_, b_: jnp.where(accept, a_, b_), aux_t, s.aux)
        small = jnp.max(jnp.abs(d)) <= tol * (1.0 + jnp.max(jnp.abs(s.u)))
        done = small | ~resolvable | (kkt <= tol * (1.0 + jnp.abs(g).max())) | ~accept
        return S(u_new, jnp.where(accept, c_new, c), aux_new, s.it + 1, s.qp_it + qp.iterations, done, kkt,
                 (~accept) & ~small)

    c0, aux0 = evaluate(u0)
    s0 = S(u0, c0, aux0, jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32), jnp.asarray(False),
           jnp.asarray(jnp.inf), jnp.asarray(False))
    s = lax.while_loop(lambda s: (~s.done) & (s.it < maxiter), body, s0)
    return s


@dataclasses.dataclass(frozen=True)
class NMPC(ControllerMixin):
    """Nominal NMPC at theta_nom (paper (79)).

    Args:
        prob: the :class:`~lrmpc_jax.problem.Problem`.
        maxiter: Gauss-Newton iteration limit.
        tol: relative tolerance on the step and on the projected gradient.

    Examples:
        >>> import lrmpc_jax as lj, jax.numpy as jnp
        >>> prob = lj.paper_problem()
        >>> sol = lj.NMPC(prob).solve(prob.x0, jnp.full(5, 0.71), jnp.full(5, 25.0))
        >>> bool(sol.converged), sol.u.shape
        (True, (5,))
    """

    prob: Problem
    maxiter: int = 30
    tol: float = 1e-10

    def solve_core(self, x, u_ref, y_ref, w=None, warm=None, theta=None):
        theta = self.prob.theta_nom if theta is None else theta
        params = (self.prob, x, u_ref, y_ref, w, theta)
        # The Gauss-Newton loop runs on stop-gradient copies; gradients of u with
        # respect to (V, W, x, references, theta) come from the implicit function
        # theorem at the solution (lrmpc_jax.implicit), so the closed loop is
        # differentiable end to end.
        sol = self._solve_nograd(*jax.lax.stop_gradient(params), warm=jax.lax.stop_gradient(warm))
        lo = jnp.full(self.prob.Np, self.prob.u_min)
        hi = jnp.full(self.prob.Np, self.prob.u_max)
        u = implicit_box_argmin(_implicit_cost, jax.lax.stop_gradient(sol.u), params, lo, hi)
        return sol._replace(u=jnp.where(sol.fallback, sol.u, u))

    def _solve_nograd(self, prob, x, u_ref, y_ref, w, theta, *, warm):
        V, W = prob.V, prob.W
        w = prob.w if w is None else w

        def evaluate(u):
            xs, xsub = substep_states(prob.model, x, u, w, theta, prob.Td, prob.n_sub)
            r = jax.vmap(prob.model.output)(xs) - y_ref
            e = u - u_ref
            return e @ V @ e + r @ W @ r, (xs, xsub)

        def model(u, aux):
            xs, xsub = aux
            A, B, T = jacobians_along(prob, xsub, u, w, theta, wrt_theta=False)
            J, _ = chain_sensitivities(prob, xs, A, B, T)
            e, r = u - u_ref, jax.vmap(prob.model.output)(xs) - y_ref
            g = 2.0 * (V @ e + J.T @ (W @ r))
            H = 2.0 * (V + J.T @ W @ J)
            H = 0.5 * (H + H.T) + 1e-12 * jnp.trace(H) / prob.Np * jnp.eye(prob.Np)
            return g, H

        u0 = warm_u(warm, u_ref, prob.u_min, prob.u_max)
        s = gauss_newton_sqp(prob, evaluate, model, x, u0, maxiter=self.maxiter, tol=self.tol)
        ok = jnp.all(jnp.isfinite(s.u)) & jnp.isfinite(s.cost)
        u = fallback(ok, s.u, u_ref, prob.u_min, prob.u_max)
        status = jnp.where(~ok, RES.NONFINITE,
                           jnp.where(s.ls_failed, RES.LINESEARCH_FAILED,
                                     jnp.where(s.done, RES.SUCCESSFUL, RES.MAX_STEPS_REACHED))).astype(jnp.int32)
        return NMPCSolution(u, ok & s.done & ~s.ls_failed, s.cost, s.it, s.qp_it, s.kkt, status, ~ok)


def _implicit_cost(u, params):
    prob, x, u_ref, y_ref, w, theta = params
    return tracking_cost(prob, x, u, u_ref, y_ref, w, theta)


jax.tree_util.register_dataclass(NMPC, data_fields=["prob"], meta_fields=["maxiter", "tol"])
