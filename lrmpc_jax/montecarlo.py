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

from . import _checks, program_store
from .compile_options import FAST_COMPILE, at_top_level
from .faults import check_faults
from .simulate import _as_sequence, check_estimator, check_integral_gain, check_plant, simulate_core, split_light

__all__ = ["AUTO_CHUNK", "MonteCarloResult", "draw_parameters", "noise_keys", "default_references", "monte_carlo",
    "summarize"]

#: runs per jitted call above which ``chunk_size="auto"`` splits a study (per-run
#: time is lowest for batches of ~100-250 runs on a 2-core CPU; larger ones spill the caches)
AUTO_CHUNK = 250


class MonteCarloResult(NamedTuple):
    """Batched closed loops: the :class:`~lrmpc_jax.simulate.Trajectory` fields with a
    leading run axis, plus the plant draws and per-run summaries.

    Attributes:
        t: [n_runs, steps + 1] sample times; likewise ``x, u, y, y_ref, u_ref, error, info,
            y_ref_shift, x_seen, u_cmd, y_used, flags, plant_ok, plant_err, plant_status``: the
            :class:`~lrmpc_jax.simulate.Trajectory` fields with a leading run axis [n_runs, ...].
        theta: [n_runs, ntheta] plant parameters of each run.
        mean_error: [n_runs] mean over the run of output - reference ([n_runs, ny] for
            several outputs, per output).
        rms_error: [n_runs] RMS of output - reference (per output likewise).
        max_abs_error: [n_runs] max |output - reference| (per output likewise).
        failures: [n_runs] samples whose solve did not converge.
        fallbacks: [n_runs] samples where the safe fallback input was applied.
        unhealthy: [n_runs] plant samples that were not healthy (``~plant_ok``: non-finite,
            non-physical, or the adaptive plant's solver failed).
        healthy: [n_runs] bool, ``unhealthy == 0``.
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
    theta: Any
    mean_error: Any
    rms_error: Any
    max_abs_error: Any
    failures: Any
    fallbacks: Any
    unhealthy: Any
    healthy: Any


def draw_parameters(prob, key, n_runs: int, spread: float = 0.3):
    """theta_nom * (1 + spread * U(-1, 1)), independently per parameter and run: [n_runs, ntheta]."""
    u = jax.random.uniform(jax.random.fold_in(key, 0), (n_runs, prob.model.ntheta), jnp.float64, -1.0, 1.0)
    return prob.theta_nom[None, :] * (1.0 + spread * u)


def noise_keys(key, n_runs: int):
    """One measurement-noise key per run (independent of the parameter draws)."""
    return jax.random.split(jax.random.fold_in(key, 1), n_runs)


def _run_batch(ctrl, x0, u_ref, y_ref, thetas, keys, noise_std, steps, light, fallback, integral_gain=0.0,
               estimator=None, plant="rk4", plant_tol=(1e-8, 1e-10), plant_max_steps=2000, faults=(None, None),
               light_traced=None):
    light = light if light_traced is None else light_traced

    def one(theta, k):
        tr = simulate_core(ctrl, x0, u_ref, y_ref, theta, k, noise_std, steps=steps, light=light, fallback=fallback,
                           integral_gain=integral_gain, estimator=estimator, plant=plant, plant_tol=plant_tol,
                           plant_max_steps=plant_max_steps, faults=faults)
        return run_result(tr, theta)

    return jax.vmap(one)(thetas, keys)


def run_result(tr, theta) -> MonteCarloResult:
    """One run's row of a :class:`MonteCarloResult`: its trajectory, plant parameters and summaries (traced)."""
    e = tr.error
    unhealthy = jnp.sum(~tr.plant_ok)
    return MonteCarloResult(
        *tr, theta=theta, mean_error=jnp.mean(e, axis=0), rms_error=jnp.sqrt(jnp.mean(e * e, axis=0)),
        max_abs_error=jnp.max(jnp.abs(e), axis=0), failures=jnp.sum(~tr.info.converged),
        fallbacks=jnp.sum(tr.info.fallback), unhealthy=unhealthy, healthy=unhealthy == 0)


