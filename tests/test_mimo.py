"""Several inputs and outputs: a user-defined 2-input, 2-output model (two coupled tanks).

Independent references: the numpy/scipy SLSQP NMPC and epigraph min-max solvers of
tests/reference_mpc.py (their own RK4, finite differences), jax.jacfwd of the whole
prediction for the sensitivities, and closed forms for the input-rate penalty.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax import horizon

from . import reference_mpc as ref

NP, TS, NSUB = 4, 0.5, 5


def tanks_rhs(x, u, w, theta):
    """h1' = q1 - a1 sqrt(h1) + w, h2' = q2 + a1 sqrt(h1) - a2 sqrt(h2)."""
    a1, a2 = theta[0], theta[1]
    s1, s2 = jnp.sqrt(jnp.maximum(x[0], 0.0)), jnp.sqrt(jnp.maximum(x[1], 0.0))
    return jnp.stack([u[0] - a1 * s1 + w[0], u[1] + a1 * s1 - a2 * s2])


def tanks_np(x, u, theta, w=0.05):
    """The tanks in numpy; x [2] or [2, B] and u [2] or [2, B] (a batch of rollouts: the
    reference's finite-difference rollouts run as one, ``vectorized=True``)."""
    a1, a2 = theta[0], theta[1]
    s1, s2 = np.sqrt(np.maximum(x[0], 0.0)), np.sqrt(np.maximum(x[1], 0.0))
    return np.array([u[0] - a1 * s1 + w, u[1] + a1 * s1 - a2 * s2])


TANKS = lj.Model(rhs=tanks_rhs, output=lambda x: x, nx=2, nw=1, ntheta=2, nu=2, ny=2,
                 state_names=("h1", "h2"), state_lower=(0.0, 0.0), theta_increases_output=(-1, -1),
                 measured_output_index=(0, 1), theta_positive=True, name="tanks")
V = lj.problem.block_weights([0.2, 0.1], NP)
W = lj.problem.block_weights([1.0, 2.0], NP)


def make(R=None, **kw):
    base = dict(model=TANKS, Np=NP, Ts=TS, Td=TS / NSUB, V=V, W=W, u_min=[0.0, 0.0], u_max=[0.6, 0.5],
                theta_nom=np.array([0.4, 0.6]), dtheta_max=np.array([0.08, 0.12]), w=np.array([0.05]),
                x0=np.array([0.8, 0.9]), R=R)
    base.update(kw)
    return lj.make_problem(**base)


def spec(prob, R=None):
    return ref.NMPCSpec(f=tanks_np, Ts=TS, n_sub=NSUB, Np=NP, nu=2, nx=2, u_min=[0.0, 0.0], u_max=[0.6, 0.5],
                        V=np.asarray(prob.V), W=np.asarray(prob.W), R=R, ny=2, output=lambda x: x, vectorized=True)


def cases():
    rng = np.random.default_rng(3)
    out = []
    for _ in range(10):
        x = rng.uniform([0.3, 0.3], [2.0, 1.6])
        y_ref = np.tile(rng.uniform([0.4, 0.4], [1.8, 1.5]), (NP, 1))
        u_ref = np.tile(rng.uniform([0.1, 0.1], [0.5, 0.4]), (NP, 1))
        u_prev = rng.uniform([0.0, 0.0], [0.6, 0.5])
        out.append((x, u_ref, y_ref, u_prev))
    return out


CASES = cases()


@pytest.fixture(scope="module")
def prob():
    return make()


@pytest.fixture(scope="module")
def prob_rate():
    return make(R=np.diag([0.5, 0.3]))


def test_shapes_and_linearize_against_jacfwd(prob):
    x, u_ref, _, _ = CASES[0]
    G_nom, G_th, G_u = lj.linearize(prob, x, u_ref)
    assert G_nom.shape == (NP, 2) and G_th.shape == (2 * NP, 2) and G_u.shape == (2 * NP, 2 * NP)
    f = lambda z, th: lj.predict(prob, jnp.asarray(x), z.reshape(NP, 2), th).reshape(-1)
    Ju = jax.jacfwd(f, argnums=0)(jnp.asarray(u_ref).reshape(-1), prob.theta_nom)
    Jt = jax.jacfwd(f, argnums=1)(jnp.asarray(u_ref).reshape(-1), prob.theta_nom)
    np.testing.assert_allclose(np.asarray(G_u), np.asarray(Ju), rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(np.asarray(G_th), np.asarray(Jt), rtol=1e-10, atol=1e-13)
    X, Y = ref.predict(spec(prob), x, u_ref, np.asarray(prob.theta_nom))
    np.testing.assert_allclose(np.asarray(G_nom), Y, rtol=1e-12)


def test_rate_penalty_closed_form(prob_rate):
    """horizon.input_cost against the sum of the stage moves written out."""
    rng = np.random.default_rng(0)
    z, z_ref, u_prev = rng.normal(size=2 * NP), rng.normal(size=2 * NP), rng.normal(size=2)
    val, g, H = horizon.input_cost(prob_rate, jnp.asarray(z), jnp.asarray(z_ref), jnp.asarray(u_prev))
    U = np.vstack([u_prev, z.reshape(NP, 2)])
    Rm = np.diag([0.5, 0.3])
    expect = (z - z_ref) @ np.asarray(V) @ (z - z_ref) + sum(d @ Rm @ d for d in np.diff(U, axis=0))
    np.testing.assert_allclose(float(val), expect, rtol=1e-13)
    fd = np.array([(horizon.input_cost(prob_rate, jnp.asarray(z + h), jnp.asarray(z_ref), jnp.asarray(u_prev))[0]
                    - horizon.input_cost(prob_rate, jnp.asarray(z - h), jnp.asarray(z_ref), jnp.asarray(u_prev))[0])
                   / 2e-6 for h in 1e-6 * np.eye(2 * NP)])
    np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(np.asarray(H), np.asarray(H).T)


@pytest.mark.parametrize("rate", [False, True])
@pytest.mark.parametrize("k", range(len(CASES)))
def test_nmpc_matches_slsqp(prob, prob_rate, rate, k):
    p = prob_rate if rate else prob
    x, u_ref, y_ref, u_prev = CASES[k]
    sol = lj.NMPC(p).solve(x, u_ref, y_ref, u_prev=u_prev)
    r = ref.solve_nmpc(spec(p, R=[0.5, 0.3] if rate else None), x, np.asarray(p.theta_nom), u_ref, y_ref, u_prev)
    assert bool(sol.converged) and sol.u.shape == (NP, 2)
    np.testing.assert_allclose(np.asarray(sol.u), r.u, atol=1e-6)
    assert abs(float(sol.value) - r.cost) <= 1e-9 * max(1.0, abs(r.cost))


@pytest.mark.parametrize("k", range(0, len(CASES), 2))
def test_rnmpc_matches_epigraph_reference(prob_rate, k):
    x, u_ref, y_ref, u_prev = CASES[k]
    ctrl = lj.RNMPC(prob_rate, scenarios="vertices")
    sol = ctrl.solve(x, u_ref, y_ref, u_prev=u_prev)
    r = ref.solve_minmax(spec(prob_rate, R=[0.5, 0.3]), x, np.asarray(ctrl.scenarios), u_ref, y_ref, u_prev)
    assert bool(sol.converged)
    np.testing.assert_allclose(np.asarray(sol.u), r.u, atol=1e-6)
    assert abs(float(sol.value) - r.cost) <= 1e-9 * max(1.0, abs(r.cost))


def test_lrmpc_without_uncertainty_is_the_linearised_nominal_qp(prob_rate):
    """gamma = 0: the LRMPC input is the minimiser of the linearised nominal cost (with the rate
    term) over the input box, solved here by scipy's bounded least squares."""
    from scipy.optimize import lsq_linear

    for x, u_ref, y_ref, u_prev in CASES[:4]:
        sol = lj.LRMPC(prob_rate, gamma=0.0).solve(x, u_ref, y_ref, u_prev=u_prev)
        G_nom, _, G_u = (np.asarray(a) for a in lj.linearize(prob_rate, x, u_ref))
        D, Rb = (np.asarray(a) for a in horizon.rate_matrices(prob_rate))
        z_ref = u_ref.reshape(-1)
        c = np.concatenate([u_prev, np.zeros(2 * NP - 2)])
        Ls = [np.linalg.cholesky(m) for m in (np.asarray(V), np.asarray(W), Rb)]
        A = np.vstack([Ls[0].T, Ls[1].T @ G_u, Ls[2].T @ D])
        b = np.concatenate([np.zeros(2 * NP), Ls[1].T @ (y_ref - G_nom).reshape(-1), Ls[2].T @ (c - D @ z_ref)])
        lo, hi = np.tile([0.0, 0.0], NP) - z_ref, np.tile([0.6, 0.5], NP) - z_ref
        zs = lsq_linear(A, b, bounds=(lo, hi), tol=1e-14, method="bvls").x
        np.testing.assert_allclose(np.asarray(sol.u).reshape(-1), z_ref + zs, atol=1e-8)


def test_lrmpc_robust_differs_and_stays_in_bounds(prob_rate):
    x, u_ref, y_ref, u_prev = CASES[1]
    rob = lj.LRMPC(prob_rate).solve(x, u_ref, y_ref, u_prev=u_prev)
    nom = lj.LRMPC(prob_rate, gamma=0.0).solve(x, u_ref, y_ref, u_prev=u_prev)
    assert bool(rob.converged) and rob.u.shape == (NP, 2)
    assert float(rob.value) > float(nom.value)
    u = np.asarray(rob.u)
    assert np.all(u >= -1e-12) and np.all(u <= np.array([0.6, 0.5]) + 1e-12)


@pytest.mark.parametrize("make_ctrl", [lj.NMPC, lj.RNMPC, lj.LRMPC])
def test_closed_loop_monte_carlo_and_tuning(prob_rate, make_ctrl):
    ctrl = make_ctrl(prob_rate)
    y_ref = np.array([1.0, 1.1])  # reachable: q1 ~ 0.35, q2 ~ 0.23 at the nominal steady state
    # 5 samples, as the single run compared with the batch below: one closed-loop program for both
    tr = lj.simulate(ctrl, prob_rate.x0, np.array([0.35, 0.23]), y_ref, steps=5, noise_std=0.01,
                     theta_plant=np.array([0.44, 0.66]))
    assert tr.u.shape == (5, 2) and tr.y.shape == (5, 2) and tr.error.shape == (5, 2)
    assert bool(np.all(np.asarray(tr.info.converged)))
    assert np.all((np.asarray(tr.u) >= 0) & (np.asarray(tr.u) <= np.array([0.6, 0.5]) + 1e-12))
    # the loop moves the levels toward the reference
    assert np.all(np.abs(np.asarray(tr.error[-1])) < np.abs(np.asarray(prob_rate.x0) - y_ref))
    mc = lj.monte_carlo(ctrl, jax.random.PRNGKey(0), n_runs=3, u_ref=np.array([0.35, 0.23]), y_ref=y_ref, steps=5)
    assert mc.u.shape == (3, 5, 2) and mc.mean_error.shape == (3, 2)
    one = lj.simulate(ctrl, prob_rate.x0, np.array([0.35, 0.23]), y_ref, steps=5, theta_plant=mc.theta[1],
                      key=lj.montecarlo.noise_keys(jax.random.PRNGKey(0), 3)[1])
    np.testing.assert_allclose(np.asarray(mc.u[1]), np.asarray(one.u), rtol=1e-10, atol=1e-12)
    if isinstance(ctrl, lj.LRMPC):  # the paper's method; NMPC's closed-loop gradients are tested on the Droop
        res = lj.tune(ctrl, jax.random.PRNGKey(1), n_train=2, n_test=2, steps=4, iterations=2, progress=False,
                      references=(np.tile([0.35, 0.23], (4 + NP, 1)), np.tile(y_ref, (4 + NP, 1))))
        assert np.isfinite(res.test_after) and res.V.shape == (2 * NP, 2 * NP)


BAD = [
    ("V", dict(V=np.eye(NP)), "shape"),
    ("W", dict(W=np.eye(NP)), "shape"),
    ("u_min", dict(u_min=[0.0, 0.0, 0.0]), "shape"),
    ("u_min", dict(u_min=[0.0, 0.7]), "<"),
    ("R", dict(R=np.array([[1.0, 0.0], [0.0, -1.0]])), "semidefinite"),
    ("R", dict(R=np.eye(3)), "shape"),
    ("x_min", dict(x_min=[0.0, 2.0], x_max=[1.0, 1.0]), "<="),
    ("x_min", dict(x_min=[np.nan, 0.0]), "NaN"),
    ("x_soft", dict(x_max=[3.0, 3.0], x_soft=[-1.0, 0.0]), ">= 0"),
    ("y_max", dict(y_max=[1.0]), "shape"),
]


@pytest.mark.parametrize("name, kw, detail", BAD, ids=[f"{b[0]}-{i}" for i, b in enumerate(BAD)])
def test_bad_problem_input_names_the_argument(name, kw, detail):
    with pytest.raises(ValueError, match=f"`{name}`.*{detail}"):
        make(**kw)


def test_bad_solve_input_names_the_argument(prob_rate):
    ctrl = lj.NMPC(prob_rate)
    x, u_ref, y_ref, u_prev = CASES[0]
    for name, args in (("u_ref", (x, u_ref[:, 0], y_ref)), ("y_ref", (x, u_ref, y_ref[:, :1])),
                       ("x", (x[:1], u_ref, y_ref))):
        with pytest.raises(ValueError, match=f"`{name}`"):
            ctrl.solve(*args)
    with pytest.raises(ValueError, match="`u_prev`"):
        ctrl.solve(x, u_ref, y_ref, u_prev=np.zeros(3))
    with pytest.raises(ValueError, match="`measured_output_index`"):
        lj.Model(rhs=tanks_rhs, output=lambda x: x, nx=2, nw=1, ntheta=2, nu=2, ny=2, measured_output_index=(0,))
    with pytest.raises(ValueError, match="`nu`"):
        lj.Model(rhs=tanks_rhs, output=lambda x: x, nx=2, nw=1, ntheta=2, nu=0)


# ---------------------------------------------------------------- state and output constraints

XMAX = np.array([1.15, 1.25])


def make_constrained(kind):
    if kind == "hard-x":
        return make(R=np.diag([0.5, 0.3]), x_max=XMAX, x_min=[0.2, 0.2])
    if kind == "soft-x":
        return make(R=np.diag([0.5, 0.3]), x_max=XMAX, x_soft=[50.0, 50.0])
    return make(R=np.diag([0.5, 0.3]), y_max=XMAX)


def spec_constrained(prob, kind):
    base = dict(f=tanks_np, Ts=TS, n_sub=NSUB, Np=NP, nu=2, nx=2, u_min=[0.0, 0.0], u_max=[0.6, 0.5],
                V=np.asarray(prob.V), W=np.asarray(prob.W), R=[0.5, 0.3], ny=2, output=lambda x: x, vectorized=True)
    if kind == "hard-x":
        return ref.NMPCSpec(**base, x_max=XMAX, x_min=[0.2, 0.2])
    if kind == "soft-x":
        return ref.NMPCSpec(**base, x_soft_max=XMAX, soft_penalty=[50.0, 50.0])
    return ref.NMPCSpec(**base, y_max=XMAX)


CON_CASES = [(np.array([0.9, 1.0]), np.tile([0.35, 0.23], (NP, 1)), np.tile(yr, (NP, 1)), np.array([0.3, 0.2]))
             for yr in ([1.5, 1.6], [1.3, 1.0], [0.9, 1.4], [1.0, 1.0], [2.0, 2.0], [1.2, 0.6], [0.5, 1.3])]


@pytest.mark.parametrize("kind", ["hard-x", "soft-x", "hard-y"])
@pytest.mark.parametrize("k", range(len(CON_CASES)))
def test_constrained_nmpc_matches_slsqp(kind, k):
    prob = make_constrained(kind)
    x, u_ref, y_ref, u_prev = CON_CASES[k]
    sol = lj.NMPC(prob).solve(x, u_ref, y_ref, u_prev=u_prev)
    r = ref.solve_nmpc(spec_constrained(prob, kind), x, np.asarray(prob.theta_nom), u_ref, y_ref, u_prev)
    assert bool(sol.converged), int(sol.status)
    np.testing.assert_allclose(np.asarray(sol.u), r.u, atol=1e-6)
    assert abs(float(sol.value) - r.cost) <= 1e-9 * max(1.0, abs(r.cost))
    X, _ = ref.predict(spec_constrained(prob, kind), x, np.asarray(sol.u), np.asarray(prob.theta_nom))
    if kind != "soft-x":
        assert np.all(X <= XMAX + 1e-9)


def test_constraints_are_active_in_the_cases():
    prob = make_constrained("hard-x")
    free = make(R=np.diag([0.5, 0.3]))
    active = 0
    for x, u_ref, y_ref, u_prev in CON_CASES:
        u = lj.NMPC(free).solve(x, u_ref, y_ref, u_prev=u_prev).u
        X, _ = ref.predict(spec_constrained(prob, "hard-x"), x, np.asarray(u), np.asarray(prob.theta_nom))
        active += bool(np.any(X > XMAX + 1e-6))
    assert active >= 2


def test_soft_equals_hard_when_penalty_is_large():
    hard, soft = make_constrained("hard-x"), make(R=np.diag([0.5, 0.3]), x_max=XMAX, x_min=[0.2, 0.2],
                                                   x_soft=[1e4, 1e4])
    for x, u_ref, y_ref, u_prev in CON_CASES[:3]:
        a = lj.NMPC(hard).solve(x, u_ref, y_ref, u_prev=u_prev)
        b = lj.NMPC(soft).solve(x, u_ref, y_ref, u_prev=u_prev)
        np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), atol=1e-7)


