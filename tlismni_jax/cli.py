"""The `tlismni` command line.

    tlismni paper --out DIR [--dt 1e-3] [--t1 2.0] [--flex-dt 1e-4] [--flex-t1 1.0]
        Run the paper's examples (section 6) that exist so far — the rigid pendulum (--dt,
        --t1) and the flexible pendulum (--flex-dt, --flex-t1) — write their figures and a
        `results.json`, and print summary tables.
    tlismni simulate SCENE --out FILE.npz [--t0 0] [--t1 1] [--dt 1e-3]
                   [--integrator newmark|hht] [--alpha -0.05] [--tol 1e-8] [--every 1]
        Run one of `tlismni_jax.scenes.SCENES` and save the trajectory as an npz file (numeric
        arrays and string arrays only: it loads with `np.load(..., allow_pickle=False)`).
    tlismni simulate SCENE --out DIR --chunk-steps K [--resume] [the options above]
        The same run written to DIR chunk by chunk (`tlismni_jax.simulate_to_disk`: one npz
        per K steps and manifest.json); a run killed midway continues from its last chunk
        with --resume. Read it back with `tlismni_jax.load_results(DIR)`.
    tlismni fit --fit NAME=GUESS [--fit ...] --out DIR [--scene flexible_pendulum]
                [--fixed NAME=VALUE ...] [--dt 1.25e-4] [--observe tip|q]
                [--data FILE.npz | --truth NAME=VALUE ... [--noise 1e-5] [--seed 0]
                 [--t1 0.5] [--every 20]] [--max-iterations 50]
        Identify scene parameters (`tlismni_jax.fit`) from a measured trajectory (npz with
        arrays ts and y) or from synthetic noisy data; print a table, write `fit.json`,
        `fit_trajectory.png` and `fit_convergence.png`. Exit code 1 when it does not converge.

`python -m tlismni_jax.cli` is the same command.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ._analysis import zero_crossings

# ---- helpers shared by the subcommands ---------------------------------------------------------


def _float(s):
    try:
        return float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number (e.g. 1e-3); got {s!r}") from None


def _positive_float(s):
    v = _float(s)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0; got {s!r}")
    return v


def _finite_float(s):
    v = _float(s)
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number; got {s!r}")
    return v


def _positive_int(s):
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1; got {s!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1; got {s!r}")
    return v


def _error(parser, message):
    """argparse's exit 2 with `message`; a ValueError when called without a parser."""
    if parser is None:
        raise ValueError(message)
    parser.error(message)


def _check_out(parser, out, kind) -> Path:
    """Refuse an --out path that cannot be written, before any simulation: its parent must
    be an existing, writable directory (no directories are created above it), and `kind`
    says what `out` itself must be if it exists ('file' or 'dir')."""
    out = Path(out)
    parent = out.parent
    if not parent.exists():
        _error(parser, f"--out {out}: its parent directory {parent} does not exist; create it "
                       f"first (mkdir -p {parent}) or choose another --out")  # fmt: skip
    if not parent.is_dir():
        _error(parser, f"--out {out}: {parent} is a file, not a directory; choose another "
                       "--out")  # fmt: skip
    if not os.access(parent, os.W_OK | os.X_OK):
        _error(parser, f"--out {out}: the directory {parent} is not writable; choose another "
                       "--out")  # fmt: skip
    if kind == "file" and out.is_dir():
        _error(parser, f"--out {out} is a directory; give a file name (FILE.npz), or add "
                       "--chunk-steps K to write a chunked run into a directory")  # fmt: skip
    if kind == "dir" and out.exists() and not out.is_dir():
        _error(parser, f"--out {out} is an existing file, not a directory; choose a directory "
                       "(it is created if missing)")  # fmt: skip
    return out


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


def _timed_adams(model, t0, t1, ts, tol):
    """The adaptive explicit Adams baseline (`simulate_adams`, rtol = atol = `tol`) saved at
    `ts`, timed without a second full run: a first call over [t0, t0 + 1e-6 (t1 − t0)] with as
    many save times compiles the same program (times and tolerances are traced; a few steps),
    then the run. Returns (solution, compile_time_s, run_time_s)."""
    import jax
    import jax.numpy as jnp

    import tlismni_jax as tj

    ts = np.asarray(ts, dtype=float)
    kwargs = dict(rtol=jnp.asarray(tol), atol=jnp.asarray(tol))
    short = t0 + 1e-6 * (t1 - t0)
    start = time.perf_counter()
    jax.block_until_ready(tj.simulate_adams(model, t0, short, ts=np.full_like(ts, short),
                                            **kwargs).q)  # fmt: skip
    t_compile = time.perf_counter() - start
    start = time.perf_counter()
    sol = tj.simulate_adams(model, t0, t1, ts=ts, **kwargs)
    jax.block_until_ready(sol.q)
    return sol, t_compile, time.perf_counter() - start


class _Trajectory(NamedTuple):
    """The saved states of a solution of any method (TLISMNI, Adams): what the post-processing
    reads, as one pytree type, so that its compiled programs serve every method."""

    ts: Any
    q: Any
    qd: Any
    qdd: Any


def _trajectory(sol):
    return _Trajectory(sol.ts, sol.q, sol.qd, sol.qdd)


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


#: rtol = atol of the explicit Adams baseline (section 6's comparison method) in `tlismni
#: paper`: the loosest of 1e-6, 3e-7 and 1e-7 whose CG-height error on the rigid pendulum
#: (0–2 s) is below TLISMNI's at the default h = 1e-3 (measured: 6.4e-6 m, against 8.1e-6 m
#: for Newmark; 1e-6 gives 1.6e-5 m). On the flexible pendulum the explicit method's step is
#: bounded by stability (h ω_max ≲ 1), not by this tolerance.
ADAMS_TOL = 3e-7


@dataclass(frozen=True)
class PaperConfig:
    out: Path
    dt: float = 1e-3
    t1: float = 2.0
    t0: float = 0.0
    flex_dt: float = 1e-4
    flex_t1: float = 1.0
    adams_tol: float = ADAMS_TOL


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


def _rigid_metrics(model, ts, q, qd, sol, T_exact, mgl2, ix, iz, z_ref):
    """Period, energy, constraint and CG-height errors of a rigid-pendulum run (any method)."""
    import tlismni_jax as tj

    period, crossings = pendulum_period(ts, q[:, ix], qd[:, ix])
    traj = _trajectory(sol)
    E = {k: np.asarray(v) for k, v in tj.energies(model, traj).items()}
    R = {k: np.asarray(v) for k, v in tj.constraint_residuals(model, traj).items()}
    dE = np.max(np.abs(E["total"] - E["total"][0]))
    metrics = dict(
        period_s=period,
        period_exact_s=T_exact,
        period_rel_error=None if period is None else (period - T_exact) / T_exact,
        x_zero_crossings_s=crossings[:2].tolist(),
        energy_error_max_J=dE,
        energy_error_rel_mgL2=dE / mgl2,
        energy_final_minus_initial_J=E["total"][-1] - E["total"][0],
        constraint_residual_max={k: np.max(v) for k, v in R.items()},
        cg_z_max_deviation_from_reference_m=np.max(np.abs(q[:, iz] - z_ref)),
    )
    return metrics, E


