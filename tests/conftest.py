"""Suite-wide settings: float64, enabled explicitly as the package does on import.

No persistent XLA compilation cache by default. CI runs on a clean clone, where a cache
could only share programs between the xdist workers and the processes the tests start.
Reading another process's entry has crashed a worker (SIGSEGV inside XLA's executable
deserialisation, `compilation_cache.get_executable_and_time`, CI of 2026-12-14). A cache
that can take the suite down is no saving. To reuse compilations between local runs, opt
in by setting `JAX_COMPILATION_CACHE_DIR` yourself (and delete that folder if a worker
ever dies there)."""

import os

import jax

jax.config.update("jax_enable_x64", True)
if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")),
    )
