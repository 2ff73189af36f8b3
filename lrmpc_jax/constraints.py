"""State and output constraints on the predicted trajectory, row by row.

The bounds x_min <= x_{k+j} <= x_max and y_min <= y_{k+j} <= y_max (j = 1..Np,
the paper's eq. (8)) become, for every stage j and every finite bound of
``prob.constraint_layout``, one row

    r = side (q - bound) <= 0,      q = x_{k+j, i} or y_{k+j, i}, side = +1 (upper) / -1 (lower),

in stage-major order. A row is *hard* (weight 0) or *soft* (weight rho > 0:
its violation max(0, r) costs rho per unit, the exact l1 penalty: with rho
larger than the row's multiplier the soft solution equals the hard one). The
controllers linearise the rows with the state/output sensitivities,
r(z + d) ~ r(z) + G_r d.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Rows", "rows", "values", "jacobian", "violations", "with_rate_rows", "rate_values", "rate_jacobian"]


class Rows(NamedTuple):
    """The constraint rows over the horizon (static but for the weights).

    Attributes:
        pos: [m] int, position of each row's quantity in ``[x_{k+1..k+Np} flat, y flat]``.
        side: [m] +1 / -1.
        weight: [m] soft weights (0: hard), a JAX array (data: traced under ``jit``).
        hard: [m] bool; soft: [m] bool.
    """

    pos: np.ndarray
    side: np.ndarray
    weight: jax.Array
    hard: np.ndarray
    soft: np.ndarray

    @property
    def m(self) -> int:
        return int(self.pos.shape[0])


def rows(prob) -> Rows:
    """The rows of ``prob.constraint_layout`` repeated over the Np stages (positions, sides and
    hard/soft masks static, numpy; the weights from ``prob.x_soft``/``prob.y_soft``, data)."""
    nx, ny, Np = prob.model.nx, prob.model.ny, prob.Np
    pos, side, soft = [], [], []
    for j in range(Np):
        for kind, i, sd, is_soft in prob.constraint_layout:
            pos.append(j * nx + i if kind == "x" else Np * nx + j * ny + i)
            side.append(float(sd))
            soft.append(bool(is_soft))
    pos, side, soft = np.array(pos, int), np.array(side), np.array(soft, bool)
    return Rows(pos, side, jnp.tile(_stage_weights(prob), Np), ~soft, soft)


def _stage_weights(prob):
    """[rows of one stage] the soft weights of ``prob.constraint_layout``'s rows (0 on hard rows),
    gathered from ``x_soft``/``y_soft`` ([n] for both bounds, or [2, n]: lower, upper). The weights
    stay arguments of the compiled programs (a sweep over them compiles nothing new)."""
    layout = prob.constraint_layout
    if not layout:
        return jnp.zeros(0)
    nx, ny = prob.model.nx, prob.model.ny
    parts = []
    for weights, n in ((prob.x_soft, nx), (prob.y_soft, ny)):
        w = jnp.zeros((2, n)) if weights is None else jnp.asarray(weights, jnp.float64)
        parts.append(jnp.broadcast_to(w, (2, n)).reshape(-1))  # [lower weights, upper weights]
    table = jnp.concatenate(parts)
    idx = np.array([(0 if kind == "x" else 2 * nx) + ((nx if kind == "x" else ny) if sd > 0 else 0) + i
                    for kind, i, sd, _ in layout])
    flags = np.array([bool(s) for *_, s in layout])
    return jnp.where(flags, table[idx], 0.0)


def _bounds(prob):
    """(lo, hi) of every quantity in ``[x flat, y flat]`` (+-inf where unbounded)."""
    nx, ny, Np = prob.model.nx, prob.model.ny, prob.Np
    parts_lo, parts_hi = [], []
    for lo, hi, n in ((prob.x_min, prob.x_max, nx), (prob.y_min, prob.y_max, ny)):
        if lo is None:
            parts_lo.append(jnp.full(Np * n, -jnp.inf))
            parts_hi.append(jnp.full(Np * n, jnp.inf))
        else:
            parts_lo.append(jnp.tile(lo, Np))
            parts_hi.append(jnp.tile(hi, Np))
    return jnp.concatenate(parts_lo), jnp.concatenate(parts_hi)


def values(prob, R: Rows, xs, ys):
    """r [m]: the row values at the predicted states xs [Np, nx] and outputs ys."""
    q = jnp.concatenate([xs.reshape(-1), ys.reshape(-1)])
    lo, hi = _bounds(prob)
    side = jnp.asarray(R.side)
    bound = jnp.where(side > 0, hi[R.pos], lo[R.pos])
    return side * (q[R.pos] - bound)


def jacobian(R: Rows, X_u, Y_u):
    """G_r [m, Np nu] from the state and output sensitivities (flat, stage-major)."""
    G = jnp.concatenate([X_u, Y_u])
    return jnp.asarray(R.side)[:, None] * G[R.pos]


def violations(R: Rows, r):
    """(hard violation sum, soft penalty sum rho max(0, r), max hard violation)."""
    v = jnp.maximum(r, 0.0)
    hard = jnp.asarray(R.hard)
    return jnp.sum(jnp.where(hard, v, 0.0)), jnp.sum(jnp.asarray(R.weight) * v), jnp.max(jnp.where(hard, v, 0.0),
                                                                                        initial=0.0)


def with_rate_rows(prob, R: Rows) -> Rows:
    """``R`` followed by the 2 Np nu hard rows of the input-rate bounds (when the problem has them)."""
    if prob.du_max is None:
        return R
    k = 2 * prob.Np * prob.model.nu
    return Rows(np.concatenate([R.pos, np.full(k, -1)]), np.concatenate([R.side, np.ones(k)]),
                jnp.concatenate([jnp.asarray(R.weight), jnp.zeros(k)]), np.concatenate([R.hard, np.ones(k, bool)]),
                np.concatenate([R.soft, np.zeros(k, bool)]))


def rate_values(prob, z, u_prev):
    """The input-rate rows at the flat inputs z: [D z - c - du_max; du_min - (D z - c)] <= 0."""
    from .horizon import rate_residual

    d = rate_residual(prob, z, u_prev)
    Np = prob.Np
    return jnp.concatenate([d - jnp.tile(prob.du_max, Np), jnp.tile(prob.du_min, Np) - d])


def rate_jacobian(prob):
    """[D; -D]: the rows' Jacobian in z."""
    Np, nu = prob.Np, prob.model.nu
    D = np.eye(Np * nu) - np.eye(Np * nu, k=-nu)
    return jnp.asarray(np.concatenate([D, -D]))
