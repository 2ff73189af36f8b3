"""The Droop photobioreactor model (the paper's eqs. (68)-(73))::

    dX/dt = mu(Q, I) X - D X
    dQ/dt = rho(S) - mu(Q, I) Q
    dS/dt = (S_in - S) D - rho(S) X
    rho(S) = rho_m S / (S + K_s);  mu = mu_bar (1 - K_Q/Q) I / (I + K_sI + I^2/K_iI)

with x = [X, Q, S], u = D, w = [S_in, I], theta = [rho_m, K_s, mu_bar, K_Q, K_sI, K_iI].
"""

from __future__ import annotations

import jax.numpy as jnp

from ...model import Model

__all__ = ["DROOP_THETA_NOM", "DROOP_THETA_NAMES", "droop_light_factor", "droop_rhs", "droop_output", "DROOP"]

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
    # X grows with rho_m, mu_bar, K_iI and falls with K_s, K_Q, K_sI.
    theta_increases_output=(1, -1, 1, -1, -1, 1),
    measured_output_index=0,
    theta_positive=True,
    name="droop",
)
