"""d(loss)/dE on the planar cable pendulum: TLISMNI's `jax.grad` against diffrax's adjoints.

    python benchmarks/gradients_diffrax.py [--quick] [--elements 2] [--t1 0.1] [--repeat 3]

Scene: `flexible_pendulum(element="planar_cable")`, released horizontal, E0 = 2e7. Loss: the
mean squared tip position error over the tip trajectory sampled every 0.01 s,
L(E) = mean_k ‖tip(t_k; E) − tip_data(t_k)‖², against data from a 10% stiffer cable (E = 2.2e7,
solved by the reference solver). Gradients dL/dE at E0 by

- TLISMNI (default tolerances, trapezoidal Newmark): `jax.grad` through `simulate` for dt in
  5e-4 … 6.25e-5 — the derivative of the discrete solution, O(dt²) from the ODE's;
- the diffrax baseline (`tj.ODE`, the ODE of the independent coordinates), Tsit5
  with rtol = atol in 1e-6 … 1e-10, differentiated by `RecursiveCheckpointAdjoint`
  (through the solver's steps) and by `BacksolveAdjoint` (the continuous adjoint ODE);
- reference: Dopri8 + RecursiveCheckpointAdjoint at rtol = atol = 1e-12 (`--quick`: Tsit5 at
  1e-12, reusing the compiled Tsit5 program). The Richardson extrapolation of the two finest
  TLISMNI gradients, (4 g_dt/2 − g_dt)/3, is reported as an independent check of it.

Timing: compile = `jax.jit(f).lower(...).compile()`; run = best of `--repeat` calls after it,
each ending in `jax.block_until_ready`; forward = one simulation computing the loss alone.
For diffrax, rtol is an argument of the compiled program: one compilation per (solver,
adjoint) serves every tolerance. Wall-clock times on this machine's CPU backend.

Prints the table as it goes and writes gradients_diffrax.{json,png} to --out
(default benchmarks/results/). Run by hand; not part of the test suite.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import tlismni_jax as tj

DTS = (5e-4, 2.5e-4, 1.25e-4, 6.25e-5)
RTOLS = (1e-6, 1e-8, 1e-10)
E0, E_DATA = 2e7, 2.2e7
SAMPLE = 0.01  # tip sampling interval [s]


class Problem:
    """The scene, the sample times and the loss, for either simulator."""

    def __init__(self, n_elements, t1):
        self.n_elements, self.t1 = n_elements, t1
        self.ts = SAMPLE * np.arange(1, round(t1 / SAMPLE) + 1)

    def model(self, young):
        return tj.scenes.flexible_pendulum(n_elements=self.n_elements, element="planar_cable",
                                           young=young)  # fmt: skip

    def tlismni(self, dt):
        """(E, data) ↦ loss through `simulate` at step dt."""
        every = round(SAMPLE / dt)
        assert abs(every * dt - SAMPLE) < 1e-12, "dt must divide the sampling interval"

        def f(young, data):
            model = self.model(young)
            sol = tj.simulate(model, None, 0.0, self.t1, dt, saveat=tj.SaveAt(t0=False,
                                                                             steps=every))
            tip = tj.beam_position(model, sol, 1.0)
            return jnp.mean(jnp.sum((tip - data) ** 2, -1))

        return f

    def diffrax(self, solver, adjoint):
        """(E, data, rtol) ↦ (loss, steps, tip trajectory) through `tj.ODE(solver)`; steps:
        accepted + rejected."""

        def f(young, data, rtol):
            model = self.model(young)
            sol = tj.simulate(
                model, tj.ODE(solver), 0.0, self.t1, None, adjoint=adjoint,
                saveat=tj.SaveAt(t0=False, t1=False, ts=self.ts),
                stepsize_controller=diffrax.PIDController(rtol=rtol, atol=rtol),
            )  # fmt: skip
            tip = tj.beam_position(model, sol, 1.0)
            steps = sol.stats["num_steps"] + sol.stats["num_rejected_steps"]
            return jnp.mean(jnp.sum((tip - data) ** 2, -1)), steps, tip

        return f


def grad_of(f):
    """The gradient of f's loss (its first output, if several) with respect to E."""
    return jax.grad(lambda *a: (lambda out: out[0] if isinstance(out, tuple) else out)(f(*a)))


def compiled(fn, *args):
    tic = time.perf_counter()
    c = jax.jit(fn).lower(*args).compile()
    return c, time.perf_counter() - tic


def best_time(c, args, repeat):
    out, times = None, []
    for _ in range(repeat):
        tic = time.perf_counter()
        out = jax.block_until_ready(c(*args))
        times.append(time.perf_counter() - tic)
    return out, min(times)


