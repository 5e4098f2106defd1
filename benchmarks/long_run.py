"""Long runs: the seed's rigid pendulum for 1000 periods.

    python benchmarks/long_run.py [--periods 1000] [--dt 1e-3]

The 3-D bar on a spherical joint, released horizontal (period T = 1.2231 s, exact), with
Newmark trapezoidal (γ = 1/2, β = 1/4: symplectic-like, no numerical dissipation) and HHT
(α = −0.1: dissipative at high frequency). Reported per window of 10 % of the run: the
energy error max |E − E₀| / (m g L/2), and the constraint residuals at position, velocity and
acceleration level (max over the window) — the claim being that they stay at the solver's
tolerance and do not grow. Compile and run time separately. Writes
benchmarks/results/long_run.{json,png}.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

import tlismni_jax as tj

OUT = Path(__file__).resolve().parent / "results"


def run(model, integrator, t1, dt, every):
    solver = tj.TLISMNI(integrator=integrator)
    t = time.perf_counter()
    tj.simulate(model, solver, 0.0, 10 * dt * every, dt, saveat=tj.SaveAt(steps=every))
    compile_s = time.perf_counter() - t  # includes a short run
    t = time.perf_counter()
    sol = tj.simulate(model, solver, 0.0, t1, dt, saveat=tj.SaveAt(steps=every))
    sol.q.block_until_ready()
    return sol, compile_s, time.perf_counter() - t


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--periods", type=float, default=1000)
    p.add_argument("--dt", type=float, default=1e-3)
    p.add_argument("--every", type=int, default=250, help="save every this many steps")
    p.add_argument("--name", default="long_run")
    args = p.parse_args()
    model = tj.scenes.rigid_pendulum()
    T = float(tj.scenes.rigid_pendulum_period())
    t1 = args.periods * T
    mass = float(np.sum(np.asarray(model.bodies.mass)))
    scale = mass * 9.81 * 0.2
    out = dict(machine=f"{platform.machine()} {platform.processor()}", dt=args.dt,
               periods=args.periods, period_s=T, runs={})  # fmt: skip
    fig_data = {}
    for name, integ in (("newmark", tj.Newmark()), ("hht_-0.1", tj.HHT(alpha=-0.1))):
        sol, c_s, r_s = run(model, integ, t1, args.dt, args.every)
        E = np.asarray(tj.energies(model, sol)["total"])
        R = {k: np.asarray(v) for k, v in tj.constraint_residuals(model, sol).items()}
        ts = np.asarray(sol.ts)
        dE = np.abs(E - E[0]) / scale
        windows = np.array_split(np.arange(ts.size), 10)
        table = [dict(t_end=float(ts[w[-1]]), energy_error=float(dE[w].max()),
                      **{k: float(R[k][w].max()) for k in R}) for w in windows]  # fmt: skip
        steps = int(sol.stats["num_steps"])
        out["runs"][name] = dict(steps=steps, compile_s=c_s, run_s=r_s,
                                 us_per_step=1e6 * r_s / steps, windows=table,
                                 outer_iterations_mean=float(np.mean(sol.outer_iterations)),
                                 energy_final=float(dE[-1]))  # fmt: skip
        fig_data[name] = (ts / T, dE, R)
        print(f"\n{name}: {steps} steps, compile {c_s:.1f} s, run {r_s:.1f} s "
              f"({1e6 * r_s / steps:.1f} µs/step), mean outer iterations "
              f"{np.mean(sol.outer_iterations):.2f}")
        print(f"{'until t (s)':>12s} {'|dE|/mgL2':>11s} {'pos':>9s} {'vel':>9s} {'acc':>9s}")
        for row in table:
            print(f"{row['t_end']:12.1f} {row['energy_error']:11.3e} {row['position']:9.1e} "
                  f"{row['velocity']:9.1e} {row['acceleration']:9.1e}")
    OUT.mkdir(exist_ok=True)
    (OUT / f"{args.name}.json").write_text(json.dumps(out, indent=1))
    _plot(fig_data, OUT / f"{args.name}.png")
    print(f"wrote {OUT / (args.name + '.json')} and .png")


def _plot(data, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    for name, (tp, dE, R) in data.items():
        a.semilogy(tp, np.maximum(dE, 1e-17), lw=0.6, label=name)
        for k, ls in (("position", "-"), ("velocity", "--"), ("acceleration", ":")):
            b.semilogy(tp, np.maximum(R[k], 1e-18), ls, lw=0.6, label=f"{name} {k}")
    a.set(xlabel="periods", ylabel="|E − E₀| / (m g L/2)", title="energy")
    b.set(xlabel="periods", ylabel="max |residual|", title="constraint residuals")
    a.legend(fontsize=7)
    b.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
