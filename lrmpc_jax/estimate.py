"""A soft sensor: extended Kalman filter of the full state from the noisy output (the paper's section 7).

The paper's controllers see the whole state [X, Q, S] while only X is measured
online in practice. :class:`EKF` estimates it from the noisy output with the
controllers' own prediction model (the one-sample RK4 map g at theta_nom and the
model's w):

    predict:  x- = g(x+, u),  P- = A P+ A^T + Q_w,   A = dg/dx  (``jax.jacfwd``)
    update:   K = P- H^T / (H P- H^T + r),  x+ = x- + K (y - h(x-)),
              P+ = (I - K H) P- (I - K H)^T + r K K^T   (Joseph form),  H = dh/dx

after which x+ is projected onto the model's physical region (``state_lower``;
strict limits are kept a relative 1e-9 inside). With several outputs (``ny > 1``)
``r`` is the [ny, ny] measurement covariance R, H is [ny, nx], the innovation
``nu = y - h(x-)`` is [ny], S = H P- H^T + R and K = P- H^T S^-1 (a Cholesky solve,
no inverse), P+ = (I - K H) P- (I - K H)^T + K R K^T. With an innovation gate
(``gate = g``, a chi-square threshold with ny degrees of freedom, e.g. 9 for
3 sigma with one output, 11.8 for the same 99.7 % with two) a measurement whose normalised
innovation squared ``nu^T S^-1 nu`` (one output: ``(y - h(x-))^2 / (H P- H^T + r)``)
exceeds ``g`` is rejected as a whole: the state stays the prediction and ``rejected`` is set
(outlier rejection; ``gate=None``, the default, accepts everything). ``update(s, y, valid=m)``
(``ny > 1``) corrects with the outputs where the [ny] bool mask ``m`` is True only (missing
samples); the gate then tests the normalised innovation of those outputs (fewer degrees of
freedom, so the same threshold rejects less). Pure functions on an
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
    """Filter state: x [nx] estimate, P [nx, nx] covariance, innovation (last y - h(x-): a scalar
    for one output, [ny] for several), ok (every step so far finite), rejected (the innovation
    gate rejected the last measurement)."""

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
        meas_var: measurement-noise variance of the output (> 0), a scalar for one output;
            with ``ny > 1`` outputs the [ny, ny] measurement covariance R (SPD).
        x0: [nx] prior mean; P0: [nx, nx] prior covariance (PD).
        gate: ``None`` (default: no gate) or the chi-square threshold (> 0, ny degrees of
            freedom) of the innovation gate (traced: changing it does not recompile a loop).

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
        ``meas_var``: a finite number > 0 (the same variance on every output), with ``ny > 1``
        also an [ny] vector (> 0: a diagonal covariance) or an [ny, ny] SPD matrix;
        ``gate`` (None or a finite number > 0) as in the class docstring."""
        nx, ny = prob.model.nx, prob.model.ny
        x0 = np.asarray(prob.x0 if x0 is None else x0, np.float64)
        _checks.check_array("x0", x0, (nx,))
        prob.model.check_state("x0", x0)
        if P0 is None:
            P0 = np.diag((0.2 * np.maximum(np.abs(x0), 1e-6)) ** 2)
        P0 = _checks.check_array("P0", P0, (nx, nx))
        _checks.check_psd("P0", P0, strict=True)
        process_cov = _checks.check_array("process_cov", process_cov, (nx, nx))
        _checks.check_psd("process_cov", process_cov, strict=False)
        mv = _meas_cov(meas_var, ny)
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
        default; a number, or with ``ny > 1`` outputs an [ny] vector of standard deviations:
        a diagonal covariance) and process noise of ``process_rel_std`` times |x0| per sample
        and state (it absorbs the plant-model mismatch)."""
        ny = prob.model.ny
        ms = np.asarray(meas_std, np.float64) if np.ndim(meas_std) else meas_std
        if np.ndim(ms) == 0:
            if not (np.isfinite(ms) and ms > 0):
                raise ValueError(f"`meas_std` must be a finite number > 0, got {meas_std!r}")
        elif ms.shape != (ny,) or not np.all(np.isfinite(ms)) or not np.all(ms > 0):
            raise ValueError(f"`meas_std` must be a finite number > 0 or a [{ny}] vector of them, got {meas_std!r}")
        elif ny == 1:
            ms = float(ms[0])
        if not (np.isfinite(process_rel_std) and process_rel_std >= 0):
            raise ValueError(f"`process_rel_std` must be a finite number >= 0, got {process_rel_std!r}")
        ref = np.maximum(np.abs(np.asarray(prob.x0 if x0 is None else x0, np.float64)), 1e-6)
        return cls.make(prob, np.diag((process_rel_std * ref) ** 2), ms ** 2, x0, P0, gate)

    # ------------------------------------------------------------------ pure steps (jit/vmap-able)

    def init(self) -> EKFState:
        """The prior as a filter state."""
        shape = () if self.prob.model.ny == 1 else (self.prob.model.ny,)
        return EKFState(self.x0, self.P0, jnp.zeros(shape, self.x0.dtype), jnp.asarray(True), jnp.asarray(False))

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

    def update(self, s: EKFState, y, valid=None) -> EKFState:
        """Correct with the measured output ``y`` (with a gate: unless it is rejected).

        ``y``: a scalar for one output, [ny] for several. ``valid`` (``ny > 1`` only): ``None``
        (every output measured) or an [ny] bool mask of the outputs that were measured; the
        others are left out of the correction (their entries of ``y`` are ignored, their
        innovation is reported as 0)."""
        model = self.prob.model
        if model.ny > 1:
            return self._update_multi(s, y, valid)
        if valid is not None:
            raise ValueError("`valid`: a mask of the measured outputs is for models with several outputs (ny > 1)")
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

    def _update_multi(self, s: EKFState, y, valid):
        """The update for ``ny > 1`` outputs (see the module docstring)."""
        model = self.prob.model
        nx = s.x.shape[0]
        H = jax.jacfwd(model.output)(s.x)  # [ny, nx]
        R = self.meas_var
        nu = jnp.asarray(y, s.x.dtype) - model.output(s.x)
        if valid is not None:  # leave the missing outputs out: zero rows of H, unit (decoupled) noise
            m = jnp.asarray(valid, bool)
            H = jnp.where(m[:, None], H, 0.0)
            nu = jnp.where(m, nu, 0.0)
            R = jnp.where(m[:, None] & m[None, :], R, 0.0) + jnp.diag(jnp.where(m, 0.0, 1.0))
        PHt = s.P @ H.T  # [nx, ny]
        S = H @ PHt + R
        S = 0.5 * (S + S.T)
        c = jax.scipy.linalg.cho_factor(S, lower=True)
        K = jax.scipy.linalg.cho_solve(c, PHt.T).T  # P H^T S^-1, by a solve
        I_KH = jnp.eye(nx, dtype=s.x.dtype) - K @ H
        P = I_KH @ s.P @ I_KH.T + K @ R @ K.T
        P = 0.5 * (P + P.T)
        x = _project(model, s.x + K @ nu)
        rejected = jnp.asarray(False)
        if self.gate is not None:
            nis = nu @ jax.scipy.linalg.cho_solve(c, nu)  # normalised innovation squared, ~ chi2(ny)
            rejected = ~(nis <= self.gate)  # a NaN innovation is rejected too
            x = jnp.where(rejected, s.x, x)
            P = jnp.where(rejected, s.P, P)
        ok = s.ok & jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(P))
        return EKFState(x, P, nu, ok, rejected)

    def normalised_innovation(self, s: EKFState, y):
        """The normalised innovation squared ``nu^T S^-1 nu`` of ``y`` at the (predicted) state ``s``,
        the statistic the gate compares with its threshold (chi-square with ny degrees of freedom)."""
        model = self.prob.model
        H = jax.jacfwd(model.output)(s.x)
        nu = jnp.asarray(y, s.x.dtype) - model.output(s.x)
        if model.ny == 1:
            return nu * nu / (H @ s.P @ H + self.meas_var)
        S = H @ s.P @ H.T + self.meas_var
        S = 0.5 * (S + S.T)
        return nu @ jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(S, lower=True), nu)


def _meas_cov(meas_var, ny):
    """The checked measurement covariance: a scalar for one output (as given), [ny, ny] for several."""
    mv = np.asarray(meas_var, np.float64)
    if ny == 1:
        if mv.shape in ((1,), (1, 1)):
            mv = mv.reshape(())
        if mv.ndim != 0 or not np.isfinite(mv) or mv <= 0:
            raise ValueError(f"`meas_var` must be a finite number > 0, got {meas_var!r}")
        return mv
    if mv.ndim == 0 or mv.shape == (ny,):
        if not np.all(np.isfinite(mv)) or not np.all(mv > 0):
            raise ValueError(f"`meas_var` must be finite and > 0 (a number, an [{ny}] vector or an [{ny}, {ny}] "
                             f"SPD matrix), got {meas_var!r}")
        return np.diag(np.broadcast_to(mv, (ny,)).copy())
    if mv.shape != (ny, ny):
        raise ValueError(f"`meas_var` must be a number, an [{ny}] vector or an [{ny}, {ny}] matrix for a model with "
                         f"{ny} outputs, got shape {mv.shape}")
    mv = _checks.check_array("meas_var", mv, (ny, ny))
    _checks.check_psd("meas_var", mv, strict=True)
    return mv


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