@pytest.mark.parametrize("R", [None, np.diag([0.5, 0.3])])
def test_infeasible_hard_constraints_are_reported_not_nan(R):
    """h1 <= 0.3 from h1 = 0.9 cannot be met within one sample with q1 >= 0: INFEASIBLE,
    a finite input inside the box, never NaN, and the least-violating first move."""
    prob = make(x_max=[0.3, 5.0], R=R)
    sol = lj.NMPC(prob).solve(np.array([0.9, 1.0]), np.tile([0.35, 0.23], (NP, 1)), np.tile([1.0, 1.0], (NP, 1)),
                              u_prev=np.array([0.35, 0.23]))
    assert int(sol.status) == lj.RESULTS.INFEASIBLE and not bool(sol.converged)
    u = np.asarray(sol.u)
    assert np.all(np.isfinite(u)) and np.all(u >= 0) and np.all(u <= np.array([0.6, 0.5]) + 1e-12)
    # the least-violating input empties tank 1 as fast as possible: q1 = 0 on the first move
    assert u[0, 0] <= 1e-6


def _shared_slack_minmax(prob, thetas, x, u_ref, y_ref, u_prev, rho, z0):
    """min_{U, t, eps} t + rho sum(eps)  s.t.  t >= Pi_i(U), eps_j >= x_{j,i}(U) - x_max (every
    scenario i), eps >= 0, the input box: SLSQP with central-difference gradients on the
    reference predictor (the RNMPC's robust soft constraint: one slack per row and stage)."""
    from scipy.optimize import minimize

    sp = spec(prob, R=[0.5, 0.3])
    n, ne = 2 * NP, 2 * NP

    def pis(z):
        return np.array([ref.nmpc_cost(sp, x, z.reshape(NP, 2), th, u_ref, y_ref, u_prev) for th in thetas])

    def xs(z):
        return np.concatenate([ref.predict(sp, x, z.reshape(NP, 2), th)[0].reshape(-1) for th in thetas])

    def jac(f, z, h=1e-6):
        return np.stack([(f(z + h * e) - f(z - h * e)) / (2 * h) for e in np.eye(z.size)], axis=1)

    xmax = np.tile(T_XMAX(), NP * len(thetas))

    def cons(v):
        z, t, e = v[:n], v[n], v[n + 1:]
        return np.concatenate([t - pis(z), np.tile(e, len(thetas)) - (xs(z) - xmax)])

    def cons_jac(v):
        z = v[:n]
        Jp, Jx = jac(pis, z), jac(xs, z)
        top = np.hstack([-Jp, np.ones((len(thetas), 1)), np.zeros((len(thetas), ne))])
        bot = np.hstack([-Jx, np.zeros((Jx.shape[0], 1)), np.tile(np.eye(ne), (len(thetas), 1))])
        return np.vstack([top, bot])

    v0 = np.concatenate([z0, [pis(z0).max()], np.maximum(0, (xs(z0) - xmax).reshape(len(thetas), -1).max(0))])
    bounds = list(zip(np.tile([0.0, 0.0], NP), np.tile([0.6, 0.5], NP))) + [(None, None)] + [(0, None)] * ne
    r = minimize(lambda v: v[n] + rho * v[n + 1:].sum(), v0, jac=lambda v: np.r_[np.zeros(n), 1.0, np.full(ne, rho)],
                 method="SLSQP", bounds=bounds, constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                 options=dict(ftol=1e-15, maxiter=500))
    return r.x[:n].reshape(NP, 2), r.fun


