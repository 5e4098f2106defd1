"""Mesh convergence of the seed's flexible pendulum (section 6): tip trajectory over
6 → 8 → 16 → 32 elements, with compile and run time per mesh.

    python benchmarks/flexible_pendulum.py [--element beam] [--t1 0.3] [--meshes 6 8 16 32]
    python benchmarks/flexible_pendulum.py --quadrature 3,2,2 4,2,2 5,3,3 6,4,4 [--meshes 8]

With `--quadrature`, one mesh is run with each Gauss rule for the elastic energy and the
reference is the last rule (the large-deformation counterpart of the cantilever study, whose
linear response any rule with ≥ 3 × 2 × 2 points integrates exactly).

Each mesh runs with dt = 1e-4 · 8/N (the fixed-point outer loop needs h·ω_max < 2 and the
highest (axial) frequency grows like N). The reference is the finest mesh; the error of a
mesh is max_t |r_tip − r_tip,ref| over the saved times (every 1 ms). Prints a table and writes
benchmarks/results/flexible_pendulum_<element>.{json,png}.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

import tlismni_jax as tj

OUT = Path(__file__).resolve().parent / "results"


def run(element, n, t1, quadrature=None):
    dt = 1e-4 * 8 / n
    every = max(1, round(1e-3 / dt))
    model = tj.scenes.flexible_pendulum(n_elements=n, element=element, quadrature=quadrature)
    args = dict(t0=0.0, t1=t1, dt0=dt, saveat=tj.SaveAt(steps=every))
    t = time.perf_counter()
    sol = tj.simulate(model, tj.TLISMNI(), **args)
    jax.block_until_ready(sol.q)
    first = time.perf_counter() - t
    t = time.perf_counter()
    sol = tj.simulate(model, tj.TLISMNI(), **args)
    jax.block_until_ready(sol.q)
    run_s = time.perf_counter() - t
    tip = np.asarray(tj.beam_position(model, sol, 1.0))
    E = tj.energies(model, sol)
    total = np.asarray(E["total"])
    n_steps = int(sol.stats["num_steps"])
    print(f"  ran N = {n}, rule {quadrature}: {n_steps} steps, compile ≈ {first - run_s:.1f} s,"
          f" run {run_s:.1f} s", flush=True)
    return dict(
        n=n, quadrature=quadrature, dt=dt, n_coordinates=model.n_coordinates,
        ts=np.asarray(sol.ts).tolist(),
        tip=tip.tolist(), compile_s=first - run_s, run_s=run_s, n_steps=n_steps,
        outer_mean=float(np.mean(sol.outer_iterations)),
        energy_error_J=float(np.max(np.abs(total - total[0]))),
        midpoint_max_m=float(np.max(np.abs(np.asarray(tj.midpoint_deflection(model, sol))))),
    )  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--element", default="beam", choices=sorted(tj.ELEMENTS))
    ap.add_argument("--t1", type=float, default=0.3)
    ap.add_argument("--meshes", type=int, nargs="+", default=None)
    ap.add_argument("--quadrature", nargs="+", default=None,
                    help="Gauss rules to compare, e.g. 3,2,2 5,3,3 (one mesh)")
    args = ap.parse_args()
    OUT.mkdir(exist_ok=True)
    if args.quadrature:
        rules = [tuple(int(k) for k in r.split(",")) for r in args.quadrature]
        n = (args.meshes or [8])[0]
        rows = [run(args.element, n, args.t1, rule) for rule in rules]
        label = "quadrature"
    else:
        rows = [run(args.element, n, args.t1) for n in (args.meshes or [6, 8, 16, 32])]
        label = "mesh"
    ref = np.asarray(rows[-1]["tip"])
    print(f"Flexible pendulum, {args.element} elements, t = 0..{args.t1} s; reference: the "
          f"last {label} ({rows[-1]['n']} elements, rule {rows[-1]['quadrature']})")  # fmt: skip
    print(f"{'rule':>10} {'N':>4} {'n':>5} {'dt':>9} {'max|tip-ref| m':>15} {'tip(t1) x, z':>22} "
          f"{'outer':>6} {'|dE| J':>9} {'compile s':>10} {'run s':>8}")  # fmt: skip
    for r in rows:
        tip = np.asarray(r["tip"])
        r["tip_error_m"] = float(np.max(np.linalg.norm(tip - ref, axis=1)))
        print(f"{str(r['quadrature'] or '-'):>10} {r['n']:>4} {r['n_coordinates']:>5} "
              f"{r['dt']:9.2e} {r['tip_error_m']:15.3e} "
              f"{tip[-1, 0]:10.5f} {tip[-1, -1]:10.5f} {r['outer_mean']:6.2f} "
              f"{r['energy_error_J']:9.2e} {r['compile_s']:10.2f} {r['run_s']:8.2f}")  # fmt: skip
    name = f"flexible_pendulum_{args.element}" + ("_quadrature" if args.quadrature else "")
    (OUT / f"{name}.json").write_text(json.dumps(
        {"machine": jax.devices()[0].device_kind, "element": args.element, "rows": rows}))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for r in rows:
        tip = np.asarray(r["tip"])
        lab = f"N = {r['n']}" + (f", {r['quadrature']}" if r["quadrature"] else "")
        a.plot(tip[:, 0], tip[:, -1], label=lab)
        if r is not rows[-1]:
            b.semilogy(r["ts"], np.linalg.norm(tip - ref, axis=1) + 1e-16, label=lab)
    a.set_xlabel("tip x (m)")
    a.set_ylabel("tip z (m)")
    a.set_aspect("equal")
    a.legend()
    a.set_title(f"tip path ({args.element})")
    b.set_xlabel("t (s)")
    b.set_ylabel("|tip − tip(reference)| (m)")
    b.legend()
    b.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(OUT / f"{name}.png", dpi=130)
    print(f"wrote {OUT / name}.json and .png")


if __name__ == "__main__":
    main()
