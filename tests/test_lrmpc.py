"""Tests of the LRMPC controller (the paper's section 5 method and its simulation study).

tests/test_rrls.py already checks ``lj.rrls`` against a brute force; this file
checks the rest, on the paper's own linearised problems (Droop model, Np = 5):

* the box QP of the lower level (``lj.rrls_lower_level``) satisfies its KKT
  conditions to <= 1e-9 at several trial lambdas, down to
  lambda - lambda_min = 1e-12 lambda_min (own NumPy checks: the E(lambda),
  B(lambda) form for moderate lambda, the penalty form near lambda_min);
* the literal pseudo-inverse at lambda_min gives the nominal, non-robust z;
* C = 0 (dtheta_max = 0) gives the linearised nominal box QP (enumerated here);
* closed loops: nominal plant -> like NMPC; scenario 1 and the constant
  X_ref = 25 run with the theta_real plant -> LRMPC well below NMPC;
* "ellipsoid" vs "ball", vmap over states and over noise keys, golden vs grid,
  and bad input.

The states come from one closed loop of scenario 1 (module fixture), so both
the hard case (lambda* = lambda_min^+) and the interior case (lambda* >
lambda_min, bounds active) are covered. Compiled objects are module-scoped.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj

try:  # tests/ as a package or as a plain directory on sys.path
    from . import helpers
    from . import reference_rrls as ref
except ImportError:
    import helpers
    import reference_rrls as ref

STEPS = 144  # one day
KKT_TOL = 1e-9
# Samples of the scenario-1 closed loop used as test states. On the fixed-seed
# run, 0-90 (except the bound-active 13, 86) are hard cases with free inputs,
# 93-134 are interior cases with D at a bound (checked in test_case_mix).
HARD_K = (0, 20, 60)
INTERIOR_K = (100, 110, 130)
SAMPLE_K = HARD_K + (13, 86) + INTERIOR_K


# ---------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def ctrl(prob):
    return lj.LRMPC(prob)


@pytest.fixture(scope="module")
def nmpc(prob):
    return lj.NMPC(prob)


@pytest.fixture(scope="module")
def refs1(prob):
    return lj.case1_references(prob, steps=STEPS)


@pytest.fixture(scope="module")
def eq25(prob):
    return lj.equilibrium(prob, 25.0)


def _run(c, prob, u_ref, y_ref, theta, noise, key=0, x0=None):
    return lj.simulate(c, prob.x0 if x0 is None else x0, u_ref, y_ref, steps=STEPS, theta_plant=theta,
                       key=jax.random.PRNGKey(key), noise_std=noise)


@pytest.fixture(scope="module")
def scen1(prob, ctrl, nmpc, refs1):
    """Scenario 1 of the paper: case-1 references, theta_real plant, noise 0.1, key 0."""
    th = lj.theta_real(prob)
    return (_run(ctrl, prob, refs1.u_ref, refs1.y_ref, th, 0.1),
            _run(nmpc, prob, refs1.u_ref, refs1.y_ref, th, 0.1))


@pytest.fixture(scope="module")
def const25(prob, ctrl, nmpc, eq25):
    """Constant X_ref = 25, u_ref = D_e, theta_real plant, no noise."""
    th = lj.theta_real(prob)
    De = float(eq25[1])
    return _run(ctrl, prob, De, 25.0, th, 0.0), _run(nmpc, prob, De, 25.0, th, 0.0)


def _mean_abs(traj):
    return float(np.mean(np.abs(np.asarray(traj.error))))


@pytest.fixture(scope="module")
def states(scen1, refs1, prob):
    """Measured states [y_k, Q_k, S_k] and reference windows of the scenario-1 loop."""
    tr = scen1[0]
    xm = np.asarray(tr.x[:-1]).copy()
    xm[:, 0] = np.asarray(tr.y)
    Np = prob.Np
    U = np.stack([np.asarray(refs1.u_ref[k:k + Np]) for k in range(STEPS)])
    Y = np.stack([np.asarray(refs1.y_ref[k:k + Np]) for k in range(STEPS)])
    return xm, U, Y


def _rrls_data(prob, x, u_ref, y_ref, uncertainty="ball"):
    """NumPy (A, b, C, V, W, gamma, lo, hi) of the LRMPC problem at one state."""
    G_nom, G_th, G_u = (np.asarray(g) for g in lj.linearize(prob, x, u_ref))
    dth = np.asarray(prob.dtheta_max)
    if uncertainty == "ball":
        C, gamma = G_th, float(np.linalg.norm(dth))
    else:
        C, gamma = G_th * dth[None, :], 1.0
    return dict(A=G_u, b=np.asarray(y_ref) - G_nom, C=C, V=np.asarray(prob.V), W=np.asarray(prob.W),
                gamma=gamma, lo=float(prob.u_min) - np.asarray(u_ref), hi=float(prob.u_max) - np.asarray(u_ref))


def _args(d):
    return d["A"], d["b"], d["C"], d["V"], d["W"], d["gamma"], d["lo"], d["hi"]


@pytest.fixture(scope="module")
def data(prob, states):
    xm, U, Y = states
    return {k: _rrls_data(prob, xm[k], U[k], Y[k]) for k in SAMPLE_K}


@pytest.fixture(scope="module")
def rrls_sols(data):
    return {k: lj.rrls(*_args(d), full_output=True) for k, d in data.items()}


# ---------------------------------------------------------------- own NumPy KKT checks


def _eig(d):
    M = d["C"].T @ d["W"] @ d["C"]
    sigma, U = np.linalg.eigh(0.5 * (M + M.T))
    return np.maximum(sigma, 0.0), U


def kkt_E_form(d, lam, z):
    """Residual of the box-QP KKT conditions of min z'E z - 2 B'z, E = V + A'W(lam)A, B = A'W(lam)b.

    W(lam) = W + W C (lam I - C'WC)^+ C'W built explicitly (lam > lambda_min).
    Returns (projected-gradient residual / scale, J(lam) from this form).
    """
    A, b, C, V, W = d["A"], d["b"], d["C"], d["V"], d["W"]
    sigma, U = _eig(d)
    assert lam > sigma[-1]
    Wl = W + W @ C @ U @ np.diag(1.0 / (lam - sigma)) @ U.T @ C.T @ W
    E = V + A.T @ Wl @ A
    B = A.T @ Wl @ b
    g = 2.0 * (E @ z - B)
    res = np.max(np.abs(z - np.clip(z - g, d["lo"], d["hi"])))
    scale = 1.0 + np.max(np.abs(E)) * np.max(np.abs(z)) + np.max(np.abs(B))
    J = z @ E @ z - 2.0 * B @ z + b @ Wl @ b + lam * d["gamma"] ** 2
    return res / scale, J


def kkt_penalty_form(d, lam, z):
    """KKT residual of the same QP in the penalty form (exact as lam -> lambda_min)::

        min 1/2 z'Pz + q'z + 1/2 sum_i (R_i z - s_i)^2 / d_i,   lo <= z <= hi
        P = 2 (V + A'WA), q = -2 A'Wb, R_i = (W C u_i)'A, s_i = (W C u_i)'b, d_i = (lam - sigma_i)/2

    With mu_i = (R_i z - s_i)/d_i the conditions are: stationarity of the free
    variables, (P z + q + R'mu)_F = 0, the penalty relation R z - s - D mu = 0,
    and the sign of P z + q + R'mu at the fixed variables. mu is unknown (it is
    ~0/0 near lambda_min), so it is fitted by least squares to the first two
    blocks; the residual is the backward error (z is the exact KKT point of data
    perturbed by that much). Returns the residual over a scale.
    """
    A, b, C, V, W, lo, hi = (d[k] for k in ("A", "b", "C", "V", "W", "lo", "hi"))
    sigma, U = _eig(d)
    keep = sigma > 1e-13 * sigma[-1]
    Qd = (W @ C @ U)[:, keep]
    R, s = Qd.T @ A, Qd.T @ b
    dd = 0.5 * ((sigma[-1] - sigma[keep]) + (lam - sigma[-1]))
    P = 2.0 * (V + A.T @ W @ A)
    q = -2.0 * A.T @ W @ b
    free = (z > lo) & (z < hi)
    g0 = P @ z + q
    M = np.vstack([R[:, free].T, np.diag(dd)])
    rhs = np.concatenate([-g0[free], R @ z - s])
    mu = np.linalg.lstsq(M, rhs, rcond=None)[0]
    r_eq = np.max(np.abs(M @ mu - rhs)) if rhs.size else 0.0
    g = g0 + R.T @ mu
    r_box = np.max(np.abs(z - np.clip(z - g, lo, hi)))
    scale = 1.0 + np.max(np.abs(P)) * np.max(np.abs(z)) + np.max(np.abs(q)) + np.max(np.abs(s))
    feas = np.all(z >= lo) and np.all(z <= hi)
    return max(r_eq, r_box) / scale, feas, R, s


# ---------------------------------------------------------------- lower-level KKT


GAPS = (1e-12, 1e-6, 1e-3, 0.5, 9.0)  # lambda - lambda_min, relative to lambda_min


@pytest.mark.parametrize("k", (20, 13, 110))
@pytest.mark.parametrize("gap", GAPS)
def test_lower_level_kkt(data, k, gap):
    """z(lambda) from rrls_lower_level is the box-QP minimiser at that lambda (KKT <= 1e-9)."""
    d = data[k]
    lam_min = ref.lambda_min(d["C"], d["W"])
    lam = lam_min * (1.0 + gap)
    z, J = (np.asarray(o) for o in lj.rrls_lower_level(*_args(d), lam))
    assert z.shape == (5,) and np.all(np.isfinite(z))
    res, feas, _, _ = kkt_penalty_form(d, lam, z)
    assert feas
    assert res <= KKT_TOL, res
    if gap >= 1e-3:  # E(lambda) still well enough conditioned to form
        resE, J_E = kkt_E_form(d, lam, z)
        assert resE <= KKT_TOL, resE
        assert abs(float(J) - J_E) <= 1e-10 * abs(J_E)
    # the lower level is the QP minimum: J(lambda) >= the robust min-max value
    assert float(J) >= float(lj.rrls(*_args(d))[2]) * (1 - 1e-12)


@pytest.mark.parametrize("k", SAMPLE_K)
def test_final_qp_kkt(data, rrls_sols, k):
    """The QP at lambda* (the returned z) meets the KKT conditions to <= 1e-9."""
    d, sol = data[k], rrls_sols[k]
    z, lam, lam_min = np.asarray(sol.z), float(sol.lam), float(sol.lam_min)
    assert bool(sol.converged) and int(sol.status) == lj.RESULTS.SUCCESSFUL
    assert float(sol.kkt_error) <= KKT_TOL
    assert abs(lam_min - ref.lambda_min(d["C"], d["W"])) <= 1e-12 * lam_min
    # hard case: lambda* = lambda_min^+ (z is the QP at lambda_min (1 + 1e-13))
    lam_eval = lam_min * (1 + 1e-13) if bool(sol.hard_case) else lam
    res, feas, _, _ = kkt_penalty_form(d, lam_eval, z)
    assert feas and res <= KKT_TOL, res
    if not bool(sol.hard_case) and lam >= lam_min * (1 + 1e-3):
        assert kkt_E_form(d, lam, z)[0] <= KKT_TOL


def test_case_mix(rrls_sols, scen1):
    """The chosen states cover both cases; the closed loop has both too, all converged."""
    for k in HARD_K:
        assert bool(rrls_sols[k].hard_case) and float(rrls_sols[k].lam) == float(rrls_sols[k].lam_min)
    for k in INTERIOR_K:
        s = rrls_sols[k]
        assert not bool(s.hard_case) and float(s.lam) > float(s.lam_min) * (1 + 1e-6)
    info = scen1[0].info
    hard = np.asarray(info.hard_case)
    assert 0.2 < hard.mean() < 0.95
    assert np.all(np.asarray(info.converged))
    assert not np.any(np.asarray(info.fallback))


@pytest.mark.parametrize("k", HARD_K)
def test_hard_case_limit_is_equality_constrained_qp(data, k):
    """At lambda_min (1 + 1e-12) the QP is (to ~1e-12 lambda_min) the box QP with
    the equality u_1'C'W(Az - b) = 0 and the other directions as penalties."""
    d = data[k]
    sigma, U = _eig(d)
    lam = sigma[-1] * (1 + 1e-12)
    z = np.asarray(lj.rrls_lower_level(*_args(d), lam)[0])
    _, _, R, s = kkt_penalty_form(d, lam, z)
    sig = sigma[sigma > 1e-13 * sigma[-1]]
    dd = 0.5 * (lam - sig)
    A, b, V, W = d["A"], d["b"], d["V"], d["W"]
    P = 2.0 * (V + A.T @ W @ A) + R[:-1].T @ (R[:-1] / dd[:-1, None])
    q = -2.0 * A.T @ W @ b - R[:-1].T @ (s[:-1] / dd[:-1])
    z_eq, _ = helpers.enumerate_box_qp_eq(P, q, d["lo"], d["hi"], R[-1:], s[-1:])
    assert z_eq is not None
    np.testing.assert_allclose(z, z_eq, rtol=0, atol=1e-7)
    assert abs(R[-1] @ z - s[-1]) <= 1e-9 * (1 + abs(s[-1]))


# ---------------------------------------------------------------- literal pseudo-inverse


def _nominal_qp(d):
    """Linearised nominal problem min ||z||_V^2 + ||A z - b||_W^2 on the box, by enumeration."""
    A, b, V, W = d["A"], d["b"], d["V"], d["W"]
    H = 2.0 * (V + A.T @ W @ A)
    g = -2.0 * A.T @ W @ b
    z, f = helpers.enumerate_box_qp(H, g, d["lo"], d["hi"])
    return z, f + b @ W @ b


def _robust_objective(d, z):
    return z @ d["V"] @ z + ref.worst_case(z, d["A"], d["b"], d["C"], d["W"], d["gamma"])


@pytest.mark.parametrize("k", HARD_K)
def test_literal_pinv_is_nominal_not_robust(data, rrls_sols, k):
    """(lambda_min I - C'WC)^+ taken literally drops u_1 and gives back the nominal z."""
    d = data[k]
    sol = rrls_sols[k]
    z_rob = np.asarray(sol.z)
    z_lit, J_lit = (np.asarray(o) for o in lj.rrls_lower_level(*_args(d), float(sol.lam_min), literal_pinv=True))
    z_nom, _ = _nominal_qp(d)
    # a different input sequence (D in 1/day; k = 0 starts next to the reference)
    assert np.max(np.abs(z_lit - z_rob)) > 0.02
    assert np.linalg.norm(z_lit - z_rob) > 0.3 * np.linalg.norm(z_rob)
    assert np.linalg.norm(z_lit - z_nom) <= 1e-3 * np.linalg.norm(z_rob - z_nom)  # nominal-like
    # non-robust: its worst case (exact, trust-region) is worse than the robust z's,
    # and its literal J underestimates the robust value
    wc_lit, wc_rob = _robust_objective(d, z_lit), _robust_objective(d, z_rob)
    assert wc_lit > wc_rob * (1 + 1e-7)
    assert abs(wc_rob - float(sol.value)) <= 1e-7 * wc_rob
    assert float(J_lit) < float(sol.value)
    # the robust z satisfies the hard-case equality u_1'C'W(Az - b) = 0, the literal one does not
    sigma, U = _eig(d)
    q1 = d["W"] @ d["C"] @ U[:, -1]
    r = lambda z: abs(q1 @ (d["A"] @ z - d["b"]))
    assert r(z_rob) <= 1e-9 * np.linalg.norm(q1) * (1 + np.linalg.norm(d["b"]))
    assert r(z_lit) > 1e-3


# ---------------------------------------------------------------- batched solves (vmap)


# one jitted vmap for every controller: the controller is a pytree argument, so
# controllers that differ only in problem data (e.g. dtheta_max) share a compile
_vsolve_jit = jax.jit(jax.vmap(lambda c, x, u, y: c.solve(x, u, y), in_axes=(None, 0, 0, 0)))


def _vsolve(c, batch):
    return _vsolve_jit(c, *batch)


@pytest.fixture(scope="module")
def batch(states):
    """The SAMPLE_K states and reference windows, stacked."""
    xm, U, Y = states
    ks = np.array(SAMPLE_K)
    return jnp.asarray(xm[ks]), jnp.asarray(U[ks]), jnp.asarray(Y[ks])


@pytest.fixture(scope="module")
def ball_batch(ctrl, batch):
    return _vsolve(ctrl, batch)


@pytest.fixture(scope="module")
def ellipsoid_batch(prob, batch):
    return _vsolve(lj.LRMPC(prob, uncertainty="ellipsoid"), batch)


@pytest.fixture(scope="module")
def no_uncertainty_batch(prob, batch):
    """dtheta_max = 0: "ball" has gamma = 0, "ellipsoid" has C = G_theta diag(0) = 0."""
    prob0 = prob.replace(dtheta_max=np.zeros(6))
    return (_vsolve(lj.LRMPC(prob0), batch),  # same compiled code as ball_batch
            _vsolve(lj.LRMPC(prob0, uncertainty="ellipsoid"), batch))


# ---------------------------------------------------------------- C = 0: linearised nominal


@pytest.mark.parametrize("i", range(len(SAMPLE_K)))
def test_no_uncertainty_is_linearised_nominal(prob, states, ball_batch, no_uncertainty_batch, i):
    """dtheta_max = 0 -> LRMPC = the linearised nominal box QP (solved here by enumeration)."""
    k = SAMPLE_K[i]
    xm, U, Y = states
    d = _rrls_data(prob, xm[k], U[k], Y[k])
    z_nom, v_nom = _nominal_qp(d)
    u_nom = U[k] + z_nom
    ball0, ell0 = no_uncertainty_batch
    for sol in (ball0, ell0):
        assert bool(sol.converged[i])
        np.testing.assert_allclose(np.asarray(sol.u[i]), u_nom, rtol=0, atol=1e-9)
        assert abs(float(sol.value[i]) - v_nom) <= 1e-9 * abs(v_nom)
    # with the uncertainty on, the robust input differs from it on hard-case states
    if k in HARD_K:
        assert np.max(np.abs(np.asarray(ball_batch.u[i]) - u_nom)) > 0.02


# ---------------------------------------------------------------- closed loops


def test_nominal_plant_tracks_like_nmpc(prob, ctrl, nmpc, refs1):
    """Nominal plant, no noise: LRMPC tracks like NMPC."""
    # case-1 references are the nominal model's response to u_ref: both are exact
    a = _run(ctrl, prob, refs1.u_ref, refs1.y_ref, prob.theta_nom, 0.0)
    b = _run(nmpc, prob, refs1.u_ref, refs1.y_ref, prob.theta_nom, 0.0)
    assert _mean_abs(a) <= 1e-9 and _mean_abs(b) <= 1e-9
    np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), atol=1e-9)
    # a setpoint change (X 24.95 -> 26): both converge, errors of the same small size
    _, De = lj.equilibrium(prob, 26.0)
    a = _run(ctrl, prob, float(De), 26.0, prob.theta_nom, 0.0)
    b = _run(nmpc, prob, float(De), 26.0, prob.theta_nom, 0.0)
    ea, eb = _mean_abs(a), _mean_abs(b)
    assert ea < 0.06 and eb < 0.06 and abs(ea - eb) < 0.04, (ea, eb)
    assert abs(float(a.error[-1])) < 0.01 and abs(float(b.error[-1])) < 0.01
    assert np.all(np.asarray(a.info.converged))


def test_scenario1_lrmpc_beats_nmpc(scen1):
    """The paper's scenario 1 (theta_real plant, noise 0.1, key 0): LRMPC's mean |X - X_ref| well below NMPC's.

    Measured: LRMPC 0.515, NMPC 0.988."""
    eL, eN = _mean_abs(scen1[0]), _mean_abs(scen1[1])
    print(f"scenario 1 mean |X - X_ref|: LRMPC {eL:.4f}  NMPC {eN:.4f}")
    assert eL < 0.7 * eN, (eL, eN)
    # NMPC's offset is a bias (the plant grows faster than the model)
    assert float(np.mean(np.asarray(scen1[1].error))) > 0.5


def test_constant_setpoint_lrmpc_beats_nmpc(const25):
    """X_ref = 25, u_ref = D_e, theta_real plant, no noise. Measured: LRMPC 0.272, NMPC 0.780."""
    eL, eN = _mean_abs(const25[0]), _mean_abs(const25[1])
    print(f"constant X_ref = 25 mean |X - X_ref|: LRMPC {eL:.4f}  NMPC {eN:.4f}")
    assert eL < 0.5 * eN, (eL, eN)
    assert np.all(np.asarray(const25[0].info.converged))


# ---------------------------------------------------------------- variants, vmap


def test_vmap_over_states_equals_loop(ctrl, batch, ball_batch):
    X, U, Y = batch
    for i in range(X.shape[0]):
        s = ctrl.solve(X[i], U[i], Y[i])
        np.testing.assert_allclose(np.asarray(ball_batch.u[i]), np.asarray(s.u), rtol=0, atol=1e-10)
        assert abs(float(ball_batch.value[i]) - float(s.value)) <= 1e-10 * abs(float(s.value))
        assert bool(ball_batch.hard_case[i]) == bool(s.hard_case)
    assert np.all(np.asarray(ball_batch.converged))


def test_ellipsoid_runs_and_differs(ellipsoid_batch, ball_batch):
    ell = ellipsoid_batch
    u_e, u_b = np.asarray(ell.u), np.asarray(ball_batch.u)
    assert np.all(np.asarray(ell.converged))
    assert np.all((u_e >= 0.0) & (u_e <= 1.6))
    assert np.max(np.abs(u_e - u_b)) > 1e-2
    # the scaled set is smaller than the raw-unit ball: a smaller worst case
    assert np.all(np.asarray(ell.value) < np.asarray(ball_batch.value))


@pytest.mark.parametrize("search,iterations", [("golden", 40), ("grid", 12)])
def test_searches_agree(prob, batch, ball_batch, search, iterations):
    """The default secant search, the paper's golden section and the parallel grid
    find the same lambda* on the closed-loop states (hard and interior cases)."""
    other = _vsolve(lj.LRMPC(prob, search=search, maxiter=iterations), batch)
    np.testing.assert_allclose(np.asarray(other.u), np.asarray(ball_batch.u), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(other.value), np.asarray(ball_batch.value), rtol=1e-9)
    np.testing.assert_array_equal(np.asarray(other.hard_case), np.asarray(ball_batch.hard_case))
    assert np.all(np.asarray(other.converged))
    interior = ~np.asarray(ball_batch.hard_case)
    assert interior.any() and (~interior).any()
    # the secant search needs far fewer J evaluations than the fixed golden section
    if search == "golden":
        assert np.asarray(ball_batch.iterations)[interior].mean() < 0.5 * np.asarray(other.iterations)[interior].mean()


def test_simulate_vmap_over_keys(prob, ctrl, refs1, scen1):
    th = lj.theta_real(prob)
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1)])
    f = jax.vmap(lambda key: lj.simulate(ctrl, prob.x0, refs1.u_ref, refs1.y_ref, steps=STEPS,
                                         theta_plant=th, key=key, noise_std=0.1))
    trs = f(keys)
    assert trs.x.shape == (2, STEPS + 1, 3)
    one = _run(ctrl, prob, refs1.u_ref, refs1.y_ref, th, 0.1, key=1)
    for i, tr in enumerate((scen1[0], one)):
        np.testing.assert_allclose(np.asarray(trs.x[i]), np.asarray(tr.x), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.asarray(trs.u[i]), np.asarray(tr.u), rtol=0, atol=1e-8)
    assert np.max(np.abs(np.asarray(trs.y[0] - trs.y[1]))) > 0.01  # different noise


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize("kwargs", [dict(uncertainty="box"), dict(uncertainty=""), dict(gamma=-1.0),
                                    dict(gamma=float("nan")), dict(search="newton"), dict(maxiter=0)])
def test_bad_options_raise(prob, kwargs):
    with pytest.raises(ValueError):
        lj.LRMPC(prob, **kwargs)
