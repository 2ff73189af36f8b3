"""Multi-process JAX (``jax.distributed``) for studies that outgrow one machine.

One Python process per host (or per GPU) runs the SAME program; after
:func:`initialize`, ``jax.devices()`` lists the devices of every process and a
jitted computation over arrays sharded on a mesh of those devices runs each
process's share on its own devices (XLA inserts the collectives: gloo over TCP
on CPU, NCCL on GPU). :func:`~lrmpc_jax.montecarlo.monte_carlo` and the tuning
objective (:func:`~lrmpc_jax.tuning.make_objective`) use these helpers, so a
study runs unchanged under several processes::

    import lrmpc_jax as lj
    from lrmpc_jax import distributed

    distributed.initialize()              # LRMPC_COORDINATOR / LRMPC_NUM_PROCESSES / LRMPC_PROCESS_ID
    mc = lj.monte_carlo(lj.LRMPC(lj.paper_problem()), jax.random.PRNGKey(0), n_runs=10_000)
    if distributed.is_main_process():
        print(lj.summarize(mc))

:func:`initialize` must run before anything touches a JAX device (creating an
array, ``jax.devices()``, ``jax.process_index()``, building a problem).

Data placement (the run axis is the only one sharded, over the 1-D mesh axis ``"runs"``):

- :func:`shard_batch` puts a batch that every process holds in full (the
  Monte-Carlo draws: they depend only on the key, so every process computes the
  same ones cheaply) onto the global mesh with ``jax.make_array_from_callback``:
  each process copies only ITS rows to its devices.
- :func:`shard_local_batch` assembles a global batch from process-local pieces
  (``jax.make_array_from_process_local_data``): each process passes its own rows.
- :func:`gather` brings a sharded result to every process with
  ``jax.experimental.multihost_utils.process_allgather(..., tiled=True)``. Memory:
  that is an all-gather, so EVERY process ends with the WHOLE array in host memory
  (and transiently one full copy per local device, the replicated output of the
  all-gather) — ``n_runs x bytes per run`` on every process, not ``1 / n_processes``
  of it. ``monte_carlo`` therefore gathers chunk by chunk (device memory stays at
  one chunk) and ``monte_carlo(..., gather="summary")`` gathers only the per-run
  summaries (a few numbers per run) and drops the trajectories.
"""

from __future__ import annotations

import os
from typing import Any, Optional

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

__all__ = ["ENV_COORDINATOR", "ENV_NUM_PROCESSES", "ENV_PROCESS_ID", "initialize", "is_multiprocess",
    "is_main_process", "global_mesh", "run_sharding", "shard_batch", "shard_local_batch", "gather", "to_local"]

ENV_COORDINATOR = "LRMPC_COORDINATOR"
ENV_NUM_PROCESSES = "LRMPC_NUM_PROCESSES"
ENV_PROCESS_ID = "LRMPC_PROCESS_ID"
AXIS = "runs"


def _int_arg(name, v, env):
    if v is None:
        return None
    try:
        iv = int(v)
    except (TypeError, ValueError):
        iv = None
    if iv is None or isinstance(v, bool) or (isinstance(v, float) and v != iv):
        src = f" (from ${env})" if isinstance(v, str) else ""
        raise ValueError(f"`{name}` must be an integer{src}, got {v!r}")
    return iv


