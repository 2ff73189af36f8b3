"""A store of compiled programs that outlives the process: a rerun skips tracing, lowering and compiling.

JAX's persistent compilation cache saves XLA's *compile* step on a rerun, but its key is
the lowered program, so every rerun still traces and lowers each program first: for
``lrmpc reproduce --quick`` about 12 s of its 25 s rerun. This store keeps the compiled
executable itself (``jax.experimental.serialize_executable``) under a key computed from
the *call* (which function, the structure and static data of its arguments, the shapes
and dtypes of its arrays, the versions and sources involved), so a rerun loads it in a
few hundred milliseconds. The executable is the same one a plain ``jax.jit`` call
compiles, so results are bit-for-bit those of an uncached run.

The library never turns it on by itself. The ``lrmpc`` command line does (in a
``programs/`` subfolder of its cache folder, see ``README.md``; ``LRMPC_CACHE_DIR=off``
or ``LRMPC_PROGRAM_STORE=off`` turns it off); a script can call :func:`enable`, and
``LRMPC_PROGRAM_STORE=<folder>`` in the environment turns it on in that folder for
every process that imports ``lrmpc_jax``.

The key. A call is stored only when everything that shapes its program can be written
down stably across processes; otherwise it runs as a plain jitted call (counted in
:func:`stats` as ``uncacheable``). The key holds

* the versions of Python, jax, jaxlib, numpy and the JAX libraries used here, a hash of
  every source file of ``lrmpc_jax``, the backend and device, ``XLA_FLAGS``, JAX's
  tracing configuration at the call (what ``jax.jit``'s own cache is keyed by) and this
  package's compiler options;
* the jitted function (module, name) and its ``jax.jit`` options (made by :func:`jit`);
* every pytree node type of the arguments with its static (auxiliary) data, and every
  static argument, written by :func:`describe`: numbers, strings, tuples, dicts,
  NumPy arrays (by content), dataclasses and named tuples field by field, functions by
  module, name, bytecode, constants, defaults, closure contents and the globals they read
  (for functions outside ``lrmpc_jax``, whose sources are hashed as a whole). Anything
  else (an object without a stable description) makes the call uncacheable;
* the shape, dtype and weak type of every array argument.

Only calls at top level (outside every JAX transformation), in a single process on a
single device, are stored. What the key cannot see: ``lrmpc_jax``'s own module globals
are pinned by its source hash, so a *monkeypatched* library function (a test injecting a
failure, say) is invisible to it; turn the store off (:func:`disable`) around such code.

Files are written atomically (a reader never sees half a
file); a file that cannot be read, or whose first call fails, is deleted and the call
compiles again (and rewrites it). The folder is kept under ``LRMPC_PROGRAM_STORE_MAX_MB``
(default 2048) by deleting the least recently used programs. Each file is a pickle: point
the store only at a folder you trust, as for any cache of executables.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import functools
import hashlib
import os
import pickle
import sys
import threading
import time
import types

import jax
import numpy as np

__all__ = ["enable", "disable", "folder", "jit", "call", "describe", "stats", "env_setting", "Uncacheable"]

_FORMAT = 1
_lock = threading.Lock()
_compile_lock = threading.Lock()
_state = {"folder": None}
_MEMORY: dict = {}  # key -> jax.stages.Compiled (this process)
_KEYS: dict = {}  # (function, treedef, avals, static) -> key, so a repeated call skips describing
_STATS = {"loaded": 0, "stored": 0, "reused": 0, "uncacheable": 0, "load_s": 0.0, "store_s": 0.0, "errors": 0}


class Uncacheable(Exception):
    """An argument has no stable description (see :func:`describe`)."""


_ENV = "LRMPC_PROGRAM_STORE"
_OFF = ("off", "0", "none", "false", "no")


def env_setting():
    """``LRMPC_PROGRAM_STORE`` read: ``None`` (unset), ``"off"``, or a folder."""
    v = os.environ.get(_ENV)
    if v is None or not v.strip():
        return None
    return "off" if v.strip().lower() in _OFF else v


def enable(path: str) -> str:
    """Keep compiled programs in ``path`` (created if needed) from now on; returns it."""
    os.makedirs(path, exist_ok=True)
    _state["folder"] = path
    return path


def disable() -> None:
    """Stop using the store (programs already loaded in this process stay in memory)."""
    _state["folder"] = None


def folder():
    """The store's folder, or None when it is off."""
    return _state["folder"]


