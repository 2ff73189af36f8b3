"""LRMPC: the paper's linearized min-max robust MPC (its section 5).

At each sample the prediction is linearised in (u, theta) around
(u_ref, theta_nom) with ``jax.jacfwd`` (the state stays nonlinear)::

    Y ~ G_nom + G_theta dtheta + G_u (u - u_ref)

and the min-max over the parameter set becomes the robust regularised least
squares problem solved by :func:`lrmpc_jax.solvers.rrls.rrls_core` with
z = u - u_ref, A = G_u, b = y_ref - G_nom, bounds u_min - u_ref <= z <= u_max - u_ref.

Uncertainty sets:
    "ball" (the paper's): C = G_theta, ||dtheta||_2 <= gamma = ||dtheta_max||_2 (raw units).
    "ellipsoid": C = G_theta diag(dtheta_max), ||gamma_vec|| <= gamma with gamma = 1
        (the ellipsoid inscribed in the box; pass ``gamma=sqrt(ntheta)`` for the
        one circumscribing it).
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import _results as RES
from .. import constraints as con
from ..horizon import rate_matrices, rate_residual
from ..problem import Problem
from ..sensitivity import chain_sensitivities, linearize_core, sample_jacobians
from ..solvers.rrls import SEARCHES, rrls_core
from .base import Controller, check_options, fallback, warm_from_reference, warm_u

__all__ = ["LRMPCSolution", "LRMPC"]


class LRMPCSolution(NamedTuple):
    """Solution of :class:`LRMPC`.

    Attributes:
        u: [Np] input sequence, inside [u_min, u_max].
        value: the robust min-max value J(lambda*) of the linearised problem.
        converged: the lambda search and the final box QP converged.
        status: int32 code of :mod:`lrmpc_jax._results`.
        fallback: the safe input clip(u_ref) was applied (non-finite solve).
        iterations: evaluations of J(lambda) (one box QP each) by the lambda search,
            including the bracket ends and the final solve.
        lam: lambda*.
        lam_min: lambda_min = ||C'WC||_2.
        hard_case: lambda* = lambda_min^+ (the search was skipped).
        final_qp_iterations: active-set iterations of the final box QP.
    """

    u: jax.Array
    value: jax.Array
    converged: jax.Array
    status: jax.Array
    fallback: jax.Array
    iterations: jax.Array
    lam: jax.Array
    lam_min: jax.Array
    hard_case: jax.Array
    final_qp_iterations: jax.Array


_UNCERTAINTY = ("ball", "ellipsoid")


@dataclasses.dataclass(frozen=True)
class LRMPC(Controller):
    """Linearized min-max robust MPC (paper section 5).

    Args:
        prob: the :class:`~lrmpc_jax.problem.Problem`.
        uncertainty: "ball" (paper, raw parameter units) or "ellipsoid" (scaled by dtheta_max).
        gamma: ball radius; default ||dtheta_max|| for "ball", 1 for "ellipsoid".
        maxiter: lambda-search iterations; default 40 for "secant" (an upper limit:
            it stops at convergence, typically after a few) and "golden" (a fixed
            count, one J evaluation each), 12 for "grid" (8 evaluations each).
        tol: relative tolerance of the secant search on lambda (the golden and grid
            searches run their fixed counts).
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
    maxiter: Optional[int] = None
    search: str = "secant"
    warm_qp: bool = True
    tol: float = 1e-12

    differentiable: ClassVar[bool] = True

    def __post_init__(self):
        if self.uncertainty not in _UNCERTAINTY:
            raise ValueError(f"`uncertainty` must be one of {_UNCERTAINTY}, got {self.uncertainty!r}")
        if self.search not in SEARCHES:
            raise ValueError(f"`search` must be one of {SEARCHES}, got {self.search!r}")
        if self.gamma is not None and not (math.isfinite(self.gamma) and self.gamma >= 0):
            raise ValueError(f"`gamma` must be a finite number >= 0, got {self.gamma!r}")
        check_options(self)

    @property
    def n_iterations(self) -> int:
        """The lambda-search iteration limit in use (``maxiter`` or its default)."""
        if self.maxiter is not None:
            return self.maxiter
        return 12 if self.search == "grid" else 40

    def init_warm(self, u_ref):
        zero = jnp.asarray(0, jnp.int32)
        nan = jnp.asarray(jnp.nan, jnp.float64)
        return LRMPCSolution(**self._common(warm_from_reference(u_ref), jnp.inf, False, RES.SUCCESSFUL, False, 0),
                             lam=nan, lam_min=nan, hard_case=jnp.asarray(False), final_qp_iterations=zero)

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

    def tightened_rows(self, x, u_ref, w, gamma):
        """The robust counterparts of the state/output rows over the uncertainty set.

        With the linearised constrained quantities s ~ s_nom + S_u z + S_theta dtheta
        (z = u - u_ref), a row side (s - bound) <= 0 holds for every dtheta in the ball
        ||dtheta|| <= gamma iff side (s_nom - bound) + side S_u z + gamma ||S_theta,row|| <= 0
        (the ellipsoid: S_theta diag(dtheta_max) in the norm). Returns (G, h) with
        G z <= h, the prediction's (G_nom, G_theta, G_u) and the static soft mask.
        """
        prob = self.prob
        ys, xs, A, B, T = sample_jacobians(prob, x, u_ref, w)
        G_u, G_theta, X_u, X_theta = chain_sensitivities(prob, xs, A, B, T, states=True)
        Rw = con.rows(prob)
        r_nom = con.values(prob, Rw, xs, ys)
        side = jnp.asarray(Rw.side)[:, None]
        S_u = side * jnp.concatenate([X_u, G_u])[Rw.pos]
        S_th = jnp.concatenate([X_theta, G_theta])[Rw.pos]
        if self.uncertainty == "ellipsoid":
            S_th = S_th * prob.dtheta_max[None, :]
        h = -r_nom - gamma * jnp.linalg.norm(S_th, axis=1)
        return (S_u, h), (ys, G_theta, G_u), Rw

    def rate_rows(self, u_ref, u_prev):
        """The input-rate bounds as rows G z <= h in z = u - u_ref (no uncertainty)."""
        prob = self.prob
        z_ref = u_ref.reshape(-1)
        return con.rate_jacobian(prob), -con.rate_values(prob, z_ref, u_prev)

    def solve_core(self, x, u_ref, y_ref, w=None, warm=None, u_prev=None):
        prob = self.prob
        rows_kw = {}
        if prob.constrained:
            C0, gamma0 = self.robust_data(jnp.zeros((1, prob.model.ntheta)))
            (Gc, hc), (G_nom, G_theta, G_u), Rw = self.tightened_rows(x, u_ref, w, gamma0)
            soft = Rw.soft
            if prob.du_max is not None:
                up = u_ref.reshape(-1)[:prob.model.nu] if u_prev is None else jnp.reshape(u_prev, (prob.model.nu,))
                Gd, hd = self.rate_rows(u_ref, up)
                Gc, hc = jnp.concatenate([Gc, Gd]), jnp.concatenate([hc, hd])
                soft = np.concatenate([soft, np.zeros(Gd.shape[0], bool)])
            rows_kw = dict(G=Gc, h=hc, soft=soft, rho=jnp.asarray(Rw.weight[Rw.soft]))
        else:
            G_nom, G_theta, G_u = linearize_core(prob, x, u_ref, w)
        C, gamma = self.robust_data(G_theta)
        z_ref = u_ref.reshape(-1)
        lo = prob.u_lo - z_ref
        hi = prob.u_hi - z_ref
        b = (y_ref - G_nom).reshape(-1)
        W = prob.W
        if prob.R is not None:
            # the input-rate penalty is an extra, uncertainty-free residual block:
            # ||D (z_ref + z) - c||_R^2 = ||D z - (c - D z_ref)||_R^2
            D, Rb = rate_matrices(prob)
            u_prev = z_ref[:prob.model.nu] if u_prev is None else jnp.reshape(u_prev, (prob.model.nu,))
            b_rate = -rate_residual(prob, z_ref, u_prev)
            G_u = jnp.concatenate([G_u, D])
            b = jnp.concatenate([b, b_rate])
            C = jnp.concatenate([C, jnp.zeros((D.shape[0], C.shape[1]), C.dtype)])
            W = jnp.block([[W, jnp.zeros((W.shape[0], Rb.shape[1]))], [jnp.zeros((Rb.shape[0], W.shape[1])), Rb]])
        z0 = warm_u(warm, u_ref, prob.u_min, prob.u_max).reshape(-1) - z_ref if self.warm_qp else None
        r = rrls_core(G_u, b, C, prob.V, W, gamma, lo, hi, z0,
                      iterations=self.n_iterations, search=self.search, tol=self.tol, **rows_kw)
        ok = jnp.all(jnp.isfinite(r.z)) & jnp.isfinite(r.value)
        u = jnp.clip((z_ref + r.z).reshape(prob.u_shape), prob.u_min, prob.u_max)
        u = fallback(ok, u, u_ref, prob.u_min, prob.u_max)
        status = RES.select((~ok, RES.NONFINITE), default=r.status)
        return LRMPCSolution(**self._common(u, r.value, r.converged & ok, status, ~ok, r.evaluations),
                             lam=r.lam, lam_min=r.lam_min, hard_case=r.hard_case, final_qp_iterations=r.qp_iterations)


jax.tree_util.register_dataclass(
    LRMPC, data_fields=["prob"], meta_fields=["uncertainty", "gamma", "maxiter", "search", "warm_qp", "tol"]
)
