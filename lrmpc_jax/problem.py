"""The MPC problem description: an immutable pytree.

Array fields (weights, bounds, parameters, exogenous inputs) are pytree
*data*, so they can be traced (e.g. differentiated by the tuning loop); the
model, the horizon and the sampling/integration steps are *static* metadata
(they fix shapes and loop lengths: changing them recompiles).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from .model import DROOP, DROOP_THETA_NOM, Model

#: Table II: sampling period 10 min and RK4 step 12 s, in days.
TS_PAPER = 1.0 / 144.0
TD_PAPER = 1.0 / 7200.0
S_IN_PAPER = 100.0
I_OPT_PAPER = math.sqrt(150.0 * 2000.0)  # sqrt(K_sI K_iI) = 547.72...
X0_PAPER = (24.95, 4.0, 0.05)


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """MPC problem (paper Tables I-II by default, see :func:`paper_problem`).

    Attributes:
        model: the :class:`~lrmpc_jax.model.Model` (static).
        Np: prediction horizon in samples (static).
        Ts: sampling period [days] (static).
        Td: RK4 step [days] (static); ``Ts / Td`` must be an integer.
        V: [Np, Np] input weight (SPD).
        W: [Np, Np] output weight (SPD).
        u_min, u_max: scalar input bounds (the same at every horizon step).
        theta_nom: [ntheta] nominal parameters (centre of the box).
        dtheta_max: [ntheta] half-widths of the parameter box.
        w: [nw] exogenous inputs the controller's model uses (S_in, I).
        x0: [nx] initial plant state.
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
    meta_fields=["model", "Np", "Ts", "Td"],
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
) -> Problem:
    """Build and validate a :class:`Problem` (raises ``ValueError`` naming the field)."""
    if not isinstance(model, Model):
        raise ValueError(f"`model` must be a lrmpc_jax.Model, got {type(model).__name__}")
    if not isinstance(Np, (int, np.integer)) or isinstance(Np, bool) or Np < 1:
        raise ValueError(f"`Np` must be an integer >= 1, got {Np!r}")
    Np = int(Np)
    for name, val in (("Ts", Ts), ("Td", Td)):
        if not isinstance(val, (int, float, np.floating)) or not np.isfinite(val) or val <= 0:
            raise ValueError(f"`{name}` must be a positive finite number (days), got {val!r}")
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
    as_f64 = lambda a: jnp.asarray(a, dtype=jnp.float64)  # noqa: E731
    return Problem(
        model=model,
        Np=Np,
        Ts=float(Ts),
        Td=float(Td),
        **{k: as_f64(v) for k, v in arrays.items()},
    )


def paper_problem(**overrides) -> Problem:
    """The paper's Droop photobioreactor problem (Tables I-II, SPEC section 1).

    Np = 5, Ts = 10 min, Td = 12 s, V = W = I, D in [0, 1.6], theta_nom of
    Table I, +-30 % box (``dtheta_max = 0.3 theta_nom``), w = [S_in, I_opt] with
    I_opt = sqrt(K_sI K_iI) ~ 547.7, x0 = [24.95, 4, 0.05]. Any field can be
    overridden by keyword, e.g. ``paper_problem(Np=10, Ts=1/72)``.

    Examples:
        >>> import lrmpc_jax as lj
        >>> prob = lj.paper_problem()
        >>> prob.Np, prob.n_sub
        (5, 50)
    """
    Np = overrides.get("Np", 5)
    Np_ok = isinstance(Np, (int, np.integer)) and not isinstance(Np, bool) and Np >= 1
    theta_nom = np.asarray(overrides.get("theta_nom", DROOP_THETA_NOM), dtype=np.float64)
    base = dict(
        model=DROOP,
        Np=Np,
        Ts=TS_PAPER,
        Td=TD_PAPER,
        V=np.eye(Np) if Np_ok else None,
        W=np.eye(Np) if Np_ok else None,
        u_min=0.0,
        u_max=1.6,
        theta_nom=theta_nom,
        dtheta_max=0.3 * theta_nom,
        w=np.array([S_IN_PAPER, I_OPT_PAPER]),
        x0=np.array(X0_PAPER),
    )
    unknown = set(overrides) - set(base)
    if unknown:
        raise ValueError(f"paper_problem() got unknown field(s) {sorted(unknown)}; known: {sorted(base)}")
    base.update(overrides)
    return make_problem(**base)


def theta_real(prob: Problem):
    """The paper's worst-case plant: every parameter at the bound that makes X grow fastest.

    For Droop: [rho_m+, K_s-, mu_bar+, K_Q-, K_sI-, K_iI+].
    """
    signs = prob.model.theta_increases_output
    if signs is None:
        raise ValueError("the model defines no `theta_increases_output` signs")
    return prob.theta_nom + jnp.asarray(signs, dtype=jnp.float64) * prob.dtheta_max


def theta_mirror(prob: Problem):
    """The opposite growth extreme: [rho_m-, K_s+, mu_bar-, K_Q+, K_sI+, K_iI-]."""
    return 2.0 * prob.theta_nom - theta_real(prob)
