"""Suite-wide settings: float64 (enabled explicitly, as the package does on import) and a
persistent XLA compilation cache in `.jax_cache/` at the repository root, shared by the xdist
workers and by the processes the tests start (notebook kernels, the CLI). JAX compile time
dominates this suite; the cache only ever saves compilations, it changes no result."""

import os

import jax

_CACHE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".jax_cache")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)
