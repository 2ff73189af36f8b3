"""The MPC problem description: an immutable pytree.

Array fields (weights, bounds, parameters, exogenous inputs) are pytree
*data*, so they can be traced (e.g. differentiated by the tuning loop); the
model, the horizon and the sampling/integration steps are *static* metadata
(they fix shapes and loop lengths: changing them recompiles).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from .model import Model

@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """MPC problem (the paper's is :func:`lrmpc_jax.paper_problem`).

    Attributes:
        model: the :class:`~lrmpc_jax.model.Model` (static).
        Np: prediction horizon in samples (static).
        Ts: sampling period, in the model's time unit (static).
        Td: RK4 step, same unit (static); ``Ts / Td`` must be an integer.
        V: [Np, Np] input weight (SPD).
        W: [Np, Np] output weight (SPD).
        u_min, u_max: scalar input bounds (the same at every horizon step).
        theta_nom: [ntheta] nominal parameters (centre of the box).
        dtheta_max: [ntheta] half-widths of the parameter box.
        w: [nw] exogenous inputs the controller's model uses.
        x0: [nx] initial plant state.
        references: optional ``references(prob, steps) -> (u_ref, y_ref, ...)``
            giving the problem's default reference sequences of length
            ``steps + Np`` (static); :func:`~lrmpc_jax.monte_carlo` and
            :func:`~lrmpc_jax.tune` use it when no references are passed.
    """

    model: Model
    Np: int
    Ts: float
    Td: float
    V: Any
    W: Any
    u_min: Any
    u_max: Any
    theta_nom: Any
    dtheta_max: Any
    w: Any
    x0: Any
    references: Optional[Callable] = None

    # ------------------------------------------------------------------ derived
    @property
    def n_sub(self) -> int:
        """RK4 steps per sample, ``Ts / Td``."""
        return int(round(self.Ts / self.Td))

    @property
    def theta_lo(self):
        return self.theta_nom - self.dtheta_max

    @property
    def theta_hi(self):
        return self.theta_nom + self.dtheta_max

    def replace(self, **changes) -> "Problem":
        """A validated copy with some fields changed (e.g. ``prob.replace(Np=10)``).

        Changing ``Np`` without giving ``V``/``W`` resizes them to identities
        scaled like the current diagonal mean.
        """
        if "Np" in changes:
            Np = changes["Np"]
            if not isinstance(Np, (int, np.integer)) or isinstance(Np, bool) or Np < 1:
                raise ValueError(f"`Np` must be an integer >= 1, got {Np!r}")
            for k in ("V", "W"):
                if k not in changes:
                    cur = getattr(self, k)
                    if _checks.is_concrete(cur) and np.shape(cur) != (Np, Np):
                        changes[k] = float(np.mean(np.diag(np.asarray(cur)))) * np.eye(Np)
        return make_problem(**{**{f.name: getattr(self, f.name) for f in dataclasses.fields(self)}, **changes})


jax.tree_util.register_dataclass(
    Problem,
    data_fields=["V", "W", "u_min", "u_max", "theta_nom", "dtheta_max", "w", "x0"],
    meta_fields=["model", "Np", "Ts", "Td", "references"],
)


def make_problem(
    *,
    model: Model,
    Np: int,
    Ts: float,
    Td: float,
    V,
    W,
    u_min,
    u_max,
    theta_nom,
    dtheta_max,
    w,
    x0,
    references: Optional[Callable] = None,
) -> Problem:
    """Build and validate a :class:`Problem` (raises ``ValueError`` naming the field)."""
    if not isinstance(model, Model):
        raise ValueError(f"`model` must be a lrmpc_jax.Model, got {type(model).__name__}")
    if not isinstance(Np, (int, np.integer)) or isinstance(Np, bool) or Np < 1:
        raise ValueError(f"`Np` must be an integer >= 1, got {Np!r}")
    Np = int(Np)
    for name, val in (("Ts", Ts), ("Td", Td)):
        if not isinstance(val, (int, float, np.floating)) or not np.isfinite(val) or val <= 0:
            raise ValueError(f"`{name}` must be a positive finite number (the model's time unit), got {val!r}")
    ratio = Ts / Td
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        raise ValueError(
            f"`Ts` must be an integer multiple of `Td` (RK4 steps per sample), got Ts/Td = {ratio!r}"
        )
    arrays = dict(V=V, W=W, u_min=u_min, u_max=u_max, theta_nom=theta_nom, dtheta_max=dtheta_max, w=w, x0=x0)
    if _checks.is_concrete(arrays):
        _checks.check_array("V", V, (Np, Np))
        _checks.check_array("W", W, (Np, Np))
        _checks.check_psd("V", V, strict=False)
        _checks.check_psd("W", W, strict=True)
        _checks.check_array("u_min", u_min, ())
        _checks.check_array("u_max", u_max, ())
        _checks.check_bounds("u_min", u_min, "u_max", u_max)
        _checks.check_array("theta_nom", theta_nom, (model.ntheta,))
        _checks.check_array("dtheta_max", dtheta_max, (model.ntheta,))
        if np.any(np.asarray(dtheta_max) < 0):
            raise ValueError(f"`dtheta_max` must be >= 0, got {dtheta_max}")
        _checks.check_array("w", w, (model.nw,))
        _checks.check_array("x0", x0, (model.nx,))
        model.check_state("x0", x0)
    if references is not None and not callable(references):
        raise ValueError(f"`references` must be None or a function (prob, steps) -> (u_ref, y_ref), "
                         f"got {type(references).__name__}")

    def as_f64(a):
        return jnp.asarray(a, dtype=jnp.float64)

    return Problem(
        model=model,
        Np=Np,
        Ts=float(Ts),
        Td=float(Td),
        references=references,
        **{k: as_f64(v) for k, v in arrays.items()},
    )


def growth_extremes(prob: Problem):
    """The two corners of the parameter box at which the output grows fastest / slowest.

    Uses the model's ``theta_increases_output`` signs: the first corner puts every
    parameter at the bound that increases the output, the second is its mirror
    image through theta_nom. The RNMPC ``"extremes"`` scenario set.

    Raises:
        ValueError: the model defines no ``theta_increases_output`` signs.
    """
    signs = prob.model.theta_increases_output
    if signs is None:
        raise ValueError("the model defines no `theta_increases_output` signs")
    hi = prob.theta_nom + jnp.asarray(signs, dtype=jnp.float64) * prob.dtheta_max
    return hi, 2.0 * prob.theta_nom - hi
