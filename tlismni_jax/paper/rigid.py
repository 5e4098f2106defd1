"""Section 6, first example (Figs. 2–3): the rigid pendulum.

A steel bar on a spherical joint released from the horizontal: `example_rigid_pendulum` runs it
with TLISMNI (Newmark and HHT α = −0.1) and the explicit Adams baseline, measures the period
(`pendulum_period`), the energy balance, the constraint residuals and the CG height against a
1-DOF reference (`_reference_pendulum`), and draws Fig. 2 (CG vertical position) and Fig. 3
(energy balance) (`_rigid_pendulum_figures`).
"""

from __future__ import annotations

import numpy as np

import tlismni_jax as tj

from .._analysis import zero_crossings
from . import PaperConfig
from .common import integrators, timed_adams, timed_simulate, trajectory


def pendulum_period(ts, x, xd):
    """Period of a pendulum released from rest with its CG at x > 0 (x = 0 at the pivot): x
    crosses zero at T/4 and 3T/4, so T = 2 (t₂ − t₁). Returns (T or None when fewer than two
    crossings are seen, the crossing times)."""
    c = zero_crossings(ts, x, xd)
    return (2 * (c[1] - c[0]) if len(c) >= 2 else None), c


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
    period, crossings = pendulum_period(ts, q[:, ix], qd[:, ix])
    traj = trajectory(sol)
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
    the horizontal, with both integrators and the explicit Adams baseline (`tj.Adams`,
    adaptive, rtol = atol = `cfg.adams_tol`, the partition chosen afresh every step: the Euler
    parameters' initial partition degrades at the bottom of the swing). Writes
    fig2_cg_vertical.png (TLISMNI and Adams) and fig3_energy_balance.png (TLISMNI); returns
    this example's section of results.json."""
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
    for key, label, integrator in integrators():
        m = {"label": label, "integrator": repr(integrator)}
        methods[key] = m
        try:
            sol, t_compile, t_run = timed_simulate(
                model, tj.TLISMNI(integrator=integrator), cfg.t0, cfg.t1, cfg.dt,
                saveat=tj.SaveAt(steps=1),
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
            steps_accepted=int(sol.stats["num_steps"]),
            steps_rejected=0,
            force_evaluations=int(np.sum(outer)),
            outer_iterations_mean=np.mean(outer),
            inner_iterations_mean=np.mean(np.asarray(sol.inner_iterations)),
            inner_iterations_mean_without_predictor=np.mean(np.asarray(sol_np.inner_iterations)),
            outer_iterations_mean_without_predictor=np.mean(np.asarray(sol_np.outer_iterations)),
            repartitions=int(np.sum(np.asarray(sol.repartitioned))),
            n_steps=int(sol.stats["num_steps"]),
            compile_time_s=t_compile,
            run_time_s=t_run,
        )
        curves[key] = dict(label=label, ts=ts, z=q[:, iz], z_ref=z_ref, E=E)

    label = f"explicit Adams PECE, tol {cfg.adams_tol:g}"
    m = {"label": label, "integrator": f"Adams(), PIDController(rtol=atol={cfg.adams_tol:g})",
         "tolerance": cfg.adams_tol}  # fmt: skip
    methods["adams"] = m
    try:
        sol, t_compile, t_run = timed_adams(model, cfg.t0, cfg.t1,
                                             np.minimum(ts_saved, cfg.t1), cfg.adams_tol)
    except tj.SimulationError as e:
        m["error"] = str(e)
    else:
        ts, q, qd = np.asarray(sol.ts), np.asarray(sol.q), np.asarray(sol.qd)
        z_ref = _reference_pendulum(ts, params["length"], params["height"], params["g"])
        metrics, E = _rigid_metrics(model, ts, q, qd, sol, T_exact, mgl2, ix, iz, z_ref)
        m.update(
            **metrics,
            steps_accepted=int(sol.stats["num_steps"]),
            steps_rejected=int(sol.stats["num_rejected_steps"]),
            force_evaluations=int(sol.stats["num_force_evaluations"]),
            order_final=int(sol.stats["order"]),
            repartitions=int(sol.stats["num_repartitions"]),
            n_steps=int(sol.stats["num_steps"]),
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
        "the independent coordinates (tlismni_jax.Adams), variable step and order "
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