def stats() -> dict:
    """Counts of this process: programs ``loaded`` from the folder, ``stored`` to it (compiled
    here), ``reused`` from memory, calls that were ``uncacheable``, seconds loading / storing,
    and ``errors`` (unreadable or unwritable files, each one handled as a miss)."""
    with _lock:
        return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in _STATS.items()}


# ----------------------------------------------------------------------------- describing values

def _qualname(obj) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', getattr(obj, '__name__', '?'))}"


def _digest(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()[:24]


def _describe_code(co, seen) -> str:
    consts = ",".join(_describe_code(c, seen) if isinstance(c, types.CodeType) else describe(c, seen)
                      for c in co.co_consts)
    return f"code({_digest(co.co_code)};{co.co_names};{consts})"


def _own(module) -> bool:
    return module == "lrmpc_jax" or str(module).startswith("lrmpc_jax.")


def _library(module) -> bool:
    """Modules whose code is pinned by the versions in the key (not described further)."""
    root = str(module).split(".")[0]
    return root in ("jax", "jaxlib", "numpy", "scipy", "diffrax", "equinox", "optax", "jaxopt", "lineax",
                    "optimistix", "builtins", "math", "operator", "functools")


def _describe_function(fn, seen) -> str:
    parts = [f"fn:{_qualname(fn)}", _describe_code(fn.__code__, seen), describe(fn.__defaults__, seen),
             describe(fn.__kwdefaults__, seen)]
    if fn.__closure__:
        cells = []
        for c in fn.__closure__:
            try:
                cells.append(describe(c.cell_contents, seen))
            except ValueError:  # an empty cell
                cells.append("<empty>")
        parts.append("closure(" + ",".join(cells) + ")")
    if not _own(fn.__module__):  # lrmpc_jax's own globals are pinned by its source hash
        g = fn.__globals__
        used = []
        for name in fn.__code__.co_names:
            if name in g:
                v = g[name]
                used.append(f"{name}=" + (f"module:{v.__name__}" if isinstance(v, types.ModuleType)
                                           else describe(v, seen)))
        parts.append("globals(" + ",".join(used) + ")")
    return "(" + ";".join(parts) + ")"


def describe(obj, seen=None) -> str:
    """A description of ``obj`` that is the same in every process for equal values, or
    :class:`Uncacheable` (see the module docstring for what is described and how)."""
    if seen is None:
        seen = set()
    if obj is None or type(obj) in (bool, int, float, complex, str, bytes):  # exact types: IntEnum etc. below
        return f"{type(obj).__name__}:{obj!r}"
    if obj is Ellipsis or obj is NotImplemented:
        return repr(obj)
    if type(obj) is slice:
        return f"slice({describe(obj.start, seen)},{describe(obj.stop, seen)},{describe(obj.step, seen)})"
    if isinstance(obj, enum.Enum):
        return f"enum:{_qualname(type(obj))}.{obj.name}"
    if isinstance(obj, np.dtype):
        return f"dtype:{obj.str}"
    if isinstance(obj, (np.ndarray, np.generic)):
        a = np.asarray(obj)
        if a.dtype == object:
            raise Uncacheable("an object array")
        return f"array:{a.dtype.str}{a.shape}:{_digest(np.ascontiguousarray(a).tobytes())}"
    if isinstance(obj, jax.Array):
        if isinstance(obj, jax.core.Tracer):
            raise Uncacheable("a traced value in static data")
        return describe(np.asarray(obj), seen)
    if isinstance(obj, type):
        return f"type:{_qualname(obj)}"
    if isinstance(obj, types.ModuleType):
        return f"module:{obj.__name__}"
    ident = id(obj)
    if ident in seen:  # a cycle (a function reading itself from its globals, ...)
        return f"<cycle:{_qualname(obj) if hasattr(obj, '__qualname__') else type(obj).__name__}>"
    seen = seen | {ident}
    if type(obj) in (tuple, list):
        return f"{type(obj).__name__}(" + ",".join(describe(v, seen) for v in obj) + ")"
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):  # a named tuple
        return f"nt:{_qualname(type(obj))}(" + ",".join(describe(v, seen) for v in obj) + ")"
    if type(obj) is dict:
        items = sorted((describe(k, seen), describe(v, seen)) for k, v in obj.items())
        return "dict(" + ",".join(f"{k}:{v}" for k, v in items) + ")"
    if type(obj) in (set, frozenset):
        return f"{type(obj).__name__}(" + ",".join(sorted(describe(v, seen) for v in obj)) + ")"
    if dataclasses.is_dataclass(obj):
        fields = ",".join(f"{f.name}={describe(getattr(obj, f.name), seen)}" for f in dataclasses.fields(obj))
        return f"dc:{_qualname(type(obj))}({fields})"
    if isinstance(obj, functools.partial):
        return (f"partial({describe(obj.func, seen)};{describe(obj.args, seen)};"
                f"{describe(dict(obj.keywords), seen)})")
    if isinstance(obj, types.MethodType):
        return f"method({describe(obj.__func__, seen)};{describe(obj.__self__, seen)})"
    if isinstance(obj, types.FunctionType):
        if _library(obj.__module__):
            return f"fn:{_qualname(obj)}"
        return _describe_function(obj, seen)
    if callable(obj) and _library(getattr(obj, "__module__", None)) and hasattr(obj, "__qualname__"):
        return f"lib:{_qualname(obj)}"  # builtins, ufuncs, jax's jitted functions (jnp.sin, ...)
    raise Uncacheable(f"no stable description of a {type(obj).__name__}")


