"""Resumable Monte-Carlo studies on disk: ``monte_carlo(..., out=DIR, resume=True)``.

A study is cut into chunks of ``chunk_size`` runs (the ``monte_carlo`` chunks). Each
finished chunk is written to ``DIR/chunk_000000.npz`` ATOMICALLY: to a temporary file
in ``DIR``, flushed and ``fsync``-ed, then ``os.replace``-d onto its name (and the folder
``fsync``-ed), so a chunk file is either complete or absent, whatever kills the process.
``DIR/manifest.json`` records what the chunks are results OF: package and JAX versions,
the controller's type and a hash of its static configuration and problem data, the PRNG
key, ``n_runs``, the chunk size, a hash of the plant draws (``thetas``), ``steps``, the
noise, the references, the initial state and every other setting. Rerunning with
``resume=True`` and a matching manifest loads the finished chunks and computes only the
others; a manifest that differs in any field is refused (``ValueError`` naming the
field): results of different studies are never mixed. Each chunk also carries the hash
of its manifest and its run range, and is checked when loaded (a chunk that fails the
check is computed again). ``DIR/study_log.jsonl`` gets one line per chunk computed (index,
runs, process id, seconds), so one can see what a rerun did.

Before anything is computed the folder is checked: writable (a probe file is written,
``fsync``-ed and removed) and with enough free space for the chunks still to write (an
estimate from the result's shapes, ``jax.eval_shape``: no compute). Both failures are a
``ValueError`` about ``out``.

Why ``.npz`` rather than zarr: NumPy's own format needs no new dependency, one chunk is one
small self-describing file (dtypes and shapes included, loaded without pickle), and the
atomic write-then-rename protocol above is simple to get right for one file per chunk; a
zarr store is a tree of files per array, whose atomic update would need the same
per-chunk renames on top of a dependency. Files are uncompressed: closed-loop
trajectories are float64 noise-like data that compress poorly, and writing stays cheap
next to the compute.

Several processes (``jax.distributed``): every process computes its share of each chunk,
process 0 alone writes; ``DIR`` must be on a filesystem shared by the processes (on
resume, each reads the finished chunks). Resuming on a different number of devices or
processes is allowed (the chunk layout does not depend on it); the per-run numbers are
then equal up to XLA's batch-size-dependent rounding (≤1e-12 here), not necessarily bit
for bit.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["MANIFEST", "LOG", "manifest_for", "run_study", "chunk_path", "load_study"]

MANIFEST = "manifest.json"
LOG = "study_log.jsonl"
FORMAT = 1
_TMP_PREFIX = ".tmp-"


def chunk_path(out: str, index: int) -> str:
    """File of chunk ``index`` of the study in ``out``."""
    return os.path.join(out, f"chunk_{index:06d}.npz")


def _stable(text: str) -> str:
    return re.sub(r" at 0x[0-9a-fA-F]+", "", text)  # object ids in reprs change between processes


def _as_numpy(leaf):
    if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    return np.asarray(leaf)


def _digest(obj) -> str:
    """sha256 of a pytree: its structure (static fields included, object ids removed) and its data."""
    h = hashlib.sha256()
    leaves, treedef = jax.tree_util.tree_flatten(obj)
    h.update(_stable(str(treedef)).encode())
    for leaf in leaves:
        if callable(leaf) and not isinstance(leaf, (jax.Array, np.ndarray)):
            h.update(f"{getattr(leaf, '__module__', '')}.{getattr(leaf, '__qualname__', repr(leaf))}".encode())
            continue
        a = np.ascontiguousarray(_as_numpy(leaf))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _jsonable(v):
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if callable(v) and not isinstance(v, (jax.Array, np.ndarray)) and jax.tree_util.tree_leaves(v) in ([], [v]):
        return f"{getattr(v, '__module__', '')}.{getattr(v, '__qualname__', repr(v))}"  # a plain function
    if isinstance(v, (jax.Array, np.ndarray, np.generic)):
        a = _as_numpy(v)
        if a.size <= 16:
            return a.tolist()
    return "sha256:" + _digest(v)


def manifest_for(*, ctrl, key, thetas, n_runs: int, chunk: int, settings: dict, structure) -> dict:
    """The manifest of a study (see the module docstring); ``structure`` is the pytree of
    ``jax.ShapeDtypeStruct`` of one chunk's result."""
    import lrmpc_jax

    return {
        "format": FORMAT,
        "lrmpc_jax_version": lrmpc_jax.__version__,
        "jax_version": jax.__version__,
        "controller": type(ctrl).__name__,
        "controller_hash": _digest(ctrl),
        "key": _as_numpy(key).tolist(),
        "n_runs": int(n_runs),
        "chunk_size": int(chunk),
        "thetas_hash": _digest(thetas),
        **{k: _jsonable(v) for k, v in sorted(settings.items())},
        "result_structure": _digest(jax.tree_util.tree_map(lambda s: np.zeros((0,) + s.shape[1:], s.dtype),
                                                           structure)),
    }


