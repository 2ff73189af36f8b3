"""A hand-written CasADi + IPOPT NMPC / min-max RNMPC on exactly the NLP of ``lrmpc_jax``.

The prediction is the SAME RK4 map as the library's (:func:`lrmpc_jax.integrate.step_sample`: ``prob.n_sub``
classical RK4 steps of size ``prob.Td`` per sample, the input held), written in CasADi SX expressions. The cost is
the library's (``lrmpc_jax.controllers.nmpc.tracking_cost``):

    Pi(u, theta) = (z - z_ref)' V (z - z_ref) + sum_j (u_j - u_{j-1})' R (u_j - u_{j-1}) + r' W r
                   + sum_rows rho max(0, row),      r = [y_{k+1} .. y_{k+Np}] - y_ref,

with the state/output rows of ``prob.constraint_layout`` on the predicted states x_{k+1..k+Np} (hard rows as NLP
constraints, soft rows with one slack each: row - eps <= 0, eps >= 0, rho eps in the cost; the exact l1 penalty
of the library). One scenario: min Pi. Several: the epigraph form of the min-max, min t s.t. Pi(u, theta_i) <= t.

Shooting: ``"single"`` (decision variables u only, like the library) or ``"multiple"`` (u and the predicted
states of every scenario, x_{j+1} = g(x_j, u_j) as equality constraints). Warm start: the previous solution
shifted one sample (the last entry repeated), as the library's controllers do; primal only (IPOPT's multipliers
are not warm-started: an interior-point method gains little from them).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import casadi as ca
import numpy as np

from lrmpc_jax.cases import cstr as cs

__all__ = ["droop_rhs_ca", "cstr_rhs_ca", "casadi_rhs", "output_index", "sample_function", "ipopt_options",
           "PeerSolution", "CasadiMPC"]


def droop_rhs_ca(x, u, w, th):
    """The Droop right-hand side (``lrmpc_jax.cases.droop.model.droop_rhs``) in CasADi."""
    X, Q, S = x[0], x[1], x[2]
    S_in, I = w[0], w[1]
    rho_m, K_s, mu_bar, K_Q, K_sI, K_iI = (th[i] for i in range(6))
    rho = rho_m * S / (S + K_s)
    mu = mu_bar * (1.0 - K_Q / Q) * (I / (I + K_sI + I * I / K_iI))
    D = u[0]
    return ca.vertcat(mu * X - D * X, rho - mu * Q, (S_in - S) * D - rho * X)


def cstr_rhs_physical_ca(x, u, th):
    """do-mpc's CSTR right-hand side in physical units (``lrmpc_jax.cases.cstr.cstr_rhs_physical``) in CasADi."""
    C_a, C_b, T_R, T_K = x[0], x[1], x[2], x[3]
    F, Q_dot = u[0], u[1]
    alpha, beta = th[0], th[1]
    T_abs = T_R + cs.KELVIN
    K_1 = beta * cs.K0_AB * ca.exp(-cs.E_A_AB / T_abs)
    K_2 = cs.K0_BC * ca.exp(-cs.E_A_BC / T_abs)
    K_3 = cs.K0_AD * ca.exp(-alpha * cs.E_A_AD / T_abs)
    T_dif = T_R - T_K
    return ca.vertcat(
        F * (cs.C_A0 - C_a) - K_1 * C_a - K_3 * C_a**2,
        -F * C_b + K_1 * C_a - K_2 * C_b,
        (K_1 * C_a * cs.H_R_AB + K_2 * C_b * cs.H_R_BC + K_3 * C_a**2 * cs.H_R_AD) / (-cs.RHO * cs.CP)
        + F * (cs.T_IN - T_R) - cs.K_W * cs.A_R * T_dif / (cs.RHO * cs.CP * cs.V_R),
        (Q_dot + cs.K_W * cs.A_R * T_dif) / (cs.M_K * cs.CP_K))


