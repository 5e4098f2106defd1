"""Batched sweeps (`tj.sweep`, one vmapped program) against a Python loop of single runs.

    python benchmarks/sweep.py [--quick] [--max-batch 4096] [--scenes rigid flexible]
                               [--steps-rigid 200] [--steps-flexible 100] [--loop-calls 16]
                               [--host-devices N] [--workers 1 2] [--name sweep]

Scenes:

- `rigid`: the seed's rigid pendulum (3-D bar on a spherical joint, Euler parameters: n = 7,
  m = 4), h = 1 ms.
- `flexible`: the flexible pendulum with 8 planar gradient-deficient ANCF cable elements
  (`flexible_pendulum(8, "planar_cable")`: n = 36, m = 2), h = 20 µs (about
  half the largest step its fixed-point outer loop takes). The paper's 3-D beam (n = 108) is
  left out: at batch 4096 it would not finish in minutes on 2 cores.

The sweep uses the default solver, `TLISMNI()`, whose `linear_solver=Auto()` takes the
sparse path of eq. 5 (closed-form body blocks, banded back substitution and written-out small
solves, which vectorize across the batch). The loop is timed with both paths, sparse and
dense, and the faster is the baseline: whichever a user running one scene at a time would
pick.

Each member differs in its initial angle (B values evenly spaced in [0, 0.5] rad below the
horizontal); only the final state is saved. For each batch size B = 1, 4, 16, ..., the
sweep is called once to compile it (compile time: what JAX's monitoring events report for
tracing, lowering and XLA compilation during that call), then 1 to 5 more times (while the
runs add up to under 10 s): the best is the run time. The loop is a compiled single-run
function (`eqx.filter_jit` of `tj.simulate(scene(**p), ...)`: the same work as one member),
called `--loop-calls` times on members spread over the same range just before each sweep
(so that both see the same machine load); the loop time for B members is B × its best call
(extrapolated beyond `--loop-calls` members). On a machine shared with other jobs the best
of several runs is the estimate least disturbed by them, and the speed-up is also given in
CPU seconds of this process (all threads), which the other jobs disturb less still.
Throughput is system-steps per second: B × steps / run time.

`--host-devices N` splits the CPU into N XLA devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=N`, set before JAX starts) and runs the
sweep with `devices="all"`: the batch is sharded over them, one core each. The loop of single
runs stays on one device — it has one member at a time to give each core. One XLA:CPU device
runs a program's small operations on one core, so this is how a sweep would use the other
cores; but with jaxlib 0.10.2 the sharded program hangs in XLA:CPU above small batches (2
devices: rigid from B = 320, flexible from B = 16), so pass `--max-batch 256 --scenes rigid`.

`--workers 1 2` times each batch once per worker count: `tj.sweep(..., workers=N)` splits
the batch into N slices swept in N worker processes (one core each; N = 1: one process, the
default). The workers are started by the first call, which also compiles their programs, so
for N > 1 the compile column is the first call's time less a run.

vmap of `lax.while_loop` runs every member's loops until the slowest member of the batch
has converged (converged members are frozen by select), and `lax.cond` becomes `select`:
the table reports the mean outer iterations per member-step and the mean over steps of the
batch's maximum, which is what the batched loop executes.

Prints a table and writes benchmarks/results/<name>.{json,png}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

# --host-devices must reach XLA before JAX starts its CPU backend.
_pre = argparse.ArgumentParser(add_help=False)
_pre.add_argument("--host-devices", type=int, default=1)
HOST_DEVICES = _pre.parse_known_args(sys.argv[1:])[0].host_devices
if HOST_DEVICES > 1:
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_"
                               f"device_count={HOST_DEVICES}").strip()  # fmt: skip

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import tlismni_jax as tj  # noqa: E402

OUT = Path(__file__).resolve().parent / "results"
SCENES = {
    "rigid": dict(scene=tj.scenes.rigid_pendulum, fixed={}, dt=1e-3,
                  label="rigid pendulum (n = 7)"),
    "flexible": dict(scene=tj.scenes.flexible_pendulum,
                     fixed={"n_elements": 8, "element": "planar_cable"}, dt=2e-5,
                     label="flexible pendulum, 8 planar cable elements (n = 36)"),
}  # fmt: skip
ANGLES = (0.0, 0.5)
REPEAT_BELOW_S = 10.0  # up to 5 timed runs of a sweep while they add up to less than this

_COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)
_compile_seconds = [0.0]


def _listener(event, duration, **_):
    if event in _COMPILE_EVENTS:
        _compile_seconds[0] += duration


jax.monitoring.register_event_duration_secs_listener(_listener)


def timed(fn, *args, **kwargs):
    """(result, compile seconds, run seconds, CPU seconds) of one call, blocking on the
    result. CPU time (all threads of this process) is what other jobs on a shared machine
    disturb least; it includes compilation when the call compiles."""
    _compile_seconds[0] = 0.0
    start, cpu = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn(*args, **kwargs))
    total, cpu = time.perf_counter() - start, time.process_time() - cpu
    return out, _compile_seconds[0], max(total - _compile_seconds[0], 0.0), cpu


def single_run(cfg, steps, linear_solver):
    """The compiled single run: one member's work (build, initialize, integrate)."""
    scene, fixed, dt = cfg["scene"], cfg["fixed"], cfg["dt"]
    saveat = tj.SaveAt(steps=False)
    solver = tj.TLISMNI(linear_solver=linear_solver)

    @eqx.filter_jit
    def single(p):
        return tj.simulate(scene(**fixed, **p), solver, 0.0, steps * dt, dt, saveat=saveat,
                           throw=False)  # fmt: skip

    return single


