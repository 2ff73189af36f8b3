"""do-mpc peers: ``do_mpc.model.Model`` + ``do_mpc.controller.MPC`` set up as do-mpc's documentation recommends.

Two discretisations of the prediction:

* ``"rk4"``: a *discrete-time* do-mpc model whose right-hand side is the library's one-sample RK4 map
  (``prob.n_sub`` RK4 steps of ``prob.Td``, :func:`casadi_nmpc.sample_function`), so, with the cost written
  below, the nominal do-mpc MPC solves exactly the library's NLP (the Droop NMPC);
* ``"collocation"``: do-mpc's default for a continuous model, orthogonal collocation on finite elements
  (Radau, degree 2, one element per sample): what a do-mpc user gets by default.

Robust (multi-stage) MPC: ``n_robust`` (default 1, do-mpc's recommendation) and ``set_uncertainty_values``.
do-mpc's multi-stage problem is NOT the library's min-max: it minimises the *average* of the scenario costs
(weights 1 / n_scenarios) and, with ``n_robust = 1``, lets the inputs after the first stage differ per scenario
(recourse); only u_0 is shared.

Droop (:class:`DompcDroop`): the library's cost in do-mpc terms. do-mpc's ``lterm`` is evaluated at
(x_k, u_k), k = 0..N-1, and ``mterm`` at x_N, so ``lterm = v (D - u_ref)^2 + w (X - y_ref')^2`` and
``mterm = w (X - y_ref')^2`` with two time-varying parameters: u_ref at stage k = u_ref[k], and y_ref' at stage
k = y_ref[k-1] (the target of y_{k}) for k >= 1 and the measured X at stage 0 (that term is a constant: it is made
zero so the objective equals the library's). Requires V = v I, W = w I (the paper's V = W = I).

CSTR (:class:`DompcCSTR`): do-mpc's robust CSTR example (``examples/CSTR/template_mpc.py``) as written: physical
units with do-mpc's scaling (T_R, T_K / 100, F / 100, Q_dot / 2000), ``mterm = lterm = (C_b - 0.6)^2``,
``set_rterm(F=0.1, Q_dot=1e-3)``, the bounds of ``CSTR_DATA``, ``set_nl_cons('T_R', ub=140,
soft_constraint=True, penalty_term_cons=1e2)``, n_horizon 20, n_robust 1, uncertainty alpha in {1, 1.05, 0.95},
beta in {1, 1.1, 0.9} (or the nominal only for an NMPC), ``store_full_solution=True``.

IPOPT with MUMPS and the output silenced (``{'ipopt.print_level': 0, 'print_time': 0, 'ipopt.sb': 'yes'}``).
do-mpc warm-starts every solve from its previous solution (primal and multipliers), unshifted.
"""

from __future__ import annotations

import contextlib
import io
import time
import warnings

import casadi as ca
import numpy as np

with warnings.catch_warnings():  # do-mpc warns about optional features (onnx, opcua, torch) it cannot load
    warnings.simplefilter("ignore")
    import do_mpc

from casadi_nmpc import PeerSolution, cstr_rhs_physical_ca, droop_rhs_ca, ipopt_options, sample_function

from lrmpc_jax.cases import cstr as cs

__all__ = ["DompcDroop", "DompcCSTR", "dompc_version"]


def dompc_version() -> str:
    return do_mpc.__version__


def _silent_setup(obj):
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        obj.setup()


