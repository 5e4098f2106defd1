"""Suite-wide settings: float64, enabled explicitly as the package does on import.

Compilation dominates the suite's time on CPU, so compiled programs are shared as widely as
memory allows:

- **In memory**, between the modules of one xdist worker: the programs are released only when
  the process nears Linux's cap on memory maps (`_release_compiled_programs`).
- **On disk**, between the workers and the processes the tests start (notebook kernels, CLI
  subprocesses): a persistent XLA compilation cache in a fresh temporary directory per run,
  removed at the end. CI runs on a clean clone, so nothing is carried over between runs; to
  keep a cache between local runs, set `JAX_COMPILATION_CACHE_DIR` yourself (it is then
  used and kept).

Compiling is the bulk of the suite's time, so the suite compiles with most of XLA's
optimizations off (`jax_disable_most_optimizations`: LLVM's cheap pipeline), which cuts the
whole suite by about a third on a 2-core machine. The programs compute the
same arithmetic, so the tests' numbers differ from an optimized build's by rounding only;
users, the CLI and the benchmarks run fully optimized. `TLISMNI_TEST_OPTIMIZE=1` runs the
suite optimized too. Set in the environment, so the workers, notebook kernels and CLI
subprocesses compile the same way (and share the cache's entries).
"""

import gc
import os
import shutil
import tempfile

import jax
import pytest

jax.config.update("jax_enable_x64", True)

_OWN_CACHE = "TLISMNI_TEST_OWN_XLA_CACHE"  # set when the run created (and will remove) the dir
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    # The xdist controller imports this module before it starts the workers, which inherit
    # the environment: all of them, and their subprocesses, share this directory.
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="tlismni-jax-xla-cache-")
    os.environ[_OWN_CACHE] = os.environ["JAX_COMPILATION_CACHE_DIR"]
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
if os.environ.get("TLISMNI_TEST_OPTIMIZE") != "1":
    os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
jax.config.update("jax_disable_most_optimizations",
                  os.environ.get("JAX_DISABLE_MOST_OPTIMIZATIONS") == "1")  # fmt: skip
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")),
)


def pytest_unconfigure(config):
    """The process that created the cache directory removes it (the controller under xdist:
    its workers have finished by then)."""
    own = os.environ.get(_OWN_CACHE)
    if own and not hasattr(config, "workerinput"):
        shutil.rmtree(own, ignore_errors=True)


MAP_BUDGET = 20_000
"""Release compiled programs once the process holds more memory maps than this: a third of
Linux's default cap (vm.max_map_count = 65530), leaving room for the next module."""


def _memory_maps():
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux: release after every module, as before
        return None


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Free the compiled programs after a test module when the process nears the cap on
    memory maps. XLA's CPU backend maps each executable's code into memory in many pieces
    (measured: ~600 memory maps per compiled `simulate`, ~4000 per gradient program), and Linux
    caps a process at vm.max_map_count = 65530 maps. An xdist worker that ran many modules
    reached it: XLA then aborted while compiling (SIGABRT) or segfaulted while loading
    an executable. `jax.clear_caches()` returns the maps.
    Releasing only past `MAP_BUDGET` keeps programs (and the small ones compiled for eager
    operations) shared between modules until then."""
    yield
    maps = _memory_maps()
    if maps is None or maps > MAP_BUDGET:
        jax.clear_caches()
        gc.collect()