def cstr_rhs_ca(x, u, w, th):
    """The library's scaled CSTR right-hand side (``lrmpc_jax.cases.cstr.cstr_rhs``) in CasADi."""
    del w
    xs, us = np.asarray(cs.X_SCALE), np.asarray(cs.U_SCALE)
    xp = ca.vertcat(*[x[i] * xs[i] for i in range(4)])
    up = ca.vertcat(u[0] * us[0], u[1] * us[1])
    d = cstr_rhs_physical_ca(xp, up, th)
    return ca.vertcat(*[d[i] / xs[i] for i in range(4)])


_RHS = {"droop": droop_rhs_ca, "cstr": cstr_rhs_ca}
_OUTPUT = {"droop": 0, "cstr": 1}


def casadi_rhs(prob):
    """The CasADi right-hand side of ``prob.model`` (Droop or CSTR)."""
    try:
        return _RHS[prob.model.name]
    except KeyError:
        raise ValueError(f"no CasADi right-hand side for model {prob.model.name!r}") from None


def output_index(prob) -> int:
    """The state entry that is the (single) output y."""
    return _OUTPUT[prob.model.name]


def sample_function(prob, rhs=None, n_sub=None, Td=None) -> ca.Function:
    """g(x, u, w, theta) -> x_next: ``n_sub`` RK4 steps of size ``Td`` with u held (SX, unrolled)."""
    rhs = casadi_rhs(prob) if rhs is None else rhs
    n_sub = prob.n_sub if n_sub is None else n_sub
    Td = prob.Td if Td is None else Td
    m = prob.model
    x = ca.SX.sym("x", m.nx)
    u = ca.SX.sym("u", m.nu)
    w = ca.SX.sym("w", max(m.nw, 1))
    th = ca.SX.sym("th", m.ntheta)
    xk = x
    for _ in range(n_sub):
        k1 = rhs(xk, u, w, th)
        k2 = rhs(xk + 0.5 * Td * k1, u, w, th)
        k3 = rhs(xk + 0.5 * Td * k2, u, w, th)
        k4 = rhs(xk + Td * k3, u, w, th)
        xk = xk + (Td / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return ca.Function("g", [x, u, w, th], [xk])


def ipopt_options(tol=1e-8, max_iter=500, extra=None) -> dict:
    """IPOPT through ``casadi.nlpsol``: MUMPS, output silenced."""
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.linear_solver": "mumps",
            "ipopt.tol": tol, "ipopt.max_iter": max_iter}
    opts.update(extra or {})
    return opts


class PeerSolution(NamedTuple):
    """One peer solve: the input sequence ``u`` (``prob.u_shape``), the objective IPOPT reached, success, the
    solver's return status, IPOPT iterations and the wall time of the call (s)."""

    u: np.ndarray
    value: float
    success: bool
    status: str
    iterations: int
    wall_s: float


