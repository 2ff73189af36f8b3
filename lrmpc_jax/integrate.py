"""Classical RK4 with the input held over each sample.

``step_sample`` is the one-sample map g(x_k, u_k, theta) of the paper (5)-(7):
``n_sub = Ts/Td`` RK4 steps of size Td with u held constant. ``predict``
rolls g over the horizon with ``lax.scan`` and returns the predicted outputs
Y = [y_{k+1}, ..., y_{k+Np}].

The closed-loop *plant* integrates with :func:`step_sample` too (the paper's
plant; :func:`~lrmpc_jax.simulate.simulate` estimates its error, see
``Trajectory.plant_err``) or with :func:`adaptive_sample`, an implicit ESDIRK
solver (``diffrax.Kvaerno5``) with error control over one sample. The
controllers' prediction model is always the RK4.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Optional

import jax.numpy as jnp
from jax import lax

__all__ = ["UNROLL", "rk4_step", "step_sample", "adaptive_sample", "rollout", "predict"]

#: how many RK4 steps the inner loop unrolls (speed/compile-time trade-off).
UNROLL = 1  # measured fastest on XLA:CPU (unrolling 5-50 was 5-60x slower)


def rk4_step(rhs: Callable, x, u, w, theta, dt):
    """One classical Runge-Kutta 4 step of ``dx/dt = rhs(x, u, w, theta)``."""
    k1 = rhs(x, u, w, theta)
    k2 = rhs(x + 0.5 * dt * k1, u, w, theta)
    k3 = rhs(x + 0.5 * dt * k2, u, w, theta)
    k4 = rhs(x + dt * k3, u, w, theta)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def step_sample(rhs: Callable, x, u, w, theta, Td: float, n_sub: int, *, t0=0.0, light: Optional[Callable] = None):
    """g(x, u, theta): ``n_sub`` RK4 steps of size ``Td`` with ``u`` held.

    Args:
        rhs: model right-hand side ``rhs(x, u, w, theta)``.
        x: [nx] state at the start of the sample.
        u: the input held over the sample (a scalar for one input, else [nu]).
        w: [nw] exogenous inputs (constant over the sample unless ``light`` is given).
        theta: [ntheta] parameters.
        Td: RK4 step; n_sub: number of steps.
        t0: start time (the model's time unit), only used with ``light``.
        light: optional ``light(t) -> I``; if given, ``w[-1]`` is replaced by the
            light at each RK4 stage time (the plant's time-varying light).
    """
    if light is None:
        f = rhs
    else:
        def f_t(x_, t):
            return rhs(x_, u, w.at[-1].set(light(t)), theta)

    def body(i, x_):
        if light is None:
            return rk4_step(f, x_, u, w, theta, Td)
        t = t0 + i * Td
        k1 = f_t(x_, t)
        k2 = f_t(x_ + 0.5 * Td * k1, t + 0.5 * Td)
        k3 = f_t(x_ + 0.5 * Td * k2, t + 0.5 * Td)
        k4 = f_t(x_ + Td * k3, t + Td)
        return x_ + (Td / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    return lax.fori_loop(0, n_sub, body, x, unroll=min(UNROLL, n_sub))


def rollout(model, x, u_seq, w, theta, Td: float, n_sub: int):
    """States and outputs over a horizon.

    Args:
        x: [nx] initial state; u_seq: [Np] (one input) or [Np, nu] inputs.

    Returns:
        (xs [Np, nx], ys [Np]): the states x_{k+1..k+Np} and outputs y_{k+1..k+Np}.
    """

    def body(x_, u):
        xn = step_sample(model.rhs, x_, u, w, theta, Td, n_sub)
        return xn, (xn, model.output(xn))

    _, (xs, ys) = lax.scan(body, x, u_seq)
    return xs, ys


def predict(prob, x, u_seq, theta=None, w=None):
    """Predicted outputs Y = [y_{k+1}, ..., y_{k+Np}] (paper (5)-(7)), shape [Np]."""
    theta = prob.theta_nom if theta is None else theta
    w = prob.w if w is None else w
    return rollout(prob.model, x, u_seq, w, theta, prob.Td, prob.n_sub)[1]


def adaptive_sample(rhs: Callable, x, u, w, theta, t0, Ts, *, light: Optional[Callable] = None,
                    rtol=1e-8, atol=1e-10, max_steps: int = 4096, dt0=None):
    """One sample of the plant with an implicit adaptive solver (input held).

    ``diffrax.Kvaerno5`` (an L-stable ESDIRK method of order 5 with an embedded
    error estimate) under a ``diffrax.PIDController(rtol, atol)`` from ``t0`` to
    ``t0 + Ts``; with ``light`` the last exogenous input is ``light(t)`` at every
    stage time. It never raises (``throw=False``): the solver's result is returned
    as a code, so the simulator records it per sample. jit- and vmap-able.

    Args:
        rhs, x, u, w, theta: as in :func:`step_sample`.
        t0, Ts: start time and length of the sample.
        light: optional ``light(t) -> I``.
        rtol, atol: the error controller's tolerances (traced).
        max_steps: step limit per sample (static).
        dt0: initial step (default ``Ts / 50``).

    Returns:
        (x_next [nx], code int32, n_steps int32): ``code`` 0 success, 1 the step limit
        was reached, 2 any other solver failure (the step size or the implicit
        stage solves failed); ``n_steps`` the steps the solver took.
    """
    import diffrax  # the adaptive plant only: keeps diffrax off the import path of the default loop

    if light is None:
        def f(t, x_, args):
            return rhs(x_, u, w, theta)
    else:
        def f(t, x_, args):
            return rhs(x_, u, w.at[-1].set(light(t)), theta)

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(f), diffrax.Kvaerno5(), t0, t0 + Ts, Ts / 50.0 if dt0 is None else dt0, x,
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol), max_steps=max_steps, throw=False,
        saveat=diffrax.SaveAt(t1=True))
    ok = sol.result == diffrax.RESULTS.successful
    steps_hit = sol.result == diffrax.RESULTS.max_steps_reached
    code = jnp.where(ok, 0, jnp.where(steps_hit, 1, 2)).astype(jnp.int32)
    return sol.ys[-1], code, jnp.asarray(sol.stats["num_steps"], jnp.int32)
