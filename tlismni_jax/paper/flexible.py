"""Section 6, second example (Figs. 4–7): the flexible pendulum.

The rigid pendulum's bar made flexible and meshed with ANCF beam elements:
`example_flexible_pendulum` runs 6 and 8 elements with TLISMNI (Newmark; HHT α = −0.1 on 8)
and the explicit Adams baseline on 8 (`_flexible_adams`), records energies, constraint
residuals, the cross-section's area ratio at the joint and the mid-point deflection, and
draws Figs. 4–7 and the energy balance (`_flexible_pendulum_figures`). `highest_frequency`
gives ω_max, which bounds the step TLISMNI's outer loop converges at (`FLEX_DT_MAX`,
`FLEX_RATE_WARN`).
"""

from __future__ import annotations

import math
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import tlismni_jax as tj

from . import FLEX_DT_MAX, PaperConfig
from .common import integrators, timed_adams, timed_simulate, trajectory

#: Estimated outer-loop rate above which a run is warned about before it starts: with the
#: default cap of 50 outer iterations, 8-element runs at rates 0.85–0.90 failed within 10 ms,
#: at 0.78 they passed with 25 iterations per step (measured, h = 1.2e-4…1.45e-4 s).
FLEX_RATE_WARN = 0.75

#: Save interval of the flexible runs (s): every ~1 ms.
FLEX_SAVE_INTERVAL = 1e-3


# The post-processing, compiled: `eqx.filter_jit` compiles each once per model shape, and the
# persistent compilation cache (when enabled) keeps them. (The `tj.*` post-processing
# functions evaluated op by op cost more than the short runs.)


@eqx.filter_jit
def _stiffness_and_mass(model, q):
    return jax.hessian(model.strain_energy)(q), model.mass_matrix(q)


@eqx.filter_jit
def _outputs(model, sol):
    return dict(
        E=tj.energies(model, sol),
        R=tj.constraint_residuals(model, sol),
        area_ratio=tj.area_ratio(model, sol.q, xi=0.0),
        delta=tj.midpoint_deflection(model, sol.q, normal=(0.0, 1.0, 0.0)),
        tip=tj.beam_position(model, sol.q, 1.0),
    )


@eqx.filter_jit
def _points(model, q, xs):  # xs: a tuple of floats, static
    return jnp.stack([tj.beam_position(model, q, s) for s in xs], axis=-2)


def highest_frequency(model) -> float:
    """Highest natural frequency (rad/s) of the beam linearized at q0, from the strain-energy
    Hessian and the (constant) mass matrix of the free mesh: by the Rayleigh quotient it bounds
    the pinned beam's from above (and equals it to 4 digits here; the joint only removes the
    rigid translations)."""
    import scipy.linalg

    K, M = (np.asarray(a) for a in _stiffness_and_mass(model, model.q0))
    n = K.shape[0]
    w2 = scipy.linalg.eigh(0.5 * (K + K.T), 0.5 * (M + M.T), eigvals_only=True,
                           subset_by_index=[n - 1, n - 1])  # fmt: skip
    return float(np.sqrt(max(w2[0], 0.0)))


def _flex_outputs(model, sol):
    """Energies, constraint residuals, the area ratio at the joint (xi = 0), the signed
    mid-point deflection (normal +y) and the tip position at the saved times, as NumPy."""
    out = _outputs(model, trajectory(sol))
    return {k: {kk: np.asarray(vv) for kk, vv in v.items()} if isinstance(v, dict)
            else np.asarray(v) for k, v in out.items()}  # fmt: skip


def _beam_points(model, q, xs):
    """Beam centreline points r(ξ) by `tj.beam_position` at the fractions `xs` of the length,
    for q of shape (n,) or (S, n): returns (len(xs), 3) or (S, len(xs), 3)."""
    return np.asarray(_points(model, jnp.asarray(q), tuple(float(s) for s in xs)))


