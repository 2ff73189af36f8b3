"""The CSTR of do-mpc's robust MPC example (``examples/CSTR``), as a JAX model.

A continuously stirred tank reactor with the van de Vusse reactions
A -> B -> C and 2A -> D, a cooling jacket, two inputs and two uncertain
parameters::

    K_1 = beta K0_ab exp(-E_A_ab / (T_R + 273.15))
    K_2 =      K0_bc exp(-E_A_bc / (T_R + 273.15))
    K_3 =      K0_ad exp(-alpha E_A_ad / (T_R + 273.15))
    T_dif = T_R - T_K

    dC_a/dt = F (C_A0 - C_a) - K_1 C_a - K_3 C_a^2
    dC_b/dt = -F C_b + K_1 C_a - K_2 C_b
    dT_R/dt = (K_1 C_a H_R_ab + K_2 C_b H_R_bc + K_3 C_a^2 H_R_ad) / (-rho Cp)
              + F (T_in - T_R) - K_w A_R T_dif / (rho Cp V_R)
    dT_K/dt = (Q_dot + K_w A_R T_dif) / (m_k Cp_k)

Physical variables: x = [C_a, C_b, T_R, T_K] (mol/l, mol/l, degC, degC),
u = [F, Q_dot], theta = [alpha, beta] (nominal [1, 1]), time in hours. The
model has no exogenous input: ``nw = 0`` and ``w`` is an empty vector
(``jnp.zeros(0)``), which every ``jnp`` operation here accepts.

Units (checked by dimensional analysis, they differ from do-mpc's plot labels):

- ``F`` multiplies concentrations directly in ``F (C_A0 - C_a)``, so it is a
  *dilution rate* Vdot/V_R in 1/h (do-mpc's original template comments
  "F = Vdot/V_R [h^-1]"; its plots label it "Flow [l/h]").
- ``Q_dot`` is added to ``K_w A_R T_dif`` (kJ/h) and divided by ``m_k Cp_k``
  (kJ/K), so it is a heat flow in kJ/h (do-mpc's plots label it "Q [kW]").
  ``Q_dot <= 0`` is heat *removed* from the jacket (cooling); the bounds are
  ``[-8500, 0]``.
- The activation "energies" are already divided by the gas constant (they are
  in K: ``exp(-E / (T_R + 273.15))`` with T_R in degC).

Scaling (the variables the :data:`CSTR` model uses)
---------------------------------------------------
The :data:`CSTR` model's states and inputs are *scaled*::

    x_s = [C_a, C_b, T_R / 100, T_K / 100]      (X_SCALE = [1, 1, 100, 100])
    u_s = [F / 100, Q_dot / 2000]               (U_SCALE = [100, 2000])

and its right-hand side is ``dx_s/dt = f(x_s * X_SCALE, u_s * U_SCALE) / X_SCALE``
(time stays in hours). Why: in physical units the two inputs differ by two
orders of magnitude (F in [5, 100], Q_dot in [-8500, 0]) and so do the
states (concentrations ~1, temperatures ~130). The package's solvers work on
the raw variables: Gauss-Newton/box-QP steps and their stopping tolerances are
absolute in u, the Hessian ``J^T W J`` of the output w.r.t. the inputs has a
condition number growing with the square of the input-scale ratio (~1e4 in
physical units from the scales alone), finite differences and line searches
use one step size for all entries, and the linearised min-max (LRMPC) and the
EKF measure sensitivities and covariances with Euclidean norms. Scaling every
variable to O(1) makes all of these well posed. The scale factors are exactly
do-mpc's (``mpc.scaling['_x', 'T_R'] = mpc.scaling['_x', 'T_K'] = 100``,
``mpc.scaling['_u', 'F'] = 100``, ``mpc.scaling['_u', 'Q_dot'] = 2000``), so
the scaled problem is the one do-mpc's IPOPT sees, and do-mpc's rate
penalties (which do-mpc applies to its *scaled* inputs, see
:data:`CSTR_DATA`) carry over unchanged. C_a and C_b are not scaled, so the
output ``y = C_b`` is in physical units (mol/l) in both variable sets.

Convert with :func:`scale_x` / :func:`unscale_x` / :func:`scale_u` /
:func:`unscale_u`; :func:`cstr_rhs_physical` is the unscaled right-hand side.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..model import Model

__all__ = ["K0_AB", "K0_BC", "K0_AD", "E_A_AB", "E_A_BC", "E_A_AD", "H_R_AB", "H_R_BC", "H_R_AD", "RHO", "CP",
    "CP_K", "A_R", "V_R", "M_K", "T_IN", "K_W", "C_A0", "KELVIN", "X_SCALE", "U_SCALE", "CSTR_STATE_NAMES",
    "CSTR_INPUT_NAMES", "CSTR_THETA_NAMES", "CSTR_THETA_NOM", "scale_x", "unscale_x", "scale_u", "unscale_u",
    "cstr_rhs_physical", "cstr_rhs", "cstr_output", "CSTR", "CSTRData", "CSTR_DATA", "cstr_steady_input",
    "cstr_problem"]

# ----------------------------------------------------------------------------- constants
# All physical constants of the model, in do-mpc's units (time in hours).

#: pre-exponential factor of A -> B [1/h].
K0_AB = 1.287e12
#: pre-exponential factor of B -> C [1/h].
K0_BC = 1.287e12
#: pre-exponential factor of 2A -> D [l/(mol h)].
K0_AD = 9.043e9
#: activation energy / gas constant of A -> B [K].
E_A_AB = 9758.3
#: activation energy / gas constant of B -> C [K].
E_A_BC = 9758.3
#: activation energy / gas constant of 2A -> D [K].
E_A_AD = 8560.0
#: reaction enthalpy of A -> B [kJ/mol A] (endothermic).
H_R_AB = 4.2
#: reaction enthalpy of B -> C [kJ/mol B] (exothermic).
H_R_BC = -11.0
#: reaction enthalpy of 2A -> D [kJ/mol A] (exothermic).
H_R_AD = -41.85
#: density of the reactor contents [kg/l].
RHO = 0.9342
#: heat capacity of the reactor contents [kJ/(kg K)].
CP = 3.01
#: heat capacity of the coolant [kJ/(kg K)].
CP_K = 2.0
#: area of the reactor wall [m^2].
A_R = 0.215
#: reactor volume [l].
V_R = 10.01
#: coolant mass [kg].
M_K = 5.0
#: inflow temperature [degC].
T_IN = 130.0
#: heat-transfer coefficient of the wall [kJ/(h m^2 K)].
K_W = 4032.0
#: concentration of A in the feed [mol/l] (do-mpc: (5.7 + 4.5) / 2).
C_A0 = 5.1
#: offset from degC to K.
KELVIN = 273.15

#: the model's state scale: x_s = x / X_SCALE (see the module docstring).
X_SCALE = (1.0, 1.0, 100.0, 100.0)
#: the model's input scale: u_s = u / U_SCALE (do-mpc's ``mpc.scaling``).
U_SCALE = (100.0, 2000.0)

CSTR_STATE_NAMES = ("C_a", "C_b", "T_R", "T_K")
CSTR_INPUT_NAMES = ("F", "Q_dot")
CSTR_THETA_NAMES = ("alpha", "beta")
CSTR_THETA_NOM = (1.0, 1.0)

_XS = np.asarray(X_SCALE, dtype=np.float64)
_US = np.asarray(U_SCALE, dtype=np.float64)


# ----------------------------------------------------------------------------- scaling helpers
def _arr(a):
    """Keep jax arrays/tracers as they are; turn lists/tuples into float64 numpy arrays."""
    return a if hasattr(a, "shape") else np.asarray(a, dtype=np.float64)


def scale_x(x):
    """Physical state [..., 4] -> the model's scaled state (T_R, T_K divided by 100)."""
    return _arr(x) / _XS