def measure_loop(single, angles):
    """Seconds per call of the compiled single run over `angles` (after compilation): the
    minimum and the median over the calls."""
    times, cpus = [], []
    for a in angles:
        sol, _, run, cpu = timed(single, {"initial_angle": jnp.asarray(a)})
        assert bool(sol.result == tj.RESULTS.successful), "a single run failed"
        times.append(run)
        cpus.append(cpu)
    return float(np.min(times)), float(np.median(times)), float(np.min(cpus))


def measure_sweep(cfg, steps, B, workers=1):
    dt = cfg["dt"]
    params = {"initial_angle": jnp.linspace(*ANGLES, B)}
    devices = "all" if HOST_DEVICES > 1 else None
    call = lambda: tj.sweep(cfg["scene"], params, None, 0.0, steps * dt, dt,  # noqa: E731
                            fixed=cfg["fixed"], saveat=tj.SaveAt(steps=False),
                            devices=devices, workers=workers if workers > 1 else None)  # fmt: skip
    sol, compile_s, first, _ = timed(call)
    runs, cpus = [], []
    while not runs or (sum(runs) < REPEAT_BELOW_S and len(runs) < 5):  # the best of 1-5
        _, _, run, cpu = timed(call)
        runs.append(run)
        cpus.append(cpu)
    run_s = min(runs)
    if workers > 1:  # compiled in the workers, out of sight of this process's events
        compile_s, first = max(first - run_s, 0.0), run_s
    outer = np.asarray(sol.outer_iterations)
    return {
        "batch": B, "workers": workers, "compile_s": compile_s, "run_s": run_s, "runs": len(runs),
        "run_cpu_s": min(cpus), "first_run_s": first,
        "system_steps_per_s": B * steps / run_s,
        "all_succeeded": bool(np.all(np.asarray(sol.succeeded))),
        "outer_mean": float(outer.mean()),
        "outer_batch_max_mean": float(outer.max(axis=0).mean()),
    }  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="B up to 16, 20 steps")
    ap.add_argument("--max-batch", type=int, default=4096)
    ap.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    ap.add_argument("--steps-rigid", type=int, default=200)
    ap.add_argument("--steps-flexible", type=int, default=100)
    ap.add_argument("--loop-calls", type=int, default=16)
    ap.add_argument("--host-devices", type=int, default=1,
                    help="shard the sweep over N CPU devices (one core each)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1],
                    help="time each batch with these worker-process counts (sweep(workers=N))")
    ap.add_argument("--name", default="sweep")
    args = ap.parse_args()
    max_batch = min(args.max_batch, 16) if args.quick else args.max_batch
    batches = [b for b in (4**k for k in range(8)) if b <= max_batch]
    load_start = os.getloadavg()

    results = {}
    for key in args.scenes:
        cfg = SCENES[key]
        steps = 20 if args.quick else getattr(args, f"steps_{key}")
        paths = {"sparse": tj.RangeSpace(), "dense": tj.Dense()}
        singles = {ls: single_run(cfg, steps, paths[ls]) for ls in paths}
        angles = np.linspace(*ANGLES, args.loop_calls)
        loop_compile = {ls: timed(f, {"initial_angle": jnp.asarray(angles[0])})[1]
                        for ls, f in singles.items()}  # fmt: skip
        rows, per_call = [], []
        for B in batches:
            # the loop measured just before each sweep: both under the same machine load;
            # the faster linear solver of the two is the baseline
            loops = {ls: measure_loop(f, angles) for ls, f in singles.items()}
            loop_solver = min(loops, key=lambda ls: loops[ls][0])
            best, median, best_cpu = loops[loop_solver]
            per_call.append(best)
            for workers in args.workers:
                r = measure_sweep(cfg, steps, B, workers)
                loop_s = B * best
                # CPU time of this process only: the workers' is not counted, so no CPU ratio
                cpu = B * best_cpu / r["run_cpu_s"] if workers == 1 else float("nan")
                r.update(loop_call_s=best, loop_call_median_s=median, loop_call_cpu_s=best_cpu,
                         loop_solver=loop_solver,
                         loop_call_s_by_solver={ls: v[0] for ls, v in loops.items()},
                         loop_s=loop_s, loop_system_steps_per_s=B * steps / loop_s,
                         loop_extrapolated=B > args.loop_calls, speedup=loop_s / r["run_s"],
                         speedup_cpu=cpu)  # fmt: skip
                rows.append(r)
                print(f"{key:9s} B={B:5d} workers={workers}: compile {r['compile_s']:6.1f} s, "
                      f"run {r['run_s']:8.3f} s, {r['system_steps_per_s']:10.0f} steps/s "
                      f"batched, {r['loop_system_steps_per_s']:9.0f} looped ({loop_solver}), "
                      f"speed-up {r['speedup']:6.2f}x (CPU time: {cpu:6.2f}x)", flush=True)
        results[key] = {"label": cfg["label"], "dt": cfg["dt"], "steps": steps,
                        "loop_call_s": float(np.min(per_call)), "loop_compile_s": loop_compile,
                        "rows": rows}  # fmt: skip

    load_end = os.getloadavg()
    print()
    print(f"{'scene':9s} {'B':>5s} {'wk':>3s} {'compile s':>9s} {'run s':>8s} {'steps/s':>10s} "
          f"{'loop st/s':>10s} {'speed-up':>8s} {'(CPU)':>7s} {'outer':>6s} {'max':>6s}")
    for key, res in results.items():
        for r in res["rows"]:
            star = "*" if r["loop_extrapolated"] else " "
            print(f"{key:9s} {r['batch']:5d} {r['workers']:3d} {r['compile_s']:9.1f} "
                  f"{r['run_s']:8.3f} "
                  f"{r['system_steps_per_s']:10.0f} {r['loop_system_steps_per_s']:9.0f}{star} "
                  f"{r['speedup']:7.2f}x {r['speedup_cpu']:6.2f}x {r['outer_mean']:6.2f} "
                  f"{r['outer_batch_max_mean']:6.2f}")
        by = {ls: min(r["loop_call_s_by_solver"][ls] for r in res["rows"])
              for ls in res["loop_compile_s"]}  # fmt: skip
        print(f"{key:9s} single run, ms per call of {res['steps']} steps at best: "
              + ", ".join(f"{ls} {t * 1e3:.2f} (compile {res['loop_compile_s'][ls]:.1f} s)"
                          for ls, t in by.items()))  # fmt: skip
        for r in (r for r in res["rows"] if r["batch"] == 256):
            s, c, w = r["speedup"], r["speedup_cpu"], r["workers"]
            print(f"{key:9s} speed-up at B = 256, {w} worker{'s' * (w > 1)}: {s:.1f}x wall, "
                  f"{c:.1f}x CPU time (target >= 10x: {'met' if s >= 10 else 'NOT met'})")
    print(f"* loop = B x the best of {args.loop_calls} calls, measured before each sweep "
          "(extrapolated for larger B); sweep run = the best of 1-5 runs after the compiling "
          "one. (CPU): the same ratio in CPU seconds (all threads), which other jobs on a "
          "shared machine disturb least. outer: mean outer iterations per member-step; max: "
          "mean over steps of the batch's largest (what vmap runs). wk: worker processes "
          "(sweep(workers=N)); their CPU time is not this process's, so (CPU) is nan.")
    print(f"load average (1, 5, 15 min) at start {load_start}, at end {load_end} on "
          f"{os.cpu_count()} cores")

    OUT.mkdir(parents=True, exist_ok=True)
    meta = {"machine": {"processor": platform.processor() or platform.machine(),
                        "cpu_count": os.cpu_count(), "devices": [str(d) for d in jax.devices()],
                        "jax": jax.__version__, "load_average_start": load_start,
                        "load_average_end": load_end},
            "command": "python " + " ".join(["benchmarks/sweep.py", *sys.argv[1:]]),
            "host_devices": HOST_DEVICES, "workers": args.workers,
            "angles_rad": ANGLES, "loop_calls": args.loop_calls}  # fmt: skip
    path = OUT / f"{args.name}.json"
    path.write_text(json.dumps({**meta, "results": results}, indent=2) + "\n")
    plot(results, OUT / f"{args.name}.png")
    print(f"wrote {path} and {path.with_suffix('.png')}")


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.5))
    for (key, res), color in zip(results.items(), ("C0", "C1", "C2")):
        for w, marker in zip(sorted({r["workers"] for r in res["rows"]}), "o^v"):
            rows = [r for r in res["rows"] if r["workers"] == w]
            B = [r["batch"] for r in rows]
            tag = "" if w == 1 else f", {w} workers"
            a1.loglog(B, [r["system_steps_per_s"] for r in rows], marker + "-", color=color,
                      label=f"{res['label']}: sweep{tag}")  # fmt: skip
            a2.semilogx(B, [r["speedup"] for r in rows], marker + "-", color=color,
                        label=key + tag)  # fmt: skip
        rows = [r for r in res["rows"] if r["workers"] == res["rows"][0]["workers"]]
        a1.loglog([r["batch"] for r in rows], [r["loop_system_steps_per_s"] for r in rows],
                  "s--", color=color, alpha=0.7, label=f"{key}: loop of single runs")  # fmt: skip
    a1.set(xlabel="batch size B", ylabel="system-steps per second", title="throughput")
    a1.legend(fontsize=7)
    a1.grid(alpha=0.3, which="both")
    a2.axhline(10, color="k", ls=":", label="target 10x at B = 256")
    a2.axvline(256, color="0.7", ls=":")
    a2.axhline(1, color="0.5", lw=0.8)
    a2.set(xlabel="batch size B", ylabel="speed-up (loop time / sweep time)",
           title="sweep vs loop of compiled single runs")  # fmt: skip
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":  # also the guard the worker processes need
    main()
