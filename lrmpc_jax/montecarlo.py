"""Vectorised Monte-Carlo closed loops: ``jax.vmap`` of the simulator in ONE jitted call.

Plant parameters are drawn independently and uniformly within +-spread of
nominal, one noise key per run; both depend only on ``key``,
so several controllers run on the same key see the same draws (paired
comparisons). With several devices visible, the runs are sharded over a 1-D
mesh (``jax.sharding``) with no change to the caller's code.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple, Union

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import _checks
from .simulate import _as_sequence, check_estimator, check_integral_gain, simulate_core

__all__ = ["AUTO_CHUNK", "MonteCarloResult", "draw_parameters", "noise_keys", "default_references", "monte_carlo",
    "summarize"]

#: runs per jitted call above which ``chunk_size="auto"`` splits a study (per-run
#: time is lowest for batches of ~100-250 runs on a 2-core CPU; larger ones spill the caches)
AUTO_CHUNK = 250


class MonteCarloResult(NamedTuple):
    """Batched closed loops: the :class:`~lrmpc_jax.simulate.Trajectory` fields with a
    leading run axis, plus the plant draws and per-run summaries.

    Attributes:
        t, x, u, y, y_ref, u_ref, error, info, y_ref_shift, x_seen: as in ``Trajectory``, shape
            [n_runs, ...].
        theta: [n_runs, ntheta] plant parameters of each run.
        mean_error: [n_runs] mean over the run of output - reference ([n_runs, ny] for
            several outputs, per output).
        rms_error: [n_runs] RMS of output - reference (per output likewise).
        max_abs_error: [n_runs] max |output - reference| (per output likewise).
        failures: [n_runs] samples whose solve did not converge.
        fallbacks: [n_runs] samples where the safe fallback input was applied.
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
    theta: Any
    mean_error: Any
    rms_error: Any
    max_abs_error: Any
    failures: Any
    fallbacks: Any


def draw_parameters(prob, key, n_runs: int, spread: float = 0.3):
    """theta_nom * (1 + spread * U(-1, 1)), independently per parameter and run: [n_runs, ntheta]."""
    u = jax.random.uniform(jax.random.fold_in(key, 0), (n_runs, prob.model.ntheta), jnp.float64, -1.0, 1.0)
    return prob.theta_nom[None, :] * (1.0 + spread * u)


def noise_keys(key, n_runs: int):
    """One measurement-noise key per run (independent of the parameter draws)."""
    return jax.random.split(jax.random.fold_in(key, 1), n_runs)


def _run_batch(ctrl, x0, u_ref, y_ref, thetas, keys, noise_std, steps, light, fallback, integral_gain=0.0,
               estimator=None):
    def one(theta, k):
        tr = simulate_core(ctrl, x0, u_ref, y_ref, theta, k, noise_std, steps=steps, light=light, fallback=fallback,
                           integral_gain=integral_gain, estimator=estimator)
        e = tr.error
        return MonteCarloResult(
            *tr, theta=theta, mean_error=jnp.mean(e, axis=0), rms_error=jnp.sqrt(jnp.mean(e * e, axis=0)),
            max_abs_error=jnp.max(jnp.abs(e), axis=0), failures=jnp.sum(~tr.info.converged),
            fallbacks=jnp.sum(tr.info.fallback))

    return jax.vmap(one)(thetas, keys)


_run_batch_jit = jax.jit(_run_batch, static_argnames=("steps", "light", "fallback"))


_REF_CACHE: dict = {}


def default_references(prob, steps: int):
    """``prob.references(prob, steps)`` (the problem's default references), memoised
    on the problem's concrete data (computing them can cost a noticeable fraction of a
    small study).

    Raises:
        ValueError: the problem defines no default references.
    """
    if prob.references is None:
        raise ValueError("give `u_ref` and `y_ref`: the problem defines no default `references`")
    leaves, treedef = jax.tree_util.tree_flatten(prob)
    if not _checks.is_concrete(leaves):  # traced problem data: no caching
        return prob.references(prob, steps)
    key = (treedef, steps) + tuple(np.asarray(v).tobytes() for v in leaves)
    if key not in _REF_CACHE:
        if len(_REF_CACHE) >= 16:
            _REF_CACHE.pop(next(iter(_REF_CACHE)))
        _REF_CACHE[key] = prob.references(prob, steps)
    return _REF_CACHE[key]


