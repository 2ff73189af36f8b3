"""lrmpc_jax.solvers.remat: the search results a solver marks are stored, not recomputed, in reverse
mode under ``jax.checkpoint(..., policy=POLICY)``; the derivatives are those of the plain
``jax.checkpoint`` (which reruns the searches) and of central differences, and the backward pass
holds fewer loops."""

import jax
import jax.numpy as jnp
import numpy as np

import lrmpc_jax as lj
from lrmpc_jax.solvers import remat
from lrmpc_jax.solvers.qp import solve_box_qp_core

N, STEPS = 4, 3
RNG = np.random.default_rng(0)
_M = RNG.normal(size=(N, N))
P = jnp.asarray(_M @ _M.T + N * np.eye(N))
LO, HI = -0.3 * jnp.ones(N), 0.4 * jnp.ones(N)
WTS = jnp.asarray(RNG.normal(size=(STEPS, N)))


def _loop(policy):
    """A scan of box QPs whose linear term depends on the previous solution (a closed loop in
    miniature), each step checkpointed as simulate_core checkpoints a sample."""

    def body(z, inp):
        q, w = inp
        sol = solve_box_qp_core(P, q + 0.5 * z, LO, HI)
        return sol.z, w @ sol.z

    body = jax.checkpoint(body) if policy is None else jax.checkpoint(body, policy=policy)

    def f(q0):
        qs = q0[None, :] * jnp.arange(1.0, STEPS + 1.0)[:, None]
        _, vals = jax.lax.scan(body, jnp.zeros(N), (qs, WTS))
        return jnp.sum(vals)

    return f


def _count_while(jaxpr):
    n = 0
    for e in jaxpr.eqns:
        n += e.primitive.name == "while"
        for p in e.params.values():
            for q in p if isinstance(p, (tuple, list)) else (p,):
                inner = getattr(q, "jaxpr", q)
                if hasattr(inner, "eqns"):
                    n += _count_while(inner)
    return n


def test_keep_is_the_identity_outside_a_checkpoint():
    tree = {"a": jnp.arange(3.0), "b": (jnp.asarray(True), jnp.asarray(2, jnp.int32))}
    out = remat.keep(tree)
    assert jax.tree_util.tree_structure(out) == jax.tree_util.tree_structure(tree)
    for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(tree)):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    # and a plain solve's program: the same solution as the public solver
    q = jnp.asarray(RNG.normal(size=N))
    np.testing.assert_array_equal(jax.jit(solve_box_qp_core)(P, q, LO, HI).z, lj.solve_box_qp(P, q, LO, HI).z)


def test_policy_gradient_equals_plain_checkpoint_and_central_differences():
    q0 = jnp.asarray([0.9, -1.4, 0.3, 2.0])
    f_plain, f_kept = jax.jit(_loop(None)), jax.jit(_loop(remat.POLICY))
    assert float(f_plain(q0)) == float(f_kept(q0))
    g_plain = jax.jit(jax.grad(f_plain))(q0)
    g_kept = jax.jit(jax.grad(f_kept))(q0)
    np.testing.assert_allclose(g_kept, g_plain, rtol=1e-13, atol=1e-15)
    # the later steps have bounds active and variables free: the derivative goes through the active sets
    z, active = jnp.zeros(N), []
    solve = jax.jit(solve_box_qp_core)
    for k in range(1, STEPS + 1):
        z = solve(P, q0 * k + 0.5 * z, LO, HI).z
        active.append(np.isclose(z, LO, rtol=0, atol=1e-12) | np.isclose(z, HI, rtol=0, atol=1e-12))
    assert np.any(active[-1]) and not np.all(active[-1]) and not np.any(active[0])
    h = 1e-6
    fd = np.array([(float(f_plain(q0.at[i].add(h))) - float(f_plain(q0.at[i].add(-h)))) / (2 * h) for i in range(N)])
    np.testing.assert_allclose(g_kept, fd, rtol=1e-6, atol=1e-9)


def test_the_backward_pass_does_not_rerun_the_search():
    q0 = jnp.asarray([0.9, -1.4, 0.3, 2.0])
    n_plain = _count_while(jax.make_jaxpr(jax.grad(_loop(None)))(q0).jaxpr)
    n_kept = _count_while(jax.make_jaxpr(jax.grad(_loop(remat.POLICY)))(q0).jaxpr)
    # forward pass: one active-set loop; the plain checkpoint runs it again backwards
    assert n_kept == 1 and n_plain == 2, (n_kept, n_plain)