class _DompcBase:
    """Shared do-mpc plumbing: settings, the time-varying-parameter template, solve and reset."""

    def _settings(self, mpc, n_horizon, t_step, n_robust, discretization, tol, store_full_solution, ipopt=None):
        mpc.settings.n_horizon = n_horizon
        mpc.settings.t_step = t_step
        mpc.settings.n_robust = n_robust
        mpc.settings.open_loop = False
        mpc.settings.store_full_solution = store_full_solution
        if discretization == "collocation":
            mpc.settings.state_discretization = "collocation"
            mpc.settings.collocation_type = "radau"
            mpc.settings.collocation_deg = 2
            mpc.settings.collocation_ni = 1
        extra = {} if tol is None else {"ipopt.tol": tol, "ipopt.bound_relax_factor": 0.0}
        opts = ipopt_options(extra={**extra, **(ipopt or {})})
        if tol is None:
            opts.pop("ipopt.tol")  # do-mpc's default: IPOPT's own tolerance (1e-8)
        opts.pop("ipopt.max_iter")
        mpc.settings.nlpsol_opts = opts

    def reset(self, x0, u0):
        """A new closed loop: clear do-mpc's history and warm start, initial guess from (x0, u0)."""
        mpc = self.mpc
        mpc.reset_history()
        mpc.flags["initial_run"] = False
        mpc.t0 = 0.0
        mpc.x0 = np.asarray(x0, np.float64)
        mpc.u0 = np.asarray(u0, np.float64)
        mpc.set_initial_guess()

    def _make_step(self, x_model) -> tuple:
        t0 = time.perf_counter()
        u0 = self.mpc.make_step(np.asarray(x_model, np.float64).reshape(-1, 1))
        wall = time.perf_counter() - t0
        st = self.mpc.solver_stats
        return np.asarray(u0).ravel(), bool(st.get("success", False)), str(st.get("return_status")), \
            int(st.get("iter_count", -1)), wall

    def horizon_inputs(self):
        """[N, nu] the first scenario's input sequence of the last solve (model units)."""
        mpc = self.mpc
        return np.array([np.asarray(mpc.opt_x_num["_u", k, 0]).ravel() for k in range(mpc.settings.n_horizon)]) \
            * np.asarray(mpc._u_scaling.cat).ravel()


