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


LONGEST_FIRST = (
    "test_notebooks.py", "test_ancf.py", "test_sweep.py", "test_joints_forces.py",
    "test_driver.py", "test_gradients.py", "test_modified_newton.py", "test_diffrax_baseline.py",
    "test_cli.py", "test_adams.py", "test_solver.py", "test_banded.py",
    "test_hard_configurations.py", "test_transforms.py", "test_rigid_pendulum.py",
    "test_patterns.py",
)
"""The modules that take longest (over 25 s each in the 2-worker suite), longest first; the
others follow in their collection order. `--dist loadfile` gives each worker one module at a
time from this order (`--no-loadscope-reorder` in pyproject.toml: by default xdist orders the
modules by their number of tests, which put two of the longest, with few tests, last, where
one worker ran them while the other idled); longest first, the short modules fill the end."""


def pytest_collection_modifyitems(session, config, items):
    """Order the modules `LONGEST_FIRST` (a stable sort: the tests within a module keep their
    order)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


def _map_budget():
    """Release compiled programs once the process holds more memory maps than this, leaving
    room below Linux's default cap (vm.max_map_count = 65530) for the next module: 35 000
    with XLA:CPU's elemental fusion emitter (the package's default,
    `--xla_cpu_use_fusion_emitters=false`), whose programs map a fraction of what the fusion
    emitters' do (the largest module, tests/test_ancf.py, maps ~10 000); a third of the cap
    with the fusion emitters. A release costs seconds (the collection of the freed programs),
    and the next modules compile again what they would have shared."""
    elemental = "xla_cpu_use_fusion_emitters=false" in os.environ.get("XLA_FLAGS", "")
    return 35_000 if elemental else 20_000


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
    (with the fusion emitters: ~600 memory maps per compiled `simulate`, ~4000 per gradient
    program; with the elemental emitter ~500 per gradient program), and Linux
    caps a process at vm.max_map_count = 65530 maps. An xdist worker that ran many modules
    reached it: XLA then aborted while compiling (SIGABRT) or segfaulted while loading
    an executable. `jax.clear_caches()` returns the maps.
    Releasing only past `_map_budget()` keeps programs (and the small ones compiled for eager
    operations) shared between modules until then."""
    yield
    maps = _memory_maps()
    if maps is None or maps > _map_budget():
        jax.clear_caches()
        gc.collect()

