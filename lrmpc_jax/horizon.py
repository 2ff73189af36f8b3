"""Stage-major horizon vectors: flattening, input bounds and the input-rate terms.

An input sequence over the horizon has shape [Np] (one input) or [Np, nu];
the solvers work on its flat, stage-major form z = (u_{k,1..nu}, u_{k+1,1..nu},
...) of length Np nu, on which ``V`` [Np nu, Np nu] acts (outputs likewise, with
``W`` [Np ny, Np ny]). For one input the two forms coincide.

The input-rate penalty sum_j (u_{k+j} - u_{k+j-1})' R (u_{k+j} - u_{k+j-1}),
with u_{k-1} the input applied at the previous sample, is ||D z - c||^2 over
the block-diagonal kron(I_Np, R), with D the block first-difference matrix and
c = (u_{k-1}, 0, ..., 0).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["flat", "unflat", "rate_matrices", "rate_residual", "input_cost"]


def flat(prob, u):
    """The flat stage-major form of a horizon sequence ([Np] or [Np, n] -> [Np n])."""
    return u.reshape(-1)


def unflat(prob, z):
    """An input sequence in ``prob.u_shape`` from its flat form."""
    return z.reshape(prob.u_shape)


def rate_matrices(prob):
    """(D, Rb): the block first-difference matrix [Np nu, Np nu] and kron(I_Np, R)."""
    Np, nu = prob.Np, prob.model.nu
    D = np.eye(Np * nu) - np.eye(Np * nu, k=-nu)
    Rb = jnp.kron(jnp.eye(Np), jnp.reshape(prob.R, (nu, nu)))
    return jnp.asarray(D), Rb


def rate_residual(prob, z, u_prev):
    """D z - c: the input moves (u_{k+j} - u_{k+j-1}) stacked, u_{k-1} = ``u_prev``."""
    Np, nu = prob.Np, prob.model.nu
    D = jnp.asarray(np.eye(Np * nu) - np.eye(Np * nu, k=-nu))
    c = jnp.zeros(z.shape[0], z.dtype).at[:prob.model.nu].set(jnp.reshape(u_prev, (-1,)))
    return D @ z - c


def input_cost(prob, z, z_ref, u_prev):
    """The input part of the MPC cost with its gradient and Hessian in z (flat).

    ||z - z_ref||_V^2 plus, when ``prob.R`` is set, the input-rate penalty.
    Returns (value, gradient [Np nu], Hessian [Np nu, Np nu]).
    """
    e = z - z_ref
    V = prob.V
    val, g, H = e @ V @ e, 2.0 * (V @ e), 2.0 * V
    if prob.R is not None:
        D, Rb = rate_matrices(prob)
        d = rate_residual(prob, z, u_prev)
        val = val + d @ Rb @ d
        g = g + 2.0 * (D.T @ (Rb @ d))
        H = H + 2.0 * (D.T @ Rb @ D)
    return val, g, H