HEADER = (f"{'method':<39} {'setting':<22} {'dL/dE':>20} {'rel. error':>10} {'steps':>6} "
          f"{'compile s':>9} {'grad s':>8} {'fwd s':>8}")  # fmt: skip


def show(r):
    err = "—" if r["rel_error"] is None else f"{r['rel_error']:.2e}"
    comp = "(shared)" if r.get("compile_shared") else f"{r['compile_s']:.1f}"
    fwd = "—" if r["forward_s"] is None else f"{r['forward_s']:.4f}"
    grad = "—" if r["grad_s"] is None else f"{r['grad_s']:.4f}"
    print(f"{r['method']:<39} {r['setting']:<22} {r['gradient']:>20.12e} {err:>10} "
          f"{r['steps']!s:>6} {comp:>9} {grad:>8} {fwd:>8}", flush=True)  # fmt: skip


def diffrax_programs(problem, solver, adjoint, data, forward=True):
    """The compiled gradient and (optionally) forward programs of one (solver, adjoint), and
    their compile times; rtol is an argument, so they serve every tolerance."""
    f = problem.diffrax(solver, adjoint)
    args = (jnp.asarray(E0), data, jnp.asarray(1e-8))
    return (*compiled(grad_of(f), *args), *(compiled(f, *args) if forward else (None, None)))


def diffrax_rows(name, programs, rtols, data, repeat, shared=False):
    g_c, g_compile, f_c, f_compile = programs
    rows = []
    for i, rtol in enumerate(rtols):
        args = (jnp.asarray(E0), data, jnp.asarray(rtol))
        g, g_s = best_time(g_c, args, repeat)
        (_, steps, _), f_s = best_time(f_c, args, repeat) if f_c else ((0, -1, 0), None)
        rows.append(dict(method=name, setting=f"rtol=atol={rtol:g}", rtol=rtol,
                         gradient=float(g), steps=int(steps), compile_s=g_compile,
                         forward_compile_s=f_compile, compile_shared=shared or i > 0,
                         grad_s=g_s, forward_s=f_s, rel_error=None))  # fmt: skip
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="t1 = 0.05 s, dt in {5e-4, 2.5e-4}, rtol in {1e-6, 1e-8}, Tsit5 "
                        "reference, one timing call")  # fmt: skip
    p.add_argument("--elements", type=int, default=2, help="cable elements (2 or 3)")
    p.add_argument("--t1", type=float, default=None, help="simulated time [s] (default 0.1)")
    p.add_argument("--repeat", type=int, default=None, help="timing calls (default 3)")
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    args = p.parse_args(argv)
    t1 = args.t1 or (0.05 if args.quick else 0.1)
    repeat = args.repeat or (1 if args.quick else 3)
    dts = DTS[:2] if args.quick else DTS
    rtols = RTOLS[:2] if args.quick else RTOLS
    if args.elements >= 3:  # the outer loop's fixed point needs dt <= 2.5e-4 (3 elements)
        dts = tuple(dt for dt in DTS if dt <= 2.5e-4)[: len(dts)]
    problem = Problem(args.elements, t1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"planar cable pendulum, {args.elements} elements, t1 = {t1} s, loss = mean squared "
          f"tip error vs E = {E_DATA:g} data at {len(problem.ts)} times", flush=True)

    # Reference solver: the data and the reference gradient.
    rca, bs = diffrax.RecursiveCheckpointAdjoint(), diffrax.BacksolveAdjoint()
    ref_solver = diffrax.Tsit5() if args.quick else diffrax.Dopri8()
    ref_name = f"{type(ref_solver).__name__} + RecursiveCheckpoint"
    no_data = jnp.zeros((len(problem.ts), 2))
    ref_programs = diffrax_programs(problem, ref_solver, rca, no_data)
    data = ref_programs[2](jnp.asarray(E_DATA), no_data, jnp.asarray(1e-12))[2]
    ref = diffrax_rows(f"reference: {ref_name}", ref_programs, (1e-12,), data, repeat)[0]
    g_ref = ref["gradient"]
    print(HEADER, flush=True)
    show(ref)
    rows = [ref]

    def add(r):
        r["rel_error"] = abs(r["gradient"] / g_ref - 1)
        rows.append(r)
        show(r)

    # TLISMNI: one compilation per dt (the number of steps is static).
    E = jnp.asarray(E0)
    for dt in dts:
        f = problem.tlismni(dt)
        g_c, g_compile = compiled(grad_of(f), E, data)
        f_c, f_compile = compiled(f, E, data)
        g, g_s = best_time(g_c, (E, data), repeat)
        _, f_s = best_time(f_c, (E, data), repeat)
        add(dict(method="TLISMNI jax.grad", setting=f"dt={dt:g}", dt=dt, gradient=float(g),
                 steps=round(t1 / dt), compile_s=g_compile, forward_compile_s=f_compile,
                 grad_s=g_s, forward_s=f_s))  # fmt: skip

    # diffrax Tsit5 with both adjoints (--quick: the reference's programs). The forward solve
    # does not depend on the adjoint: timed once.
    programs = ref_programs if args.quick else diffrax_programs(problem, diffrax.Tsit5(), rca,
                                                                data)  # fmt: skip
    name = "diffrax Tsit5 + RecursiveCheckpoint"
    for r in diffrax_rows(name, programs, rtols, data, repeat, shared=args.quick):
        add(r)
    programs = diffrax_programs(problem, diffrax.Tsit5(), bs, data, forward=False)
    for r in diffrax_rows("diffrax Tsit5 + Backsolve", programs, rtols, data, repeat):
        r["steps"] = next(s["steps"] for s in rows if s["method"] == name and
                          s["rtol"] == r["rtol"])  # fmt: skip
        add(r)

    # Richardson extrapolation of TLISMNI's two finest gradients (second order).
    (g1, d1), (g2, d2) = [(r["gradient"], r["dt"]) for r in rows if "dt" in r][-2:]
    add(dict(method="TLISMNI Richardson (4g(h/2)-g(h))/3", setting=f"dt={d1:g},{d2:g}",
             gradient=(4 * g2 - g1) / 3, steps=None, compile_s=0.0, compile_shared=True,
             grad_s=None, forward_s=None))  # fmt: skip

    env = (f"jax {jax.__version__}, diffrax {diffrax.__version__}, backend "
           f"{jax.default_backend()}, {os.cpu_count()} CPU cores, "
           f"{platform.processor() or platform.machine()}")  # fmt: skip
    print(f"\n{env}. 'steps': TLISMNI steps / diffrax accepted+rejected steps of the forward "
          "solve; compile s: gradient program ((shared): compiled once per solver and "
          "adjoint).", flush=True)  # fmt: skip
    meta = dict(scene=f"flexible_pendulum(n_elements={args.elements}, "
                      "element='planar_cable')", t1=t1, E0=E0, E_data=E_DATA,
                sample_times=problem.ts.tolist(), reference=f"diffrax {ref_name}, rtol=atol=1e-12",
                quick=args.quick, repeat=repeat, env=env)  # fmt: skip
    (out / "gradients_diffrax.json").write_text(json.dumps(dict(meta=meta, rows=rows),
                                                           indent=1) + "\n")  # fmt: skip
    plot(rows, meta, out / "gradients_diffrax.png")
    print(f"wrote {out / 'gradients_diffrax.json'} and {out / 'gradients_diffrax.png'}")


