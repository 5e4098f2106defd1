"""The `tlismni` command line.

    tlismni paper --out DIR [--dt 1e-3] [--t1 2.0]
        Run the paper's examples (section 6) that exist so far, write their figures and a
        `results.json`, and print a summary table.
    tlismni simulate SCENE --out FILE.npz [--t0 0] [--t1 1] [--dt 1e-3]
                   [--integrator newmark|hht] [--alpha -0.05] [--tol 1e-8] [--every 1]
        Run one of `tlismni_jax.scenes.SCENES` and save the trajectory as an npz file (numeric
        arrays and string arrays only: it loads with `np.load(..., allow_pickle=False)`).

`python -m tlismni_jax.cli` is the same command.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._analysis import zero_crossings

# ---- helpers shared by the subcommands ---------------------------------------------------------


def _positive_float(s):
    v = float(s)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0; got {s!r}")
    return v


def _finite_float(s):
    v = float(s)
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number; got {s!r}")
    return v


def _positive_int(s):
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1; got {s!r}")
    return v


def _timed_simulate(model, solver, t0, t1, dt, **kwargs):
    """Run `simulate` twice with identical arguments: the first call compiles, the second is
    pure run time. Returns (solution, compile_time_s, run_time_s)."""
    import jax

    import tlismni_jax as tj

    times, sol = [], None
    for _ in range(2):
        start = time.perf_counter()
        sol = tj.simulate(model, solver, t0, t1, dt, **kwargs)
        jax.block_until_ready(sol.q)
        times.append(time.perf_counter() - start)
    return sol, max(times[0] - times[1], 0.0), times[1]


def pendulum_period(ts, x, xd):
    """Period of a pendulum released from rest with its CG at x > 0 (x = 0 at the pivot): x
    crosses zero at T/4 and 3T/4, so T = 2 (t₂ − t₁). Returns (T or None when fewer than two
    crossings are seen, the crossing times)."""
    c = zero_crossings(ts, x, xd)
    return (2 * (c[1] - c[0]) if len(c) >= 2 else None), c


def _machine():
    import jax

    return {
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax_devices": [str(d) for d in jax.devices()],
        "jax_backend": jax.default_backend(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax_version": jax.__version__,
    }


def _jsonable(x):
    """Python scalars/lists for json; NaN and ±Inf become null (JSON has no NaN)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray) or hasattr(x, "__array__") and not isinstance(x, (str, bytes)):
        a = np.asarray(x)
        return _jsonable(a.item() if a.ndim == 0 else a.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


# ---- `tlismni paper` ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PaperConfig:
    out: Path
    dt: float = 1e-3
    t1: float = 2.0
    t0: float = 0.0


def _methods():
    """The integrators every example is run with: (key, label, integrator)."""
    import tlismni_jax as tj

    return [
        ("newmark", "Newmark trapezoidal (γ=1/2, β=1/4)", tj.Newmark()),
        ("hht_alpha_-0.1", "HHT α=−0.1", tj.HHT(alpha=-0.1)),
    ]


def _reference_pendulum(ts, length, height, g):
    """The bar's plane swing from the horizontal as a 1-DOF ODE, I_O θ̈ = m g d cos θ (θ below
    the horizontal, d = L/2), integrated by scipy to 1e-12: the reference CG height
    z = −d sin θ at `ts`."""
    import scipy.integrate

    d = length / 2
    w2 = g * d / ((length**2 + height**2) / 12 + d**2)
    ts = np.asarray(ts, dtype=float)
    r = scipy.integrate.solve_ivp(
        lambda t, y: [y[1], w2 * np.cos(y[0])],
        (ts[0], ts[-1]), [0.0, 0.0], t_eval=ts, rtol=1e-12, atol=1e-14, method="DOP853",
    )  # fmt: skip
    return -d * np.sin(r.y[0])


def example_rigid_pendulum(cfg: PaperConfig) -> dict:
    """Section 6, first example (Figs. 2–3): the rigid bar on a spherical joint, released from
    the horizontal, with both integrators. Writes fig2_cg_vertical.png and
    fig3_energy_balance.png; returns this example's section of results.json."""
    import tlismni_jax as tj

    params = dict(length=0.4, width=0.02, height=0.02, density=7800.0, g=9.81)
    model = tj.scenes.rigid_pendulum(**params)
    T_exact = float(tj.scenes.rigid_pendulum_period(params["length"], params["height"],
                                                    params["g"]))  # fmt: skip
    mass = float(np.sum(np.asarray(model.bodies.mass)))
    mgl2 = mass * params["g"] * params["length"] / 2  # the potential energy released at the bottom
    names = model.coordinate_names()
    ix, iz = names.index("bar.x"), names.index("bar.z")

    methods, curves = {}, {}
    for key, label, integrator in _methods():
        m = {"label": label, "integrator": repr(integrator)}
        methods[key] = m
        try:
            sol, t_compile, t_run = _timed_simulate(
                model, tj.TLISMNI(integrator=integrator), cfg.t0, cfg.t1, cfg.dt,
                saveat=tj.SaveAt(every=1),
            )  # fmt: skip
            sol_np = tj.simulate(model, tj.TLISMNI(integrator=integrator, predict_dependent=False),
                                 cfg.t0, cfg.t1, cfg.dt)  # fmt: skip
        except tj.SimulationError as e:
            m["error"] = str(e)
            continue
        ts, q, qd = np.asarray(sol.ts), np.asarray(sol.q), np.asarray(sol.qd)
        period, crossings = pendulum_period(ts, q[:, ix], qd[:, ix])
        E = {k: np.asarray(v) for k, v in tj.energies(model, sol).items()}
        R = {k: np.asarray(v) for k, v in tj.constraint_residuals(model, sol).items()}
        dE = np.max(np.abs(E["total"] - E["total"][0]))
        z_ref = _reference_pendulum(ts, params["length"], params["height"], params["g"])
        m.update(
            period_s=period,
            period_exact_s=T_exact,
            period_rel_error=None if period is None else (period - T_exact) / T_exact,
            x_zero_crossings_s=crossings[:2].tolist(),
            energy_error_max_J=dE,
            energy_error_rel_mgL2=dE / mgl2,
            energy_final_minus_initial_J=E["total"][-1] - E["total"][0],
            constraint_residual_max={k: np.max(v) for k, v in R.items()},
            cg_z_max_deviation_from_reference_m=np.max(np.abs(q[:, iz] - z_ref)),
            outer_iterations_mean=np.mean(np.asarray(sol.outer_iterations)),
            inner_iterations_mean=np.mean(np.asarray(sol.inner_iterations)),
            inner_iterations_mean_without_predictor=np.mean(np.asarray(sol_np.inner_iterations)),
            outer_iterations_mean_without_predictor=np.mean(np.asarray(sol_np.outer_iterations)),
            repartitions=int(np.sum(np.asarray(sol.repartitioned))),
            n_steps=sol.n_steps,
            compile_time_s=t_compile,
            run_time_s=t_run,
        )
        curves[key] = dict(label=label, ts=ts, z=q[:, iz], z_ref=z_ref, E=E)

    figures = _rigid_pendulum_figures(cfg, curves, mgl2) if curves else []
    return {
        "description": "Rigid pendulum (section 6, Figs. 2-3): 0.4 x 0.02 x 0.02 m steel bar "
        "(7800 kg/m^3) on a spherical joint, released from the horizontal under gravity.",
        "parameters": {**params, "mass_kg": mass, "m_g_L_over_2_J": mgl2},
        "t0": cfg.t0,
        "t1": cfg.t1,
        "dt": cfg.dt,
        "period_exact_s": T_exact,
        "period_method": "T = 2 (t2 - t1) from the first two zero crossings of the CG x "
        "coordinate q[:, 0] (at T/4 and 3T/4), located by cubic Hermite interpolation of (q, qd)",
        "reference": "CG height from the plane 1-DOF ODE I_O th'' = m g (L/2) cos th, "
        "scipy DOP853 at rtol 1e-12",
        "figures": figures,
        "methods": methods,
    }


def _rigid_pendulum_figures(cfg: PaperConfig, curves: dict, mgl2: float):
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    styles = ["-", "--", ":", "-."]
    files = []

    # Fig. 2: CG vertical position.
    fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(7, 6), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 1.4]})  # fmt: skip
    first = next(iter(curves.values()))
    ax.plot(first["ts"], first["z_ref"], color="0.6", lw=4, alpha=0.5,
            label="reference (plane 1-DOF ODE)")  # fmt: skip
    for (key, c), ls in zip(curves.items(), styles):
        ax.plot(c["ts"], c["z"], ls, lw=1.3, label=f"TLISMNI, {c['label']}")
        ax_err.plot(c["ts"], 1e3 * (c["z"] - c["z_ref"]), ls, lw=1.0, label=c["label"])
    ax.set_ylabel("CG vertical position z (m)")
    ax.set_title(f"Fig. 2 — rigid pendulum, CG vertical position (h = {cfg.dt:g} s)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    ax_err.set_xlabel("time t (s)")
    ax_err.set_ylabel("z − z_ref (mm)")
    ax_err.grid(alpha=0.3)
    ax_err.legend(loc="best", fontsize=7)
    fig.tight_layout()
    path = cfg.out / "fig2_cg_vertical.png"
    fig.savefig(path, dpi=130)
    plt.close(fig)
    files.append(path.name)

    # Fig. 3: energy balance.
    fig, (ax, ax_err) = plt.subplots(2, 1, figsize=(7, 6.5), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 1.6]})  # fmt: skip
    from matplotlib.lines import Line2D

    colors = {"kinetic": "tab:red", "potential": "tab:blue", "total": "k"}
    for (key, c), ls in zip(curves.items(), styles):
        for kind, color in colors.items():
            ax.plot(c["ts"], c["E"][kind], ls, color=color, lw=1.3)
        ax_err.plot(c["ts"], c["E"]["total"] - c["E"]["total"][0], ls, color="k", lw=1.0,
                    label=c["label"])  # fmt: skip
    ax.set_ylabel("energy (J)")
    ax.set_title(f"Fig. 3 — rigid pendulum, energy balance (h = {cfg.dt:g} s, "
                 f"m g L/2 = {mgl2:.4g} J)")  # fmt: skip
    ax.grid(alpha=0.3)
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi + 0.2 * (hi - lo))  # room for the legends above the curves
    kinds = [Line2D([], [], color=col, lw=1.3, label=k) for k, col in colors.items()]
    meths = [Line2D([], [], color="0.3", ls=ls, lw=1.3, label=c["label"])
             for c, ls in zip(curves.values(), styles)]  # fmt: skip
    ax.add_artist(ax.legend(handles=kinds, loc="upper left", fontsize=8, ncol=3))
    ax.legend(handles=meths, loc="upper right", fontsize=8)
    ax_err.set_xlabel("time t (s)")
    ax_err.set_ylabel("total − initial (J)")
    ax_err.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    ax_err.grid(alpha=0.3)
    lo, hi = ax_err.get_ylim()
    ax_err.set_ylim(lo - 0.4 * (hi - lo), hi)
    ax_err.legend(loc="lower center", fontsize=7, ncol=2)
    fig.tight_layout()
    path = cfg.out / "fig3_energy_balance.png"
    fig.savefig(path, dpi=130)
    plt.close(fig)
    files.append(path.name)
    return files


