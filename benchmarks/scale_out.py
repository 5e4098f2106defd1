"""A sweep over the cores of one machine three ways: one process, the worker pool
(`tj.sweep(..., workers=N)`) and a multi-controller JAX job (`tj.sweep(..., distributed=True)`
in N processes started by `tj.launch`), interleaved.

    python benchmarks/scale_out.py [--processes 2] [--batch 256] [--repeats 3]
                                   [--scene rigid|cable] [--name scale_out]

This script is the driver (it computes nothing itself); it starts

- a pool of N workers (`workers=N`: spawned processes, worker k pinned to core k);
- a job of N processes (`tj.launch` of this file with `--job`: process k pinned to core k,
  joined by `tj.initialize_distributed`), which wait for commands on their standard input.
  Process 0 also runs the one-process sweep (the whole batch on core 0, the others idle).

Each repeat times, one after the other: the pool, the job, the job's processes sweeping
their halves without exchanging anything (`local`: the compute alone, so `distributed −
local` is what the job's checks and gathering cost) and the one-process sweep, each on the
same batch (B members over the initial angle, only the final state saved). The first
call of each is its compile (and, for the pool, its workers' start); the best of the later
calls is its run time. The job's times are process 0's, from a barrier before the call to a
barrier after it (the slowest process's time). Both multi-process ways deliver the whole
batch to the caller: the pool through pipes to the driver, the job by `process_allgather`
to every process.

Scenes: `rigid`, the seed's 3-D rigid pendulum over 0.5 s at h = 1 ms (the issue's batch);
`cable`, the 8-element planar cable pendulum (E = 2e7) over 2 ms at h = 2e-5.

Prints a table and writes benchmarks/results/<name>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SCENES = {
    "rigid": dict(scene="rigid_pendulum", fixed={}, t1=0.5, dt=1e-3),
    "cable": dict(scene="flexible_pendulum", fixed={"n_elements": 8, "element": "planar_cable",
                                                    "young": 2e7}, t1=2e-3, dt=2e-5),
}  # fmt: skip


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _call(tj, cfg, batch, part=None, **kw):
    params = {"initial_angle": np.linspace(0.0, 0.5, batch)}
    if part is not None:  # the k-th of n slices, as distributed=True cuts them
        k, n = part
        size = -(-batch // n)
        params = {"initial_angle": params["initial_angle"][k * size:(k + 1) * size]}
    return tj.sweep(getattr(tj.scenes, cfg["scene"]), params, None, 0.0, cfg["t1"], cfg["dt"],
                    fixed=cfg["fixed"], saveat=tj.SaveAt(steps=False), **kw)  # fmt: skip


def job(args):
    """A process of the multi-controller job: one sweep per line on stdin ("distributed" or
    "single"), the time on stdout (process 0)."""
    import tlismni_jax as tj

    tj.initialize_distributed()
    import jax
    from jax.experimental import multihost_utils

    cfg, k = SCENES[args.scene], jax.process_index()
    print("ready", flush=True)
    for line in sys.stdin:
        mode = line.strip()
        if mode == "quit":
            break
        multihost_utils.sync_global_devices(mode)
        start = time.perf_counter()
        sol = None
        if mode == "distributed":
            sol = _call(tj, cfg, args.batch, distributed=True)
        elif mode == "local":  # each process its half, nothing exchanged: the compute alone
            half = _call(tj, cfg, args.batch, part=(k, jax.process_count()))
            np.asarray(half.q)
        elif k == 0:
            sol = _call(tj, cfg, args.batch)
        if sol is not None:
            q = np.asarray(sol.q)
        multihost_utils.sync_global_devices(mode + "-done")  # the time of the slowest
        elapsed = time.perf_counter() - start
        if k == 0:
            out = {"t": elapsed, "ok": args.batch, "q_end": None}
            if sol is not None:
                out.update(ok=int(np.sum(np.asarray(sol.succeeded))),
                           q_end=q[:, -1, :2].tolist())
            print(json.dumps(out), flush=True)


def main(args):
    import tlismni_jax as tj

    cfg = SCENES[args.scene]
    here = Path(__file__).resolve()
    env = dict(os.environ)
    procs = []
    # tj.launch waits for its job; this benchmark keeps the job alive between commands, so
    # it starts the processes as launch does (the same environment variables).
    port = _free_port()
    cores = sorted(os.sched_getaffinity(0))
    start = time.perf_counter()
    for k in range(args.processes):
        child = dict(env, TLISMNI_JAX_COORDINATOR=f"127.0.0.1:{port}",
                     TLISMNI_JAX_NUM_PROCESSES=str(args.processes),
                     TLISMNI_JAX_PROCESS_ID=str(k), TLISMNI_JAX_CORE=str(cores[k % len(cores)]))
        procs.append(subprocess.Popen(
            [sys.executable, str(here), "--job", "--scene", args.scene, "--batch",
             str(args.batch)], env=child, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            text=True))  # fmt: skip
    def reply(p):
        """The next line of ours from a job process (JAX's gloo prints its own lines)."""
        while (line := p.stdout.readline()) and not line.startswith(("ready", "{")):
            pass
        if not line:
            raise RuntimeError("a job process exited")
        return line

    for p in procs:
        assert reply(p).strip() == "ready"
    job_start = time.perf_counter() - start

    def run_job(mode):
        for p in procs:
            p.stdin.write(mode + "\n")
            p.stdin.flush()
        return json.loads(reply(procs[0]))

    def run_pool():
        t = time.perf_counter()
        sol = _call(tj, cfg, args.batch, workers=args.processes)
        q = np.asarray(sol.q)
        return {"t": time.perf_counter() - t, "ok": int(np.sum(np.asarray(sol.succeeded))),
                "q_end": q[:, -1, :2].tolist()}  # fmt: skip

    times = {"pool": [], "distributed": [], "local": [], "single": []}
    ends = {}
    try:
        for rep in range(args.repeats + 1):
            for mode in times:
                out = run_pool() if mode == "pool" else run_job(mode)
                times[mode].append(out["t"])
                if out["q_end"] is not None:
                    ends[mode] = np.asarray(out["q_end"])
                assert out["ok"] == args.batch, (mode, out["ok"])
            print(f"repeat {rep}: " + ", ".join(f"{m} {v[-1]:.3f} s" for m, v in times.items()),
                  flush=True)
    finally:
        for p in procs:
            if p.poll() is None:
                p.stdin.write("quit\n")
                p.stdin.flush()
        for p in procs:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
        tj.close_workers()
    diff = {m: float(np.max(np.abs(ends[m] - ends["single"]))) for m in ("pool", "distributed")}
    steps = round(cfg["t1"] / cfg["dt"])
    rows = {m: {"first_call_s": v[0], "best_s": min(v[1:]), "runs_s": v[1:],
                "system_steps_per_s": args.batch * steps / min(v[1:])}
            for m, v in times.items()}  # fmt: skip
    print(f"\n{args.scene}, B = {args.batch}, {steps} steps, {args.processes} processes "
          f"(job start {job_start:.1f} s; max |q_end - single|: pool {diff['pool']:.1e}, "
          f"distributed {diff['distributed']:.1e})")
    print(f"{'mode':<12} {'first call s':>12} {'best s':>8} {'speed-up':>8}")
    for m, r in rows.items():
        print(f"{m:<12} {r['first_call_s']:12.2f} {r['best_s']:8.3f} "
              f"{rows['single']['best_s'] / r['best_s']:8.2f}")
    out = Path(__file__).parent / "results" / f"{args.name}.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"scene": args.scene, "batch": args.batch, "steps": steps,
                               "processes": args.processes, "job_start_s": job_start,
                               "rows": rows, "max_abs_diff_vs_single": diff,
                               "machine": platform.processor() or platform.machine(),
                               "cores": os.cpu_count(), "date": time.strftime("%Y-%m-%d")},
                              indent=2))  # fmt: skip
    print(f"wrote {out}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scene", choices=sorted(SCENES), default="rigid")
    ap.add_argument("--name", default="scale_out")
    ap.add_argument("--job", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    job(a) if a.job else main(a)