def initialize(coordinator: Optional[str] = None, num_processes: Optional[int] = None,
               process_id: Optional[int] = None, *, auto: bool = False, local_device_ids=None,
               initialization_timeout: int = 300, heartbeat_timeout_seconds: int = 100) -> bool:
    """Start the multi-process runtime (``jax.distributed.initialize``) if asked to.

    Arguments left ``None`` are read from ``$LRMPC_COORDINATOR`` (``HOST:PORT`` of process 0),
    ``$LRMPC_NUM_PROCESSES`` and ``$LRMPC_PROCESS_ID``. With none of the three given anywhere
    this is a no-op (one process) unless ``auto=True``, which lets ``jax.distributed`` detect
    the cluster itself (SLURM ``srun``, Open MPI ``mpirun``, TPU pods; the arguments found are
    still passed through). ``num_processes == 1`` is a no-op too.

    On CPU the cross-process collectives are gloo (``jax_cpu_collectives_implementation``,
    JAX's default since 0.4.3x; set here when unset).

    Args:
        coordinator: ``"HOST:PORT"`` of process 0 (the same on every process).
        num_processes: number of processes (>= 1).
        process_id: this process, ``0 <= process_id < num_processes``.
        auto: fall back to ``jax.distributed``'s own cluster detection for what is missing.
        local_device_ids, initialization_timeout, heartbeat_timeout_seconds: passed on.

    Returns:
        True when several processes are running (started now or before), else False.

    Raises:
        ValueError: a malformed argument or environment variable (named), or only some of the
            three given without ``auto``.
    """
    coordinator = coordinator if coordinator is not None else os.environ.get(ENV_COORDINATOR) or None
    num_processes = _int_arg("num_processes", num_processes if num_processes is not None
                             else os.environ.get(ENV_NUM_PROCESSES) or None, ENV_NUM_PROCESSES)
    process_id = _int_arg("process_id", process_id if process_id is not None
                          else os.environ.get(ENV_PROCESS_ID) or None, ENV_PROCESS_ID)
    if jax.distributed.is_initialized():
        return jax.process_count() > 1
    given = [v is not None for v in (coordinator, num_processes, process_id)]
    if not any(given) and not auto:
        return False
    if num_processes is not None and num_processes < 1:
        raise ValueError(f"`num_processes` must be >= 1, got {num_processes}")
    if num_processes == 1 and not auto:
        return False
    if not auto and not all(given):
        missing = [n for n, g in zip(("coordinator", "num_processes", "process_id"), given) if not g]
        raise ValueError(f"give `coordinator`, `num_processes` and `process_id` together (or set $"
                         f"{ENV_COORDINATOR}, ${ENV_NUM_PROCESSES}, ${ENV_PROCESS_ID}; or auto=True): missing "
                         f"{', '.join(missing)}")
    if coordinator is not None:
        host, _, port = str(coordinator).rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"`coordinator` must be 'HOST:PORT', got {coordinator!r}")
    if process_id is not None and (process_id < 0 or (num_processes is not None and process_id >= num_processes)):
        raise ValueError(f"`process_id` must be in [0, num_processes), got {process_id} (num_processes="
                         f"{num_processes})")
    try:
        if jax.config.values.get("jax_cpu_collectives_implementation") in (None, "none"):
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except Exception:  # an option name this JAX does not know: keep its default
        pass
    kw = {}
    if local_device_ids is not None:
        kw["local_device_ids"] = local_device_ids
    jax.distributed.initialize(coordinator, num_processes, process_id, initialization_timeout=initialization_timeout,
                               heartbeat_timeout_seconds=heartbeat_timeout_seconds, **kw)
    return jax.process_count() > 1


def is_multiprocess() -> bool:
    """Several JAX processes (``jax.process_count() > 1``)."""
    return jax.process_count() > 1


def is_main_process() -> bool:
    """Process 0 (always True with one process): the one that prints and writes files."""
    return jax.process_index() == 0


def global_mesh(axis: str = AXIS) -> Mesh:
    """1-D mesh over ``jax.devices()``: every device of every process, ordered by process."""
    return Mesh(np.array(jax.devices()), (axis,))


def run_sharding(mesh: Optional[Mesh] = None) -> NamedSharding:
    """Leading (run) axis sharded over the mesh axis, the others replicated."""
    mesh = global_mesh() if mesh is None else mesh
    return NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))


def _check_divisible(name, n, mesh):
    nd = mesh.devices.size
    if n % nd:
        raise ValueError(f"`{name}`: the leading (run) axis ({n}) must be a multiple of the {nd} devices of the "
                         "mesh; pad it (monte_carlo pads with copies of the last run)")


def shard_batch(x, mesh: Optional[Mesh] = None):
    """A batch every process holds in full (same values everywhere) -> a global array sharded
    over the runs; each process transfers only its own rows (``jax.make_array_from_callback``)."""
    mesh = global_mesh() if mesh is None else mesh
    sh = run_sharding(mesh)
    if isinstance(x, jax.Array) and x.sharding == sh:
        return x
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):  # typed keys
        return jax.random.wrap_key_data(shard_batch(jax.random.key_data(x), mesh), impl=jax.random.key_impl(x))
    a = np.asarray(x)
    _check_divisible("x", a.shape[0], mesh)
    return jax.make_array_from_callback(a.shape, sh, lambda idx: a[idx])


def shard_local_batch(x_local, mesh: Optional[Mesh] = None):
    """This process's rows -> a global array sharded over the runs
    (``jax.make_array_from_process_local_data``; processes' rows in process order)."""
    mesh = global_mesh() if mesh is None else mesh
    return jax.make_array_from_process_local_data(run_sharding(mesh), np.asarray(x_local))


def gather(tree: Any) -> Any:
    """Every array of ``tree`` in full on every process, as NumPy arrays.

    Fully addressable arrays (one process) are simply fetched; arrays spanning other
    processes' devices go through ``process_allgather(tiled=True)`` (an all-gather: each
    process ends with the whole array; see the module docstring for the memory)."""
    def one(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            if a.is_fully_replicated:
                return np.asarray(a.addressable_data(0))
            from jax.experimental import multihost_utils

            return multihost_utils.process_allgather(a, tiled=True)
        return np.asarray(a)

    return jax.tree_util.tree_map(one, tree)


def to_local(tree: Any) -> Any:
    """Replicated global arrays (a loss, a gradient) -> process-local copies on this process's
    first device (so eager code, e.g. an optax update, can mix them with local arrays)."""
    def one(a):
        if isinstance(a, jax.Array) and not a.is_fully_addressable:
            if not a.is_fully_replicated:
                raise ValueError("`tree`: to_local needs replicated arrays; use gather() for sharded ones")
            return a.addressable_data(0)
        return a

    return jax.tree_util.tree_map(one, tree)