def T_XMAX():
    return XMAX


@pytest.mark.parametrize("kind", ["hard-x", "soft-x"])
@pytest.mark.parametrize("k", [0, 1, 4])
def test_constrained_rnmpc_matches_epigraph_reference(kind, k):
    """Robust constraint satisfaction: the min-max input meets the constraints of every scenario
    (hard: against the epigraph SLSQP reference; soft: against SLSQP on the shared-slack form)."""
    prob = make_constrained(kind)
    x, u_ref, y_ref, u_prev = CON_CASES[k]
    ctrl = lj.RNMPC(prob, scenarios="vertices")
    sol = ctrl.solve(x, u_ref, y_ref, u_prev=u_prev)
    assert bool(sol.converged), int(sol.status)
    if kind == "hard-x":
        r = ref.solve_minmax(spec_constrained(prob, kind), x, np.asarray(ctrl.scenarios), u_ref, y_ref, u_prev)
        u_ref_sol, cost = r.u, r.cost
    else:
        # two starts: the reference inputs and the controller's solution
        runs = [_shared_slack_minmax(prob, np.asarray(ctrl.scenarios), x, u_ref, y_ref, u_prev, 50.0, z0)
                for z0 in (np.asarray(u_ref).reshape(-1), np.asarray(sol.u).reshape(-1))]
        sp, th = spec(prob, R=[0.5, 0.3]), np.asarray(ctrl.scenarios)

        def shared_slack_objective(u):
            Xs = np.stack([ref.predict(sp, x, u, t)[0] for t in th])
            return max(ref.nmpc_cost(sp, x, u, t, u_ref, y_ref, u_prev) for t in th) \
                + 50.0 * np.maximum(Xs - XMAX, 0.0).max(axis=0).sum()

        # keep the better run by the exact shared-slack objective at its inputs, not by SLSQP's own
        # value: that can sit ~1e-9 below it (the constraints are met to SLSQP's feasibility
        # tolerance only), enough to prefer a point 2e-6 off the optimum (seen with one OpenBLAS
        # thread, whose rounding moves SLSQP's iterates)
        cost, u_ref_sol = min(((shared_slack_objective(u), u) for u, _ in runs), key=lambda t: t[0])
    np.testing.assert_allclose(np.asarray(sol.u), u_ref_sol, atol=1e-6)
    assert abs(float(sol.value) - cost) <= 1e-9 * max(1.0, abs(cost))
    if kind == "hard-x":
        for th in np.asarray(ctrl.scenarios):
            X, _ = ref.predict(spec_constrained(prob, kind), x, np.asarray(sol.u), th)
            assert np.all(X <= XMAX + 1e-9)


