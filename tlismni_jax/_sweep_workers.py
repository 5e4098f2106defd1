"""Sweeps over several processes, two ways: the worker pool of `sweep(..., workers=N)` and
the multi-controller JAX job of `sweep(..., distributed=True)`.

Why processes. XLA:CPU runs a program's operations one after the other on the calling
thread when they are as small as a multibody step's, so one sweep uses one core. The ways
to use more cores from one process fail with jaxlib 0.10.2: a batch sharded over CPU
devices split from one CPU (`--xla_force_host_platform_device_count`) and concurrent
executions from several Python threads both hang in XLA:CPU's runtime (see
`benchmarks/sweep.py`), and independent `while` loops in one program run one after the
other. Separate processes share nothing, so nothing hangs, and each has a core.

The job (`distributed=True`, `launch`, `initialize_distributed`) is JAX's own runtime: a
coordination service, and `gloo` collectives between CPU processes. Every process runs the
user's script, sweeps its slice of the batch and receives the whole batch in one
`process_allgather`. It spans hosts, is what a cluster's launcher starts (SLURM, MPI), and
sends nothing by pickle: each process builds its own scene, lambdas included.

The pool (`workers=N`) stays for the caller that is one process: a script run plainly, a
session, the command line. `jax.distributed.initialize` must precede every JAX computation,
so a process that already runs JAX cannot join a job, and a job needs a launcher that
starts the script N times. For the compute itself the two are the same: each process runs
the one-process sweep of its slice, and the exchange costs tens of milliseconds either way
(`benchmarks/scale_out.py`: 256 rigid pendulums over 500 steps on 2 cores, the ways
interleaved, 8 warm calls each, four runs: best pool 0.78–0.87 s, job 0.80–0.84 s, the
job's halves without exchange 0.74–0.81 s; the job's time over the pool's in the same
repeat, median 0.98–1.03, range 0.71–1.17; first calls, compilation included, 29–121 s
for both, the job's start 2–7 s before its first). So neither replaces the other.
The pools (`concurrent.futures.ProcessPoolExecutor`, "spawn" start method:
forking a process that runs JAX's threads is unsafe) are kept between calls, one per
worker count, so a worker compiles a sweep program once and later calls with the same
shapes reuse it, as in one process. Each worker starts with the caller's JAX settings
(`_SETTINGS`); the environment (`XLA_FLAGS`, `JAX_COMPILATION_CACHE_DIR`, ...) is
inherited, and each worker is pinned to a core of its own where there are enough.
`close_workers()` (also run at exit) stops them.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import hashlib
import inspect
import multiprocessing
import os
import pickle
import socket
import subprocess
import sys
import time

import equinox as eqx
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
    # (a slice's stats name its outer strategy, a string: the caller reports the batch's)
    join = lambda *xs: jnp.asarray(np.concatenate(xs)) if np.ndim(xs[0]) else xs[0]  # noqa: E731
    return jax.tree.map(join, *parts)


# ---- multi-controller JAX: a job of N processes, on one host or several ----------------------

#: What `launch` tells each process (read by `initialize_distributed`).
_ENV_COORDINATOR = "TLISMNI_JAX_COORDINATOR"
_ENV_PROCESSES = "TLISMNI_JAX_NUM_PROCESSES"
_ENV_PROCESS_ID = "TLISMNI_JAX_PROCESS_ID"
_ENV_CORE = "TLISMNI_JAX_CORE"


def initialize_distributed(coordinator_address: str | None = None,
                           num_processes: int | None = None,
                           process_id: int | None = None) -> None:  # fmt: skip
    """Join this process to a multi-controller JAX job: `jax.distributed.initialize` with
    these arguments, or with those `tlismni_jax.launch` put in the environment
    (`TLISMNI_JAX_COORDINATOR`, `TLISMNI_JAX_NUM_PROCESSES`, `TLISMNI_JAX_PROCESS_ID`), or
    with none (JAX's detection of a managed cluster: SLURM, Open MPI, Kubernetes, ...).
    Under `launch` the process is also pinned to its own core (`TLISMNI_JAX_CORE`), so each
    process's single-threaded XLA:CPU programs keep one core's caches.

    Call it first, before anything computes with JAX (JAX refuses it afterwards). Cross-process
    transfers on CPU go through JAX's `gloo` collectives, the default of jaxlib 0.10.2
    (`jax_cpu_collectives_implementation`)."""
    env = os.environ
    coordinator_address = coordinator_address or env.get(_ENV_COORDINATOR)
    if num_processes is None and _ENV_PROCESSES in env:
        num_processes = int(env[_ENV_PROCESSES])
    if process_id is None and _ENV_PROCESS_ID in env:
        process_id = int(env[_ENV_PROCESS_ID])
    if env.get(_ENV_CORE) and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {int(env[_ENV_CORE])})
    jax.distributed.initialize(coordinator_address, num_processes, process_id)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(argv, processes: int = 2, *, pin: bool = True, timeout: float | None = None,
           env: dict | None = None, coordinator_address: str | None = None,
           num_processes: int | None = None, first_process_id: int = 0) -> list[int]:  # fmt: skip
    """Run `python *argv` (a script and its arguments) as `processes` local processes of one
    multi-controller JAX job: each gets the coordinator's address, the job's process count
    and its own index in its environment, which `tlismni_jax.initialize_distributed` reads;
    with `pin` (default) and at least as many cores as processes, process k is pinned to the
    k-th core this process may use. Returns the exit codes, in process order, once all have
    exited. When one exits with an error (or at `timeout` seconds) the others are stopped,
    since they would wait for it in a collective forever; a `RuntimeError` then names the
    process that failed.

    One host: the defaults (a free local port; the job is these processes). Several hosts
    without a cluster manager: on each, `launch` with the same `coordinator_address`
    (`"host0:port"`, a free port of the host that runs process 0), `num_processes` the
    job's total, and `first_process_id` this host's first index (0 on host 0, then
    `processes`, ...)."""
    if not (isinstance(processes, int) and not isinstance(processes, bool) and processes >= 1):
        raise ValueError(f"launch needs processes >= 1 (an integer); got {processes!r}.")
    total = processes if num_processes is None else num_processes
    if not (isinstance(first_process_id, int) and first_process_id >= 0
            and first_process_id + processes <= total):  # fmt: skip
        raise ValueError(f"launch: processes {first_process_id}..{first_process_id + processes - 1}"
                         f" do not fit a job of num_processes = {total}.")  # fmt: skip
    if coordinator_address is None and (first_process_id or total != processes):
        raise ValueError("launch: a job over several hosts needs coordinator_address="
                         "'host0:port', the same on every host.")  # fmt: skip
    argv = [argv] if isinstance(argv, str | os.PathLike) else list(argv)
    if not argv:
        raise ValueError("launch needs a script to run: launch(['script.py', 'arg', ...]).")
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    address = coordinator_address or f"127.0.0.1:{_free_port()}"
    procs = []
    for k in range(processes):
        child = dict(os.environ, **(env or {}))
        child.update({_ENV_COORDINATOR: address, _ENV_PROCESSES: str(total),
                      _ENV_PROCESS_ID: str(first_process_id + k)})  # fmt: skip
        if pin and processes <= len(cores):
            child[_ENV_CORE] = str(cores[k])
        else:
            child.pop(_ENV_CORE, None)
        procs.append(subprocess.Popen([sys.executable, *map(str, argv)], env=child))
    deadline = None if timeout is None else time.monotonic() + timeout
    failed = None
    try:
        while any(p.poll() is None for p in procs):
            codes = [p.poll() for p in procs]
            failed = next((k for k, c in enumerate(codes) if c not in (None, 0)), None)
            if failed is not None:
                break
            if deadline is not None and time.monotonic() > deadline:
                failed = "timeout"
                break
            time.sleep(0.05)
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:  # (JAX's distributed runtime may hold SIGTERM as a preemption notice)
            try:
                p.wait(timeout=3)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    codes = [p.returncode for p in procs]
    if failed == "timeout":
        raise RuntimeError(f"launch: the job of {processes} processes ran past its timeout of "
                           f"{timeout} s and was terminated (exit codes {codes}).")
    if failed is None:
        failed = next((k for k, c in enumerate(codes) if c != 0), None)
    if failed is not None:
        raise RuntimeError(f"launch: process {first_process_id + failed} of {total} exited with "
                           f"status {codes[failed]}; the others here were stopped (exit codes "
                           f"{codes}).")  # fmt: skip
    return codes


def _digest(arrays) -> np.ndarray:
    """A sweep's inputs as 4 uint32 words (BLAKE2b): what every process must agree on."""
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        h.update(repr(a).encode() if isinstance(a, str) else np.ascontiguousarray(a).tobytes())
    return np.frombuffer(h.digest(), np.uint32).copy()


def run_distributed(sweep, B, scene, params, solver, t0, t1, dt, q0, qd0, kwargs):
    """`sweep` of the batch of `B` members over the processes of a multi-controller job:
    process k sweeps the k-th of `jax.process_count()` equal slices (the batch padded with
    copies of its last member) on its own devices, and every process receives the whole
    batch (`multihost_utils.process_allgather`), padding stripped. A `SweepSolution` of
    process-local JAX arrays, as from one process."""
    from jax.experimental import multihost_utils

    n, k = jax.process_count(), jax.process_index()
    host = lambda v: None if v is None else np.asarray(v)  # noqa: E731
    params, q0, qd0 = {key: np.asarray(v) for key, v in params.items()}, host(q0), host(qd0)
    fixed = kwargs.get("fixed") or {}
    inputs = [str(B), repr(sorted(params)), repr(sorted(fixed)), repr((t0, t1, dt)),
              *params.values(), *(v for v in (q0, qd0) if v is not None)]  # fmt: skip
    digests = multihost_utils.process_allgather(_digest(inputs))
    if not np.all(digests == digests[:1]):
        differ = sorted(int(i) for i in np.nonzero(np.any(digests != digests[0], axis=1))[0])
        raise ValueError(
            f"sweep(distributed=True): processes {differ} were given other inputs than process "
            "0 (batch size, params, fixed keywords, q0/qd0 or time grid). Every process of the "
            "job must call sweep with the same inputs: each runs its slice of them.")
    size = -(-B // n)
    pad = lambda v: np.concatenate([v, np.repeat(v[-1:], n * size - B, axis=0)])  # noqa: E731
    part = lambda v: pad(v)[k * size:(k + 1) * size]  # noqa: E731
    batched = lambda v: v is not None and v.ndim == 2  # noqa: E731 -- q0/qd0 of (B, n)
    local = sweep(scene, {key: part(v) for key, v in params.items()}, solver, t0, t1, dt,
                  **dict(kwargs, q0=part(q0) if batched(q0) else q0,
                         qd0=part(qd0) if batched(qd0) else qd0))  # fmt: skip
    dynamic, static = eqx.partition((local.models, local.solution), eqx.is_array)
    leaves, treedef = jax.tree.flatten(jax.device_get(dynamic))
    # One collective for the whole tree (hundreds of leaves): every leaf's bytes in one
    # buffer, of the same size on every process (equal slices).
    packed = np.concatenate([np.ascontiguousarray(x).reshape(-1).view(np.uint8) for x in leaves])
    rows = multihost_utils.process_allgather(packed)  # (n, bytes)
    out, offset = [], 0
    for x in leaves:
        end = offset + x.nbytes
        parts = [r[offset:end].view(x.dtype).reshape(x.shape) for r in rows]
        out.append(jnp.asarray(np.concatenate(parts)[:B]))
        offset = end
    return eqx.combine(jax.tree.unflatten(treedef, out), static)
