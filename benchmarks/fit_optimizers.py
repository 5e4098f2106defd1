"""`tj.fit` with each optimizer on the identification of notebook 04: E and the damping time
of the 3-element planar cable pendulum from noisy tip positions (0.5 s, dt 1.25e-4, a sample
every 20 steps, σ = 10 µm), both started 50 % off.

Optimizers: `None` (L-BFGS on the reverse-mode gradient, the default) and optimistix's
`LevenbergMarquardt` and `GaussNewton` (forward-mode Jacobian of the residual). Reports
accepted iterations, simulations run (with derivatives), compile and run time, and each
parameter's relative error.

    python benchmarks/fit_optimizers.py [--out benchmarks/results] [--max-iterations 50]

Prints the table (markdown) and writes fit_optimizers.json and fit_optimizers.png under --out.
"""

import argparse
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import jax  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

import tlismni_jax as tj  # noqa: E402

jax.config.update("jax_enable_x64", True)

T1, DT, EVERY, SIGMA = 0.5, 1.25e-4, 20, 1e-5
FIXED = dict(element="planar_cable", n_elements=3)
TRUTH = {"young": 2e7, "damping": 3e-4}
START = {"young": 3e7, "damping": 1.5e-4}


def tip(model, sol):
    return tj.beam_position(model, sol, xi=1.0)


def data():
    model = tj.scenes.flexible_pendulum(**FIXED, **TRUTH)
    sol = tj.simulate(model, tj.TLISMNI(), 0.0, T1, DT, saveat=tj.SaveAt(steps=EVERY))
    clean = np.asarray(tip(model, sol))
    return np.asarray(sol.ts), clean + SIGMA * np.random.default_rng(0).standard_normal(clean.shape)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--max-iterations", type=int, default=50)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    ts, y = data()
    optimizers = {
        "L-BFGS (default)": None,
        "LevenbergMarquardt": optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8),
        "GaussNewton": optx.GaussNewton(rtol=1e-8, atol=1e-8),
    }
    rows = []
    for name, opt in optimizers.items():
        tic = time.perf_counter()
        res = tj.fit(tj.scenes.flexible_pendulum, dict(START), (ts, y), tip, dt=DT,
                     fixed=FIXED, max_iterations=args.max_iterations, optimizer=opt)  # fmt: skip
        wall = time.perf_counter() - tic
        errors = {k: abs(res.params[k] / TRUTH[k] - 1) for k in TRUTH}
        rows.append(dict(optimizer=name, iterations=res.iterations, evaluations=res.evaluations,
                         converged=res.converged, message=res.message, loss=res.loss,
                         compile_s=res.compile_time, run_s=res.run_time, wall_s=wall,
                         errors=errors, history={k: v.tolist() for k, v in res.history.items()},
                         losses=res.losses.tolist()))  # fmt: skip

    print(f"fit of E and the damping time, {FIXED['n_elements']}-element planar cable, "
          f"{len(ts)} samples, jax {jax.__version__}\n")  # fmt: skip
    print("| optimizer | iterations | simulations | converged | loss | compile s | run s "
          "| err E | err damping |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['optimizer']} | {r['iterations']} | {r['evaluations']} | {r['converged']} "
              f"| {r['loss']:.3e} | {r['compile_s']:.1f} | {r['run_s']:.1f} "
              f"| {r['errors']['young']:.1e} | {r['errors']['damping']:.1e} |")
    (out / "fit_optimizers.json").write_text(json.dumps(rows, indent=1))

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for r in rows:
        for ax, k in zip(axes, TRUTH):
            err = np.abs(np.asarray(r["history"][k]) / TRUTH[k] - 1)
            ax.semilogy(np.arange(len(err)), err, "o-", ms=3, label=r["optimizer"])
            ax.set(xlabel="iteration", ylabel=f"|{k}/truth − 1|", title=k)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "fit_optimizers.png", dpi=120)


if __name__ == "__main__":
    main()