# ---------------------------------------------------------------- input-rate bounds

DU = np.array([0.05, 0.04])


def _slsqp_rate_bounded(prob, x, u_ref, y_ref, u_prev):
    """min_U J(U) s.t. |u_j - u_{j-1}| <= DU (u_{-1} = u_prev) and the box: SLSQP, central-difference
    cost gradient on the reference predictor, the rate rows as exact linear constraints."""
    from scipy.optimize import minimize

    sp = spec(prob, R=[0.5, 0.3])
    n = 2 * NP
    D = np.eye(n) - np.eye(n, k=-2)
    c = np.concatenate([u_prev, np.zeros(n - 2)])
    du = np.tile(DU, NP)

    def J(z):
        return ref.nmpc_cost(sp, x, z.reshape(NP, 2), np.asarray(prob.theta_nom), u_ref, y_ref, u_prev)

    def dJ(z, h=1e-6):
        return np.array([(J(z + h * e) - J(z - h * e)) / (2 * h) for e in np.eye(n)])

    cons = [{"type": "ineq", "fun": lambda z: du - (D @ z - c), "jac": lambda z: -D},
            {"type": "ineq", "fun": lambda z: du + (D @ z - c), "jac": lambda z: D}]
    z0 = np.tile(u_prev, NP)
    r = minimize(J, z0, jac=dJ, method="SLSQP", bounds=list(zip(np.tile([0.0, 0.0], NP), np.tile([0.6, 0.5], NP))),
                 constraints=cons, options=dict(ftol=1e-15, maxiter=500))
    return r.x.reshape(NP, 2), J(r.x)


