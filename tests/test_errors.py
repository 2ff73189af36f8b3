"""Bad input at the public boundary raises ValueError naming the argument.

Covers paper_problem, make_problem, Problem.replace, linearize, equilibrium,
NMPC.solve, simulate and solve_box_qp: wrong shapes, NaN/inf, u_min >= u_max,
Np < 1, Ts not a multiple of Td, non-physical states (Q <= 0, negative X or S).
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj

NAN, INF = float("nan"), float("inf")
X_OK = np.array([24.95, 4.0, 0.05])
BAD_STATES = {
    "shape": (np.array([24.95, 4.0]), "3 state entries|shape"),
    "nan": (np.array([24.95, NAN, 0.05]), "finite"),
    "inf": (np.array([INF, 4.0, 0.05]), "finite"),
    "Q_zero": (np.array([24.95, 0.0, 0.05]), "non-physical.*Q"),
    "Q_negative": (np.array([24.95, -1.0, 0.05]), "non-physical.*Q"),
    "X_negative": (np.array([-1.0, 4.0, 0.05]), "non-physical.*X"),
    "S_negative": (np.array([24.95, 4.0, -0.01]), "non-physical.*S"),
}


@pytest.fixture(scope="module")
def ctrl(prob):
    return lj.NMPC(prob)


def _raises(fn, name, detail=""):
    """ValueError whose message names `name` (in backticks) and matches ``detail``."""
    pattern = f"`{name}`" + (f".*({detail})" if detail else "")
    with pytest.raises(ValueError, match=pattern):
        fn()


# ---------------------------------------------------------------- problem construction

PAPER_BAD = [
    ("Np", dict(Np=0), ">= 1"),
    ("Np", dict(Np=-3), ">= 1"),
    ("Np", dict(Np=2.5), "integer"),
    ("Np", dict(Np=True), "integer"),
    ("Ts", dict(Td=1.0 / 7000.0), "multiple of `Td`"),
    ("Ts", dict(Ts=1.0 / 101.0), "multiple of `Td`"),
    ("Ts", dict(Ts=-1.0 / 144.0), "positive"),
    ("Ts", dict(Ts=NAN), "positive"),
    ("Td", dict(Td=0.0), "positive"),
    ("Td", dict(Td=INF), "positive"),
    ("u_min", dict(u_min=2.0), "<"),
    ("u_min", dict(u_min=1.6), "<"),  # u_min == u_max
    ("u_min", dict(u_min=NAN), "finite"),
    ("u_max", dict(u_max=INF), "finite"),
    ("u_min", dict(u_min=np.zeros(5)), "shape"),
    ("V", dict(V=np.eye(4)), "shape"),
    ("V", dict(V=-np.eye(5)), "semidefinite"),
    ("V", dict(V=np.triu(np.ones((5, 5)))), "symmetric"),
    ("W", dict(W=np.zeros((5, 5))), "positive definite"),
    ("W", dict(W=np.full((5, 5), NAN)), "finite"),
    ("theta_nom", dict(theta_nom=np.ones(5)), "shape"),
    ("theta_nom", dict(theta_nom=np.array([9.3, NAN, 2.0, 1.8, 150.0, 2000.0])), "finite"),
    ("dtheta_max", dict(dtheta_max=-np.ones(6)), ">= 0"),
    ("dtheta_max", dict(dtheta_max=np.full(6, INF)), "finite"),
    ("w", dict(w=np.array([100.0, INF])), "finite"),
    ("w", dict(w=np.array([100.0, 547.7, 1.0])), "shape"),
] + [("x0", dict(x0=x), detail) for x, detail in BAD_STATES.values()]


@pytest.mark.parametrize("name, kwargs, detail", PAPER_BAD, ids=[f"{p[0]}-{i}" for i, p in enumerate(PAPER_BAD)])
def test_paper_problem_rejects(name, kwargs, detail):
    _raises(lambda: lj.paper_problem(**kwargs), name, detail)


def test_paper_problem_rejects_unknown_field():
    with pytest.raises(ValueError, match="unknown field.*horizon"):
        lj.paper_problem(horizon=5)


def _make_kwargs(prob):
    return dict(model=prob.model, Np=prob.Np, Ts=prob.Ts, Td=prob.Td, V=prob.V, W=prob.W, u_min=prob.u_min,
                u_max=prob.u_max, theta_nom=prob.theta_nom, dtheta_max=prob.dtheta_max, w=prob.w, x0=prob.x0)


MAKE_BAD = [
    ("model", dict(model="droop"), "Model"),
    ("Np", dict(Np=0), ">= 1"),
    ("Ts", dict(Td=1.0 / 7001.0), "multiple"),
    ("u_min", dict(u_min=1.7), "<"),
    ("V", dict(V=np.eye(6)), "shape"),
    ("theta_nom", dict(theta_nom=np.full(6, NAN)), "finite"),
    ("x0", dict(x0=np.array([24.95, 0.0, 0.05])), "non-physical"),
    ("x0", dict(x0=np.array([24.95, 4.0, -1e-9])), "non-physical"),
]


@pytest.mark.parametrize("name, kwargs, detail", MAKE_BAD, ids=[f"{p[0]}-{i}" for i, p in enumerate(MAKE_BAD)])
def test_make_problem_rejects(prob, name, kwargs, detail):
    _raises(lambda: lj.make_problem(**{**_make_kwargs(prob), **kwargs}), name, detail)


REPLACE_BAD = [
    ("Np", dict(Np=0), ">= 1"),
    ("Np", dict(Np=1.5), "integer"),
    ("Np", dict(Np=True), "integer"),
    ("Ts", dict(Ts=1.0 / 7000.0 * 3.5), "multiple"),
    ("u_min", dict(u_max=-1.0), "<"),
    ("u_min", dict(u_min=1.6), "<"),
    ("V", dict(Np=3, V=np.eye(5)), "shape"),
    ("W", dict(W=np.eye(5) * NAN), "finite"),
    ("w", dict(w=np.array([NAN, 547.7])), "finite"),
    ("x0", dict(x0=np.array([-25.0, 4.0, 0.05])), "non-physical"),
]


@pytest.mark.parametrize("name, kwargs, detail", REPLACE_BAD, ids=[f"{p[0]}-{i}" for i, p in enumerate(REPLACE_BAD)])
def test_problem_replace_rejects(prob, name, kwargs, detail):
    _raises(lambda: prob.replace(**kwargs), name, detail)


def test_replace_valid_change_still_works(prob):
    p3 = prob.replace(Np=3)
    assert p3.Np == 3 and p3.V.shape == (3, 3) and p3.W.shape == (3, 3)


# ---------------------------------------------------------------- linearize


@pytest.mark.parametrize("case", list(BAD_STATES))
def test_linearize_rejects_bad_state(prob, case):
    x, detail = BAD_STATES[case]
    _raises(lambda: lj.linearize(prob, x, np.full(5, 0.7)), "x", detail)


LIN_BAD = [
    ("u_ref", dict(u_ref=np.full(4, 0.7)), "shape"),
    ("u_ref", dict(u_ref=np.full((5, 1), 0.7)), "shape"),
    ("u_ref", dict(u_ref=np.array([0.7, 0.7, NAN, 0.7, 0.7])), "finite"),
    ("u_ref", dict(u_ref=np.array([0.7, INF, 0.7, 0.7, 0.7])), "finite"),
    ("w", dict(w=np.array([100.0])), "shape"),
    ("w", dict(w=np.array([100.0, NAN])), "finite"),
]


@pytest.mark.parametrize("name, kwargs, detail", LIN_BAD, ids=[f"{p[0]}-{i}" for i, p in enumerate(LIN_BAD)])
def test_linearize_rejects(prob, name, kwargs, detail):
    args = {"u_ref": np.full(5, 0.7), "w": None, **kwargs}
    _raises(lambda: lj.linearize(prob, X_OK, args["u_ref"], args["w"]), name, detail)


# ---------------------------------------------------------------- equilibrium

EQ_BAD = [
    ("X_e", dict(X_e=0.0), "> 0"),
    ("X_e", dict(X_e=-5.0), "> 0"),
    ("X_e", dict(X_e=NAN), "finite"),
    ("X_e", dict(X_e=INF), "finite"),
    ("X_e", dict(X_e=np.array([20.0, 25.0])), "shape"),
    ("X_e", dict(X_e=60.0), "no feasible equilibrium"),
    ("w", dict(w=np.array([100.0, NAN])), "finite"),
    ("w", dict(w=np.array([100.0])), "shape"),
    ("theta", dict(theta=np.ones(5)), "shape"),
    ("theta", dict(theta=np.array([9.3, 0.105, INF, 1.8, 150.0, 2000.0])), "finite"),
]


@pytest.mark.parametrize("name, kwargs, detail", EQ_BAD, ids=[f"{p[0]}-{i}" for i, p in enumerate(EQ_BAD)])
def test_equilibrium_rejects(prob, name, kwargs, detail):
    args = {"X_e": 25.0, "w": None, "theta": None, **kwargs}
    _raises(lambda: lj.equilibrium(prob, args["X_e"], w=args["w"], theta=args["theta"]), name, detail)


def test_equilibrium_rejects_other_models():
    linear = lj.Model(rhs=lambda x, u, w, th: -x + u, output=lambda x: x[0], nx=1, nw=1, ntheta=1, name="lin1")
    p = lj.make_problem(model=linear, Np=2, Ts=0.1, Td=0.05, V=np.eye(2), W=np.eye(2), u_min=-1.0, u_max=1.0,
                        theta_nom=np.ones(1), dtheta_max=np.zeros(1), w=np.zeros(1), x0=np.zeros(1))
    with pytest.raises(ValueError, match="Droop"):
        lj.equilibrium(p, 1.0)


# ---------------------------------------------------------------- simulate


@pytest.mark.parametrize("case", list(BAD_STATES))
def test_simulate_rejects_bad_initial_state(ctrl, case):
    x, detail = BAD_STATES[case]
    _raises(lambda: lj.simulate(ctrl, x, 0.71, 25.0, steps=3), "x0", detail)


SIM_BAD = [
    ("steps", dict(steps=0), ">= 1"),
    ("steps", dict(steps=2.5), "integer"),
    ("u_ref", dict(u_ref=np.full(7, 0.7)), "shape"),  # needs steps + Np = 8
    ("u_ref", dict(u_ref=NAN), "finite"),
    ("y_ref", dict(y_ref=np.full(8, INF)), "finite"),
    ("y_ref", dict(y_ref=np.full((8, 1), 25.0)), "shape"),
    ("theta_plant", dict(theta_plant=np.ones(5)), "shape"),
    ("theta_plant", dict(theta_plant=np.array([9.3, 0.105, 2.0, NAN, 150.0, 2000.0])), "finite"),
    ("noise_std", dict(noise_std=-0.1), ">= 0"),
    ("noise_std", dict(noise_std=NAN), ">= 0"),
    ("light", dict(light=547.7), "function"),
    ("fallback", dict(fallback="always"), "nonfinite"),
]


@pytest.mark.parametrize("name, kwargs, detail", SIM_BAD, ids=[f"{p[0]}-{i}" for i, p in enumerate(SIM_BAD)])
def test_simulate_rejects(ctrl, name, kwargs, detail):
    args = {"u_ref": 0.71, "y_ref": 25.0, "steps": 3, **kwargs}
    u_ref, y_ref, steps = args.pop("u_ref"), args.pop("y_ref"), args.pop("steps")
    _raises(lambda: lj.simulate(ctrl, X_OK, u_ref, y_ref, steps=steps, **args), name, detail)


# ---------------------------------------------------------------- solve_box_qp

P_OK, Q_OK, LO_OK, HI_OK = np.eye(3), np.ones(3), -np.ones(3), np.ones(3)
QP_BAD = [
    ("P", dict(P=np.ones((3, 2))), "square"),
    ("P", dict(P=np.ones(3)), "dimension"),
    ("P", dict(P=np.triu(np.ones((3, 3)))), "symmetric"),
    ("P", dict(P=np.diag([1.0, 0.0, 1.0])), "positive definite"),
    ("P", dict(P=np.diag([1.0, NAN, 1.0])), "finite"),
    ("q", dict(q=np.ones(2)), "shape"),
    ("q", dict(q=np.array([1.0, INF, 0.0])), "finite"),
    ("lo", dict(lo=np.array([-1.0, 2.0, -1.0])), "<="),  # lo > hi
    ("lo", dict(lo=np.array([-1.0, NAN, -1.0])), "NaN"),
    ("lo", dict(lo=-np.ones(4)), "shape"),
    ("hi", dict(hi=np.ones((3, 1))), "shape"),
    ("R", dict(R=np.ones((1, 2)), s=np.zeros(1), d=np.ones(1)), "shape"),
    ("R", dict(R=np.full((1, 3), NAN), s=np.zeros(1), d=np.ones(1)), "finite"),
    ("s", dict(R=np.ones((2, 3)), s=np.zeros(3), d=np.ones(2)), "shape"),
    ("s", dict(R=np.ones((1, 3)), s=None, d=np.ones(1)), "None"),
    ("d", dict(R=np.ones((1, 3)), s=np.zeros(1), d=np.zeros(1)), "> 0"),
    ("d", dict(R=np.ones((1, 3)), s=np.zeros(1), d=-np.ones(1)), "> 0"),
    ("d", dict(R=np.ones((1, 3)), s=np.zeros(1), d=np.ones(2)), "shape"),
    ("z0", dict(z0=np.zeros(2)), "shape"),
    ("z0", dict(z0=np.array([0.0, NAN, 0.0])), "finite"),
]


@pytest.mark.parametrize("name, kwargs, detail", QP_BAD, ids=[f"{p[0]}-{i}" for i, p in enumerate(QP_BAD)])
def test_solve_box_qp_rejects(name, kwargs, detail):
    args = {"P": P_OK, "q": Q_OK, "lo": LO_OK, "hi": HI_OK, **kwargs}
    P, q, lo, hi = args.pop("P"), args.pop("q"), args.pop("lo"), args.pop("hi")
    _raises(lambda: lj.solve_box_qp(P, q, lo, hi, **args), name, detail)


def test_solve_box_qp_accepts_infinite_and_pinned_bounds():
    sol = lj.solve_box_qp(P_OK, Q_OK, np.array([-INF, 0.5, -1.0]), np.array([INF, 0.5, INF]))
    np.testing.assert_allclose(np.asarray(sol.z), [-1.0, 0.5, -1.0])


def test_checks_are_skipped_under_tracing(prob, ctrl):
    """Inside jit the arguments are tracers: no check runs and nothing raises (the jitted
    cores report problems through status codes)."""
    f = jax.jit(lambda x: ctrl.solve(x, jnp.full(5, 0.7), jnp.full(5, 25.0)).u)
    assert f(jnp.asarray(X_OK)).shape == (5,)
