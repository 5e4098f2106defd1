"""Re-partitioning policies on the seed's 3-D rigid pendulum: energy behaviour and cost.

The dependent Euler parameter must change twice a period (e0 → 0 at the far horizontal).
For each policy and step size this prints, over 10 periods with trapezoidal Newmark: the
largest |E − E0| in the first and the last period (growth means drift), the number of
partition changes, mean outer/inner iterations per step, compile and run time.

    python benchmarks/partitioning.py [--periods 10] [--out benchmarks/results]
"""

import argparse
import time
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import tlismni_jax as tj

POLICIES = {"every_step": tj.EveryStep(), "on_ill_conditioning": tj.OnIllConditioning()}


def run(policy, dt, periods):
    model = tj.scenes.rigid_pendulum()
    T = tj.scenes.rigid_pendulum_period()
    solver = tj.TLISMNI(repartition=POLICIES[policy])
    times = []
    for _ in range(2):  # first call compiles, second is run time only
        t = time.perf_counter()
        sol = tj.simulate(model, solver, 0.0, periods * T, dt, saveat=tj.SaveAt(steps=5))
        jax.block_until_ready(sol.q)
        times.append(time.perf_counter() - t)
    E = np.asarray(tj.energies(model, sol)["total"])
    ts = np.asarray(sol.ts)
    return dict(
        policy=policy, dt=dt, ts=ts, E=E,
        first=np.abs(E[ts < T]).max(), last=np.abs(E[ts > (periods - 1) * T]).max(),
        switches=int(np.sum(sol.repartitioned)),
        outer=float(np.mean(sol.outer_iterations)), inner=float(np.mean(sol.inner_iterations)),
        compile=times[0] - times[1], run=times[1],
    )  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=10)
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    rows = [run(p, dt, args.periods) for p in ("every_step", "on_ill_conditioning")
            for dt in (1e-3, 5e-4)]  # fmt: skip
    print("| policy | dt (s) | max abs(E-E0), 1st period (J) | last period (J) | switches | "
          "outer/step | inner/step | compile (s) | run (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['policy']} | {r['dt']:.0e} | {r['first']:.2e} | {r['last']:.2e} | "
              f"{r['switches']} | {r['outer']:.2f} | {r['inner']:.2f} | {r['compile']:.1f} | "
              f"{r['run']:.2f} |")  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 4))
    for r in rows:
        ax.plot(r["ts"], r["E"], label=f"{r['policy']}, dt={r['dt']:.0e}", lw=1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("E(t) − E(0) (J)")
    ax.set_title("Rigid pendulum, trapezoidal Newmark: energy error by re-partitioning policy")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "partitioning.png", dpi=120)
    print(f"plot: {out / 'partitioning.png'}")


if __name__ == "__main__":
    main()
