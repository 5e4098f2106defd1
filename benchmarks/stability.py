"""Stability map of the outer loop: which (E, dt) each strategy converges at.

    python benchmarks/stability.py [--quick] [--steps 40] [--element beam] [--elements 8]

The flexible pendulum (the paper's: 8 fully parameterized 3-D beam elements, 0.4 × 0.02 ×
0.02 m, ρ = 7800 kg/m³, ν = 0.3, pinned by a spherical joint, released horizontal) with
Young's modulus E from 2×10⁵ to 2×10¹¹ N/m² and dt from 1e-6 to 1e-2 s, for each outer-loop
strategy (the paper's fixed point, Anderson mixing, Newton and modified Newton with the
structured matrix M + βh²K + γhD on the sparse path) with Newmark (trapezoidal) and HHT
(α = −0.1). Each cell runs `--steps` steps from the release (a fixed number of steps, so that
the step size is a traced argument and each strategy compiles once; E is traced too).

Recorded per cell: converged (every step), mean outer iterations per step, and the energy
error max|E(t) − E(0)| over the run relative to m g L/2 (the energy the release exchanges).
Prints the table of the largest convergent dt per E, writes benchmarks/results/
stability.{json,png} (heat maps of the iterations, failed cells blank) and stability_map.png
(the largest convergent dt against E). `plot` and `plot_map` draw from the JSON alone: the
documentation site renders them from its copy in docs/data/.
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import tlismni_jax as tj
from tlismni_jax._simulate import initial_state, integrate

OUT = Path(__file__).resolve().parent / "results"
YOUNG = [2e5, 2e6, 2e7, 2e8, 2e9, 2e10, 2e11]
DTS = [1e-6, 3e-6, 1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2]
OUTER = {"fixed_point": tj.FixedPoint(), "anderson": tj.Anderson(), "newton": tj.Newton(),
         "modified_newton": tj.ModifiedNewton()}  # fmt: skip
STRATEGIES = list(OUTER)
INTEGRATORS = {"newmark": tj.Newmark(), "hht": tj.HHT(alpha=-0.1)}


def cell(model, solver, dt, steps):
    """One run of `steps` steps: (converged, mean outer iterations, energy error / mgL/2)."""
    state0, res = initial_state(model, solver, 0.0, None, None)
    assert res == tj.RESULTS.successful
    h = jnp.asarray(dt, model.dtype)
    sol = integrate(model, solver, state0, h, h, steps, tj.SaveAt(steps=1))
    ok = bool(sol.result == tj.RESULTS.successful)
    n_ok = steps if ok else int(sol.failed_step)
    iters = float(np.mean(np.asarray(sol.outer_iterations)[: max(n_ok, 1)]))
    E = np.asarray(tj.energies(model, sol)["total"])[: n_ok + 2]
    mesh = model.meshes[0]
    mass = float(mesh.density * mesh.width * mesh.height * 0.4)
    scale = mass * 9.81 * 0.2
    return ok, iters, float(np.max(np.abs(E - E[0])) / scale), str(tj.RESULTS[sol.result])[:60]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="3 moduli, 5 steps sizes, 10 steps")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--element", default="beam")
    p.add_argument("--elements", type=int, default=8)
    p.add_argument("--strategies", nargs="+", default=STRATEGIES)
    p.add_argument("--name", default="stability")
    args = p.parse_args()
    young, dts, steps = YOUNG, DTS, args.steps
    if args.quick:
        young, dts, steps = [2e5, 2e8, 2e11], [1e-6, 1e-5, 1e-4, 1e-3, 1e-2], 10

    def scene(E):
        return tj.scenes.flexible_pendulum(n_elements=args.elements, element=args.element,
                                           young=jnp.asarray(E))  # fmt: skip

    rows = []
    for iname, integ in INTEGRATORS.items():
        for strategy in args.strategies:
            solver = tj.TLISMNI(integrator=integ, outer=OUTER[strategy])
            t = time.perf_counter()
            cell(scene(young[0]), solver, dts[0], steps)  # compile
            compile_s = time.perf_counter() - t
            t = time.perf_counter()
            for E in young:
                model = scene(E)
                for dt in dts:
                    ok, iters, dE, why = cell(model, solver, dt, steps)
                    rows.append(dict(integrator=iname, strategy=strategy, E=E, dt=dt,
                                     converged=ok, iterations=iters, energy_error=dE,
                                     result=why))  # fmt: skip
            print(f"{iname:8s} {strategy:16s} compile {compile_s:6.1f} s, "
                  f"grid {time.perf_counter() - t:6.1f} s", flush=True)

    # the largest convergent dt per E: every smaller dt of the grid converges too
    print(f"\nlargest convergent dt ({steps} steps from the release; '-' none)")
    header = f"{'integrator':10s} {'strategy':16s}" + "".join(f"{E:>9.0e}" for E in young)
    print(header)
    table = {}
    for iname in INTEGRATORS:
        for strategy in args.strategies:
            line = f"{iname:10s} {strategy:16s}"
            for E in young:
                best = largest_dt(rows, iname, strategy, E)
                table[f"{iname}/{strategy}/{E:g}"] = best
                line += f"{best:>9.0e}" if best else f"{'-':>9s}"
            print(line)

    OUT.mkdir(exist_ok=True)
    meta = dict(machine=f"{platform.machine()} {platform.processor()}", steps=steps,
                element=args.element, elements=args.elements,
                command=shlex.join(["python", "benchmarks/stability.py", *sys.argv[1:]]))
    results = dict(meta=meta, rows=rows, largest_dt=table)
    (OUT / f"{args.name}.json").write_text(json.dumps(results, indent=1))
    plot(results, OUT / f"{args.name}.png")
    plot_map(results, OUT / f"{args.name}_map.png")
    print(f"wrote {OUT / (args.name + '.json')}, .png and _map.png")


def largest_dt(rows, integrator, strategy, E):
    """The largest dt of the grid up to which every step size converges at modulus E (None if
    the smallest fails)."""
    cells = sorted((r for r in rows if r["integrator"] == integrator and
                    r["strategy"] == strategy and r["E"] == E), key=lambda r: r["dt"])  # fmt: skip
    best = None
    for r in cells:
        if not r["converged"]:
            break
        best = r["dt"]
    return best


def _grid(results):
    """(moduli, step sizes, integrators, strategies) of a results file, in the run's order."""
    rows = results["rows"]
    young = sorted({r["E"] for r in rows})
    dts = sorted({r["dt"] for r in rows})
    integrators = list(dict.fromkeys(r["integrator"] for r in rows))
    strategies = list(dict.fromkeys(r["strategy"] for r in rows))
    return young, dts, integrators, strategies