class DompcDroop(_DompcBase):
    """do-mpc MPC of the library's Droop problem (NMPC, or multi-stage over scenarios).

    Args:
        prob: ``lj.paper_problem()`` (or a variant with V = v I, W = w I, no rate penalty).
        discretization: ``"rk4"`` (discrete model = the library's RK4 map) or ``"collocation"``.
        scenarios: None (nominal), ``"extremes"`` (one uncertain scalar s in {1, 0}: theta = theta_mirror +
            s (theta_real - theta_mirror), i.e. the two growth extremes) or ``"vertices"`` (the 6 parameters,
            each in {theta_nom + dtheta, theta_nom - dtheta}: the 64 box corners).
        n_robust: do-mpc's robust horizon.
        tol: IPOPT tolerance (None: do-mpc's default, IPOPT's 1e-8; given: also ``bound_relax_factor = 0``).
        ipopt: extra IPOPT options.
    """

    def __init__(self, prob, discretization="rk4", scenarios=None, n_robust=1, tol=None, ipopt=None):
        import lrmpc_jax as lj

        t_build = time.perf_counter()
        self.prob = prob
        V, W = np.asarray(prob.V), np.asarray(prob.W)
        v, w_ = float(V[0, 0]), float(W[0, 0])
        if not (np.allclose(V, v * np.eye(prob.Np)) and np.allclose(W, w_ * np.eye(prob.Np))) or prob.R is not None:
            raise ValueError("DompcDroop needs V = v I, W = w I and no rate penalty (do-mpc's stage-invariant terms)")
        model = do_mpc.model.Model("discrete" if discretization == "rk4" else "continuous", "SX")
        X = model.set_variable("_x", "X")
        Q = model.set_variable("_x", "Q")
        S = model.set_variable("_x", "S")
        D = model.set_variable("_u", "D")
        y_r = model.set_variable("_tvp", "y_ref")
        u_r = model.set_variable("_tvp", "u_ref")
        th_nom, dth = np.asarray(prob.theta_nom), np.asarray(prob.dtheta_max)
        unc = {}
        if scenarios is None:
            theta = ca.DM(th_nom)
        elif scenarios == "extremes":
            th_r, th_m = (np.asarray(t) for t in lj.growth_extremes(prob))
            s = model.set_variable("_p", "s")
            theta = ca.DM(th_m) + s * ca.DM(th_r - th_m)
            unc = {"s": np.array([1.0, 0.0])}  # theta_real, theta_mirror
        elif scenarios == "vertices":
            names = [f"th{i}" for i in range(6)]
            theta = ca.vertcat(*[model.set_variable("_p", n) for n in names])
            unc = {n: np.array([th_nom[i] + dth[i], th_nom[i] - dth[i]]) for i, n in enumerate(names)}
        else:
            raise ValueError(f"scenarios must be None, 'extremes' or 'vertices', got {scenarios!r}")
        x = ca.vertcat(X, Q, S)
        wv = ca.DM(np.asarray(prob.w))
        if discretization == "rk4":
            nxt = sample_function(prob)(x, D, wv, theta)
        elif discretization == "collocation":
            nxt = droop_rhs_ca(x, ca.vertcat(D), wv, theta)
        else:
            raise ValueError(f"discretization must be 'rk4' or 'collocation', got {discretization!r}")
        for i, name in enumerate(("X", "Q", "S")):
            model.set_rhs(name, nxt[i])
        _silent_setup(model)
        mpc = do_mpc.controller.MPC(model)
        self._settings(mpc, prob.Np, prob.Ts, n_robust, discretization, tol, store_full_solution=False, ipopt=ipopt)
        mpc.set_objective(mterm=w_ * (model.x["X"] - y_r) ** 2,
                          lterm=v * (model.u["D"] - u_r) ** 2 + w_ * (model.x["X"] - y_r) ** 2)
        mpc.set_rterm(D=0.0)
        mpc.bounds["lower", "_u", "D"] = float(prob.u_min)
        mpc.bounds["upper", "_u", "D"] = float(prob.u_max)
        self.tvp = mpc.get_tvp_template()
        mpc.set_tvp_fun(lambda t_now: self.tvp)
        if unc:
            mpc.set_uncertainty_values(**unc)
        _silent_setup(mpc)
        self.mpc = mpc
        self.n_scenarios = int(np.prod([len(a) for a in unc.values()])) if unc else 1
        self.reset(prob.x0, np.clip(np.asarray(prob.u_min), prob.u_min, prob.u_max))
        self.setup_s = time.perf_counter() - t_build

    def solve(self, x, u_ref, y_ref, u_prev=None) -> PeerSolution:
        Np = self.prob.Np
        u_ref, y_ref, x = (np.asarray(a, np.float64).ravel() for a in (u_ref, y_ref, x))
        for k in range(Np + 1):
            self.tvp["_tvp", k, "u_ref"] = u_ref[min(k, Np - 1)]
            self.tvp["_tvp", k, "y_ref"] = x[0] if k == 0 else y_ref[k - 1]
        u0, ok, status, it, wall = self._make_step(x)
        U = self.horizon_inputs()[:, 0]
        return PeerSolution(U, np.nan, ok, status, it, wall)