#: The paper's examples, in order; each takes a `PaperConfig` and returns its results section.
EXAMPLES = [
    ("rigid_pendulum", example_rigid_pendulum),
]


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def _print_summary(results, file=None):
    file = sys.stdout if file is None else file
    cols = [
        ("method", 34, lambda m: m.get("label", "")),
        ("T err", 10, lambda m: _fmt(m.get("period_rel_error"), ".2e")),
        ("max|dE| J", 10, lambda m: _fmt(m.get("energy_error_max_J"), ".2e")),
        ("/mgL/2", 9, lambda m: _fmt(m.get("energy_error_rel_mgL2"), ".1e")),
        ("res pos", 9, lambda m: _fmt(m.get("constraint_residual_max", {}).get("position"),
                                      ".1e")),  # fmt: skip
        ("res vel", 9, lambda m: _fmt(m.get("constraint_residual_max", {}).get("velocity"),
                                      ".1e")),  # fmt: skip
        ("res acc", 9, lambda m: _fmt(m.get("constraint_residual_max", {}).get("acceleration"),
                                      ".1e")),  # fmt: skip
        ("outer", 6, lambda m: _fmt(m.get("outer_iterations_mean"), ".2f")),
        ("inner", 6, lambda m: _fmt(m.get("inner_iterations_mean"), ".2f")),
        ("inner*", 6, lambda m: _fmt(m.get("inner_iterations_mean_without_predictor"), ".2f")),
        ("steps", 6, lambda m: _fmt(m.get("n_steps"), "d")),
        ("compile", 8, lambda m: _fmt(m.get("compile_time_s"), ".2f")),
        ("run s", 7, lambda m: _fmt(m.get("run_time_s"), ".3f")),
    ]
    header = " ".join(f"{name:>{w}}" if i else f"{name:<{w}}" for i, (name, w, _) in
                      enumerate(cols))  # fmt: skip
    for name, sec in results["examples"].items():
        line = f"== {name}"
        if sec.get("period_exact_s") is not None:
            line += f"  (exact period {sec['period_exact_s']:.6f} s"
            line += f", t = {sec['t0']:g}..{sec['t1']:g} s, h = {sec['dt']:g} s)"
        print(line, file=file)
        print(header, file=file)
        for m in sec.get("methods", {}).values():
            if "error" in m:
                print(f"{m['label']:<34} FAILED: {m['error']}", file=file)
                continue
            print(" ".join(f"{f(m):>{w}}" if i else f"{f(m):<{w}.{w}}" for i, (_, w, f) in
                           enumerate(cols)), file=file)  # fmt: skip
        if sec.get("figures"):
            print("figures: " + ", ".join(sec["figures"]), file=file)
    print("T err: (T_sim − T_exact)/T_exact; dE: total energy − initial; res: max constraint "
          "residual (inf-norm); outer/inner: mean iterations per step; inner*: inner without the "
          "dependent-coordinate predictor; compile/run in s.", file=file)  # fmt: skip