def _fsync_dir(path):
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write(path: str, write: Callable[[Any], None]):
    """``write(file)`` into a temporary file next to ``path``, fsync, rename onto ``path``."""
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX, suffix=".part", dir=d)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(d)


def _check_folder(out: str, need_bytes: int):
    """Writable (probe file) and enough free space, else ValueError about ``out``."""
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise ValueError(f"`out`: cannot create the study folder {out!r}: {e}") from None
    probe = os.path.join(out, f"{_TMP_PREFIX}probe-{os.getpid()}-{jax.process_index()}")
    try:
        with open(probe, "wb") as f:
            f.write(b"\0" * 4096)
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        raise ValueError(f"`out`: the study folder {out!r} is not writable: {e}") from None
    finally:
        try:
            os.unlink(probe)
        except OSError:
            pass
    free = shutil.disk_usage(out).free
    margin = 16 << 20
    if free < need_bytes + margin:
        raise ValueError(f"`out`: not enough free space in {out!r} for the study: about {need_bytes / 2**20:.1f} MiB "
                         f"to write (+16 MiB margin), {free / 2**20:.1f} MiB free; free some space, choose another "
                         "folder, or use gather='summary' (per-run summaries only)")


def _read_manifest(out):
    path = os.path.join(out, MANIFEST)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"`out`: the manifest {path!r} cannot be read ({e}); remove the folder or choose another") from None


def _compare(stored: dict, now: dict, out: str):
    for k in list(now) + [k for k in stored if k not in now]:
        if stored.get(k, "<absent>") != now.get(k, "<absent>"):
            def short(v):
                t = json.dumps(v)
                return t if len(t) <= 120 else t[:117] + "..."

            raise ValueError(f"`out`: the study in {out!r} was made with other settings: {k!r} differs (stored "
                             f"{short(stored.get(k, '<absent>'))}, now {short(now.get(k, '<absent>'))}); results of "
                             "different studies are never mixed: use another folder, or the same settings")


def _load_chunk(path, sha, start, stop, spec):
    """Leaves of a finished chunk, or None when missing or failing the checks."""
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["manifest_sha"]) != sha or int(z["start"]) != start or int(z["stop"]) != stop:
                return None
            leaves = [z[f"l{i}"] for i in range(len(spec))]
    except Exception:  # truncated/corrupt file (cannot happen with the atomic writes, but be safe)
        return None
    for a, s in zip(leaves, spec):
        if a.shape != (stop - start,) + tuple(s.shape[1:]) or a.dtype != s.dtype:
            return None
    return leaves


def _log(out, rec):
    with open(os.path.join(out, LOG), "a") as f:
        f.write(json.dumps(rec) + "\n")
        f.flush()
        os.fsync(f.fileno())