@pytest.mark.parametrize("k", [0, 2, 4])
def test_rate_bounds_nmpc_matches_slsqp(k):
    prob = make(R=np.diag([0.5, 0.3]), du_min=-DU, du_max=DU)
    x, u_ref, y_ref, u_prev = CASES[k]
    sol = lj.NMPC(prob).solve(x, u_ref, y_ref, u_prev=u_prev)
    U, cost = _slsqp_rate_bounded(prob, x, u_ref, y_ref, u_prev)
    assert bool(sol.converged), int(sol.status)
    np.testing.assert_allclose(np.asarray(sol.u), U, atol=1e-6)
    assert abs(float(sol.value) - cost) <= 1e-9 * max(1.0, cost)
    moves = np.diff(np.vstack([u_prev, np.asarray(sol.u)]), axis=0)
    assert np.all(np.abs(moves) <= DU + 1e-10)
    free = lj.NMPC(make(R=np.diag([0.5, 0.3]))).solve(x, u_ref, y_ref, u_prev=u_prev)
    assert np.any(np.abs(np.diff(np.vstack([u_prev, np.asarray(free.u)]), axis=0)) > DU + 1e-6)  # active


@pytest.mark.parametrize("make_ctrl", [lambda p: lj.RNMPC(p, scenarios="vertices"), lj.LRMPC])
def test_rate_bounds_hold_for_rnmpc_and_lrmpc(make_ctrl):
    prob = make(R=np.diag([0.5, 0.3]), du_min=-DU, du_max=DU, x_max=[3.0, 3.0])
    x, u_ref, y_ref, u_prev = CASES[0]
    sol = make_ctrl(prob).solve(x, u_ref, y_ref, u_prev=u_prev)
    assert bool(sol.converged), int(sol.status)
    moves = np.diff(np.vstack([u_prev, np.asarray(sol.u)]), axis=0)
    assert np.all(np.abs(moves) <= DU + 1e-10)


