"""XLA compiler options: compile the single-run programs faster.

On the CPU, XLA generates the code of fused kernels with its *fusion emitters*
(MLIR-based) by default. Its older LLVM emitters (``xla_cpu_use_fusion_emitters``
off) compile this project's programs in 45-85 % of the time (median about 60 %),
and run a single closed loop or a single solve as fast (within the noise); only
*vmapped* programs (a Monte-Carlo batch) run slower with them, 10-35 % on a 2-core CPU
(``benchmarks/bench_compile.py`` measures both: ``emitters_*`` records). Results
agree to rounding (the same on most programs; the LRMPC's differ in the last bit,
~1e-16 relative, where the two emitters order a sum differently).

So:

* ``Controller.solve`` and :func:`lrmpc_jax.simulate` compile with
  :data:`FAST_COMPILE` (one program each per controller and shape: their compile
  time is what a user waits for at the start of a script) when called at top
  level; inside a user's ``jit``/``vmap``/``grad`` they are part of the user's
  program (:func:`at_top_level`);
* :func:`lrmpc_jax.monte_carlo` keeps XLA's defaults (its run time grows with the
  study) unless ``fast_compile=True`` (small studies, where compiling dominates:
  ``lrmpc reproduce --quick`` uses it);
* :func:`use_fast_compile` turns the option on for *every* program of a process
  (through ``XLA_FLAGS``, before the first computation); ``use_fast_compile(optimize=False)``
  also lowers XLA's LLVM optimisation (:data:`NO_OPT_FLAGS`, what JAX's
  ``jax_disable_most_optimizations`` sets): programs compile in about half the time again
  but *run* 2-3 times slower (an LRMPC ``solve`` 0.25 -> 0.63 ms, one closed loop of 144
  samples 30 -> 100 ms, its first ``simulate`` 2.7 -> 1.9 s, measured side by side on the
  2-core CPU). Never the library's default; the test suite runs this way (its 3000
  programs are compiled far more than run: 18 -> 12 min).

These are per-program options (``jax.jit(..., compiler_options=...)``): importing
``lrmpc_jax`` changes no global setting. Other backends than the CPU ignore them.
``LRMPC_FAST_COMPILE=0`` in the environment before ``lrmpc_jax`` is imported turns
them off (XLA's default emitters everywhere, e.g. to get exactly the digits of
earlier versions, or if the older emitters misbehave on a platform).
"""

from __future__ import annotations

import os

__all__ = ["FAST_COMPILE", "FAST_COMPILE_FLAGS", "NO_OPT_FLAGS", "at_top_level", "use_fast_compile",
           "fast_compile_active"]

_OFF = ("0", "false", "no", "off")


def _env_off(env=None) -> bool:
    """``LRMPC_FAST_COMPILE=0`` (or false/no/off): XLA's default emitters everywhere."""
    env = os.environ if env is None else env
    return env.get("LRMPC_FAST_COMPILE", "").strip().lower() in _OFF


#: per-program compiler options of the fast-compiling mode (``jax.jit(compiler_options=...)``);
#: ``None`` (XLA's defaults, the digits of earlier versions) when ``LRMPC_FAST_COMPILE=0`` is set at import
FAST_COMPILE = None if _env_off() else {"xla_cpu_use_fusion_emitters": False}

#: the same as ``XLA_FLAGS`` entries (every program of a process)
FAST_COMPILE_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)

#: ``XLA_FLAGS`` entries of ``use_fast_compile(optimize=False)``: no LLVM optimisation of the
#: generated code (compiles faster, runs slower; for processes that compile far more than they run)
NO_OPT_FLAGS = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")


def at_top_level() -> bool:
    """True outside every JAX transformation (``jit``, ``vmap``, ``grad``, ...).

    Only a top-level ``jax.jit`` may carry compiler options; inside a user's transformation
    the library's jitted functions are inlined into the user's program, so they call a plain
    ``jax.jit`` twin instead (the program is then the user's: compiled with the user's
    options). False when this cannot be told (a JAX without the internal query)."""
    try:
        from jax._src import core
    except ImportError:  # pragma: no cover
        return False
    query = getattr(core, "trace_state_clean", None)
    return bool(query()) if query is not None else False


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - a JAX without this module: assume the worst
        return True
    return bool(getattr(xla_bridge, "_backends", {1: None}))


def use_fast_compile(env=None, optimize: bool = True) -> bool:
    """Add :data:`FAST_COMPILE_FLAGS` to ``XLA_FLAGS`` (every program of this process and of
    the processes it starts), unless ``XLA_FLAGS`` already chooses the emitters or
    ``LRMPC_FAST_COMPILE=0`` is set. ``optimize=False``: :data:`NO_OPT_FLAGS` as well (unless
    ``XLA_FLAGS`` already sets XLA's optimisation level): compiles faster still, runs slower.

    Call it before the first computation: XLA reads its flags once, when JAX creates the
    backend. Returns True when the fast-compiling emitters are in effect afterwards; False
    when ``XLA_FLAGS`` chose otherwise or the backend already existed (nothing changed).

    Examples:
        >>> import lrmpc_jax as lj
        >>> env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}
        >>> lj.compile_options.use_fast_compile(env), env["XLA_FLAGS"]  # the user's choice stays
        (False, '--xla_cpu_use_fusion_emitters=true')
    """
    env = os.environ if env is None else env
    flags = env.get("XLA_FLAGS", "")
    if _env_off(env):
        return False
    if "xla_cpu_use_fusion_emitters" in flags:
        return fast_compile_active(env)
    if _backend_started():
        return False
    extra = list(FAST_COMPILE_FLAGS)
    if not optimize and "xla_backend_optimization_level" not in flags:
        extra += NO_OPT_FLAGS
    env["XLA_FLAGS"] = (flags + " " + " ".join(extra)).strip()
    return True


def fast_compile_active(env=None) -> bool:
    """Whether ``XLA_FLAGS`` turns the CPU fusion emitters off for every program."""
    env = os.environ if env is None else env
    flags = env.get("XLA_FLAGS", "").replace(" ", "")
    return "--xla_cpu_use_fusion_emitters=false" in flags or "--xla_cpu_use_fusion_emitters=0" in flags
