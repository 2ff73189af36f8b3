"""Equilibria (paper (74)-(81)) and reference generators (cases 1 and 2, (82)).

Alignment convention used everywhere: reference sequences have length
``steps + Np``; ``u_ref[j]`` is the input over [t_j, t_{j+1}) and ``y_ref[j]`` is
the target of the output at t_{j+1}, so the window ``[k, k+Np)`` seen at sample
k pairs with u_k..u_{k+Np-1} and with the predictions y_{k+1}..y_{k+Np}.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ... import _checks
from ...integrate import step_sample
from ...solvers.linesearch import golden_section
from .model import DROOP, droop_light_factor

__all__ = ["equilibrium_core", "equilibrium", "CASE1_D_REF", "case1_d_ref", "References", "response",
    "case1_references", "case2_references"]

# ---------------------------------------------------------------- equilibrium


def equilibrium_core(prob, X_e, w=None, theta=None):
    """Jit-friendly :func:`equilibrium` (Droop model)."""
    theta = prob.theta_nom if theta is None else theta
    w = prob.w if w is None else w
    rho_m, K_s, mu_bar, K_Q, K_sI, K_iI = (theta[i] for i in range(6))
    S_in, I = w[0], w[1]
    a = mu_bar * droop_light_factor(I, K_sI, K_iI)
    # (77): [a X] Q^2 - [(S_in + K_s) a + (rho_m + a K_Q) X] Q + [(rho_m + a K_Q) S_in + a K_Q K_s] = 0
    c2 = a * X_e
    c1 = -((S_in + K_s) * a + (rho_m + a * K_Q) * X_e)
    c0 = (rho_m + a * K_Q) * S_in + a * K_Q * K_s
    disc = c1 * c1 - 4.0 * c2 * c0
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    roots = jnp.stack([(-c1 - sq) / (2.0 * c2), (-c1 + sq) / (2.0 * c2)])
    S_roots = S_in - roots * X_e
    ok = (roots > K_Q) & (S_roots > 0) & (disc >= 0)
    Q_e = jnp.where(ok[0], roots[0], jnp.where(ok[1], roots[1], jnp.nan))
    S_e = S_in - Q_e * X_e
    D_e = a * (1.0 - K_Q / Q_e)  # (81)
    return jnp.stack([X_e * jnp.ones_like(Q_e), Q_e, S_e]), D_e


def equilibrium(prob, X_e, w=None, theta=None):
    """Steady state of the Droop model for a target biomass X_e (paper (74)-(81)).

    Solves the quadratic (77) for the quota Q_e, keeps the root with
    K_Q < Q_e and S_e = S_in - Q_e X_e > 0, and returns D_e = a (1 - K_Q/Q_e) (81).

    Args:
        prob: the problem (Droop model).
        X_e: target biomass (> 0).
        w: [S_in, I] (default ``prob.w``); theta: parameters (default theta_nom).

    Returns:
        (x_e [3], D_e).

    Raises:
        ValueError: for a non-Droop model, non-positive X_e, or an X_e with no
            feasible equilibrium (too large for the inlet substrate).

    Examples:
        >>> import lrmpc_jax as lj
        >>> x_e, D_e = lj.equilibrium(lj.paper_problem(), 25.0)
        >>> round(float(x_e[1]), 3), round(float(D_e), 4)
        (3.998, 0.7105)
    """
    if prob.model != DROOP:
        raise ValueError("`equilibrium` implements the Droop model's closed form (77); "
                         f"got model {prob.model.name!r}")
    if _checks.is_concrete(X_e, w, theta):
        _checks.check_array("X_e", X_e, ())
        if not float(X_e) > 0:
            raise ValueError(f"`X_e` must be > 0, got {X_e}")
        if w is not None:
            _checks.check_array("w", w, (prob.model.nw,))
        if theta is not None:
            _checks.check_array("theta", theta, (prob.model.ntheta,))
    x_e, D_e = _equilibrium_jit(prob, jnp.asarray(X_e, jnp.float64),
                                None if w is None else jnp.asarray(w, jnp.float64),
                                None if theta is None else jnp.asarray(theta, jnp.float64))
    if _checks.is_concrete(X_e, w, theta) and not np.all(np.isfinite(np.asarray(x_e))):
        raise ValueError(f"`X_e` = {float(X_e)} has no feasible equilibrium (need K_Q < Q_e and S_e > 0)")
    return x_e, D_e


_equilibrium_jit = jax.jit(equilibrium_core)

# ---------------------------------------------------------------- case 1

#: Case 1 input reference (documented, fixed for every comparison): piecewise
#: constant D_ref(t) as (start time in days, D) pairs. D_e(25) = 0.7105 until
#: 0.2 d; a low dilution over [0.2, 0.4) lifts X_ref from 25 to 28; D_e(28) =
#: 0.6407 until 0.65 d; a high dilution over [0.65, 0.8) brings X_ref back to 25;
#: then D_e(25) (X_ref then settles near 24.9 as the quota relaxes). D=0 over
#: 0.1 d cannot lift X by 3, so the ramps are a little longer than the
#: 0.2-0.3 d / 0.7-0.8 d of the paper's figures. The two ramp values were found
#: by root-finding on the nominal model (X(0.4) = 28, X(0.8) = 25) and rounded.
CASE1_D_REF = ((0.0, 0.7105), (0.2, 0.1031), (0.4, 0.6407), (0.65, 1.4515), (0.8, 0.7105))


def case1_d_ref(t, table=CASE1_D_REF):
    """D_ref(t) of case 1 (piecewise constant, see :data:`CASE1_D_REF`); NumPy in, NumPy out
    (a traced ``t``: jax.numpy)."""
    xp = np if isinstance(t, np.ndarray) else jnp
    starts = xp.asarray([s for s, _ in table])
    vals = xp.asarray([v for _, v in table])
    i = xp.sum(t[..., None] >= starts - 1e-12, axis=-1) - 1
    return vals[xp.clip(i, 0, len(table) - 1)]


class References(NamedTuple):
    """Reference sequences of length ``steps + Np`` (see the module docstring)."""

    u_ref: jax.Array
    y_ref: jax.Array
    t: jax.Array


def response(prob, x0, u_seq, theta=None, w=None):
    """Model response: outputs y(t_{j+1}) to the inputs u_seq[j] (length of u_seq)."""
    theta = prob.theta_nom if theta is None else theta
    w = prob.w if w is None else w

    def body(x, u):
        xn = step_sample(prob.model.rhs, x, u, w, theta, prob.Td, prob.n_sub)
        return xn, prob.model.output(xn)

    return lax.scan(body, x0, u_seq)[1]


def case1_references(prob, steps=144, x0=None, table=CASE1_D_REF) -> References:
    """Case 1 (D_ref -> X_ref): X_ref is the nominal model's response to D_ref.

    Returns sequences of length ``steps + Np``.
    """
    n = steps + prob.Np
    x0 = prob.x0 if x0 is None else jnp.asarray(x0, jnp.float64)
    # the times and the piecewise-constant D_ref on the host (the same floats as jax.numpy's,
    # without a dozen small XLA programs to compile before the first result)
    t = prob.Ts * np.arange(n, dtype=np.float64)
    u_ref = jnp.asarray(case1_d_ref(t, table))
    y_ref = response(prob, x0, u_ref)
    return References(u_ref, y_ref, jnp.asarray(t))


# ---------------------------------------------------------------- case 2


def case2_references(prob, X_ref, steps=144, x0=None, *, iterations=60) -> References:
    """Case 2 (X_ref -> D_ref).

    A scalar ``X_ref`` gives the constant pair (X_ref, D_e(X_ref)) of the
    equilibrium. A sequence ``X_ref`` of length ``steps + Np`` (the targets at
    t_1 .. t_{steps+Np}) gives D_ref by eq. (82): sample by sample, D_ref(t_j) =
    argmin_{0 <= D <= D_max} |X(t_{j+1}) - X_ref(t_{j+1})|^2 along the model's
    own trajectory (a golden-section search per sample inside one ``lax.scan``).
    """
    n = steps + prob.Np
    t = prob.Ts * jnp.arange(n, dtype=jnp.float64)
    X_ref = jnp.asarray(X_ref, jnp.float64)
    if X_ref.ndim == 0:
        _, D_e = equilibrium(prob, X_ref)
        return References(jnp.full(n, D_e), jnp.full(n, X_ref), t)
    if _checks.is_concrete(X_ref):
        _checks.check_array("X_ref", X_ref, (n,))
    x0 = prob.x0 if x0 is None else jnp.asarray(x0, jnp.float64)
    return _case2_scan(prob, x0, X_ref, iterations)


@partial(jax.jit, static_argnums=(3,))
def _case2_scan(prob, x0, X_ref, iterations):
    model = prob.model

    def body(x, target):
        def obj(D):
            xn = step_sample(model.rhs, x, D, prob.w, prob.theta_nom, prob.Td, prob.n_sub)
            return (model.output(xn) - target) ** 2

        D = golden_section(obj, prob.u_min, prob.u_max, iterations=iterations).x
        xn = step_sample(model.rhs, x, D, prob.w, prob.theta_nom, prob.Td, prob.n_sub)
        return xn, (D, model.output(xn))

    _, (D, y) = lax.scan(body, x0, X_ref)
    t = prob.Ts * jnp.arange(X_ref.shape[0], dtype=jnp.float64)
    return References(D, X_ref, t)