def plot_map(results, path):
    """The stability map: the largest convergent dt against E, one line per outer loop, one
    panel per integrator (the figure the Solvers page shows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["rows"]
    young, dts, integrators, strategies = _grid(results)
    fig, axes = plt.subplots(1, len(integrators), figsize=(4.6 * len(integrators), 4.0),
                             sharey=True, squeeze=False)  # fmt: skip
    colors = dict(zip(strategies, plt.get_cmap("tab10").colors, strict=False))
    titles = {"newmark": "Newmark (trapezoidal)", "hht": "HHT α = −0.1"}
    for ax, iname in zip(axes[0], integrators, strict=True):
        for k, strategy in enumerate(strategies):
            best = [largest_dt(rows, iname, strategy, E) for E in young]
            ax.loglog(young, [np.nan if b is None else b for b in best], "osD^v"[k % 5] + "-",
                      color=colors[strategy], markersize=5, lw=1.4,
                      label=strategy.replace("_", " "))  # fmt: skip
        fp = [largest_dt(rows, iname, "fixed_point", E) for E in young]
        if fp and fp[0]:  # the fixed point's limit βh²ω²_max < 1, with ω_max ∝ √E
            ax.loglog(young, fp[0] * np.sqrt(young[0] / np.asarray(young)), "k:", lw=1,
                      label="∝ 1/√E")  # fmt: skip
        ax.set_ylim(min(dts) / 2, max(dts) * 2)
        ax.set_xlabel("Young's modulus E (N/m²)")
        ax.set_title(titles.get(iname, iname), fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
    axes[0, 0].set_ylabel("largest convergent dt (s)")
    axes[0, -1].legend(fontsize=8)
    m = results.get("meta", {})
    fig.suptitle(f"Flexible pendulum, {m.get('elements', '')} {m.get('element', '')} elements: "
                 f"every dt of the grid ({min(dts):.0e}–{max(dts):.0e} s) up to this one "
                 f"converges for {m.get('steps', '')} steps", fontsize=9)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot(results, path):
    """Heat maps of the mean outer iterations per (E, dt) cell, one per integrator and outer
    loop; failed cells blank."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["rows"]
    young, dts, integrators, strategies = _grid(results)
    fig, axes = plt.subplots(len(integrators), len(strategies),
                             figsize=(3.2 * len(strategies), 2.9 * len(integrators)),
                             sharex=True, sharey=True, squeeze=False)  # fmt: skip
    im = None
    for i, iname in enumerate(integrators):
        for j, strategy in enumerate(strategies):
            grid = np.full((len(young), len(dts)), np.nan)
            for r in rows:
                if r["integrator"] == iname and r["strategy"] == strategy and r["converged"]:
                    grid[young.index(r["E"]), dts.index(r["dt"])] = r["iterations"]
            ax = axes[i, j]
            im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis", vmin=1,
                           vmax=20)  # fmt: skip
            ax.set_title(f"{iname}, {strategy}", fontsize=9)
            ax.set_xticks(range(len(dts)), [f"{d:.0e}" for d in dts], rotation=60, fontsize=7)
            ax.set_yticks(range(len(young)), [f"{E:.0e}" for E in young], fontsize=7)
            if i == len(integrators) - 1:
                ax.set_xlabel("dt (s)")
            if j == 0:
                ax.set_ylabel("E (N/m²)")
    fig.colorbar(im, ax=axes, label="outer iterations per step (blank: failed)")
    steps = results.get("meta", {}).get("steps", "")
    fig.suptitle(f"Outer-loop convergence, flexible pendulum, {steps} steps", fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    main()