def chunk_runs(chunk_size, n: int) -> int:
    """The runs per jitted call for ``chunk_size`` = ``"auto"`` (up to :data:`AUTO_CHUNK`), None (all
    ``n``) or an integer >= 1 (checked: ValueError naming ``chunk_size``)."""
    if isinstance(chunk_size, str):
        if chunk_size != "auto":
            raise ValueError(f"`chunk_size` must be 'auto', None or an integer >= 1, got {chunk_size!r}")
        return n if n <= AUTO_CHUNK else AUTO_CHUNK
    if chunk_size is None:
        return n
    if not isinstance(chunk_size, (int, np.integer)) or isinstance(chunk_size, bool) or chunk_size < 1:
        raise ValueError(f"`chunk_size` must be 'auto', None or an integer >= 1, got {chunk_size!r}")
    return int(chunk_size)


_BATCH_STATIC = ("steps", "light", "fallback", "plant", "plant_max_steps")
_run_batch_jit = program_store.jit(_run_batch, static_argnames=_BATCH_STATIC)
#: the same program compiled with the fast-compiling emitters (``monte_carlo(fast_compile=True)``)
_run_batch_jit_fast = program_store.jit(_run_batch, static_argnames=_BATCH_STATIC, compiler_options=FAST_COMPILE)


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
    """1-D mesh ``"runs"`` over ``jax.devices()`` -- every device of EVERY process under
    ``jax.distributed`` (see :mod:`lrmpc_jax.distributed`) -- or None with one device."""
    devs = jax.devices()
    return Mesh(np.array(devs), ("runs",)) if len(devs) > 1 else None


#: ``monte_carlo(..., gather="summary")`` drops these (per-sample) fields; the others are per-run summaries
def _trajectory_fields():
    from .simulate import Trajectory

    return tuple(f for f in Trajectory._fields if f in MonteCarloResult._fields)


