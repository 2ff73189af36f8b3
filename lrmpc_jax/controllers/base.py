"""The controller contract, shared by every MPC controller of the package.

Every controller is an immutable pytree (problem data traced, options static)
deriving from :class:`Controller`, and provides:

``solve_core(x, u_ref, y_ref, w, warm) -> Solution``
    the jittable, vmappable solve (no input checks; status codes instead of
    exceptions);
``solve(x, u_ref, y_ref, w=None, warm=None)``
    the same behind the public-boundary checks (a ``ValueError`` naming the
    argument), jitted;
``init_warm(u_ref) -> Solution``
    the "previous solution" a closed loop starts from (no solve: built from the
    reference, see below); the simulator passes it as ``warm`` at sample 0;
``differentiable``
    a class-level flag: whether gradients of ``solve_core`` with respect to the
    problem data (weights, state, references) are meaningful (tuning reads it).

The solution pytree of every controller starts with the same six fields, in
this order and with the same meaning:

* ``u`` ([Np], or [Np, nu] for several inputs): the input sequence, always
  finite and inside [u_min, u_max];
* ``value``: the cost the controller minimised at ``u`` (NMPC: the nominal
  tracking cost; RNMPC: the worst-case scenario cost; LRMPC: the robust min-max
  value of the linearised problem);
* ``converged``: the method met its tolerance (and nothing failed);
* ``status``: an int32 code of :mod:`lrmpc_jax._results`;
* ``fallback``: the safe input was applied (below);
* ``iterations``: outer iterations of the controller's method (NMPC: Gauss-Newton
  SQP iterations; RNMPC: minimax SQP iterations; LRMPC: evaluations of the
  bilevel objective J(lambda) by the lambda search, each one box QP).

followed by controller-specific fields. ``warm`` may be ``None`` (start from the
clipped ``u_ref``), an [Np] input sequence used as given, or a previous
solution, which is shifted one sample (Remark 3 of the paper: u_{k+1..k+Np-1} of
the previous optimum, the last entry repeated).

Safe fallback (documented contract): when a solve produces a non-finite value,
the controller returns ``u = clip(u_ref)``, sets ``fallback=True`` and reports
``status == RESULTS.NONFINITE``; ``u`` is therefore always finite and inside the
bounds.

Options shared by the controllers have one name and meaning: ``maxiter`` (the
outer iteration limit of ``iterations`` above) and ``tol`` (the relative
stopping tolerance of the outer method), validated by :func:`check_options`.
"""

from __future__ import annotations

import abc
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks, program_store
from ..compile_options import FAST_COMPILE, at_top_level
from ..sensitivity import check_mpc_inputs

__all__ = ["COMMON_FIELDS", "shift", "warm_u", "warm_from_reference", "check_options", "Controller", "fallback"]

#: the fields every controller solution starts with, in this order
COMMON_FIELDS = ("u", "value", "converged", "status", "fallback", "iterations")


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


def warm_from_reference(u_ref):
    """The input sequence of :meth:`Controller.init_warm`: ``[u_ref[0], u_ref[0..Np-2]]``.

    Shifting it (as every warm start does) gives ``[u_ref[0..Np-2], u_ref[Np-2]]``:
    the reference window itself up to its last entry, i.e. the solution the loop
    would have had one sample earlier had it followed the reference.
    """
    u_ref = jnp.asarray(u_ref, jnp.float64)
    return jnp.concatenate([u_ref[:1], u_ref[:-1]])


def check_options(obj, *, ints=("maxiter",), positives=("tol",)) -> None:
    """Validate the shared options of a controller (``ValueError`` naming the option).

    ``ints``: attributes that must be integers >= 1 (``None`` allowed where the
    controller documents a default); ``positives``: finite numbers > 0.
    """
    for name in ints:
        v = getattr(obj, name, None)
        if v is None:
            continue
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"`{name}` must be an integer >= 1, got {v!r}")
    for name in positives:
        v = getattr(obj, name, None)
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not (math.isfinite(v) and v > 0):
            raise ValueError(f"`{name}` must be a finite number > 0, got {v!r}")


