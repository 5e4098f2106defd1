"""Section 5, item 5: does the Newmark prediction of the dependent coordinates speed up the
inner loop?

The paper: "[eqs. 6 and 7] can also be applied to predict the dependent coordinates before the
start of the iterations of the inner loop. These predicted coordinates can be used as initial
guess for the Newton-Raphson iterations [...]. Such a procedure can significantly speed up the
convergence." `TLISMNI(predict_dependent=True)` starts the first inner loop of each step from
that prediction; `predict_dependent=False` starts it from the dependent coordinates at t_n.
Later outer iterations of the step start from the latest dependent coordinates either way.

Scene: the rigid pendulum of section 6 (3-D bar on a spherical joint, released from the
horizontal), 2 s, dt in {4e-3, 2e-3, 1e-3, 5e-4}, trapezoidal Newmark and HHT(alpha=-0.1).

Per configuration: mean inner Newton iterations per step and per outer iteration, mean outer
iterations per step, compile time, run time and run time per step. Timing: each solver is first
warmed up by a one-step run (which compiles the consistent-initialization program it shares
across step sizes); then for each dt, compile = (first call) - (second call) and run = second
call (with --repeat N, the fastest of N calls after the first), each ending in
`jax.block_until_ready`. Times are wall-clock on this machine's CPU backend.

    python benchmarks/predictor.py [--out benchmarks/results/] [--t1 2.0] [--repeat 1]

Writes predictor.md (the table), predictor.json (all numbers) and predictor.png (plot) to --out.
Run by hand; not part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import tlismni_jax as tj  # noqa: E402

DTS = (4e-3, 2e-3, 1e-3, 5e-4)
INTEGRATORS = {"Newmark": lambda: tj.Newmark(), "HHT(-0.1)": lambda: tj.HHT(alpha=-0.1)}


def _timed(fn):
    tic = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - tic


def run_config(model, integrator_name, predict, dt, t1, repeat):
    solver = tj.TLISMNI(integrator=INTEGRATORS[integrator_name](), predict_dependent=predict)
    call = lambda: tj.simulate(model, solver, 0.0, t1, dt, throw=False)  # noqa: E731
    sol, first = _timed(call)
    run = min(_timed(call)[1] for _ in range(max(1, repeat)))
    outer = np.asarray(sol.outer_iterations)
    inner = np.asarray(sol.inner_iterations)
    E = tj.energies(model, sol)["total"]
    return dict(
        integrator=integrator_name,
        predict_dependent=predict,
        dt=dt,
        steps=int(outer.size),
        result=str(tj.RESULTS[sol.result]) if sol.result != tj.RESULTS.successful else "ok",
        inner_per_step=float(inner.mean()),
        inner_per_outer=float(inner.sum() / outer.sum()),
        outer_per_step=float(outer.mean()),
        max_inner_per_step=int(inner.max()),
        max_outer_per_step=int(outer.max()),
        repartitions=int(np.asarray(sol.repartitioned).sum()),
        compile_s=first - run,
        run_s=run,
        run_per_step_us=1e6 * run / outer.size,
        energy_error_J=float(np.max(np.abs(np.asarray(E - E[0])))),
        q_final=np.asarray(sol.q[-1]).tolist(),
    )


def markdown_table(rows):
    head = ("| integrator | dt [s] | predict q_d | inner / step | inner / outer | outer / step "
            "| max inner / step | compile [s] | run [s] | run / step [µs] | result |")  # fmt: skip
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(
            f"| {r['integrator']} | {r['dt']:.0e} | {'yes' if r['predict_dependent'] else 'no'} "
            f"| {r['inner_per_step']:.3f} | {r['inner_per_outer']:.3f} | {r['outer_per_step']:.3f} "
            f"| {r['max_inner_per_step']} | {r['compile_s']:.2f} | {r['run_s']:.3f} "
            f"| {r['run_per_step_us']:.1f} | {r['result']} |"
        )
    return "\n".join(lines)


def plot(rows, path):
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    panels = [("inner_per_step", "inner iterations per step"),
              ("inner_per_outer", "inner iterations per outer iteration"),
              ("run_per_step_us", "run time per step [µs]")]  # fmt: skip
    styles = {"Newmark": "C0", "HHT(-0.1)": "C1"}
    for ax, (key, label) in zip(axes, panels):
        for name, color in styles.items():
            for predict, ls, marker in ((True, "-", "o"), (False, "--", "s")):
                sel = [
                    r for r in rows if r["integrator"] == name and r["predict_dependent"] == predict
                ]
                sel.sort(key=lambda r: r["dt"])
                ax.plot(
                    [r["dt"] for r in sel],
                    [r[key] for r in sel],
                    ls=ls,
                    marker=marker,
                    color=color,
                    label=f"{name}, {'predicted' if predict else 'latest'} q_d",
                )
        ax.set_xscale("log")
        dts = sorted({r["dt"] for r in rows})
        ax.set_xticks(dts, [f"{dt:g}" for dt in dts])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set(xlabel="dt [s]", ylabel=label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Rigid pendulum, 2 s: inner-loop start from the Newmark prediction of q_d "
                 "(section 5, item 5) vs. from the latest q_d")  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"),
                   help="output folder (default: benchmarks/results/)")  # fmt: skip
    p.add_argument("--t1", type=float, default=2.0, help="simulated time [s] (default 2)")
    p.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="run time = fastest of this many calls after the first (default 1)",
    )
    p.add_argument("--dts", type=float, nargs="+", default=list(DTS))
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    model = tj.scenes.rigid_pendulum()
    rows = []
    for name in INTEGRATORS:
        for predict in (True, False):
            solver = tj.TLISMNI(integrator=INTEGRATORS[name](), predict_dependent=predict)
            _, warm = _timed(lambda: tj.simulate(model, solver, 0.0, args.dts[0], args.dts[0]))
            print(f"{name}, predict_dependent={predict}: warm-up (one step) {warm:.1f} s",
                  flush=True)  # fmt: skip
            for dt in args.dts:
                r = run_config(model, name, predict, dt, args.t1, args.repeat)
                rows.append(r)
                print(f"  dt={dt:.0e}: inner/step {r['inner_per_step']:.3f}, outer/step "
                      f"{r['outer_per_step']:.3f}, compile {r['compile_s']:.1f} s, run "
                      f"{r['run_s']:.3f} s ({r['result']})", flush=True)  # fmt: skip

    # Both starts must give the same solution (to the solver's tolerances).
    for name in INTEGRATORS:
        for dt in args.dts:
            a, b = (next(r for r in rows if r["integrator"] == name and r["dt"] == dt
                         and r["predict_dependent"] == pr) for pr in (True, False))  # fmt: skip
            diff = float(np.max(np.abs(np.subtract(a["q_final"], b["q_final"]))))
            a["final_q_difference"] = b["final_q_difference"] = diff

    order = {n: i for i, n in enumerate(INTEGRATORS)}
    rows.sort(key=lambda r: (order[r["integrator"]], -r["dt"], not r["predict_dependent"]))
    table = markdown_table(rows)
    env = (f"jax {jax.__version__}, backend {jax.default_backend()}, {os.cpu_count()} CPU cores, "
           f"{platform.processor() or platform.machine()}; t1 = {args.t1} s")  # fmt: skip
    diffs = max(r["final_q_difference"] for r in rows)
    text = (f"{table}\n\n{env}. Largest difference of the final q between the two starts: "
            f"{diffs:.1e}.\n")  # fmt: skip
    print()
    print(text)
    (out / "predictor.md").write_text(text)
    (out / "predictor.json").write_text(json.dumps({"env": env, "rows": rows}, indent=1))
    plot(rows, out / "predictor.png")
    print(f"wrote {out / 'predictor.md'}, predictor.json, predictor.png")


if __name__ == "__main__":
    main()