class CasadiMPC:
    """NMPC (one scenario) or epigraph min-max RNMPC (several) on the library's NLP, solved by IPOPT.

    Args:
        prob: a ``lrmpc_jax`` problem (Droop or CSTR model).
        scenarios: None (theta_nom: NMPC) or an array [n_s, ntheta] (min-max over them).
        shooting: ``"single"`` or ``"multiple"``.
        tol, max_iter, ipopt: IPOPT tolerance, iteration limit and extra options.
    """

    def __init__(self, prob, scenarios=None, shooting="single", tol=1e-8, max_iter=500, ipopt=None):
        if shooting not in ("single", "multiple"):
            raise ValueError(f"shooting must be 'single' or 'multiple', got {shooting!r}")
        t_build = time.perf_counter()
        self.prob = prob
        m = prob.model
        Np, nu, nx = prob.Np, m.nu, m.nx
        nz = Np * nu
        thetas = np.atleast_2d(np.asarray(prob.theta_nom if scenarios is None else scenarios, np.float64))
        self.thetas = thetas
        ns = thetas.shape[0]
        self.minmax = ns > 1
        self.shooting = shooting
        g_fun = sample_function(prob)
        yi = output_index(prob)
        w = np.asarray(prob.w, np.float64) if m.nw else np.zeros(1)
        V, W = np.asarray(prob.V), np.asarray(prob.W)
        R = None if prob.R is None else np.asarray(prob.R)
        lo_u = np.broadcast_to(np.asarray(prob.u_lo, np.float64), (nz,))
        hi_u = np.broadcast_to(np.asarray(prob.u_hi, np.float64), (nz,))
        layout = prob.constraint_layout
        bounds = {"x": (None if prob.x_min is None else np.asarray(prob.x_min),
                        None if prob.x_max is None else np.asarray(prob.x_max)),
                  "y": (None if prob.y_min is None else np.asarray(prob.y_min),
                        None if prob.y_max is None else np.asarray(prob.y_max))}

        z = ca.SX.sym("z", nz)
        x0 = ca.SX.sym("x0", nx)
        z_ref = ca.SX.sym("z_ref", nz)
        r_ref = ca.SX.sym("r_ref", Np)
        u_prev = ca.SX.sym("u_prev", nu)
        P = ca.vertcat(x0, z_ref, r_ref, u_prev)

        e = z - z_ref
        c_in = ca.dot(e, ca.mtimes(V, e))
        if R is not None:
            for j in range(Np):
                prev = u_prev if j == 0 else z[(j - 1) * nu:j * nu]
                d = z[j * nu:(j + 1) * nu] - prev
                c_in = c_in + ca.dot(d, ca.mtimes(R, d))

        def rows_at(xj):
            out = []
            for kind, i, side, wt in layout:
                q = xj[i] if kind == "x" else xj[yi]
                lo, hi = bounds[kind]
                b = float(hi[i] if side > 0 else lo[i])
                out.append((side * (q - b), wt))
            return out

        xvars, eps_vars, g, lbg, ubg = [], [], [], [], []
        costs, costs_l1, states = [], [], []
        for s in range(ns):
            th = thetas[s]
            xk, xk_ss = x0, x0
            ys, ys_ss = [], []
            soft_cost, soft_l1 = 0, 0
            traj = []
            Xs = ca.SX.sym(f"X{s}", Np * nx) if shooting == "multiple" else None
            if Xs is not None:
                xvars.append(Xs)
            for j in range(Np):
                uj = z[j * nu:(j + 1) * nu]
                x_next = g_fun(xk, uj, w, th)
                xk_ss = g_fun(xk_ss, uj, w, th)
                traj.append(xk_ss)
                ys_ss.append(xk_ss[yi])
                if Xs is not None:
                    xj = Xs[j * nx:(j + 1) * nx]
                    g.append(x_next - xj)
                    lbg += [0.0] * nx
                    ubg += [0.0] * nx
                    xk = xj
                else:
                    xk = x_next
                ys.append(xk[yi])
                for (row, wt), (row_ss, _) in zip(rows_at(xk), rows_at(xk_ss)):
                    if wt > 0:
                        ep = ca.SX.sym(f"eps{s}_{j}_{len(eps_vars)}")
                        eps_vars.append(ep)
                        g.append(row - ep)
                        soft_cost = soft_cost + wt * ep
                        soft_l1 = soft_l1 + wt * ca.fmax(row_ss, 0.0)
                    else:
                        g.append(row)
                    lbg.append(-np.inf)
                    ubg.append(0.0)
            r = ca.vertcat(*ys) - r_ref
            r_ss = ca.vertcat(*ys_ss) - r_ref
            costs.append(c_in + ca.dot(r, ca.mtimes(W, r)) + soft_cost)
            costs_l1.append(c_in + ca.dot(r_ss, ca.mtimes(W, r_ss)) + soft_l1)
            states.append(ca.vertcat(*traj))
        t_var = ca.SX.sym("t") if self.minmax else None
        if self.minmax:
            for c in costs:
                g.append(c - t_var)
                lbg.append(-np.inf)
                ubg.append(0.0)
            f = t_var
        else:
            f = costs[0]
        X = ca.vertcat(z, *xvars, *eps_vars, *([t_var] if self.minmax else []))
        self.n_x, self.n_eps = X.shape[0], len(eps_vars)
        self.lbx = np.concatenate([lo_u, np.full(Np * nx * len(xvars), -np.inf), np.zeros(len(eps_vars)),
                                   [-np.inf] if self.minmax else []])
        self.ubx = np.concatenate([hi_u, np.full(X.shape[0] - nz, np.inf)])
        self.lbg, self.ubg = np.asarray(lbg), np.asarray(ubg)
        self.tol = tol
        self.solver = ca.nlpsol("peer", "ipopt", {"x": X, "f": f, "g": ca.vertcat(*g), "p": P},
                                ipopt_options(tol, max_iter, ipopt))
        # single-shooting evaluation of the costs (exact l1 soft penalty) and of the predicted states
        self.costs_fn = ca.Function("costs", [z, P], [ca.vertcat(*costs_l1)])
        self.states_fn = ca.Function("states", [z, P], [ca.vertcat(*states)])
        self.nz, self.nu, self.nx, self.ns = nz, nu, nx, ns
        self.prev = None
        self.setup_s = time.perf_counter() - t_build

    def reset(self):
        """Forget the warm start (a new closed loop)."""
        self.prev = None

    def params(self, x, u_ref, y_ref, u_prev=None):
        z_ref = np.asarray(u_ref, np.float64).reshape(-1)
        u_prev = z_ref[:self.nu] if u_prev is None else np.reshape(np.asarray(u_prev, np.float64), (self.nu,))
        return np.concatenate([np.asarray(x, np.float64), z_ref, np.asarray(y_ref, np.float64).reshape(-1), u_prev])

    def costs(self, x, u, u_ref, y_ref, u_prev=None) -> np.ndarray:
        """[n_s] costs Pi(x, u, theta_i) (the library's definition) at an input sequence ``u``."""
        return np.asarray(self.costs_fn(np.asarray(u, np.float64).reshape(-1), self.params(x, u_ref, y_ref, u_prev))
                          ).ravel()

    def solve(self, x, u_ref, y_ref, u_prev=None, z0=None) -> PeerSolution:
        """One solve from ``z0`` (default: the previous solution shifted; at a loop's start the reference window
        clipped to the input bounds)."""
        t0 = time.perf_counter()
        p = self.params(x, u_ref, y_ref, u_prev)
        nz, nu = self.nz, self.nu
        if z0 is None:
            if self.prev is None:
                z0 = np.clip(p[self.nx:self.nx + nz], self.lbx[:nz], self.ubx[:nz])
            else:
                z0 = np.concatenate([self.prev[nu:], self.prev[-nu:]])
        z0 = np.asarray(z0, np.float64).reshape(-1)
        parts = [z0]
        if self.shooting == "multiple":
            parts.append(np.asarray(self.states_fn(z0, p)).ravel())
        parts.append(np.zeros(self.n_eps))
        if self.minmax:
            parts.append([float(np.max(np.asarray(self.costs_fn(z0, p))))])
        res = self.solver(x0=np.concatenate(parts), p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        st = self.solver.stats()
        zs = np.asarray(res["x"]).ravel()[:nz]
        wall = time.perf_counter() - t0
        ok = bool(st.get("success", False)) and np.all(np.isfinite(zs))
        if np.all(np.isfinite(zs)):
            self.prev = zs
        return PeerSolution(zs.reshape(self.prob.u_shape), float(res["f"]), ok, str(st.get("return_status")),
                            int(st.get("iter_count", -1)), wall)