def _describe_tree(treedef, seen) -> str:
    data = treedef.node_data()
    children = treedef.children()
    if data is None:
        return "*"
    typ, aux = data
    return f"{_qualname(typ)}[{describe(aux, seen)}](" + ",".join(_describe_tree(c, seen) for c in children) + ")"


@functools.cache
def _environment() -> str:
    from importlib import metadata

    from . import compile_options

    versions = []
    for dist in ("jax", "jaxlib", "numpy", "scipy", "diffrax", "equinox", "optax", "jaxopt", "lineax",
                 "optimistix"):
        try:
            versions.append(f"{dist}={metadata.version(dist)}")
        except metadata.PackageNotFoundError:
            versions.append(f"{dist}=-")
    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        for fn in sorted(filenames):
            if fn.endswith(".py"):
                path = os.path.join(dirpath, fn)
                h.update(os.path.relpath(path, root).encode())
                with open(path, "rb") as f:
                    h.update(f.read())
    dev = jax.devices()[0]
    return ";".join([f"format={_FORMAT}", f"python={sys.version_info[:3]}", *versions, f"src={h.hexdigest()}",
                     f"device={dev.platform}/{getattr(dev, 'device_kind', '?')}/{dev.client.platform_version}",
                     f"xla_flags={os.environ.get('XLA_FLAGS', '')}", f"options={compile_options.FAST_COMPILE}"])


def _trace_context():
    """JAX's configuration that shapes tracing (x64, matmul precision, debug flags, ...): the
    values jit's own cache is keyed by; read at every call (a script may change them)."""
    try:
        from jax._src import config as jax_config

        return jax_config.trace_context()
    except Exception:  # pragma: no cover - a JAX without it
        return None


def _describe_trace_context(ctx) -> str:
    import re

    return re.sub(r" at 0x[0-9a-f]+", "", repr(ctx))  # the (empty, at top level) axis environment object


_PY_SCALARS = (bool, int, float, complex)


def _aval(x) -> tuple:
    """(shape, dtype, weak type) of an argument leaf, as ``jax.jit`` sees it (fast paths for
    the common leaves: this runs at every call)."""
    t = type(x)
    if t is np.ndarray:
        return (x.shape, x.dtype, False)  # the dtype object: hashing it is cheap, str() is not
    if t in _PY_SCALARS:
        return ((), t.__name__, True)  # a Python scalar is weakly typed under jit
    if isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer):
        return (x.shape, x.dtype, x.weak_type)
    a = jax.typeof(x)
    return (tuple(a.shape), a.dtype, bool(getattr(a, "weak_type", False)))


def _key(fn, label, leaves, treedef, static_kwargs):
    """(key, digest) of a call, or None when it cannot be stored."""
    avals = tuple(_aval(x) for x in leaves)
    static_items = tuple(sorted(static_kwargs.items()))
    ctx = _trace_context()
    memo = (id(fn), treedef, avals, static_items, ctx)
    try:
        hit = _KEYS.get(memo)
    except TypeError:  # unhashable static data
        hit = None
        memo = None
    if hit is not None:
        return hit
    try:
        text = "|".join([_environment(), f"trace={_describe_trace_context(ctx)}",
                         f"fn:{label}",
                         _describe_tree(treedef, set()), repr(avals),
                         describe({k: v for k, v in static_items}, set())])
    except (Uncacheable, RecursionError):
        return None
    out = (text, hashlib.sha256(text.encode()).hexdigest())
    if memo is not None:
        _KEYS[memo] = out
    return out