def plot(rows, meta, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    tl = [r for r in rows if r["method"] == "TLISMNI jax.grad"]
    h = np.array([r["dt"] for r in tl])
    e = np.array([r["rel_error"] for r in tl])
    axes[0].loglog(h, e, "o-", color="C0", label="TLISMNI jax.grad")
    axes[0].loglog(h, e[-1] * (h / h[-1]) ** 2, "k:", label="∝ dt²")
    axes[0].set(xlabel="dt [s]", ylabel="relative error of dL/dE", title="TLISMNI")
    styles = {"diffrax Tsit5 + RecursiveCheckpoint": ("C1", "s-"),
              "diffrax Tsit5 + Backsolve": ("C2", "^--")}  # fmt: skip
    for name, (color, fmt) in styles.items():
        sel = [r for r in rows if r["method"] == name]
        axes[1].loglog([r["rtol"] for r in sel], [max(r["rel_error"], 1e-16) for r in sel],
                       fmt, color=color, label=name)  # fmt: skip
        axes[2].loglog([r["grad_s"] for r in sel], [max(r["rel_error"], 1e-16) for r in sel],
                       fmt, color=color, label=name)  # fmt: skip
    axes[1].set(xlabel="rtol = atol", ylabel="relative error of dL/dE", title="diffrax")
    axes[2].loglog([r["grad_s"] for r in tl], e, "o-", color="C0", label="TLISMNI jax.grad")
    axes[2].set(xlabel="gradient run time [s] (after compilation)",
                ylabel="relative error of dL/dE", title="work–precision")  # fmt: skip
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"dL/dE, {meta['scene']}, t1 = {meta['t1']} s; reference: "
                 f"{meta['reference']}", fontsize=10)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
