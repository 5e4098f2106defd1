"""`sweep(..., workers=N)`: the batch split into N contiguous slices, each run by
`sweep` in its own worker process.

Why processes. XLA:CPU runs a program's operations one after the other on the calling
thread when they are as small as a multibody step's, so one sweep uses one core. The ways
to use more cores from one process fail with jaxlib 0.10.2: a batch sharded over CPU
devices split from one CPU (`--xla_force_host_platform_device_count`) and concurrent
executions from several Python threads both hang in XLA:CPU's runtime (see
`benchmarks/sweep.py`), and independent `while` loops in one program run one after the
other. Separate processes share nothing, so nothing hangs, and each has a core.

The pools (`concurrent.futures.ProcessPoolExecutor`, "spawn" start method: forking a process
that runs JAX's threads is unsafe) are kept between calls, one per worker count, so a worker
compiles a sweep program once and later calls with the same shapes reuse it, as in one
process. Each worker starts with the caller's JAX settings (`_SETTINGS`); the environment
(`XLA_FLAGS`, `JAX_COMPILATION_CACHE_DIR`, ...) is inherited, and each worker is pinned to
a core of its own where there are enough. `close_workers()` (also run at exit) stops them.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import inspect
import multiprocessing
import os
import pickle
import sys

import jax
import jax.numpy as jnp
import numpy as np

# JAX settings a worker copies from its caller (those that change a program's results or its
# compilation); the rest of JAX's configuration comes from the inherited environment.
_SETTINGS = (
    "jax_enable_x64",
    "jax_disable_most_optimizations",
    "jax_default_matmul_precision",
    "jax_compilation_cache_dir",
    "jax_persistent_cache_min_compile_time_secs",
)

_POOLS: dict[tuple, concurrent.futures.ProcessPoolExecutor] = {}


def _settings() -> tuple[tuple[str, object], ...]:
    return tuple((k, jax.config.values[k]) for k in _SETTINGS if k in jax.config.values)


def _initialize(settings, counter, workers):
    """A worker's start: the caller's JAX settings, and — where there are at least as many
    cores as workers — its own core (worker k on the k-th core this process may use), so
    that its threads stay on one core's caches rather than migrate between cores."""
    for k, v in settings:
        jax.config.update(k, v)
    with counter.get_lock():
        k = counter.value
        counter.value += 1
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if workers <= len(cores):
        os.sched_setaffinity(0, {cores[k % len(cores)]})


def _run_slice(sweep, args, kwargs):
    """In a worker: `sweep` of one slice, returned as NumPy arrays. `sweep` arrives pickled
    by reference (its module and name), so this module needs no import of `_sweep`."""
    return jax.device_get(sweep(*args, **kwargs))


def _pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    settings = _settings()
    key = (workers, settings)
    if key not in _POOLS:
        ctx = multiprocessing.get_context("spawn")
        _POOLS[key] = concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=ctx, initializer=_initialize,
            initargs=(settings, ctx.Value("i", 0), workers))  # fmt: skip
    return _POOLS[key]


def close_workers() -> None:
    """Stop the worker processes of `sweep(..., workers=N)` (they are otherwise kept for
    later calls, and stopped when Python exits)."""
    while _POOLS:
        _, pool = _POOLS.popitem()
        pool.shutdown(wait=True, cancel_futures=True)


atexit.register(close_workers)


def check_picklable(scene, solver) -> None:
    """`ValueError` (at the call, naming the fix) for a scene or solver a worker cannot
    receive."""
    main = sys.modules.get("__main__")
    if (inspect.isfunction(scene) and scene.__module__ == "__main__"
            and not getattr(main, "__file__", None)):  # fmt: skip
        raise ValueError(
            f"sweep(workers=...) needs a scene function that a worker process can import; "
            f"{scene.__qualname__!r} is defined in a notebook or an interactive session. Move "
            "it into a module (a .py file on the path) and import it from there, or use "
            "workers=None.")  # fmt: skip
    for what, obj in (("scene", scene), ("solver", solver)):
        try:
            pickle.dumps(obj)
        except Exception as err:  # noqa: BLE001 -- any pickling failure is the same misuse
            raise ValueError(
                f"sweep(workers=...) sends the {what} to worker processes by pickle, which "
                f"failed ({type(err).__name__}: {err}). Use a function defined at the top "
                "level of a module (not a lambda or a closure), or workers=None.") from err


def run(sweep, workers, B, scene, params, solver, t0, t1, dt, q0, qd0, kwargs):
    """`sweep` of the batch of `B` members from `workers` slices run concurrently, joined
    back in order (a `SweepSolution` of JAX arrays, as from one process)."""
    bounds = np.linspace(0, B, min(workers, B) + 1).round().astype(int)
    batched = lambda v: v is not None and np.ndim(v) == 2  # noqa: E731 -- q0/qd0 of (B, n)
    host = lambda v: None if v is None else np.asarray(v)  # noqa: E731
    params, q0, qd0 = {k: np.asarray(v) for k, v in params.items()}, host(q0), host(qd0)
    pool = _pool(workers)
    futures = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        part = dict(kwargs, q0=q0[a:b] if batched(q0) else q0,
                    qd0=qd0[a:b] if batched(qd0) else qd0)  # fmt: skip
        args = (scene, {k: v[a:b] for k, v in params.items()}, solver, t0, t1, dt)
        futures.append(pool.submit(_run_slice, sweep, args, part))
    try:
        parts = [f.result() for f in futures]
    except concurrent.futures.process.BrokenProcessPool as err:
        close_workers()
        raise RuntimeError(
            "A sweep worker process died (out of memory, or killed). The pool was closed; "
            "the next call starts new workers.") from err
    return jax.tree.map(lambda *xs: jnp.asarray(np.concatenate(xs)), *parts)
