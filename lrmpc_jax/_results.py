"""Status codes reported by the solvers (inside jit: integers, never exceptions).

Follows the diffrax/optimistix ``RESULTS`` idea without an Equinox dependency:
plain ``int32`` codes, combined with :func:`worst`, and a message per code
that says what to change.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["SUCCESSFUL", "MAX_STEPS_REACHED", "NONFINITE", "QP_NOT_CONVERGED", "LINESEARCH_FAILED", "INFEASIBLE",
    "MESSAGES", "message", "select", "worst"]

SUCCESSFUL = 0
MAX_STEPS_REACHED = 1
NONFINITE = 2
QP_NOT_CONVERGED = 3
LINESEARCH_FAILED = 4
INFEASIBLE = 5

MESSAGES = {
    SUCCESSFUL: "successful",
    MAX_STEPS_REACHED: "the outer iteration limit was reached before the tolerance; "
    "try increasing `maxiter` (or loosen `tol`).",
    NONFINITE: "a non-finite value (NaN/inf) appeared; the safe fallback input was "
    "applied. Check the state and references for non-physical values.",
    QP_NOT_CONVERGED: "the box QP did not reach its KKT tolerance; try increasing "
    "the QP `maxiter`.",
    LINESEARCH_FAILED: "the line search found no decrease; the problem may be badly "
    "scaled or the tolerance too tight.",
    INFEASIBLE: "the constraints are infeasible (no point satisfies them all); check the "
    "bounds and the constraint rows for conflicts.",
}


def message(code) -> str:
    """Human-readable message of a status code (concrete int or 0-d array)."""
    return MESSAGES.get(int(code), f"unknown status {int(code)}")


def select(*cases, default=SUCCESSFUL):
    """The status code of the first true condition, in priority order.

    ``cases`` are ``(condition, code)`` pairs (conditions: bool scalars or arrays,
    traced or not); ``default`` applies when none holds. Every solver here builds
    its ``status`` with this one function, e.g.::

        status = RESULTS.select((~finite, NONFINITE), (~qp_ok, QP_NOT_CONVERGED))
    """
    out = jnp.asarray(default, dtype=jnp.int32)
    for cond, code in reversed(cases):
        out = jnp.where(cond, jnp.asarray(code, jnp.int32), out)
    return out


def worst(*codes):
    """Combine status codes: the first non-successful one (by severity order)."""
    out = jnp.asarray(SUCCESSFUL, dtype=jnp.int32)
    for c in codes:
        c = jnp.asarray(c, dtype=jnp.int32)
        out = jnp.where(out == SUCCESSFUL, c, out)
    return out
