"""The MPC problem description: an immutable pytree.

Array fields (weights, bounds, parameters, exogenous inputs) are pytree
*data*, so they can be traced (e.g. differentiated by the tuning loop); the
model, the horizon and the sampling/integration steps are *static* metadata
(they fix shapes and loop lengths: changing them recompiles).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from .model import Model

__all__ = ["Problem", "make_problem", "block_weights", "growth_extremes"]


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """MPC problem (the paper's is :func:`lrmpc_jax.paper_problem`).

    Attributes:
        model: the :class:`~lrmpc_jax.model.Model` (static).
        Np: prediction horizon in samples (static).
        Ts: sampling period, in the model's time unit (static).
        Td: RK4 step, same unit (static); ``Ts / Td`` must be an integer.
        V: [Np nu, Np nu] input weight (PSD) on the stage-major input sequence
            (u_{k,1..nu}, u_{k+1,1..nu}, ...); [Np, Np] for one input.
        W: [Np ny, Np ny] output weight (SPD) on the stage-major outputs.
        u_min, u_max: input bounds, the same at every horizon step: scalars for one
            input, [nu] otherwise.
        theta_nom: [ntheta] nominal parameters (centre of the box).
        dtheta_max: [ntheta] half-widths of the parameter box.
        w: [nw] exogenous inputs the controller's model uses.
        x0: [nx] initial plant state.
        R: optional [nu, nu] PSD input-rate weight: the cost gets
            sum_j (u_{k+j} - u_{k+j-1})' R (u_{k+j} - u_{k+j-1}), u_{k-1} the input
            applied at the previous sample (``solve(..., u_prev=...)``); ``None``: none.
        x_min, x_max: [nx] bounds on the predicted states x_{k+1..k+Np} (``-inf`` /
            ``+inf`` entries: none); ``None``: no state constraints.
        y_min, y_max: [ny] bounds on the predicted outputs, likewise.
        x_soft, y_soft: [nx] / [ny] exact-penalty weights of soft constraints
            (0: hard), the same for both bounds of an entry, or [2, nx] / [2, ny]
            (lower-bound weights, upper-bound weights); see the theory page.
        du_min, du_max: optional [nu] bounds on the input moves u_{k+j} - u_{k+j-1}
            (hard; u_{k-1} = ``u_prev``); ``None``: none.
        constraint_layout: the rows of the state/output constraints of one stage
            (static): ``(kind, index, side, soft)`` with kind ``"x"`` or ``"y"``,
            side +1 for an upper and -1 for a lower bound, soft True for a soft row
            (weight > 0) and False for a hard one. Built by :func:`make_problem` from
            the finite bounds. The weights are data, not part of the layout: problems
            that differ only in their soft weights share every compiled program.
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
    R: Any = None
    x_min: Any = None
    x_max: Any = None
    y_min: Any = None
    y_max: Any = None
    x_soft: Any = None
    y_soft: Any = None
    du_min: Any = None
    du_max: Any = None
    constraint_layout: tuple = ()

    # ------------------------------------------------------------------ derived
    @property
    def n_sub(self) -> int:
        """RK4 steps per sample, ``Ts / Td``."""
        return int(round(self.Ts / self.Td))

    @property
    def nu(self) -> int:
        return self.model.nu

    @property
    def ny(self) -> int:
        return self.model.ny

    @property
    def u_shape(self) -> tuple:
        """Shape of an input sequence over the horizon: (Np,) for one input, else (Np, nu)."""
        return (self.Np,) if self.model.nu == 1 else (self.Np, self.model.nu)

    @property
    def y_shape(self) -> tuple:
        """Shape of an output sequence over the horizon: (Np,) for one output, else (Np, ny)."""
        return (self.Np,) if self.model.ny == 1 else (self.Np, self.model.ny)

    @property
    def u_lo(self):
        """Lower input bounds on the flat (stage-major) input sequence (a scalar for one input)."""
        return self.u_min if self.model.nu == 1 else jnp.tile(self.u_min, self.Np)

    @property
    def u_hi(self):
        """Upper input bounds on the flat input sequence (a scalar for one input)."""
        return self.u_max if self.model.nu == 1 else jnp.tile(self.u_max, self.Np)

    @property
    def has_rate_penalty(self) -> bool:
        return self.R is not None

    @property
    def has_state_constraints(self) -> bool:
        return self.x_min is not None or self.y_min is not None

    @property
    def has_rate_bounds(self) -> bool:
        return self.du_max is not None

    @property
    def constrained(self) -> bool:
        """State/output constraints or input-rate bounds: the controllers' constrained path."""
        return bool(self.constraint_layout) or self.du_max is not None

    @property
    def theta_lo(self):
        return self.theta_nom - self.dtheta_max

    @property
    def theta_hi(self):
        return self.theta_nom + self.dtheta_max

    def replace(self, **changes) -> Problem:
        """A validated copy with some fields changed (e.g. ``prob.replace(Np=10)``).

        Changing ``Np`` without giving ``V``/``W`` resizes them to identities
        scaled like the current diagonal mean.
        """
        if "Np" in changes:
            Np = changes["Np"]
            if not isinstance(Np, (int, np.integer)) or isinstance(Np, bool) or Np < 1:
                raise ValueError(f"`Np` must be an integer >= 1, got {Np!r}")
            for k, n in (("V", self.model.nu), ("W", self.model.ny)):
                if k not in changes:
                    cur = getattr(self, k)
                    if _checks.is_concrete(cur) and np.shape(cur) != (Np * n, Np * n):
                        changes[k] = float(np.mean(np.diag(np.asarray(cur)))) * np.eye(Np * n)
        return make_problem(**{**{f.name: getattr(self, f.name) for f in dataclasses.fields(self)}, **changes})


jax.tree_util.register_dataclass(
    Problem,
    data_fields=["V", "W", "u_min", "u_max", "theta_nom", "dtheta_max", "w", "x0", "R", "x_min", "x_max", "y_min",
                 "y_max", "x_soft", "y_soft", "du_min", "du_max"],
    meta_fields=["model", "Np", "Ts", "Td", "references", "constraint_layout"],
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
    R=None,
    x_min=None,
    x_max=None,
    y_min=None,
    y_max=None,
    x_soft=None,
    y_soft=None,
    du_min=None,
    du_max=None,
    constraint_layout=None,
) -> Problem:
    """Build and validate a :class:`Problem` (raises ``ValueError`` naming the field).

    See :class:`Problem` for the fields. Sizes come from the model: ``V`` is
    [Np nu, Np nu] and ``W`` [Np ny, Np ny] (see :func:`block_weights` for
    per-channel weights), ``u_min``/``u_max`` scalars (nu = 1) or [nu] (a scalar
    is broadcast). State/output bounds: give either side or both (the other
    defaults to -inf/+inf); soft weights default to 0 (hard).
    """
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
    nu, ny, nx = model.nu, model.ny, model.nx
    u_shape = () if nu == 1 else (nu,)
    if nu > 1 and _checks.is_concrete(u_min, u_max):
        u_min = np.broadcast_to(np.asarray(u_min, np.float64), (nu,)) if np.ndim(u_min) == 0 else u_min
        u_max = np.broadcast_to(np.asarray(u_max, np.float64), (nu,)) if np.ndim(u_max) == 0 else u_max
    du_min, du_max = _rate_bounds(du_min, du_max, nu)
    x_min, x_max, x_soft = _constraint_side("x", x_min, x_max, x_soft, nx)
    y_min, y_max, y_soft = _constraint_side("y", y_min, y_max, y_soft, ny)
    arrays = dict(V=V, W=W, u_min=u_min, u_max=u_max, theta_nom=theta_nom, dtheta_max=dtheta_max, w=w, x0=x0, R=R,
                  x_min=x_min, x_max=x_max, y_min=y_min, y_max=y_max, x_soft=x_soft, y_soft=y_soft,
                  du_min=du_min, du_max=du_max)
    if _checks.is_concrete(arrays):
        _checks.check_array("V", V, (Np * nu, Np * nu))
        _checks.check_array("W", W, (Np * ny, Np * ny))
        _checks.check_psd("V", V, strict=False)
        _checks.check_psd("W", W, strict=True)
        _checks.check_array("u_min", u_min, u_shape)
        _checks.check_array("u_max", u_max, u_shape)
        _checks.check_bounds("u_min", u_min, "u_max", u_max)
        if R is not None:
            _checks.check_array("R", R, (nu, nu))
            _checks.check_psd("R", R, strict=False)
        _checks.check_array("theta_nom", theta_nom, (model.ntheta,))
        _checks.check_array("dtheta_max", dtheta_max, (model.ntheta,))
        if np.any(np.asarray(dtheta_max) < 0):
            raise ValueError(f"`dtheta_max` must be >= 0, got {dtheta_max}")
        _checks.check_array("w", w, (model.nw,))
        _checks.check_array("x0", x0, (model.nx,))
        model.check_state("x0", x0)
    if constraint_layout is None or _checks.is_concrete(x_min, x_max, y_min, y_max, x_soft, y_soft):
        constraint_layout = _layout(x_min, x_max, x_soft, y_min, y_max, y_soft) \
            if _checks.is_concrete(x_min, x_max, y_min, y_max, x_soft, y_soft) else ()
    if references is not None and not callable(references):
        raise ValueError(f"`references` must be None or a function (prob, steps) -> (u_ref, y_ref), "
                         f"got {type(references).__name__}")

    def as_f64(a):
        return None if a is None else jnp.asarray(a, dtype=jnp.float64)

    return Problem(
        model=model,
        Np=Np,
        Ts=float(Ts),
        Td=float(Td),
        references=references,
        constraint_layout=tuple(constraint_layout),
        **{k: as_f64(v) for k, v in arrays.items()},
    )


def _layout(x_min, x_max, x_soft, y_min, y_max, y_soft):
    """The static constraint rows of one stage: (kind, index, side, soft?). The weights themselves
    are data (``x_soft``/``y_soft``, read by :func:`lrmpc_jax.constraints.rows`), not part of it."""
    rows = []
    for kind, lo, hi, soft in (("x", x_min, x_max, x_soft), ("y", y_min, y_max, y_soft)):
        if lo is None:
            continue
        lo, hi, soft = (np.asarray(a, np.float64) for a in (lo, hi, soft))
        soft_lo, soft_hi = (soft[0], soft[1]) if soft.ndim == 2 else (soft, soft)
        for i in range(lo.shape[0]):
            for side, b, wt in ((1, hi[i], soft_hi[i]), (-1, lo[i], soft_lo[i])):
                if np.isfinite(b):
                    rows.append((kind, i, side, bool(wt > 0)))
    return tuple(rows)


def _rate_bounds(lo, hi, nu):
    """Normalise the input-rate bounds to [nu] arrays (or Nones)."""
    if lo is None and hi is None:
        return None, None
    if not _checks.is_concrete(lo, hi):
        return (jnp.full(nu, -jnp.inf) if lo is None else lo), (jnp.full(nu, jnp.inf) if hi is None else hi)
    out = []
    for nm, a, fill in (("du_min", lo, -np.inf), ("du_max", hi, np.inf)):
        a = np.full(nu, fill) if a is None else np.asarray(a, np.float64)
        a = np.broadcast_to(a, (nu,)).copy() if a.ndim == 0 else a
        if a.shape != (nu,):
            raise ValueError(f"`{nm}` must be a scalar or have shape ({nu},), got {a.shape}")
        if np.isnan(a).any():
            raise ValueError(f"`{nm}` must not contain NaN (use -inf/+inf for no bound), got {a}")
        out.append(a)
    if np.any(out[0] > out[1]):
        raise ValueError(f"`du_min` must be <= `du_max` elementwise, got {out[0]} and {out[1]}")
    return out[0], out[1]


def _constraint_side(name, lo, hi, soft, n):
    """Normalise one family of state/output bounds: (lo, hi, soft) arrays or Nones."""
    if lo is None and hi is None:
        if soft is not None:
            raise ValueError(f"`{name}_soft` given without `{name}_min`/`{name}_max`")
        return None, None, None
    if not _checks.is_concrete(lo, hi, soft):
        lo = jnp.full(n, -jnp.inf) if lo is None else lo
        hi = jnp.full(n, jnp.inf) if hi is None else hi
        return lo, hi, (jnp.zeros(n) if soft is None else soft)
    lo = np.full(n, -np.inf) if lo is None else np.asarray(lo, np.float64)
    hi = np.full(n, np.inf) if hi is None else np.asarray(hi, np.float64)
    for nm, a in ((f"{name}_min", lo), (f"{name}_max", hi)):
        if a.shape != (n,):
            raise ValueError(f"`{nm}` must have shape ({n},), got {a.shape}")
        if np.isnan(a).any():
            raise ValueError(f"`{nm}` must not contain NaN (use -inf/+inf for no bound), got {a}")
    if np.any(lo > hi):
        raise ValueError(f"`{name}_min` must be <= `{name}_max` elementwise, got {lo} and {hi}")
    if soft is None:
        soft = np.zeros(n)
    else:
        soft = np.asarray(soft, np.float64)
        if soft.shape not in ((), (n,), (2, n)):
            raise ValueError(f"`{name}_soft` must be a scalar, [{n}] or [2, {n}] (lower, upper), got {soft.shape}")
        soft = np.broadcast_to(soft, (n,)).copy() if soft.ndim == 0 else soft
    if not np.all(np.isfinite(soft)) or np.any(soft < 0):
        raise ValueError(f"`{name}_soft` must be finite penalty weights >= 0 (0: hard), got {soft}")
    return lo, hi, soft


def block_weights(weights, Np: int):
    """A stage-major block-diagonal horizon weight from per-channel weights.

    ``weights``: [n] per-channel diagonal weights or an [n, n] per-stage matrix,
    or a sequence of Np of those (stage-varying, e.g. a heavier terminal stage).
    Returns the [Np n, Np n] matrix for :func:`make_problem`'s ``V`` / ``W``.

    Examples:
        >>> import numpy as np
        >>> block_weights([1.0, 0.1], 2).diagonal().tolist()
        [1.0, 0.1, 1.0, 0.1]
    """
    w = np.asarray(weights, np.float64)
    if w.ndim == 1:
        blocks = [np.diag(w)] * Np
    elif w.ndim == 2 and w.shape[0] == w.shape[1] and w.shape[0] != Np:
        blocks = [w] * Np
    elif w.ndim == 2 and w.shape[0] == Np:
        blocks = [np.diag(r) for r in w]
    elif w.ndim == 3 and w.shape[0] == Np:
        blocks = list(w)
    else:
        raise ValueError(f"`weights` must be [n], [n, n], [Np, n] or [Np, n, n], got shape {w.shape}")
    n = blocks[0].shape[0]
    out = np.zeros((Np * n, Np * n))
    for j, b in enumerate(blocks):
        out[j * n:(j + 1) * n, j * n:(j + 1) * n] = b
    return out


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
    # concrete data: on the host (no eager XLA programs to compile); traced: jax.numpy
    xp = np if _checks.is_concrete(prob.theta_nom, prob.dtheta_max) else jnp
    nom = xp.asarray(prob.theta_nom, dtype=xp.float64)
    hi = nom + xp.asarray(signs, dtype=xp.float64) * xp.asarray(prob.dtheta_max, dtype=xp.float64)
    return jnp.asarray(hi), jnp.asarray(2.0 * nom - hi)
