"""Sensitivities of the prediction: G_nom, G_theta, G_u by ``jax.jacfwd`` (SPEC section 3).

    Y(x_k, u, theta) ~ G_nom + G_theta (theta - theta_nom) + G_u (u - u_ref)

The state stays nonlinear: only u and theta are linearised around (u_ref, theta_nom).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import _checks
from jax import lax

from .integrate import predict, rollout, step_sample  # noqa: F401


def sample_jacobians(prob, x, u_seq, w=None, theta=None, *, wrt_theta=True):
    """Nominal rollout and the one-sample Jacobians of g along it.

    The Jacobians of the one-sample map g(x_j, u_j, theta) with respect to
    (x_j, u_j, theta) come from ``jax.jacfwd``; the Np samples are differentiated
    in parallel (``vmap``) from the nominal states, which cuts the sequential
    depth from Np*n_sub RK4 steps to n_sub.

    With ``wrt_theta=False`` only (x, u) are differentiated and T is zero.

    Returns:
        ys [Np] outputs, xs [Np, nx] states, A [Np, nx, nx] = dg/dx,
        B [Np, nx] = dg/du, T [Np, nx, ntheta] = dg/dtheta.
    """
    model = prob.model
    theta = prob.theta_nom if theta is None else theta
    w = prob.w if w is None else w
    nx = model.nx
    xs, ys = rollout(model, x, u_seq, w, theta, prob.Td, prob.n_sub)
    x_starts = jnp.concatenate([x[None], xs[:-1]])

    def jac_one(xj, uj):
        def g(v):
            th = v[nx + 1:] if wrt_theta else theta
            return step_sample(model.rhs, v[:nx], v[nx], w, th, prob.Td, prob.n_sub)

        v0 = jnp.concatenate([xj, uj[None], theta] if wrt_theta else [xj, uj[None]])
        J = jax.jacfwd(g)(v0)
        T = J[:, nx + 1:] if wrt_theta else jnp.zeros((nx, theta.shape[0]), J.dtype)
        return J[:, :nx], J[:, nx], T

    A, B, T = jax.vmap(jac_one)(x_starts, u_seq)
    return ys, xs, A, B, T


def chain_sensitivities(prob, xs, A, B, T):
    """Chain the one-sample Jacobians into G_u [Np, Np] and G_theta [Np, ntheta].

    dx_{j+1} = A_j dx_j + B_j du_j + T_j dtheta, and dy = C_j dx with C_j the
    output Jacobian (``jax.jacfwd`` of the output map).
    """
    Np = A.shape[0]
    nx, nth = T.shape[1], T.shape[2]
    Cs = jax.vmap(jax.jacfwd(prob.model.output))(xs)  # [Np, nx]

    def body(c, k):
        Su, St = c
        Su = A[k] @ Su + jnp.zeros((nx, Np), A.dtype).at[:, k].set(B[k])
        St = A[k] @ St + T[k]
        return (Su, St), (Cs[k] @ Su, Cs[k] @ St)

    init = (jnp.zeros((nx, Np), A.dtype), jnp.zeros((nx, nth), A.dtype))
    _, (G_u, G_theta) = lax.scan(body, init, jnp.arange(Np))
    return G_u, G_theta


def linearize_core(prob, x, u_ref, w=None, theta=None):
    """Jit-friendly core of :func:`linearize` (no input checks).

    Equal to ``jax.jacfwd`` of :func:`~lrmpc_jax.integrate.predict` with respect
    to (u, theta) (checked in the tests), computed sample-parallel.
    """
    ys, xs, A, B, T = sample_jacobians(prob, x, u_ref, w, theta)
    G_u, G_theta = chain_sensitivities(prob, xs, A, B, T)
    return ys, G_theta, G_u


_linearize_jit = jax.jit(linearize_core)


def check_mpc_inputs(prob, x, u_ref=None, y_ref=None, w=None, *, x_name="x"):
    """Shared public-boundary checks for controller inputs."""
    if not _checks.is_concrete(x, u_ref, y_ref, w):
        return
    _checks.check_array(x_name, x, (prob.model.nx,))
    prob.model.check_state(x_name, x)
    if u_ref is not None:
        _checks.check_array("u_ref", u_ref, (prob.Np,))
    if y_ref is not None:
        _checks.check_array("y_ref", y_ref, (prob.Np,))
    if w is not None:
        _checks.check_array("w", w, (prob.model.nw,))


def linearize(prob, x, u_ref, w=None):
    """Linearise the Np-step prediction around (u_ref, theta_nom) with ``jax.jacfwd``.

    Args:
        prob: the :class:`~lrmpc_jax.problem.Problem`.
        x: [nx] current state.
        u_ref: [Np] input sequence to linearise around.
        w: [nw] exogenous inputs (default ``prob.w``).

    Returns:
        (G_nom [Np], G_theta [Np, ntheta], G_u [Np, Np]); G_u is lower triangular
        (causality).

    Examples:
        >>> import lrmpc_jax as lj, jax.numpy as jnp
        >>> prob = lj.paper_problem()
        >>> G_nom, G_th, G_u = lj.linearize(prob, prob.x0, jnp.full(5, 0.7))
        >>> G_th.shape, G_u.shape
        ((5, 6), (5, 5))
    """
    check_mpc_inputs(prob, x, u_ref, None, w)
    x = jnp.asarray(x, jnp.float64)
    u_ref = jnp.asarray(u_ref, jnp.float64)
    w = None if w is None else jnp.asarray(w, jnp.float64)
    return _linearize_jit(prob, x, u_ref, w)
