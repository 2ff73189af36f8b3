"""A soft sensor: extended Kalman filter of the full state from the noisy output (the paper's section 7).

The paper's controllers see the whole state [X, Q, S] while only X is measured
online in practice. :class:`EKF` estimates it from the noisy output with the
controllers' own prediction model (the one-sample RK4 map g at theta_nom and the
model's w):

    predict:  x- = g(x+, u),  P- = A P+ A^T + Q_w,   A = dg/dx  (``jax.jacfwd``)
    update:   K = P- H^T / (H P- H^T + r),  x+ = x- + K (y - h(x-)),
              P+ = (I - K H) P- (I - K H)^T + r K K^T   (Joseph form),  H = dh/dx

after which x+ is projected onto the model's physical region (``state_lower``;
strict limits are kept a relative 1e-9 inside). With an innovation gate
(``gate = g``, a chi-square threshold with one degree of freedom, e.g. 9 for
3 sigma) a measurement whose normalised innovation ``(y - h(x-))^2 / (H P- H^T + r)``
exceeds ``g`` is rejected: the state stays the prediction and ``rejected`` is set
(outlier rejection; ``gate=None``, the default, accepts everything). Pure functions on an
:class:`EKFState` pytree, so a filter runs inside ``lax.scan`` and vmaps over
Monte-Carlo runs; ``ok`` reports a non-finite step instead of raising. Use it in
a closed loop with ``lj.simulate(..., estimator=lj.EKF.default(prob))``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from .integrate import step_sample

__all__ = ["EKFState", "EKF"]


class EKFState(NamedTuple):
    """Filter state: x [nx] estimate, P [nx, nx] covariance, innovation (last y - h(x-)),
    ok (every step so far finite), rejected (the innovation gate rejected the last measurement)."""

    x: Any
    P: Any
    innovation: Any
    ok: Any
    rejected: Any = False


@dataclasses.dataclass(frozen=True)
class EKF:
    """Extended Kalman filter on the problem's prediction model (see the module docstring).

    Attributes:
        prob: the :class:`~lrmpc_jax.problem.Problem` (model, theta_nom, w, Td, n_sub).
        process_cov: [nx, nx] process-noise covariance per sample (PSD).
        meas_var: measurement-noise variance of the output (> 0).
        x0: [nx] prior mean; P0: [nx, nx] prior covariance (PD).
        gate: ``None`` (default: no gate) or the chi-square threshold (> 0) of the
            innovation gate (traced: changing it does not recompile a loop).

    Build it with :meth:`EKF.default` or :meth:`EKF.make` (which check their inputs).

    Examples:
        >>> import lrmpc_jax as lj
        >>> prob = lj.paper_problem()
        >>> ekf = lj.EKF.default(prob)
        >>> s = ekf.update(ekf.init(), 25.1)
        >>> s.x.shape, bool(s.ok)
        ((3,), True)
    """

    prob: Any
    process_cov: Any
    meas_var: Any
    x0: Any
    P0: Any
    gate: Any = None

    @classmethod
    def make(cls, prob, process_cov, meas_var, x0=None, P0=None, gate=None) -> EKF:
        """Checked constructor. ``x0`` defaults to ``prob.x0``; ``P0`` to diag((0.2 |x0|)^2);
        ``gate`` (None or a finite number > 0) as in the class docstring."""
        nx = prob.model.nx
        x0 = np.asarray(prob.x0 if x0 is None else x0, np.float64)
        _checks.check_array("x0", x0, (nx,))
        prob.model.check_state("x0", x0)
        if P0 is None:
            P0 = np.diag((0.2 * np.maximum(np.abs(x0), 1e-6)) ** 2)
        P0 = _checks.check_array("P0", P0, (nx, nx))
        _checks.check_psd("P0", P0, strict=True)
        process_cov = _checks.check_array("process_cov", process_cov, (nx, nx))
        _checks.check_psd("process_cov", process_cov, strict=False)
        mv = np.asarray(meas_var, np.float64)
        if mv.ndim != 0 or not np.isfinite(mv) or mv <= 0:
            raise ValueError(f"`meas_var` must be a finite number > 0, got {meas_var!r}")
        if gate is not None:
            if isinstance(gate, bool) or not isinstance(gate, (int, float, np.integer, np.floating)) \
                    or not (np.isfinite(gate) and gate > 0):
                raise ValueError(f"`gate` must be None or a finite number > 0 (a chi-square threshold), got {gate!r}")
            gate = jnp.asarray(float(gate), jnp.float64)
        f = lambda a: jnp.asarray(a, jnp.float64)
        return cls(prob, f(process_cov), f(mv), f(x0), f(P0), gate)

    @classmethod
    def default(cls, prob, meas_std: float = 0.1, process_rel_std: float = 0.01, x0=None, P0=None, gate=None) -> EKF:
        """A filter for the paper's setting: output noise ``meas_std`` (the simulator's 0.1 by
        default) and process noise of ``process_rel_std`` times |x0| per sample and state
        (it absorbs the plant-model mismatch)."""
        if not (np.isfinite(meas_std) and meas_std > 0):
            raise ValueError(f"`meas_std` must be a finite number > 0, got {meas_std!r}")
        if not (np.isfinite(process_rel_std) and process_rel_std >= 0):
            raise ValueError(f"`process_rel_std` must be a finite number >= 0, got {process_rel_std!r}")
        ref = np.maximum(np.abs(np.asarray(prob.x0 if x0 is None else x0, np.float64)), 1e-6)
        return cls.make(prob, np.diag((process_rel_std * ref) ** 2), meas_std ** 2, x0, P0, gate)

    # ------------------------------------------------------------------ pure steps (jit/vmap-able)

    def init(self) -> EKFState:
        """The prior as a filter state."""
        return EKFState(self.x0, self.P0, jnp.zeros((), self.x0.dtype), jnp.asarray(True), jnp.asarray(False))

    def predict(self, s: EKFState, u, w=None) -> EKFState:
        """Propagate over one sample with the input ``u`` held."""
        prob = self.prob
        w = prob.w if w is None else w

        def g(x):
            return step_sample(prob.model.rhs, x, u, w, prob.theta_nom, prob.Td, prob.n_sub)

        x = g(s.x)
        A = jax.jacfwd(g)(s.x)
        P = A @ s.P @ A.T + self.process_cov
        P = 0.5 * (P + P.T)
        return EKFState(x, P, s.innovation, s.ok & jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(P)), s.rejected)

    def update(self, s: EKFState, y) -> EKFState:
        """Correct with the measured output ``y`` (with a gate: unless it is rejected)."""
        model = self.prob.model
        H = jax.jacfwd(model.output)(s.x)  # [nx]
        nu = y - model.output(s.x)
        S = H @ s.P @ H + self.meas_var
        K = s.P @ H / S
        I_KH = jnp.eye(s.x.shape[0], dtype=s.x.dtype) - jnp.outer(K, H)
        P = I_KH @ s.P @ I_KH.T + self.meas_var * jnp.outer(K, K)
        P = 0.5 * (P + P.T)
        x = _project(model, s.x + K * nu)
        rejected = jnp.asarray(False)
        if self.gate is not None:
            rejected = ~(nu * nu <= self.gate * S)  # a NaN innovation is rejected too
            x = jnp.where(rejected, s.x, x)
            P = jnp.where(rejected, s.P, P)
        ok = s.ok & jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(P))
        return EKFState(x, P, nu, ok, rejected)


def _project(model, x):
    """Clip onto the physical region (strict lower limits kept a relative 1e-9 inside)."""
    if not model.state_lower:
        return x
    lo = np.asarray(model.state_lower, np.float64)
    strict = np.asarray(model.state_strict or (False,) * model.nx)
    finite = np.isfinite(lo)
    if not finite.any():
        return x
    floor = np.where(strict, lo + 1e-9 * np.maximum(np.abs(lo), 1.0), lo)
    floor = np.where(finite, floor, -np.inf)
    return jnp.maximum(x, jnp.asarray(floor, x.dtype))


jax.tree_util.register_dataclass(EKF, data_fields=["prob", "process_cov", "meas_var", "x0", "P0", "gate"], meta_fields=[])