def run_study(out: str, run_chunk, structure, *, ctrl, key, thetas, n_runs: int, chunk: int, settings: dict,
              resume: bool = False, progress: bool = True, as_jax: bool = True):
    """Run (or resume) a chunked study in ``out``; the result as ``monte_carlo`` returns it.

    ``run_chunk(start, stop)`` -> (padded chunk result, runs) computes runs [start, stop);
    ``structure()`` -> the chunk result's ``jax.ShapeDtypeStruct`` pytree (no compute).
    Called by :func:`~lrmpc_jax.montecarlo.monte_carlo` with ``out=``; not meant to be
    called directly.
    """
    from . import distributed

    if not isinstance(out, (str, os.PathLike)):
        raise ValueError(f"`out` must be a folder path, got {out!r}")
    out = os.fspath(out)
    main = distributed.is_main_process()
    spec_tree = structure()
    spec, treedef = jax.tree_util.tree_flatten(spec_tree)
    man = manifest_for(ctrl=ctrl, key=key, thetas=thetas, n_runs=n_runs, chunk=chunk, settings=settings,
                       structure=spec_tree)
    sha = hashlib.sha256(json.dumps(man, sort_keys=True).encode()).hexdigest()
    stored = _read_manifest(out) if os.path.isdir(out) else None
    if stored is None and os.path.isdir(out) and glob.glob(os.path.join(out, "chunk_*.npz")):
        raise ValueError(f"`out`: {out!r} holds chunk files but no {MANIFEST}; remove them or choose another folder")
    if stored is not None:
        if not resume:
            raise ValueError(f"`out`: {out!r} already holds a study ({MANIFEST}); pass resume=True to continue it, "
                             "or choose another folder")
        _compare(stored, man, out)
    bounds = [(s, min(s + chunk, n_runs)) for s in range(0, n_runs, chunk)]
    done = {}
    if stored is not None:
        for i, (s, e) in enumerate(bounds):
            leaves = _load_chunk(chunk_path(out, i), sha, s, e, spec)
            if leaves is not None:
                done[i] = leaves
    if distributed.is_multiprocess():  # everyone computes the chunks process 0 found missing
        from jax.experimental import multihost_utils

        mask = np.array([i in done for i in range(len(bounds))], np.int32)
        mask = np.asarray(multihost_utils.broadcast_one_to_all(mask))
        for i in range(len(bounds)):
            if mask[i] and i not in done:
                leaves = _load_chunk(chunk_path(out, i), sha, *bounds[i], spec)
                if leaves is None:
                    raise ValueError(f"`out`: chunk {i} of {out!r} is on process 0's disk but not readable here: "
                                     "with several processes the study folder must be shared")
                done[i] = leaves
            elif not mask[i]:
                done.pop(i, None)
    pending = [i for i in range(len(bounds)) if i not in done]
    per_run = sum(int(np.prod(s.shape[1:], dtype=np.int64)) * s.dtype.itemsize for s in spec)
    need = per_run * sum(bounds[i][1] - bounds[i][0] for i in pending) + 4096 * len(pending)
    _check_folder(out, need if main else 0)
    if main:
        for tmp in glob.glob(os.path.join(out, _TMP_PREFIX + "*")):  # leftovers of a killed run
            try:
                os.unlink(tmp)
            except OSError:
                pass
        if stored is None:
            _atomic_write(os.path.join(out, MANIFEST), lambda f: f.write(json.dumps(man, indent=1).encode()))
            if os.path.exists(os.path.join(out, LOG)):
                os.unlink(os.path.join(out, LOG))
        _log(out, {"event": "start", "chunks": len(bounds), "finished": len(done), "pending": len(pending),
                   "pid": os.getpid(), "time": time.time()})
    from tqdm.auto import tqdm

    bar = tqdm(total=len(bounds), initial=len(done), unit="chunk", desc="monte-carlo study",
               disable=not (progress and main))
    try:
        for i in pending:
            s, e = bounds[i]
            t0 = time.perf_counter()
            res, m = run_chunk(s, e)
            leaves = [np.asarray(a)[:m] for a in jax.tree_util.tree_leaves(distributed.gather(res))]
            if len(leaves) != len(spec):
                raise RuntimeError("the chunk result does not have the structure announced by jax.eval_shape")
            done[i] = leaves
            if main:
                arrays = {f"l{j}": a for j, a in enumerate(leaves)}

                def write(f, arrays=arrays, s=s, e=e):
                    np.savez(f, manifest_sha=np.array(sha), start=np.array(s), stop=np.array(e), **arrays)

                _atomic_write(chunk_path(out, i), write)
                _log(out, {"event": "chunk", "index": i, "start": s, "stop": e, "pid": os.getpid(),
                           "seconds": time.perf_counter() - t0, "time": time.time()})
            bar.update(1)
    finally:
        bar.close()
    return _assemble(done, len(bounds), treedef, as_jax)


def _assemble(done, n_chunks, treedef, as_jax):
    cat = [np.concatenate([done[i][j] for i in range(n_chunks)]) if n_chunks > 1 else done[0][j]
           for j in range(len(done[0]))]
    if as_jax:
        cat = [jnp.asarray(a) for a in cat]
    return jax.tree_util.tree_unflatten(treedef, cat)


def load_study(out: str):
    """The manifest of the study in ``out`` and how many of its chunks are finished
    (to look at a study without the controller; resume it with ``monte_carlo(..., resume=True)``)."""
    man = _read_manifest(out)
    if man is None:
        raise ValueError(f"`out`: no {MANIFEST} in {out!r}")
    n_chunks = -(-man["n_runs"] // man["chunk_size"])
    finished = sum(os.path.exists(chunk_path(out, i)) for i in range(n_chunks))
    return man, {"chunks": n_chunks, "finished": finished}
