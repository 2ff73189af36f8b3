import os

import jax

jax.config.update("jax_enable_x64", True)
# Many test modules compile the same closed loops and solvers: a persistent XLA
# cache lets identical programs compiled by different modules share one compile.
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("LRMPC_TEST_CACHE", os.path.join(os.path.dirname(__file__), "..", ".pytest_cache", "jax")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

import lrmpc_jax  # noqa: E402,F401  (enables x64 too)
