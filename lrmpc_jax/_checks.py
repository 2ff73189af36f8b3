"""Input validation at the public boundary.

Checks run only on concrete values: under ``jit``/``vmap`` the arguments are
tracers and the checks are skipped (the jitted cores report problems through
status codes instead). Every error names the argument and what was expected.
"""

from __future__ import annotations

import jax
import numpy as np


def is_concrete(*xs) -> bool:
    for x in jax.tree_util.tree_leaves(xs):
        if isinstance(x, jax.core.Tracer):
            return False
    return True


def check_array(name, x, shape=None, *, finite=True, ndim=None):
    """Validate an array-like; return it as a float64 numpy array (or the tracer)."""
    if x is None:
        raise ValueError(f"`{name}` must be an array, got None")
    if not is_concrete(x):
        return x
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"`{name}` must be a real numeric array, got {type(x).__name__}") from e
    if ndim is not None and a.ndim != ndim:
        raise ValueError(f"`{name}` must have {ndim} dimension(s), got shape {a.shape}")
    if shape is not None:
        shape = tuple(shape)
        if a.shape != shape:
            raise ValueError(f"`{name}` must have shape {shape}, got {a.shape}")
    if finite and not np.all(np.isfinite(a)):
        raise ValueError(f"`{name}` must be finite (no NaN/inf), got {a}")
    return a


def check_psd(name, M, *, strict=True):
    if not is_concrete(M):
        return M
    M = np.asarray(M, dtype=np.float64)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"`{name}` must be a square matrix, got shape {M.shape}")
    if not np.allclose(M, M.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(M).max())):
        raise ValueError(f"`{name}` must be symmetric")
    ev = np.linalg.eigvalsh(M)
    scale = max(1.0, np.abs(ev).max())
    if strict and ev.min() <= 1e-14 * scale:
        raise ValueError(f"`{name}` must be positive definite, smallest eigenvalue {ev.min():.3g}")
    if not strict and ev.min() < -1e-12 * scale:
        raise ValueError(f"`{name}` must be positive semidefinite, smallest eigenvalue {ev.min():.3g}")
    return M


def check_bounds(lo_name, lo, hi_name, hi, *, strict=True):
    if not is_concrete(lo, hi):
        return
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    bad = lo >= hi if strict else lo > hi
    if np.any(bad):
        rel = "<" if strict else "<="
        raise ValueError(f"`{lo_name}` must be {rel} `{hi_name}` elementwise, got {lo} and {hi}")
