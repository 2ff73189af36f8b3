"""Closed-loop simulation: one ``lax.scan`` over samples, vmappable over runs.

At sample k the controller sees the measured state [y_k, Q_k, S_k] (noisy
output, the other states exact, as in the paper), the reference windows
``u_ref[k:k+Np]`` and ``y_ref[k:k+Np]`` (``y_ref[j]`` is the target of the output
at t_{j+1}, so the window pairs with the predicted Y = [y_{k+1..k+Np}]), and
its previous solution as a warm start. It predicts with theta_nom and the model's
constant w; the plant integrates the same RK4 with ``theta_plant`` and the
time-varying light ``light(t)``.

Fallback policy: the controller itself returns the safe input clip(u_ref) when
its solve is non-finite (see :mod:`lrmpc_jax.controllers.base`); with
``fallback="unconverged"`` the simulator also applies u_ref[k] whenever the
solve did not converge. ``traj.info`` carries every per-sample solution so
failures are counted, never hidden.

Offset-free tracking (the paper's section 7 proposal): with
``integral_gain = K_I > 0`` an outer integral action shifts the output
reference the controller sees by ``K_I * z_k``, where
``z_k = z_{k-1} + Ts (y_ref[k-1] - y_k)`` integrates the measured tracking error.
Plant-model mismatch leaves every controller here with a steady offset (its
predictions use theta_nom, and the ``||u - u_ref||_V`` term pulls the input to the
nominal equilibrium); the integrator keeps moving the setpoint until the measured
error averages zero. Anti-windup by conditional integration: ``z`` is frozen while
the previously applied input sits at a bound. ``K_I = 0`` (default) is the paper's
loop, bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _checks
from .integrate import step_sample

__all__ = ["Trajectory", "simulate", "check_estimator", "check_integral_gain", "simulate_core"]


class Trajectory(NamedTuple):
    """Closed-loop trajectory (add a leading run axis under vmap/Monte-Carlo).

    Attributes:
        t: [steps+1] sample times (the model's time unit).
        x: [steps+1, nx] plant states.
        u: [steps] applied inputs.
        y: [steps] measured outputs (noisy).
        y_ref: [steps] output reference for x[1:], i.e. ``y_ref[k]`` targets ``x[k+1]``.
        u_ref: [steps] input reference at each sample.
        error: [steps] tracking error output(x[k+1]) - y_ref[k].
        info: the controller's solution pytree stacked over samples.
        y_ref_shift: [steps] integral-action shift added to the controller's output
            reference at each sample (zeros without integral action).
        x_seen: [steps, nx] the state the controller was given at each sample: the
            measured output with the other states exact, or the estimator's estimate.
    """

    t: Any
    x: Any
    u: Any
    y: Any
    y_ref: Any
    u_ref: Any
    error: Any
    info: Any
    y_ref_shift: Any
    x_seen: Any


def _as_sequence(name, v, n, width=1):
    """A reference sequence of ``n`` samples: [n] (width 1) or [n, width].

    A scalar (or, for width > 1, a [width] vector) is a constant sequence;
    a sequence is checked."""
    shape = (n,) if width == 1 else (n, width)
    if _checks.is_concrete(v):
        a = np.asarray(v, dtype=np.float64)
        if a.ndim == 0 or (width > 1 and a.shape == (width,)):
            a = np.broadcast_to(a, shape).copy()
        _checks.check_array(name, a, shape)
        return jnp.asarray(a)
    v = jnp.asarray(v, jnp.float64)
    return jnp.broadcast_to(v, shape) if v.ndim < len(shape) else v


def simulate(ctrl, x0, u_ref, y_ref, *, steps: int, theta_plant=None, light: Optional[Callable] = None,
             key=None, noise_std=0.1, fallback: str = "nonfinite", integral_gain=0.0,
             estimator=None) -> Trajectory:
    """Simulate one closed loop of ``steps`` samples (jit- and vmap-able).

    Args:
        ctrl: an MPC controller (NMPC, RNMPC, LRMPC, ...).
        x0: [nx] initial plant state.
        u_ref, y_ref: reference sequences of ``steps + Np`` samples ([steps + Np] for one
            input/output, else [steps + Np, nu] / [steps + Np, ny]; sample k sees
            [k, k+Np)), or constants (a scalar, or one [nu] / [ny] vector).
        steps: number of samples (static).
        theta_plant: [ntheta] plant parameters (default theta_nom).
        light: ``None`` (the plant uses the model's w) or a function ``t -> I``.
        key: PRNG key for the measurement noise (default ``PRNGKey(0)``).
        noise_std: standard deviation of the noise on the measured output(s) (0: off).
        fallback: ``"nonfinite"`` (default; the controller's own safe input) or
            ``"unconverged"`` (also apply u_ref[k] when a solve did not converge).
        integral_gain: K_I >= 0 (1 / the model's time unit) of the offset-free integral action (see the
            module docstring); 0 (default) turns it off. Traced: it can be vmapped
            over or differentiated.
        estimator: ``None`` (default: the controller sees the measured output and the
            exact other states, as in the paper) or a soft sensor such as
            :class:`lrmpc_jax.estimate.EKF`, whose estimate from the noisy output alone
            the controller then sees (its ``predict(state, u)`` / ``update(state, y)``
            run inside the loop).

    Returns:
        :class:`Trajectory`.

    Examples:
        >>> import lrmpc_jax as lj
        >>> prob = lj.paper_problem()
        >>> traj = lj.simulate(lj.NMPC(prob), prob.x0, 0.71, 25.0, steps=3, noise_std=0.0)
        >>> traj.x.shape, traj.u.shape
        ((4, 3), (3,))
    """
    prob = ctrl.prob
    if not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"`steps` must be an integer >= 1, got {steps!r}")
    if fallback not in ("nonfinite", "unconverged"):
        raise ValueError(f"`fallback` must be 'nonfinite' or 'unconverged', got {fallback!r}")
    if light is not None and not callable(light):
        raise ValueError("`light` must be None or a function t -> I")
    n = steps + prob.Np
    u_ref = _as_sequence("u_ref", u_ref, n, prob.model.nu)
    y_ref = _as_sequence("y_ref", y_ref, n, prob.model.ny)
    if _checks.is_concrete(x0):
        _checks.check_array("x0", x0, (prob.model.nx,))
        prob.model.check_state("x0", x0)
    theta_plant = prob.theta_nom if theta_plant is None else theta_plant
    if _checks.is_concrete(theta_plant):
        _checks.check_array("theta_plant", theta_plant, (prob.model.ntheta,))
    if _checks.is_concrete(noise_std):
        if not np.isfinite(noise_std) or noise_std < 0:
            raise ValueError(f"`noise_std` must be a finite number >= 0, got {noise_std!r}")
    check_integral_gain(integral_gain)
    check_estimator(estimator, prob)
    key = jax.random.PRNGKey(0) if key is None else key
    return _simulate_jit(ctrl, jnp.asarray(x0, jnp.float64), u_ref, y_ref, jnp.asarray(theta_plant, jnp.float64),
                         key, jnp.asarray(noise_std, jnp.float64), jnp.asarray(integral_gain, jnp.float64), estimator,
                         steps=int(steps), light=light, fallback=fallback)


def check_estimator(estimator, prob):
    """Public-boundary check: None or an object with init/predict/update on the same model."""
    if estimator is None:
        return
    for m in ("init", "predict", "update"):
        if not callable(getattr(estimator, m, None)):
            raise ValueError(f"`estimator` must be None or a filter with init/predict/update (e.g. lj.EKF), "
                             f"got {type(estimator).__name__}")
    if prob.model.ny > 1:
        raise ValueError("`estimator`: the EKF in the loop supports models with one output (ny = 1)")
    est_prob = getattr(estimator, "prob", None)
    if est_prob is not None and est_prob.model.nx != prob.model.nx:
        raise ValueError(f"`estimator` is for a model with {est_prob.model.nx} states, the controller's has "
                         f"{prob.model.nx}")


def check_integral_gain(integral_gain):
    """Public-boundary check: a finite scalar >= 0."""
    if _checks.is_concrete(integral_gain):
        a = np.asarray(integral_gain, dtype=np.float64)
        if a.ndim != 0 or not np.isfinite(a) or a < 0:
            raise ValueError(f"`integral_gain` must be a finite number >= 0, got {integral_gain!r}")


@partial(jax.jit, static_argnames=("steps", "light", "fallback"))
def _simulate_jit(ctrl, x0, u_ref, y_ref, theta_plant, key, noise_std, integral_gain, estimator, *, steps, light,
                  fallback):
    return simulate_core(ctrl, x0, u_ref, y_ref, theta_plant, key, noise_std, steps=steps, light=light,
                         fallback=fallback, integral_gain=integral_gain, estimator=estimator)


def simulate_core(ctrl, x0, u_ref, y_ref, theta_plant, key, noise_std, *, steps, light=None, fallback="nonfinite",
                  integral_gain=0.0, estimator=None):
    """The traced closed loop (no checks): ``lax.scan`` over samples."""
    prob = ctrl.prob
    model = prob.model
    Np, Ts = prob.Np, prob.Ts
    idx = jnp.arange(steps)[:, None] + jnp.arange(Np)[None, :]
    U_ref, Y_ref = u_ref[idx], y_ref[idx]
    y_tail = () if model.ny == 1 else (model.ny,)
    noise = noise_std * jax.random.normal(key, (steps,) + y_tail, dtype=jnp.float64)
    ts = Ts * jnp.arange(steps + 1, dtype=jnp.float64)
    mi = model.measured_output_index

    span = jnp.maximum(jnp.abs(prob.u_max - prob.u_min), 1.0)
    # target of the output measured at sample k is y_ref[k-1] (none at k = 0)
    y_target = jnp.concatenate([y_ref[:1], y_ref[:steps - 1]])

    def body(carry, inp):
        x, warm, z, u_prev, est = carry
        k, e, ur, yr, yt = inp
        y = model.output(x) + e
        if estimator is None:
            if mi is None:  # state feedback: the noise enters only the recorded measurement
                x_meas = x
            else:
                x_meas = x.at[mi if isinstance(mi, int) else jnp.asarray(mi)].set(y)
        else:  # soft sensor: propagate with the last applied input (not before the first sample), then correct
            pred = estimator.predict(est, u_prev)
            est = jax.tree_util.tree_map(lambda a, b: jnp.where(k > 0, a, b), pred, est)
            est = estimator.update(est, y)
            x_meas = est.x
        # integral action with conditional integration (frozen while the last input is saturated)
        saturated = jnp.any((u_prev <= prob.u_min + 1e-9 * span) | (u_prev >= prob.u_max - 1e-9 * span))
        z = z + jnp.where((k > 0) & ~saturated, Ts * (yt - y), 0.0)
        shift = integral_gain * z
        sol = ctrl.solve_core(x_meas, ur, yr + shift, None, warm, u_prev)
        u = sol.u[0]
        if fallback == "unconverged":
            u = jnp.where(sol.converged, u, jnp.clip(ur[0], prob.u_min, prob.u_max))
        x_next = step_sample(model.rhs, x, u, prob.w, theta_plant, prob.Td, prob.n_sub, t0=ts[k], light=light)
        return (x_next, sol, z, u, est), (x_next, u, y, sol, shift, x_meas)

    # the warm start of sample 0: the controller's own initial "previous solution"
    # (Controller.init_warm: its shift is the reference window up to its last entry)
    warm0 = ctrl.init_warm(U_ref[0])
    # rematerialise each sample in reverse mode (tuning): keeps gradient memory O(steps * state)
    # instead of storing every solver intermediate of every sample; no effect on the forward pass
    body = jax.checkpoint(body)
    z0 = jnp.zeros(y_tail, jnp.float64)
    est0 = None if estimator is None else estimator.init()
    carry0 = (x0, warm0, z0, jnp.clip(u_ref[0], prob.u_min, prob.u_max).astype(jnp.float64), est0)
    _, (xs, us, ys, info, shifts, seen) = lax.scan(body, carry0, (jnp.arange(steps), noise, U_ref, Y_ref, y_target))
    x_all = jnp.concatenate([x0[None], xs])
    err = jax.vmap(model.output)(xs) - y_ref[:steps]
    return Trajectory(ts, x_all, us, ys, y_ref[:steps], u_ref[:steps], err, info, shifts, seen)
