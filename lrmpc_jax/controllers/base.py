"""Shared controller machinery: warm starts, input checks, the safe fallback.

Every MPC controller is an immutable pytree (problem data traced, options
static) with::

    solve(x, u_ref, y_ref, w=None, warm=None) -> <Name>Solution

``solve`` is pure and jit/vmap-able: it validates concrete inputs at the public
boundary and then calls the jitted ``solve_core``. ``warm`` may be ``None``
(start from the clipped ``u_ref``), an [Np] input sequence used as given, or the
previous sample's solution, which is shifted one sample (Remark 3 of the paper:
u_{k+1..k+Np-1} of the previous optimum, the last entry repeated).

Safe fallback (documented contract): when a solve produces a non-finite value,
the controller returns ``u = clip(u_ref)``, sets ``fallback=True`` and reports
``status == RESULTS.NONFINITE``; ``u`` is therefore always finite and inside the
bounds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks
from ..sensitivity import check_mpc_inputs


def shift(u):
    """Shift an input sequence one sample ahead, repeating the last entry."""
    return jnp.concatenate([u[1:], u[-1:]])


def warm_u(warm, u_ref, u_min, u_max):
    """The initial input sequence implied by ``warm`` (see module docstring)."""
    if warm is None:
        u0 = u_ref
    elif hasattr(warm, "u"):
        u0 = shift(warm.u)
    else:
        u0 = jnp.asarray(warm, jnp.float64)
    return jnp.clip(u0, u_min, u_max)


class ControllerMixin:
    """``solve`` with checks; subclasses implement ``solve_core(x, u_ref, y_ref, w, warm)``."""

    def solve(self, x, u_ref, y_ref, w=None, warm=None):
        """Solve the MPC problem at state ``x``.

        Args:
            x: [nx] current (measured) state.
            u_ref: [Np] input reference over the horizon.
            y_ref: [Np] output reference for y_{k+1..k+Np}.
            w: [nw] exogenous inputs of the model (default ``prob.w``).
            warm: ``None``, an [Np] initial guess, or the previous solution (shifted).

        Returns:
            the controller's solution pytree (``u`` [Np], ``converged``, ...).
        """
        prob = self.prob
        check_mpc_inputs(prob, x, u_ref, y_ref, w)
        if warm is not None and not hasattr(warm, "u") and _checks.is_concrete(warm):
            _checks.check_array("warm", warm, (prob.Np,))
        return _jit_solve(self, _f64(x), _f64(u_ref), _f64(y_ref), _f64(w), warm)

    def init_warm(self, u_ref):
        """Initial warm-start for a closed loop (the clipped reference)."""
        return jnp.clip(u_ref, self.prob.u_min, self.prob.u_max)


def _f64(a):
    """``a`` as a float64 array: float64 JAX arrays pass through without a copy,
    anything else becomes a NumPy array (``jit`` transfers it faster than
    ``jnp.asarray`` would)."""
    if a is None or (isinstance(a, jax.Array) and a.dtype == jnp.float64):
        return a
    if isinstance(a, jax.core.Tracer):
        return jnp.asarray(a, jnp.float64)
    return np.asarray(a, np.float64)


@jax.jit
def _jit_solve(ctrl, x, u_ref, y_ref, w, warm):
    return ctrl.solve_core(x, u_ref, y_ref, w, warm)


def fallback(ok, u, u_ref, u_min, u_max):
    """``u`` where ``ok`` else the safe input ``clip(u_ref)``."""
    return jnp.where(ok, u, jnp.clip(u_ref, u_min, u_max))
