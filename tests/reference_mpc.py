"""Independent numpy/scipy reference for constrained MIMO NMPC and min-max robust NMPC.

No JAX and nothing from ``lrmpc_jax``: this is the yardstick the package's
controllers are tested against. Any model works: give a numpy right-hand side
``f(x, u, theta) -> dx/dt`` (close over exogenous inputs if the model has any).

Prediction: single shooting, ``n_sub`` classical RK4 steps per sample with the
input held (the package's discretisation), states x_{k+1..k+Np} and outputs
y = h(x) at those samples.

Cost of one scenario theta (the same form as the package's tracking cost,
no factor 1/2)::

    J(U) = e_u' V e_u + e_y' W e_y + sum_k sum_j R_j (u_k,j - u_k-1,j)^2 + sum_k,i p_i eps_k,i
    e_u = vec(U - U_ref),  e_y = vec(Y - Y_ref),  u_-1 = u_prev

``vec`` is TIME-MAJOR: entry ``k * nu + j`` is input j at step k (``U.reshape(-1)``
of a ``[Np, nu]`` array), likewise ``k * ny + i`` for the outputs, so
``V = np.kron(np.eye(Np), np.diag(v))`` weights input j by v_j at every step.
The last term is the linear soft-constraint penalty with slacks eps >= 0
(``x_k,i - eps_k,i <= x_soft_max_i``; do-mpc's formulation); the reported cost
uses the smallest feasible slacks, eps = max(0, violation).

Constraints: input bounds at every step; hard state bounds x_min/x_max (+-inf
for none) and optional output bounds y_min/y_max on samples k+1..k+Np.

Solvers: :func:`solve_nmpc` (nominal) and :func:`solve_minmax` (min-max over a
list of theta scenarios in epigraph form: variables [U, t], minimise t s.t.
J_i(U) <= t and every scenario's constraints). Both use scipy SLSQP with a tight
``ftol`` from several starting points and return the best feasible solution.
Derivatives of the predictions are numerical: central finite differences of the
RK4 rollout (default, any model) or complex step (exact to rounding; needs a
complex-safe ``f``: no ``abs``/``max``/comparisons on the state); the cost and
constraint derivatives given the predictions are analytic.

Helpers to score another controller's answer: :func:`predict`, :func:`nmpc_cost`,
:func:`minmax_cost`, :func:`constraint_violation`.

Work in scaled variables (all O(1)) as with the package: SLSQP is not scale
invariant. Cost: with ``vectorized=True`` and complex step, one SLSQP start on
the CSTR (Np = 5, nu = 2) takes ~0.5 s; a min-max start over 3 scenarios ~3 s.
:func:`cstr_rhs_np` / :func:`cstr_rhs_np_scaled` are an independent
numpy transcription of do-mpc's CSTR for tests.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Optional

import numpy as np
from scipy.optimize import minimize

# ----------------------------------------------------------------------------- the CSTR in numpy
# do-mpc examples/CSTR/template_model.py (transcribed independently of lrmpc_jax/cases/cstr.py).
_CSTR = dict(
    K0_ab=1.287e12, K0_bc=1.287e12, K0_ad=9.043e9, E_A_ab=9758.3, E_A_bc=9758.3, E_A_ad=8560.0,
    H_R_ab=4.2, H_R_bc=-11.0, H_R_ad=-41.85, Rou=0.9342, Cp=3.01, Cp_k=2.0, A_R=0.215, V_R=10.01,
    m_k=5.0, T_in=130.0, K_w=4032.0, C_A0=(5.7 + 4.5) / 2.0,
)
#: scaling used by :func:`cstr_rhs_np_scaled`: x_s = x / CSTR_X_SCALE, u_s = u / CSTR_U_SCALE.
CSTR_X_SCALE = np.array([1.0, 1.0, 100.0, 100.0])
CSTR_U_SCALE = np.array([100.0, 2000.0])


def cstr_rhs_np(x, u, theta):
    """do-mpc CSTR, physical units: x = [C_a, C_b, T_R, T_K], u = [F, Q_dot], theta = [alpha, beta].

    Vectorised over trailing axes (x [4, ...], u [2, ...]) and complex-safe.
    """
    p = _CSTR
    C_a, C_b, T_R, T_K = x[0], x[1], x[2], x[3]
    F, Q_dot = u[0], u[1]
    alpha, beta = theta[0], theta[1]
    K_1 = beta * p["K0_ab"] * np.exp((-p["E_A_ab"]) / (T_R + 273.15))
    K_2 = p["K0_bc"] * np.exp((-p["E_A_bc"]) / (T_R + 273.15))
    K_3 = p["K0_ad"] * np.exp((-alpha * p["E_A_ad"]) / (T_R + 273.15))
    T_dif = T_R - T_K
    dC_a = F * (p["C_A0"] - C_a) - K_1 * C_a - K_3 * (C_a**2)
    dC_b = -F * C_b + K_1 * C_a - K_2 * C_b
    dT_R = ((K_1 * C_a * p["H_R_ab"] + K_2 * C_b * p["H_R_bc"] + K_3 * (C_a**2) * p["H_R_ad"]) / (-p["Rou"] * p["Cp"])
            + F * (p["T_in"] - T_R) + ((p["K_w"] * p["A_R"]) * (-T_dif)) / (p["Rou"] * p["Cp"] * p["V_R"]))
    dT_K = (Q_dot + p["K_w"] * p["A_R"] * T_dif) / (p["m_k"] * p["Cp_k"])
    return np.stack([dC_a, dC_b, dT_R, dT_K])


def _bcast(scale, a):
    """Reshape a [n] scale to broadcast against a [n, ...] array."""
    return scale.reshape((-1,) + (1,) * (np.ndim(a) - 1))


def cstr_rhs_np_scaled(x, u, theta):
    """The CSTR in scaled variables x_s = [C_a, C_b, T_R/100, T_K/100], u_s = [F/100, Q_dot/2000]."""
    x, u = np.asarray(x), np.asarray(u)
    dx = cstr_rhs_np(x * _bcast(CSTR_X_SCALE, x), u * _bcast(CSTR_U_SCALE, u), theta)
    return dx / _bcast(CSTR_X_SCALE, x)


# ----------------------------------------------------------------------------- integration
def rk4_sample(f, x, u, theta, Ts: float, n_sub: int):
    """One sample: ``n_sub`` classical RK4 steps of size ``Ts / n_sub`` with ``u`` held."""
    dt = Ts / n_sub
    for _ in range(n_sub):
        k1 = f(x, u, theta)
        k2 = f(x + 0.5 * dt * k1, u, theta)
        k3 = f(x + 0.5 * dt * k2, u, theta)
        k4 = f(x + dt * k3, u, theta)
        x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def rollout(f, x0, U, theta, Ts: float, n_sub: int):
    """States x_{1..Np} [Np, nx] from x0 [nx] under inputs U [Np, nu]."""
    x = np.asarray(x0)
    xs = []
    for u in np.asarray(U):
        x = rk4_sample(f, x, u, theta, Ts, n_sub)
        xs.append(x)
    return np.array(xs)


# ----------------------------------------------------------------------------- problem
def _vec_or_none(a, n, name):
    if a is None:
        return None
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"`{name}` must have {n} entries, got shape {a.shape}")
    return a


@dataclasses.dataclass(frozen=True)
class NMPCSpec:
    """A constrained MIMO NMPC problem for the reference solvers.

    Attributes:
        f: numpy ``f(x [nx], u [nu], theta) -> dx/dt [nx]``; with ``vectorized=True`` it
            must also accept x [nx, B], u [nu, B] (all perturbed rollouts then run as one batch).
        Ts, n_sub: sampling period and RK4 steps per sample.
        Np, nu, nx: horizon and sizes.
        u_min, u_max: [nu] input bounds (finite).
        x_min, x_max: [nx] hard state bounds on x_{k+1..k+Np} (None or +-inf entries: none).
        output: ``h(x [nx]) -> y [ny]`` (a scalar is read as ny = 1); None: y = x.
        ny: number of outputs (nx when ``output`` is None).
        y_min, y_max: [ny] optional hard output bounds.
        V: [Np nu, Np nu] input weight (None: 0); W: [Np ny, Np ny] output weight (None: I).
        R: [nu] diagonal rate penalty on u_k - u_{k-1} (u_-1 = u_prev); None: 0.
        x_soft_min, x_soft_max: [nx] soft state bounds (+-inf: none), penalised linearly by
            ``soft_penalty`` [nx] per unit violation per step through slacks eps >= 0.
        derivative: "central" (finite differences) or "complex" (complex step).
        fd_step: relative central-difference step (default eps^(1/3)).
        vectorized: ``f`` (and ``output``) accept a trailing batch axis (see ``f``); much faster.
    """

    f: Callable
    Ts: float
    n_sub: int
    Np: int
    nu: int
    nx: int
    u_min: Sequence[float]
    u_max: Sequence[float]
    x_min: Optional[Sequence[float]] = None
    x_max: Optional[Sequence[float]] = None
    output: Optional[Callable] = None
    ny: Optional[int] = None
    y_min: Optional[Sequence[float]] = None
    y_max: Optional[Sequence[float]] = None
    V: Optional[np.ndarray] = None
    W: Optional[np.ndarray] = None
    R: Optional[Sequence[float]] = None
    x_soft_min: Optional[Sequence[float]] = None
    x_soft_max: Optional[Sequence[float]] = None
    soft_penalty: Optional[Sequence[float]] = None
    derivative: str = "central"
    fd_step: float = float(np.finfo(float).eps ** (1.0 / 3.0))
    vectorized: bool = False

    def __post_init__(self):
        ny = self.nx if self.output is None else self.ny
        if ny is None:
            raise ValueError("`ny` is required with an `output` function")
        object.__setattr__(self, "ny", int(ny))
        for name in ("u_min", "u_max", "R"):
            object.__setattr__(self, name, _vec_or_none(getattr(self, name), self.nu, name))
        for name in ("x_min", "x_max", "x_soft_min", "x_soft_max", "soft_penalty"):
            object.__setattr__(self, name, _vec_or_none(getattr(self, name), self.nx, name))
        for name in ("y_min", "y_max"):
            object.__setattr__(self, name, _vec_or_none(getattr(self, name), self.ny, name))
        if not (np.all(np.isfinite(self.u_min)) and np.all(np.isfinite(self.u_max))
                and np.all(self.u_min <= self.u_max)):
            raise ValueError("`u_min`/`u_max` must be finite with u_min <= u_max")
        nU, nY = self.Np * self.nu, self.Np * self.ny
        V = np.zeros((nU, nU)) if self.V is None else np.asarray(self.V, dtype=np.float64)
        W = np.eye(nY) if self.W is None else np.asarray(self.W, dtype=np.float64)
        if V.shape != (nU, nU) or W.shape != (nY, nY):
            raise ValueError(f"`V` must be [{nU}, {nU}] and `W` [{nY}, {nY}], got {V.shape}, {W.shape}")
        object.__setattr__(self, "V", V)
        object.__setattr__(self, "W", W)
        if self.derivative not in ("central", "complex"):
            raise ValueError("`derivative` must be 'central' or 'complex'")
        if (self.x_soft_min is not None or self.x_soft_max is not None) and self.soft_penalty is None:
            raise ValueError("soft bounds need `soft_penalty`")

    # ---- constraint bookkeeping
    def soft_list(self):
        """[(state index, +1 for an upper / -1 for a lower bound, bound, penalty)]."""
        out = []
        for sign, b in ((1.0, self.x_soft_max), (-1.0, self.x_soft_min)):
            if b is None:
                continue
            for i in range(self.nx):
                if np.isfinite(b[i]):
                    out.append((i, sign, float(b[i]), float(self.soft_penalty[i])))
        return out

    def hard_list(self):
        """[(which: 'x' or 'y', index, +1 upper / -1 lower, bound)]: the constraint is sign (bound - v) >= 0."""
        out = []
        for which, lo, hi, n in (("x", self.x_min, self.x_max, self.nx), ("y", self.y_min, self.y_max, self.ny)):
            for sign, b in ((1.0, hi), (-1.0, lo)):
                if b is None:
                    continue
                for i in range(n):
                    if np.isfinite(b[i]):
                        out.append((which, i, sign, float(b[i])))
        return out


# ----------------------------------------------------------------------------- predictions + derivatives
class _Predictor:
    """Predicted states/outputs and their derivatives w.r.t. vec(U), cached at the last U."""

    def __init__(self, spec: NMPCSpec, x0, theta):
        self.s = spec
        self.x0 = np.asarray(x0, dtype=np.float64)
        self.theta = np.asarray(theta, dtype=np.float64)
        self._vkey = self._jkey = None

    def _outputs(self, X):
        """X [Np, nx, ...] -> Y [Np, ny, ...]."""
        s = self.s
        if s.output is None:
            return X
        ys = []
        for k in range(X.shape[0]):
            y = np.asarray(s.output(X[k]))
            if y.ndim == X[k].ndim - 1:  # scalar output
                y = y[None]
            ys.append(y)
        return np.array(ys)

    def _batch(self, Ub):
        """Ub [B, Np, nu] -> X [B, Np, nx], Y [B, Np, ny]."""
        s = self.s
        if s.vectorized:
            B = Ub.shape[0]
            x = np.repeat(self.x0.astype(Ub.dtype)[:, None], B, axis=1)
            xs = []
            for k in range(s.Np):
                x = rk4_sample(s.f, x, Ub[:, k, :].T, self.theta, s.Ts, s.n_sub)
                xs.append(x)
            X = np.array(xs)  # [Np, nx, B]
            Y = self._outputs(X)
            return np.moveaxis(X, -1, 0), np.moveaxis(Y, -1, 0)
        Xs, Ys = [], []
        for U in Ub:
            X = rollout(s.f, self.x0.astype(Ub.dtype), U, self.theta, s.Ts, s.n_sub)
            Xs.append(X)
            Ys.append(self._outputs(X))
        return np.array(Xs), np.array(Ys)

    def predict(self, U):
        X, Y = self._batch(np.asarray(U, dtype=np.float64).reshape(1, self.s.Np, self.s.nu))
        return X[0], Y[0]

    def values(self, u):
        """u = vec(U) -> (X [Np, nx], Y [Np, ny]), one rollout (cached at the last u)."""
        u = np.asarray(u, dtype=np.float64)
        key = u.tobytes()
        if key == self._jkey:
            return self._jval[:2]
        if self.s.vectorized:
            # the perturbed rollouts run as one batch at little extra cost, and SLSQP asks
            # for the gradient at nearly every point it evaluates: get both at once
            return self.jac(u)[:2]
        if key != self._vkey:
            self._vkey, self._vval = key, self.predict(u)
        return self._vval

    def jac(self, u):
        """u = vec(U) [Np nu] -> X [Np, nx], Y [Np, ny], dvec(X)/du [Np nx, Np nu], dvec(Y)/du."""
        s = self.s
        u = np.asarray(u, dtype=np.float64)
        key = u.tobytes()
        if key == self._jkey:
            return self._jval
        n = u.size
        E = np.eye(n)
        if s.derivative == "complex":
            h = 1e-30
            Ub = np.concatenate([u[None].astype(complex), u[None] + 1j * h * E]).reshape(n + 1, s.Np, s.nu)
            Xb, Yb = self._batch(Ub)
            X, Y = Xb[0].real, Yb[0].real
            JX = (Xb[1:].imag / h).reshape(n, -1).T
            JY = (Yb[1:].imag / h).reshape(n, -1).T
        else:
            hs = s.fd_step * np.maximum(1.0, np.abs(u))
            Ub = np.concatenate([u[None], u[None] + hs[:, None] * E, u[None] - hs[:, None] * E])
            Ub = Ub.reshape(2 * n + 1, s.Np, s.nu)
            Xb, Yb = self._batch(Ub)
            X, Y = Xb[0], Yb[0]
            JX = ((Xb[1:n + 1] - Xb[n + 1:]) / (2.0 * hs[:, None, None])).reshape(n, -1).T
            JY = ((Yb[1:n + 1] - Yb[n + 1:]) / (2.0 * hs[:, None, None])).reshape(n, -1).T
        self._jkey, self._jval = key, (X, Y, JX, JY)
        return self._jval


# ----------------------------------------------------------------------------- cost and constraints of one scenario
def _rate_matrix(Np, nu):
    """D with vec(Delta U) = D vec(U) - [u_prev, 0, ...]."""
    return np.kron(np.eye(Np) - np.eye(Np, k=-1), np.eye(nu))


class _Scenario:
    """Cost and constraints (values; gradients) for one theta; variables u = vec(U), eps [Np n_soft]."""

    def __init__(self, spec: NMPCSpec, x0, theta, u_ref, y_ref, u_prev):
        s = spec
        self.s, self.pred = s, _Predictor(s, x0, theta)
        self.u_ref = np.broadcast_to(np.asarray(u_ref, dtype=np.float64), (s.Np, s.nu)).reshape(-1)
        self.y_ref = np.broadcast_to(np.asarray(y_ref, dtype=np.float64), (s.Np, s.ny)).reshape(-1)
        self.u_prev = np.zeros(s.nu) if u_prev is None else np.asarray(u_prev, dtype=np.float64).reshape(s.nu)
        self.D = _rate_matrix(s.Np, s.nu)
        self.d0 = np.concatenate([self.u_prev, np.zeros((s.Np - 1) * s.nu)])
        self.Rt = np.tile(np.zeros(s.nu) if s.R is None else s.R, s.Np)
        soft, hard = s.soft_list(), s.hard_list()
        self.n_eps = s.Np * len(soft)
        self.pen = np.tile([p for (_, _, _, p) in soft], s.Np) if soft else np.zeros(0)
        # selection rows: soft residual r = Ssoft vec(X) - bsoft (needs eps >= r);
        # hard g = -(Sx vec(X) + Sy vec(Y)) + bhard >= 0
        nX, nY = s.Np * s.nx, s.Np * s.ny
        self.Ssoft = np.zeros((self.n_eps, nX))
        self.bsoft = np.zeros(self.n_eps)
        for k in range(s.Np):
            for m, (i, sign, b, _) in enumerate(soft):
                self.Ssoft[k * len(soft) + m, k * s.nx + i] = sign
                self.bsoft[k * len(soft) + m] = sign * b
        nh = s.Np * len(hard)
        self.Sx, self.Sy, self.bhard = np.zeros((nh, nX)), np.zeros((nh, nY)), np.zeros(nh)
        for k in range(s.Np):
            for m, (which, i, sign, b) in enumerate(hard):
                row = k * len(hard) + m
                if which == "x":
                    self.Sx[row, k * s.nx + i] = sign
                else:
                    self.Sy[row, k * s.ny + i] = sign
                self.bhard[row] = sign * b
        self.n_hard = nh

    def cost(self, u, eps):
        s = self.s
        _, Y = self.pred.values(u)
        eu, ey, du = u - self.u_ref, Y.reshape(-1) - self.y_ref, self.D @ u - self.d0
        return float(eu @ s.V @ eu + ey @ s.W @ ey + du @ (self.Rt * du) + self.pen @ eps)

    def cost_grad(self, u, eps):
        """(dJ/du, dJ/deps)."""
        s = self.s
        _, Y, _, JY = self.pred.jac(u)
        eu, ey, du = u - self.u_ref, Y.reshape(-1) - self.y_ref, self.D @ u - self.d0
        gu = 2.0 * (s.V @ eu) + 2.0 * (JY.T @ (s.W @ ey)) + 2.0 * (self.D.T @ (self.Rt * du))
        return gu, self.pen.copy()

    def constraints(self, u, eps):
        """c >= 0: the hard bounds, then the soft ones (eps - r >= 0)."""
        X, Y = self.pred.values(u)
        gh = self.bhard - self.Sx @ X.reshape(-1) - self.Sy @ Y.reshape(-1)
        return np.concatenate([gh, eps - (self.Ssoft @ X.reshape(-1) - self.bsoft)])

    def constraints_jac(self, u, eps):
        """(dc/du, dc/deps)."""
        _, _, JX, JY = self.pred.jac(u)
        Ju = np.vstack([-(self.Sx @ JX) - self.Sy @ JY, -(self.Ssoft @ JX)])
        Je = np.vstack([np.zeros((self.n_hard, self.n_eps)), np.eye(self.n_eps)])
        return Ju, Je

    def min_slack(self, u):
        X, _ = self.pred.values(u)
        return np.maximum(self.Ssoft @ X.reshape(-1) - self.bsoft, 0.0)

    def exact_cost(self, u):
        return self.cost(u, self.min_slack(u))

    def hard_violation(self, u):
        gh = self.constraints(u, self.min_slack(u))[: self.n_hard]
        return float(max(0.0, -gh.min())) if gh.size else 0.0


# ----------------------------------------------------------------------------- public evaluation helpers
def predict(spec: NMPCSpec, x0, U, theta):
    """(X [Np, nx], Y [Np, ny]) for inputs U [Np, nu]."""
    return _Predictor(spec, x0, theta).predict(U)


def nmpc_cost(spec: NMPCSpec, x0, U, theta, u_ref=0.0, y_ref=0.0, u_prev=None) -> float:
    """J(U) with the smallest feasible slacks (the exact soft-penalised cost)."""
    sc = _Scenario(spec, x0, theta, u_ref, y_ref, u_prev)
    u = np.asarray(U, dtype=np.float64).reshape(-1)
    return sc.exact_cost(u)


def minmax_cost(spec: NMPCSpec, x0, U, thetas, u_ref=0.0, y_ref=0.0, u_prev=None) -> float:
    """max_i J_i(U) over the scenarios ``thetas`` [n_s, ntheta]."""
    return max(nmpc_cost(spec, x0, U, th, u_ref, y_ref, u_prev) for th in np.atleast_2d(thetas))


def constraint_violation(spec: NMPCSpec, x0, U, thetas) -> float:
    """Largest hard-constraint violation (states, outputs, inputs) over the scenarios (0: feasible)."""
    U = np.asarray(U, dtype=np.float64)
    u = U.reshape(-1)
    lo, hi = np.tile(spec.u_min, spec.Np), np.tile(spec.u_max, spec.Np)
    v = float(max(0.0, np.max(lo - u), np.max(u - hi)))
    for th in np.atleast_2d(thetas):
        v = max(v, _Scenario(spec, x0, th, 0.0, 0.0, None).hard_violation(u))
    return v


# ----------------------------------------------------------------------------- results
@dataclasses.dataclass
class ReferenceSolution:
    """Best solution over the starts.

    Attributes:
        u: [Np, nu] inputs.
        cost: nominal J(u) (solve_nmpc) or max_i J_i(u) (solve_minmax), exact soft penalties.
        status: "optimal" (SLSQP converged, feasible), "feasible" (feasible, SLSQP stopped
            otherwise, e.g. iteration limit) or "infeasible" (least-violating point returned).
        max_violation: largest hard-constraint violation at u (over all scenarios).
        x, y: [Np, nx], [Np, ny] predictions at u (nominal / first scenario).
        scenario_costs: [n_s] J_i(u) (one entry for solve_nmpc).
        n_starts, n_converged: starts tried / converged feasibly.
        n_at_best: converged starts whose cost is within ``agree_rtol`` of the best (a
            confidence check that the optimum is global among the starts).
        runs: per start (cost, scipy status, violation, message).
    """

    u: np.ndarray
    cost: float
    status: str
    max_violation: float
    x: np.ndarray
    y: np.ndarray
    scenario_costs: np.ndarray
    n_starts: int
    n_converged: int
    n_at_best: int
    runs: list


def _default_starts(spec: NMPCSpec, u_prev, u_ref, n_random, seed):
    lo, hi = spec.u_min, spec.u_max
    cands = [0.5 * (lo + hi), lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo)]
    if u_prev is not None:
        cands.insert(0, np.clip(np.asarray(u_prev, dtype=np.float64).reshape(spec.nu), lo, hi))
    starts = [np.tile(c, (spec.Np, 1)) for c in cands]
    if u_ref is not None:
        starts.insert(0, np.clip(np.broadcast_to(np.asarray(u_ref, dtype=np.float64), (spec.Np, spec.nu)), lo, hi))
    rng = np.random.default_rng(seed)
    starts += [lo + (hi - lo) * rng.random((spec.Np, spec.nu)) for _ in range(n_random)]
    return starts


#: slack variables are optimised as sigma = eps * penalty**SLACK_GAMMA (see _run_starts).
SLACK_GAMMA = 1.0


def _run_starts(scenarios, starts, ftol, maxiter, feas_tol, agree_rtol, minmax, n_polish=2):
    """SLSQP from every start; variables z = [u, (t), sigma_1, ..., sigma_S].

    Slacks are optimised in scaled form sigma = eps * p**SLACK_GAMMA: with raw slacks
    (p = 1e4 next to costs ~1e-2) SLSQP stalled at spurious points and took hundreds of
    iterations on the min-max problem. SLSQP's absolute ``ftol`` is scaled by
    max(1, J(start)) and, when the cost ends far below that, SLSQP is restarted from its
    result (up to ``n_polish`` times) with the scale of the current cost. (Dividing the
    cost by J(start) instead made the steps of SLSQP's initial unit Hessian far too long.)
    """
    s = scenarios[0].s
    nU, S = s.Np * s.nu, len(scenarios)
    ne = scenarios[0].n_eps
    nt = 1 if minmax else 0
    off = [nU + nt + i * ne for i in range(S)]
    nz = nU + nt + S * ne
    c_eps = np.where(scenarios[0].pen > 0, scenarios[0].pen, 1.0) ** -SLACK_GAMMA  # eps = c_eps sigma
    u_lo, u_hi = np.tile(s.u_min, s.Np), np.tile(s.u_max, s.Np)

    def split(z):
        return z[:nU], [c_eps * z[o:o + ne] for o in off]

    def fun(z):
        u, eps = split(z)
        return float(z[nU]) if minmax else scenarios[0].cost(u, eps[0])

    def grad(z):
        g = np.zeros(nz)
        if minmax:
            g[nU] = 1.0
            return g
        u, eps = split(z)
        gu, ge = scenarios[0].cost_grad(u, eps[0])
        g[:nU], g[off[0]:off[0] + ne] = gu, ge * c_eps
        return g

    def cons(z):
        u, eps = split(z)
        out = []
        for i, sc in enumerate(scenarios):
            out.append(sc.constraints(u, eps[i]))
            if minmax:  # t - J_i >= 0
                out.append(np.array([z[nU] - sc.cost(u, eps[i])]))
        return np.concatenate(out)

    def cons_jac(z):
        u, eps = split(z)
        rows = []
        for i, sc in enumerate(scenarios):
            Ju, Je = sc.constraints_jac(u, eps[i])
            Jz = np.zeros((Ju.shape[0], nz))
            Jz[:, :nU], Jz[:, off[i]:off[i] + ne] = Ju, Je * c_eps
            rows.append(Jz)
            if minmax:
                gu, ge = sc.cost_grad(u, eps[i])
                row = np.zeros((1, nz))
                row[0, :nU], row[0, nU], row[0, off[i]:off[i] + ne] = -gu, 1.0, -ge * c_eps
                rows.append(row)
        return np.vstack(rows)

    bounds = ([(float(a), float(b)) for a, b in zip(u_lo, u_hi, strict=True)]
              + [(None, None)] * nt + [(0.0, None)] * (S * ne))
    n_cons = S * (scenarios[0].n_hard + ne + nt)
    constraints = [{"type": "ineq", "fun": cons, "jac": cons_jac}] if n_cons else []

    def violation(u):
        v = float(max(0.0, np.max(u_lo - u), np.max(u - u_hi)))
        return max([v] + [sc.hard_violation(u) for sc in scenarios])

    runs, best = [], None
    for U0 in starts:
        u0 = np.clip(np.asarray(U0, dtype=np.float64).reshape(-1), u_lo, u_hi)
        sig0 = [sc.min_slack(u0) / np.where(c_eps > 0, c_eps, 1.0) for sc in scenarios]
        J0 = max(sc.exact_cost(u0) for sc in scenarios)
        t0 = [np.array([J0])] if minmax else []
        z = np.concatenate([u0] + t0 + sig0)
        J_scale = max(1.0, J0)
        for _ in range(1 + n_polish):
            # SLSQP's ftol is absolute: make it relative to the cost (rounding of J ~ 65 is
            # above 1e-14, and SLSQP then ran into its iteration limit)
            res = minimize(fun, z, jac=grad, method="SLSQP", bounds=bounds, constraints=constraints,
                           options={"ftol": ftol * J_scale, "maxiter": maxiter})
            u = np.clip(res.x[:nU], u_lo, u_hi)
            costs = np.array([sc.exact_cost(u) for sc in scenarios])
            J = float(costs.max())
            if J_scale <= 10.0 * max(1.0, J):
                break
            # the cost fell far below the start's: polish from here with ftol relative to it
            z, J_scale = res.x.copy(), max(1.0, J)
        J, viol = float(costs.max()), violation(u)
        runs.append((J, int(res.status), viol, str(res.message)))
        feasible = viol <= feas_tol
        rank = (0 if (feasible and res.success) else 1 if feasible else 2, 0.0 if feasible else viol, J)
        if best is None or rank < best[0]:
            best = (rank, u, costs, J, viol)
    rank, u, costs, J, viol = best
    status = ("optimal", "feasible", "infeasible")[rank[0]]
    conv = [r for r in runs if r[1] == 0 and r[2] <= feas_tol]
    n_at_best = sum(1 for r in conv if abs(r[0] - J) <= agree_rtol * max(abs(J), 1e-300))
    U = u.reshape(s.Np, s.nu)
    X, Y = scenarios[0].pred.predict(U)
    return ReferenceSolution(u=U, cost=J, status=status, max_violation=viol, x=X, y=Y, scenario_costs=costs,
                             n_starts=len(starts), n_converged=len(conv), n_at_best=n_at_best, runs=runs)


# ----------------------------------------------------------------------------- solvers
def solve_nmpc(spec: NMPCSpec, x0, theta, u_ref=0.0, y_ref=0.0, u_prev=None, *, starts=None, n_random=2, seed=0,
               ftol=1e-14, maxiter=1000, feas_tol=1e-8, agree_rtol=1e-6) -> ReferenceSolution:
    """Nominal NMPC: min_U J(U) s.t. input, state (and output) bounds, by SLSQP from several starts.

    Args:
        spec: the problem; x0: [nx] current state; theta: the model parameters.
        u_ref: [Np, nu] (or broadcastable) input reference; y_ref: [Np, ny] output reference.
        u_prev: [nu] the previous input for the rate penalty (None: zeros).
        starts: list of [Np, nu] initial guesses (None: u_ref, u_prev, mid-box, 1/4 and
            3/4 of the box, held over the horizon, plus ``n_random`` random ones).
    """
    if starts is None:
        starts = _default_starts(spec, u_prev, u_ref, n_random, seed)
    sc = _Scenario(spec, x0, theta, u_ref, y_ref, u_prev)
    return _run_starts([sc], starts, ftol, maxiter, feas_tol, agree_rtol, minmax=False)


def solve_minmax(spec: NMPCSpec, x0, thetas, u_ref=0.0, y_ref=0.0, u_prev=None, *, starts=None, n_random=2, seed=0,
                 nominal_start=True, ftol=1e-14, maxiter=1000, feas_tol=1e-8, agree_rtol=1e-6) -> ReferenceSolution:
    """Min-max (robust) NMPC over scenarios, epigraph form.

    ``min_{U, t} t  s.t.  J_i(U) <= t  and  the constraints of every scenario i``
    (each scenario has its own soft-constraint slacks). ``thetas`` [n_s, ntheta].
    With ``nominal_start`` the nominal NMPC solution of the first scenario is added
    to the starts.
    """
    thetas = np.atleast_2d(np.asarray(thetas, dtype=np.float64))
    if starts is None:
        starts = _default_starts(spec, u_prev, u_ref, n_random, seed)
    starts = list(starts)
    if nominal_start:
        nom = solve_nmpc(spec, x0, thetas[0], u_ref, y_ref, u_prev, starts=starts[:2], ftol=ftol, maxiter=maxiter)
        starts.insert(0, nom.u)
    scs = [_Scenario(spec, x0, th, u_ref, y_ref, u_prev) for th in thetas]
    return _run_starts(scs, starts, ftol, maxiter, feas_tol, agree_rtol, minmax=True)