def test_lrmpc_rate_bounds_zero_radius_is_the_nominal_qp():
    from scipy.optimize import minimize

    prob = make(R=np.diag([0.5, 0.3]), du_min=-DU, du_max=DU)
    x, u_ref, y_ref, u_prev = CASES[2]
    sol = lj.LRMPC(prob, gamma=0.0).solve(x, u_ref, y_ref, u_prev=u_prev)
    G_nom, _, G_u = (np.asarray(a) for a in lj.linearize(prob, x, u_ref))
    D, Rb = (np.asarray(a) for a in horizon.rate_matrices(prob))
    z_ref = u_ref.reshape(-1)
    c = np.concatenate([u_prev, np.zeros(2 * NP - 2)])

    def F(z):
        r = G_u @ z - (y_ref - G_nom).reshape(-1)
        d = D @ (z_ref + z) - c
        return z @ np.asarray(V) @ z + r @ np.asarray(W) @ r + d @ Rb @ d

    du = np.tile(DU, NP)
    cons = [{"type": "ineq", "fun": lambda z: du - (D @ (z_ref + z) - c)},
            {"type": "ineq", "fun": lambda z: du + (D @ (z_ref + z) - c)}]
    bounds = list(zip(np.tile([0.0, 0.0], NP) - z_ref, np.tile([0.6, 0.5], NP) - z_ref))
    r = minimize(F, np.zeros(2 * NP), method="SLSQP", bounds=bounds, constraints=cons,
                 options=dict(ftol=1e-15, maxiter=500))
    np.testing.assert_allclose(np.asarray(sol.u).reshape(-1) - z_ref, r.x, atol=1e-6)


def test_bad_rate_bounds_name_the_argument():
    for kw, name in ((dict(du_min=[0.1, 0.1], du_max=[0.0, 0.0]), "du_min"), (dict(du_max=[np.nan, 1.0]), "du_max"),
                     (dict(du_max=[1.0, 1.0, 1.0]), "du_max")):
        with pytest.raises(ValueError, match=f"`{name}`"):
            make(**kw)