def _mesh():
    devs = jax.devices()
    return Mesh(np.array(devs), ("runs",)) if len(devs) > 1 else None


def monte_carlo(ctrl: Union[Any, Sequence[Any], Mapping[str, Any]], key, n_runs: int = 100, spread: float = 0.3,
                thetas=None, *, x0=None, u_ref=None, y_ref=None, steps: int = 144, light=None,
                noise_std=0.1, fallback: str = "nonfinite", chunk_size: Union[int, str, None] = "auto",
                integral_gain=0.0, estimator=None):
    """Run ``n_runs`` closed loops in one jitted, vmapped call.

    Args:
        ctrl: a controller, or a list/dict of controllers (all run on the SAME
            draws and noise keys; returns a list/dict of results).
        key: PRNG key; the draws depend only on it.
        n_runs: number of runs (ignored when ``thetas`` is given).
        spread: relative half-width of the uniform parameter draws (0.3 = +-30 %).
        thetas: optional [n_runs, ntheta] plant parameters instead of random draws.
        x0, u_ref, y_ref: initial state and references (defaults: ``prob.x0`` and
            the problem's own default references, ``prob.references``).
        steps, light, noise_std, fallback, integral_gain, estimator: as in
            :func:`~lrmpc_jax.simulate.simulate` (one estimator for every run).
        chunk_size: number of runs per jitted call: ``"auto"`` (default) runs up to
            ``AUTO_CHUNK`` = 250 runs in one call and larger studies in 250-run chunks:
            bounded memory and better cache use (the measurements behind the
            default are in the README's performance section); ``None``
            forces one call; an integer sets the chunk. Every chunk has the same
            shape (the last is padded), so it compiles once.

    Returns:
        :class:`MonteCarloResult` (or a list/dict of them).

    Examples:
        >>> import jax, lrmpc_jax as lj
        >>> prob = lj.paper_problem()
        >>> mc = lj.monte_carlo(lj.NMPC(prob), jax.random.PRNGKey(0), n_runs=2, steps=3)
        >>> mc.x.shape, mc.mean_error.shape
        ((2, 4, 3), (2,))
    """
    if isinstance(ctrl, Mapping):
        return {k: monte_carlo(c, key, n_runs, spread, thetas, x0=x0, u_ref=u_ref, y_ref=y_ref, steps=steps,
                               light=light, noise_std=noise_std, fallback=fallback, chunk_size=chunk_size,
                               integral_gain=integral_gain, estimator=estimator)
                for k, c in ctrl.items()}
    if isinstance(ctrl, (list, tuple)):
        return [monte_carlo(c, key, n_runs, spread, thetas, x0=x0, u_ref=u_ref, y_ref=y_ref, steps=steps,
                            light=light, noise_std=noise_std, fallback=fallback, chunk_size=chunk_size,
                            integral_gain=integral_gain, estimator=estimator)
                for c in ctrl]
    prob = ctrl.prob
    if not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"`steps` must be an integer >= 1, got {steps!r}")
    if fallback not in ("nonfinite", "unconverged"):
        raise ValueError(f"`fallback` must be 'nonfinite' or 'unconverged', got {fallback!r}")
    if thetas is None:
        if not isinstance(n_runs, (int, np.integer)) or n_runs < 1:
            raise ValueError(f"`n_runs` must be an integer >= 1, got {n_runs!r}")
        if not (np.isfinite(spread) and 0 <= spread < 1):
            raise ValueError(f"`spread` must be in [0, 1), got {spread!r}")
        thetas = draw_parameters(prob, key, int(n_runs), float(spread))
    else:
        thetas = _checks.check_array("thetas", thetas, ndim=2)
        if thetas.shape[1] != prob.model.ntheta:
            raise ValueError(f"`thetas` must have shape (n_runs, {prob.model.ntheta}), got {thetas.shape}")
        if prob.model.theta_positive and np.any(np.asarray(thetas) <= 0):
            raise ValueError(f"`thetas` must be positive for the model {prob.model.name!r} (theta_positive)")
        thetas = jnp.asarray(thetas)
    n = thetas.shape[0]
    keys = noise_keys(key, n)
    if u_ref is None and y_ref is None:
        u_ref, y_ref = default_references(prob, steps)[:2]
    elif u_ref is None or y_ref is None:
        raise ValueError("give both `u_ref` and `y_ref`, or neither (the problem's default references)")
    u_ref = _as_sequence("u_ref", u_ref, steps + prob.Np, prob.model.nu)
    y_ref = _as_sequence("y_ref", y_ref, steps + prob.Np, prob.model.ny)
    x0 = prob.x0 if x0 is None else x0
    _checks.check_array("x0", x0, (prob.model.nx,))
    prob.model.check_state("x0", x0)
    x0 = jnp.asarray(x0, jnp.float64)
    noise_std = jnp.asarray(noise_std, jnp.float64)
    check_integral_gain(integral_gain)
    check_estimator(estimator, prob)
    integral_gain = jnp.asarray(integral_gain, jnp.float64)

    mesh = _mesh()
    if isinstance(chunk_size, str):
        if chunk_size != "auto":
            raise ValueError(f"`chunk_size` must be 'auto', None or an integer >= 1, got {chunk_size!r}")
        chunk = n if n <= AUTO_CHUNK else AUTO_CHUNK
    elif chunk_size is None:
        chunk = n
    else:
        if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
            raise ValueError(f"`chunk_size` must be 'auto', None or an integer >= 1, got {chunk_size!r}")
        chunk = int(chunk_size)
    if mesh is not None:
        nd = mesh.devices.size
        chunk = -(-chunk // nd) * nd  # a multiple of the device count
    pieces = []
    for start in range(0, n, chunk):
        th = thetas[start:start + chunk]
        ks = keys[start:start + chunk]
        m = th.shape[0]
        pad = chunk - m
        if pad:  # keep one shape per call (compile once): pad with copies of the last run
            th = jnp.concatenate([th, jnp.repeat(th[-1:], pad, axis=0)])
            ks = jnp.concatenate([ks, jnp.repeat(ks[-1:], pad, axis=0)])
        if mesh is not None:
            sh = NamedSharding(mesh, PartitionSpec("runs"))
            th = jax.device_put(th, sh)
            ks = jax.device_put(ks, sh)
        out = _run_batch_jit(ctrl, x0, u_ref, y_ref, th, ks, noise_std, steps, light, fallback, integral_gain,
                             estimator)
        pieces.append(jax.tree_util.tree_map(lambda a, m=m: a[:m], out) if pad else out)
    if len(pieces) == 1:
        return pieces[0]
    return jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *pieces)


def summarize(mc: MonteCarloResult) -> dict:
    """Across-run statistics of a :class:`MonteCarloResult` as plain floats (for tables/JSON)."""
    me = np.asarray(mc.mean_error)
    return {
        "n_runs": int(me.shape[0]),
        "mean_of_mean_error": float(me.mean()),
        "std_of_mean_error": float(me.std(ddof=1)) if me.shape[0] > 1 else 0.0,
        "mean_abs_error": float(np.mean(np.abs(np.asarray(mc.error)))),
        "mean_rms_error": float(np.asarray(mc.rms_error).mean()),
        "max_abs_error": float(np.asarray(mc.max_abs_error).max()),
        "failed_solves": int(np.asarray(mc.failures).sum()),
        "fallbacks": int(np.asarray(mc.fallbacks).sum()),
        "total_solves": int(np.asarray(mc.u).size),
    }
