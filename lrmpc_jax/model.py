"""Continuous-time models ``f(x, u, w, theta)`` with an output map.

A :class:`Model` bundles the right-hand side, the output map and the sizes.
Everything downstream (integrator, sensitivities, controllers, simulator) only
uses this interface, so any user ODE with the signature
``rhs(x: [nx], u: scalar, w: [nw], theta: [ntheta]) -> [nx]`` and
``output(x: [nx]) -> scalar`` works. The paper's Droop photobioreactor is one
such model, in :mod:`lrmpc_jax.cases.droop`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional, Tuple

import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class Model:
    """A single-input single-output ODE model (hashable, used as a static field).

    Attributes:
        rhs: ``rhs(x [nx], u scalar, w [nw], theta [ntheta]) -> dx/dt [nx]``.
        output: ``output(x [nx]) -> y`` scalar.
        nx, nw, ntheta: sizes.
        state_names, theta_names, w_names: labels for plots and errors.
        state_lower: elementwise lower limits of a physical state (``-inf`` for none).
        state_strict: which lower limits are strict (``Q > 0``) rather than ``>=``.
        theta_increases_output: optional signs (+1/-1) per parameter telling in which
            direction the output grows (used by the RNMPC "extremes" scenarios).
        measured_output_index: which state entry the noisy measurement replaces.
        theta_positive: the parameters are physical only when > 0 (drawn or given
            plant parameters are then checked).
        name: a label for reports (nothing in the library branches on it).
    """

    rhs: Callable
    output: Callable
    nx: int
    nw: int
    ntheta: int
    state_names: Tuple[str, ...] = ()
    theta_names: Tuple[str, ...] = ()
    w_names: Tuple[str, ...] = ()
    state_lower: Tuple[float, ...] = ()
    state_strict: Tuple[bool, ...] = ()
    theta_increases_output: Optional[Tuple[int, ...]] = None
    measured_output_index: int = 0
    theta_positive: bool = False
    name: str = "model"

    def check_state(self, name: str, x) -> None:
        """Raise ``ValueError`` if the concrete state ``x`` is non-physical."""
        x = np.asarray(x, dtype=np.float64)
        lower = self.state_lower or (-np.inf,) * self.nx
        strict = self.state_strict or (False,) * self.nx
        names = self.state_names or tuple(f"x[{i}]" for i in range(self.nx))
        if x.shape[-1:] != (self.nx,):
            raise ValueError(f"`{name}` must have {self.nx} state entries, got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"`{name}` must be finite (no NaN/inf), got {x}")
        for i in range(self.nx):
            vals, lo = x[..., i], lower[i]
            bad = not np.all(vals > lo) if strict[i] else bool(np.any(vals < lo))
            if bad:
                rel = ">" if strict[i] else ">="
                raise ValueError(
                    f"`{name}` is non-physical: {names[i]} must be {rel} {lo}, got {vals}"
                )
