"""Implicit differentiation of box-constrained minimisers (for tuning through closed loops).

Iterative solvers (while loops, line searches) are not reverse-differentiable
and their iterates are the wrong thing to differentiate anyway. Instead, the
minimiser u* of ``cost(u, params)`` on a box is returned with gradients given
by the implicit function theorem on its free components::

    grad_F cost(u*, params) = 0   =>   du*_F/dparams = -H_FF^{-1} d(grad_F cost)/dparams

with H the exact Hessian (``jax.hessian``, only computed in the backward pass);
components at a bound have zero derivative (the bounds themselves are treated
as constants).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

__all__ = ["implicit_box_argmin"]


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def implicit_box_argmin(cost, u_star, params, lo, hi):
    """Return ``u_star`` (a minimiser of ``cost(., params)`` on [lo, hi]) with implicit gradients.

    Args:
        cost: module-level function ``cost(u, params) -> scalar`` (hashable; it must
            not close over traced values: pass them in ``params``).
        u_star: [n] the minimiser, computed from stop-gradient inputs.
        params: pytree of the traced data the minimiser depends on.
        lo, hi: [n] bounds (treated as constants).
    """
    return u_star


def _fwd(cost, u_star, params, lo, hi):
    return u_star, (u_star, params, lo, hi)


def _bwd(cost, res, g):
    u, params, lo, hi = res
    span = jnp.maximum(hi - lo, 1.0)
    free = (u > lo + 1e-9 * span) & (u < hi - 1e-9 * span)
    f = free.astype(u.dtype)
    H = jax.hessian(cost)(u, params)
    H = 0.5 * (H + H.T)
    Hf = H * f[:, None] * f[None, :] + jnp.diag(1.0 - f)
    v = jnp.linalg.solve(Hf, g * f)
    v = jnp.where(jnp.all(jnp.isfinite(v)), v, 0.0)
    _, vjp = jax.vjp(lambda p: jax.grad(cost)(u, p), params)
    (gp,) = vjp(-v)
    return jnp.zeros_like(u), gp, jnp.zeros_like(lo), jnp.zeros_like(hi)


implicit_box_argmin.defvjp(_fwd, _bwd)
