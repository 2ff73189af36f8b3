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

Plant health, always recorded: per sample ``plant_ok`` (the plant step ended
finite, inside the model's physical region ``state_lower`` / ``state_strict``,
and, for the adaptive plant, the solver succeeded), ``plant_status`` (why not,
:data:`PLANT_MESSAGES`) and ``plant_err`` (how far the plant step can be
trusted, see :class:`Trajectory`). ``plant="adaptive"`` integrates the plant with
an implicit adaptive solver (``diffrax.Kvaerno5``, error-controlled) instead of
the paper's fixed-step RK4, which can go unstable for fast-uptake plants.

Faults (:mod:`lrmpc_jax.faults`): ``measurement_faults`` (missing samples,
outliers, bias, drift, a stuck sensor) and ``actuator_faults`` (saturation, rate
limit, stuck actuator, one-sample delay). ``Trajectory.y`` is what arrived (NaN
where missing), ``y_used`` what the controller acted on (never NaN), ``u_cmd``
the controller's command and ``u`` the input the plant applied; ``flags`` the
per-sample fault record. Without faults ``u_cmd == u``, ``y_used == y`` and every
flag is False.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _checks, program_store
from .compile_options import FAST_COMPILE, at_top_level
from .faults import FaultFlags, check_faults
from .integrate import adaptive_sample, step_sample
from .solvers import remat

__all__ = ["Trajectory", "simulate", "check_estimator", "check_integral_gain", "check_plant", "simulate_core",
    "PLANT_MESSAGES"]

#: ``Trajectory.plant_status`` codes
PLANT_MESSAGES = {
    0: "healthy: finite, physical (and, for the adaptive plant, the solver met its tolerances)",
    1: "the adaptive plant solver reached `plant_max_steps` within the sample",
    2: "the plant state became non-finite (NaN/inf)",
    3: "the plant state left the physical region (the model's state_lower / state_strict)",
    4: "the adaptive plant solver failed (step size or implicit stage solves)",
}


