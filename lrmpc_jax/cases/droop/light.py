"""The paper's day/night light profile for the plant (its light-disturbance scenario)."""

from __future__ import annotations

import jax.numpy as jnp

from .problem import I_OPT_PAPER

__all__ = ["day_night_light"]


def day_night_light(t, amplitude=280.0, base=None):
    """The paper's day/night plant light I(t) = 280 max(0, sin(2 pi t))^2 + I_opt (t in days)."""
    base = I_OPT_PAPER if base is None else base
    return amplitude * jnp.maximum(0.0, jnp.sin(2.0 * jnp.pi * t)) ** 2 + base