def monte_carlo(ctrl: Union[Any, Sequence[Any], Mapping[str, Any]], key, n_runs: int = 100, spread: float = 0.3,
                thetas=None, *, x0=None, u_ref=None, y_ref=None, steps: int = 144, light=None,
                noise_std=0.1, fallback: str = "nonfinite", chunk_size: Union[int, str, None] = "auto",
                integral_gain=0.0, estimator=None, plant: str = "rk4", plant_rtol=1e-8, plant_atol=1e-10,
                plant_max_steps: int = 2000, measurement_faults=None, actuator_faults=None,
                gather: str = "all", out=None, resume: bool = False,
                progress=None, fast_compile: bool = False):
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
        plant, plant_rtol, plant_atol, plant_max_steps: the plant integrator, as in
            :func:`~lrmpc_jax.simulate.simulate`.
        measurement_faults, actuator_faults: fault specs (:mod:`lrmpc_jax.faults`), one
            for every run; the random faults are drawn from each run's noise key.
        chunk_size: number of runs per jitted call: ``"auto"`` (default) runs up to
            ``AUTO_CHUNK`` = 250 runs in one call and larger studies in 250-run chunks:
            bounded memory and better cache use (the measurements behind the
            default are in the README's performance section); ``None``
            forces one call; an integer sets the chunk. Every chunk has the same
            shape (the last is padded), so it compiles once.
        gather: ``"all"`` (default) returns every field; ``"summary"`` returns only
            ``theta`` and the per-run summaries (the per-sample trajectory fields, those of
            :class:`~lrmpc_jax.simulate.Trajectory`, are None): each chunk's trajectories are
            dropped as soon as it is done, and under several processes never gathered.
        out: a folder: run as a resumable study (:mod:`lrmpc_jax.study`): every finished
            chunk is written there atomically, with a manifest of the settings.
        resume: with ``out``, skip the chunks already in ``out`` (the manifest must match:
            same controller, key, draws and settings; else ValueError naming the field).
        progress: progress bar over the chunks of a study (default: on with ``out``).
        fast_compile: compile the batch with XLA's faster-compiling CPU emitters
            (:mod:`lrmpc_jax.compile_options`): about 0.6x the compile time, 10-35 %
            more run time per run on a 2-core CPU, results the same to rounding. Worth it
            for small studies (tens of runs), where compiling dominates.

    Several processes (``jax.distributed``, see :mod:`lrmpc_jax.distributed`): call it on
    every process with the same arguments; the runs are sharded over the devices of all
    processes, each computes its share, and every process gets the whole result (gathered
    chunk by chunk with an all-gather; the fields are then NumPy arrays). The numbers are
    those of a one-process run on the same key/thetas.

    Returns:
        :class:`MonteCarloResult` (or a list/dict of them).

    Examples:
        >>> import jax, lrmpc_jax as lj
        >>> prob = lj.paper_problem()
        >>> mc = lj.monte_carlo(lj.NMPC(prob), jax.random.PRNGKey(0), n_runs=2, steps=3)
        >>> mc.x.shape, mc.mean_error.shape
        ((2, 4, 3), (2,))
    """
    mine = dict(plant=plant, plant_rtol=plant_rtol, plant_atol=plant_atol, plant_max_steps=plant_max_steps,
                measurement_faults=measurement_faults, actuator_faults=actuator_faults, fast_compile=fast_compile)
    if isinstance(ctrl, Mapping):
        return {k: monte_carlo(c, key, n_runs, spread, thetas, x0=x0, u_ref=u_ref, y_ref=y_ref, steps=steps,
                               light=light, noise_std=noise_std, fallback=fallback, chunk_size=chunk_size,
                               integral_gain=integral_gain, estimator=estimator, gather=gather, **mine,
                               out=None if out is None else f"{out}/{k}", resume=resume, progress=progress)
                for k, c in ctrl.items()}
    if isinstance(ctrl, (list, tuple)):
        return [monte_carlo(c, key, n_runs, spread, thetas, x0=x0, u_ref=u_ref, y_ref=y_ref, steps=steps,
                            light=light, noise_std=noise_std, fallback=fallback, chunk_size=chunk_size,
                            integral_gain=integral_gain, estimator=estimator, gather=gather, **mine,
                            out=None if out is None else f"{out}/{i}", resume=resume, progress=progress)
                for i, c in enumerate(ctrl)]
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
    plant_max_steps = check_plant(plant, plant_rtol, plant_atol, plant_max_steps)
    mf, af = check_faults(measurement_faults, actuator_faults, prob)
    plant_kw = {} if plant == "rk4" else dict(plant=plant, plant_tol=(jnp.asarray(plant_rtol, jnp.float64),
                                                                     jnp.asarray(plant_atol, jnp.float64)),
                                              plant_max_steps=plant_max_steps)
    if mf is not None or af is not None:
        plant_kw.update(faults=(mf, af))
    light, light_traced = split_light(light)  # a pytree profile is traced (see lj.simulate)
    if light_traced is not None:
        plant_kw.update(light_traced=light_traced)

    mesh = _mesh()
    chunk = chunk_runs(chunk_size, n)
    if not isinstance(fast_compile, (bool, np.bool_)):
        raise ValueError(f"`fast_compile` must be True or False, got {fast_compile!r}")
    if gather not in ("all", "summary"):
        raise ValueError(f"`gather` must be 'all' or 'summary', got {gather!r}")
    from . import distributed

    multi = distributed.is_multiprocess()
    drop = {f: None for f in _trajectory_fields()} if gather == "summary" else {}
    study_chunk = chunk  # a study's chunk layout does not depend on the device count
    if mesh is not None:
        nd = mesh.devices.size
        chunk = -(-chunk // nd) * nd  # a multiple of the device count

    def run_chunk(start, stop):
        """Runs [start, stop) in one call of ``chunk`` runs (padded with copies of the last
        run: one shape, one compilation); the padded global result and the count m."""
        th = thetas[start:stop]
        ks = keys[start:stop]
        m = th.shape[0]
        pad = chunk - m
        if pad:
            th = jnp.concatenate([th, jnp.repeat(th[-1:], pad, axis=0)])
            ks = jnp.concatenate([ks, jnp.repeat(ks[-1:], pad, axis=0)])
        if multi:  # every process holds the same draws; each puts only its rows on its devices
            th = distributed.shard_batch(th, mesh)
            ks = distributed.shard_batch(ks, mesh)
        elif mesh is not None:
            sh = NamedSharding(mesh, PartitionSpec("runs"))
            th = jax.device_put(th, sh)
            ks = jax.device_put(ks, sh)
        run = _run_batch_jit_fast if fast_compile and at_top_level() else _run_batch_jit
        res = program_store.call(run, ctrl, x0, u_ref, y_ref, th, ks, noise_std, steps=steps,
                                 light=light, fallback=fallback, integral_gain=integral_gain, estimator=estimator,
                                 **plant_kw)
        return (res._replace(**drop) if drop else res), m

    if out is not None:
        from . import study

        def structure():
            th = jax.ShapeDtypeStruct((chunk,) + thetas.shape[1:], thetas.dtype)
            ks = jax.ShapeDtypeStruct((chunk,) + keys.shape[1:], keys.dtype)
            res = _run_batch_jit.eval_shape(ctrl, x0, u_ref, y_ref, th, ks, noise_std, steps, light, fallback,
                                            integral_gain, estimator, **plant_kw)  # traced once, with the call
            return res._replace(**drop) if drop else res

        settings = dict(spread=None if spread is None else float(spread), steps=int(steps), noise_std=noise_std,
                        fallback=fallback, integral_gain=integral_gain, light=light, estimator=estimator,
                        x0=x0, u_ref=u_ref, y_ref=y_ref, gather=gather, plant_and_faults=plant_kw)
        return study.run_study(out, run_chunk, structure, ctrl=ctrl, key=key, thetas=thetas, n_runs=n,
                               chunk=study_chunk, settings=settings, resume=resume,
                               progress=True if progress is None else bool(progress),
                               as_jax=not multi)
    pieces = []
    for start in range(0, n, chunk):
        res, m = run_chunk(start, start + chunk)
        if multi:  # every process gets the whole chunk (an all-gather), as NumPy arrays
            pieces.append(jax.tree_util.tree_map(lambda a, m=m: a[:m], distributed.gather(res)))
        else:
            pieces.append(jax.tree_util.tree_map(lambda a, m=m: a[:m], res) if m < chunk else res)
    if len(pieces) == 1:
        return pieces[0]
    cat = np.concatenate if multi else jnp.concatenate
    return jax.tree_util.tree_map(lambda *a: cat(a), *pieces)


def summarize(mc: MonteCarloResult, exclude_unhealthy: bool = True) -> dict:
    """Across-run statistics of a :class:`MonteCarloResult` as plain floats (for tables/JSON).

    Plant health: a run whose plant went non-finite or non-physical (or whose adaptive
    plant solver failed) at any sample is *unhealthy* (``mc.healthy`` False); its
    tracking error measures an integration failure, not the controller. With
    ``exclude_unhealthy=True`` (default) the error statistics (``mean_of_mean_error``,
    ``std_of_mean_error``, ``mean_abs_error``, ``mean_rms_error``, ``max_abs_error``) are
    over the healthy runs only (NaN when there are none) and ``runs_in_statistics`` says
    how many; ``unhealthy_runs`` and ``unhealthy_samples`` are always reported. The solve
    counts (``failed_solves``, ``fallbacks``, ``total_solves``) and ``n_runs`` cover every
    run. When every run is healthy the statistics are those of all runs. A result gathered
    with ``gather="summary"`` (no trajectories) has no ``mean_abs_error`` (NaN) and no
    ``total_solves`` (None).
    """
    me_all = np.asarray(mc.mean_error)
    n = int(me_all.shape[0])
    healthy = getattr(mc, "healthy", None)
    healthy = np.ones(n, bool) if healthy is None else np.asarray(healthy, bool).reshape(n)
    unhealthy = getattr(mc, "unhealthy", None)
    unhealthy = np.zeros(n, int) if unhealthy is None else np.asarray(unhealthy).reshape(n)
    sel = healthy if exclude_unhealthy else np.ones(n, bool)
    m = int(sel.sum())
    me = me_all[sel]
    nan = float("nan")
    e = None if mc.error is None else np.asarray(mc.error)[sel]
    return {
        "n_runs": n,
        "mean_of_mean_error": float(me.mean()) if m else nan,
        "std_of_mean_error": float(me.std(ddof=1)) if m > 1 else (0.0 if m == 1 else nan),
        "mean_abs_error": nan if e is None or not m else float(np.mean(np.abs(e))),
        "mean_rms_error": float(np.asarray(mc.rms_error)[sel].mean()) if m else nan,
        "max_abs_error": float(np.asarray(mc.max_abs_error)[sel].max()) if m else nan,
        "failed_solves": int(np.asarray(mc.failures).sum()),
        "fallbacks": int(np.asarray(mc.fallbacks).sum()),
        "total_solves": None if mc.u is None else int(np.prod(np.shape(mc.u)[:2])),  # runs x samples
        "unhealthy_runs": int((~healthy).sum()),
        "unhealthy_samples": int(unhealthy.sum()),
        "runs_in_statistics": m,
    }