def cmd_paper(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = PaperConfig(out=out, dt=args.dt, t1=args.t1)
    start = time.perf_counter()
    results = {
        "machine": _machine(),
        "settings": {"t0": cfg.t0, "t1": cfg.t1, "dt": cfg.dt},
        "examples": {},
    }
    for name, fn in EXAMPLES:
        results["examples"][name] = fn(cfg)
    results["wall_time_s"] = time.perf_counter() - start
    results = _jsonable(results)
    text = json.dumps(results, indent=2, allow_nan=False, ensure_ascii=False)
    (out / "results.json").write_text(text + "\n", encoding="utf-8")
    _print_summary(results)
    print(f"wrote {out / 'results.json'} ({results['wall_time_s']:.1f} s)")
    failed = any("error" in m for sec in results["examples"].values()
                 for m in sec.get("methods", {}).values())  # fmt: skip
    return 1 if failed else 0


# ---- `tlismni simulate` ------------------------------------------------------------------------


def cmd_simulate(args, parser) -> int:
    import tlismni_jax as tj

    if args.t1 <= args.t0:
        parser.error(f"--t1 must be greater than --t0; got t0={args.t0}, t1={args.t1}")
    try:
        integrator = tj.Newmark() if args.integrator == "newmark" else tj.HHT(alpha=args.alpha)
        solver = tj.TLISMNI(integrator=integrator, rtol=args.tol, atol=args.tol)
    except ValueError as e:
        parser.error(str(e))
    model = tj.scenes.SCENES[args.scene]()
    try:
        saveat = tj.SaveAt(every=args.every)
        sol = tj.simulate(model, solver, args.t0, args.t1, args.dt, saveat=saveat, throw=True,
                          progress=True)  # fmt: skip
    except tj.SimulationError as e:
        print(f"tlismni simulate: simulation failed at step {e.step} (t = {e.t:.6g} s): "
              f"{e.reason}", file=sys.stderr)  # fmt: skip
        return 1
    except ValueError as e:
        parser.error(str(e))
    E = tj.energies(model, sol)
    R = tj.constraint_residuals(model, sol)
    arrays = {
        "ts": sol.ts,
        "q": sol.q,
        "qd": sol.qd,
        "qdd": sol.qdd,
        "lam": sol.lam,
        "outer_iterations": sol.outer_iterations,
        "inner_iterations": sol.inner_iterations,
        "repartitioned": sol.repartitioned,
        "kinetic": E["kinetic"],
        "potential": E["potential"],
        "strain": E["strain"],
        "total": E["total"],
        "residual_position": R["position"],
        "residual_velocity": R["velocity"],
        "residual_acceleration": R["acceleration"],
    }
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    arrays["coordinate_names"] = np.array(model.coordinate_names(), dtype=np.str_)
    arrays["constraint_names"] = np.array(model.constraint_names(), dtype=np.str_)
    out = Path(args.out)
    if out.suffix != ".npz":
        out = out.with_name(out.name + ".npz")  # what np.savez would do; report the real name
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, **arrays)
    dE = float(np.max(np.abs(arrays["total"] - arrays["total"][0])))
    res = max(float(np.max(arrays[f"residual_{k}"])) for k in
              ("position", "velocity", "acceleration"))  # fmt: skip
    print(f"{args.scene}: {sol.n_steps} steps, {len(arrays['ts'])} saved, "
          f"mean outer/inner iterations {arrays['outer_iterations'].mean():.2f}/"
          f"{arrays['inner_iterations'].mean():.2f}, max |dE| {dE:.3e} J, "
          f"max constraint residual {res:.2e}")  # fmt: skip
    print(f"wrote {out}")
    return 0


