"""Run time per step against XLA:CPU's small-loop threshold and its library dots
(`tlismni_jax.SMALL_LOOP_BYTES`, `tlismni_jax.LIBRARY_DOTS`).

XLA:CPU compiles a while loop whose iteration touches fewer bytes than the threshold into
one kernel, unless it holds a custom call (LAPACK), a YNNPACK fusion or an Eigen dot; other
loops dispatch each kernel of their body from the runtime at every iteration. For each
setting (a threshold, with XLA's YNNPACK dot fusions on or off) a fresh process
(`TLISMNI_JAX_SMALL_LOOPS=0` and the setting in `XLA_FLAGS`, pinned to one core) measures,
as one jitted call each (no host work of the public call): the seed's rigid pendulum (2 s
at 1e-3, `TLISMNI()`), the 16-, 64- and 256-element planar cables (20 steps at 1e-4,
E = 2e7, the Newton and the modified Newton outer loops), and with `--sweep` 256 rigid
pendulums under `tj.sweep` (0.5 s; `TLISMNI()` at 1e-3 and `Adams(order=4)` at 0.0125).
Compile time (first call minus the best later one) apart. Rounds are interleaved over the
settings.

    python benchmarks/small_loops.py [--rounds 2] [--sweep] [--cpu 1] [--out benchmarks/results]
                                     [--settings 65536:ynn 4000000:none ...]
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

# (threshold in bytes, YNNPACK fusions: "ynn" XLA's default, "none" off)
SETTINGS = ("1024:ynn", "65536:ynn", "65536:none", "1048576:none", "4000000:none",
            "30000000:none")

CHILD = r"""
import json, sys, time
import jax
import numpy as np
import tlismni_jax as tj

def timed(f, reps):
    t = time.perf_counter(); jax.block_until_ready(f()); first = time.perf_counter() - t
    runs = []
    for _ in range(reps):
        t = time.perf_counter(); jax.block_until_ready(f()); runs.append(time.perf_counter() - t)
    return min(runs), first - min(runs)

out = {}
m = tj.scenes.rigid_pendulum()
f = jax.jit(lambda m: tj.simulate(m, tj.TLISMNI(), 0.0, 2.0, 1e-3).q)
run, compile_s = timed(lambda: f(m), 7)
out["rigid"] = (1e6 * run / 2000, compile_s)
for n in (16, 64, 256):
    m = tj.scenes.flexible_pendulum(n_elements=n, element="planar_cable", young=2e7)
    for name, outer in (("N", tj.Newton()), ("MN", tj.ModifiedNewton())):
        f = jax.jit(lambda m: tj.simulate(m, tj.TLISMNI(outer=outer), 0.0, 20e-4, 1e-4).q)
        run, compile_s = timed(lambda: f(m), 7)
        out[f"cable {n} {name}"] = (1e6 * run / 20, compile_s)
if sys.argv[1] == "sweep":
    P = {"initial_angle": np.linspace(0.0, 0.5, 256)}
    for name, solver, dt in (("sweep TLISMNI", tj.TLISMNI(), 1e-3),
                             ("sweep Adams 4", tj.Adams(order=4), 0.0125)):
        run, compile_s = timed(lambda: tj.sweep(tj.scenes.rigid_pendulum, P, solver, 0.0, 0.5,
                                                dt).q, 3)
        out[name] = (1e3 * run, compile_s)
print("RESULT " + json.dumps(out))
"""

UNITS = {"rigid": "µs/step", **{f"cable {n} {o}": "µs/step" for n in (16, 64, 256)
                                for o in ("N", "MN")},
         "sweep TLISMNI": "ms", "sweep Adams 4": "ms"}


def flags(setting):
    threshold, fusions = setting.split(":")
    out = f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={threshold}"
    return out + (" --xla_cpu_experimental_ynn_fusion_type=" if fusions == "none" else "")


def measure(setting, sweep, cpu):
    env = dict(os.environ, TLISMNI_JAX_SMALL_LOOPS="0", XLA_FLAGS=flags(setting))
    cmd = [sys.executable, "-c", CHILD, "sweep" if sweep else "single"]
    if cpu is not None:
        cmd = ["taskset", "-c", str(cpu), *cmd]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    lines = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")]
    if not lines:
        raise RuntimeError(proc.stderr[-2000:])
    return json.loads(lines[-1][len("RESULT "):])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--sweep", action="store_true", help="also the 256-member sweeps")
    ap.add_argument("--cpu", type=int, default=1, help="core to pin to (-1: none)")
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS),
                    help="threshold:ynn or threshold:none (YNNPACK fusions off)")
    args = ap.parse_args()
    settings = args.settings
    cpu = None if args.cpu < 0 else args.cpu
    best: dict = {}
    for _ in range(args.rounds):
        for th in settings:
            for name, (run, compile_s) in measure(th, args.sweep, cpu).items():
                old = best.get((th, name), (float("inf"), float("inf")))
                best[th, name] = (min(old[0], run), min(old[1], compile_s))
    names = [n for n in UNITS if any((th, n) in best for th in settings)]
    print("| threshold (bytes):YNNPACK | "
          + " | ".join(f"{n}, {UNITS[n]} (compile s)" for n in names) + " |")
    print("|---|" + "---|" * len(names))
    for th in settings:
        cells = [f"{best[th, n][0]:.1f} ({best[th, n][1]:.1f})" for n in names]
        print(f"| {th} | " + " | ".join(cells) + " |")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "small_loops.json").write_text(json.dumps(
        {f"{th} {n}": v for (th, n), v in best.items()}, indent=1))
    fig, ax = plt.subplots(figsize=(6, 4))
    x = range(len(settings))
    for n in names:
        base = best[settings[0], n][0]
        ax.plot(x, [best[th, n][0] / base for th in settings], "o-", label=n)
    ax.set_xticks(list(x), settings, rotation=30, fontsize=7)
    ax.set_xlabel("small-loop threshold (bytes) : YNNPACK fusions")
    ax.set_ylabel(f"run time / run time at {settings[0]}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "small_loops.png", dpi=120)


if __name__ == "__main__":
    main()
