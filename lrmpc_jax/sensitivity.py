"""Sensitivities of the prediction: G_nom, G_theta, G_u by ``jax.jacfwd`` (paper (17)-(24)).

    Y(x_k, u, theta) ~ G_nom + G_theta (theta - theta_nom) + G_u (u - u_ref)

The state stays nonlinear: only u and theta are linearised around (u_ref, theta_nom).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from . import _checks
from .integrate import predict, rk4_step, rollout, step_sample

__all__ = ["linearize", "linearize_core", "sample_jacobians", "jacobians_along", "chain_sensitivities",
           "substep_states", "check_mpc_inputs", "predict", "rk4_step", "rollout", "step_sample"]


def substep_states(model, x, u_seq, w, theta, Td: float, n_sub: int):
    """The nominal rollout with every RK4 substep state recorded.

    Returns:
        xs [Np, nx] (states x_{k+1..k+Np}, as :func:`~lrmpc_jax.integrate.rollout`)
        and xsub [Np, n_sub, nx] (the state at the start of each substep).
    """

    def sample(x_, u):
        def sub(xx, _):
            return rk4_step(model.rhs, xx, u, w, theta, Td), xx

        x_end, xsub = lax.scan(sub, x_, None, length=n_sub)
        return x_end, (x_end, xsub)

    _, (xs, xsub) = lax.scan(sample, x, u_seq)
    return xs, xsub


def _compose(Phi, Psi):
    """Compose the affine tangent maps of the substeps of each sample.

    Phi [n_sub, Np, nx, nx] and Psi [n_sub, Np, nx, k] are the substep Jacobians
    with respect to the state and to the k parameters (u, theta); returns
    S [Np, nx, nx + k] = d x_end / d (x_start, u, theta). The chain rule
    S = M_{n-1} o ... o M_0 of the maps M_s = [Phi_s, Psi_s] is evaluated as a
    balanced tree (log2(n_sub) levels of pairwise products, written elementwise:
    no small ``dot`` calls), which vectorises well under ``vmap``.
    """
    n, Np, nx, k = Psi.shape
    ident = jnp.concatenate([jnp.eye(nx, dtype=Phi.dtype), jnp.zeros((nx, k), Phi.dtype)], axis=1)
    M = jnp.concatenate([Phi, Psi], axis=-1)  # [n, Np, nx, nx + k]
    while n > 1:
        if n % 2:  # pad with the identity map (appended last: applied after all others)
            M = jnp.concatenate([M, jnp.broadcast_to(ident, (1, Np, nx, nx + k))])
            n += 1
        first, then = M[0::2], M[1::2]
        acc = jnp.concatenate([jnp.zeros_like(then[..., :nx]), then[..., nx:]], axis=-1)
        for j in range(nx):
            acc = acc + then[..., :, j, None] * first[..., None, j, :]
        M = acc
        n //= 2
    return M[0]


def sample_jacobians(prob, x, u_seq, w=None, theta=None, *, wrt_theta=True):
    """Nominal rollout and the one-sample Jacobians of g along it.

    The Jacobians of the one-sample map g(x_j, u_j, theta) (``n_sub`` RK4
    substeps) with respect to (x_j, u_j, theta) are computed parallel in time:
    ``jax.jacfwd`` of ONE RK4 substep at every substep state of the nominal
    rollout (all ``Np * n_sub`` of them in one vmapped call), then composed by the
    chain rule along each sample. This is the same forward-mode derivative as
    ``jax.jacfwd`` of the whole ``n_sub``-step map (checked in the tests, ~1e-15),
    but its sequential depth is that of the primal rollout only (the benchmarks
    compare it with differentiating through the substep loop).

    With ``wrt_theta=False`` only (x, u) are differentiated and T is zero.

    Returns:
        ys [Np] ([Np, ny]) outputs, xs [Np, nx] states, A [Np, nx, nx] = dg/dx,
        B [Np, nx] ([Np, nx, nu]) = dg/du, T [Np, nx, ntheta] = dg/dtheta.
    """
    theta = prob.theta_nom if theta is None else theta
    w = prob.w if w is None else w
    xs, xsub = substep_states(prob.model, x, u_seq, w, theta, prob.Td, prob.n_sub)
    A, B, T = jacobians_along(prob, xsub, u_seq, w, theta, wrt_theta=wrt_theta)
    return jax.vmap(prob.model.output)(xs), xs, A, B, T


def jacobians_along(prob, xsub, u_seq, w=None, theta=None, *, wrt_theta=True):
    """The one-sample Jacobians (A, B, T) of :func:`sample_jacobians` along a
    recorded rollout ``xsub`` [Np, n_sub, nx] (from :func:`substep_states`).

    Lets an iterative solver that has already rolled out at u (e.g. in its line
    search) linearise there without integrating again. ``u_seq`` is [Np] (one
    input) or [Np, nu]; B is [Np, nx] or [Np, nx, nu] accordingly.
    """
    model = prob.model
    theta = prob.theta_nom if theta is None else theta
    w = prob.w if w is None else w
    nx, nth = model.nx, theta.shape[0]
    nu = model.nu
    Np = u_seq.shape[0]

    def step_jac(xj, uj):
        def g(v):
            th = v[nx + nu:] if wrt_theta else theta
            u = v[nx] if nu == 1 else v[nx:nx + nu]
            return rk4_step(model.rhs, v[:nx], u, w, th, prob.Td)

        uv = uj[None] if nu == 1 else uj
        v0 = jnp.concatenate([xj, uv, theta] if wrt_theta else [xj, uv])
        J = jax.jacfwd(g)(v0)
        return J[:, :nx], J[:, nx:]

    # substep-major layout [n_sub, Np, ...] for the composition
    X = jnp.swapaxes(xsub, 0, 1)
    Uv = jnp.broadcast_to(u_seq[None], (prob.n_sub,) + u_seq.shape)
    Phi, Psi = jax.vmap(jax.vmap(step_jac))(X, Uv)
    S = _compose(Phi, Psi)
    A = S[:, :, :nx]
    B = S[:, :, nx] if nu == 1 else S[:, :, nx:nx + nu]
    T = S[:, :, nx + nu:] if wrt_theta else jnp.zeros((Np, nx, nth), S.dtype)
    return A, B, T


def chain_sensitivities(prob, xs, A, B, T, *, states=False):
    """Chain the one-sample Jacobians into G_u and G_theta.

    dx_{j+1} = A_j dx_j + B_j du_j + T_j dtheta, and dy = C_j dx with C_j the
    output Jacobian (``jax.jacfwd`` of the output map). Rows and columns are
    stage-major and flat: G_u is [Np ny, Np nu] and G_theta [Np ny, ntheta]
    ([Np, Np] and [Np, ntheta] for one input and one output).

    With ``states=True`` also returns the state sensitivities (X_u [Np nx, Np nu],
    X_theta [Np nx, ntheta]) of x_{k+1..k+Np}, for state constraints.
    """
    Np = A.shape[0]
    nx, nth = T.shape[1], T.shape[2]
    nu, ny = prob.model.nu, prob.model.ny
    Cs = jax.vmap(jax.jacfwd(prob.model.output))(xs)  # [Np, nx] (ny = 1) or [Np, ny, nx]

    def body(c, k):
        Su, St = c
        if nu == 1:
            Su = A[k] @ Su + jnp.zeros((nx, Np), A.dtype).at[:, k].set(B[k])
        else:
            Su = A[k] @ Su + lax.dynamic_update_slice(jnp.zeros((nx, Np * nu), A.dtype), B[k], (0, k * nu))
        St = A[k] @ St + T[k]
        out = (Cs[k] @ Su, Cs[k] @ St)
        return (Su, St), (out + (Su, St) if states else out)

    init = (jnp.zeros((nx, Np * nu), A.dtype), jnp.zeros((nx, nth), A.dtype))
    _, outs = lax.scan(body, init, jnp.arange(Np))
    G_u, G_theta = outs[0], outs[1]
    if ny > 1:
        G_u, G_theta = G_u.reshape(Np * ny, Np * nu), G_theta.reshape(Np * ny, nth)
    if states:
        return G_u, G_theta, outs[2].reshape(Np * nx, Np * nu), outs[3].reshape(Np * nx, nth)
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
        _checks.check_array("u_ref", u_ref, prob.u_shape)
    if y_ref is not None:
        _checks.check_array("y_ref", y_ref, prob.y_shape)
    if w is not None:
        _checks.check_array("w", w, (prob.model.nw,))


def linearize(prob, x, u_ref, w=None):
    """Linearise the Np-step prediction around (u_ref, theta_nom) with ``jax.jacfwd``.

    Args:
        prob: the :class:`~lrmpc_jax.problem.Problem`.
        x: [nx] current state.
        u_ref: [Np] (one input) or [Np, nu] input sequence to linearise around.
        w: [nw] exogenous inputs (default ``prob.w``).

    Returns:
        (G_nom, G_theta, G_u): the predicted outputs ([Np] or [Np, ny]) and the flat
        stage-major sensitivities G_theta [Np ny, ntheta], G_u [Np ny, Np nu]; G_u is
        block lower triangular (causality).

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