def example_rigid_pendulum(cfg: PaperConfig) -> dict:
    """Section 6, first example (Figs. 2–3): the rigid bar on a spherical joint, released from
    the horizontal, with both integrators and the explicit Adams baseline (`simulate_adams`,
    adaptive, rtol = atol = `cfg.adams_tol`, the partition chosen afresh every step: the Euler
    parameters' initial partition degrades at the bottom of the swing). Writes
    fig2_cg_vertical.png (TLISMNI and Adams) and fig3_energy_balance.png (TLISMNI); returns
    this example's section of results.json."""
    import tlismni_jax as tj

    params = dict(length=0.4, width=0.02, height=0.02, density=7800.0, g=9.81)
    model = tj.scenes.rigid_pendulum(**params)
    T_exact = float(tj.scenes.rigid_pendulum_period(params["length"], params["height"],
                                                    params["g"]))  # fmt: skip
    mass = float(np.sum(np.asarray(model.bodies.mass)))
    mgl2 = mass * params["g"] * params["length"] / 2  # the potential energy released at the bottom
    names = model.coordinate_names()
    ix, iz = names.index("bar.x"), names.index("bar.z")

    n_steps = max(1, round((cfg.t1 - cfg.t0) / cfg.dt))
    ts_saved = cfg.t0 + cfg.dt * np.arange(n_steps + 1)  # every step, as the TLISMNI runs save
    methods, curves, adams_curve = {}, {}, None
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
        ts_saved = ts
        z_ref = _reference_pendulum(ts, params["length"], params["height"], params["g"])
        metrics, E = _rigid_metrics(model, ts, q, qd, sol, T_exact, mgl2, ix, iz, z_ref)
        outer = np.asarray(sol.outer_iterations)
        m.update(
            **metrics,
            steps_accepted=sol.n_steps,
            steps_rejected=0,
            force_evaluations=int(np.sum(outer)),
            outer_iterations_mean=np.mean(outer),
            inner_iterations_mean=np.mean(np.asarray(sol.inner_iterations)),
            inner_iterations_mean_without_predictor=np.mean(np.asarray(sol_np.inner_iterations)),
            outer_iterations_mean_without_predictor=np.mean(np.asarray(sol_np.outer_iterations)),
            repartitions=int(np.sum(np.asarray(sol.repartitioned))),
            n_steps=sol.n_steps,
            compile_time_s=t_compile,
            run_time_s=t_run,
        )
        curves[key] = dict(label=label, ts=ts, z=q[:, iz], z_ref=z_ref, E=E)

    label = f"explicit Adams PECE, tol {cfg.adams_tol:g}"
    m = {"label": label, "integrator": f"simulate_adams(rtol=atol={cfg.adams_tol:g})",
         "tolerance": cfg.adams_tol}  # fmt: skip
    methods["adams"] = m
    try:
        sol, t_compile, t_run = _timed_adams(model, cfg.t0, cfg.t1,
                                             np.minimum(ts_saved, cfg.t1), cfg.adams_tol)
    except tj.SimulationError as e:
        m["error"] = str(e)
    else:
        ts, q, qd = np.asarray(sol.ts), np.asarray(sol.q), np.asarray(sol.qd)
        z_ref = _reference_pendulum(ts, params["length"], params["height"], params["g"])
        metrics, E = _rigid_metrics(model, ts, q, qd, sol, T_exact, mgl2, ix, iz, z_ref)
        m.update(
            **metrics,
            steps_accepted=int(sol.num_steps),
            steps_rejected=int(sol.num_rejected_steps),
            force_evaluations=int(sol.num_force_evaluations),
            order_final=int(sol.order),
            repartitions=int(sol.num_repartitions),
            n_steps=int(sol.num_steps),
            compile_time_s=t_compile,
            run_time_s=t_run,
        )
        adams_curve = dict(label=label, ts=ts, z=q[:, iz], z_ref=z_ref)

    figures = _rigid_pendulum_figures(cfg, curves, mgl2, adams_curve) if curves else []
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
        "adams": "section 6's comparison method: explicit Adams predictor-corrector (PECE) on "
        "the independent coordinates (tlismni_jax.simulate_adams), variable step and order "
        "(Shampine-Gordon), rtol = atol = adams_tol, the coordinate partition chosen afresh "
        "after every step (the one chosen at t0 degrades at the bottom of the swing), saved "
        "at the TLISMNI runs' times",
        "adams_tol": cfg.adams_tol,
        "counts": "steps_accepted / steps_rejected: time steps (TLISMNI: fixed h, none "
        "rejected); force_evaluations: eq.-5 solves (forces, mass matrix and constraint "
        "Jacobian evaluated, the augmented system solved): TLISMNI the sum over the steps of "
        "its outer iterations, Adams one per predictor and per corrector evaluation (the "
        "initial one at t0 included)",
        "timing": "compile_time_s: first call minus the timed call (Adams: the first call, "
        "over 1e-6 of the interval with the same shapes: compilation and a few steps); "
        "run_time_s: the timed call, after compilation",
        "figures": figures,
        "methods": methods,
    }


