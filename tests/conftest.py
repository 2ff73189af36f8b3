import os

import jax

jax.config.update("jax_enable_x64", True)
# No persistent XLA compilation cache by default. Sessions 2-3 shared one between test
# modules and notebook kernels to save compile time, but in two long local runs XLA
# crashed inside the cache itself (a segfault deserialising an entry, an abort
# serialising one), late in the session, never in a module run alone. Compiling
# again is slower but cannot crash that way. LRMPC_TEST_CACHE=<dir> turns a
# persistent cache back on (e.g. for quick local reruns of single modules).
_cache = os.environ.get("LRMPC_TEST_CACHE")
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import pytest

import lrmpc_jax as lj


@pytest.fixture(scope="session")
def prob():
    """The paper's problem (Tables I-II), shared by every test module."""
    return lj.paper_problem()


@pytest.fixture(scope="session")
def case1(prob):
    """The case-1 references of 144 samples (the paper's scenario 1)."""
    return lj.case1_references(prob, steps=144)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's in-memory compilation caches after each test module.

    Every jitted variant compiled by a module otherwise stays alive until the session
    ends; with ~900 tests that is thousands of executables, and late in such sessions
    XLA crashed (segfault in compile, abort serialising) in modules that pass alone.
    Later modules recompile what they need.
    """
    yield
    jax.clear_caches()