def example_flexible_pendulum(cfg: PaperConfig) -> dict:
    """Section 6, second example (Figs. 4–7): the rigid pendulum's bar made flexible
    (E = 2e7 N/m², ν = 0.3), meshed with 6 and 8 fully parameterized ANCF beam elements, on a
    spherical joint at node 0, released from the horizontal. Runs 6 and 8 elements with
    Newmark, 8 with HHT α = −0.1, and 8 with the paper's second method, the explicit Adams
    predictor–corrector (`tj.Adams`, adaptive, rtol = atol = `cfg.adams_tol`; the
    joint's constraint is linear, so the partition chosen at t0 holds). Writes
    fig4_area_ratio.png, fig5_area_ratio_methods.png, fig6_midpoint_measure.png,
    fig7_midpoint_deflection.png and fig_flex_energy_balance.png; returns this example's
    section of results.json."""
    params = dict(length=0.4, width=0.02, height=0.02, density=7800.0, young=2e7, poisson=0.3,
                  g=9.81)  # fmt: skip
    mass = params["density"] * params["length"] * params["width"] * params["height"]
    mgl2 = mass * params["g"] * params["length"] / 2  # potential energy released at the bottom
    every = max(1, round(FLEX_SAVE_INTERVAL / cfg.flex_dt))
    methods = {key: (label, integrator) for key, label, integrator in integrators()}
    plan = [(6, "newmark"), (8, "newmark"), (8, "hht_alpha_-0.1")]

    models, omega_max, runs, curves = {}, {}, {}, {}
    mesh_info = {}
    for n_el, mkey in plan:
        if n_el not in models:
            models[n_el] = model = tj.scenes.flexible_pendulum(n_elements=n_el, element="beam",
                                                               **params)  # fmt: skip
            omega_max[n_el] = highest_frequency(model)
            mesh = model.meshes[0]
            mesh_info[n_el] = dict(
                n_coordinates=model.n_coordinates, n_constraints=model.n_constraints,
                quadrature=list(mesh.quadrature), poisson_remedy=mesh.poisson_remedy,
            )  # fmt: skip
        model = models[n_el]
        label, integrator = methods[mkey]
        key = f"beam{n_el}_{mkey}"
        # The paper's method: the fixed-point outer loop, whose rate is reported below.
        solver = tj.TLISMNI(integrator=integrator, outer=tj.FixedPoint())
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
            sol, t_compile, t_run = timed_simulate(
                model, solver, cfg.t0, cfg.flex_t1, cfg.flex_dt, saveat=tj.SaveAt(steps=every)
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
            steps_accepted=int(sol.stats["num_steps"]),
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
            n_steps=int(sol.stats["num_steps"]),
            n_saved=len(ts),
            save_every_steps=every,
            compile_time_s=t_compile,
            run_time_s=t_run,
            run_time_per_step_ms=1e3 * t_run / int(sol.stats["num_steps"]),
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
        "tlismni_jax.Adams, adaptive step and order, rtol = atol = adams_tol, saved "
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
    label = f"8 elements, explicit Adams PECE (adaptive, tol {cfg.adams_tol:g})"
    m = {"label": label, "n_elements": 8, "method": "adams", "tolerance": cfg.adams_tol,
         "integrator": f"Adams(), PIDController(rtol=atol={cfg.adams_tol:g})",
         **mesh_info}  # fmt: skip
    runs["beam8_adams"] = m
    n_steps = max(1, round((cfg.flex_t1 - cfg.t0) / cfg.flex_dt))
    ref = curves.get("beam8_newmark")
    ts = ref["ts"] if ref is not None else cfg.t0 + cfg.flex_dt * np.arange(0, n_steps + 1,
                                                                             every)  # fmt: skip
    try:
        sol, t_compile, t_run = timed_adams(model, cfg.t0, cfg.flex_t1,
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
        steps_accepted=int(sol.stats["num_steps"]),
        steps_rejected=int(sol.stats["num_rejected_steps"]),
        force_evaluations=int(sol.stats["num_force_evaluations"]),
        order_final=int(sol.stats["order"]),
        n_steps=int(sol.stats["num_steps"]),
        mean_step_s=(ts[-1] - ts[0]) / int(sol.stats["num_steps"]),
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
