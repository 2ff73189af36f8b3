"""The SQP driver shared by the NMPC and the RNMPC: steps, line search, stopping.

Both controllers minimise a merit function m(u) over the input box by
sequential quadratic programming. What differs is the subproblem: a
Gauss-Newton box QP for the NMPC (m = the tracking cost), a minimax QP over the
working scenarios for the RNMPC (m = the worst-case scenario cost). The driver
takes the two callbacks

``evaluate(u) -> (m, aux)``
    the merit at ``u`` and whatever its rollout produced (a pytree, reused by
    the next subproblem: recorded substep states, scenario costs);
``step(u, m, aux, carry) -> Step``
    the subproblem at the iterate (its step ``d``, the full-step point, the
    predicted decrease, the stopping tests), ``carry`` being subproblem data
    kept across iterations (e.g. the RNMPC's scenario multipliers);

and runs, in one ``lax.while_loop``,

1. the subproblem at the iterate (``Step``);
2. an Armijo backtracking line search on the merit: trial points
   ``u_full`` (alpha = 1) then ``clip(u + alpha d)``, halving alpha while
   ``m(trial) > m - 1e-4 alpha dec + 1e-15 |m|`` and alpha > 2^-ls_maxiter,
   where ``dec >= 0`` is the decrease the subproblem predicts. When ``dec`` is
   below the merit's rounding level (``Step.resolvable`` false) the Armijo test
   cannot decide, so only the full step is tried (under ``vmap`` one lane
   backtracking on noise would make the whole batch run every halving);
3. acceptance: a trial that does not increase the merit (beyond 1e-15 relative)
   becomes the next iterate, its ``aux`` the next linearisation data (one
   rollout per iteration when the full step is accepted); with
   ``accept_unresolved`` a full step below the rounding level is accepted too;
4. stopping: ``Step.stop`` (the subproblem's convergence tests at the iterate)
   is success; a rejected step without it is a line-search failure.

The result (:class:`SQPResult`) carries the iterate, its merit and ``aux``, the
iteration counts and the status, combined by :func:`lrmpc_jax._results.select`:
NONFINITE (non-finite iterate or merit), SUCCESSFUL (``stop``),
MAX_STEPS_REACHED (``maxiter`` iterations without it), QP_NOT_CONVERGED (the
last subproblem did not converge) or LINESEARCH_FAILED.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .. import _results as RES

__all__ = ["Step", "SQPResult", "sqp"]


class Step(NamedTuple):
    """What a subproblem returns to the driver.

    Attributes:
        d: [n] the step.
        u_full: [n] the full-step point (``clip(u + d)``, or ``u + d`` snapped onto
            the bounds the subproblem fixed).
        dec: the predicted decrease of the merit (>= 0).
        resolvable: ``dec`` is above the merit's rounding level.
        stop: the convergence test at the iterate holds (success).
        qp_ok: the subproblem converged.
        qp_iterations: its iterations.
        kkt: a stationarity measure at the iterate, reported as is.
        carry: subproblem data for the next iteration.
    """

    d: jax.Array
    u_full: jax.Array
    dec: jax.Array
    resolvable: jax.Array
    stop: jax.Array
    qp_ok: jax.Array
    qp_iterations: jax.Array
    kkt: jax.Array
    carry: Any


class SQPResult(NamedTuple):
    """Result of :func:`sqp`.

    Attributes:
        u: [n] final iterate; merit: its merit; aux: its ``evaluate`` aux;
        carry: the last subproblem carry; iterations; qp_iterations (total);
        kkt: the last ``Step.kkt``; success: ``Step.stop`` was met;
        qp_ok: the last subproblem converged; status: int32 code.
    """

    u: jax.Array
    merit: jax.Array
    aux: Any
    carry: Any
    iterations: jax.Array
    qp_iterations: jax.Array
    kkt: jax.Array
    success: jax.Array
    qp_ok: jax.Array
    status: jax.Array


class _State(NamedTuple):
    u: jax.Array
    merit: jax.Array
    aux: Any
    carry: Any
    it: jax.Array
    qp_it: jax.Array
    kkt: jax.Array
    done: jax.Array
    success: jax.Array
    qp_ok: jax.Array


def sqp(evaluate: Callable, step: Callable, u0, carry0, lo, hi, *, maxiter: int, ls_maxiter: int = 20,
        accept_unresolved: bool = False, merit: Callable = None) -> SQPResult:
    """Run the SQP iteration from ``u0`` (see the module docstring).

    Args:
        evaluate: ``u -> (merit, aux)``.
        step: ``(u, merit, aux, carry) -> Step``.
        u0: [n] start inside [lo, hi]; carry0: the first subproblem carry.
        lo, hi: the input box (broadcastable to ``u0``).
        maxiter: iteration limit (static).
        ls_maxiter: backtracking halvings (alpha >= 2^-ls_maxiter).
        accept_unresolved: accept a full step whose predicted decrease is below
            the rounding level even if the merit did not decrease (the NMPC's
            choice: the Gauss-Newton model is accurate that close).
        merit: optional ``merit(aux, carry) -> m``: a merit that depends on the
            subproblem carry (e.g. an l1 penalty parameter the step updates); the
            current and trial merits are then recomputed with the new carry after
            each step. ``None``: the merit is ``evaluate``'s first output.

    Returns:
        :class:`SQPResult`.
    """
    dtype = jnp.result_type(u0, jnp.float64)
    alpha_min = 2.0 ** -ls_maxiter

    def body(s):
        st = step(s.u, s.merit, s.aux, s.carry)
        m = s.merit if merit is None else merit(s.aux, st.carry)

        def trial(alpha):
            u_t = jnp.where(alpha >= 1.0, st.u_full, jnp.clip(s.u + alpha * st.d, lo, hi))
            m_t, aux_t = evaluate(u_t)
            if merit is not None:
                m_t = merit(aux_t, st.carry)
            return alpha, u_t, m_t, aux_t

        def ls_cond(a):
            alpha, _, m_t, _ = a
            armijo = m_t <= m - 1e-4 * alpha * st.dec + 1e-15 * jnp.abs(m)
            return st.resolvable & (~armijo) & (alpha > alpha_min)

        def ls_body(a):
            return trial(0.5 * a[0])

        _, u_t, m_t, aux_t = lax.while_loop(ls_cond, ls_body, trial(jnp.asarray(1.0, dtype)))
        accept = (m_t <= m + 1e-15 * jnp.abs(m) + 1e-300) & jnp.isfinite(m_t)
        if accept_unresolved:
            accept = accept | ~st.resolvable
        aux_new = jax.tree_util.tree_map(lambda a_, b_: jnp.where(accept, a_, b_), aux_t, s.aux)
        return _State(jnp.where(accept, u_t, s.u), jnp.where(accept, m_t, m), aux_new, st.carry, s.it + 1,
                      s.qp_it + st.qp_iterations, st.kkt, st.stop | ~accept, st.stop, st.qp_ok)

    m0, aux0 = evaluate(u0)
    if merit is not None:
        m0 = merit(aux0, carry0)
    zero = jnp.asarray(0, jnp.int32)
    s0 = _State(u0, m0, aux0, carry0, zero, zero, jnp.asarray(jnp.inf, dtype), ~jnp.isfinite(m0),
                jnp.asarray(False), jnp.asarray(True))
    s = lax.while_loop(lambda s: (~s.done) & (s.it < maxiter), body, s0)
    finite = jnp.all(jnp.isfinite(s.u)) & jnp.isfinite(s.merit)
    status = RES.select((~finite, RES.NONFINITE), (s.success, RES.SUCCESSFUL), (~s.done, RES.MAX_STEPS_REACHED),
                        (~s.qp_ok, RES.QP_NOT_CONVERGED), default=RES.LINESEARCH_FAILED)
    return SQPResult(s.u, s.merit, s.aux, s.carry, s.it, s.qp_it, s.kkt, s.success & finite, s.qp_ok, status)