def unscale_x(x_s):
    """The model's scaled state [..., 4] -> physical state [C_a, C_b, T_R, T_K]."""
    return _arr(x_s) * _XS


def scale_u(u):
    """Physical input [..., 2] = [F, Q_dot] -> the model's scaled input [F/100, Q_dot/2000]."""
    return _arr(u) / _US


def unscale_u(u_s):
    """The model's scaled input [..., 2] -> physical input [F (1/h), Q_dot (kJ/h)]."""
    return _arr(u_s) * _US


# ----------------------------------------------------------------------------- right-hand sides
def cstr_rhs_physical(x, u, theta):
    """Unscaled CSTR right-hand side (do-mpc's equations, physical units).

    Args:
        x: [4] state [C_a (mol/l), C_b (mol/l), T_R (degC), T_K (degC)].
        u: [2] input [F (1/h), Q_dot (kJ/h, <= 0 cools)].
        theta: [2] uncertain parameters [alpha, beta] (nominal [1, 1]).

    Returns:
        [4] dx/dt per hour.
    """
    C_a, C_b, T_R, T_K = x[0], x[1], x[2], x[3]
    F, Q_dot = u[0], u[1]
    alpha, beta = theta[0], theta[1]
    T_abs = T_R + KELVIN
    K_1 = beta * K0_AB * jnp.exp(-E_A_AB / T_abs)
    K_2 = K0_BC * jnp.exp(-E_A_BC / T_abs)
    K_3 = K0_AD * jnp.exp(-alpha * E_A_AD / T_abs)
    T_dif = T_R - T_K
    dC_a = F * (C_A0 - C_a) - K_1 * C_a - K_3 * C_a**2
    dC_b = -F * C_b + K_1 * C_a - K_2 * C_b
    dT_R = ((K_1 * C_a * H_R_AB + K_2 * C_b * H_R_BC + K_3 * C_a**2 * H_R_AD) / (-RHO * CP)
            + F * (T_IN - T_R) - K_W * A_R * T_dif / (RHO * CP * V_R))
    dT_K = (Q_dot + K_W * A_R * T_dif) / (M_K * CP_K)
    return jnp.stack([dC_a, dC_b, dT_R, dT_K])