# ----------------------------------------------------------------------------- the store


def _skeleton(out_tree):
    return jax.tree_util.tree_unflatten(out_tree, list(range(out_tree.num_leaves)))


def _runtime_ready():
    """What JAX sets up while *lowering* a program and a loaded one needs as well: the CPU LAPACK
    kernels (eigh, Cholesky, ...) get their function pointers on the first lowering of a
    linear-algebra call; without it a loaded executable crashes in its first LAPACK call."""
    try:
        from jax._src.lax import linalg
    except ImportError:  # pragma: no cover
        return
    init = getattr(linalg, "initialize_lapack", None)
    if init is not None:
        init()


def _load(path, text, in_tree):
    from jax.experimental import serialize_executable

    with open(path, "rb") as f:
        fmt, stored_text, blob, skeleton = pickle.load(f)
    if fmt != _FORMAT or stored_text != text:
        return None
    out_tree = jax.tree_util.tree_structure(pickle.loads(skeleton))
    _runtime_ready()
    return serialize_executable.deserialize_and_load(blob, in_tree, out_tree)


def _store(path, text, compiled):
    from jax.experimental import serialize_executable

    blob, _, out_tree = serialize_executable.serialize(compiled)
    skeleton = pickle.dumps(_skeleton(out_tree))
    pickle.loads(skeleton)  # the output types must load back (module-level classes)
    tmp = f"{path}.{os.getpid()}.{threading.get_ident()}.tmp"
    with open(tmp, "wb") as f:
        pickle.dump((_FORMAT, text, blob, skeleton), f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)


_HITS = [0, False]


def _persistent_hits() -> int:
    """JAX persistent-cache hits so far in this process (a listener registered on first use)."""
    if not _HITS[1]:
        import jax.monitoring

        def on_event(event, **kw):
            if event == "/jax/compilation_cache/cache_hits":
                _HITS[0] += 1

        jax.monitoring.register_event_listener(on_event)
        _HITS[1] = True
    return _HITS[0]


@contextlib.contextmanager
def _fresh_compile():
    """Compile without reading JAX's persistent compilation cache (it is still written): on the
    CPU, an executable loaded from that cache serializes without its kernels, so what goes
    into the store must be compiled here. Where JAX has no such internal hook, the caller
    notices the cache hit instead and does not store the program."""
    try:
        from jax._src import compiler
    except ImportError:  # pragma: no cover
        yield
        return
    if getattr(compiler, "_cache_read", None) is None:  # pragma: no cover - another JAX
        yield
        return
    # several threads may compile at once (their compiles overlap: XLA releases the GIL): the hook
    # goes in with the first and comes out with the last (meanwhile other compiles of the process
    # skip the cache read too: slower, never wrong)
    with _compile_lock:
        if _FRESH[0] == 0:
            _FRESH[1] = compiler._cache_read
            compiler._cache_read = lambda *a, **k: (None, None)
        _FRESH[0] += 1
    try:
        yield
    finally:
        with _compile_lock:
            _FRESH[0] -= 1
            if _FRESH[0] == 0:
                compiler._cache_read = _FRESH[1]


_FRESH: list = [0, None]  # compiles inside _fresh_compile now, and JAX's own _cache_read meanwhile


_ONE_DEVICE: list = []


#: the store's size limit in MB (``LRMPC_PROGRAM_STORE_MAX_MB``, default 2048): past it, the least
#: recently used programs are deleted (a program is 0.5-2 MB; ``lrmpc reproduce`` stores 9)
def max_bytes() -> int:
    try:
        mb = float(os.environ.get("LRMPC_PROGRAM_STORE_MAX_MB", "2048"))
    except ValueError:
        mb = 2048.0
    return int(mb * 2**20)


def _prune(base):
    """Delete the least recently used ``*.program`` files while the folder is over :func:`max_bytes`."""
    files = []
    for name in os.listdir(base):
        if name.endswith(".program"):
            with contextlib.suppress(OSError):
                st = os.stat(os.path.join(base, name))
                files.append((st.st_mtime, st.st_size, name))
    total, limit = sum(f[1] for f in files), max_bytes()
    for _, size, name in sorted(files):
        if total <= limit:
            break
        with contextlib.suppress(OSError):
            os.remove(os.path.join(base, name))
            total -= size


