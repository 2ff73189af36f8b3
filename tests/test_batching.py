"""lrmpc_jax.solvers.batching.sequential_lanes: the same values as jax.vmap, the function's own derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from lrmpc_jax.solvers.batching import sequential_lanes


def _newton_sqrt(a, x0):
    """sqrt(a) by Newton's method in a while_loop with a data-dependent iteration count
    (and a cond whose branches differ): the kind of body vmap turns into lock-step selects."""
    def cond(s):
        x, it = s
        return (jnp.abs(x * x - a) > 1e-14 * a) & (it < 200)

    def body(s):
        x, it = s
        x = lax.cond(x > 0, lambda x: 0.5 * (x + a / x), lambda x: -x + 1.0, x)
        return x, it + 1

    x, it = lax.while_loop(cond, body, (x0, jnp.asarray(0)))
    return {"x": x, "it": it, "x0_term": jnp.sin(x0) * a}


def _smooth(a, x0):
    # a differentiable function (no while_loop, which reverse mode cannot differentiate)
    return jnp.sin(a) * jnp.exp(-x0 * x0) + a * x0 ** 3


@pytest.mark.parametrize("mode", ["auto", "map", "vmap"])
def test_values_equal_vmap(mode):
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.uniform(0.1, 1e4, 37))
    x0 = jnp.asarray(rng.uniform(-1.0, 10.0, 37))
    ref = jax.vmap(_newton_sqrt)(a, x0)
    out = jax.jit(jax.vmap(sequential_lanes(_newton_sqrt, mode)))(a, x0)
    np.testing.assert_allclose(out["x"], np.sqrt(np.asarray(a)), rtol=1e-13)
    np.testing.assert_array_equal(out["it"], ref["it"])  # each lane its own iteration count
    np.testing.assert_allclose(out["x0_term"], ref["x0_term"], rtol=1e-15)
    # an unbatched argument is broadcast
    out1 = jax.vmap(sequential_lanes(_newton_sqrt, mode), in_axes=(0, None))(a, x0[0])
    np.testing.assert_allclose(out1["x"], np.sqrt(np.asarray(a)), rtol=1e-13)


def test_derivatives_are_the_functions_own():
    rng = np.random.default_rng(1)
    a = jnp.asarray(rng.uniform(0.1, 3.0, 11))
    x0 = jnp.asarray(rng.uniform(-1.0, 2.0, 11))
    f = sequential_lanes(_smooth)
    # jvp, grad, and both under vmap, against the function itself and finite differences
    t = jax.jvp(f, (a[0], x0[0]), (1.0, 0.5))
    t_ref = jax.jvp(_smooth, (a[0], x0[0]), (1.0, 0.5))
    np.testing.assert_array_equal(np.asarray(t), np.asarray(t_ref))
    g = jax.vmap(jax.grad(f, argnums=(0, 1)))(a, x0)
    g_ref = jax.vmap(jax.grad(_smooth, argnums=(0, 1)))(a, x0)
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-15, atol=0)
    gs = jax.grad(lambda a, x: jnp.sum(jax.vmap(f)(a, x)))(a, x0)
    h = 1e-6
    fd = np.array([(float(_smooth(a[i] + h, x0[i])) - float(_smooth(a[i] - h, x0[i]))) / (2 * h) for i in range(11)])
    np.testing.assert_allclose(gs, fd, rtol=1e-8)


def test_bad_batch_mode():
    with pytest.raises(ValueError, match="batch_mode"):
        sequential_lanes(_smooth, "parallel")
