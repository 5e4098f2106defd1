"""Cost of a gradient through `simulate` relative to one forward simulation, over run lengths.

    python benchmarks/gradients.py [--quick] [--scenes rigid cable] [--steps 100 300 1000 3000]

For each scene and number of steps N: the loss is a sum over the saved trajectory (every 10th
step) of squared positions; its gradient with respect to two parameters (rigid pendulum:
length and density; planar cable pendulum, 3 elements: E and density) is taken by reverse
mode (`jax.grad`: implicit differentiation of each converged step), with and without
`simulate(checkpoint=⌈√N⌉)`. Reported separately: compile time, run time after compilation
(best of 3), and the compiled program's temporary memory (XLA `memory_analysis`, the
working set beyond inputs and outputs) — for the forward simulation, the gradient, and the
checkpointed gradient. Prints a table and writes benchmarks/results/gradients.{json,png}.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import tlismni_jax as tj

OUT = Path(__file__).resolve().parent / "results"

SCENES = {
    # name: (parameter names, values, dt, build, observe)
    "rigid": (("length", "density"), (0.4, 7800.0), 1e-3,
              lambda p: tj.scenes.rigid_pendulum(length=p[0], density=p[1]),
              lambda m, sol: sol.q[:, :3]),
    "cable": (("young", "density"), (2e7, 7800.0), 2.5e-4,
              lambda p: tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable",
                                                    young=p[0], density=p[1]),
              lambda m, sol: tj.beam_position(m, sol, xi=1.0)),
}  # fmt: skip


def make_loss(scene, n_steps, checkpoint=None):
    _, _, dt, build, observe = SCENES[scene]

    def loss(p):
        model = build(p)
        adjoint = None if checkpoint is None else diffrax.RecursiveCheckpointAdjoint(checkpoint)
        sol = tj.simulate(model, None, 0.0, n_steps * dt, dt, saveat=tj.SaveAt(steps=10),
                          adjoint=adjoint)  # fmt: skip
        return jnp.sum(observe(model, sol) ** 2) + 1e-6 * jnp.sum(sol.lam**2)

    return loss


def measure(fn, p, repeats=3):
    """(compile s, best run s, temporary bytes, value) of jax.jit(fn) at p."""
    t = time.perf_counter()
    compiled = jax.jit(fn).lower(p).compile()
    compile_s = time.perf_counter() - t
    mem = compiled.memory_analysis()
    temp = int(getattr(mem, "temp_size_in_bytes", 0)) if mem is not None else 0
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(p))
        runs.append(time.perf_counter() - t)
    return compile_s, min(runs), temp, out


def run(scene, n_steps):
    names, values, dt, _, _ = SCENES[scene]
    p = jnp.asarray(values)
    ck = math.ceil(math.sqrt(n_steps))
    row = {"scene": scene, "steps": n_steps, "dt": dt, "checkpoint": ck}
    for key, fn in (("forward", make_loss(scene, n_steps)),
                    ("grad", jax.grad(make_loss(scene, n_steps))),
                    ("grad_ckpt", jax.grad(make_loss(scene, n_steps, ck)))):  # fmt: skip
        c, r, m, out = measure(fn, p)
        row[key] = {"compile_s": c, "run_s": r, "temp_bytes": m}
        if key != "forward":
            row[key]["gradient"] = [float(x) for x in out]
    g, gc = np.array(row["grad"]["gradient"]), np.array(row["grad_ckpt"]["gradient"])
    row["ckpt_vs_plain_max_rel"] = float(np.max(np.abs(gc - g) / np.abs(g)))
    return row


def _mb(b):
    return f"{b / 2**20:9.2f}"


def print_header():
    print(f"{'scene':6} {'N':>5} | {'fwd compile':>11} {'fwd run':>9} {'fwd MB':>9} | "
          f"{'grad compile':>12} {'grad run':>9} {'x fwd':>6} {'grad MB':>9} | "
          f"{'ckpt run':>9} {'x fwd':>6} {'ckpt MB':>9} {'ckpt=grad':>9}", flush=True)  # fmt: skip


def print_row(r):
    f, g, c = r["forward"], r["grad"], r["grad_ckpt"]
    print(f"{r['scene']:6} {r['steps']:5d} | {f['compile_s']:10.1f}s {f['run_s']:8.3f}s "
          f"{_mb(f['temp_bytes'])} | {g['compile_s']:11.1f}s {g['run_s']:8.3f}s "
          f"{g['run_s'] / f['run_s']:6.2f} {_mb(g['temp_bytes'])} | {c['run_s']:8.3f}s "
          f"{c['run_s'] / f['run_s']:6.2f} {_mb(c['temp_bytes'])} "
          f"{r['ckpt_vs_plain_max_rel']:9.1e}", flush=True)  # fmt: skip


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for scene in sorted({r["scene"] for r in rows}):
        rs = [r for r in rows if r["scene"] == scene]
        n = [r["steps"] for r in rs]
        for key, style in (("forward", "-o"), ("grad", "-s"), ("grad_ckpt", "--^")):
            a.loglog(n, [r[key]["run_s"] for r in rs], style, label=f"{scene}: {key}")
            b.loglog(n, [max(r[key]["temp_bytes"], 1) / 2**20 for r in rs], style,
                     label=f"{scene}: {key}")  # fmt: skip
    a.set(xlabel="steps N", ylabel="run time after compile (s)", title="time")
    b.set(xlabel="steps N", ylabel="temporary memory (MiB)", title="memory (XLA)")
    for ax in (a, b):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("Gradient (reverse mode, implicit differentiation) vs one forward simulation")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 100, 300 only")
    ap.add_argument("--scenes", nargs="+", default=["rigid", "cable"], choices=list(SCENES))
    ap.add_argument("--steps", nargs="+", type=int, default=None)
    args = ap.parse_args()
    steps = args.steps or ([100, 300] if args.quick else [100, 300, 1000, 3000])
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {platform.processor() or ''} "
          f"{jax.local_device_count()} device(s); float64", flush=True)  # fmt: skip
    print_header()
    rows = []
    for scene in args.scenes:
        for n in steps:
            rows.append(run(scene, n))
            print_row(rows[-1])
    OUT.mkdir(exist_ok=True)
    (OUT / "gradients.json").write_text(json.dumps(rows, indent=2) + "\n")
    plot(rows, OUT / "gradients.png")
    print(f"wrote {OUT / 'gradients.json'} and {OUT / 'gradients.png'}")


if __name__ == "__main__":
    main()
