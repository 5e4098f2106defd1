"""How one TLISMNI step scales with the mesh: dense vs sparse linear algebra (issue 5).

    python benchmarks/scaling.py [--quick] [--elements planar_cable planar_beam]
                                 [--sizes 8 16 ... 1024] [--dense-max 256] [--steps 20]
                                 [--name scaling]

The flexible pendulum (`tj.scenes.flexible_pendulum`) with N = 8, 16, …, 1024 elements of
the gradient-deficient cable and of the fully parameterized beam (planar by default; `cable`
and `beam` are the 3-D ones). For each N and each path:

- `dense`: eq. 5 by LU of the (n + m) augmented matrix (up to `--dense-max` elements: it is
  cubic in n);
- `sparse`: the range-space method with the mesh's banded mass factor computed once at init
  and reused (`TLISMNI(linear_solver=RangeSpace())`, default `reuse_factorization=True`);
- `refactor`: the same, refactoring the band in every solve (`reuse_factorization=False`),
  which measures what factoring once saves.

What is timed is the step program a simulation compiles: `--steps` steps in one `lax.scan`,
jit-compiled once (compile time: trace + lower + XLA compile), then run 3 times after
compilation (best run / steps = time per step). Memory: the compiled program's
`memory_analysis()` — arguments + outputs + XLA temporaries, the peak working set of a step
(bytes). The step size shrinks as 1/N² (the highest bending frequency grows as N²), so every
run sees the same h·ω_max and about the same number of outer iterations (printed).

Prints a table (with the doubling ratios above N = 64 and the compile ratio 1024 : 8 that the
issue's targets refer to) and writes benchmarks/results/scaling.{json,png}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

import tlismni_jax as tj

OUT = Path(__file__).resolve().parent / "results"

# h at N = 8 elements: about half the largest step the outer fixed-point loop takes there.
DT8 = {"planar_cable": 2e-5, "cable": 2e-5, "planar_beam": 5e-6, "beam": 5e-6}
PATHS = {
    "dense": dict(linear_solver=tj.Dense()),
    "sparse": dict(linear_solver=tj.RangeSpace()),
    "refactor": dict(linear_solver=tj.RangeSpace(), reuse_factorization=False),
}


def measure(element, n_el, path, steps, repeats=3):
    model = tj.scenes.flexible_pendulum(n_elements=n_el, element=element)
    # The fixed point, the paper's outer loop, which converges at every size here (h·ω_max is
    # held fixed): the default would take Newton for a mesh stepped under a trace.
    solver = tj.TLISMNI(outer=tj.FixedPoint(), **PATHS[path])
    dt = DT8[element] * (8 / n_el) ** 2
    state, result = jax.jit(lambda m: solver.init(m, 0.0))(model)
    assert result == tj.RESULTS.successful, (element, n_el, result)

    def run(model, state):
        def one(state, _):
            state, stats = solver.step(model, state, dt)
            return state, (stats.outer_iterations, stats.result == tj.RESULTS.successful)

        state, (outer, good) = lax.scan(one, state, None, length=steps)
        return state.q, outer, good

    t = time.perf_counter()
    compiled = jax.jit(run).lower(model, state).compile()
    compile_s = time.perf_counter() - t
    mem = compiled.memory_analysis()
    peak = int(mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes)
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        q, outer, good = jax.block_until_ready(compiled(model, state))
        best = min(best, time.perf_counter() - t)
    ok = bool(jnp.all(good)) and bool(jnp.all(jnp.isfinite(q)))
    return dict(element=element, n_elements=n_el, n=model.n_coordinates, path=path, dt=dt,
                compile_s=compile_s, step_ms=1e3 * best / steps, memory_bytes=peak,
                outer_per_step=float(jnp.mean(outer)), ok=ok, q_end=np.asarray(q).tolist())


def ratios(rows, key, element, path, start=64):
    """Per-doubling ratios of `key` above N = start."""
    r = sorted((x for x in rows if x["element"] == element and x["path"] == path),
               key=lambda x: x["n_elements"])  # fmt: skip
    return {f"{a['n_elements']}→{b['n_elements']}": b[key] / a[key]
            for a, b in zip(r, r[1:]) if a["n_elements"] >= start}  # fmt: skip


def table(rows):
    lines = [f"{'element':13s} {'N':>5s} {'n':>6s} {'path':8s} {'compile s':>9s} "
             f"{'ms/step':>9s} {'memory MB':>9s} {'outer/step':>10s} {'ok':>3s}"]  # fmt: skip
    for x in rows:
        lines.append(f"{x['element']:13s} {x['n_elements']:5d} {x['n']:6d} {x['path']:8s} "
                     f"{x['compile_s']:9.2f} {x['step_ms']:9.3f} {x['memory_bytes'] / 1e6:9.3f} "
                     f"{x['outer_per_step']:10.2f} {'yes' if x['ok'] else 'NO':>3s}")  # fmt: skip
    return "\n".join(lines)


def plot(results, path):
    """Time per step, memory and compile time against N from a results file alone (the
    documentation site renders it from its copy in docs/data/)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["rows"]
    elements = list(dict.fromkeys(x["element"] for x in rows))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    styles = {"dense": "o-", "sparse": "s-", "refactor": "^--"}
    keys = ("step_ms", "memory_bytes", "compile_s")
    labels = ("time per step (ms)", "memory (bytes)", "compile time (s)")
    for ax, key, label in zip(axes, keys, labels, strict=True):
        for element in elements:
            for p in PATHS:
                r = sorted((x for x in rows if x["element"] == element and x["path"] == p),
                           key=lambda x: x["n_elements"])  # fmt: skip
                if r:
                    ax.loglog([x["n_elements"] for x in r], [x[key] for x in r], styles[p],
                              label=f"{element}, {p}")  # fmt: skip
        if key != "compile_s":
            sp = [x for x in rows if x["path"] == "sparse"]
            n0 = min((x["n_elements"] for x in sp if x["n_elements"] >= 64),
                     default=max(x["n_elements"] for x in sp))  # fmt: skip
            ref = min(x[key] for x in sp if x["n_elements"] == n0)
            ns = np.array([n0, max(x["n_elements"] for x in sp)])
            ax.loglog(ns, ref * ns / n0, "k:", lw=1, label="∝ N")
        ax.set_xlabel("elements N")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    load = results.get("meta", {}).get("load_average_1_5_15")
    fig.suptitle("TLISMNI step vs mesh size: dense LU of eq. 5 vs banded range-space"
                 + (f" (load average {load[1]:.1f} at the end of the run)" if load else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 8, 16, 32; 5 steps")
    ap.add_argument("--elements", nargs="+", default=["planar_cable", "planar_beam"],
                    choices=sorted(DT8))  # fmt: skip
    ap.add_argument("--sizes", nargs="+", type=int,
                    default=[8, 16, 32, 64, 128, 256, 512, 1024])  # fmt: skip
    ap.add_argument("--dense-max", type=int, default=256)
    ap.add_argument("--refactor-max", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--name", default="scaling", help="results file name (without suffix)")
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.steps = [8, 16, 32], 5

    rows = []
    for element in args.elements:
        for n_el in args.sizes:
            for path in PATHS:
                if (path == "dense" and n_el > args.dense_max) or (
                        path == "refactor" and n_el > args.refactor_max):  # fmt: skip
                    continue
                x = measure(element, n_el, path, args.steps)
                rows.append(x)
                print(table([x]).splitlines()[1], flush=True)

    print()
    print(table(rows))
    summary = {}
    for element in args.elements:
        s = {"time": ratios(rows, "step_ms", element, "sparse"),
             "memory": ratios(rows, "memory_bytes", element, "sparse")}  # fmt: skip
        sp = {x["n_elements"]: x for x in rows if x["element"] == element and x["path"] == "sparse"}
        if min(sp) == 8 and max(sp) == 1024:
            s["compile_1024_over_8"] = sp[1024]["compile_s"] / sp[8]["compile_s"]
        rf = {x["n_elements"]: x for x in rows
              if x["element"] == element and x["path"] == "refactor"}  # fmt: skip
        s["refactor_over_reuse"] = {k: rf[k]["step_ms"] / sp[k]["step_ms"] for k in rf if k in sp}
        dn = {x["n_elements"]: x for x in rows if x["element"] == element and x["path"] == "dense"}
        s["dense_over_sparse"] = {k: dn[k]["step_ms"] / sp[k]["step_ms"] for k in dn if k in sp}
        summary[element] = s
        print(f"\n{element}: sparse path, per doubling above N = 64 (targets ≤ 2.3× time, "
              f"≤ 2.2× memory; compile at 1024 ≤ 1.5× that at 8)")  # fmt: skip
        for k, v in s.items():
            if isinstance(v, dict):
                print(f"  {k:20s} " + "  ".join(f"{a}: {b:.2f}" for a, b in v.items()))
            else:
                print(f"  {k:20s} {v:.2f}")

    OUT.mkdir(exist_ok=True)
    meta = dict(machine=platform.processor() or platform.machine(), cpus=jax.device_count(),
                device=str(jax.devices()[0]), jax=jax.__version__, steps=args.steps,
                load_average_1_5_15=os.getloadavg(),
                command=shlex.join(["python", "benchmarks/scaling.py",
                                    *(sys.argv[1:] if argv is None else argv)]))  # fmt: skip
    for x in rows:
        x.pop("q_end")
    results = dict(meta=meta, rows=rows, summary=summary)
    (OUT / f"{args.name}.json").write_text(json.dumps(results, indent=1))
    plot(results, OUT / f"{args.name}.png")
    print(f"\nwrote {OUT / args.name}.json and {OUT / args.name}.png")


if __name__ == "__main__":
    main()
