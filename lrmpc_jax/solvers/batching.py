"""How a solver runs under ``jax.vmap``: lanes in sequence on CPU, derivatives unchanged.

A ``lax.while_loop`` under ``vmap`` runs every lane until the slowest has finished, and
a ``lax.cond`` becomes a ``select`` that evaluates both branches for every lane. For
solvers with data-dependent work (active-set loops, a lambda search that most lanes
skip in the hard case) running the lanes one after the other (``lax.map``) is faster
on CPU: each lane does only its own iterations and its own branch.

* :func:`lrmpc_jax.solvers.ineq_qp.sequential_vmap` does this for functions that need no
  derivatives (the active-set search itself).
* :func:`sequential_lanes` (here) does it for a differentiable function: the value is
  computed lane by lane, while ``jax.jvp``/``jax.grad`` (and their ``vmap``) use the
  function's own vectorised derivative, so gradients are exactly those of ``fun``.
  The value may differ from a vectorised evaluation of ``fun`` in the last bits
  (batched and single matrix products round differently), never more.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import custom_batching, lax

__all__ = ["sequential_lanes"]


def lanes_vmap(fun, batch_mode: str = "auto"):
    """``fun`` whose ``vmap`` runs the lanes in sequence (``lax.map``) on CPU or with ``batch_mode="map"``,
    in lock-step otherwise; no derivative rule (see :func:`sequential_lanes` for one)."""
    f = custom_batching.custom_vmap(fun)

    @f.def_vmap
    def _rule(axis_size, in_batched, *args):
        if not any(jax.tree_util.tree_leaves(in_batched)):
            out = f(*args)
            return out, jax.tree_util.tree_map(lambda _: False, out)
        if batch_mode == "map" or (batch_mode == "auto" and jax.default_backend() == "cpu"):
            bcast = lambda a, bt: a if bt else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
            full = tuple(jax.tree_util.tree_map(bcast, a, bt) for a, bt in zip(args, in_batched))
            out = lax.map(lambda xs: f(*xs), full)
        else:
            axes = tuple(jax.tree_util.tree_map(lambda b: 0 if b else None, bt) for bt in in_batched)
            out = jax.vmap(fun, in_axes=axes)(*args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return f


def sequential_lanes(fun, batch_mode: str = "auto", diff_fun=None):
    """``fun`` (positional pytree arguments of arrays) whose ``vmap`` runs lanes in sequence.

    ``batch_mode``: ``"auto"`` (sequential on CPU, plain ``vmap`` elsewhere), ``"map"``
    or ``"vmap"``. Derivatives: ``jax.jvp``/``jax.grad`` of the result differentiate
    ``fun`` itself (vectorised under ``vmap``), so they equal ``fun``'s; or ``diff_fun``, a
    function with the same values written for differentiation (e.g. a ``lax.cond`` on a
    lane's data replaced by a select of both branches: JAX batches the linearised rule, and a
    batched ``cond`` there puts ``stop_gradient`` on tangents, which reverse mode cannot transpose).
    """
    if batch_mode not in ("auto", "map", "vmap"):
        raise ValueError(f"`batch_mode` must be 'auto', 'map' or 'vmap', got {batch_mode!r}")
    if batch_mode == "vmap":
        return fun if diff_fun is None else diff_fun
    seq = lanes_vmap(fun, batch_mode)
    diff_fun = fun if diff_fun is None else diff_fun

    @jax.custom_jvp
    def g(*args):
        return seq(*args)

    @g.defjvp
    def _jvp(primals, tangents):
        return jax.jvp(diff_fun, primals, tangents)

    return g
