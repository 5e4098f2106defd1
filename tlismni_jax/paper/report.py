"""The summary tables `tlismni paper` prints: one for the rigid pendulum's methods, one for
the flexible pendulum's runs."""

from __future__ import annotations

import sys

from .._records import fmt


def print_summary(results, file=None):
    file = sys.stdout if file is None else file
    cols = [
        ("method", 34, lambda m: m.get("label", "")),
        ("T err", 10, lambda m: fmt(m.get("period_rel_error"), ".2e")),
        ("z err m", 8, lambda m: fmt(m.get("cg_z_max_deviation_from_reference_m"), ".1e")),
        ("max|dE| J", 10, lambda m: fmt(m.get("energy_error_max_J"), ".2e")),
        ("/mgL/2", 9, lambda m: fmt(m.get("energy_error_rel_mgL2"), ".1e")),
        ("res pos", 9, lambda m: fmt(m.get("constraint_residual_max", {}).get("position"),
                                      ".1e")),  # fmt: skip
        ("res vel", 9, lambda m: fmt(m.get("constraint_residual_max", {}).get("velocity"),
                                      ".1e")),  # fmt: skip
        ("res acc", 9, lambda m: fmt(m.get("constraint_residual_max", {}).get("acceleration"),
                                      ".1e")),  # fmt: skip
        ("outer", 6, lambda m: fmt(m.get("outer_iterations_mean"), ".2f")),
        ("inner", 6, lambda m: fmt(m.get("inner_iterations_mean"), ".2f")),
        ("inner*", 6, lambda m: fmt(m.get("inner_iterations_mean_without_predictor"), ".2f")),
        ("steps", 6, lambda m: fmt(m.get("n_steps"), "d")),
        ("rej", 4, lambda m: fmt(m.get("steps_rejected"), "d")),
        ("evals", 6, lambda m: fmt(m.get("force_evaluations"), "d")),
        ("compile", 8, lambda m: fmt(m.get("compile_time_s"), ".2f")),
        ("run s", 7, lambda m: fmt(m.get("run_time_s"), ".3f")),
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
        ("hω_max", 6, lambda k, m: fmt(m.get("h_omega_max"), ".2f")),
        ("max|dE| J", 9, lambda k, m: fmt(m.get("energy_error_max_J"), ".2e")),
        ("/mgL/2", 8, lambda k, m: fmt(m.get("energy_error_rel_mgL2"), ".1e")),
        ("res max", 8, lambda k, m: fmt(max(m["constraint_residual_max"].values(), default=None)
                                         if "constraint_residual_max" in m else None, ".1e")),
        ("outer", 5, lambda k, m: fmt(m.get("outer_iterations_mean"), ".1f")),
        ("max", 3, lambda k, m: fmt(m.get("outer_iterations_max"), "d")),
        ("inner", 5, lambda k, m: fmt(m.get("inner_iterations_mean"), ".1f")),
        ("steps", 6, lambda k, m: fmt(m.get("n_steps"), "d")),
        ("rej", 4, lambda k, m: fmt(m.get("steps_rejected"), "d")),
        ("evals", 7, lambda k, m: fmt(m.get("force_evaluations"), "d")),
        ("|δ|max mm", 9, lambda k, m: fmt(None if "midpoint_deflection_max_abs_m" not in m
                                           else 1e3 * m["midpoint_deflection_max_abs_m"],
                                           ".3f")),
        ("dA/A min", 8, lambda k, m: fmt(m.get("area_ratio_min"), ".5f")),
        ("dA/A max", 8, lambda k, m: fmt(m.get("area_ratio_max"), ".5f")),
        ("compile", 7, lambda k, m: fmt(m.get("compile_time_s"), ".2f")),
        ("run s", 7, lambda k, m: fmt(m.get("run_time_s"), ".2f")),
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
