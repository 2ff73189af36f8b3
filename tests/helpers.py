"""Independent references shared by the tests (numpy only; no lrmpc_jax code)."""

from __future__ import annotations

import itertools

import numpy as np


def enumerate_box_qp(H, g, lo, hi):
    """Exact box QP min 1/2 z'Hz + g'z on [lo, hi] by enumerating all 3^n active sets.

    Infinite bounds are allowed (a variable is never fixed at an infinite bound).
    """
    n = len(g)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    best, bestf = None, np.inf
    for pat in itertools.product((0, 1, 2), repeat=n):
        pat = np.array(pat)
        if np.any((pat == 1) & ~np.isfinite(lo)) or np.any((pat == 2) & ~np.isfinite(hi)):
            continue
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
    """The Droop right-hand side written again in numpy from the paper's (68)-(73)."""
    X, Q, S = x
    S_in, I = w
    rho_m, K_s, mu_bar, K_Q, K_sI, K_iI = th
    rho = rho_m * S / (S + K_s)
    mu = mu_bar * (1 - K_Q / Q) * I / (I + K_sI + I**2 / K_iI)
    return np.array([mu * X - D * X, rho - mu * Q, (S_in - S) * D - rho * X])


# ---------------------------------------------------------------- more references
# (added for the foundation tests; still numpy/scipy only)


def enumerate_box_qp_eq(P, q, lo, hi, R, s):
    """Exact min 1/2 z'Pz + q'z on [lo, hi] subject to R z = s, by enumerating active sets.

    Each of the 3^n patterns fixes some variables at a bound and solves the
    equality-constrained KKT system of the free ones; patterns whose free block
    cannot satisfy the equalities (fewer free variables than rows, or a rank
    deficient R_F) are skipped. Returns (z, f) or (None, inf) when infeasible.
    """
    n, m = len(q), R.shape[0]
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    best, bestf = None, np.inf
    for pat in itertools.product((0, 1, 2), repeat=n):
        pat = np.array(pat)
        if np.any((pat == 1) & ~np.isfinite(lo)) or np.any((pat == 2) & ~np.isfinite(hi)):
            continue
        z = np.where(pat == 1, lo, np.where(pat == 2, hi, 0.0)).astype(float)
        F = pat == 0
        nf = int(F.sum())
        if nf < m or np.linalg.matrix_rank(R[:, F]) < m:
            continue
        K = np.block([[P[np.ix_(F, F)], R[:, F].T], [R[:, F], np.zeros((m, m))]])
        rhs = np.concatenate([-q[F] - P[np.ix_(F, ~F)] @ z[~F], s - R[:, ~F] @ z[~F]])
        z[F] = np.linalg.solve(K, rhs)[:nf]
        if np.all(z >= lo - 1e-12) and np.all(z <= hi + 1e-12):
            f = 0.5 * z @ P @ z + q @ z
            if f < bestf:
                best, bestf = np.clip(z, lo, hi), f
    return best, bestf


def droop_rk4_batch(x, D, w, th, dt, n, t0=0.0, light=None):
    """Vectorised numpy RK4 of the Droop model (the paper's (68)-(73), written again here).

    Args:
        x: [..., 3] states (any batch shape; complex for complex-step derivatives); D: input(s)
        broadcastable to x[..., 0], held over the n steps; w = [S_in, I]; th: the six
        parameters, each a scalar or an array broadcastable to x[..., 0] (one set per lane).
        light: optional function t -> I (then I varies with the stage time).

    Returns:
        [..., 3] states after n steps of size dt.
    """
    S_in, I0 = float(w[0]), float(w[1])
    rho_m, K_s, mu_bar, K_Q, K_sI, K_iI = (np.asarray(v, dtype=float) for v in th)
    D = np.asarray(D)
    dtype = np.result_type(np.asarray(x).dtype, D.dtype, float)
    X, Q, S = (np.array(x[..., i], dtype=dtype) for i in range(3))

    def light_factor(I):
        return mu_bar * I / (I + K_sI + I * I / K_iI)

    c0 = light_factor(I0) if light is None else None  # constant light: computed once

    def f(X, Q, S, t):
        mu = (c0 if light is None else light_factor(float(light(t)))) * (1.0 - K_Q / Q)
        rho = rho_m * S / (S + K_s)
        return (mu - D) * X, rho - mu * Q, (S_in - S) * D - rho * X

    h = 0.5 * dt
    for i in range(n):
        t = t0 + i * dt
        a1, b1, c1 = f(X, Q, S, t)
        a2, b2, c2 = f(X + h * a1, Q + h * b1, S + h * c1, t + h)
        a3, b3, c3 = f(X + h * a2, Q + h * b2, S + h * c2, t + h)
        a4, b4, c4 = f(X + dt * a3, Q + dt * b3, S + dt * c3, t + dt)
        X = X + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        Q = Q + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
        S = S + dt / 6 * (c1 + 2 * c2 + 2 * c3 + c4)
    return np.stack([X, Q, S], axis=-1)


def droop_predict_batch(x0, U, w, th, dt, n):
    """Predicted outputs X_{k+1..k+Np} for a batch of input sequences.

    Args:
        x0: [3] initial state; U: [B, Np] input sequences.

    Returns:
        [B, Np] biomass after each sample.
    """
    U = np.atleast_2d(np.asarray(U, dtype=float))
    x = np.broadcast_to(np.asarray(x0, dtype=float), (U.shape[0], 3))
    Y = np.empty_like(U)
    for j in range(U.shape[1]):
        x = droop_rk4_batch(x, U[:, j], w, th, dt, n)
        Y[:, j] = x[:, 0]
    return Y


