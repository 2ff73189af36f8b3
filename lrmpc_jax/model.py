"""Continuous-time models ``f(x, u, w, theta)`` with an output map.

A :class:`Model` bundles the right-hand side, the output map and the sizes.
Everything downstream (integrator, sensitivities, controllers, simulator) only
uses this interface, so any user ODE with the signature
``rhs(x: [nx], u: scalar, w: [nw], theta: [ntheta]) -> [nx]`` and
``output(x: [nx]) -> scalar`` works, not just the Droop model.

The Droop photobioreactor (paper eqs. (68)-(73), SPEC section 1)::

    dX/dt = mu(Q, I) X - D X
    dQ/dt = rho(S) - mu(Q, I) Q
    dS/dt = (S_in - S) D - rho(S) X
    rho(S) = rho_m S / (S + K_s);  mu = mu_bar (1 - K_Q/Q) I / (I + K_sI + I^2/K_iI)

with x = [X, Q, S], u = D, w = [S_in, I], theta = [rho_m, K_s, mu_bar, K_Q, K_sI, K_iI].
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


# ----------------------------------------------------------------------------- Droop

#: Table I of the paper: [rho_m, K_s, mu_bar, K_Q, K_sI, K_iI].
DROOP_THETA_NOM = (9.3, 0.105, 2.0, 1.8, 150.0, 2000.0)
DROOP_THETA_NAMES = ("rho_m", "K_s", "mu_bar", "K_Q", "K_sI", "K_iI")


def droop_light_factor(I, K_sI, K_iI):
    """Haldane light response mu_I(I) = I / (I + K_sI + I^2/K_iI)."""
    return I / (I + K_sI + I * I / K_iI)


def droop_rhs(x, u, w, theta):
    """Droop model right-hand side; x = [X, Q, S], u = D, w = [S_in, I]."""
    X, Q, S = x[0], x[1], x[2]
    S_in, I = w[0], w[1]
    rho_m, K_s, mu_bar, K_Q, K_sI, K_iI = (theta[i] for i in range(6))
    rho = rho_m * S / (S + K_s)
    mu = mu_bar * (1.0 - K_Q / Q) * droop_light_factor(I, K_sI, K_iI)
    return jnp.stack([mu * X - u * X, rho - mu * Q, (S_in - S) * u - rho * X])


def droop_output(x):
    """Output y = X (biomass)."""
    return x[0]


DROOP = Model(
    rhs=droop_rhs,
    output=droop_output,
    nx=3,
    nw=2,
    ntheta=6,
    state_names=("X", "Q", "S"),
    theta_names=DROOP_THETA_NAMES,
    w_names=("S_in", "I"),
    state_lower=(0.0, 0.0, 0.0),
    state_strict=(False, True, False),
    # X grows with rho_m, mu_bar, K_iI and falls with K_s, K_Q, K_sI (SPEC section 3).
    theta_increases_output=(1, -1, 1, -1, -1, 1),
    measured_output_index=0,
    name="droop",
)