class DompcCSTR(_DompcBase):
    """do-mpc's robust CSTR example (physical units) as an MPC of the library's scaled CSTR plant.

    Args:
        discretization: ``"collocation"`` (the example's) or ``"rk4"`` (a discrete model: the library's RK4 map,
            ``CSTR_DATA.n_sub`` steps per sample, in physical units).
        robust: True: the example's 9 scenarios; False: the nominal alpha = beta = 1 only (an NMPC).
        data: ``CSTR_DATA``.
    """

    def __init__(self, discretization="collocation", robust=True, n_robust=1, tol=None, data=cs.CSTR_DATA):
        t_build = time.perf_counter()
        self.data = data
        model = do_mpc.model.Model("discrete" if discretization == "rk4" else "continuous", "SX")
        names = ("C_a", "C_b", "T_R", "T_K")
        xs = [model.set_variable("_x", n) for n in names]
        F = model.set_variable("_u", "F")
        Q_dot = model.set_variable("_u", "Q_dot")
        alpha = model.set_variable("_p", "alpha")
        beta = model.set_variable("_p", "beta")
        x, u, th = ca.vertcat(*xs), ca.vertcat(F, Q_dot), ca.vertcat(alpha, beta)
        if discretization == "rk4":
            xx, uu, tt = ca.SX.sym("x", 4), ca.SX.sym("u", 2), ca.SX.sym("th", 2)
            xk, Td = xx, data.Td
            for _ in range(data.n_sub):
                k1 = cstr_rhs_physical_ca(xk, uu, tt)
                k2 = cstr_rhs_physical_ca(xk + 0.5 * Td * k1, uu, tt)
                k3 = cstr_rhs_physical_ca(xk + 0.5 * Td * k2, uu, tt)
                k4 = cstr_rhs_physical_ca(xk + Td * k3, uu, tt)
                xk = xk + (Td / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            nxt = ca.Function("g", [xx, uu, tt], [xk])(x, u, th)
        elif discretization == "collocation":
            nxt = cstr_rhs_physical_ca(x, u, th)
        else:
            raise ValueError(f"discretization must be 'rk4' or 'collocation', got {discretization!r}")
        for i, n in enumerate(names):
            model.set_rhs(n, nxt[i])
        _silent_setup(model)
        mpc = do_mpc.controller.MPC(model)
        self._settings(mpc, data.Np, data.Ts, n_robust, discretization, tol, store_full_solution=True)
        mpc.scaling["_x", "T_R"] = 100
        mpc.scaling["_x", "T_K"] = 100
        mpc.scaling["_u", "Q_dot"] = 2000
        mpc.scaling["_u", "F"] = 100
        mterm = (model.x["C_b"] - data.y_ref) ** 2
        mpc.set_objective(mterm=mterm, lterm=mterm)
        mpc.set_rterm(F=data.rterm[0], Q_dot=data.rterm[1])
        for i, n in enumerate(names):
            mpc.bounds["lower", "_x", n] = data.x_min[i]
            if np.isfinite(data.x_max[i]):
                mpc.bounds["upper", "_x", n] = data.x_max[i]
        for i, n in enumerate(("F", "Q_dot")):
            mpc.bounds["lower", "_u", n] = data.u_min[i]
            mpc.bounds["upper", "_u", n] = data.u_max[i]
        mpc.set_nl_cons("T_R", model.x["T_R"], ub=data.x_soft_max[2], soft_constraint=True,
                        penalty_term_cons=data.soft_penalty[2])
        if robust:
            mpc.set_uncertainty_values(alpha=np.asarray(data.alpha_values), beta=np.asarray(data.beta_values))
        else:
            mpc.set_uncertainty_values(alpha=np.array([data.theta_nom[0]]), beta=np.array([data.theta_nom[1]]))
        _silent_setup(mpc)
        self.mpc = mpc
        self.n_scenarios = len(data.alpha_values) * len(data.beta_values) if robust else 1
        self.reset(data.x0, data.u_prev0)
        self.setup_s = time.perf_counter() - t_build

    def reset(self, x0, u0):
        """``x0`` / ``u0`` in the library's SCALED variables."""
        super().reset(cs.unscale_x(np.asarray(x0)), cs.unscale_u(np.asarray(u0)))

    def solve(self, x, u_ref=None, y_ref=None, u_prev=None) -> PeerSolution:
        """One ``make_step`` at the scaled state ``x``; returns the scaled inputs (u_prev is do-mpc's own: the
        input it returned last)."""
        u0, ok, status, it, wall = self._make_step(cs.unscale_x(np.asarray(x)))
        U = cs.scale_u(self.horizon_inputs())
        return PeerSolution(U, np.nan, ok, status, it, wall)