def cstr_rhs(x, u, w, theta):
    """The :data:`CSTR` model's right-hand side, in scaled variables.

    ``dx_s/dt = cstr_rhs_physical(x_s * X_SCALE, u_s * U_SCALE, theta) / X_SCALE``.

    Args:
        x: [4] scaled state [C_a, C_b, T_R/100, T_K/100].
        u: [2] scaled input [F/100, Q_dot/2000].
        w: [0] (no exogenous input; ignored).
        theta: [2] parameters (alpha, beta).
    """
    del w
    return cstr_rhs_physical(x * _XS, u * _US, theta) / _XS


def cstr_output(x):
    """Output y = C_b (mol/l): the same entry in the scaled and the physical state."""
    return x[1]


#: the CSTR model in scaled variables (see the module docstring).
CSTR = Model(
    rhs=cstr_rhs,
    output=cstr_output,
    nx=4,
    nu=2,  # u = [F/100, Q_dot/2000]
    ny=1,  # y = C_b
    nw=0,
    ntheta=2,
    state_names=("C_a", "C_b", "T_R/100", "T_K/100"),
    theta_names=CSTR_THETA_NAMES,
    w_names=(),
    # physical limits (not the MPC bounds): concentrations >= 0, temperatures above
    # absolute zero (-273.15 degC = -2.7315 scaled)
    state_lower=(0.0, 0.0, -KELVIN / 100.0, -KELVIN / 100.0),
    state_strict=(False, False, True, True),
    # No signs: C_b always grows with beta (A -> B faster), but the sign of alpha's effect
    # depends on the operating point (a larger alpha slows 2A -> D: more A, hence more B, at
    # moderate feed with cooling; but less reaction heat, a cooler reactor and less B at
    # F = 100, Q_dot = 0; see tests/test_cstr_model.py). The RNMPC "extremes" scenarios
    # would be silently wrong, so they are not offered: use scenarios="vertices" (the 4
    # corners of the box) or CSTR_DATA.scenarios() (do-mpc's 9 combinations).
    theta_increases_output=None,
    measured_output_index=1,
    theta_positive=True,
    name="cstr",
)


