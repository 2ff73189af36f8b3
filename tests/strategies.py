"""Hypothesis strategies shared by the property tests (tests/test_properties.py).

The numbers are drawn freely; the shapes come from small fixed sets, because
every new shape is a new XLA compilation of the jitted kernel under test.
numpy / hypothesis only: nothing from lrmpc_jax.
"""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

__all__ = ["floats", "arrays", "orthogonal", "spd", "box_bounds", "point_in_box"]


def floats(lo: float, hi: float):
    """Finite float64 numbers in [lo, hi]."""
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, allow_subnormal=False, width=64)


def arrays(shape, lo: float = -1.0, hi: float = 1.0, min_abs: float = 0.0):
    """float64 arrays of ``shape`` with entries in [lo, hi]; entries of magnitude below ``min_abs``
    are set to 0 (hypothesis likes tiny floats such as 1e-204: use ``min_abs`` where the data are
    meant to be O(1) or zero, e.g. constraint rows)."""
    a = hnp.arrays(np.float64, shape, elements=floats(lo, hi))
    return a if min_abs <= 0 else a.map(lambda x: np.where(np.abs(x) < min_abs, 0.0, x))


@st.composite
def orthogonal(draw, n: int):
    """An n x n orthogonal matrix: the Q factor of a drawn matrix (orthogonal whatever the draw,
    the identity when hypothesis shrinks the draw to zeros)."""
    Q, _ = np.linalg.qr(draw(arrays((n, n))))
    return Q


@st.composite
def spd(draw, n: int, max_cond: float = 1e6, scale=(0.1, 10.0)):
    """A symmetric positive definite n x n matrix Q diag(s) Q' and its condition number.

    The eigenvalues are ``c * 10**e`` with e drawn in [0, log10(cond)] and cond itself drawn
    log-uniformly in [1, max_cond] (so well- and ill-conditioned matrices both appear); two of
    the exponents are pinned to the ends, so the condition number is the drawn one.
    """
    Q = draw(orthogonal(n))
    log_cond = draw(floats(0.0, np.log10(max_cond)))
    e = np.asarray(draw(arrays((n,), 0.0, 1.0))) * log_cond
    if n >= 2:
        e[0], e[-1] = 0.0, log_cond
    c = draw(floats(*scale))
    s = c * 10.0 ** e
    H = (Q * s) @ Q.T
    H = 0.5 * (H + H.T)
    return H, float(s.max() / s.min())


BOUND_KINDS = ("box", "box", "lo_inf", "hi_inf", "free", "equal")


@st.composite
def box_bounds(draw, n: int, kinds=BOUND_KINDS, centre=(-2.0, 2.0), width=(0.01, 3.0)):
    """lo <= hi, [n] each: finite boxes, one-sided (an infinite end), free variables and lo == hi."""
    lo, hi = np.empty(n), np.empty(n)
    for i in range(n):
        kind = draw(st.sampled_from(kinds))
        c = draw(floats(*centre))
        w = draw(floats(*width))
        lo[i], hi[i] = c - 0.5 * w, c + 0.5 * w
        if kind == "lo_inf":
            lo[i] = -np.inf
        elif kind == "hi_inf":
            hi[i] = np.inf
        elif kind == "free":
            lo[i], hi[i] = -np.inf, np.inf
        elif kind == "equal":
            hi[i] = lo[i]
    return lo, hi


@st.composite
def point_in_box(draw, lo, hi, spare=(-2.0, 2.0)):
    """A point of [lo, hi] (an infinite side is replaced by ``spare``); drawn fractions 0 and 1
    put it exactly on a bound."""
    n = len(lo)
    t = np.asarray(draw(arrays((n,), 0.0, 1.0)))
    a = np.where(np.isfinite(lo), lo, np.minimum(spare[0], np.where(np.isfinite(hi), hi, spare[0])))
    b = np.where(np.isfinite(hi), hi, np.maximum(spare[1], a))
    return np.clip(a + t * (b - a), lo, hi)