def _rigid_pendulum_figures(cfg: PaperConfig, curves: dict, mgl2: float, adams=None):
    """Fig. 2 (TLISMNI's `curves` and the Adams run `adams`, when it ran) and Fig. 3
    (TLISMNI)."""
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
    if adams is not None:  # the paper's triangles
        every = max(1, len(adams["ts"]) // 40)
        ax.plot(adams["ts"], adams["z"], "^", color="tab:green", ms=4, markevery=every,
                label=adams["label"])  # fmt: skip
        ax_err.plot(adams["ts"], 1e3 * (adams["z"] - adams["z_ref"]), "-", color="tab:green",
                    lw=1.0, marker="^", ms=3, markevery=every, label="explicit Adams")  # fmt: skip
    ax.set_ylabel("CG vertical position z (m)")
    ax.set_title("Fig. 2 — rigid pendulum, CG vertical position\n"
                 f"(TLISMNI h = {cfg.dt:g} s"
                 + (f"; explicit Adams, adaptive, tol {cfg.adams_tol:g})" if adams else ")"),
                 fontsize=10)  # fmt: skip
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


# ---- the flexible pendulum (section 6, Figs. 4–7) -------------------------------------------

#: Largest --flex-dt accepted. The outer loop is a fixed-point iteration on (q̈, λ) whose
#: contraction rate is about (1+α) β (h ω_max)² (β = 1/4 for the trapezoidal rule, (1−α)²/4
#: for HHT): it diverges once h ω_max ≥ 2 (Newmark) or 1.92 (HHT α = −0.1). The beam's highest
#: frequency at E = 2e7 N/m² is ω_max ≈ 1.28e4 rad/s with 6 elements and 1.36e4 with 8, so
#: beyond 1.5e-4 s no run can converge.
FLEX_DT_MAX = 1.5e-4

#: Estimated outer-loop rate above which a run is warned about before it starts: with the
#: default cap of 50 outer iterations, 8-element runs at rates 0.85–0.90 failed within 10 ms,
#: at 0.78 they passed with 25 iterations per step (measured, h = 1.2e-4…1.45e-4 s).
FLEX_RATE_WARN = 0.75

#: Save interval of the flexible runs (s): every ~1 ms.
FLEX_SAVE_INTERVAL = 1e-3


@functools.cache
def _flex_programs():
    """The flexible example's compiled post-processing, made once per process (jax is imported
    lazily so that `tlismni --help` stays fast); `eqx.filter_jit` then compiles each once per
    model shape, and the persistent compilation cache (when enabled) keeps them. (The `tj.*`
    post-processing functions evaluated op by op cost more than the short runs.)"""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import tlismni_jax as tj

    @eqx.filter_jit
    def stiffness_and_mass(model, q):
        return jax.hessian(model.strain_energy)(q), model.mass_matrix(q)

    @eqx.filter_jit
    def outputs(model, sol):
        return dict(
            E=tj.energies(model, sol),
            R=tj.constraint_residuals(model, sol),
            area_ratio=tj.area_ratio(model, sol.q, xi=0.0),
            delta=tj.midpoint_deflection(model, sol.q, normal=(0.0, 1.0, 0.0)),
            tip=tj.beam_position(model, sol.q, 1.0),
        )

    @eqx.filter_jit
    def points(model, q, xs):  # xs: a tuple of floats, static
        return jnp.stack([tj.beam_position(model, q, s) for s in xs], axis=-2)

    return stiffness_and_mass, outputs, points


def _flex_omega_max(model) -> float:
    """Highest natural frequency (rad/s) of the beam linearized at q0, from the strain-energy
    Hessian and the (constant) mass matrix of the free mesh: by the Rayleigh quotient it bounds
    the pinned beam's from above (and equals it to 4 digits here; the joint only removes the
    rigid translations)."""
    import scipy.linalg

    K, M = (np.asarray(a) for a in _flex_programs()[0](model, model.q0))
    n = K.shape[0]
    w2 = scipy.linalg.eigh(0.5 * (K + K.T), 0.5 * (M + M.T), eigvals_only=True,
                           subset_by_index=[n - 1, n - 1])  # fmt: skip
    return float(np.sqrt(max(w2[0], 0.0)))


def _flex_outputs(model, sol):
    """Energies, constraint residuals, the area ratio at the joint (xi = 0), the signed
    mid-point deflection (normal +y) and the tip position at the saved times, as NumPy."""
    out = _flex_programs()[1](model, _trajectory(sol))
    return {k: {kk: np.asarray(vv) for kk, vv in v.items()} if isinstance(v, dict)
            else np.asarray(v) for k, v in out.items()}  # fmt: skip


def _beam_points(model, q, xs):
    """Beam centreline points r(ξ) by `tj.beam_position` at the fractions `xs` of the length,
    for q of shape (n,) or (S, n): returns (len(xs), 3) or (S, len(xs), 3)."""
    import jax.numpy as jnp

    return np.asarray(_flex_programs()[2](model, jnp.asarray(q), tuple(float(s) for s in xs)))


def example_flexible_pendulum(cfg: PaperConfig) -> dict:
    """Section 6, second example (Figs. 4–7): the rigid pendulum's bar made flexible
    (E = 2e7 N/m², ν = 0.3), meshed with 6 and 8 fully parameterized ANCF beam elements, on a
    spherical joint at node 0, released from the horizontal. Runs 6 and 8 elements with
    Newmark, 8 with HHT α = −0.1, and 8 with the paper's second method, the explicit Adams
    predictor–corrector (`simulate_adams`, adaptive, rtol = atol = `cfg.adams_tol`; the
    joint's constraint is linear, so the partition chosen at t0 holds). Writes
    fig4_area_ratio.png,
    fig5_area_ratio_methods.png, fig6_midpoint_measure.png, fig7_midpoint_deflection.png and
    fig_flex_energy_balance.png; returns this example's section of results.json."""
    import tlismni_jax as tj

    params = dict(length=0.4, width=0.02, height=0.02, density=7800.0, young=2e7, poisson=0.3,
                  g=9.81)  # fmt: skip
    mass = params["density"] * params["length"] * params["width"] * params["height"]
    mgl2 = mass * params["g"] * params["length"] / 2  # potential energy released at the bottom
    every = max(1, round(FLEX_SAVE_INTERVAL / cfg.flex_dt))
    methods = {key: (label, integrator) for key, label, integrator in _methods()}
    plan = [(6, "newmark"), (8, "newmark"), (8, "hht_alpha_-0.1")]

    models, omega_max, runs, curves = {}, {}, {}, {}
    mesh_info = {}
    for n_el, mkey in plan:
        if n_el not in models:
            models[n_el] = model = tj.scenes.flexible_pendulum(n_elements=n_el, element="beam",
                                                               **params)  # fmt: skip
            omega_max[n_el] = _flex_omega_max(model)
            mesh = model.meshes[0]
            mesh_info[n_el] = dict(
                n_coordinates=model.n_coordinates, n_constraints=model.n_constraints,
                quadrature=list(mesh.quadrature), poisson_remedy=mesh.poisson_remedy,
            )  # fmt: skip
        model = models[n_el]
        label, integrator = methods[mkey]
        key = f"beam{n_el}_{mkey}"
        solver = tj.TLISMNI(integrator=integrator)
        h_w = cfg.flex_dt * omega_max[n_el]
        rate = (1 + integrator.alpha) * integrator.beta * h_w**2
        m = {
            "label": f"{n_el} elements, {label}",
            "n_elements": n_el,
            "integrator": repr(integrator),
            **mesh_info[n_el],
            "omega_max_rad_s": omega_max[n_el],
            "h_omega_max": h_w,
            "outer_rate_estimate": rate,
            "max_outer_iterations": solver.max_outer_iterations,
            "max_inner_iterations": solver.max_inner_iterations,
        }
        runs[key] = m
        if rate >= FLEX_RATE_WARN:
            # the step at which the estimated rate is 0.6 (≈ 15–20 iterations per step)
            dt_ok = math.sqrt(0.6 / ((1 + integrator.alpha) * integrator.beta)) / omega_max[n_el]
            m["warning"] = (
                f"h·ω_max = {h_w:.2f} (h = {cfg.flex_dt:g} s, ω_max = {omega_max[n_el]:.4g} "
                f"rad/s): the outer loop's estimated rate (1+α)β(hω_max)² = {rate:.2f} is near "
                f"or above 1, so it will likely exceed {solver.max_outer_iterations} iterations "
                f"or diverge; use --flex-dt <= {dt_ok:.2g}"
            )
            print(f"tlismni paper: warning: flexible pendulum {key}: {m['warning']}",
                  file=sys.stderr)  # fmt: skip
        try:
            sol, t_compile, t_run = _timed_simulate(
                model, solver, cfg.t0, cfg.flex_t1, cfg.flex_dt, saveat=tj.SaveAt(every=every)
            )
        except tj.SimulationError as e:
            m["error"] = str(e)
            continue
        ts, q = np.asarray(sol.ts), np.asarray(sol.q)
        out = _flex_outputs(model, sol)
        E, R, ar, delta = out["E"], out["R"], out["area_ratio"], out["delta"]
        tip = out["tip"][-1]
        dE = np.max(np.abs(E["total"] - E["total"][0]))
        outer, inner = np.asarray(sol.outer_iterations), np.asarray(sol.inner_iterations)
        k_max = int(np.argmax(np.abs(delta)))
        m.update(
            steps_accepted=sol.n_steps,
            steps_rejected=0,
            force_evaluations=int(np.sum(outer)),
            energy_error_max_J=dE,
            energy_error_rel_mgL2=dE / mgl2,
            energy_final_minus_initial_J=E["total"][-1] - E["total"][0],
            strain_energy_max_J=np.max(E["strain"]),
            constraint_residual_max={k: np.max(v) for k, v in R.items()},
            outer_iterations_mean=np.mean(outer),
            outer_iterations_max=np.max(outer),
            inner_iterations_mean=np.mean(inner),
            inner_iterations_max=np.max(inner),
            repartitions=int(np.sum(np.asarray(sol.repartitioned))),
            n_steps=sol.n_steps,
            n_saved=len(ts),
            save_every_steps=every,
            compile_time_s=t_compile,
            run_time_s=t_run,
            run_time_per_step_ms=1e3 * t_run / sol.n_steps,
            midpoint_deflection_max_abs_m=np.abs(delta[k_max]),
            midpoint_deflection_max_abs_t_s=ts[k_max],
            midpoint_deflection_t1_m=delta[-1],
            area_ratio_min=np.min(ar),
            area_ratio_max=np.max(ar),
            tip_position_t1_m=tip,
        )
        short = {"newmark": "Newmark (trapezoidal)", "hht_alpha_-0.1": "HHT α=−0.1"}[mkey]
        curves[key] = dict(label=f"{n_el} elements, {short}", n_el=n_el, method=mkey,
                           model=model, ts=ts, q=q, E=E, area_ratio=ar, delta=delta,
                           tip=out["tip"])  # fmt: skip

    _flexible_adams(cfg, models[8], mesh_info[8], every, mgl2, runs, curves)
    figures, shown = _flexible_pendulum_figures(cfg, curves, mgl2) if curves else ([], {})
    for key, m in runs.items():
        m["figures"] = shown.get(key, [])
    return {
        "description": "Flexible pendulum (section 6, Figs. 4-7): the rigid pendulum's "
        "0.4 x 0.02 x 0.02 m bar made flexible (E = 2e7 N/m^2, nu = 0.3, 7800 kg/m^3), fully "
        "parameterized ANCF beam elements (12 coordinates per node), spherical joint at node 0 "
        "to ground at the origin, released from rest in the horizontal under gravity (-z). "
        "TLISMNI with trapezoidal Newmark (6 and 8 elements) and HHT alpha = -0.1 (8), and the "
        "paper's comparison method, the explicit Adams predictor-corrector (8 elements, "
        "tlismni_jax.simulate_adams, adaptive step and order, rtol = atol = adams_tol, saved "
        "at the TLISMNI runs' times). There is no exact reference: beam8_adams records its "
        "differences from beam8_newmark.",
        "adams_tol": cfg.adams_tol,
        "parameters": {**params, "element": "beam", "n_elements": sorted(models),
                       "mass_kg": mass, "m_g_L_over_2_J": mgl2},  # fmt: skip
        "t0": cfg.t0,
        "t1": cfg.flex_t1,
        "dt": cfg.flex_dt,
        "save_interval_s": every * cfg.flex_dt,
        "dt_max_accepted_s": FLEX_DT_MAX,
        "measures": {
            "area_ratio": "da/dA = J |F^-T N| (Nanson) of the cross-section at the joint, "
            "xi = 0, on the centreline",
            "midpoint_deflection": "distance of the material mid-point (xi = 1/2) from the "
            "chord through the beam's ends, signed along e_y x chord (positive: displaced "
            "towards the first swing's direction of motion; below the chord while it points "
            "along +x)",
            "omega_max": "highest natural frequency at q0 (free mesh; strain-energy Hessian "
            "and mass matrix); outer_rate_estimate = (1+alpha) beta (h omega_max)^2",
        },
        "figures": figures,
        "runs": runs,
    }


def _flexible_adams(cfg, model, mesh_info, every, mgl2, runs, curves):
    """The flexible example's explicit Adams run (8 elements): adds `runs["beam8_adams"]` and
    its curves, with its differences from the 8-element Newmark run when that ran."""
    import tlismni_jax as tj

    label = f"8 elements, explicit Adams PECE (adaptive, tol {cfg.adams_tol:g})"
    m = {"label": label, "n_elements": 8, "method": "adams", "tolerance": cfg.adams_tol,
         "integrator": f"simulate_adams(rtol=atol={cfg.adams_tol:g})", **mesh_info}  # fmt: skip
    runs["beam8_adams"] = m
    n_steps = max(1, round((cfg.flex_t1 - cfg.t0) / cfg.flex_dt))
    ref = curves.get("beam8_newmark")
    ts = ref["ts"] if ref is not None else cfg.t0 + cfg.flex_dt * np.arange(0, n_steps + 1,
                                                                             every)  # fmt: skip
    try:
        sol, t_compile, t_run = _timed_adams(model, cfg.t0, cfg.flex_t1,
                                             np.minimum(ts, cfg.flex_t1), cfg.adams_tol)
    except tj.SimulationError as e:
        m["error"] = str(e)
        return
    ts, q = np.asarray(sol.ts), np.asarray(sol.q)
    out = _flex_outputs(model, sol)
    E, R, ar, delta, tip = out["E"], out["R"], out["area_ratio"], out["delta"], out["tip"]
    dE = np.max(np.abs(E["total"] - E["total"][0]))
    k_max = int(np.argmax(np.abs(delta)))
    m.update(
        energy_error_max_J=dE,
        energy_error_rel_mgL2=dE / mgl2,
        energy_final_minus_initial_J=E["total"][-1] - E["total"][0],
        strain_energy_max_J=np.max(E["strain"]),
        constraint_residual_max={k: np.max(v) for k, v in R.items()},
        steps_accepted=int(sol.num_steps),
        steps_rejected=int(sol.num_rejected_steps),
        force_evaluations=int(sol.num_force_evaluations),
        order_final=int(sol.order),
        n_steps=int(sol.num_steps),
        mean_step_s=(ts[-1] - ts[0]) / int(sol.num_steps),
        n_saved=len(ts),
        compile_time_s=t_compile,
        run_time_s=t_run,
        midpoint_deflection_max_abs_m=np.abs(delta[k_max]),
        midpoint_deflection_max_abs_t_s=ts[k_max],
        midpoint_deflection_t1_m=delta[-1],
        area_ratio_min=np.min(ar),
        area_ratio_max=np.max(ar),
        tip_position_t1_m=tip[-1],
    )
    if ref is not None:
        m["difference_from_beam8_newmark"] = {
            "tip_position_max_m": np.max(np.linalg.norm(tip - ref["tip"], axis=-1)),
            "midpoint_deflection_max_m": np.max(np.abs(delta - ref["delta"])),
            "area_ratio_max": np.max(np.abs(ar - ref["area_ratio"])),
        }
    curves["beam8_adams"] = dict(label=label, n_el=8, method="adams", model=model, ts=ts, q=q,
                                 E=E, area_ratio=ar, delta=delta, tip=tip)  # fmt: skip


def _pick(curves, *keys):
    """The first of `keys` that ran, else any run (None when nothing ran)."""
    for k in keys:
        if k in curves:
            return k
    return next(iter(curves), None)


def _flexible_pendulum_figures(cfg: PaperConfig, curves: dict, mgl2: float):
    """Writes the flexible pendulum's figures; returns (file names, {run key: its figures})."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    files, shown = [], {}
    h = f"h = {cfg.flex_dt:g} s"
    style = {"beam6_newmark": dict(color="tab:orange", ls="--", lw=1.3),
             "beam8_newmark": dict(color="tab:blue", ls="-", lw=1.5),
             "beam8_hht_alpha_-0.1": dict(color="tab:red", ls="-.", lw=1.3),
             "beam8_adams": dict(color="tab:green", ls=":", lw=1.3, marker="^", ms=4)}  # fmt: skip

    def styled(k, c):  # the paper's triangles for Adams, about 30 along the curve
        st = dict(style[k])
        if "marker" in st:
            st["markevery"] = max(1, len(c["ts"]) // 30)
        return st

    def save(fig, name, keys):
        fig.tight_layout()
        path = cfg.out / name
        fig.savefig(path, dpi=130)
        plt.close(fig)
        files.append(name)
        for k in keys:
            shown.setdefault(k, []).append(name)

    def area_axes(ax):
        ax.set_xlabel("time t (s)")
        ax.set_ylabel("area ratio da/dA at the joint (–)")
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)

    # Fig. 4: area ratio at the joint, 6 vs 8 elements (Newmark).
    keys = [k for k in ("beam6_newmark", "beam8_newmark") if k in curves]
    if keys:
        fig, ax = plt.subplots(figsize=(8, 4.2))
        for k in keys:
            c = curves[k]
            ax.plot(c["ts"], c["area_ratio"], **style[k], label=c["label"])
        ax.set_title("Fig. 4 — area ratio of the cross-section at the spherical joint\n"
                     f"(Nanson's formula; 6 vs 8 ANCF beam elements, Newmark, {h})",
                     fontsize=10)  # fmt: skip
        area_axes(ax)
        save(fig, "fig4_area_ratio.png", keys)

    # Fig. 5: the same, the methods (8 elements): TLISMNI and explicit Adams.
    keys = [k for k in ("beam8_newmark", "beam8_hht_alpha_-0.1", "beam8_adams") if k in curves]
    if keys:
        fig, ax = plt.subplots(figsize=(8, 4.2))
        for k in keys:
            c = curves[k]
            ax.plot(c["ts"], c["area_ratio"], **styled(k, c), label=c["label"])
        ax.set_title("Fig. 5 — area ratio at the joint: TLISMNI and the explicit Adams method\n"
                     f"(8 elements; TLISMNI Newmark and HHT α=−0.1 at {h}, Adams adaptive, tol "
                     f"{cfg.adams_tol:g})", fontsize=10)  # fmt: skip
        area_axes(ax)
        save(fig, "fig5_area_ratio_methods.png", keys)

    # Fig. 6: how the mid-point deformation is measured.
    key = _pick(curves, "beam8_newmark", "beam8_hht_alpha_-0.1")
    c = curves[key]
    k = int(np.argmax(np.abs(c["delta"])))
    model, qk = c["model"], c["q"][k]
    snaps = np.unique(np.linspace(0, len(c["ts"]) - 1, 7).round().astype(int))
    # the centreline at xi = linspace(0, 1, 50), and the material mid-point xi = 1/2 (last)
    pts = _beam_points(model, np.vstack([qk, c["q"][snaps]]), [*np.linspace(0, 1, 50), 0.5])
    P, mid, shapes = pts[0, :-1], pts[0, -1], pts[1:, :-1]
    A, B = P[0], P[-1]
    chord = (B - A) / np.linalg.norm(B - A)
    foot = A + ((mid - A) @ chord) * chord

    def exaggerate(p, factor):
        d = p - A
        along = (d @ chord)[..., None] * chord
        return A + along + factor * (d - along)

    dev = np.max(np.linalg.norm((P - A) - ((P - A) @ chord)[:, None] * chord, axis=1))
    factor = 1.0
    if dev > 0:
        target = 0.12 * np.linalg.norm(B - A) / dev  # the largest deviation to ~12 % of L
        nice = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000]
        factor = float(max([f for f in nice if f <= target], default=1))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    for i, (ax, f) in enumerate(zip(axes, (1.0, factor))):
        if i == 0:
            for shp in shapes:
                ax.plot(shp[:, 0], shp[:, 2], color="0.75", lw=0.8)
            ax.plot([], [], color="0.75", lw=0.8, label="centreline at other times")
        Pf, Mf, Ff = exaggerate(P, f), exaggerate(mid, f), exaggerate(foot, f)
        ax.plot(Pf[:, 0], Pf[:, 2], "-", color="tab:blue", lw=2,
                label=f"deformed centreline, t = {c['ts'][k]:.3f} s")  # fmt: skip
        ax.plot([A[0], B[0]], [A[2], B[2]], "k--", lw=1, label="chord between the ends")
        ax.plot([Mf[0], Ff[0]], [Mf[2], Ff[2]], "-", color="tab:red", lw=1.5,
                label=f"δ = {1e3 * c['delta'][k]:.2f} mm (⊥ chord)")  # fmt: skip
        ax.plot(Mf[0], Mf[2], "o", color="tab:red", ms=6, label="material mid-point ξ = 1/2")
        ax.plot(Ff[0], Ff[2], "s", color="k", ms=4, mfc="w")
        ax.plot(A[0], A[2], "k^", ms=8, label="spherical joint (origin)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    axes[0].set_title("true scale", fontsize=9)
    axes[1].set_title(f"deviation from the chord magnified ×{factor:g}", fontsize=9)
    fig.suptitle("Fig. 6 — measuring the mid-point transverse deformation δ: distance of the "
                 f"material mid-point from the chord\n({c['label']}, at the largest |δ| of the "
                 "run; x–z plane)", fontsize=10)  # fmt: skip
    save(fig, "fig6_midpoint_measure.png", [key])

    # Fig. 7: mid-point deflection, two methods (8 elements), 6 elements thin.
    keys = [k for k in ("beam8_newmark", "beam8_hht_alpha_-0.1", "beam8_adams", "beam6_newmark")
            if k in curves]  # fmt: skip
    fig, ax = plt.subplots(figsize=(8, 4.2))
    for k in keys:
        c = curves[k]
        st = dict(style[k], lw=0.8) if k == "beam6_newmark" else styled(k, c)
        ax.plot(c["ts"], 1e3 * c["delta"], **st, label=c["label"])
    # Early times: the material away from the joint is still in free fall (end B at g, the
    # chord's mid-point at g/2), so the mid-point leaves the chord as δ ≈ g t²/4.
    t_early = np.linspace(0.0, min(cfg.flex_t1, 0.025), 30)
    ax.plot(t_early, 1e3 * 9.81 * t_early**2 / 4, ":", color="0.4", lw=1.2,
            label="early-time free fall g t²/4")  # fmt: skip
    ax.set_title("Fig. 7 — mid-point transverse deformation: TLISMNI and explicit Adams\n"
                 f"(8 elements; TLISMNI {h}, Adams adaptive, tol {cfg.adams_tol:g}; 6 elements "
                 "thin)", fontsize=10)  # fmt: skip
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("mid-point deflection δ (mm), along e_y × chord")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    save(fig, "fig7_midpoint_deflection.png", keys)

    # Energy balance (8 elements, Newmark).
    key = _pick(curves, "beam8_newmark")
    c = curves[key]
    E = c["E"]
    fig, (ax, ax_u, ax_err) = plt.subplots(
        3, 1, figsize=(7, 7.5), sharex=True, gridspec_kw={"height_ratios": [3, 1.5, 1.5]}
    )
    colors = {"kinetic": "tab:red", "potential": "tab:blue", "strain": "tab:green", "total": "k"}
    names = {"kinetic": "kinetic T", "potential": "gravity potential V", "strain": "strain U",
             "total": "total T + V + U"}  # fmt: skip
    for kind, color in colors.items():
        ax.plot(c["ts"], E[kind], color=color, lw=1.3, label=names[kind])
    ax.set_ylabel("energy (J)")
    ax.set_title(f"Flexible pendulum — energy balance\n({c['label']}, {h}, "
                 f"m g L/2 = {mgl2:.4g} J)", fontsize=10)  # fmt: skip
    ax.grid(alpha=0.3)
    lo, hi = ax.get_ylim()
    ax.set_ylim(lo, hi + 0.25 * (hi - lo))  # room for the legend above the curves
    ax.legend(loc="upper center", fontsize=8, ncol=4)
    ax_u.plot(c["ts"], 1e3 * E["strain"], color="tab:green", lw=1.0)
    ax_u.set_ylabel("strain U (mJ)")
    ax_u.grid(alpha=0.3)
    ax_err.plot(c["ts"], E["total"] - E["total"][0], color="k", lw=1.0)
    ax_err.set_xlabel("time t (s)")
    ax_err.set_ylabel("total − initial (J)")
    ax_err.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    ax_err.grid(alpha=0.3)
    save(fig, "fig_flex_energy_balance.png", [key])
    return files, shown


#: The paper's examples, in order; each takes a `PaperConfig` and returns its results section.
EXAMPLES = [
    ("rigid_pendulum", example_rigid_pendulum),
    ("flexible_pendulum", example_flexible_pendulum),
]


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def _print_summary(results, file=None):
    file = sys.stdout if file is None else file
    cols = [
        ("method", 34, lambda m: m.get("label", "")),
        ("T err", 10, lambda m: _fmt(m.get("period_rel_error"), ".2e")),
        ("z err m", 8, lambda m: _fmt(m.get("cg_z_max_deviation_from_reference_m"), ".1e")),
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
        ("rej", 4, lambda m: _fmt(m.get("steps_rejected"), "d")),
        ("evals", 6, lambda m: _fmt(m.get("force_evaluations"), "d")),
        ("compile", 8, lambda m: _fmt(m.get("compile_time_s"), ".2f")),
        ("run s", 7, lambda m: _fmt(m.get("run_time_s"), ".3f")),
    ]
    header = " ".join(f"{name:>{w}}" if i else f"{name:<{w}}" for i, (name, w, _) in
                      enumerate(cols))  # fmt: skip
    for name, sec in results["examples"].items():
        if "runs" in sec:
            _print_runs(name, sec, file)
            continue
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
        print("T err: (T_sim − T_exact)/T_exact; z err: max |CG height − reference| (plane "
              "1-DOF ODE); dE: total energy − initial; res: max constraint residual (inf-norm); "
              "outer/inner: mean iterations per step; inner*: inner without the "
              "dependent-coordinate predictor; steps: accepted, rej: rejected; evals: force "
              "evaluations (eq.-5 solves: TLISMNI's outer iterations, Adams' predictor and "
              "corrector evaluations); compile/run in s.", file=file)  # fmt: skip


def _print_runs(name, sec, file):
    """The flexible example's table: one row per run (mesh and method)."""
    cols = [
        ("run", 20, lambda k, m: k),
        ("hω_max", 6, lambda k, m: _fmt(m.get("h_omega_max"), ".2f")),
        ("max|dE| J", 9, lambda k, m: _fmt(m.get("energy_error_max_J"), ".2e")),
        ("/mgL/2", 8, lambda k, m: _fmt(m.get("energy_error_rel_mgL2"), ".1e")),
        ("res max", 8, lambda k, m: _fmt(max(m["constraint_residual_max"].values(), default=None)
                                         if "constraint_residual_max" in m else None, ".1e")),
        ("outer", 5, lambda k, m: _fmt(m.get("outer_iterations_mean"), ".1f")),
        ("max", 3, lambda k, m: _fmt(m.get("outer_iterations_max"), "d")),
        ("inner", 5, lambda k, m: _fmt(m.get("inner_iterations_mean"), ".1f")),
        ("steps", 6, lambda k, m: _fmt(m.get("n_steps"), "d")),
        ("rej", 4, lambda k, m: _fmt(m.get("steps_rejected"), "d")),
        ("evals", 7, lambda k, m: _fmt(m.get("force_evaluations"), "d")),
        ("|δ|max mm", 9, lambda k, m: _fmt(None if "midpoint_deflection_max_abs_m" not in m
                                           else 1e3 * m["midpoint_deflection_max_abs_m"],
                                           ".3f")),
        ("dA/A min", 8, lambda k, m: _fmt(m.get("area_ratio_min"), ".5f")),
        ("dA/A max", 8, lambda k, m: _fmt(m.get("area_ratio_max"), ".5f")),
        ("compile", 7, lambda k, m: _fmt(m.get("compile_time_s"), ".2f")),
        ("run s", 7, lambda k, m: _fmt(m.get("run_time_s"), ".2f")),
    ]  # fmt: skip
    p = sec.get("parameters", {})
    print(f"== {name}  (E = {p.get('young', 0):g} N/m², ν = {p.get('poisson', 0):g}, "
          f"t = {sec['t0']:g}..{sec['t1']:g} s, h = {sec['dt']:g} s, "
          f"saved every {sec['save_interval_s']:g} s)", file=file)  # fmt: skip
    print(" ".join(f"{c:>{w}}" if i else f"{c:<{w}}" for i, (c, w, _) in enumerate(cols)),
          file=file)  # fmt: skip
    for key, m in sec["runs"].items():
        if "error" in m:
            print(f"{key:<20} FAILED: {m['error']}", file=file)
            continue
        print(" ".join(f"{f(key, m):>{w}}" if i else f"{f(key, m):<{w}}" for i, (_, w, f) in
                       enumerate(cols)), file=file)  # fmt: skip
    if sec.get("figures"):
        print("figures: " + ", ".join(sec["figures"]), file=file)
    print("hω_max: step × highest natural frequency (outer-loop rate ≈ (1+α)β(hω_max)², "
          "converges below 1); res max: largest constraint residual over the three levels; "
          "outer: mean (and max) outer iterations per step; inner: mean inner iterations; "
          "steps: accepted, rej: rejected; evals: force evaluations (eq.-5 solves); "
          "δ: mid-point deflection from the chord; dA/A: cross-section area ratio at the joint.",
          file=file)  # fmt: skip
    adams = sec["runs"].get("beam8_adams", {})
    if d := adams.get("difference_from_beam8_newmark"):
        w = sec["runs"].get("beam8_newmark", {}).get("omega_max_rad_s", float("nan"))
        print(f"beam8_adams − beam8_newmark: tip {d['tip_position_max_m']:.2e} m, δ "
              f"{d['midpoint_deflection_max_m']:.2e} m, dA/A {d['area_ratio_max']:.2e} (max over "
              f"the saved times); Adams' mean step {adams['mean_step_s']:.3g} s "
              f"(h·ω_max ≈ {adams['mean_step_s'] * w:.2f})", file=file)  # fmt: skip


def cmd_paper(args, parser=None) -> int:
    if args.flex_dt > FLEX_DT_MAX:
        msg = (f"--flex-dt {args.flex_dt:g} is too large: the flexible pendulum's outer "
               f"fixed-point loop converges only while h·ω_max < 2, and ω_max ≈ 1.3e4 rad/s "
               f"for its 6- and 8-element beams (E = 2e7 N/m²); use --flex-dt <= "
               f"{FLEX_DT_MAX:g} (default 1e-4)")  # fmt: skip
        _error(parser, msg)
    out = _check_out(parser, args.out, "dir")
    out.mkdir(exist_ok=True)
    cfg = PaperConfig(out=out, dt=args.dt, t1=args.t1, flex_dt=args.flex_dt,
                      flex_t1=args.flex_t1)  # fmt: skip
    start = time.perf_counter()
    results = {
        "machine": _machine(),
        "settings": {"t0": cfg.t0, "t1": cfg.t1, "dt": cfg.dt, "flex_t1": cfg.flex_t1,
                     "flex_dt": cfg.flex_dt},  # fmt: skip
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
                 for group in ("methods", "runs") for m in sec.get(group, {}).values())  # fmt: skip
    return 1 if failed else 0


# ---- `tlismni simulate` ------------------------------------------------------------------------


def _run_settings(args, scene, solver) -> dict:
    """What the results file records of the run: the scene and its parameters (the scene's
    defaults: the command line sets none), the solver, the time grid, the tolerances and the
    package version (`load_results(...)["settings"]`)."""
    import inspect

    import tlismni_jax as tj

    def plain(v):
        return v if v is None or isinstance(v, (bool, int, float, str)) else repr(v)

    params = {k: plain(p.default) for k, p in inspect.signature(scene).parameters.items()
              if p.default is not inspect.Parameter.empty}  # fmt: skip
    return {
        "command": "tlismni simulate", "scene": args.scene, "scene_params": params,
        "solver": repr(solver), "integrator": args.integrator,
        "alpha": args.alpha if args.integrator == "hht" else None,
        "rtol": args.tol, "atol": args.tol, "t0": args.t0, "t1": args.t1, "dt": args.dt,
        "every": args.every, "chunk_steps": args.chunk_steps,
        "package_version": tj.__version__,
    }  # fmt: skip


def cmd_simulate(args, parser) -> int:
    import tlismni_jax as tj

    from ._disk import MANIFEST, settings_array

    if args.t1 <= args.t0:
        parser.error(f"--t1 must be greater than --t0; got t0={args.t0}, t1={args.t1}")
    try:
        integrator = tj.Newmark() if args.integrator == "newmark" else tj.HHT(alpha=args.alpha)
        solver = tj.TLISMNI(integrator=integrator, rtol=args.tol, atol=args.tol)
    except ValueError as e:
        parser.error(str(e))
    chunked = args.chunk_steps is not None
    if args.resume and not chunked:
        parser.error("--resume continues a chunked run: give --chunk-steps too")
    out = Path(args.out)
    if not chunked and out.suffix != ".npz" and out.name and not out.is_dir():
        out = out.with_name(out.name + ".npz")  # what np.savez would do; the real name
    out = _check_out(parser, out, "dir" if chunked else "file")
    if chunked and not args.resume and (out / MANIFEST).exists():
        parser.error(f"{args.out} already holds a run: pass --resume to continue it, or "
                     "choose another --out directory")  # fmt: skip
    scene = tj.scenes.SCENES[args.scene]
    model = scene()
    settings = _run_settings(args, scene, solver)
    try:
        saveat = tj.SaveAt(every=args.every)
        if chunked:
            sol = tj.simulate_to_disk(model, solver, args.t0, args.t1, args.dt,
                                      directory=out, chunk_steps=args.chunk_steps,
                                      saveat=saveat, resume=True, progress=True,
                                      metadata=settings)  # fmt: skip
        else:
            sol = tj.simulate(model, solver, args.t0, args.t1, args.dt, saveat=saveat,
                              throw=True, progress=True)  # fmt: skip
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
    if not chunked:
        arrays["coordinate_names"] = np.array(model.coordinate_names(), dtype=np.str_)
        arrays["constraint_names"] = np.array(model.constraint_names(), dtype=np.str_)
        arrays["settings"] = settings_array(settings)
        np.savez(out, **arrays)
    dE = float(np.max(np.abs(arrays["total"] - arrays["total"][0])))
    res = max(float(np.max(arrays[f"residual_{k}"])) for k in
              ("position", "velocity", "acceleration"))  # fmt: skip
    print(f"{args.scene}: {sol.n_steps} steps, {len(arrays['ts'])} saved, "
          f"mean outer/inner iterations {arrays['outer_iterations'].mean():.2f}/"
          f"{arrays['inner_iterations'].mean():.2f}, max |dE| {dE:.3e} J, "
          f"max constraint residual {res:.2e}")  # fmt: skip
    print(f"wrote {out}" + (f" ({len(list(out.glob('chunk_*.npz')))} chunks and "
                            f"{MANIFEST})" if chunked else ""))  # fmt: skip
    return 0


# ---- `tlismni fit` -----------------------------------------------------------------------------

#: Scene keywords `tlismni fit` holds fixed unless --fixed says otherwise.
FIT_DEFAULT_FIXED = {"flexible_pendulum": {"element": "planar_cable", "n_elements": 3}}
FIT_OBSERVE = ("tip", "q")


def _scalar(s):
    """int, else float, else the string itself."""
    for convert in (int, float):
        try:
            return convert(s)
        except ValueError:
            pass
    return s


def _number(s):
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite; got {s!r}")
    return v


def _assignment(convert):
    """An argparse type for NAME=VALUE; returns (name, convert(value))."""

    def parse(s):
        name, sep, value = (part.strip() for part in s.partition("="))
        if not (sep and name.isidentifier() and value):
            raise argparse.ArgumentTypeError(f"expected NAME=VALUE (e.g. young=2e7); got {s!r}")
        try:
            return name, convert(value)
        except argparse.ArgumentTypeError as e:
            raise argparse.ArgumentTypeError(f"{name}: {e}") from None

    return parse


def _non_negative_float(s):
    v = _float(s)
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0; got {s!r}")
    return v


def _pairs(parser, items, option):
    out = {}
    for name, value in items or ():
        if name in out:
            parser.error(f"{option} {name}= is given twice; give each parameter once")
        out[name] = value
    return out


def _observer(model, kind):
    """(observe(model, sol) -> (S, k) array, column labels, description) for --observe."""
    import tlismni_jax as tj

    if kind == "q":
        return (lambda m, sol: sol.q), model.coordinate_names(), "coordinates q"
    if model.meshes:
        axes = ["x", "y", "z"][: model.meshes[0].element.dim]
        return (lambda m, sol: tj.beam_position(m, sol, xi=1.0)), axes, "tip position (xi = 1)"
    bodies = model.bodies
    dim = bodies.frame.dim
    idx = np.asarray(bodies.index.array)[0, :dim]  # a body's first coordinates: its CG position
    return ((lambda m, sol: sol.q[:, idx]), ["x", "y", "z"][:dim],
            f"CG position of body {bodies.names[0]!r}")  # fmt: skip


def _fit_inputs(args, parser, scene):
    """Validate the names and values; returns (fixed, guess, truth or None)."""
    import inspect

    keywords = inspect.signature(scene).parameters
    fixed = {**FIT_DEFAULT_FIXED.get(args.scene, {}), **_pairs(parser, args.fixed, "--fixed")}
    guess = _pairs(parser, args.fit, "--fit")
    truth = _pairs(parser, args.truth, "--truth")
    known = ", ".join(keywords)
    if not guess:
        parser.error("give at least one parameter to identify: --fit NAME=GUESS (e.g. --fit "
                     f"young=3e7); {args.scene} takes {known}")  # fmt: skip
    if args.data is not None and (truth or args.noise is not None or args.seed is not None):
        parser.error("--data gives measured data; --truth, --noise and --seed make synthetic "
                     "data: use one or the other")  # fmt: skip
    if args.data is not None and (args.t1 is not None or args.every is not None):
        parser.error("with --data the samples' times ts set the run: drop --t1 and --every")
    for option, names in (("--fixed", fixed), ("--fit", guess), ("--truth", truth)):
        if unknown := [n for n in names if n not in keywords]:
            parser.error(f"{option}: {args.scene} has no parameter {', '.join(unknown)}; it "
                         f"takes {known}")  # fmt: skip
    for name, v in guess.items():
        default = keywords[name].default
        if name == "dtype" or isinstance(default, (bool, int, str)):
            parser.error(f"--fit {name}: only float keywords can be fitted ({args.scene}'s "
                         f"{name} defaults to {default!r}); hold it with --fixed {name}=VALUE")
        if name in fixed:
            parser.error(f"--fit {name} is also held fixed (--fixed {name}=...): drop one")
        if v <= 0:
            parser.error(f"--fit {name}={v:g}: guesses must be > 0 (the fit works on "
                         "log(parameter))")  # fmt: skip
    if extra := sorted(set(truth) - set(guess)):
        parser.error(f"--truth {', '.join(extra)}: not fitted; give a truth only for --fit "
                     "parameters (hold the others with --fixed NAME=VALUE)")  # fmt: skip
    if args.data is not None:
        return fixed, guess, None
    for name in guess:
        if name not in truth:
            default = keywords[name].default
            if not isinstance(default, (int, float)) or isinstance(default, bool):
                parser.error(f"synthetic data needs --truth {name}=VALUE ({args.scene}'s "
                             f"default is {default!r}), or give measured data with --data")
            truth[name] = float(default)
    return fixed, guess, truth


def _load_data(parser, path):
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("not an .npz archive")
            if missing := sorted({"ts", "y"} - set(z.files)):
                parser.error(f"--data {path}: missing array(s) {', '.join(missing)} (it has "
                             f"{', '.join(z.files) or 'none'}); it needs ts (times, s) and y "
                             "(the measurements, one row per time)")  # fmt: skip
            return np.asarray(z["ts"], dtype=float), np.asarray(z["y"], dtype=float)
    except AttributeError:  # np.load gave a plain array (.npy) without a context manager
        parser.error(f"--data {path}: not an .npz archive with arrays ts and y")
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        parser.error(f"--data {path}: cannot read it as an .npz archive with arrays ts and y "
                     f"({e})")  # fmt: skip


def cmd_fit(args, parser) -> int:
    import tlismni_jax as tj

    scene = tj.scenes.SCENES[args.scene]
    fixed, guess, truth = _fit_inputs(args, parser, scene)
    out = _check_out(parser, args.out, "dir")
    # measured data read before anything is built or simulated: a bad file fails at once
    data = None if truth is not None else _load_data(parser, args.data)
    try:
        model0 = scene(**fixed, **(truth or guess))
    except (TypeError, ValueError) as e:
        parser.error(f"cannot build {args.scene} with {fixed | (truth or guess)}: {e}")
    observe, columns, what = _observer(model0, args.observe)
    solver = tj.TLISMNI()
    setup = {"scene": args.scene, "fixed": fixed, "observe": args.observe,
             "observation": what, "dt": args.dt, "max_iterations": args.max_iterations}  # fmt: skip

    if truth is None:
        ts, y = data
        setup.update(data=str(args.data), t0=float(ts[0]), t1=float(ts[-1]))
        clean, data_time = None, 0.0
    else:
        every = 20 if args.every is None else args.every
        t1 = 0.5 if args.t1 is None else args.t1
        n = math.floor(t1 / (every * args.dt) + 1e-9)
        if n < 1:
            parser.error(f"--t1 {t1:g} is shorter than one sample interval --every {every} × "
                         f"--dt {args.dt:g}; raise --t1 or lower --every")  # fmt: skip
        if abs(n * every * args.dt - t1) > 1e-9 * t1:
            print(f"tlismni fit: t1 = {n * every * args.dt:g} s (a whole number of samples "
                  f"every {every * args.dt:g} s)")  # fmt: skip
        ts = np.arange(n + 1) * (every * args.dt)
        noise = 1e-5 if args.noise is None else args.noise
        seed = 0 if args.seed is None else args.seed
        start = time.perf_counter()
        try:
            sol = tj.simulate(model0, solver, 0.0, ts[-1], args.dt, saveat=tj.SaveAt(every=every))
        except tj.SimulationError as e:
            print(f"tlismni fit: the synthetic data's simulation (truth {truth}) failed at step "
                  f"{e.step} (t = {e.t:.6g} s): {e.reason}", file=sys.stderr)  # fmt: skip
            return 1
        clean = np.asarray(observe(model0, sol))
        data_time = time.perf_counter() - start
        y = clean + noise * np.random.default_rng(seed).standard_normal(clean.shape)
        setup.update(t0=0.0, t1=float(ts[-1]), every=every, noise_m=noise, seed=seed)

    try:
        res = tj.fit(scene, guess, (ts, y), observe, dt=args.dt, fixed=fixed, solver=solver,
                     max_iterations=args.max_iterations)  # fmt: skip
    except ValueError as e:
        parser.error(str(e))

    rel = None if truth is None else {n: abs(res.params[n] - truth[n]) / abs(truth[n])
                                      for n in guess}  # fmt: skip
    results = _jsonable({
        "setup": setup, "params": res.params, "initial": res.initial, "truth": truth,
        "relative_error": rel, "loss": res.loss, "losses": res.losses, "history": res.history,
        "iterations": res.iterations, "converged": res.converged, "message": res.message,
        "compile_time_s": res.compile_time, "run_time_s": res.run_time,
        "data_time_s": data_time, "n_samples": len(ts), "machine": _machine(),
    })  # fmt: skip
    out.mkdir(exist_ok=True)
    text = json.dumps(results, indent=2, allow_nan=False, ensure_ascii=False)
    (out / "fit.json").write_text(text + "\n", encoding="utf-8")
    _fit_figures(out, ts, y, clean, res, truth, columns, what)

    print(f"{'parameter':<16} {'truth':>12} {'start':>12} {'fitted':>12} {'rel. error':>10}")
    for n in guess:
        t = None if truth is None else truth[n]
        print(f"{n:<16} {_fmt(t, '12.5e'):>12} {res.initial[n]:12.5e} {res.params[n]:12.5e} "
              f"{_fmt(None if rel is None else rel[n], '10.2e'):>10}")  # fmt: skip
    print(f"{res.message}; loss {res.losses[0]:.3e} -> {res.loss:.3e} (Σ(pred − y)²/Σy², "
          f"{len(ts)} samples of the {what}); compile {res.compile_time:.1f} s, "
          f"run {res.run_time:.1f} s")  # fmt: skip
    if stuck := [n for n in guess if np.all(res.history[n] == res.initial[n])]:
        print(f"note: {', '.join(stuck)} never moved from the start: the data may not depend "
              "on it (e.g. a rigid pendulum's motion does not depend on its density)")
    print(f"wrote {out / 'fit.json'}, fit_trajectory.png, fit_convergence.png")
    if not res.converged:
        print(f"tlismni fit: not converged: {res.message} (raise --max-iterations)",
              file=sys.stderr)  # fmt: skip
        return 1
    return 0


def _fit_figures(out, ts, y, clean, res, truth, columns, what):
    """fit_trajectory.png (data, initial and fitted prediction) and fit_convergence.png."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    y2 = y.reshape(len(ts), -1)
    span = np.ptp(y2, axis=0)
    shown = sorted(np.argsort(-span)[: min(3, y2.shape[1])])  # the columns that move most
    fig, axes = plt.subplots(len(shown) + 1, 1, figsize=(8, 2.2 * len(shown) + 2.4),
                             sharex=True)  # fmt: skip
    pred, init = (np.asarray(p).reshape(len(ts), -1) for p in
                  (res.prediction, res.initial_prediction))  # fmt: skip
    for ax, j in zip(axes, shown, strict=False):
        ax.plot(ts, y2[:, j], "k.", ms=3, label="data")
        ax.plot(ts, init[:, j], "C1--", lw=1.2, label="initial guess")
        ax.plot(ts, pred[:, j], "C0-", lw=1.2, label="fitted")
        ax.set_ylabel(f"{columns[j]} (m)" if len(columns) <= 3 else columns[j])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=3)
    axes[0].set_title(f"{what}: data vs initial and fitted prediction", fontsize=10)
    for j in shown:
        axes[-1].plot(ts, pred[:, j] - y2[:, j], lw=1.0, label=columns[j])
    axes[-1].set_ylabel("fitted − data (m)" if len(columns) <= 3 else "fitted − data")
    axes[-1].set_xlabel("time t (s)")
    axes[-1].ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    axes[-1].legend(fontsize=8, ncol=3)
    axes[-1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fit_trajectory.png", dpi=120)
    plt.close(fig)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    its = np.arange(len(res.losses))
    a1.semilogy(its, np.maximum(res.losses, 1e-300), "ko-", ms=3)
    a1.set_ylabel("loss Σ(pred − y)²/Σy²")
    a1.grid(alpha=0.3)
    ref = truth or res.params
    for n, h in res.history.items():
        a2.semilogy(np.arange(len(h)), np.maximum(np.abs(h - ref[n]) / abs(ref[n]), 1e-17),
                    "o-", ms=3, label=n)  # fmt: skip
    a2.set_ylabel("|θ − θ_true| / θ_true" if truth else "|θ − θ_fitted| / θ_fitted")
    a2.set_xlabel("iteration")
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3)
    a1.set_title(f"fit convergence ({res.message})", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "fit_convergence.png", dpi=120)
    plt.close(fig)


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
        description="Run the paper's section-6 examples that exist so far: the rigid pendulum "
        "(Newmark trapezoidal, HHT α=−0.1 and the explicit Adams method; fig2_cg_vertical.png, "
        "fig3_energy_balance.png) and the flexible pendulum (ANCF beam, 6 and 8 elements with "
        "Newmark, 8 with HHT α=−0.1 and with explicit Adams; fig4_area_ratio.png, "
        "fig5_area_ratio_methods.png, fig6_midpoint_measure.png, "
        "fig7_midpoint_deflection.png, fig_flex_energy_balance.png). Writes the figures and "
        "results.json to DIR and prints summary tables.",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--dt", type=_positive_float, default=1e-3,
                   help="rigid pendulum time step (s), default 1e-3")  # fmt: skip
    p.add_argument("--t1", type=_positive_float, default=2.0,
                   help="rigid pendulum end time (s), default 2.0")  # fmt: skip
    p.add_argument("--flex-dt", type=_positive_float, default=1e-4,
                   help=f"flexible pendulum time step (s), default 1e-4, at most {FLEX_DT_MAX:g} "
                   "(the outer loop needs h·ω_max < 2, ω_max ≈ 1.3e4 rad/s)")  # fmt: skip
    p.add_argument("--flex-t1", type=_positive_float, default=1.0,
                   help="flexible pendulum end time (s), default 1.0")  # fmt: skip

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
    p.add_argument("--out", required=True, metavar="FILE.npz|DIR",
                   help="output file; with --chunk-steps, a directory")  # fmt: skip
    p.add_argument("--chunk-steps", type=_positive_int, default=None, metavar="K",
                   help="write the run to the --out directory in chunks of K steps (one npz "
                   "each and manifest.json; K a multiple of --every), so that a killed run "
                   "can be resumed")  # fmt: skip
    p.add_argument("--resume", action="store_true",
                   help="continue the chunked run in the --out directory from its last "
                   "complete chunk (the settings must be the same)")  # fmt: skip

    p = sub.add_parser(
        "fit",
        help="identify scene parameters from a trajectory; write fit.json and figures",
        description="Fit float keywords of a scene (e.g. the flexible pendulum's young and "
        "damping) to a measured trajectory (--data) or to synthetic data made with --truth and "
        "noise, by tlismni_jax.fit (gradients through the simulation, L-BFGS on log θ). Prints "
        "a table, writes DIR/fit.json, DIR/fit_trajectory.png and DIR/fit_convergence.png; "
        "exits 1 when the fit does not converge.",
    )
    p.add_argument("--scene", choices=names, default="flexible_pendulum",
                   help="scene, default flexible_pendulum; one of: " + ", ".join(names))
    p.add_argument("--fixed", action="append", type=_assignment(_scalar), metavar="NAME=VALUE",
                   help="scene keyword held fixed (int, float or string; repeatable); the "
                   "flexible pendulum defaults to element=planar_cable n_elements=3")
    p.add_argument("--fit", action="append", type=_assignment(_number), metavar="NAME=GUESS",
                   help="parameter to identify and its starting guess (> 0; repeatable, at "
                   "least one), e.g. young=3e7")  # fmt: skip
    p.add_argument("--dt", type=_positive_float, default=1.25e-4,
                   help="time step (s), default 1.25e-4 (the planar cable's fixed-point outer "
                   "loop needs dt <= 2.5e-4 with 3 elements, 5e-4 with 2, and 1.25e-4 with "
                   "Kelvin-Voigt damping 3e-4 at E up to 3e7)")  # fmt: skip
    p.add_argument("--t1", type=_positive_float, default=None,
                   help="synthetic data: end time (s), default 0.5")
    p.add_argument("--every", type=_positive_int, default=None,
                   help="synthetic data: a sample every N steps, default 20 (2.5 ms)")
    p.add_argument("--observe", choices=FIT_OBSERVE, default="tip",
                   help="what is measured: tip (the beam's free end, xi = 1; a rigid scene's "
                   "first body's CG) or q (all coordinates); default tip")  # fmt: skip
    p.add_argument("--data", type=Path, metavar="FILE.npz",
                   help="measured data: arrays ts (uniform times, spacing a multiple of --dt) "
                   "and y (len(ts) rows shaped like --observe)")  # fmt: skip
    p.add_argument("--truth", action="append", type=_assignment(_number), metavar="NAME=VALUE",
                   help="synthetic data: the true value of a fitted parameter (repeatable; "
                   "default: the scene's default)")  # fmt: skip
    p.add_argument("--noise", type=_non_negative_float, default=None,
                   help="synthetic data: Gaussian noise σ (m), default 1e-5")
    p.add_argument("--seed", type=int, default=None,
                   help="synthetic data: noise seed, default 0")
    p.add_argument("--max-iterations", type=_positive_int, default=50,
                   help="optimizer iterations at most, default 50")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # the parser of the subcommand, for its error messages (usage line names the subcommand)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    commands = {"paper": cmd_paper, "simulate": cmd_simulate, "fit": cmd_fit}
    code = commands[args.command](args, sub.choices[args.command])
    if code:
        sys.exit(code)
    return code


if __name__ == "__main__":
    main()