def _storable() -> bool:
    from .compile_options import at_top_level

    if not _ONE_DEVICE:  # fixed once the backend is up
        _ONE_DEVICE.append(jax.process_count() == 1 and jax.device_count() == 1)
    return _ONE_DEVICE[0] and at_top_level()


_JITTED: dict = {}  # id(jitted function) -> (its description, static argument names, the function)


def jit(fun, *, static_argnames=(), **options):
    """``jax.jit(fun, static_argnames=..., **options)``, registered with the store so that
    :func:`call` can key its programs (the function and every jit option, e.g. its compiler
    options, are part of the key). Static arguments must be passed by keyword."""
    static_argnames = tuple(static_argnames)
    f = jax.jit(fun, static_argnames=static_argnames, **options)
    _JITTED[id(f)] = (f"{_qualname(fun)}{describe(dict(options, static_argnames=static_argnames))}",
                      static_argnames, f)
    return f


def call(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` for a function made by :func:`jit` (its static arguments by
    keyword, every positional argument traced): through the store when it is on and the call
    can be stored (see the module docstring), else the plain call."""
    entry = _JITTED.get(id(fn))
    base = _state["folder"]
    if entry is None or entry[2] is not fn or base is None or not _storable():
        return fn(*args, **kwargs)
    label, static_names = entry[0], entry[1]
    static_kwargs = {k: v for k, v in kwargs.items() if k in static_names}
    dyn_kwargs = {k: v for k, v in kwargs.items() if k not in static_names}
    leaves, in_tree = jax.tree_util.tree_flatten((args, dyn_kwargs))
    k = _key(fn, label, leaves, in_tree, static_kwargs)
    if k is None:
        with _lock:
            _STATS["uncacheable"] += 1
        return fn(*args, **dyn_kwargs, **static_kwargs)
    text, digest = k
    compiled = _MEMORY.get(digest)
    if compiled is not None:
        if compiled.in_tree != in_tree:  # equal descriptions, unequal static objects (two equal closures)
            return fn(*args, **dyn_kwargs, **static_kwargs)
        with _lock:
            _STATS["reused"] += 1
        return compiled(*args, **dyn_kwargs)
    path = os.path.join(base, digest + ".program")
    if os.path.exists(path):
        t0 = time.perf_counter()
        try:
            compiled = _load(path, text, in_tree)
        except Exception:  # unreadable, truncated by a crash, another format: recompile and rewrite
            compiled = None
            with _lock:
                _STATS["errors"] += 1
        if compiled is not None:
            try:  # the first call runs to completion here: a broken file fails now, not later in the user's code
                out = jax.block_until_ready(compiled(*args, **dyn_kwargs))
            except Exception:
                out = None
                with _lock:
                    _STATS["errors"] += 1
                with contextlib.suppress(OSError):
                    os.remove(path)
            if out is not None:
                with _lock:
                    _STATS["loaded"] += 1
                    _STATS["load_s"] += time.perf_counter() - t0
                with contextlib.suppress(OSError):
                    os.utime(path)  # recently used: kept by the pruning
                _MEMORY[digest] = compiled
                return out
    hits = _persistent_hits()
    with _fresh_compile():
        compiled = fn.lower(*args, **dyn_kwargs, **static_kwargs).compile()
    if _persistent_hits() != hits:  # read from JAX's cache after all: such an executable does not serialize
        _MEMORY[digest] = compiled
        return compiled(*args, **dyn_kwargs)
    if compiled.in_tree != in_tree:  # not the layout this store assumes: run it, do not store it
        with _lock:
            _STATS["uncacheable"] += 1
        return compiled(*args, **dyn_kwargs)
    t0 = time.perf_counter()
    try:
        _store(path, text, compiled)
        _prune(base)
        with _lock:
            _STATS["stored"] += 1
            _STATS["store_s"] += time.perf_counter() - t0
    except Exception:  # a full disk, an executable that cannot be serialized, ...: run unstored
        with _lock:
            _STATS["errors"] += 1
    _MEMORY[digest] = compiled
    return compiled(*args, **dyn_kwargs)


def _enable_from_env():
    """``LRMPC_PROGRAM_STORE=<folder>`` in the environment turns the store on at import (for a
    script, or every process a test session starts); unset or ``off``, it stays off."""
    v = env_setting()
    if v not in (None, "off"):
        try:
            enable(v)
        except OSError as e:
            print(f"lrmpc_jax: program store off ({v}: {e})", file=sys.stderr)


_enable_from_env()
