"""Measurement and actuator faults of a closed loop (``lj.simulate`` / ``lj.monte_carlo``).

Two fault specifications, plain pytrees (``NamedTuple``) whose entries are
traced inside the loop (changing a probability or a bias does not recompile):

* :class:`MeasurementFaults`: what the sensor delivers instead of the noisy
  output. Per sample k, in this order::

      y_sensor = output(x_k) + noise_k + bias + drift * t_k
      y_sensor = y_sensor[stuck_from]            for k > stuck_from (stuck sensor)
      y_arrived = y_sensor + spike_size * s_k    with probability p_spike (s_k = +-1)
      y_arrived = NaN                            with probability p_missing

  A missing sample (NaN) never reaches the controller: without an estimator it
  gets the last valid measurement (held; before the first one, the output of the
  initial state ``x0``); with an estimator (:class:`~lrmpc_jax.estimate.EKF`) the
  filter predicts without updating. Outliers pass unless the EKF has an
  innovation gate (``EKF.default(prob, gate=...)``), which then rejects them.

* :class:`ActuatorFaults`: what the plant applies instead of the controller's
  command ``u_cmd``. Per sample, in this order::

      u = u_cmd[k - 1] if delay == 1 else u_cmd[k]       (u_cmd[-1]: the loop's initial input)
      u = clip(u, u_min, u_max)                          (narrower saturation)
      u = clip(u, u_applied[k-1] - rate_max, u_applied[k-1] + rate_max)   (rate limit per sample)
      u = stuck_value (or u_applied[k-1] when None)      for stuck_from <= k < stuck_until

  The plant integrates with the applied ``u``; the controller's next ``u_prev``
  (its input-rate penalty, the integral action's anti-windup) is that applied
  input, and ``Trajectory.u`` records it (``Trajectory.u_cmd`` the command).

The random faults (missing samples, spikes and their signs) are drawn from the
run's measurement-noise key (``jax.random.fold_in(key, 101..103)``), so a
Monte-Carlo fault study is reproducible from its key and independent of the
noise itself; the draws are uniforms compared with the probabilities, so a
larger ``p_missing`` only adds missing samples (common random numbers).

Times (``stuck_from``, ``stuck_until``) are sample indices; ``inf`` (default)
means never. Build the specs with keyword arguments; :func:`check_faults` (called
by ``simulate`` and ``monte_carlo``) validates them against the problem and raises
a ``ValueError`` naming the argument.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Optional

import jax.numpy as jnp
import numpy as np

from . import _checks

__all__ = ["MeasurementFaults", "ActuatorFaults", "FaultFlags", "check_faults"]


class MeasurementFaults(NamedTuple):
    """Sensor faults (see the module docstring for the order they act in).

    Attributes:
        p_missing: probability in [0, 1] that a sample's measurement is missing (NaN).
        p_spike: probability in [0, 1] of an outlier of size ``spike_size`` (random sign).
        spike_size: outlier magnitude (output units, >= 0).
        bias: constant offset of the sensor (a scalar, or [ny]).
        drift: sensor drift per unit time (offset ``drift * t_k``; a scalar or [ny]).
        stuck_from: sample index after which the sensor repeats its reading at
            ``stuck_from`` (``None``/``inf``: never).
    """

    p_missing: Any = 0.0
    p_spike: Any = 0.0
    spike_size: Any = 0.0
    bias: Any = 0.0
    drift: Any = 0.0
    stuck_from: Any = None


class ActuatorFaults(NamedTuple):
    """Actuator faults (see the module docstring for the order they act in).

    Attributes:
        u_min, u_max: saturation of the actuator (``None``: none beyond the controller's
            own bounds); scalars or [nu].
        rate_max: largest change of the applied input per sample (>= 0; ``inf``: none).
        stuck_from, stuck_until: the actuator is stuck for samples
            ``stuck_from <= k < stuck_until`` (``inf``: never / for ever).
        stuck_value: the input applied while stuck (``None``: the last applied input
            before it stuck).
        delay: 0 or 1: the plant applies the command of the previous sample.
    """

    u_min: Any = None
    u_max: Any = None
    rate_max: Any = math.inf
    stuck_from: Any = math.inf
    stuck_until: Any = math.inf
    stuck_value: Any = None
    delay: Any = 0


class FaultFlags(NamedTuple):
    """Per-sample fault record of a closed loop, each [steps] bool (all False without faults).

    Attributes:
        missing: the measurement was missing (NaN arrived).
        spike: an outlier was added to the measurement.
        sensor_stuck: the sensor repeated an earlier reading.
        rejected: the estimator's innovation gate rejected the measurement.
        saturated: the actuator's saturation changed the input.
        rate_limited: the actuator's rate limit changed the input.
        actuator_stuck: the actuator was stuck.
    """

    missing: Any
    spike: Any
    sensor_stuck: Any
    rejected: Any
    saturated: Any
    rate_limited: Any
    actuator_stuck: Any


def no_flags(shape=()):
    """A :class:`FaultFlags` with every entry False (of ``shape``)."""
    f = jnp.zeros(shape, bool)
    return FaultFlags(f, f, f, f, f, f, f)


def _value(name, v, shape, *, lo=None, hi=None, allow_inf=False, default=None):
    """A checked float64 array broadcastable to ``shape`` (a scalar or exactly ``shape``)."""
    if v is None:
        v = default
    if not _checks.is_concrete(v):
        return jnp.asarray(v, jnp.float64)
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"`{name}` must be a number, got {v!r}") from None
    if a.ndim != 0 and a.shape != shape:
        raise ValueError(f"`{name}` must be a scalar{'' if shape == () else f' or have shape {shape}'}, got shape {a.shape}")
    if np.any(np.isnan(a)) or (not allow_inf and not np.all(np.isfinite(a))):
        raise ValueError(f"`{name}` must be {'a number (no NaN)' if allow_inf else 'finite'}, got {v!r}")
    if lo is not None and np.any(a < lo):
        raise ValueError(f"`{name}` must be >= {lo}, got {v!r}")
    if hi is not None and np.any(a > hi):
        raise ValueError(f"`{name}` must be <= {hi}, got {v!r}")
    return jnp.asarray(a)


def check_faults(measurement_faults: Optional[MeasurementFaults], actuator_faults: Optional[ActuatorFaults], prob):
    """Validate the fault specs against ``prob`` and resolve their defaults (``None`` -> no limit).

    Returns:
        (measurement_faults, actuator_faults) with float64 array entries (or ``None``).

    Raises:
        ValueError: naming the argument (``measurement_faults.p_missing``, ...): a
            probability outside [0, 1], a NaN, a negative size, a delay other than 0 or 1,
            a shape other than a scalar or the model's [ny] / [nu], or not a spec at all.
    """
    ny, nu = prob.model.ny, prob.model.nu
    mf = af = None
    if measurement_faults is not None:
        if not isinstance(measurement_faults, MeasurementFaults):
            raise ValueError(f"`measurement_faults` must be None or lj.MeasurementFaults, "
                             f"got {type(measurement_faults).__name__}")
        m, n = measurement_faults, "measurement_faults."
        ys = () if ny == 1 else (ny,)
        mf = MeasurementFaults(
            p_missing=_value(n + "p_missing", m.p_missing, (), lo=0.0, hi=1.0),
            p_spike=_value(n + "p_spike", m.p_spike, (), lo=0.0, hi=1.0),
            spike_size=_value(n + "spike_size", m.spike_size, ys, lo=0.0),
            bias=_value(n + "bias", m.bias, ys),
            drift=_value(n + "drift", m.drift, ys),
            stuck_from=_value(n + "stuck_from", m.stuck_from, (), lo=0.0, allow_inf=True, default=math.inf))
    if actuator_faults is not None:
        if not isinstance(actuator_faults, ActuatorFaults):
            raise ValueError(f"`actuator_faults` must be None or lj.ActuatorFaults, "
                             f"got {type(actuator_faults).__name__}")
        a, n = actuator_faults, "actuator_faults."
        us = () if nu == 1 else (nu,)
        u_min = _value(n + "u_min", a.u_min, us, allow_inf=True, default=-math.inf)
        u_max = _value(n + "u_max", a.u_max, us, allow_inf=True, default=math.inf)
        if _checks.is_concrete(u_min, u_max) and np.any(np.asarray(u_min) > np.asarray(u_max)):
            raise ValueError(f"`actuator_faults.u_min` must be <= `actuator_faults.u_max`, got {a.u_min!r} > {a.u_max!r}")
        stuck_value = a.stuck_value
        if stuck_value is None:
            stuck_value = jnp.full((), jnp.nan)  # internal: hold the last applied input
        else:
            stuck_value = _value(n + "stuck_value", stuck_value, us)
        delay = a.delay
        if _checks.is_concrete(delay):
            d = np.asarray(delay)
            if d.ndim != 0 or not np.isfinite(d) or d not in (0, 1):
                raise ValueError(f"`actuator_faults.delay` must be 0 or 1 (samples), got {delay!r}")
        af = ActuatorFaults(
            u_min=u_min, u_max=u_max,
            rate_max=_value(n + "rate_max", a.rate_max, us, lo=0.0, allow_inf=True),
            stuck_from=_value(n + "stuck_from", a.stuck_from, (), lo=0.0, allow_inf=True, default=math.inf),
            stuck_until=_value(n + "stuck_until", a.stuck_until, (), lo=0.0, allow_inf=True, default=math.inf),
            stuck_value=stuck_value,
            delay=jnp.asarray(delay, jnp.int32))
    return mf, af