# ----------------------------------------------------------------------------- problem data
class CSTRData(NamedTuple):
    """do-mpc's CSTR MPC set-up (``examples/CSTR/template_mpc.py``), in PHYSICAL units.

    The ``*_scaled`` properties give the same data in the :data:`CSTR` model's
    scaled variables. Bounds apply to the predicted states x_{k+1..k+Np}
    (do-mpc bounds x_1..x_N; it places the nonlinear/soft constraints at
    x_0..x_{N-1}, a one-sample shift that only matters at the horizon ends).

    Attributes:
        Ts: sampling period [h] (do-mpc ``t_step``).
        Np: prediction horizon [samples] (do-mpc ``n_horizon``).
        n_sub: RK4 steps per sample used here (do-mpc uses Radau collocation,
            degree 2); Td = Ts / n_sub. 10 steps reproduce the exact one-sample
            map to ~1e-7 relative (tests/test_cstr_model.py).
        x0: initial state [C_a, C_b, T_R, T_K].
        x_min, x_max: hard state bounds (``inf`` for none; T_R has no hard upper bound).
        x_soft_max: soft upper bounds (only T_R <= 140); a violation costs
            ``soft_penalty`` per unit (K) per stage, linearly: do-mpc adds a slack
            eps_k >= 0 per stage, ``T_R - eps_k <= 140`` and ``penalty * eps_k`` to the cost.
        soft_penalty: [4] linear penalty per unit of soft-bound violation (1e2 on T_R).
        u_min, u_max: input bounds [F, Q_dot].
        y_ref: set-point of C_b; cost (C_b - 0.6)^2 per stage (lterm) and at the end
            (mterm), i.e. weight 1 on each of y_{k+1}..y_{k+Np} (:meth:`output_weight`).
        stage_weight, terminal_weight: the weights of those two terms.
        rterm: rate penalties ``(0.1, 1e-3)`` on (Delta F, Delta Q_dot) as passed to
            do-mpc's ``set_rterm``. NOTE: do-mpc applies them to its *scaled* inputs
            (``rterm . (u_s,k - u_s,k-1)^2`` with u_s = u / rterm_u_scale), so the physical
            weights are ``rterm / rterm_u_scale**2`` (:attr:`rate_weight_physical`).
        rterm_u_scale: do-mpc's input scaling the rterm acts on (= U_SCALE).
        u_prev0: the previous input at the first step (do-mpc's default ``mpc.u0`` is 0).
        theta_nom, dtheta_max: nominal parameters and the half-widths of the box
            spanned by do-mpc's uncertainty values.
        alpha_values, beta_values: do-mpc's ``set_uncertainty_values`` (3 x 3 = 9
            scenarios, robust horizon 1; do-mpc minimises their *average* cost).
    """

    Ts: float = 0.005
    Np: int = 20
    n_sub: int = 10
    x0: tuple[float, ...] = (0.8, 0.5, 134.14, 130.0)
    x_min: tuple[float, ...] = (0.1, 0.1, 50.0, 50.0)
    x_max: tuple[float, ...] = (2.0, 2.0, float("inf"), 140.0)
    x_soft_max: tuple[float, ...] = (float("inf"), float("inf"), 140.0, float("inf"))
    soft_penalty: tuple[float, ...] = (0.0, 0.0, 1e2, 0.0)
    u_min: tuple[float, ...] = (5.0, -8500.0)
    u_max: tuple[float, ...] = (100.0, 0.0)
    y_ref: float = 0.6
    stage_weight: float = 1.0
    terminal_weight: float = 1.0
    rterm: tuple[float, ...] = (0.1, 1e-3)
    rterm_u_scale: tuple[float, ...] = (100.0, 2000.0)
    u_prev0: tuple[float, ...] = (0.0, 0.0)
    theta_nom: tuple[float, ...] = CSTR_THETA_NOM
    dtheta_max: tuple[float, ...] = (0.05, 0.1)
    alpha_values: tuple[float, ...] = (1.0, 1.05, 0.95)
    beta_values: tuple[float, ...] = (1.0, 1.1, 0.9)

    # ---- derived
    @property
    def Td(self) -> float:
        """RK4 step [h]."""
        return self.Ts / self.n_sub

    def output_weight(self, Np=None) -> np.ndarray:
        """[Np, Np] weight on (y_{k+1..k+Np} - y_ref): stage weight on all but the last, plus
        the terminal weight on the last (do-mpc's lterm at x_0 is a constant and is dropped)."""
        Np = self.Np if Np is None else Np
        d = np.full(Np, self.stage_weight)
        d[-1] = self.terminal_weight
        return np.diag(d)

    @property
    def rate_weight_physical(self) -> np.ndarray:
        """[2] rate weights on physical (Delta F, Delta Q_dot) equivalent to do-mpc's rterm."""
        return np.asarray(self.rterm) / np.asarray(self.rterm_u_scale) ** 2

    @property
    def rate_weight_scaled(self) -> np.ndarray:
        """[2] rate weights on the :data:`CSTR` model's scaled inputs (do-mpc's rterm exactly)."""
        return self.rate_weight_physical * _US**2

    @property
    def x0_scaled(self) -> np.ndarray:
        return scale_x(self.x0)

    @property
    def x_min_scaled(self) -> np.ndarray:
        return scale_x(self.x_min)

    @property
    def x_max_scaled(self) -> np.ndarray:
        return scale_x(self.x_max)

    @property
    def x_soft_max_scaled(self) -> np.ndarray:
        return scale_x(self.x_soft_max)

    @property
    def soft_penalty_scaled(self) -> np.ndarray:
        """[4] linear penalty per unit of *scaled* violation (1e2 per K = 1e4 per 100 K)."""
        return np.asarray(self.soft_penalty) * _XS

    @property
    def u_min_scaled(self) -> np.ndarray:
        return scale_u(self.u_min)

    @property
    def u_max_scaled(self) -> np.ndarray:
        return scale_u(self.u_max)

    @property
    def u_prev0_scaled(self) -> np.ndarray:
        return scale_u(self.u_prev0)

    def scenarios(self) -> np.ndarray:
        """[9, 2] do-mpc's uncertainty combinations [alpha, beta] (nominal first)."""
        return np.array([[a, b] for a in self.alpha_values for b in self.beta_values])


