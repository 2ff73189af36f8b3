"""The paper's day/night light profile for the plant (its light-disturbance scenario)."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from .problem import I_OPT_PAPER

__all__ = ["DayNightLight", "day_night_light"]


@dataclasses.dataclass(frozen=True)
class DayNightLight:
    """The day/night plant light I(t) = amplitude max(0, sin(2 pi t))^2 + base (t in days).

    A pytree (``amplitude`` and ``base`` are array leaves): passed as ``light=`` to
    :func:`lrmpc_jax.simulate` it is a *traced* argument, so profiles that differ only in
    their numbers share one compiled closed loop. ``DayNightLight(amplitude=0.0)`` is the
    constant light ``base`` (the model's I_opt by default): bit-for-bit the same plant as no
    profile, which lets a study run its constant-light and day/night scenarios with one
    program (``lrmpc reproduce`` does). A plain function ``t -> I`` works too, but is a
    static argument: each distinct function compiles its own loop.

    Examples:
        >>> import lrmpc_jax as lj
        >>> float(lj.DayNightLight(base=500.0)(0.25)), float(lj.DayNightLight(amplitude=0.0, base=500.0)(0.25))
        (780.0, 500.0)
    """

    amplitude: Any = 280.0
    base: Any = None

    def __post_init__(self):
        base = I_OPT_PAPER if self.base is None else self.base
        object.__setattr__(self, "base", base)

    def __call__(self, t):
        return self.amplitude * jnp.maximum(0.0, jnp.sin(2.0 * jnp.pi * t)) ** 2 + self.base


jax.tree_util.register_dataclass(DayNightLight, data_fields=["amplitude", "base"], meta_fields=[])

#: the paper's profile, I(t) = 280 max(0, sin(2 pi t))^2 + I_opt (a :class:`DayNightLight`)
day_night_light = DayNightLight()
