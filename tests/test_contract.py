"""The controller contract (lrmpc_jax.controllers.base), checked on every controller.

One parametrised module instead of per-controller copies: the common solution
fields, ``init_warm``, the ``differentiable`` flag, option validation, bad input
at the public boundary, the safe fallback, warm starts, jit/vmap, and a closed
loop. Each check compares against something independent of the code under test:
the input box, a cold solve, one-by-one solves, the documented fallback input.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax import RESULTS
from lrmpc_jax.controllers.base import COMMON_FIELDS, Controller

NAN, INF = float("nan"), float("inf")
CONTROLLERS = {
    "NMPC": lambda p: lj.NMPC(p),
    "RNMPC": lambda p: lj.RNMPC(p),
    "LRMPC": lambda p: lj.LRMPC(p),
}
U_REF, Y_REF = np.full(5, 0.71), np.full(5, 25.0)


@pytest.fixture(scope="module", params=list(CONTROLLERS))
def ctrl(request, prob):
    return CONTROLLERS[request.param](prob)


def _raises(fn, name, detail=""):
    pattern = f"`{name}`" + (f".*({detail})" if detail else "")
    with pytest.raises(ValueError, match=pattern):
        fn()


def test_is_a_controller_with_common_fields(ctrl, prob):
    assert isinstance(ctrl, Controller)
    sol = ctrl.solve(prob.x0, U_REF, Y_REF)
    assert sol._fields[:len(COMMON_FIELDS)] == COMMON_FIELDS
    assert sol.u.shape == (prob.Np,) and sol.u.dtype == jnp.float64
    assert sol.value.shape == () and np.isfinite(float(sol.value)) and float(sol.value) >= 0
    assert sol.converged.dtype == bool and bool(sol.converged)
    assert sol.status.dtype == jnp.int32 and int(sol.status) == RESULTS.SUCCESSFUL
    assert sol.fallback.dtype == bool and not bool(sol.fallback)
    assert sol.iterations.dtype == jnp.int32 and int(sol.iterations) >= 1
    assert np.all(np.asarray(sol.u) >= float(prob.u_min)) and np.all(np.asarray(sol.u) <= float(prob.u_max))


def test_init_warm_has_the_solution_structure(ctrl, prob):
    """init_warm returns the same pytree (structure, shapes, dtypes) as a solve, without solving,
    and its u shifted is the reference window up to its last entry."""
    u_ref = np.linspace(0.5, 0.9, 5)
    warm = ctrl.init_warm(jnp.asarray(u_ref))
    sol = jax.eval_shape(lambda c, x: c.solve_core(x, jnp.asarray(u_ref), jnp.asarray(Y_REF), None, None),
                         ctrl, prob.x0)
    assert jax.tree_util.tree_structure(warm) == jax.tree_util.tree_structure(sol)
    for a, b in zip(jax.tree_util.tree_leaves(warm), jax.tree_util.tree_leaves(sol)):
        assert a.shape == b.shape and a.dtype == b.dtype
    shifted = np.concatenate([np.asarray(warm.u)[1:], np.asarray(warm.u)[-1:]])
    np.testing.assert_array_equal(shifted, np.concatenate([u_ref[:-1], u_ref[-2:-1]]))


def test_differentiable_flag(ctrl, prob):
    """The flag is a class attribute; tuning accepts exactly the differentiable controllers."""
    assert isinstance(type(ctrl).differentiable, bool)
    expected = not isinstance(ctrl, lj.RNMPC)
    assert type(ctrl).differentiable is expected
    if not expected:
        with pytest.raises(ValueError, match="differentiable"):
            lj.tune(ctrl, jax.random.PRNGKey(0), iterations=1, n_train=1, n_test=1, steps=2, progress=False)


@pytest.mark.parametrize("option, value", [("maxiter", 0), ("maxiter", 2.5), ("maxiter", True), ("tol", -1.0),
                                           ("tol", 0.0), ("tol", NAN)])
def test_shared_options_are_validated(prob, option, value):
    for make in (lj.NMPC, lj.RNMPC, lj.LRMPC):
        _raises(lambda: make(prob, **{option: value}), option)


BAD_STATES = {
    "shape": (np.array([24.95, 4.0]), "3 state entries|shape"),
    "nan": (np.array([24.95, NAN, 0.05]), "finite"),
    "inf": (np.array([INF, 4.0, 0.05]), "finite"),
    "Q_zero": (np.array([24.95, 0.0, 0.05]), "non-physical.*Q"),
    "X_negative": (np.array([-1.0, 4.0, 0.05]), "non-physical.*X"),
    "S_negative": (np.array([24.95, 4.0, -0.01]), "non-physical.*S"),
}


@pytest.mark.parametrize("case", list(BAD_STATES))
def test_solve_rejects_bad_state(ctrl, case):
    x, detail = BAD_STATES[case]
    _raises(lambda: ctrl.solve(x, U_REF, Y_REF), "x", detail)


SOLVE_BAD = [
    ("u_ref", dict(u_ref=np.full(6, 0.7)), "shape"),
    ("u_ref", dict(u_ref=np.array([0.7, NAN, 0.7, 0.7, 0.7])), "finite"),
    ("y_ref", dict(y_ref=np.full(4, 25.0)), "shape"),
    ("y_ref", dict(y_ref=np.full(5, INF)), "finite"),
    ("y_ref", dict(y_ref=25.0), "shape"),
    ("w", dict(w=np.array([100.0, 547.7, 0.0])), "shape"),
    ("w", dict(w=np.array([INF, 547.7])), "finite"),
    ("warm", dict(warm=np.full(3, 0.7)), "shape"),
    ("warm", dict(warm=np.array([0.7, 0.7, 0.7, 0.7, NAN])), "finite"),
]


@pytest.mark.parametrize("name, kwargs, detail", SOLVE_BAD, ids=[f"{p[0]}-{i}" for i, p in enumerate(SOLVE_BAD)])
def test_solve_rejects(ctrl, prob, name, kwargs, detail):
    args = {"u_ref": U_REF, "y_ref": Y_REF, "w": None, "warm": None, **kwargs}
    _raises(lambda: ctrl.solve(prob.x0, args["u_ref"], args["y_ref"], w=args["w"], warm=args["warm"]), name, detail)


def test_nonfinite_solve_falls_back(ctrl, prob):
    """Inside jit no check runs: a NaN state gives the documented safe input clip(u_ref),
    fallback=True and status NONFINITE, never a NaN input."""
    x = jnp.asarray(prob.x0).at[1].set(jnp.nan)
    u_ref = jnp.array([-0.5, 0.3, 0.7, 1.2, 2.0])  # partly outside [0, 1.6]
    sol = jax.jit(lambda c, x_: c.solve_core(x_, u_ref, jnp.asarray(Y_REF), None, None))(ctrl, x)
    assert bool(sol.fallback) and not bool(sol.converged)
    assert int(sol.status) == RESULTS.NONFINITE
    np.testing.assert_array_equal(np.asarray(sol.u), np.clip(np.asarray(u_ref), 0.0, 1.6))


def test_warm_start_from_own_solution(ctrl, prob):
    """Warm-starting from the previous solution (shifted) and from an input sequence
    reaches the cold solution of the next problem."""
    cold0 = ctrl.solve(prob.x0, U_REF, Y_REF)
    x1 = np.asarray(prob.x0) * np.array([1.002, 1.0, 1.0])
    cold = ctrl.solve(x1, U_REF, Y_REF)
    warm = ctrl.solve(x1, U_REF, Y_REF, warm=cold0)
    seq = ctrl.solve(x1, U_REF, Y_REF, warm=np.asarray(cold.u))
    for s in (warm, seq):
        assert bool(s.converged)
        np.testing.assert_allclose(np.asarray(s.u), np.asarray(cold.u), atol=1e-6)


def test_vmap_and_jit_equal_single_solves(ctrl, prob):
    xs = np.asarray(prob.x0)[None, :] * np.array([[1.0, 1.0, 1.0], [1.04, 0.98, 1.0], [0.95, 1.03, 1.2]])
    batch = jax.jit(jax.vmap(lambda x: ctrl.solve_core(x, jnp.asarray(U_REF), jnp.asarray(Y_REF), None, None)))(xs)
    for i, x in enumerate(xs):
        one = ctrl.solve(x, U_REF, Y_REF)
        np.testing.assert_allclose(np.asarray(batch.u[i]), np.asarray(one.u), rtol=1e-9, atol=1e-11)
        assert int(batch.status[i]) == int(one.status)


def test_closed_loop_starts_from_init_warm(ctrl, prob):
    """simulate's first sample uses init_warm: the same first solution as a direct solve warm-started
    from ctrl.init_warm, and the loop stays inside the bounds with every solve converged."""
    ref = lj.case1_references(prob, steps=6)
    tr = lj.simulate(ctrl, prob.x0, ref.u_ref, ref.y_ref, steps=6, noise_std=0.0)
    first = ctrl.solve(prob.x0, ref.u_ref[:5], ref.y_ref[:5], warm=ctrl.init_warm(ref.u_ref[:5]))
    np.testing.assert_allclose(float(tr.u[0]), float(first.u[0]), rtol=1e-12, atol=1e-14)
    assert bool(np.all(np.asarray(tr.info.converged)))
    assert np.all((np.asarray(tr.u) >= 0.0) & (np.asarray(tr.u) <= 1.6))