#: do-mpc's CSTR MPC data (physical units; ``*_scaled`` properties for the model).
CSTR_DATA = CSTRData()


def cstr_steady_input(C_b: float = 0.6, theta=None, data: CSTRData = CSTR_DATA):
    """A steady state with output C_b: (x_s, u_s) in scaled variables.

    Among the inputs whose equilibrium has the output ``C_b`` (one equation, two
    inputs) it picks the one closest to the middle of the input box, by
    ``scipy.optimize`` on the physical right-hand side. Used as the input
    reference (the LRMPC's linearisation point) of :func:`cstr_problem`.
    """
    from scipy.optimize import minimize

    th = np.asarray(CSTR_THETA_NOM if theta is None else theta, np.float64)
    u_mid = 0.5 * (np.asarray(data.u_min_scaled) + np.asarray(data.u_max_scaled))

    def f(v):
        x, u = v[:4], v[4:]
        return np.asarray(cstr_rhs_physical(unscale_x(x), unscale_u(u), th)) / _XS

    cons = [{"type": "eq", "fun": f}, {"type": "eq", "fun": lambda v: v[1] - C_b}]
    v0 = np.concatenate([data.x0_scaled, u_mid])
    bounds = [(0.1, 2.0), (0.1, 2.0), (0.5, 1.4), (0.5, 1.4)] + list(zip(data.u_min_scaled, data.u_max_scaled))
    r = minimize(lambda v: np.sum((v[4:] - u_mid) ** 2), v0, method="SLSQP", bounds=bounds, constraints=cons,
                 options=dict(ftol=1e-14, maxiter=500))
    if not r.success or np.max(np.abs(f(r.x))) > 1e-8:
        raise ValueError(f"no steady state with C_b = {C_b} inside the bounds ({r.message})")
    return r.x[:4], r.x[4:]


def cstr_problem(data: CSTR_DATA.__class__ = CSTR_DATA, **overrides):
    """The CSTR MPC problem of do-mpc's robust example, in the scaled variables of :data:`CSTR`.

    Np = 20, Ts = 0.005 h (RK4 with ``data.n_sub`` steps per sample), output C_b
    with weight 1 on every predicted sample (stage + terminal cost), no input
    tracking term (V = 0), the rate penalties of do-mpc's ``rterm`` on the scaled
    inputs (R = diag(0.1, 1e-3)), hard bounds C_a, C_b in [0.1, 2], T_R >= 50,
    T_K in [50, 140] and the soft bound T_R <= 140 (1e2 per K, 1e4 per scaled
    unit), input bounds F in [5, 100], Q_dot in [-8500, 0], uncertainty box
    alpha in 1 +- 0.05, beta in 1 +- 0.1. The default references are the constant
    set-point C_b = 0.6 and the steady input of :func:`cstr_steady_input`. Any
    field can be overridden by keyword (e.g. ``cstr_problem(Np=10)``).
    """
    from ..problem import make_problem

    Np = overrides.get("Np", data.Np)
    _, u_ss = cstr_steady_input(data.y_ref, data=data)

    def references(prob, steps):
        n = steps + prob.Np
        return np.tile(u_ss, (n, 1)), np.full(n, data.y_ref)

    x_min = data.x_min_scaled
    x_max = np.where(np.isfinite(data.x_soft_max_scaled), data.x_soft_max_scaled, data.x_max_scaled)
    soft_hi = np.where(np.isfinite(data.x_soft_max_scaled), data.soft_penalty_scaled, 0.0)
    base = dict(model=CSTR, Np=Np, Ts=data.Ts, Td=data.Td, V=np.zeros((2 * Np, 2 * Np)),
                W=data.output_weight(Np), u_min=data.u_min_scaled, u_max=data.u_max_scaled,
                theta_nom=np.asarray(data.theta_nom), dtheta_max=np.asarray(data.dtheta_max), w=np.zeros(0),
                x0=data.x0_scaled, R=np.diag(data.rate_weight_scaled), x_min=x_min, x_max=x_max,
                x_soft=np.stack([np.zeros(4), soft_hi]), references=references)
    base.update(overrides)
    return make_problem(**base)