# ---- entry point -------------------------------------------------------------------------------


def _scene_names():
    from tlismni_jax import scenes

    return sorted(scenes.SCENES)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tlismni",
        description="TLISMNI multibody simulator (JAX): reproduce the paper's examples or run a "
        "scene.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser(
        "paper",
        help="run the paper's section-6 examples; write figures and results.json",
        description="Run the paper's section-6 examples that exist so far (rigid pendulum with "
        "Newmark trapezoidal and HHT α=−0.1), write fig2_cg_vertical.png, "
        "fig3_energy_balance.png and results.json to DIR, and print a summary.",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--dt", type=_positive_float, default=1e-3, help="time step (s), default 1e-3")
    p.add_argument("--t1", type=_positive_float, default=2.0, help="end time (s), default 2.0")

    names = _scene_names()
    p = sub.add_parser(
        "simulate",
        help="run a scene and save the trajectory (.npz)",
        description="Run a scene from tlismni_jax.scenes.SCENES and save ts, q, qd, qdd, lam, "
        "iteration counts, energies and constraint residuals to an npz file (no pickle).",
    )
    p.add_argument("scene", metavar="SCENE", choices=names,
                   help="scene name; one of: " + ", ".join(names))  # fmt: skip
    p.add_argument("--t0", type=_finite_float, default=0.0, help="start time (s), default 0")
    p.add_argument("--t1", type=_finite_float, default=1.0, help="end time (s), default 1")
    p.add_argument("--dt", type=_positive_float, default=1e-3, help="time step (s), default 1e-3")
    p.add_argument("--integrator", choices=["newmark", "hht"], default="newmark",
                   help="newmark (trapezoidal) or hht, default newmark")  # fmt: skip
    p.add_argument("--alpha", type=_finite_float, default=-0.05,
                   help="HHT α in [−1/3, 0] (with --integrator hht), default −0.05")  # fmt: skip
    p.add_argument("--tol", type=_positive_float, default=1e-8,
                   help="outer-loop tolerance (sets rtol and atol), default 1e-8")  # fmt: skip
    p.add_argument("--every", type=_positive_int, default=1,
                   help="save every N-th step, default 1")  # fmt: skip
    p.add_argument("--out", required=True, metavar="FILE.npz", help="output file")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "paper":
        code = cmd_paper(args)
    else:
        # the parser of the subcommand, for its error messages (usage line names the subcommand)
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        code = cmd_simulate(args, sub.choices["simulate"])
    if code:
        sys.exit(code)
    return code


if __name__ == "__main__":
    main()