class Controller(abc.ABC):
    """Abstract base of the MPC controllers (see the module docstring for the contract)."""

    #: whether gradients through ``solve_core`` are meaningful (tuning requires it)
    differentiable: ClassVar[bool] = False

    @abc.abstractmethod
    def solve_core(self, x, u_ref, y_ref, w=None, warm=None, u_prev=None):
        """The jittable solve: ``x`` [nx], ``u_ref`` in ``prob.u_shape``, ``y_ref`` in
        ``prob.y_shape``, ``w`` [nw] or None, ``warm`` as in the module docstring,
        ``u_prev`` the input applied at the previous sample (used by the input-rate
        penalty ``prob.R``; default ``u_ref[0]``). Returns the solution pytree."""

    @abc.abstractmethod
    def init_warm(self, u_ref):
        """A solution pytree to pass as ``warm`` at a loop's first sample (no solve):
        its ``u`` is :func:`warm_from_reference` ``(u_ref)``, every other field a
        documented neutral value."""

    def solve(self, x, u_ref, y_ref, w=None, warm=None, u_prev=None):
        """Solve the MPC problem at state ``x`` (checked, jitted).

        Args:
            x: [nx] current (measured) state.
            u_ref: input reference over the horizon, [Np] for one input, else [Np, nu].
            y_ref: output reference for y_{k+1..k+Np}, [Np] for one output, else [Np, ny].
            w: [nw] exogenous inputs of the model (default ``prob.w``).
            warm: ``None``, an initial guess shaped like ``u_ref``, or the previous
                solution (shifted).
            u_prev: the input applied at the previous sample (scalar or [nu]), for the
                input-rate penalty ``prob.R`` (default ``u_ref[0]``).

        Returns:
            the controller's solution pytree (``u`` [Np], ``converged``, ...).

        Raises:
            ValueError: an argument of the wrong shape, non-finite, or a non-physical state.
        """
        prob = self.prob
        check_mpc_inputs(prob, x, u_ref, y_ref, w)
        if warm is not None and not hasattr(warm, "u") and _checks.is_concrete(warm):
            _checks.check_array("warm", warm, prob.u_shape)
        if u_prev is not None and _checks.is_concrete(u_prev):
            _checks.check_array("u_prev", u_prev, () if prob.model.nu == 1 else (prob.model.nu,))
        run = _jit_solve if at_top_level() else _jit_solve_nested
        return program_store.call(run, self, _f64(x), _f64(u_ref), _f64(y_ref), _f64(w), warm, _f64(u_prev))

    def _common(self, u, value, converged, status, fallback, iterations):
        """The six common fields as a dict (type-normalised)."""
        return dict(u=u, value=jnp.asarray(value, jnp.float64), converged=jnp.asarray(converged, bool),
                    status=jnp.asarray(status, jnp.int32), fallback=jnp.asarray(fallback, bool),
                    iterations=jnp.asarray(iterations, jnp.int32))


#: kept for code written against the first releases
ControllerMixin = Controller


def _f64(a):
    """``a`` as a float64 array: float64 JAX arrays pass through without a copy,
    anything else becomes a NumPy array (``jit`` transfers it faster than
    ``jnp.asarray`` would)."""
    if a is None or (isinstance(a, jax.Array) and a.dtype == jnp.float64):
        return a
    if isinstance(a, jax.core.Tracer):
        return jnp.asarray(a, jnp.float64)
    return np.asarray(a, np.float64)


def _solve(ctrl, x, u_ref, y_ref, w, warm, u_prev):
    return ctrl.solve_core(x, u_ref, y_ref, w, warm, u_prev)


#: ``ctrl.solve`` at top level: compiled with the fast-compiling emitters (lrmpc_jax.compile_options)
_jit_solve = program_store.jit(_solve, compiler_options=FAST_COMPILE)
#: ``ctrl.solve`` inside a user's jit/vmap/grad (a nested jit may not carry compiler options)
_jit_solve_nested = jax.jit(_solve)


def fallback(ok, u, u_ref, u_min, u_max):
    """``u`` where ``ok`` else the safe input ``clip(u_ref)``."""
    return jnp.where(ok, u, jnp.clip(u_ref, u_min, u_max))
