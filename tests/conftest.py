"""Suite-wide settings: float64, enabled explicitly as the package does on import.

No persistent XLA compilation cache by default: CI runs on a clean clone, where a cache could
only share programs between the xdist workers and the processes the tests start. To reuse
compilations between local runs, opt in by setting `JAX_COMPILATION_CACHE_DIR` yourself.
Compiled programs are released after each test module (`_release_compiled_programs`)."""

import gc
import os

import jax
import pytest

jax.config.update("jax_enable_x64", True)
if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")),
    )


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Free every compiled program after each test module. XLA's CPU backend maps each
    executable's code into memory in many pieces (measured: ~600 memory maps per compiled
    `simulate`, ~4000 per gradient program), and Linux caps a process at vm.max_map_count =
    65530 maps. An xdist worker that runs many modules reached it: XLA then aborted while
    compiling (SIGABRT) or segfaulted while loading an executable — the worker crashes of
    stop 11 and of this session. `jax.clear_caches()` returns the maps (3294 → 847 after
    three compilations); modules share compiled functions within themselves only."""
    yield
    jax.clear_caches()
    gc.collect()
