"""Different closed loops in ONE compiled program: :func:`simulate_batch`.

:func:`~lrmpc_jax.simulate.simulate` runs one closed loop, :func:`~lrmpc_jax.monte_carlo`
many closed loops that differ only in the plant parameters and the noise. A study
usually has both: a few hand-made scenarios (a setpoint change, a light disturbance,
the same with integral action) next to a Monte-Carlo of drawn plants. Each of those
calls is a program of its own for XLA to compile (seconds per controller), although
the closed loop is the same function: only its data differ.

:func:`simulate_batch` takes a list of runs, each with its own initial state,
references, plant parameters, noise key and level, light profile and integral gain
(the keywords of :func:`~lrmpc_jax.simulate.simulate`), stacks them and runs them as
one vmapped closed loop: one program per controller, horizon and number of runs,
whatever the scenarios are. ``lrmpc reproduce`` runs each controller's scenarios 1, 3
(the Monte-Carlo), 4 and the integral-action reruns this way.

The numbers are those of :func:`~lrmpc_jax.simulate.simulate` run by run, and of
:func:`~lrmpc_jax.monte_carlo` on the same draws, to rounding: a batched program, and a
batch of another size, orders a few sums differently (about 1e-14 in the states on the
paper's problem, often exactly equal; the RNMPC's min-max iterations can carry it to
~1e-10 in Monte-Carlo statistics). The tests compare them at 1e-10.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks, program_store
from .compile_options import FAST_COMPILE, at_top_level
from .montecarlo import MonteCarloResult, chunk_runs, run_result
from .simulate import check_estimator, check_integral_gain, sequence_np, simulate_core, split_light

__all__ = ["RUN_KEYS", "simulate_batch"]

#: the per-run keys :func:`simulate_batch` accepts (those of :func:`lrmpc_jax.simulate` that may differ per run)
RUN_KEYS = ("x0", "u_ref", "y_ref", "theta_plant", "key", "noise_std", "light", "integral_gain")


def _run_scenarios(ctrl, x0, u_ref, y_ref, theta, keys, noise_std, integral_gain, light_traced, estimator, *,
                   steps, light, fallback):
    """vmap of the closed loop over every per-run argument (the summaries as in ``monte_carlo``)."""

    def one(x0_, u_, y_, th, k, ns, ki, lt):
        tr = simulate_core(ctrl, x0_, u_, y_, th, k, ns, steps=steps, light=light if lt is None else lt,
                           fallback=fallback, integral_gain=ki, estimator=estimator)
        return run_result(tr, th)

    return jax.vmap(one)(x0, u_ref, y_ref, theta, keys, noise_std, integral_gain, light_traced)


_STATIC = ("steps", "light", "fallback")
_run_jit = program_store.jit(_run_scenarios, static_argnames=_STATIC)
#: the same program with the fast-compiling emitters (``simulate_batch(fast_compile=True)``)
_run_jit_fast = program_store.jit(_run_scenarios, static_argnames=_STATIC, compiler_options=FAST_COMPILE)


def _stack_runs(prob, runs, steps):
    """The runs' data, checked (in NumPy: no JAX operation per run) and stacked: a dict of arrays with a
    leading run axis, the static light (a plain function shared by every run, or None) and the stacked
    traced light (or None)."""
    n_ref = steps + prob.Np
    nu, ny, nx = prob.model.nu, prob.model.ny, prob.model.nx
    cols = {k: [] for k in RUN_KEYS}
    static_light, tree = [], []
    default_key = np.asarray(jax.random.PRNGKey(0))
    for i, r in enumerate(runs):
        if not isinstance(r, Mapping):
            raise ValueError(f"`runs[{i}]` must be a mapping of {', '.join(RUN_KEYS)}, got {type(r).__name__}")
        unknown = sorted(set(r) - set(RUN_KEYS))
        if unknown:
            raise ValueError(f"`runs[{i}]` has unknown key(s) {unknown}; the keys are {', '.join(RUN_KEYS)}")
        if "u_ref" not in r or "y_ref" not in r:
            raise ValueError(f"`runs[{i}]` must give both 'u_ref' and 'y_ref'")
        if not _checks.is_concrete(r):
            raise ValueError(f"`runs[{i}]` holds traced values: simulate_batch runs at top level (inside a "
                             f"transformation, jax.vmap lrmpc_jax.simulate.simulate_core)")
        x0 = _checks.check_array(f"runs[{i}]['x0']", prob.x0 if r.get("x0") is None else r["x0"], (nx,))
        prob.model.check_state(f"runs[{i}]['x0']", x0)
        cols["x0"].append(x0)
        cols["u_ref"].append(sequence_np(f"runs[{i}]['u_ref']", r["u_ref"], n_ref, nu))
        cols["y_ref"].append(sequence_np(f"runs[{i}]['y_ref']", r["y_ref"], n_ref, ny))
        th = _checks.check_array(f"runs[{i}]['theta_plant']",
                                 prob.theta_nom if r.get("theta_plant") is None else r["theta_plant"],
                                 (prob.model.ntheta,))
        if prob.model.theta_positive and np.any(th <= 0):
            raise ValueError(f"`runs[{i}]['theta_plant']` must be positive for the model {prob.model.name!r}")
        cols["theta_plant"].append(th)
        key = r.get("key")
        if key is None:
            key = default_key
        elif jnp.issubdtype(getattr(key, "dtype", np.float64), jax.dtypes.prng_key):
            key = np.asarray(jax.random.key_data(key))
        else:
            key = np.asarray(key)
        if key.shape != (2,) or key.dtype != np.uint32:
            raise ValueError(f"`runs[{i}]['key']` must be a PRNG key (jax.random.PRNGKey or jax.random.key), got "
                             f"shape {key.shape} and dtype {key.dtype}")
        cols["key"].append(key)
        ns = r.get("noise_std", 0.1)
        a = np.asarray(ns, dtype=np.float64)
        if a.ndim != 0 or not np.isfinite(a) or a < 0:
            raise ValueError(f"`runs[{i}]['noise_std']` must be a finite number >= 0, got {ns!r}")
        cols["noise_std"].append(a)
        ki = r.get("integral_gain", 0.0)
        try:
            check_integral_gain(ki)
        except ValueError as err:
            raise ValueError(f"`runs[{i}]['integral_gain']`: {err}") from None
        cols["integral_gain"].append(np.asarray(ki, np.float64))
        light = r.get("light")
        if light is not None and not callable(light):
            raise ValueError(f"`runs[{i}]['light']` must be None or a function t -> I")
        s, t = split_light(light, as_numpy=True)
        static_light.append(s)
        tree.append(None if t is None else jax.tree_util.tree_structure(t))
        cols["light"].append(t)
    if any(s is not static_light[0] for s in static_light) or len(set(map(str, tree))) > 1:
        raise ValueError("every run must have the same kind of `light`: all None, all the same function, or all "
                         "profiles of one type with numeric fields (e.g. lj.DayNightLight; "
                         "DayNightLight(amplitude=0.0) is a constant light)")
    stacked = {k: jnp.asarray(np.stack(v)) for k, v in cols.items() if k != "light"}
    light_traced = None if tree[0] is None else jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack(a)),
                                                                      *cols["light"])
    return stacked, static_light[0], light_traced


def simulate_batch(ctrl, runs: Sequence[Mapping[str, Any]], *, steps: int, fallback: str = "nonfinite",
                   estimator=None, chunk_size="auto", fast_compile: bool = False) -> MonteCarloResult:
    """Run different closed loops of one controller in one jitted, vmapped call.

    Args:
        ctrl: an MPC controller (NMPC, RNMPC, LRMPC, ...).
        runs: one mapping per closed loop, with any of the keys :data:`RUN_KEYS` --
            ``u_ref`` and ``y_ref`` (required), ``x0`` (default ``prob.x0``), ``theta_plant``
            (default ``theta_nom``), ``key`` (default ``PRNGKey(0)``), ``noise_std`` (default
            0.1), ``light`` (default None) and ``integral_gain`` (default 0) -- with the meaning
            they have in :func:`~lrmpc_jax.simulate.simulate`. Every run must have the same kind
            of light: all None, all the same plain function, or all profiles of one pytree type
            (e.g. :class:`lrmpc_jax.DayNightLight`, whose numbers may differ per run).
        steps: number of samples of every run (static).
        fallback, estimator: as in :func:`~lrmpc_jax.simulate.simulate` (shared by every run).
        chunk_size: runs per jitted call, as in :func:`~lrmpc_jax.monte_carlo` (``"auto"``: up
            to ``AUTO_CHUNK`` runs per call; the last chunk padded: one program).
        fast_compile: compile with XLA's faster-compiling CPU emitters
            (:mod:`lrmpc_jax.compile_options`).

    The adaptive plant and the fault models are those of :func:`~lrmpc_jax.simulate.simulate`
    and :func:`~lrmpc_jax.monte_carlo`, not offered here; the batch runs on the default device
    (:func:`~lrmpc_jax.monte_carlo` shards its runs over several).

    Returns:
        :class:`~lrmpc_jax.MonteCarloResult` with one row per run, in the order of ``runs``
        (``theta`` holds each run's ``theta_plant``); :func:`~lrmpc_jax.summarize` of a slice of
        it gives the statistics of those runs.

    Raises:
        ValueError: a bad argument or run entry (named, with the run's index).

    Examples:
        >>> import jax, lrmpc_jax as lj
        >>> prob = lj.paper_problem()
        >>> res = lj.simulate_batch(lj.NMPC(prob), [dict(u_ref=0.71, y_ref=25.0),
        ...                                          dict(u_ref=0.6, y_ref=24.0, noise_std=0.0)], steps=3)
        >>> res.x.shape, res.mean_error.shape
        ((2, 4, 3), (2,))
    """
    prob = getattr(ctrl, "prob", None)
    if prob is None or not callable(getattr(ctrl, "solve_core", None)):
        raise ValueError(f"`ctrl` must be a controller (lj.NMPC, lj.RNMPC, lj.LRMPC, ...), got {type(ctrl).__name__}")
    if not isinstance(steps, (int, np.integer)) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"`steps` must be an integer >= 1, got {steps!r}")
    if fallback not in ("nonfinite", "unconverged"):
        raise ValueError(f"`fallback` must be 'nonfinite' or 'unconverged', got {fallback!r}")
    if isinstance(runs, Mapping) or not isinstance(runs, Sequence) or len(runs) == 0:
        raise ValueError("`runs` must be a non-empty list of mappings (one per closed loop)")
    if not isinstance(fast_compile, (bool, np.bool_)):
        raise ValueError(f"`fast_compile` must be True or False, got {fast_compile!r}")
    check_estimator(estimator, prob)
    n = len(runs)
    chunk = chunk_runs(chunk_size, n)
    data, light, light_traced = _stack_runs(prob, runs, int(steps))
    args = (data["x0"], data["u_ref"], data["y_ref"], data["theta_plant"], data["key"], data["noise_std"],
            data["integral_gain"], light_traced)
    run = _run_jit_fast if fast_compile and at_top_level() else _run_jit
    pieces = []
    for start in range(0, n, chunk):
        m = min(chunk, n - start)

        def take(a, start=start, m=m):  # this chunk's rows, padded with copies of its last run: one shape
            a = a[start:start + m]
            return jnp.concatenate([a, jnp.repeat(a[-1:], chunk - m, axis=0)]) if m < chunk else a

        res = program_store.call(run, ctrl, *jax.tree_util.tree_map(take, args), estimator, steps=int(steps),
                                 light=light, fallback=fallback)
        pieces.append(jax.tree_util.tree_map(lambda a, m=m: a[:m], res) if m < chunk else res)
    if len(pieces) == 1:
        return pieces[0]
    return jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *pieces)
