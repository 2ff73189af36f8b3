"""Independent references shared by the tests (numpy only; no lrmpc_jax code)."""

from __future__ import annotations

import itertools

import numpy as np


def enumerate_box_qp(H, g, lo, hi):
    """Exact box QP min 1/2 z'Hz + g'z on [lo, hi] by enumerating all 3^n active sets."""
    n = len(g)
    best, bestf = None, np.inf
    for pat in itertools.product((0, 1, 2), repeat=n):
        pat = np.array(pat)
        z = np.where(pat == 1, lo, np.where(pat == 2, hi, 0.0)).astype(float)
        F = pat == 0
        if F.any():
            z[F] = np.linalg.solve(H[np.ix_(F, F)], -g[F] - H[np.ix_(F, ~F)] @ z[~F])
        if np.all(z >= lo - 1e-12) and np.all(z <= hi + 1e-12):
            f = 0.5 * z @ H @ z + g @ z
            if f < bestf:
                best, bestf = np.clip(z, lo, hi), f
    return best, bestf


def rk4_numpy(f, x, dt, n):
    """Plain numpy RK4 (for cross-checks)."""
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def droop_numpy(x, D, w, th):
    """The Droop right-hand side written again in numpy from SPEC section 1."""
    X, Q, S = x
    S_in, I = w
    rho_m, K_s, mu_bar, K_Q, K_sI, K_iI = th
    rho = rho_m * S / (S + K_s)
    mu = mu_bar * (1 - K_Q / Q) * I / (I + K_sI + I**2 / K_iI)
    return np.array([mu * X - D * X, rho - mu * Q, (S_in - S) * D - rho * X])
