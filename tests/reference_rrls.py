"""Independent NumPy/SciPy reference for the robust regularised least-squares problem.

This module shares no code with ``lrmpc_jax``. It solves

    min_{lo <= z <= hi}  F(z),   F(z) = ||z||_V^2 + worst_case(z),
    worst_case(z) = max_{||xi||_2 <= gamma} ||A z - b + C xi||_W^2,

directly in the primal variable z (the library instead searches the dual
multiplier lambda of the paper's bilevel formulation (52)-(66)).

Mathematics used here (all standard; see Sayed, Nascimento & Cipparrone 2002
and the trust-region literature, e.g. More & Sorensen 1983):

* Inner maximisation. With r = A z - b, M = C^T W C = U diag(s) U^T (s sorted
  descending, s_1 = lambda_min), g = C^T W r and c = U^T g, the
  maximiser of the convex quadratic ||r + C xi||_W^2 over the ball lies on the
  sphere ||xi|| = gamma and satisfies (lam I - M) xi = g with lam >= s_1.
  Writing lam = s_1 + delta (delta >= 0, kept as its own number so that tiny
  gaps are not lost to rounding), xi_i = c_i / (delta + s_1 - s_i) and the
  secular equation sum_i c_i^2 / (delta + s_1 - s_i)^2 = gamma^2 fixes delta.
  Hard case: when c vanishes on the top eigenspace and the remaining terms
  alone give norm <= gamma at delta = 0, then lam = s_1 and xi gets a
  component along the top eigenspace that fills the remaining norm.
  By the S-lemma, worst_case(z) = min_{lam >= s_1} lam gamma^2 + r^T W(lam) r
  with W(lam) = W + W C (lam I - M)^{-1} C^T W (strong duality).
* Outer minimisation. F is strictly convex (V SPD). It is smooth wherever the
  maximiser xi* is unique, with Danskin gradient 2 V z + 2 A^T W (r + C xi*).
  It has a kink (|.|-type, or ||.||-type for a repeated top eigenvalue) across
  the affine set {z : U_top^T C^T W (A z - b) = 0} where the hard case holds:
  there xi* = xi_0 +- tau u_1 is not unique. The robust optimum of the paper's
  MPC problem sits exactly on that kink (the hard case). So the
  brute force combines
    1. multi-start L-BFGS-B on F with the Danskin gradient,
    2. a projected Newton polish with the exact Hessian of F (smooth case),
    3. an exact equality-constrained QP for the kink candidate (hard case),
  and keeps the candidate with the smallest F, with optimality certificates.

Run ``python tests/reference_rrls.py`` for the self-validation of this module.
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.linalg
import scipy.optimize

# Relative tolerance under which two eigenvalues of C^T W C count as equal
# (the top eigenspace). Eigenvalues from eigh are accurate to ~1e-16 * s_1.
_EIG_GROUP_RTOL = 1e-10


# ---------------------------------------------------------------------------
# Small exact dense QP solver (primal active set)
# ---------------------------------------------------------------------------


def solve_qp(H, f, lo, hi, Aeq=None, beq=None, rho=0.0, z0=None, maxiter=1000):
    """Exact solution of a small strictly convex QP by a primal active-set method.

        min_z 0.5 z^T H z + f^T z + ||Aeq z - beq||^2 / (2 rho)   s.t. lo <= z <= hi
        (rho = 0: the hard equality Aeq z = beq instead of the penalty)

    Each face (a set of variables fixed at bounds) is solved through the
    saddle-point system [[H_ff, Aeq_f^T], [Aeq_f, -rho I]] [z_f; nu] = [..],
    which stays well conditioned as rho -> 0 (unlike H + Aeq^T Aeq / rho):
    this is what makes J(lambda) accurate next to lambda_min.

    Args:
      H: [n, n] symmetric positive definite.  f: [n].  lo, hi: [n], lo <= hi.
      Aeq: [k, n], beq: [k] (optional; full row rank when rho == 0).
      rho: >= 0.
      z0: [n] starting point inside the box (the equality need not hold
        there: each face solve imposes it). Default: the box centre.

    Returns:
      (z, nu, mu): minimiser, multipliers nu = (Aeq z - beq) / rho (or of the
      equality) and bound multipliers mu [n] (mu_i > 0: lower bound active,
      mu_i < 0: upper bound active), with H z + f + Aeq^T nu - mu = 0.
    """
    H = np.asarray(H, float)
    f = np.asarray(f, float)
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    n = f.size
    if Aeq is None:
        Aeq, beq = np.zeros((0, n)), np.zeros(0)
    Aeq = np.asarray(Aeq, float).reshape(-1, n)
    beq = np.asarray(beq, float).reshape(-1)
    k = Aeq.shape[0]
    z = np.clip(0.5 * (lo + hi) if z0 is None else np.asarray(z0, float), lo, hi)
    at_lo = np.zeros(n, bool)
    at_hi = np.zeros(n, bool)
    scale = 1.0 + np.abs(H).max() * (1.0 + np.abs(z).max()) + np.abs(f).max()
    face_min = False  # True right after an unblocked step to the face minimiser
    for _ in range(maxiter):
        free = ~(at_lo | at_hi)
        nf = int(free.sum())
        if not face_min:
            # Minimiser over the current face: fixed variables stay where they are.
            fx = ~free
            K = np.zeros((nf + k, nf + k))
            K[:nf, :nf] = H[np.ix_(free, free)]
            K[:nf, nf:] = Aeq[:, free].T
            K[nf:, :nf] = Aeq[:, free]
            K[nf:, nf:] = -rho * np.eye(k)
            rhs = np.concatenate([-f[free] - H[np.ix_(free, fx)] @ z[fx],
                                  beq - Aeq[:, fx] @ z[fx]])
            sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
            p = np.zeros(n)
            p[free] = sol[:nf] - z[free]
            nu = sol[nf:]
        if face_min or np.linalg.norm(p) <= 1e-15 * (1.0 + np.linalg.norm(z)):
            face_min = False
            t = H @ z + f + Aeq.T @ nu  # = mu on the fixed variables
            mult = np.where(at_lo, t, np.where(at_hi, -t, 0.0))
            if mult.min(initial=0.0) >= -1e-13 * scale:
                mu = np.where(at_lo | at_hi, t, 0.0)
                return z, nu, mu
            j = int(np.argmin(mult))
            at_lo[j] = at_hi[j] = False
            continue
        alpha, block, block_lo = 1.0, -1, False
        for i in np.flatnonzero(free):
            if p[i] < 0 and (lo[i] - z[i]) / p[i] < alpha:
                alpha, block, block_lo = (lo[i] - z[i]) / p[i], i, True
            elif p[i] > 0 and (hi[i] - z[i]) / p[i] < alpha:
                alpha, block, block_lo = (hi[i] - z[i]) / p[i], i, False
        if block >= 0:
            z = np.clip(z + max(alpha, 0.0) * p, lo, hi)
            if block_lo:
                at_lo[block], z[block] = True, lo[block]
            else:
                at_hi[block], z[block] = True, hi[block]
        else:
            z = np.clip(z + p, lo, hi)  # exactly the face minimiser
            face_min = True
    raise RuntimeError("solve_qp: active-set method did not converge")


# ---------------------------------------------------------------------------
# The problem data, precomputed once per instance
# ---------------------------------------------------------------------------


class RobustLS:
    """Data of one instance with the eigendecomposition of C^T W C precomputed.

    Attributes (besides the inputs):
      s: [m] eigenvalues of M = C^T W C, descending; lam_min = s[0].
      U: [m, m] eigenvectors (columns), same order.
      top: [m] bool, the top eigenspace (eigenvalues equal to s[0]).
      gap: [m] s[0] - s (0 on the top eigenspace).
      P, q: eigen-coordinates of g, c(z) = U^T C^T W (A z - b) = P z - q.
    """

    def __init__(self, A, b, C, V, W, gamma, lo=None, hi=None):
        self.A = np.atleast_2d(np.asarray(A, float))
        p, n = self.A.shape
        self.b = np.asarray(b, float).reshape(p)
        self.C = np.asarray(C, float).reshape(p, -1)
        self.V = np.asarray(V, float).reshape(n, n)
        self.W = np.asarray(W, float).reshape(p, p)
        self.gamma = float(gamma)
        self.lo = None if lo is None else np.asarray(lo, float).reshape(n)
        self.hi = None if hi is None else np.asarray(hi, float).reshape(n)
        M = self.C.T @ self.W @ self.C
        M = 0.5 * (M + M.T)
        s, U = np.linalg.eigh(M)
        self.s, self.U = s[::-1].copy(), U[:, ::-1].copy()
        self.lam_min = max(float(self.s[0]), 0.0)
        self.top = self.s >= self.lam_min - _EIG_GROUP_RTOL * self.lam_min
        self.gap = np.where(self.top, 0.0, self.lam_min - self.s)
        CW = self.C.T @ self.W
        self.P = self.U.T @ CW @ self.A
        self.q = self.U.T @ CW @ self.b
        self.n, self.p, self.m = n, p, self.C.shape[1]

    # -- inner maximisation ------------------------------------------------

    def worst(self, z):
        """Exact inner maximum at z.

        Returns (value, delta, xi, hard) where lam = lam_min + delta attains
        the worst case and hard says whether the hard case formula was used.
        delta is inf when gamma == 0 (lam is then +inf).
        """
        z = np.asarray(z, float)
        r = self.A @ z - self.b
        rWr = float(r @ self.W @ r)
        gamma = self.gamma
        if gamma == 0.0:
            return rWr, np.inf, np.zeros(self.m), False
        if self.lam_min <= 0.0:  # M = 0, i.e. C = 0: xi has no effect
            xi = np.zeros(self.m)
            xi[0] = gamma
            return rWr, 0.0, xi, True
        c = self.P @ z - self.q
        ct, cr, gr = c[self.top], c[~self.top], self.gap[~self.top]
        nt = float(np.linalg.norm(ct))
        hard = False
        if nt == 0.0 and float(np.sum((cr / gr) ** 2)) <= gamma**2:
            delta, hard = 0.0, True
        elif cr.size == 0 or not np.any(cr):
            delta = nt / gamma  # only the top eigenspace is excited
        else:

            def psi(d):  # 1/||xi(d)|| - 1/gamma: increasing, nearly linear
                h = (nt / d) ** 2 if nt > 0 else 0.0
                h += float(np.sum((cr / (d + gr)) ** 2))
                return 1.0 / np.sqrt(h) - 1.0 / gamma

            d_lo = nt / gamma  # ||xi(d_lo)|| >= gamma
            d_hi = float(np.linalg.norm(c)) / gamma  # ||xi(d_hi)|| <= gamma
            f_lo = psi(d_lo) if d_lo > 0 else -1.0
            f_hi = psi(d_hi)
            if f_lo >= 0.0:
                delta = d_lo
            elif f_hi <= 0.0:
                delta = d_hi
            else:
                delta = scipy.optimize.brentq(
                    psi, d_lo, d_hi, xtol=1e-300, rtol=4 * np.finfo(float).eps,
                    maxiter=500)
        # Maximiser in eigen-coordinates.
        y = np.zeros(self.m)
        y[~self.top] = cr / (delta + gr)
        if hard:
            tau = np.sqrt(max(gamma**2 - float(np.sum(y**2)), 0.0))
            y[np.flatnonzero(self.top)[0]] = tau
        else:
            y[self.top] = ct / delta
        xi = self.U @ y
        xi *= gamma / np.linalg.norm(xi)  # exactly on the sphere (tiny fix)
        e = r + self.C @ xi
        value = float(e @ self.W @ e)  # attained value (a lower bound)
        return value, float(delta), xi, hard

    def worst_dual(self, z, delta):
        """Dual bound lam gamma^2 + r^T W(lam) r at lam = lam_min + delta > lam_min
        (an upper bound on the inner maximum for every delta > 0)."""
        r = self.A @ z - self.b
        c = self.P @ z - self.q
        return float((self.lam_min + delta) * self.gamma**2 + r @ self.W @ r
                     + np.sum(c**2 / (delta + self.gap)))

    # -- outer objective ----------------------------------------------------

    def F(self, z):
        """Robust objective ||z||_V^2 + worst_case(z) and its Danskin gradient."""
        z = np.asarray(z, float)
        val, _, xi, _ = self.worst(z)
        e = self.A @ z - self.b + self.C @ xi
        Fz = float(z @ self.V @ z) + val
        grad = 2.0 * (self.V @ z) + 2.0 * self.A.T @ (self.W @ e)
        return Fz, grad

    def hess(self, z, delta):
        """Hessian of F at z in the smooth case (delta > 0 finite).

        F(z) = min_delta phi(z, delta) with
        phi = z'Vz + (s1+delta) g^2 + r'Wr + sum_i c_i^2/(delta+gap_i), so
        H = phi_zz - phi_zd phi_zd^T / phi_dd (implicit function theorem).
        """
        c = self.P @ z - self.q
        d = delta + self.gap
        phi_zz = 2.0 * (self.V + self.A.T @ self.W @ self.A
                        + self.P.T @ (self.P / d[:, None]))
        phi_zd = -2.0 * self.P.T @ (c / d**2)
        phi_dd = 2.0 * float(np.sum(c**2 / d**3))
        return phi_zz - np.outer(phi_zd, phi_zd) / phi_dd

    # -- candidates ---------------------------------------------------------

    def nominal(self):
        """Minimiser of ||z||_V^2 + ||A z - b||_W^2 over the box (exact QP)."""
        H = 2.0 * (self.V + self.A.T @ self.W @ self.A)
        f = -2.0 * self.A.T @ self.W @ self.b
        return solve_qp(H, f, self.lo, self.hi, z0=0.5 * (self.lo + self.hi))[0]

    def kink_candidate(self):
        """Minimiser of F restricted to {U_top^T C^T W (A z - b) = 0} and the box.

        On that set, wherever the hard case holds, F(z) equals the convex
        quadratic G(z) = z'Vz + r'Wr + sum_{i not top} c_i^2/gap_i + s1 gamma^2
        (and G >= F everywhere on the set). Returns None when the set misses
        the box, else a dict with z, the multiplier norm ||nu|| and
        tau^2 = gamma^2 - ||xi_0||^2 at z; z is the robust optimum iff
        tau^2 >= 0 and ||nu|| <= 2 tau (subgradient condition).
        """
        if self.gamma == 0.0 or self.lam_min <= 0.0:
            return None
        Pt, qt = self.P[self.top], self.q[self.top]
        # Reduce the equalities to a full-row-rank set (and test consistency).
        Ue, se, Vte = np.linalg.svd(Pt, full_matrices=False)
        keep = se > 1e-12 * max(se.max(initial=0.0), 1e-300)
        rt = Ue.T @ qt
        resid = qt - Ue[:, keep] @ rt[keep]  # part of q_top outside range(P_top)
        if np.abs(resid).max(initial=0.0) > 1e-12 * (1.0 + np.abs(qt).max()):
            return None
        Aeq = Vte[keep]
        beq = rt[keep] / se[keep]
        lp = scipy.optimize.linprog(
            np.zeros(self.n), A_eq=Aeq, b_eq=beq,
            bounds=list(zip(self.lo, self.hi)), method="highs")
        if lp.status != 0:
            return None
        Pr, qr, gr = self.P[~self.top], self.q[~self.top], self.gap[~self.top]
        H = 2.0 * (self.V + self.A.T @ self.W @ self.A + Pr.T @ (Pr / gr[:, None]))
        f = -2.0 * (self.A.T @ self.W @ self.b + Pr.T @ (qr / gr))
        # Make the phase-1 point satisfy the equalities to rounding.
        z0 = lp.x + np.linalg.lstsq(Aeq, beq - Aeq @ lp.x, rcond=None)[0]
        z0 = np.clip(z0, self.lo, self.hi)
        z, nu, _ = solve_qp(H, f, self.lo, self.hi, Aeq, beq, z0=z0)
        nu = Ue[:, keep] @ (nu / se[keep])  # multiplier of U_top^T C^T W (Az-b) = 0
        cr = Pr @ z - qr
        tau2 = self.gamma**2 - float(np.sum((cr / gr) ** 2))
        return dict(z=z, nu_norm=float(np.linalg.norm(nu)), tau2=tau2)

    def projected_newton(self, z, maxiter=100):
        """Projected Newton polish of F on the box (Bertsekas' two-metric form).

        Valid where F is smooth (worst-case delta > 0). Returns the final z.
        """
        z = np.clip(np.asarray(z, float), self.lo, self.hi)
        Fz, g = self.F(z)
        width = self.hi - self.lo
        for _ in range(maxiter):
            _, delta, _, hard = self.worst(z)
            if hard or not np.isfinite(delta) or delta <= 0.0:
                break
            eps_act = 1e-9 * width
            fixed = ((z <= self.lo + eps_act) & (g > 0)) | (
                (z >= self.hi - eps_act) & (g < 0))
            free = ~fixed
            if not free.any():
                break
            H = self.hess(z, delta)
            p = np.zeros(self.n)
            try:
                p[free] = -np.linalg.solve(H[np.ix_(free, free)], g[free])
            except np.linalg.LinAlgError:
                break
            slope = float(g @ p)
            if slope >= 0.0:
                break
            alpha = 1.0
            pg = np.abs(self.projected_gradient(z, g)).max()
            while alpha > 1e-12:
                zn = np.clip(z + alpha * p, self.lo, self.hi)
                Fn, gn = self.F(zn)
                if Fn <= Fz + 1e-4 * alpha * slope:  # Armijo
                    break
                # Near the optimum F changes below its rounding: accept a step
                # that reduces the stationarity residual instead.
                if (abs(Fn - Fz) <= 1e-13 * (1.0 + abs(Fz)) and
                        np.abs(self.projected_gradient(zn, gn)).max() < 0.5 * pg):
                    break
                alpha *= 0.5
            else:
                break
            step = np.linalg.norm(zn - z)
            z, Fz, g = zn, Fn, gn
            if step <= 1e-15 * (1.0 + np.linalg.norm(z)):
                break
        return z

    def projected_gradient(self, z, g):
        """Projected gradient: the stationarity residual of F on the box."""
        pg = g.copy()
        pg[(z <= self.lo) & (g > 0)] = 0.0
        pg[(z >= self.hi) & (g < 0)] = 0.0
        return pg


# ---------------------------------------------------------------------------
# Public reference functions
# ---------------------------------------------------------------------------


def worst_case(z, A, b, C, W, gamma, return_lam=False, return_xi=False):
    """Exact max_{||xi||_2 <= gamma} ||A z - b + C xi||_W^2.

    Args:
      z: [n]; A: [p, n]; b: [p]; C: [p, m]; W: [p, p] SPD; gamma: >= 0.
      return_lam: also return the multiplier lam >= lambda_min attaining the
        worst case (lam = lambda_min in the hard case, +inf when gamma == 0).
      return_xi: also return a maximiser xi [m] (||xi|| = gamma).

    Returns:
      value, or (value, lam), (value, xi) or (value, lam, xi).
    """
    n = np.atleast_2d(np.asarray(A)).shape[1]
    pb = RobustLS(A, b, C, np.eye(n), W, gamma)
    value, delta, xi, _ = pb.worst(z)
    out = [value]
    if return_lam:
        out.append(pb.lam_min + delta)
    if return_xi:
        out.append(xi)
    return out[0] if len(out) == 1 else tuple(out)


def lambda_min(C, W):
    """Largest eigenvalue of C^T W C."""
    C = np.asarray(C, float)
    return float(np.linalg.eigvalsh(C.T @ np.asarray(W, float) @ C)[-1])


def rrls_bruteforce(A, b, C, V, W, gamma, lo, hi, n_starts=3, seed=0,
                    return_info=False):
    """Reference solution of min_{lo<=z<=hi} max_{||xi||<=gamma} ||z||_V^2 + ||Az-b+C xi||_W^2.

    Minimises F(z) = ||z||_V^2 + worst_case(z) directly (see module doc):
    multi-start L-BFGS-B with the Danskin gradient, from the clipped nominal
    solution, the box centre, box corners and random points; then a projected
    Newton polish and the exact kink (hard case) candidate; keeps the best.

    Returns:
      (z, value), or (z, value, info) with info a dict: lam (multiplier of the
      worst case at z), lam_min, hard (lam within 1e-9 relative of lam_min),
      kink_feasible, candidates (F of each), kkt (certificate residual),
      lbfgs_value.
    """
    pb = RobustLS(A, b, C, V, W, gamma, lo, hi)
    rng = np.random.default_rng(seed)
    starts = [pb.nominal(), 0.5 * (pb.lo + pb.hi)]
    corners = list(itertools.product(*zip(pb.lo, pb.hi)))
    rng.shuffle(corners)
    starts += [np.array(c) for c in corners[: max(n_starts // 2, 1)]]
    starts += [rng.uniform(pb.lo, pb.hi) for _ in range(max(n_starts - len(starts), 0))]
    bounds = list(zip(pb.lo, pb.hi))
    best = None
    for z0 in starts[: max(n_starts, 2)]:
        F0 = pb.F(z0)[0]
        res = scipy.optimize.minimize(
            pb.F, z0, jac=True, method="L-BFGS-B", bounds=bounds,
            # Moderate accuracy suffices: the Newton / kink polish finishes.
            options=dict(ftol=1e-14, gtol=1e-10 * (1.0 + abs(F0)),
                         maxiter=1000, maxfun=2000, maxcor=30))
        if best is None or res.fun < best.fun:
            best = res
    z_lb = np.clip(best.x, pb.lo, pb.hi)
    cands = {"lbfgs": z_lb}
    cands["newton"] = pb.projected_newton(z_lb)
    kink = pb.kink_candidate()
    if kink is not None:
        cands["kink"] = kink["z"]
    Fvals, pgs = {}, {}
    for key, zc in cands.items():
        Fvals[key], gc = pb.F(zc)
        pgs[key] = float(np.abs(pb.projected_gradient(zc, gc)).max())
    # The kink candidate whenever its certificate says it is optimal (or it
    # has the least value); otherwise, among the candidates whose values tie
    # with the least one to rounding, the one with the smallest projected
    # gradient (values alone pin z down only to ~sqrt(rounding)).
    Fbest = min(Fvals.values())
    if kink is not None and kink["tau2"] >= 0 and (
            kink["nu_norm"] <= 2 * np.sqrt(kink["tau2"]) * (1 + 1e-8)
            or Fvals["kink"] <= Fbest):
        name = "kink"
    else:
        tie = [k for k in Fvals if k != "kink"
               and Fvals[k] <= Fbest + 1e-13 * (1.0 + abs(Fbest))]
        name = min(tie, key=pgs.get) if tie else min(Fvals, key=Fvals.get)
    z = cands[name]
    value, grad = pb.F(z)
    _, delta, _, _ = pb.worst(z)
    lam = pb.lam_min + delta
    if name == "kink":
        kkt = kink["nu_norm"] - 2 * np.sqrt(max(kink["tau2"], 0.0))  # <= 0 when optimal
    else:
        kkt = float(np.abs(pb.projected_gradient(z, grad)).max())
    if not return_info:
        return z, value
    info = dict(
        lam=lam, lam_min=pb.lam_min,
        lam_rel_gap=delta / max(pb.lam_min, 1e-300) if np.isfinite(delta) else np.inf,
        hard=bool(np.isfinite(delta) and delta <= 1e-9 * pb.lam_min),
        kink_feasible=kink is not None, kink=kink, chosen=name,
        candidates=Fvals, kkt=kkt, lbfgs_value=float(best.fun),
        lbfgs_z=z_lb,
        n_active=int(np.sum((z <= pb.lo) | (z >= pb.hi))),
    )
    return z, value, info


# ---------------------------------------------------------------------------
# Dual (bilevel) function J(lambda), own NumPy code, for cross-checks
# ---------------------------------------------------------------------------


def J_of_lambda(delta, A, b, C, V, W, gamma, lo, hi, return_z=False):
    """J(lam) at lam = lambda_min + delta (delta > 0), with an exact box QP.

        J(lam) = min_{lo<=z<=hi} ||z||_V^2 + lam gamma^2 + ||A z - b||^2_{W(lam)},
        W(lam) = W + W C (lam I - C^T W C)^{-1} C^T W.

    J(lam) >= the robust min-max value for every lam > lambda_min (S-lemma:
    worst_case(z) <= lam gamma^2 + ||Az - b||^2_{W(lam)} for each z), J is
    convex in lam, and its infimum equals the robust value.
    """
    pb = RobustLS(A, b, C, V, W, gamma, lo, hi)
    return _J(pb, float(delta), return_z)


def _J(pb, delta, return_z=False):
    # The top eigenspace enters as the penalty ||P_top z - q_top||^2 / delta,
    # handled in saddle-point form by solve_qp (accurate for tiny delta).
    top, rest = pb.top, ~pb.top
    d = delta + pb.gap[rest]
    Pr, qr = pb.P[rest], pb.q[rest]
    H = 2.0 * (pb.V + pb.A.T @ pb.W @ pb.A + Pr.T @ (Pr / d[:, None]))
    f = -2.0 * (pb.A.T @ pb.W @ pb.b + Pr.T @ (qr / d))
    z = solve_qp(H, f, pb.lo, pb.hi, pb.P[top], pb.q[top], rho=delta / 2.0)[0]
    val = float(z @ pb.V @ z) + pb.worst_dual(z, delta)
    return (val, z) if return_z else val


def rrls_dual(A, b, C, V, W, gamma, lo, hi, delta_min_rel=1e-13):
    """Own bilevel solution, for cross-checking rrls_bruteforce only.

    Minimises J(lambda_min + delta) over log(delta) in
    [delta_min_rel, 1e8] * lambda_min: a grid, then a bounded scalar search
    around the best grid point. It uses no kink QP, so in the hard case it
    approaches the optimum through delta -> 0+ (J is then increasing with
    slope tau^2, the error in value is ~ tau^2 * delta). Returns (z, value, lam).
    """
    pb = RobustLS(A, b, C, V, W, gamma, lo, hi)
    scale = max(pb.lam_min, 1e-300)
    grid = np.logspace(np.log10(delta_min_rel), 8, 85)
    Jg = [_J(pb, t * scale) for t in grid]
    k = int(np.argmin(Jg))
    if k == 0:
        best = grid[0] * scale
    else:
        a, c = np.log(grid[k - 1]), np.log(grid[min(k + 1, grid.size - 1)])
        res = scipy.optimize.minimize_scalar(
            lambda t: _J(pb, np.exp(t) * scale), bounds=(a, c), method="bounded",
            options=dict(xatol=1e-10))
        best = np.exp(res.x) * scale
    val, z = _J(pb, best, return_z=True)
    return z, val, pb.lam_min + best


# ---------------------------------------------------------------------------
# Random instances
# ---------------------------------------------------------------------------


def _spd(rng, k, lo=0.2, hi=2.0):
    Q, _ = np.linalg.qr(rng.standard_normal((k, k)))
    return (Q * rng.uniform(lo, hi, k)) @ Q.T


def _random_data(rng, n, p, m, rank=None):
    A = rng.standard_normal((p, n))
    if rank is None:
        C = rng.standard_normal((p, m))
    else:
        C = rng.standard_normal((p, rank)) @ rng.standard_normal((rank, m)) / np.sqrt(rank)
    V = np.eye(n) if rng.uniform() < 0.3 else _spd(rng, n)
    W = np.eye(p) if rng.uniform() < 0.3 else _spd(rng, p)
    b = 2.0 * rng.standard_normal(p)
    gamma = float(rng.uniform(0.2, 1.5))
    return dict(A=A, b=b, C=C, V=V, W=W, gamma=gamma)


def _unconstrained_opt(d):
    big = 1e3 * np.ones(d["A"].shape[1])
    z, _ = rrls_bruteforce(d["A"], d["b"], d["C"], d["V"], d["W"], d["gamma"],
                           -big, big, n_starts=2)
    return z


def _mpc_like(rng, n, m, b_shift=0.0, raw_gamma=False):
    """Data shaped like the paper's linearised MPC: A = G_u
    lower triangular with positive diagonal, C = G_theta nearly rank one
    (sensitivities growing along the horizon) with one dominant column,
    gamma = ||delta theta_max|| dominated by one entry, box from u bounds."""
    t = np.arange(1, n + 1, dtype=float)
    A = np.zeros((n, n))
    a0 = rng.uniform(0.1, 0.3)
    for i in range(n):
        for j in range(i + 1):
            A[i, j] = a0 * (1.0 + 0.1 * (i - j)) * rng.uniform(0.9, 1.1)
    colscale = rng.uniform(0.02, 0.1, m)
    colscale[rng.integers(m)] *= rng.uniform(10.0, 30.0)  # one dominant column
    C = (t[:, None] * colscale[None, :]) * (1.0 + 0.05 * rng.standard_normal((n, m)))
    dth = rng.uniform(0.01, 3.0, m)
    dth[rng.integers(m)] = rng.uniform(100.0, 600.0)  # the K_iI-like entry
    # The raw ball of the paper (gamma = ||delta theta_max|| ~ 600) or a scaled one.
    gamma = float(np.linalg.norm(dth)) * (1.0 if raw_gamma else rng.uniform(0.005, 0.05))
    V = np.eye(n) if rng.uniform() < 0.5 else _spd(rng, n, 0.5, 1.5)
    W = np.eye(n) if rng.uniform() < 0.5 else _spd(rng, n, 0.5, 1.5)
    b = rng.uniform(-1.0, 1.0, n) * t / n + b_shift
    u_ref = rng.uniform(0.4, 1.2, n)
    lo, hi = 0.0 - u_ref, 1.6 - u_ref
    return dict(A=A, b=b, C=C, V=V, W=W, gamma=gamma, lo=lo, hi=hi)


def classify(inst, **kw):
    """Reference solution and class of an instance: returns (z, value, info)."""
    return rrls_bruteforce(**inst, return_info=True, **kw)


def random_instance(rng, n, p, m, kind, max_tries=50, return_ref=False):
    """Random well-posed instance as a dict with keys A, b, C, V, W, gamma, lo, hi.

    kinds:
      "interior"       the box contains the unconstrained robust optimum.
      "active"         some bounds are active at the robust optimum.
      "rank_deficient" C of rank < min(p, m) (bounds may or may not be active).
      "repeated"       top eigenvalue of C^T W C repeated (needs p >= m >= 2).
      "hard"           MPC-like (p = n): lam* = lambda_min at the optimum
                       (verified with rrls_bruteforce, gap <= 1e-9 relative).
      "hard_large"     as "hard" with the paper's raw ball, gamma ~ 100-600:
                       values ~ 1e5-1e8, the scale of the real LRMPC problem.
      "hard_infeasible" MPC-like with b shifted so that the hard-case equality
                       U_top^T C^T W (A z - b) = 0 has no solution in the box:
                       lam* > lambda_min strictly (verified).
    The instance is checked with the reference before it is returned; a
    rejected draw is replaced by the next one from rng. With return_ref,
    returns (instance, (z, value, info)) from classify(instance).
    """
    inst = _draw(rng, n, p, m, kind, max_tries)
    if not return_ref:
        return inst[0]
    return inst[0], (inst[1] if inst[1] is not None else classify(inst[0]))


def _draw(rng, n, p, m, kind, max_tries):
    """random_instance's loop: returns (instance, classify(instance) or None)."""
    for _ in range(max_tries):
        if kind in ("interior", "active"):
            d = _random_data(rng, n, p, m)
            z = _unconstrained_opt(d)
            if kind == "interior":
                d["lo"] = z - rng.uniform(0.3, 1.5, n)
                d["hi"] = z + rng.uniform(0.3, 1.5, n)
                ref = classify(d)
                if ref[2]["n_active"] == 0:
                    return d, ref
            else:
                lo, hi = z - rng.uniform(0.5, 1.5, n), z + rng.uniform(0.5, 1.5, n)
                cut = rng.permutation(n)[: max(1, n // 2)]
                for i in cut:
                    shift = rng.uniform(0.1, 0.6) * (1.0 + abs(z[i]))
                    if rng.uniform() < 0.5:
                        hi[i] = z[i] - shift
                        lo[i] = hi[i] - rng.uniform(0.5, 1.5)
                    else:
                        lo[i] = z[i] + shift
                        hi[i] = lo[i] + rng.uniform(0.5, 1.5)
                d["lo"], d["hi"] = lo, hi
                ref = classify(d)
                if ref[2]["n_active"] > 0:
                    return d, ref
        elif kind == "rank_deficient":
            rank = int(rng.integers(1, min(p, m)))
            d = _random_data(rng, n, p, m, rank=rank)
            width = rng.uniform(0.3, 1.5, n)
            centre = 0.5 * rng.standard_normal(n)
            d["lo"], d["hi"] = centre - width, centre + width
            if np.linalg.matrix_rank(d["C"]) < min(p, m):
                return d, None
        elif kind == "repeated":
            if not p >= m >= 2:
                raise ValueError("repeated needs p >= m >= 2")
            d = _random_data(rng, n, p, m)
            L = np.linalg.cholesky(d["W"])
            Q, _ = np.linalg.qr(rng.standard_normal((p, m)))
            sv = rng.uniform(0.3, 1.0, m)
            k = int(rng.integers(2, m + 1))
            sv[:k] = 1.2  # top singular value repeated k times
            d["C"] = scipy.linalg.solve_triangular(L.T, Q * sv, lower=False)
            d["gamma"] = float(rng.uniform(0.5, 4.0))
            width = rng.uniform(0.3, 1.5, n)
            d["lo"], d["hi"] = -width, width * rng.uniform(0.5, 1.5, n)
            return d, None
        elif kind in ("hard", "hard_large"):
            if p != n:
                raise ValueError("hard instances are MPC-like: p == n")
            d = _mpc_like(rng, n, m, raw_gamma=kind == "hard_large")
            ref = classify(d)
            if ref[2]["hard"] and ref[2]["kkt"] < 0:
                return d, ref
        elif kind == "hard_infeasible":
            # The box is placed beside the affine set U_top^T C^T W (A z - b) = 0
            # (missing it by a margin), so the hard case cannot occur.
            d = _random_data(rng, n, p, m)
            pb = RobustLS(**d)
            P1, q1 = pb.P[0], pb.q[0]
            w = rng.uniform(0.3, 1.0, n)  # half-widths
            reach = float(np.abs(P1) @ w)
            target = rng.choice([-1.0, 1.0]) * (reach + rng.uniform(0.05, 0.5) * (1 + reach))
            zc = P1 * (target + q1) / float(P1 @ P1)  # P1 @ zc - q1 = target
            d["lo"], d["hi"] = zc - w, zc + w
            d["gamma"] = float(rng.uniform(0.2, 1.0))
            ref = classify(d)
            info = ref[2]
            if (not info["kink_feasible"] and info["lam_rel_gap"] > 1e-6
                    and info["n_active"] < n):
                return d, ref
        else:
            raise ValueError(f"unknown kind {kind!r}")
    raise RuntimeError(f"no {kind} instance found in {max_tries} tries")


# ---------------------------------------------------------------------------
# Self-validation: python tests/reference_rrls.py
# ---------------------------------------------------------------------------


def _worst_by_sampling(r, C, W, gamma, rng, n_samples=200000):
    """Crude lower bound: best of many random points on the sphere."""
    Y = rng.standard_normal((n_samples, C.shape[1]))
    Y *= gamma / np.linalg.norm(Y, axis=1, keepdims=True)
    E = r[None, :] + Y @ C.T
    return float(np.max(np.einsum("ij,jk,ik->i", E, W, E)))


def _worst_by_sphere_opt(r, C, W, gamma, rng, n_starts=20):
    """Local maximisation on the sphere xi = gamma y/||y|| with BFGS."""
    def neg(y):
        ny = np.linalg.norm(y)
        xi = gamma * y / ny
        e = r + C @ xi
        val = e @ W @ e
        gxi = 2 * C.T @ (W @ e)
        gy = gamma * (gxi - (gxi @ y) * y / ny**2) / ny
        return -val, -gy
    best = -np.inf
    for _ in range(n_starts):
        res = scipy.optimize.minimize(neg, rng.standard_normal(C.shape[1]), jac=True,
                                      method="BFGS", options=dict(gtol=1e-12))
        best = max(best, -res.fun)
    return best


def _self_check():
    rng = np.random.default_rng(12345)
    print("1. worst_case against sampling and sphere optimisation")
    worst_err = 0.0
    for trial in range(60):
        p, m = int(rng.integers(1, 6)), int(rng.integers(1, 6))
        n = int(rng.integers(1, 5))
        A = rng.standard_normal((p, n))
        C = rng.standard_normal((p, m))
        W = _spd(rng, p)
        mode = trial % 4
        if mode == 1 and m >= 2 and p >= m:  # repeated top eigenvalue
            L = np.linalg.cholesky(W)
            Q, _ = np.linalg.qr(rng.standard_normal((p, m)))
            C = scipy.linalg.solve_triangular(L.T, Q, lower=False) * 1.3
        z = rng.standard_normal(n)
        b = rng.standard_normal(p)
        gamma = float(rng.uniform(0.1, 3.0))
        if mode == 2:  # hard case: make c_top = 0 by moving b along the top direction
            pb = RobustLS(A, b, C, np.eye(n), W, gamma)
            Ct = C @ pb.U[:, pb.top]  # p x k
            r = A @ z - b
            # remove the W-weighted component of r along C u_top
            G = Ct.T @ W @ Ct
            r_new = r - Ct @ np.linalg.solve(G, Ct.T @ W @ r)
            b = A @ z - r_new
            gamma = 3.0 + gamma  # large enough for the hard case to hold
        pb = RobustLS(A, b, C, np.eye(n), W, gamma)
        val, delta, xi, hard = pb.worst(z)
        r = A @ z - b
        samp = _worst_by_sampling(r, C, W, gamma, rng, 20000 if m > 3 else 100000)
        sph = _worst_by_sphere_opt(r, C, W, gamma, rng)
        dual = pb.worst_dual(z, max(delta, 1e-300)) if delta > 0 else None
        assert samp <= val * (1 + 1e-12), (trial, samp, val)
        assert abs(sph - val) <= 1e-10 * val, (trial, sph, val, hard)
        assert abs(np.linalg.norm(xi) - gamma) <= 1e-12 * gamma
        if dual is not None:
            assert abs(dual - val) <= 1e-11 * val, (trial, dual, val)
        if mode == 2:
            assert hard or delta <= 1e-9 * pb.lam_min, (trial, delta)
        worst_err = max(worst_err, abs(sph - val) / val)
    print(f"   ok, 60 cases, max rel diff to sphere optimum {worst_err:.1e}")

    print("2. Hessian of F against finite differences of the Danskin gradient")
    for _ in range(5):
        d = _random_data(rng, 4, 5, 3)
        pb = RobustLS(**d, lo=-np.ones(4), hi=np.ones(4))
        z = rng.standard_normal(4)
        _, delta, _, _ = pb.worst(z)
        H = pb.hess(z, delta)
        h = 1e-6
        Hfd = np.array([(pb.F(z + h * e)[1] - pb.F(z - h * e)[1]) / (2 * h)
                        for e in np.eye(4)])
        assert np.abs(H - Hfd).max() <= 1e-6 * np.abs(H).max(), np.abs(H - Hfd).max()
    print("   ok")

    print("3. solve_qp against scipy (bvls box QPs, SLSQP with an equality)")
    for trial in range(30):
        n = int(rng.integers(1, 9))
        R = rng.standard_normal((n + 2, n))
        H = 2 * R.T @ R
        dvec = 3 * rng.standard_normal(n + 2)
        f = -2 * R.T @ dvec
        lo = -rng.uniform(0.1, 1.0, n)
        hi = rng.uniform(0.1, 1.0, n)
        z = solve_qp(H, f, lo, hi)[0]
        zb = scipy.optimize.lsq_linear(R, dvec, bounds=(lo, hi), method="bvls",
                                       tol=1e-15).x
        assert np.abs(z - zb).max() <= 1e-9, (trial, z, zb)
        if n >= 2:
            a = rng.standard_normal(n)
            beq = float(a @ rng.uniform(lo, hi))  # feasible
            z0 = scipy.optimize.linprog(np.zeros(n), A_eq=a[None], b_eq=[beq],
                                        bounds=list(zip(lo, hi))).x
            ze = solve_qp(H, f, lo, hi, a[None], [beq], z0=z0)[0]
            zs = scipy.optimize.minimize(
                lambda x: 0.5 * x @ H @ x + f @ x, z0, jac=lambda x: H @ x + f,
                method="SLSQP", bounds=list(zip(lo, hi)),
                constraints=[dict(type="eq", fun=lambda x: a @ x - beq, jac=lambda x: a)],
                options=dict(ftol=1e-15, maxiter=1000)).x
            assert abs(a @ ze - beq) <= 1e-12 * (1 + abs(beq))
            assert np.abs(ze - zs).max() <= 1e-6, (trial, ze, zs)
    print("   ok")

    print("4. rrls_bruteforce against own bilevel rrls_dual and plain L-BFGS-B")
    import time
    shapes = [(2, 2, 1), (3, 4, 2), (3, 2, 4), (5, 5, 6), (8, 6, 3)]
    kinds = ["interior", "active", "rank_deficient", "repeated", "hard", "hard_large",
             "hard_infeasible"]
    stats = {}
    st_dual = st_zdual = 0.0
    for kind in kinds:
        for shape in shapes:
            n, p, m = shape
            if kind.startswith("hard") and kind != "hard_infeasible" and p != n:
                continue
            if kind == "repeated" and not p >= m >= 2:
                continue
            if kind == "rank_deficient" and min(p, m) < 2:
                continue
            for seed in range(3):
                inst = random_instance(np.random.default_rng([seed, n, p, m]), n, p, m, kind)
                t0 = time.perf_counter()
                z, val, info = classify(inst)
                t_bf = time.perf_counter() - t0
                zd, vald, lamd = rrls_dual(**inst)
                assert abs(val - vald) <= 1e-10 * abs(val), (kind, shape, seed, val, vald)
                assert np.abs(z - zd).max() <= 1e-6, (kind, shape, seed, z, zd)
                assert vald >= val * (1 - 1e-13)  # J(lam) bounds the robust value above
                st_dual = max(st_dual, abs(val - vald) / abs(val))
                st_zdual = max(st_zdual, np.abs(z - zd).max())
                if np.isfinite(info["lam"]) and not info["hard"]:
                    assert abs(info["lam"] - lamd) <= 1e-6 * lamd, (info["lam"], lamd)
                assert val <= info["lbfgs_value"] * (1 + 1e-14)
                lb_z_err = np.abs(info["lbfgs_z"] - z).max()
                st = stats.setdefault(kind, dict(count=0, hard=0, t=0.0, lb=0.0, kkt=-np.inf))
                st["count"] += 1
                st["hard"] += info["hard"]
                st["t"] = max(st["t"], t_bf)
                st["lb"] = max(st["lb"], lb_z_err)
                if info["chosen"] != "kink":
                    st["kkt"] = max(st["kkt"], info["kkt"] / (1 + abs(val)))
                    assert info["kkt"] <= 1e-10 * (1 + abs(val)), (kind, shape, seed, info)
                else:  # ||nu|| <= 2 tau: the kink point is optimal
                    assert info["kkt"] <= 1e-8, (kind, shape, seed, info)
    for kind, st in stats.items():
        print(f"   {kind:16s} n={st['count']:2d} hard={st['hard']:2d} "
              f"max time {st['t']:.2f}s, max |z_lbfgs - z| {st['lb']:.1e}, "
              f"max smooth KKT residual (rel) {st['kkt']:.1e}")
    print(f"   max rel value diff to rrls_dual {st_dual:.1e}, max |z - z_dual| {st_zdual:.1e}")
    print("   ok")


if __name__ == "__main__":
    _self_check()
