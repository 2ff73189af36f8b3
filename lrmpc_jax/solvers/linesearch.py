"""Golden-section search of a unimodal scalar function on a bracket (jitted, vmappable).

The state is a pytree (bracket ends, two interior points and their values), the
number of iterations is fixed, so a batch of searches under ``jax.vmap`` runs in
lockstep with no data-dependent control flow (optimistix ``GoldenSearch`` keeps
the same lower/middle/upper state; here the loop is a ``fori_loop``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["INV_PHI", "GoldenResult", "GoldenState", "golden_section", "grid_search"]

INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0  # 0.618...


class GoldenResult(NamedTuple):
    """Attributes: x (best point), f (its value), lower/upper (final bracket),
    at_lower/at_upper (the minimiser sits at a bracket end: the true minimum may
    lie outside), evaluations."""

    x: jax.Array
    f: jax.Array
    lower: jax.Array
    upper: jax.Array
    at_lower: jax.Array
    at_upper: jax.Array
    evaluations: jax.Array


class GoldenState(NamedTuple):
    a: jax.Array
    b: jax.Array
    c: jax.Array
    d: jax.Array
    fc: jax.Array
    fd: jax.Array


def golden_section(f: Callable, lower, upper, *, iterations: int = 40, f_lower=None, f_upper=None,
                   carry=None) -> GoldenResult:
    """Minimise a unimodal ``f`` on ``[lower, upper]`` by golden-section search.

    Each iteration shrinks the bracket by 0.618 at one evaluation of ``f``; the
    result is the best of the final interior point and the two ends (the ends are
    evaluated unless given as ``f_lower``/``f_upper``), so minima on the bracket
    edge are found and flagged.

    Args:
        f: scalar function of a scalar (traceable); with ``carry`` given,
            ``f(x, carry) -> (value, carry)`` threads a state from one evaluation to
            the next (e.g. the previous QP solution as a warm start).
        lower, upper: bracket (``lower < upper``).
        iterations: number of shrink steps (static).
        carry: optional initial carry.

    Returns:
        :class:`GoldenResult`.
    """
    lower = jnp.asarray(lower, jnp.float64)
    upper = jnp.asarray(upper, jnp.float64)
    use_carry = carry is not None
    fc_ = f if use_carry else (lambda x, c: (f(x), c))
    c = upper - INV_PHI * (upper - lower)
    d = lower + INV_PHI * (upper - lower)
    f_c, carry = fc_(c, carry)
    f_d, carry = fc_(d, carry)
    st = (GoldenState(lower, upper, c, d, f_c, f_d), carry)

    def body(_, sc):
        s, cr = sc
        left = s.fc <= s.fd  # minimum in [a, d]
        a = jnp.where(left, s.a, s.c)
        b = jnp.where(left, s.d, s.b)
        c_new = jnp.where(left, b - INV_PHI * (b - a), s.d)
        d_new = jnp.where(left, s.c, a + INV_PHI * (b - a))
        x_eval = jnp.where(left, c_new, d_new)
        fx, cr = fc_(x_eval, cr)
        fc = jnp.where(left, fx, s.fd)
        fd = jnp.where(left, s.fc, fx)
        return GoldenState(a, b, c_new, d_new, fc, fd), cr

    st, carry = lax.fori_loop(0, iterations, body, st)
    # (a new name: rebinding ``f`` would make ``fc_`` call itself)
    f_end = (lambda x: fc_(x, carry)[0])
    fl = f_end(lower) if f_lower is None else f_lower
    fu = f_end(upper) if f_upper is None else f_upper
    xm = jnp.where(st.fc <= st.fd, st.c, st.d)
    fm = jnp.minimum(st.fc, st.fd)
    cand_x = jnp.stack([lower, xm, upper])
    cand_f = jnp.stack([fl, fm, fu])
    cand_f = jnp.where(jnp.isnan(cand_f), jnp.inf, cand_f)
    i = jnp.argmin(cand_f)
    at_lower = (i == 0) | (st.a <= lower)
    at_upper = (i == 2) | (st.b >= upper)
    n_eval = iterations + 2 + (f_lower is None) + (f_upper is None)
    return GoldenResult(cand_x[i], cand_f[i], st.a, st.b, at_lower & (i != 2), at_upper & (i != 0),
                        jnp.asarray(n_eval, jnp.int32))


def grid_search(f: Callable, lower, upper, *, iterations: int = 12, points: int = 8) -> GoldenResult:
    """Parallel bracketing search: ``points`` candidates per iteration, evaluated with ``vmap``.

    Each iteration evaluates f on ``points`` equispaced interior points of the
    bracket (one vectorised call) and shrinks the bracket to the neighbours of
    the best one (factor 2/(points+1)). For a unimodal f this keeps the minimiser
    inside the bracket. Same result type as :func:`golden_section`.
    """
    lower = jnp.asarray(lower, jnp.float64)
    upper = jnp.asarray(upper, jnp.float64)
    fv = jax.vmap(f)
    frac = jnp.arange(1, points + 1, dtype=jnp.float64) / (points + 1)

    def body(_, s):
        a, b, xb, fb = s
        xs = a + (b - a) * frac
        fs = fv(xs)
        fs = jnp.where(jnp.isnan(fs), jnp.inf, fs)
        i = jnp.argmin(fs)
        h = (b - a) / (points + 1)
        better = fs[i] < fb
        return (xs[i] - h, xs[i] + h, jnp.where(better, xs[i], xb), jnp.where(better, fs[i], fb))

    fl, fu = f(lower), f(upper)
    x0 = jnp.where(fl <= fu, lower, upper)
    f0 = jnp.minimum(fl, fu)
    a, b, xb, fb = lax.fori_loop(0, iterations, body, (lower, upper, x0, f0))
    at_lower = xb == lower
    at_upper = xb == upper
    return GoldenResult(xb, fb, jnp.maximum(a, lower), jnp.minimum(b, upper), at_lower, at_upper,
                        jnp.asarray(iterations * points + 2, jnp.int32))