class Trajectory(NamedTuple):
    """Closed-loop trajectory (add a leading run axis under vmap/Monte-Carlo).

    Attributes:
        t: [steps+1] sample times (the model's time unit).
        x: [steps+1, nx] plant states.
        u: [steps] inputs the plant applied (after any actuator faults).
        y: [steps] measured outputs that arrived (noisy; with measurement faults: biased,
            outliers, NaN where missing).
        y_ref: [steps] output reference for x[1:], i.e. ``y_ref[k]`` targets ``x[k+1]``.
        u_ref: [steps] input reference at each sample.
        error: [steps] tracking error output(x[k+1]) - y_ref[k].
        info: the controller's solution pytree stacked over samples.
        y_ref_shift: [steps] integral-action shift added to the controller's output
            reference at each sample (zeros without integral action).
        x_seen: [steps, nx] the state the controller was given at each sample: the
            measured output with the other states exact, or the estimator's estimate.
        u_cmd: [steps] the controller's commanded inputs (after the fallback policy);
            equal to ``u`` without actuator faults.
        y_used: [steps] the measurement the controller (or its estimator) acted on: ``y``,
            the last valid one held where ``y`` is missing, or, with an estimator, its
            predicted output where the measurement was missing or rejected. Never NaN.
        flags: :class:`~lrmpc_jax.faults.FaultFlags`, each [steps] bool.
        plant_ok: [steps] bool, the plant step to ``x[k+1]`` is healthy (``plant_status == 0``).
        plant_err: [steps] estimated relative error of the plant step,
            ``max_i |e_i| / (|x[k+1]_i| + 1e-6)``. RK4 plant: ``e = n_sub * 16/15 *
            (one Td step - two Td/2 steps)`` from the sample's start (a Richardson
            estimate of the local error times the number of steps; 12 extra right-hand
            side evaluations, 6 % of the sample step); it grows by orders of magnitude
            when the RK4 step nears its stability limit at a sample's start (an instability
            that develops within one sample from a tame start is caught by ``plant_ok``
            only). Computed after the loop, vectorised over the samples. Adaptive plant: 0 where the
            solver met its tolerances (its error control bounds the local error by
            ``plant_rtol`` / ``plant_atol``), ``inf`` where it failed. Reported, not
            part of ``plant_ok``.
        plant_status: [steps] int32 code (:data:`PLANT_MESSAGES`).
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
    u_cmd: Any
    y_used: Any
    flags: Any
    plant_ok: Any
    plant_err: Any
    plant_status: Any


def _as_sequence(name, v, n, width=1):
    """A reference sequence of ``n`` samples: [n] (width 1) or [n, width].

    A scalar (or, for width > 1, a [width] vector) is a constant sequence;
    a sequence is checked."""
    shape = (n,) if width == 1 else (n, width)
    if _checks.is_concrete(v):
        return jnp.asarray(sequence_np(name, v, n, width))
    v = jnp.asarray(v, jnp.float64)
    return jnp.broadcast_to(v, shape) if v.ndim < len(shape) else v


def sequence_np(name, v, n, width=1):
    """:func:`_as_sequence` of a concrete value, in NumPy (checked, float64)."""
    shape = (n,) if width == 1 else (n, width)
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0 or (width > 1 and a.shape == (width,)):
        a = np.broadcast_to(a, shape)
    return _checks.check_array(name, a, shape)


def simulate(ctrl, x0, u_ref, y_ref, *, steps: int, theta_plant=None, light: Optional[Callable] = None,
             key=None, noise_std=0.1, fallback: str = "nonfinite", integral_gain=0.0,
             estimator=None, plant: str = "rk4", plant_rtol=1e-8, plant_atol=1e-10, plant_max_steps: int = 2000,
             measurement_faults=None, actuator_faults=None) -> Trajectory:
    """Simulate one closed loop of ``steps`` samples (jit- and vmap-able).

    Args:
        ctrl: an MPC controller (NMPC, RNMPC, LRMPC, ...).
        x0: [nx] initial plant state.
        u_ref, y_ref: reference sequences of ``steps + Np`` samples ([steps + Np] for one
            input/output, else [steps + Np, nu] / [steps + Np, ny]; sample k sees
            [k, k+Np)), or constants (a scalar, or one [nu] / [ny] vector).
        steps: number of samples (static).
        theta_plant: [ntheta] plant parameters (default theta_nom).
        light: ``None`` (the plant uses the model's w) or a function ``t -> I`` replacing the
            last exogenous input ``w[-1]`` at every RK4 stage. A pytree profile such as
            :class:`lrmpc_jax.DayNightLight` is a traced argument (changing its numbers does not
            recompile); a plain function is static (each distinct one compiles its own loop).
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
            run inside the loop). With several outputs and measurement faults it corrects with
            the outputs that arrived (``update(state, y, valid=mask)`` where the filter takes
            a ``valid`` mask, as lj.EKF does; otherwise the missing entries are its predicted
            outputs), and its innovation gate accepts or rejects a sample as a whole
            (``flags.rejected`` is then set on each output that arrived).
        plant: ``"rk4"`` (default: the paper's fixed-step RK4 with ``prob.Td``) or
            ``"adaptive"`` (``diffrax.Kvaerno5`` with ``PIDController(plant_rtol,
            plant_atol)`` over each sample, input held, at most ``plant_max_steps``
            steps per sample; a failure is recorded in ``plant_status``, never raised).
        plant_rtol, plant_atol: tolerances of the adaptive plant (traced).
        plant_max_steps: step limit per sample of the adaptive plant (static).
        measurement_faults: ``None`` or :class:`~lrmpc_jax.faults.MeasurementFaults`.
        actuator_faults: ``None`` or :class:`~lrmpc_jax.faults.ActuatorFaults`.
            The random faults are drawn from ``key`` (see :mod:`lrmpc_jax.faults`).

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
    plant_max_steps = check_plant(plant, plant_rtol, plant_atol, plant_max_steps)
    mf, af = check_faults(measurement_faults, actuator_faults, prob)
    key = jax.random.PRNGKey(0) if key is None else key
    plant_kw = {} if plant == "rk4" else dict(plant=plant, plant_tol=(jnp.asarray(plant_rtol, jnp.float64),
                                                                     jnp.asarray(plant_atol, jnp.float64)),
                                              plant_max_steps=plant_max_steps)
    if mf is not None or af is not None:
        plant_kw.update(faults=(mf, af))
    light, light_traced = split_light(light)
    run = _simulate_jit if at_top_level() else _simulate_jit_nested
    return program_store.call(run, ctrl, jnp.asarray(x0, jnp.float64), u_ref, y_ref,
                              jnp.asarray(theta_plant, jnp.float64), key, jnp.asarray(noise_std, jnp.float64),
                              jnp.asarray(integral_gain, jnp.float64), estimator, light_traced,
                              steps=int(steps), light=light, fallback=fallback, **plant_kw)


def split_light(light, as_numpy=False):
    """``(static, traced)``: a plain function ``t -> I`` is a static argument of the jitted loop
    (each distinct function compiles its own); a pytree profile with numeric leaves (e.g.
    :class:`lrmpc_jax.DayNightLight`) is traced, its leaves as float64 arrays (NumPy ones with
    ``as_numpy``), so profiles that differ only in their numbers share one program."""
    if light is None:
        return None, None
    leaves = jax.tree_util.tree_leaves(light)
    if leaves and all(isinstance(a, (int, float, np.ndarray, np.generic, jax.Array)) for a in leaves):
        conv = (lambda a: np.asarray(a, np.float64)) if as_numpy else (lambda a: jnp.asarray(a, jnp.float64))
        return None, jax.tree_util.tree_map(conv, light)
    return light, None


def check_plant(plant, plant_rtol, plant_atol, plant_max_steps):
    """Public-boundary check of the plant integrator options; returns ``plant_max_steps`` as an int."""
    if plant not in ("rk4", "adaptive"):
        raise ValueError(f"`plant` must be 'rk4' or 'adaptive', got {plant!r}")
    for name, v in (("plant_rtol", plant_rtol), ("plant_atol", plant_atol)):
        if _checks.is_concrete(v):
            a = np.asarray(v, dtype=np.float64)
            if a.ndim != 0 or not np.isfinite(a) or a <= 0:
                raise ValueError(f"`{name}` must be a finite number > 0, got {v!r}")
    if not isinstance(plant_max_steps, (int, np.integer)) or isinstance(plant_max_steps, bool) or plant_max_steps < 1:
        raise ValueError(f"`plant_max_steps` must be an integer >= 1, got {plant_max_steps!r}")
    return int(plant_max_steps)


def check_estimator(estimator, prob):
    """Public-boundary check: None or an object with init/predict/update on the same model."""
    if estimator is None:
        return
    for m in ("init", "predict", "update"):
        if not callable(getattr(estimator, m, None)):
            raise ValueError(f"`estimator` must be None or a filter with init/predict/update (e.g. lj.EKF), "
                             f"got {type(estimator).__name__}")
    est_prob = getattr(estimator, "prob", None)
    if est_prob is not None and est_prob.model.nx != prob.model.nx:
        raise ValueError(f"`estimator` is for a model with {est_prob.model.nx} states, the controller's has "
                         f"{prob.model.nx}")
    if est_prob is not None and est_prob.model.ny != prob.model.ny:
        raise ValueError(f"`estimator` is for a model with {est_prob.model.ny} outputs, the controller's has "
                         f"{prob.model.ny}")


def check_integral_gain(integral_gain):
    """Public-boundary check: a finite scalar >= 0."""
    if _checks.is_concrete(integral_gain):
        a = np.asarray(integral_gain, dtype=np.float64)
        if a.ndim != 0 or not np.isfinite(a) or a < 0:
            raise ValueError(f"`integral_gain` must be a finite number >= 0, got {integral_gain!r}")


def _simulate(ctrl, x0, u_ref, y_ref, theta_plant, key, noise_std, integral_gain, estimator, light_traced, *,
              steps, light, fallback, plant="rk4", plant_tol=(1e-8, 1e-10), plant_max_steps=2000,
              faults=(None, None)):
    light = light if light_traced is None else light_traced
    return simulate_core(ctrl, x0, u_ref, y_ref, theta_plant, key, noise_std, steps=steps, light=light,
                         fallback=fallback, integral_gain=integral_gain, estimator=estimator, plant=plant,
                         plant_tol=plant_tol, plant_max_steps=plant_max_steps, faults=faults)


_SIM_STATIC = ("steps", "light", "fallback", "plant", "plant_max_steps")
#: ``simulate`` at top level: one closed loop, compiled with the fast-compiling emitters
#: (lrmpc_jax.compile_options); ``_simulate_jit_nested`` inside a user's jit/vmap/grad
_simulate_jit = program_store.jit(_simulate, static_argnames=_SIM_STATIC, compiler_options=FAST_COMPILE)
_simulate_jit_nested = jax.jit(_simulate, static_argnames=_SIM_STATIC)


def _takes_valid(estimator):
    """The estimator's ``update`` takes a ``valid`` mask of the measured outputs (as lj.EKF's does)."""
    try:
        return "valid" in inspect.signature(estimator.update).parameters
    except (TypeError, ValueError):
        return False


def _physical(model, x):
    """The state is finite and inside the model's physical region (traced bools)."""
    finite = jnp.all(jnp.isfinite(x))
    if not model.state_lower:
        return finite, jnp.asarray(True)
    lo = np.asarray(model.state_lower, np.float64)
    strict = np.asarray(model.state_strict or (False,) * model.nx)
    ok = jnp.where(jnp.asarray(strict), x > lo, x >= lo)
    return finite, jnp.all(ok | jnp.isnan(x))


def simulate_core(ctrl, x0, u_ref, y_ref, theta_plant, key, noise_std, *, steps, light=None, fallback="nonfinite",
                  integral_gain=0.0, estimator=None, plant="rk4", plant_tol=(1e-8, 1e-10), plant_max_steps=2000,
                  faults=(None, None)):
    """The traced closed loop (no checks): ``lax.scan`` over samples.

    ``plant_tol`` = (rtol, atol) of the adaptive plant; ``faults`` = (MeasurementFaults,
    ActuatorFaults) as resolved by :func:`lrmpc_jax.faults.check_faults` (or ``None`` each)."""
    mf, af = faults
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

    flags_off = FaultFlags(*(jnp.zeros(y_tail, bool),) * 4, *(jnp.zeros((), bool),) * 3)
    if mf is not None:  # the random faults, from the run's noise key (common random numbers)
        fr = (jax.random.uniform(jax.random.fold_in(key, 101), (steps,) + y_tail, jnp.float64),
              jax.random.uniform(jax.random.fold_in(key, 102), (steps,) + y_tail, jnp.float64),
              jax.random.rademacher(jax.random.fold_in(key, 103), (steps,) + y_tail, jnp.float64))
    else:
        fr = None

    def measure(x, k, e, fr_k, fs):
        """(y arrived, y sensor before spikes/missing, flags) of sample k."""
        y = model.output(x) + e
        if mf is None:
            return y, y, flags_off
        y_sensor = y + mf.bias + mf.drift * ts[k]
        sensor_stuck = jnp.broadcast_to(k > mf.stuck_from, y_tail)
        y_sensor = jnp.where(sensor_stuck, fs[1], y_sensor)
        spike = fr_k[1] < mf.p_spike
        missing = fr_k[0] < mf.p_missing
        y_arr = jnp.where(missing, jnp.nan, y_sensor + jnp.where(spike, mf.spike_size * fr_k[2], 0.0))
        return y_arr, y_sensor, flags_off._replace(missing=missing, spike=spike, sensor_stuck=sensor_stuck)

    def actuate(u_cmd, u_prev, k, fs):
        """(applied input, flags) of sample k."""
        if af is None:
            return u_cmd, {}
        uc = jnp.where(af.delay == 1, fs[2], u_cmd)
        u_sat = jnp.clip(uc, af.u_min, af.u_max)
        u_rl = jnp.clip(u_sat, u_prev - af.rate_max, u_prev + af.rate_max)
        stuck = (k >= af.stuck_from) & (k < af.stuck_until)
        u = jnp.where(stuck, jnp.where(jnp.isnan(af.stuck_value), u_prev, af.stuck_value), u_rl)
        u = jnp.asarray(u, jnp.float64).reshape(jnp.shape(u_cmd))
        return u, dict(saturated=jnp.any(u_sat != uc) & ~stuck, rate_limited=jnp.any(u_rl != u_sat) & ~stuck,
                       actuator_stuck=stuck)

    def plant_step(x, u, k):
        """(x_next, solver code or None) of the plant over sample k."""
        if plant == "rk4":
            return step_sample(model.rhs, x, u, prob.w, theta_plant, prob.Td, prob.n_sub, t0=ts[k], light=light), None
        x_next, code, _ = adaptive_sample(model.rhs, x, u, prob.w, theta_plant, ts[k], Ts, light=light,
                                          rtol=plant_tol[0], atol=plant_tol[1], max_steps=plant_max_steps, dt0=prob.Td)
        return x_next, code

    def rk4_error(x, u, x_next, t0):
        """Relative Richardson estimate of the RK4 sample step's error (see ``Trajectory.plant_err``)."""
        a = step_sample(model.rhs, x, u, prob.w, theta_plant, prob.Td, 1, t0=t0, light=light)
        b = step_sample(model.rhs, x, u, prob.w, theta_plant, 0.5 * prob.Td, 2, t0=t0, light=light)
        e = (prob.n_sub * 16.0 / 15.0) * jnp.abs(a - b)
        err = jnp.max(e / (jnp.abs(x_next) + 1e-6))
        return jnp.where(jnp.isnan(err), jnp.inf, err)

    gated = estimator is not None and getattr(estimator, "gate", None) is not None
    faulty = mf is not None or af is not None or gated  # record the fault path inside the loop

    def body(carry, inp):
        x, warm, z, u_prev, est, fs = carry  # fs: (y held, y sensor before, u_cmd before) for the faults
        k, e, ur, yr, yt, fr_k = inp
        y, y_sensor, flags = measure(x, k, e, fr_k, fs)
        y_used = y
        if mf is not None and estimator is None:
            y_used = jnp.where(flags.missing, fs[0], y)
        if estimator is None:
            if mi is None:  # state feedback: the noise enters only the recorded measurement
                x_meas = x
            else:
                x_meas = x.at[mi if isinstance(mi, int) else jnp.asarray(mi)].set(y_used)
        else:  # soft sensor: propagate with the last applied input (not before the first sample), then correct
            pred = estimator.predict(est, u_prev)
            est = jax.tree_util.tree_map(lambda a, b: jnp.where(k > 0, a, b), pred, est)
            if mf is None and getattr(estimator, "gate", None) is None:
                est = estimator.update(est, y)
            elif model.ny == 1:
                y_pred = model.output(est.x)
                y_safe = jnp.where(flags.missing, y_pred, y) if mf is not None else y
                upd = estimator.update(est, y_safe)
                skip = flags.missing if mf is not None else jnp.asarray(False)
                rejected = jnp.asarray(getattr(upd, "rejected", False)) & ~skip
                est = jax.tree_util.tree_map(lambda a, b: jnp.where(skip, a, b), est, upd)
                y_used = jnp.where(skip | rejected, y_pred, y_safe)
                flags = flags._replace(rejected=rejected)
            else:  # several outputs: each may be missing; the gate accepts or rejects the sample as a whole
                y_pred = model.output(est.x)
                missing = flags.missing if mf is not None else jnp.zeros(y_tail, bool)
                y_safe = jnp.where(missing, y_pred, y)  # a filter without `valid` sees a zero innovation there
                if mf is not None and _takes_valid(estimator):
                    upd = estimator.update(est, y_safe, valid=~missing)
                else:
                    upd = estimator.update(est, y_safe)
                skip = jnp.all(missing)
                rejected = jnp.asarray(getattr(upd, "rejected", False)) & ~skip & ~missing  # [ny]
                est = jax.tree_util.tree_map(lambda a, b: jnp.where(skip, a, b), est, upd)
                y_used = jnp.where(missing | rejected, y_pred, y_safe)
                flags = flags._replace(rejected=rejected)
            x_meas = est.x
        # integral action with conditional integration (frozen while the last input is saturated)
        saturated = jnp.any((u_prev <= prob.u_min + 1e-9 * span) | (u_prev >= prob.u_max - 1e-9 * span))
        z = z + jnp.where((k > 0) & ~saturated, Ts * (yt - y_used), 0.0)
        shift = integral_gain * z
        sol = ctrl.solve_core(x_meas, ur, yr + shift, None, warm, u_prev)
        u_cmd = sol.u[0]
        if fallback == "unconverged":
            u_cmd = jnp.where(sol.converged, u_cmd, jnp.clip(ur[0], prob.u_min, prob.u_max))
        u, aflags = actuate(u_cmd, u_prev, k, fs)
        flags = flags._replace(**aflags)
        x_next, pcode = plant_step(x, u, k)
        fs = (y_used, y_sensor, u_cmd) if (mf is not None or af is not None) else fs
        out = (x_next, u, y, sol, shift, x_meas)  # the paper's loop records these only (speed)
        if faulty:
            out += ((u_cmd, y_used, flags),)
        if pcode is not None:
            out += (pcode,)
        return (x_next, sol, z, u, est, fs), out

    # the warm start of sample 0: the controller's own initial "previous solution"
    # (Controller.init_warm: its shift is the reference window up to its last entry)
    warm0 = ctrl.init_warm(U_ref[0])
    # rematerialise each sample in reverse mode (tuning): keeps gradient memory O(steps * state)
    # instead of storing every solver intermediate of every sample, except the results of the
    # solvers' searches (lrmpc_jax.solvers.remat: not run again backwards); no effect on the forward pass
    body = jax.checkpoint(body, policy=remat.POLICY)
    z0 = jnp.zeros(y_tail, jnp.float64)
    est0 = None if estimator is None else estimator.init()
    u0 = jnp.clip(u_ref[0], prob.u_min, prob.u_max).astype(jnp.float64)
    if mf is not None or af is not None:
        y0 = jnp.asarray(model.output(x0), jnp.float64)
        fs0 = (y0, y0, u0)  # before the first sample: the initial state's output, the initial input
    else:
        fs0 = None
    carry0 = (x0, warm0, z0, u0, est0, fs0)
    _, (xs, us, ys, info, shifts, seen, *extra) = lax.scan(
        body, carry0, (jnp.arange(steps), noise, U_ref, Y_ref, y_target, fr))
    x_all = jnp.concatenate([x0[None], xs])
    if faulty:
        u_cmd, y_used, flags = extra.pop(0)
    else:
        u_cmd, y_used = us, ys
        fm, fa = jnp.zeros((steps,) + y_tail, bool), jnp.zeros((steps,), bool)
        flags = FaultFlags(fm, fm, fm, fm, fa, fa, fa)
    # plant health, vectorised over the samples after the loop (keeps the loop as fast as the paper's)
    finite, physical = jax.vmap(lambda v: _physical(model, v))(xs)
    if plant == "rk4":
        p_err = jax.vmap(rk4_error)(x_all[:-1], us, xs, ts[:-1])
        code = jnp.zeros((steps,), jnp.int32)
    else:
        code = extra.pop(0)
        p_err = jnp.where(code == 0, 0.0, jnp.inf)
        code = jnp.where(code == 0, 0, jnp.where(code == 1, 1, 4)).astype(jnp.int32)
    p_status = jnp.where(code != 0, code, jnp.where(~finite, 2, jnp.where(~physical, 3, 0))).astype(jnp.int32)
    p_ok = p_status == 0
    err = jax.vmap(model.output)(xs) - y_ref[:steps]
    return Trajectory(ts, x_all, us, ys, y_ref[:steps], u_ref[:steps], err, info, shifts, seen, u_cmd, y_used, flags,
                      p_ok, p_err, p_status)
