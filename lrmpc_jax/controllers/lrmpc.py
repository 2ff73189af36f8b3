"""LRMPC: the paper's linearized min-max robust MPC (section 5, SPEC section 3).

At each sample the prediction is linearised in (u, theta) around
(u_ref, theta_nom) with ``jax.jacfwd`` (the state stays nonlinear)::

    Y ~ G_nom + G_theta dtheta + G_u (u - u_ref)

and the min-max over the parameter set becomes the robust regularised least
squares problem solved by :func:`lrmpc_jax.rrls.rrls_core` with
z = u - u_ref, A = G_u, b = y_ref - G_nom, bounds u_min - u_ref <= z <= u_max - u_ref.

Uncertainty sets (SPEC note iii):
    "ball" (the paper's): C = G_theta, ||dtheta||_2 <= gamma = ||dtheta_max||_2 (raw units).
    "ellipsoid": C = G_theta diag(dtheta_max), ||gamma_vec|| <= gamma with gamma = 1
        (the ellipsoid inscribed in the box; pass ``gamma=sqrt(ntheta)`` for the
        one circumscribing it).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from .. import _results as RES
from ..problem import Problem
from ..rrls import SEARCHES, rrls_core
from ..sensitivity import linearize_core
from .base import ControllerMixin, fallback, warm_u


class LRMPCSolution(NamedTuple):
    """Attributes: u [Np]; converged; value (robust min-max value of the linearised
    problem); lam (lambda*); lam_min; hard_case (lambda* = lambda_min^+);
    iterations (J(lambda) evaluations); qp_iterations (final QP); status; fallback."""

    u: jax.Array
    converged: jax.Array
    value: jax.Array
    lam: jax.Array
    lam_min: jax.Array
    hard_case: jax.Array
    iterations: jax.Array
    qp_iterations: jax.Array
    status: jax.Array
    fallback: jax.Array


_UNCERTAINTY = ("ball", "ellipsoid")


@dataclasses.dataclass(frozen=True)
class LRMPC(ControllerMixin):
    """Linearized min-max robust MPC (paper section 5).

    Args:
        prob: the :class:`~lrmpc_jax.problem.Problem`.
        uncertainty: "ball" (paper, raw parameter units) or "ellipsoid" (scaled by dtheta_max).
        gamma: ball radius; default ||dtheta_max|| for "ball", 1 for "ellipsoid".
        iterations: search iterations; default 40 for "secant" (an upper limit:
            it stops at convergence, typically after 2-8) and "golden" (a fixed
            count, one J evaluation each), 12 for "grid" (8 evaluations each).
        search: "secant" (default: safeguarded secant/Illinois on the optimality
            condition dJ/dlambda = 0), "golden" (the paper's golden-section search
            on log(lambda - lambda_min)) or "grid" (parallel candidates); see
            :func:`lrmpc_jax.rrls.rrls_core`.
        warm_qp: start each box QP from the previous sample's shifted solution.

    Examples:
        >>> import lrmpc_jax as lj, jax.numpy as jnp
        >>> prob = lj.paper_problem()
        >>> sol = lj.LRMPC(prob).solve(prob.x0, jnp.full(5, 0.71), jnp.full(5, 25.0))
        >>> bool(sol.converged), bool(sol.hard_case)
        (True, True)
    """

    prob: Problem
    uncertainty: str = "ball"
    gamma: Optional[float] = None
    iterations: Optional[int] = None
    search: str = "secant"
    warm_qp: bool = True

    def __post_init__(self):
        if self.uncertainty not in _UNCERTAINTY:
            raise ValueError(f"`uncertainty` must be one of {_UNCERTAINTY}, got {self.uncertainty!r}")
        if self.search not in SEARCHES:
            raise ValueError(f"`search` must be one of {SEARCHES}, got {self.search!r}")
        if self.gamma is not None and not (math.isfinite(self.gamma) and self.gamma >= 0):
            raise ValueError(f"`gamma` must be a finite number >= 0, got {self.gamma!r}")
        if self.iterations is not None and (not isinstance(self.iterations, int) or self.iterations < 1):
            raise ValueError(f"`iterations` must be an integer >= 1, got {self.iterations!r}")

    @property
    def n_iterations(self) -> int:
        if self.iterations is not None:
            return self.iterations
        return 12 if self.search == "grid" else 40

    def robust_data(self, G_theta):
        """(C, gamma) of the uncertainty set."""
        prob = self.prob
        if self.uncertainty == "ball":
            C = G_theta
            gamma = jnp.linalg.norm(prob.dtheta_max) if self.gamma is None else jnp.asarray(self.gamma)
        else:
            C = G_theta * prob.dtheta_max[None, :]
            gamma = jnp.asarray(1.0 if self.gamma is None else self.gamma)
        return C, gamma

    def solve_core(self, x, u_ref, y_ref, w=None, warm=None):
        prob = self.prob
        G_nom, G_theta, G_u = linearize_core(prob, x, u_ref, w)
        C, gamma = self.robust_data(G_theta)
        lo = prob.u_min - u_ref
        hi = prob.u_max - u_ref
        z0 = warm_u(warm, u_ref, prob.u_min, prob.u_max) - u_ref if self.warm_qp else None
        r = rrls_core(G_u, y_ref - G_nom, C, prob.V, prob.W, gamma, lo, hi, z0,
                      iterations=self.n_iterations, search=self.search)
        ok = jnp.all(jnp.isfinite(r.z)) & jnp.isfinite(r.value)
        u = fallback(ok, jnp.clip(u_ref + r.z, prob.u_min, prob.u_max), u_ref, prob.u_min, prob.u_max)
        status = jnp.where(ok, r.status, RES.NONFINITE).astype(jnp.int32)
        return LRMPCSolution(u, r.converged & ok, r.value, r.lam, r.lam_min, r.hard_case, r.evaluations,
                             r.qp_iterations, status, ~ok)


jax.tree_util.register_dataclass(
    LRMPC, data_fields=["prob"], meta_fields=["uncertainty", "gamma", "iterations", "search", "warm_qp"]
)
