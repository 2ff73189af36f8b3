"""NMPC, RNMPC and LRMPC written the way a careful numpy/scipy user would.

This module is the comparison point of the benchmarks: it solves the same
problems as :class:`lrmpc_jax.NMPC`, ``lrmpc_jax.RNMPC`` and ``lrmpc_jax.LRMPC``
with the same methods, but with plain numpy and ``scipy.optimize`` and no JAX.
It shares no code with the rest of the package: from a
:class:`~lrmpc_jax.problem.Problem` it only reads numeric fields through
``np.asarray`` (and the model's name and parameter signs); the Droop
right-hand side, the RK4 integrator, the Jacobians and the solvers are all
written again here.

What a careful user does, and this module does:

* **Model and integrator.** The Droop RHS (paper (68)-(73)) in numpy, and a
  classical RK4 with step ``Td`` and the input held over each sample, exactly
  the scheme of the paper (Table II). The integrator is vectorised over
  trajectories: several initial states / input sequences / parameter vectors
  go through it as one ``(k, 3)`` batch, so the cost of a batch is (almost)
  the cost of one trajectory (numpy's per-call overhead dominates at these
  sizes). Parameter-only sub-expressions (the light factor) are hoisted out of
  the RK4 loop, and the state is carried as three 1-D arrays to avoid slicing
  and stacking in the inner loop.
* **Jacobians by finite differences** (paper eq. (23)). All perturbed inputs
  and parameters of one Jacobian are integrated together in a single batch.
  ``fd="central"`` (default) uses central differences (relative step 1e-4,
  accurate to ~1e-9); ``fd="forward"`` is eq. (23) literally (step 3e-6,
  ~1e-7 accurate), at about the same cost (see :data:`FD_STEP`).
* **NMPC** (79): ``scipy.optimize.minimize(method="SLSQP")`` with box bounds
  and the analytic gradient ``2 V e + 2 G_u^T W r`` from the batched FD
  Jacobian.
* **RNMPC** (8)-(10), (80): the epigraph form ``min t s.t. Pi(u, theta_s) <=
  t`` over the scenarios, by SLSQP; the costs and gradients of all scenarios
  come from one batched integration.
* **LRMPC** (section 5): FD linearisation around (u_ref, theta_nom), then the
  paper's bilevel method for the robust regularised least squares
  (:func:`rrls_scipy`): one eigendecomposition of ``C^T W C`` per sample, a
  bounded scalar search (``scipy.optimize.minimize_scalar(method="bounded")``,
  golden section with parabolic steps) of ``J(lambda)`` over
  ``log(lambda - lambda_min)``, and at each trial ``lambda`` the box QP solved
  exactly by ``scipy.optimize.lsq_linear(method="bvls")`` on its
  least-squares form. The hard case (``lambda* = lambda_min``) is
  handled explicitly: the limit ``lambda -> lambda_min+`` is the
  box QP with the added equality ``u_1^T C^T W (A z - b) = 0``; when the
  search runs into the left edge of its bracket it is solved with SLSQP and
  compared with the search's best value; the smaller value wins.

Every controller has ``solve(x, u_ref, y_ref, w=None, warm=None)`` with the
same conventions as the JAX controllers (``warm``: ``None`` -> clipped
``u_ref``; an array -> used as given (clipped); a previous solution -> shifted
one sample, its last entry repeated), and :func:`simulate_scipy` is the plain
Python closed loop with the conventions of :func:`lrmpc_jax.simulate`.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Callable
from typing import Any, Optional

import numpy as np
import scipy.optimize as so

#: Growth signs of the Droop parameters [rho_m, K_s, mu_bar, K_Q, K_sI, K_iI]:
#: X grows with rho_m, mu_bar, K_iI and falls with K_s, K_Q, K_sI.
DROOP_SIGNS = (1, -1, 1, -1, -1, 1)

# =============================================================================
# Problem data (numpy copies of the Problem's numeric fields)
# =============================================================================


@dataclasses.dataclass(frozen=True)
class ProblemData:
    """The numeric content of a :class:`~lrmpc_jax.problem.Problem`, as numpy.

    Attributes:
        Np: horizon; Ts, Td: sample and RK4 step [days]; n_sub: RK4 steps per sample.
        V, W: [Np, Np] weights; u_min, u_max: input bounds (floats).
        theta_nom, dtheta_max: [6]; w: [2] = [S_in, I]; x0: [3].
        signs: [6] growth signs of the parameters (for the RNMPC extremes).
    """

    Np: int
    Ts: float
    Td: float
    n_sub: int
    V: np.ndarray
    W: np.ndarray
    u_min: float
    u_max: float
    theta_nom: np.ndarray
    dtheta_max: np.ndarray
    w: np.ndarray
    x0: np.ndarray
    signs: np.ndarray

    @property
    def theta_real(self):
        """Every parameter at the bound that makes X grow fastest."""
        return self.theta_nom + self.signs * self.dtheta_max

    @property
    def theta_mirror(self):
        """The opposite growth extreme."""
        return self.theta_nom - self.signs * self.dtheta_max


def problem_data(prob) -> ProblemData:
    """Read a Problem's numeric fields into a :class:`ProblemData` (numpy only).

    Raises:
        ValueError: if the problem's model is not the Droop model (this baseline
            writes the Droop right-hand side itself).
    """
    if isinstance(prob, ProblemData):
        return prob
    model = getattr(prob, "model", None)
    name = getattr(model, "name", "droop")
    if name != "droop":
        raise ValueError(f"the scipy baseline implements the Droop model only, got model {name!r}")
    signs = getattr(model, "theta_increases_output", None) or DROOP_SIGNS
    f = lambda a: np.array(np.asarray(a), dtype=np.float64)
    Ts, Td = float(prob.Ts), float(prob.Td)
    return ProblemData(
        Np=int(prob.Np), Ts=Ts, Td=Td, n_sub=int(round(Ts / Td)),
        V=f(prob.V), W=f(prob.W), u_min=float(np.asarray(prob.u_min)), u_max=float(np.asarray(prob.u_max)),
        theta_nom=f(prob.theta_nom), dtheta_max=f(prob.dtheta_max), w=f(prob.w), x0=f(prob.x0),
        signs=np.asarray(signs, dtype=np.float64),
    )


# =============================================================================
# Droop model and RK4 in numpy (paper (68)-(73))
# =============================================================================


def light_factor(I, K_sI, K_iI):
    """Haldane light response mu_I(I) = I / (I + K_sI + I^2 / K_iI)."""
    return I / (I + K_sI + I * I / K_iI)


def droop_rhs(x, u, w, theta):
    """Droop right-hand side, vectorised: x [..., 3], u [...], w [2], theta [..., 6] -> [..., 3]."""
    x = np.asarray(x, np.float64)
    theta = np.asarray(theta, np.float64)
    X, Q, S = x[..., 0], x[..., 1], x[..., 2]
    rho_m, K_s, mu_bar, K_Q, K_sI, K_iI = (theta[..., i] for i in range(6))
    S_in, I = w[0], w[1]
    rho = rho_m * S / (S + K_s)
    mu = mu_bar * (1.0 - K_Q / Q) * light_factor(I, K_sI, K_iI)
    return np.stack([mu * X - u * X, rho - mu * Q, (S_in - S) * u - rho * X], axis=-1)


def _rk4_batch(X, Q, S, U, theta, w, Td, n_sub):
    """RK4 of the Droop model for a batch of k trajectories over the columns of U.

    X, Q, S: [k] initial states; U: [k, Np] inputs held over each sample;
    theta: [k, 6]; w: [2]. Returns the states after each sample, [k, Np, 3].

    The light factor depends on the parameters only, so it is computed once;
    the state is carried as three 1-D arrays (no slicing/stacking per stage).
    """
    rho_m, K_s, K_Q = theta[:, 0], theta[:, 1], theta[:, 3]
    a = theta[:, 2] * light_factor(w[1], theta[:, 4], theta[:, 5])  # mu_bar mu_I(I)
    S_in = w[0]
    h2, h6 = 0.5 * Td, Td / 6.0

    def f(X, Q, S, u):
        rho = rho_m * S / (S + K_s)
        mu = a * (1.0 - K_Q / Q)
        return mu * X - u * X, rho - mu * Q, (S_in - S) * u - rho * X

    k, Np = U.shape
    out = np.empty((k, Np, 3))
    for j in range(Np):
        u = U[:, j]
        for _ in range(n_sub):
            a1, b1, c1 = f(X, Q, S, u)
            a2, b2, c2 = f(X + h2 * a1, Q + h2 * b1, S + h2 * c1, u)
            a3, b3, c3 = f(X + h2 * a2, Q + h2 * b2, S + h2 * c2, u)
            a4, b4, c4 = f(X + Td * a3, Q + Td * b3, S + Td * c3, u)
            X = X + h6 * (a1 + 2.0 * (a2 + a3) + a4)
            Q = Q + h6 * (b1 + 2.0 * (b2 + b3) + b4)
            S = S + h6 * (c1 + 2.0 * (c2 + c3) + c4)
        out[:, j, 0], out[:, j, 1], out[:, j, 2] = X, Q, S
    return out


def predict_states(d: ProblemData, x, U, theta=None, w=None):
    """States after each sample of the horizon, for one or a batch of trajectories.

    Args:
        d: :class:`ProblemData`.
        x: [3] or [k, 3] initial state(s).
        U: [Np] or [k, Np] input sequence(s).
        theta: [6] or [k, 6] parameters (default theta_nom).
        w: [2] exogenous inputs (default d.w).

    Returns:
        [k, Np, 3] states x_{1..Np} (k = 1 when nothing is batched).
    """
    theta = d.theta_nom if theta is None else np.asarray(theta, np.float64)
    w = d.w if w is None else np.asarray(w, np.float64)
    x = np.atleast_2d(np.asarray(x, np.float64))
    U = np.atleast_2d(np.asarray(U, np.float64))
    theta = np.atleast_2d(theta)
    k = max(x.shape[0], U.shape[0], theta.shape[0])
    x = np.broadcast_to(x, (k, 3))
    U = np.broadcast_to(U, (k, U.shape[1]))
    theta = np.broadcast_to(theta, (k, theta.shape[1]))
    return _rk4_batch(x[:, 0], x[:, 1], x[:, 2], U, theta, w, d.Td, d.n_sub)


def predict_outputs(d: ProblemData, x, U, theta=None, w=None):
    """Predicted outputs Y = [X_{k+1} .. X_{k+Np}]: [Np] for one trajectory, else [k, Np]."""
    Y = predict_states(d, x, U, theta, w)[:, :, 0]
    return Y[0] if Y.shape[0] == 1 else Y


def plant_step(d: ProblemData, x, u, theta, t0=0.0, light: Optional[Callable] = None, w=None):
    """One sample of the plant from x with u held (RK4, step Td), optional light(t) -> I."""
    w = d.w if w is None else np.asarray(w, np.float64)
    theta = np.asarray(theta, np.float64)
    x = np.asarray(x, np.float64)
    if light is None:
        return predict_states(d, x, np.array([u]), theta, w)[0, 0]
    Td = d.Td
    for i in range(d.n_sub):
        t = t0 + i * Td
        wt = lambda s: np.array([w[0], float(light(s))])
        k1 = droop_rhs(x, u, wt(t), theta)
        k2 = droop_rhs(x + 0.5 * Td * k1, u, wt(t + 0.5 * Td), theta)
        k3 = droop_rhs(x + 0.5 * Td * k2, u, wt(t + 0.5 * Td), theta)
        k4 = droop_rhs(x + Td * k3, u, wt(t + Td), theta)
        x = x + (Td / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


# =============================================================================
# Finite-difference Jacobians (paper eq. (23)), one batched integration each
# =============================================================================


#: Relative finite-difference steps. The textbook eps^(1/3) ~ 6e-6 (central) and
#: sqrt(eps) ~ 1.5e-8 (forward) assume O(1) higher derivatives; here the outputs
#: (X ~ 25) carry ~1e-14 of RK4 rounding and curve weakly over one day, so larger
#: steps are more accurate. Measured against jax.jacfwd on the paper's problem:
#: central 1e-4 gives G_u to ~5e-10 relative and G_theta to ~1e-8 on its large
#: columns (~5e-6 on the two tiny ones, rho_m and K_s); forward 3e-6 gives ~7e-8.
FD_STEP = {"central": 1e-4, "forward": 3e-6}


def _fd_steps(z, typical, fd):
    """Finite-difference steps, relative to max(|z|, typical), made exactly representable."""
    h = FD_STEP[fd] * np.maximum(np.abs(z), typical)
    return (z + h) - z


def fd_linearize(d: ProblemData, x, u, w=None, theta=None, *, wrt_theta=True, fd="central"):
    """Y and its Jacobians with respect to u and theta by finite differences.

    The nominal trajectory and every perturbed one (each u_j and each theta_l,
    plus and minus for central differences) are integrated together as one
    batch of ``1 + 2 Np + 2 ntheta`` trajectories (``1 + Np + ntheta`` forward).

    Args:
        d: :class:`ProblemData`; x: [3]; u: [Np] input sequence to linearise at.
        w: [2] (default d.w); theta: [6] (default theta_nom).
        wrt_theta: also compute G_theta (else it is None).
        fd: ``"central"`` (default) or ``"forward"`` (paper eq. (23) literally).

    Returns:
        (G_nom [Np], G_theta [Np, 6] or None, G_u [Np, Np]) — the order of
        :func:`lrmpc_jax.linearize`.
    """
    if fd not in ("central", "forward"):
        raise ValueError(f"`fd` must be 'central' or 'forward', got {fd!r}")
    theta = d.theta_nom if theta is None else np.asarray(theta, np.float64)
    u = np.asarray(u, np.float64)
    Np, nth = u.shape[0], theta.shape[0]
    hu = _fd_steps(u, d.u_max - d.u_min, fd)
    ht = _fd_steps(theta, np.maximum(np.abs(d.theta_nom), 1e-8), fd) if wrt_theta else np.zeros(0)
    signs = (1.0, -1.0) if fd == "central" else (1.0,)
    blocks_u = [np.tile(u, (Np, 1)) + s * np.diag(hu) for s in signs]
    blocks_t = [np.tile(theta, (len(ht), 1)) + s * np.diag(ht) for s in signs] if wrt_theta else []
    nu, nt = len(blocks_u) * Np, len(blocks_t) * len(ht)
    U = np.vstack([u[None]] + blocks_u + [np.tile(u, (nt, 1))])
    Th = np.vstack([np.tile(theta, (1 + nu, 1))] + blocks_t)
    Y = predict_states(d, x, U, Th, w)[:, :, 0]  # [rows, Np]
    Y0 = Y[0]
    if fd == "central":
        G_u = (Y[1:1 + Np] - Y[1 + Np:1 + 2 * Np]).T / (2.0 * hu)
        G_t = (Y[1 + nu:1 + nu + nth] - Y[1 + nu + nth:]).T / (2.0 * ht) if wrt_theta else None
    else:
        G_u = (Y[1:1 + Np] - Y0).T / hu
        G_t = (Y[1 + nu:] - Y0).T / ht if wrt_theta else None
    return Y0, G_t, G_u


# =============================================================================
# Solutions and warm starts
# =============================================================================


@dataclasses.dataclass
class BaselineSolution:
    """One solve of a baseline controller.

    Attributes:
        u: [Np] optimal input sequence (within the bounds).
        value: the optimal cost (NMPC: Pi at theta_nom; RNMPC: the worst case over
            the scenarios; LRMPC: the robust value J(lambda*) of the linearised problem).
        converged: whether the solver reported success.
        nit, nfev: solver iterations and cost evaluations (each one batched integration).
        message: the solver's message.
        lam, lam_min: LRMPC only: lambda* and lambda_min = ||C^T W C||.
        hard: LRMPC only: lambda* = lambda_min (the hard-case limit was chosen).
        on_edge: LRMPC only: the interior search ended on its bracket's edge.
        worst: RNMPC only: index of the scenario with the largest cost at u.
        scenario_values: RNMPC only: [n_s] costs of every scenario at u.
    """

    u: np.ndarray
    value: float
    converged: bool
    nit: int = 0
    nfev: int = 0
    message: str = ""
    lam: float = float("nan")
    lam_min: float = float("nan")
    hard: bool = False
    on_edge: bool = False
    worst: int = -1
    scenario_values: Any = None


def _warm_u(warm, u_ref, lo, hi):
    """The initial guess implied by ``warm`` (same conventions as the JAX controllers)."""
    if warm is None:
        u0 = np.asarray(u_ref, np.float64)
    elif hasattr(warm, "u"):
        prev = np.asarray(warm.u, np.float64)
        u0 = np.concatenate([prev[1:], prev[-1:]])
    else:
        u0 = np.asarray(warm, np.float64)
    return np.clip(u0, lo, hi)


def _check_inputs(d, x, u_ref, y_ref, w):
    x = np.asarray(x, np.float64)
    u_ref = np.asarray(u_ref, np.float64)
    y_ref = np.asarray(y_ref, np.float64)
    if x.shape != (3,) or u_ref.shape != (d.Np,) or y_ref.shape != (d.Np,):
        raise ValueError(f"need x [3], u_ref [{d.Np}], y_ref [{d.Np}]; got {x.shape}, {u_ref.shape}, {y_ref.shape}")
    return x, u_ref, y_ref, (d.w if w is None else np.asarray(w, np.float64))


class _Controller:
    def __init__(self, prob, *, fd="central", ftol=1e-10, maxiter=200):
        self.prob = prob
        self.data = problem_data(prob)
        if fd not in ("central", "forward"):
            raise ValueError(f"`fd` must be 'central' or 'forward', got {fd!r}")
        self.fd, self.ftol, self.maxiter = fd, float(ftol), int(maxiter)

    @property
    def bounds(self):
        d = self.data
        return [(d.u_min, d.u_max)] * d.Np

    def init_warm(self, u_ref):
        return np.clip(np.asarray(u_ref, np.float64), self.data.u_min, self.data.u_max)


# =============================================================================
# NMPC
# =============================================================================


class ScipyNMPC(_Controller):
    """Nominal NMPC (paper (79)) by SLSQP with the batched finite-difference gradient.

        min_{u_min <= u <= u_max}  ||u - u_ref||_V^2 + ||Y(x, u, theta_nom) - y_ref||_W^2

    Args:
        prob: the Problem (or a :class:`ProblemData`).
        fd: finite differences of the gradient, ``"central"`` or ``"forward"``.
        ftol: SLSQP's ``ftol``, taken relative to the initial cost (SLSQP's own
            test is absolute: ``ftol * max(Pi(u0), 1e-8)`` is passed).
        maxiter: SLSQP iteration limit.
        theta: model parameters (default theta_nom).
    """

    def __init__(self, prob, *, fd="central", ftol=1e-10, maxiter=200, theta=None):
        super().__init__(prob, fd=fd, ftol=ftol, maxiter=maxiter)
        self.theta = self.data.theta_nom if theta is None else np.asarray(theta, np.float64)

    def cost(self, x, u, u_ref, y_ref, w=None):
        """Pi(x, u, theta) (one integration)."""
        d = self.data
        e = np.asarray(u) - u_ref
        r = predict_outputs(d, x, u, self.theta, w) - y_ref
        return float(e @ d.V @ e + r @ d.W @ r)

    def cost_and_grad(self, x, u, u_ref, y_ref, w=None):
        """Pi and its gradient 2 V e + 2 G_u^T W r (one batched integration)."""
        d = self.data
        Y, _, G_u = fd_linearize(d, x, u, w, self.theta, wrt_theta=False, fd=self.fd)
        e, r = u - u_ref, Y - y_ref
        Ve, Wr = d.V @ e, d.W @ r
        return float(e @ Ve + r @ Wr), 2.0 * (Ve + G_u.T @ Wr)

    def solve(self, x, u_ref, y_ref, w=None, warm=None) -> BaselineSolution:
        d = self.data
        x, u_ref, y_ref, w = _check_inputs(d, x, u_ref, y_ref, w)
        u0 = _warm_u(warm, u_ref, d.u_min, d.u_max)
        fun = lambda u: self.cost_and_grad(x, u, u_ref, y_ref, w)
        f0 = fun(u0)
        cache = {u0.tobytes(): f0}

        def fun_cached(u):
            key = u.tobytes()
            if key not in cache:
                cache.clear()
                cache[key] = fun(u)
            return cache[key]

        res = so.minimize(fun_cached, u0, jac=True, method="SLSQP", bounds=self.bounds,
                          options=dict(ftol=self.ftol * max(f0[0], 1e-8), maxiter=self.maxiter))
        u = np.clip(res.x, d.u_min, d.u_max)
        value = float(res.fun) if np.array_equal(u, res.x) else self.cost(x, u, u_ref, y_ref, w)
        return BaselineSolution(u=u, value=value, converged=bool(res.success), nit=int(res.nit),
                                nfev=int(res.nfev), message=str(res.message))


# =============================================================================
# RNMPC (epigraph form)
# =============================================================================


def scenario_set(d: ProblemData, scenarios="extremes"):
    """The RNMPC scenario set as an [n_s, 6] array.

    ``"extremes"``: [theta_real, theta_mirror] (the paper's choice);
    ``"vertices"``: all 2^6 corners of the box; an array: used as given.
    """
    if isinstance(scenarios, str):
        if scenarios == "extremes":
            return np.stack([d.theta_real, d.theta_mirror])
        if scenarios == "vertices":
            n = d.theta_nom.shape[0]
            corners = np.array(list(itertools.product((-1.0, 1.0), repeat=n)))
            return d.theta_nom + corners * d.dtheta_max
        raise ValueError(f"`scenarios` must be 'extremes', 'vertices' or an array, got {scenarios!r}")
    S = np.atleast_2d(np.asarray(scenarios, np.float64))
    if S.ndim != 2 or S.shape[1] != d.theta_nom.shape[0] or not np.all(np.isfinite(S)):
        raise ValueError(f"`scenarios` array must be finite with shape (n_s, {d.theta_nom.shape[0]}), got {S.shape}")
    return S


class ScipyRNMPC(_Controller):
    """Min-max robust NMPC (paper (8)-(10), (80)) on its epigraph form, by SLSQP.

        min_{u, t} t   s.t.  Pi(x, u, theta_s) <= t  for every scenario s,  u_min <= u <= u_max

    The costs and FD gradients of all scenarios are one batched integration of
    ``n_s (1 + 2 Np)`` trajectories.

    Args:
        prob: the Problem.
        scenarios: ``"extremes"`` (default), ``"vertices"`` or an [n_s, 6] array.
        fd, ftol, maxiter: as for :class:`ScipyNMPC`.
    """

    def __init__(self, prob, scenarios="extremes", *, fd="central", ftol=1e-10, maxiter=200):
        super().__init__(prob, fd=fd, ftol=ftol, maxiter=maxiter)
        self.scenarios = scenario_set(self.data, scenarios)

    def costs(self, x, u, u_ref, y_ref, w=None):
        """[n_s] scenario costs at u (one batched integration)."""
        d = self.data
        Y = predict_states(d, x, np.asarray(u, np.float64), self.scenarios, w)[:, :, 0]
        e, r = u - u_ref, Y - y_ref
        return e @ d.V @ e + np.einsum("si,ij,sj->s", r, d.W, r)

    def costs_and_grads(self, x, u, u_ref, y_ref, w=None):
        """[n_s] costs and [n_s, Np] FD gradients of every scenario (one batched integration)."""
        d = self.data
        Np, ns = d.Np, self.scenarios.shape[0]
        hu = _fd_steps(u, d.u_max - d.u_min, self.fd)
        signs = (1.0, -1.0) if self.fd == "central" else (1.0,)
        per = np.vstack([u[None]] + [np.tile(u, (Np, 1)) + s * np.diag(hu) for s in signs])  # [1 + k Np, Np]
        U = np.tile(per, (ns, 1))
        Th = np.repeat(self.scenarios, per.shape[0], axis=0)
        Y = predict_states(d, x, U, Th, w)[:, :, 0].reshape(ns, per.shape[0], Np)
        Y0 = Y[:, 0]
        if self.fd == "central":
            G = (Y[:, 1:1 + Np] - Y[:, 1 + Np:]) / (2.0 * hu[None, :, None])  # [s, j(u), i(y)]
        else:
            G = (Y[:, 1:] - Y0[:, None]) / hu[None, :, None]
        e, r = u - u_ref, Y0 - y_ref
        Ve, Wr = d.V @ e, r @ d.W.T
        c = e @ Ve + np.einsum("si,si->s", r, Wr)
        g = 2.0 * (Ve[None] + np.einsum("sji,si->sj", G, Wr))
        return c, g

    def solve(self, x, u_ref, y_ref, w=None, warm=None) -> BaselineSolution:
        d = self.data
        Np = d.Np
        x, u_ref, y_ref, w = _check_inputs(d, x, u_ref, y_ref, w)
        u0 = _warm_u(warm, u_ref, d.u_min, d.u_max)
        cache = {}

        def cg(v):
            key = v[:Np].tobytes()
            if key not in cache:
                cache.clear()
                cache[key] = self.costs_and_grads(x, v[:Np].copy(), u_ref, y_ref, w)
            return cache[key]

        c0, _ = cg(np.concatenate([u0, [0.0]]))
        t0 = float(np.max(c0))
        v0 = np.concatenate([u0, [t0]])
        e_t = np.zeros(Np + 1)
        e_t[-1] = 1.0
        cons = dict(type="ineq", fun=lambda v: v[-1] - cg(v)[0],
                    jac=lambda v: np.hstack([-cg(v)[1], np.ones((self.scenarios.shape[0], 1))]))
        res = so.minimize(lambda v: v[-1], v0, jac=lambda v: e_t, method="SLSQP",
                          bounds=self.bounds + [(None, None)], constraints=[cons],
                          options=dict(ftol=self.ftol * max(t0, 1e-8), maxiter=self.maxiter))
        u = np.clip(res.x[:Np], d.u_min, d.u_max)
        cs = self.costs(x, u, u_ref, y_ref, w)
        return BaselineSolution(u=u, value=float(np.max(cs)), converged=bool(res.success), nit=int(res.nit),
                                nfev=int(res.nfev), message=str(res.message), worst=int(np.argmax(cs)),
                                scenario_values=cs)


# =============================================================================
# LRMPC: robust regularised least squares by the bilevel method
# =============================================================================


@dataclasses.dataclass
class RRLSResult:
    """Solution of :func:`rrls_scipy`.

    Attributes:
        z: [n] minimiser; lam: lambda*; value: the robust value J(lambda*).
        lam_min: ||C^T W C||; hard: lambda* = lambda_min (the limit lambda -> lambda_min+).
        interior_value, interior_lam: the best J(lambda) found by the scalar search.
        hard_value: J(lambda_min+) (inf when the hard-case equality is infeasible in the
            box, or when it was not needed: the search found an interior minimum).
        on_edge: the search ended within a few ``xatol`` of its bracket's edge
            ("left" / "right", or "" when inside).
        nfev: box QPs solved by the search; converged: the search and chosen QP succeeded.
    """

    z: np.ndarray
    lam: float
    value: float
    lam_min: float
    hard: bool
    interior_value: float
    interior_lam: float
    hard_value: float
    on_edge: str
    nfev: int
    converged: bool


def _psd_sqrt_rows(V):
    """R with R^T R = V for a symmetric PSD V (eigen-decomposition, so V may be singular)."""
    v, Q = np.linalg.eigh(0.5 * (V + V.T))
    return np.sqrt(np.maximum(v, 0.0))[:, None] * Q.T


def rrls_scipy(A, b, C, V, W, gamma, lo, hi, *, xatol=1e-5, delta_lo_rel=1e-12,
               eig_rtol=1e-10, hard_case=True) -> RRLSResult:
    """Robust regularised least squares by the paper's bilevel method, with scipy.

        min_{lo <= z <= hi}  max_{||xi|| <= gamma}  ||z||_V^2 + ||A z - b + C xi||_W^2

    With M = C^T W C = U diag(s) U^T (one ``eigh``), lambda_min = s_1, and for
    lambda = lambda_min + delta, delta > 0:

        ||A z - b||^2_{W(lambda)} = ||L^T (A z - b)||^2 + sum_i (P_i z - q_i)^2 / (delta + s_1 - s_i),

    W = L L^T, P = U^T C^T W A, q = U^T C^T W b. So the lower-level box QP is
    the bounded linear least-squares problem with rows [V^1/2; L^T A; P / sqrt(delta + gap)],
    solved exactly by ``lsq_linear(method="bvls")``, and
    J(lambda) = ||residual||^2 + lambda gamma^2. The upper level is
    ``minimize_scalar(method="bounded")`` over t = log(delta) on
    [log(delta_lo_rel lambda_min), log(delta_hi)], where delta_hi comes from
    J(lambda) >= lambda gamma^2.

    The hard case: as delta -> 0+ the top-eigenspace rows
    force P_top z = q_top, so J(lambda_min+) is the box QP with that equality
    (and lambda_min gamma^2, and the other eigen-directions as usual). J is
    convex in lambda, so this limit can only be optimal when the search runs
    into its left edge; then it is solved with SLSQP and compared with the
    search's best value: when it is feasible and not worse, the answer is that
    limit and lam = lambda_min. (The
    literal pseudo-inverse at lambda_min — dropping the top rows without the
    equality — would give the nominal answer instead.)

    Args:
        A: [p, n]; b: [p]; C: [p, m]; V: [n, n] PSD; W: [p, p] SPD; gamma >= 0;
        lo, hi: [n] bounds (lo < hi).
        xatol: absolute tolerance of the search in log(delta).
        delta_lo_rel: left edge of the search bracket, relative to lambda_min.
        eig_rtol: relative tolerance grouping eigenvalues into the top eigenspace.
        hard_case: solve the hard-case limit (False: the search alone).

    Returns:
        :class:`RRLSResult`.
    """
    A = np.atleast_2d(np.asarray(A, np.float64))
    p, n = A.shape
    b = np.asarray(b, np.float64).reshape(p)
    C = np.asarray(C, np.float64).reshape(p, -1)
    V = np.asarray(V, np.float64)
    W = np.asarray(W, np.float64)
    lo = np.asarray(lo, np.float64).reshape(n)
    hi = np.asarray(hi, np.float64).reshape(n)
    gamma = float(gamma)
    if gamma < 0:
        raise ValueError(f"`gamma` must be >= 0, got {gamma}")

    L = np.linalg.cholesky(0.5 * (W + W.T))
    R_base = np.vstack([_psd_sqrt_rows(V), L.T @ A])
    d_base = np.concatenate([np.zeros(n), L.T @ b])
    M = C.T @ W @ C
    s, U = np.linalg.eigh(0.5 * (M + M.T))
    s, U = s[::-1], U[:, ::-1]
    lam_min = max(float(s[0]), 0.0)
    CW = C.T @ W
    P, q = U.T @ (CW @ A), U.T @ (CW @ b)
    top = s >= lam_min * (1.0 - eig_rtol) if lam_min > 0 else np.ones_like(s, bool)
    gap = np.where(top, 0.0, lam_min - s)
    lsq_opts = dict(bounds=(lo, hi), method="bvls", tol=1e-13, lsmr_tol=None)

    def box_ls(R, d):
        res = so.lsq_linear(R, d, **lsq_opts)
        z = np.clip(res.x, lo, hi)
        r = R @ z - d
        return z, float(r @ r), bool(res.status >= 0)

    if gamma == 0.0 or lam_min == 0.0:
        # No uncertainty reaches the output: lambda* -> +inf (gamma = 0) or the
        # top rows vanish (C = 0): the nominal regularised least squares.
        z, val, ok = box_ls(R_base, d_base)
        return RRLSResult(z, float("inf") if gamma == 0 else lam_min, val + lam_min * gamma ** 2, lam_min,
                          gamma > 0, val, float("nan"), val, "", 1, ok)

    count = [0]

    def J(delta, return_z=False):
        count[0] += 1
        wts = 1.0 / np.sqrt(delta + gap)
        z, val, ok = box_ls(np.vstack([R_base, wts[:, None] * P]), np.concatenate([d_base, wts * q]))
        val += (lam_min + delta) * gamma ** 2
        return (z, val, ok) if return_z else val

    # ---- upper level: bounded scalar search in t = log(delta)
    delta0 = lam_min
    J0 = J(delta0)
    delta_lo = delta_lo_rel * lam_min
    delta_hi = 2.0 * max(J0 / gamma ** 2 - lam_min, delta0)  # J(lam) >= lam gamma^2 => lam* <= J0 / gamma^2
    t_lo, t_hi = np.log(delta_lo), np.log(delta_hi)
    res = so.minimize_scalar(lambda t: J(np.exp(t)), bounds=(t_lo, t_hi), method="bounded",
                             options=dict(xatol=xatol, maxiter=500))
    delta_int = float(np.exp(res.x))
    z_int, J_int, ok_int = J(delta_int, return_z=True)
    # In the hard case J is flat to rounding as delta -> 0, so fminbound stops
    # anywhere in that flat stretch: say "left" when J at the left edge is as low.
    edge = ""
    if J(delta_lo) <= J_int + 1e-13 * abs(J_int):
        edge = "left"
    elif t_hi - res.x < 1e-3 * (t_hi - t_lo):
        edge = "right"

    # ---- the hard case: the limit lambda -> lambda_min+ as an equality-constrained box QP
    # J is convex in lambda, so an interior minimum of the search rules the hard
    # case out; it is only a candidate when the search ran into the left edge.
    J_hard, z_hard = np.inf, None
    if hard_case and edge == "left":
        rest = ~top
        wr = 1.0 / np.sqrt(gap[rest])
        R0 = np.vstack([R_base, wr[:, None] * P[rest]])
        d0 = np.concatenate([d_base, wr * q[rest]])
        scale = np.linalg.norm(P[top], axis=1)
        Aeq, beq = P[top] / scale[:, None], q[top] / scale
        f0 = float(np.sum((R0 @ z_int - d0) ** 2))
        hres = so.minimize(lambda z: float(np.sum((R0 @ z - d0) ** 2)), z_int,
                           jac=lambda z: 2.0 * R0.T @ (R0 @ z - d0), method="SLSQP",
                           bounds=list(zip(lo, hi)),
                           constraints=[dict(type="eq", fun=lambda z: Aeq @ z - beq, jac=lambda z: Aeq)],
                           options=dict(ftol=1e-15 * max(f0, 1.0), maxiter=500))
        zh = np.clip(hres.x, lo, hi)
        viol = float(np.max(np.abs(Aeq @ zh - beq)))
        if viol <= 1e-9 * (1.0 + float(np.max(np.abs(beq)))) and hres.status in (0, 8, 9):
            z_hard = zh
            J_hard = float(np.sum((R0 @ zh - d0) ** 2)) + lam_min * gamma ** 2

    if z_hard is not None and J_hard <= J_int * (1.0 + 1e-12):
        return RRLSResult(z_hard, lam_min, J_hard, lam_min, True, J_int, lam_min + delta_int, J_hard,
                          edge, count[0], True)
    return RRLSResult(z_int, lam_min + delta_int, J_int, lam_min, False, J_int, lam_min + delta_int, J_hard,
                      edge, count[0], bool(res.success) and ok_int)


class ScipyLRMPC(_Controller):
    """Linearised min-max robust MPC (paper section 5) with numpy/scipy.

    Per solve: one batched FD integration gives G_nom, G_theta, G_u around
    (u_ref, theta_nom); then :func:`rrls_scipy` with A = G_u, b = y_ref - G_nom,
    z = u - u_ref, lo/hi = bounds - u_ref, and

    * ``uncertainty="ball"`` (the paper's): C = G_theta, gamma = ||dtheta_max||_2;
    * ``uncertainty="ellipsoid"``: C = G_theta diag(dtheta_max), gamma = 1 (or ``gamma``).

    ``warm`` is accepted for interface parity and ignored (the method has no
    iterate to warm-start: the search bracket is fixed by the data).

    Args:
        prob: the Problem.
        uncertainty: ``"ball"`` or ``"ellipsoid"``.
        gamma: override the radius (default as above).
        fd: finite differences, ``"central"`` (default) or ``"forward"``.
        xatol: tolerance of the lambda search in log(lambda - lambda_min).
    """

    def __init__(self, prob, uncertainty="ball", *, gamma=None, fd="central", xatol=1e-5):
        super().__init__(prob, fd=fd)
        if uncertainty not in ("ball", "ellipsoid"):
            raise ValueError(f"`uncertainty` must be 'ball' or 'ellipsoid', got {uncertainty!r}")
        self.uncertainty = uncertainty
        d = self.data
        if gamma is None:
            gamma = float(np.linalg.norm(d.dtheta_max)) if uncertainty == "ball" else 1.0
        self.gamma, self.xatol = float(gamma), float(xatol)

    def linear_data(self, x, u_ref, y_ref, w=None):
        """(A, b, C, gamma, lo, hi) of the robust least-squares problem at this sample."""
        d = self.data
        G_nom, G_t, G_u = fd_linearize(d, x, u_ref, w, wrt_theta=True, fd=self.fd)
        C = G_t if self.uncertainty == "ball" else G_t * d.dtheta_max[None, :]
        return G_u, y_ref - G_nom, C, self.gamma, d.u_min - u_ref, d.u_max - u_ref

    def solve(self, x, u_ref, y_ref, w=None, warm=None) -> BaselineSolution:
        d = self.data
        x, u_ref, y_ref, w = _check_inputs(d, x, u_ref, y_ref, w)
        A, b, C, gamma, lo, hi = self.linear_data(x, u_ref, y_ref, w)
        r = rrls_scipy(A, b, C, d.V, d.W, gamma, lo, hi, xatol=self.xatol)
        u = np.clip(u_ref + r.z, d.u_min, d.u_max)
        return BaselineSolution(u=u, value=r.value, converged=r.converged, nit=r.nfev, nfev=r.nfev + 1,
                                message="hard case (lambda* = lambda_min)" if r.hard else "interior",
                                lam=r.lam, lam_min=r.lam_min, hard=r.hard, on_edge=bool(r.on_edge))


# =============================================================================
# Closed loop
# =============================================================================


@dataclasses.dataclass
class ScipyTrajectory:
    """Closed loop of :func:`simulate_scipy` (the fields of :class:`lrmpc_jax.Trajectory`).

    Attributes:
        t: [steps+1] days.
        x: [steps+1, 3] plant states.
        u: [steps] applied inputs.
        y: [steps] measured outputs.
        y_ref, u_ref: [steps] references.
        error: [steps] X(t_{k+1}) - y_ref[k].
        info: the per-sample solutions.
        solve_time: [steps] wall-clock seconds of each ``ctrl.solve``.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_ref: np.ndarray
    u_ref: np.ndarray
    error: np.ndarray
    info: list[BaselineSolution]
    solve_time: np.ndarray


def _as_seq(name, v, n):
    a = np.asarray(v, np.float64)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"`{name}` must be a scalar or have shape ({n},), got {a.shape}")
    return a


def simulate_scipy(ctrl, x0, u_ref, y_ref, steps, theta_plant=None, noise=None,
                   light: Optional[Callable] = None) -> ScipyTrajectory:
    """Plain Python closed loop with the conventions of :func:`lrmpc_jax.simulate`.

    At sample k the controller sees [y_k, Q_k, S_k] with y_k = X_k + noise[k], the
    windows u_ref[k:k+Np] and y_ref[k:k+Np] (y_ref[j] targets X at t_{j+1}) and
    its previous solution as warm start (shifted, last entry repeated; at k = 0
    the same synthetic previous solution as ``lj.simulate``). The plant
    integrates the same RK4 with ``theta_plant`` (default theta_nom) and
    ``light(t)`` if given.

    Args:
        ctrl: a baseline controller.
        x0: [3] initial plant state.
        u_ref, y_ref: [steps + Np] sequences or scalars.
        steps: number of samples.
        theta_plant: [6] plant parameters.
        noise: None (no noise) or [steps] additive noise on the measured X
            (e.g. ``0.1 * jax.random.normal(key, (steps,))`` to replay lj.simulate's).
        light: None or a function t -> I of the plant's light.
    """
    d = ctrl.data
    Np = d.Np
    n = steps + Np
    u_ref = _as_seq("u_ref", u_ref, n)
    y_ref = _as_seq("y_ref", y_ref, n)
    noise = np.zeros(steps) if noise is None else _as_seq("noise", noise, steps)
    theta_plant = d.theta_nom if theta_plant is None else np.asarray(theta_plant, np.float64)
    x = np.asarray(x0, np.float64).copy()
    xs, us, ys, info, times = [x], [], [], [], []
    warm = BaselineSolution(u=np.concatenate([u_ref[:1], u_ref[:Np - 1]]), value=np.nan, converged=True)
    for k in range(steps):
        y = x[0] + noise[k]
        x_meas = x.copy()
        x_meas[0] = y
        t0 = time.perf_counter()
        sol = ctrl.solve(x_meas, u_ref[k:k + Np], y_ref[k:k + Np], warm=warm)
        times.append(time.perf_counter() - t0)
        u = float(sol.u[0])
        x = plant_step(d, x, u, theta_plant, t0=k * d.Ts, light=light)
        xs.append(x)
        us.append(u)
        ys.append(y)
        info.append(sol)
        warm = sol
    X = np.array(xs)
    return ScipyTrajectory(t=d.Ts * np.arange(steps + 1), x=X, u=np.array(us), y=np.array(ys),
                           y_ref=y_ref[:steps], u_ref=u_ref[:steps], error=X[1:, 0] - y_ref[:steps],
                           info=info, solve_time=np.array(times))