def nmpc_cost_batch(x0, U, u_ref, y_ref, V, W, w, th, dt, n):
    """Pi(x0, u) = ||u - u_ref||_V^2 + ||Y - y_ref||_W^2 for each row of U [B, Np]."""
    U = np.atleast_2d(np.asarray(U, dtype=float))
    E = U - u_ref
    Rr = droop_predict_batch(x0, U, w, th, dt, n) - y_ref
    return np.einsum("bi,ij,bj->b", E, V, E) + np.einsum("bi,ij,bj->b", Rr, W, Rr)


def droop_sample_scalar(x, D, w, th, dt, n):
    """One sample of the Droop model by RK4 in plain Python floats (fast for scalar loops)."""
    S_in, I = float(w[0]), float(w[1])
    rho_m, K_s, mu_bar, K_Q, K_sI, K_iI = (float(v) for v in th)
    D = float(D)
    a = mu_bar * I / (I + K_sI + I * I / K_iI)
    X, Q, S = (float(v) for v in x)

    def f(X, Q, S):
        mu = a * (1.0 - K_Q / Q)
        rho = rho_m * S / (S + K_s)
        return (mu - D) * X, rho - mu * Q, (S_in - S) * D - rho * X

    h = 0.5 * dt
    for _ in range(n):
        a1, b1, c1 = f(X, Q, S)
        a2, b2, c2 = f(X + h * a1, Q + h * b1, S + h * c1)
        a3, b3, c3 = f(X + h * a2, Q + h * b2, S + h * c2)
        a4, b4, c4 = f(X + dt * a3, Q + dt * b3, S + dt * c3)
        X += dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        Q += dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
        S += dt / 6 * (c1 + 2 * c2 + 2 * c3 + c4)
    return np.array([X, Q, S])


def droop_horizon_costs(x, u, u_ref, y_ref, thetas, w, Td, n_sub, V, W, *, grad=True):
    """Horizon costs Pi(x, u, theta_i) = ||u - u_ref||_V^2 + ||Y_i - y_ref||_W^2 for all scenarios.

    Vectorised numpy RK4 (:func:`droop_rk4_batch`, one parameter set per lane) over the
    scenarios and, with ``grad=True``, over the Np complex-step directions (exact gradients
    to rounding, no JAX involved).

    Args:
        x: [3] state; u, u_ref, y_ref: [Np]; thetas: [n_s, 6]; w: [2].

    Returns:
        costs [n_s], and with ``grad=True`` also gradients [n_s, Np].
    """
    u = np.asarray(u, dtype=float)
    Np = u.shape[0]
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    n_s = thetas.shape[0]
    h = 1e-30
    if grad:
        U = u[None, None, :] + 1j * h * np.eye(Np)[None, :, :]  # [1, Np(dir), Np]
        U = np.broadcast_to(U, (n_s, Np, Np)).reshape(n_s * Np, Np)
        th = np.repeat(thetas, Np, axis=0)  # [n_s * Np, 6]
    else:
        U = np.broadcast_to(u, (n_s, Np)).astype(float)
        th = thetas
    xs = np.broadcast_to(np.asarray(x, dtype=U.dtype), (U.shape[0], 3))
    Y = np.empty((Np, U.shape[0]), dtype=U.dtype)
    for j in range(Np):
        xs = droop_rk4_batch(xs, U[:, j], w, th.T, Td, n_sub)
        Y[j] = xs[:, 0]
    E = U - np.asarray(u_ref)[None, :]
    R = Y.T - np.asarray(y_ref)[None, :]
    c = np.einsum("bi,ij,bj->b", E, V, E) + np.einsum("bi,ij,bj->b", R, W, R)
    if not grad:
        return c.real
    c = c.reshape(n_s, Np)
    return c[:, 0].real, c.imag / h


def case1_arrays(prob, steps):
    """The paper's case-1 references of ``steps`` samples as NumPy arrays (u_ref, y_ref)."""
    import lrmpc_jax as lj

    ref = lj.case1_references(prob, steps)
    return np.asarray(ref.u_ref), np.asarray(ref.y_ref)


def nmpc_cost_and_fd_grad(prob, x, u_ref, y_ref, h=1e-3):
    """``fg(u) -> (cost, gradient)``: the nominal NMPC cost of the paper problem with the independent
    numpy Droop RK4 (:func:`nmpc_cost_batch`) and its 4th-order central-difference gradient, one batch."""
    Np = prob.Np
    V, W = np.asarray(prob.V), np.asarray(prob.W)
    w, th = np.asarray(prob.w), np.asarray(prob.theta_nom)
    E = np.eye(Np)
    offsets = np.concatenate([np.zeros((1, Np)), h * E, -h * E, 2 * h * E, -2 * h * E])

    def fg(u):
        C = nmpc_cost_batch(x, u[None] + offsets, u_ref, y_ref, V, W, w, th, prob.Td, prob.n_sub)
        p1, m1, p2, m2 = (C[1 + i * Np:1 + (i + 1) * Np] for i in range(4))
        return C[0], (8 * (p1 - m1) - (p2 - m2)) / (12 * h)

    return fg


def random_ineq_qp(rng, n, m, p_shift=0.1):
    """A random strictly convex QP ``(P, q, A, b, lo, hi)`` with general rows and a box
    (P = M M^T + p_shift I); the draws in this order: M, q, A, b, lo, hi."""
    M = rng.normal(size=(n, n))
    P = M @ M.T + p_shift * np.eye(n)
    q = rng.normal(scale=3.0, size=n)
    A = rng.normal(size=(m, n))
    b = rng.uniform(-0.5, 1.5, m)
    lo = -rng.uniform(0.2, 1.5, n)
    hi = rng.uniform(0.2, 1.5, n)
    return P, q, A, b, lo, hi
