"""Continuous-time models ``f(x, u, w, theta)`` with an output map.

A :class:`Model` bundles the right-hand side, the output map and the sizes.
Everything downstream (integrator, sensitivities, controllers, simulator) only
uses this interface, so any user ODE with the signature
``rhs(x: [nx], u: [nu], w: [nw], theta: [ntheta]) -> [nx]`` and
``output(x: [nx]) -> [ny]`` works. With one input (``nu = 1``) ``u`` is a
scalar, with one output (``ny = 1``) ``output`` returns a scalar: the paper's
single-input single-output case keeps its scalar signature. The paper's Droop photobioreactor is one
such model, in :mod:`lrmpc_jax.cases.droop`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Optional, Union

import numpy as np

__all__ = ["Model"]


@dataclasses.dataclass(frozen=True)
class Model:
    """An ODE model with its output map (hashable, used as a static field).

    Attributes:
        rhs: ``rhs(x [nx], u, w [nw], theta [ntheta]) -> dx/dt [nx]``, ``u`` a scalar
            when ``nu == 1`` and an [nu] vector otherwise.
        output: ``output(x [nx]) -> y``, a scalar when ``ny == 1``, else [ny].
        nx, nw, ntheta: sizes.
        nu, ny: numbers of inputs and outputs (default 1 each).
        state_names, theta_names, w_names: labels for plots and errors.
        state_lower: elementwise lower limits of a physical state (``-inf`` for none).
        state_strict: which lower limits are strict (``Q > 0``) rather than ``>=``.
        theta_increases_output: optional signs (+1/-1) per parameter telling in which
            direction the output grows (used by the RNMPC "extremes" scenarios).
        measured_output_index: which state entry the noisy measurement replaces in
            what the controller sees (an int for ``ny == 1``; a tuple of ``ny``
            state indices when the outputs are states; ``None``: the controller sees
            the exact state, the noise only enters the recorded measurements).
        theta_positive: the parameters are physical only when > 0 (drawn or given
            plant parameters are then checked).
        name: a label for reports (nothing in the library branches on it).
    """

    rhs: Callable
    output: Callable
    nx: int
    nw: int
    ntheta: int
    nu: int = 1
    ny: int = 1
    state_names: tuple[str, ...] = ()
    theta_names: tuple[str, ...] = ()
    w_names: tuple[str, ...] = ()
    state_lower: tuple[float, ...] = ()
    state_strict: tuple[bool, ...] = ()
    theta_increases_output: Optional[tuple[int, ...]] = None
    measured_output_index: Optional[Union[int, tuple[int, ...]]] = 0
    theta_positive: bool = False
    name: str = "model"

    def __post_init__(self):
        for name in ("nx", "nw", "ntheta", "nu", "ny"):
            v = getattr(self, name)
            lo = 0 if name in ("nw", "ntheta") else 1
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
                raise ValueError(f"`{name}` must be an integer >= {lo}, got {v!r}")
        if not callable(self.rhs) or not callable(self.output):
            raise ValueError("`rhs` and `output` must be functions")
        mi = self.measured_output_index
        if isinstance(mi, tuple) and (len(mi) != self.ny or not all(0 <= i < self.nx for i in mi)):
            raise ValueError(f"`measured_output_index` must hold {self.ny} state indices < {self.nx}, got {mi!r}")
        if isinstance(mi, (int, np.integer)) and not 0 <= mi < self.nx:
            raise ValueError(f"`measured_output_index` must be a state index < {self.nx}, got {mi!r}")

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
