"""The `tlismni` command line, run in-process through `main` (JAX compiles are shared).

The `paper` run is short and is made once per module: the rigid pendulum to t1 = 1.4 s with
h = 4 ms (350 steps; both zero crossings of the CG x coordinate, at T/4 ≈ 0.306 s and
3T/4 ≈ 0.917 s, are inside), the flexible pendulum to 20 ms with h = 1e-4 s (200 steps, saved
every 1 ms; about a third of the first bending period 2π/28 rad/s ≈ 0.22 s). Each example
also runs the explicit Adams baseline (`tj.Adams()` under a `diffrax.PIDController`, rtol =
atol = 3e-7): on the rigid pendulum with the partition chosen afresh every step, on the
8-element beam.

CI runs the command end to end with its rigid example only (`paper_rigid`: three programs of
the 7-coordinate pendulum); the full run, whose flexible example compiles four programs of
the 6- and 8-element beams, is the slow variant (`paper`). The flexible example's physics
runs in CI on the 4-element beam of tests/test_ancf.py (energy, constraints, the joint's area
ratio, the mid-point deflection and the tip in early free fall).
"""

import contextlib
import io
import json
import subprocess
import sys

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import tlismni_jax as tj  # noqa: E402
from tlismni_jax import cli  # noqa: E402
from tlismni_jax import paper as paper_examples  # noqa: E402
from tlismni_jax._records import jsonable  # noqa: E402
from tlismni_jax.paper import ADAMS_TOL, FLEX_DT_MAX, PaperConfig, flexible, rigid  # noqa: E402
from tlismni_jax.paper.report import print_summary  # noqa: E402

DT, T1 = 4e-3, 1.4
FLEX_DT, FLEX_T1 = 1e-4, 0.02
FLEX_RUNS = ("beam6_newmark", "beam8_newmark", "beam8_hht_alpha_-0.1")  # TLISMNI
ADAMS_RUN = "beam8_adams"
FLEX_FIGURES = ["fig4_area_ratio.png", "fig5_area_ratio_methods.png", "fig6_midpoint_measure.png",
                "fig7_midpoint_deflection.png", "fig_flex_energy_balance.png"]  # fmt: skip
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run_paper(out, examples=None):
    """`tlismni paper` into `out`, with only the named examples when `examples` is given:
    (out, results.json, stdout)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), pytest.MonkeyPatch.context() as mp:
        if examples is not None:
            every = paper_examples._examples
            mp.setattr(paper_examples, "_examples",
                       lambda: [(name, fn) for name, fn in every() if name in examples])
        code = cli.main(["paper", "--out", str(out), "--t1", str(T1), "--dt", str(DT),
                         "--flex-t1", str(FLEX_T1), "--flex-dt", str(FLEX_DT)])  # fmt: skip
    assert code == 0
    return out, json.loads((out / "results.json").read_text(encoding="utf-8")), buf.getvalue()


@pytest.fixture(scope="module")
def paper_rigid(tmp_path_factory):
    out, results, text = _run_paper(tmp_path_factory.mktemp("paper_rigid"), ["rigid_pendulum"])
    assert list(results["examples"]) == ["rigid_pendulum"]
    return out, results, text


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    out, results, text = _run_paper(tmp_path_factory.mktemp("paper"))
    assert list(results["examples"]) == ["rigid_pendulum", "flexible_pendulum"]
    return out, results, text


def test_paper_writes_figures_and_results(paper_rigid):
    out, results, _ = paper_rigid
    for name in ("fig2_cg_vertical.png", "fig3_energy_balance.png"):
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, name
    assert set(results["machine"]) >= {"processor", "cpu_count", "jax_devices"}
    sec = results["examples"]["rigid_pendulum"]
    assert sec["figures"] == ["fig2_cg_vertical.png", "fig3_energy_balance.png"]
    assert sec["period_exact_s"] == pytest.approx(tj.scenes.rigid_pendulum_period())
    assert set(sec["methods"]) == {"newmark", "hht_alpha_-0.1", "adams"}
    assert sec["adams_tol"] == ADAMS_TOL == 3e-7


@pytest.mark.parametrize("method", ["newmark", "hht_alpha_-0.1"])
def test_paper_accuracy(paper_rigid, method):
    sec = paper_rigid[1]["examples"]["rigid_pendulum"]
    m = sec["methods"][method]
    assert "error" not in m
    assert m["n_steps"] == round(T1 / DT)
    # Period: both integrators are second order and lengthen the period. For the trapezoidal
    # rule on a linear oscillator the relative period error is (ωh)²/12; with the bar's
    # ω = √(m g d / I_O) ≈ 6.06 rad/s and h = 4 ms that is 4.9e-5, and the large-amplitude
    # swing measures 6.4e-5 (Newmark) and 7.9e-5 (HHT α = −0.1, whose damping adds an O(α h²)
    # term). 2e-4 leaves a factor ~2.5 (the Hermite crossing error, O(h⁴), is ~1e-9).
    assert 0 < m["period_rel_error"] < 2e-4
    assert m["period_s"] == pytest.approx(2 * np.diff(m["x_zero_crossings_s"])[0])
    # Energy: bounded O(h²) oscillation for the trapezoidal rule (measured 7.9e-5 of m g L/2),
    # slow O(h²)-small dissipation for HHT (1.3e-4).
    assert m["energy_error_rel_mgL2"] < 5e-4
    assert m["energy_error_max_J"] == pytest.approx(
        m["energy_error_rel_mgL2"] * sec["parameters"]["m_g_L_over_2_J"])
    # Constraints hold to the inner tolerance (1e-12) and round-off at all three levels.
    res = m["constraint_residual_max"]
    assert res["position"] < 1e-11 and res["velocity"] < 1e-11 and res["acceleration"] < 1e-11
    assert 1 <= m["outer_iterations_mean"] < 10
    assert m["inner_iterations_mean"] >= 1 and m["inner_iterations_mean_without_predictor"] >= 1
    assert m["compile_time_s"] >= 0 and m["run_time_s"] > 0
    # Counts: fixed steps, none rejected; one eq.-5 solve per outer iteration.
    assert m["steps_accepted"] == m["n_steps"] and m["steps_rejected"] == 0
    assert m["force_evaluations"] == pytest.approx(m["outer_iterations_mean"] * m["n_steps"])
    # CG height against the plane 1-DOF reference: the O(h²) phase error of the swing,
    # measured 8.8e-5 m (Newmark) and 1.1e-4 m (HHT) at h = 4 ms over 1.4 s.
    assert m["cg_z_max_deviation_from_reference_m"] < 3e-4


def test_paper_adams_rigid(paper_rigid):
    """The explicit Adams baseline on the 3-D pendulum (Fig. 2's triangles): adaptive,
    rtol = atol = 3e-7, the partition chosen afresh every step."""
    sec = paper_rigid[1]["examples"]["rigid_pendulum"]
    m, newmark = sec["methods"]["adams"], sec["methods"]["newmark"]
    assert "error" not in m
    # CG height against the plane 1-DOF ODE (scipy at 1e-12): measured 3.6e-6 m over 1.4 s
    # (6.4e-6 over 2 s, where TLISMNI at h = 1 ms gives 8.1e-6: the tolerance was chosen for
    # that match). 2e-5 m leaves a factor 5; at this coarse h = 4 ms TLISMNI's O(h²) error is
    # 16x larger than it is at 1 ms, so Adams must be the more accurate run here.
    err = m["cg_z_max_deviation_from_reference_m"]
    assert err < 2e-5 and err < newmark["cg_z_max_deviation_from_reference_m"]
    # Period from the two zero crossings: a time error of ~err / (CG speed at the bottom,
    # ω d ≈ 1.2 m/s) ≈ 3e-6 s, 2.5e-6 of T; measured −3.1e-6 relative. Bound 2e-5.
    assert abs(m["period_rel_error"]) < 2e-5
    assert m["period_s"] == pytest.approx(2 * np.diff(m["x_zero_crossings_s"])[0])
    # Energy: not conserved by construction, but the local errors are held to the tolerance:
    # measured 7.4e-6 of m g L/2 (TLISMNI's trapezoidal rule here: 7.9e-5). Bound 5e-5.
    assert m["energy_error_rel_mgL2"] < 5e-5
    # The saved states are completed on the constraints (inner tolerance 1e-12, round-off).
    res = m["constraint_residual_max"]
    assert res["position"] < 1e-11 and res["velocity"] < 1e-11 and res["acceleration"] < 1e-11
    # Counts: each attempt evaluates its predictor, and its corrector when the error test
    # passes (a smooth run: no failed Newton solve), plus the evaluation at t0. The
    # partition changes at each bottom of the swing, T/4 ≈ 0.31 s and 3T/4 ≈ 0.92 s.
    acc, rej = m["steps_accepted"], m["steps_rejected"]
    assert acc == m["n_steps"] >= 1 and rej >= 0
    assert m["force_evaluations"] == 1 + 2 * acc + rej
    assert m["repartitions"] == 2 and 1 <= m["order_final"] <= 12
    assert m["compile_time_s"] >= 0 and m["run_time_s"] > 0


def test_paper_prints_summary(paper_rigid):
    text = paper_rigid[2]
    assert "rigid_pendulum" in text and "Newmark" in text and "HHT" in text
    assert "T err" in text and "results.json" in text
    assert "explicit Adams PECE, tol 3e-07" in text and "evals" in text and "z err" in text


@pytest.mark.slow
def test_paper_flexible_writes_figures_and_results(paper):
    out, results, _ = paper
    for name in FLEX_FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, name
    assert results["settings"]["flex_dt"] == FLEX_DT and results["settings"]["flex_t1"] == FLEX_T1
    sec = results["examples"]["flexible_pendulum"]
    assert sec["figures"] == FLEX_FIGURES
    assert (sec["t0"], sec["t1"], sec["dt"]) == (0.0, FLEX_T1, FLEX_DT)
    assert sec["save_interval_s"] == pytest.approx(1e-3)
    p = sec["parameters"]
    assert (p["young"], p["poisson"], p["element"], p["n_elements"]) == (2e7, 0.3, "beam", [6, 8])
    assert p["mass_kg"] == pytest.approx(7800 * 0.4 * 0.02 * 0.02)
    assert p["m_g_L_over_2_J"] == pytest.approx(p["mass_kg"] * 9.81 * 0.2)
    assert list(sec["runs"]) == [*FLEX_RUNS, ADAMS_RUN]
    keys = {"label", "integrator", "n_elements", "n_coordinates", "n_constraints", "quadrature",
            "poisson_remedy", "omega_max_rad_s", "h_omega_max", "outer_rate_estimate",
            "energy_error_max_J", "energy_error_rel_mgL2", "constraint_residual_max",
            "outer_iterations_mean", "outer_iterations_max", "inner_iterations_mean",
            "inner_iterations_max", "n_steps", "compile_time_s", "run_time_s",
            "midpoint_deflection_max_abs_m", "area_ratio_min", "area_ratio_max",
            "tip_position_t1_m", "figures"}  # fmt: skip
    for key in FLEX_RUNS:
        m = sec["runs"][key]
        assert keys <= set(m), (key, keys - set(m))
        assert "error" not in m and "warning" not in m, key
        n_el = m["n_elements"]
        # 3-D fully parameterized beam: 12 coordinates per node, spherical joint: 3 equations.
        assert (m["n_coordinates"], m["n_constraints"]) == (12 * (n_el + 1), 3)
        assert m["poisson_remedy"] == "centerline" and m["quadrature"] == [5, 3, 3]
        assert set(m["figures"]) <= set(FLEX_FIGURES) and m["figures"]
    # Every figure shows at least one run; Fig. 5 compares the two methods on 8 elements.
    shown = {f for m in sec["runs"].values() for f in m["figures"]}
    assert shown == set(FLEX_FIGURES)
    assert "fig5_area_ratio_methods.png" in sec["runs"]["beam8_hht_alpha_-0.1"]["figures"]
    assert sec["runs"][ADAMS_RUN]["figures"] == ["fig5_area_ratio_methods.png",
                                                  "fig7_midpoint_deflection.png"]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("run", FLEX_RUNS)
def test_paper_flexible_physics(paper, run):
    sec = paper[1]["examples"]["flexible_pendulum"]
    m, mgl2 = sec["runs"][run], sec["parameters"]["m_g_L_over_2_J"]
    assert m["n_steps"] == round(FLEX_T1 / FLEX_DT) and m["n_saved"] == 21
    # Outer loop: the fixed-point rate is ≈ (1+α)β(hω_max)² with ω_max ≈ 1.28e4 (6 el.) and
    # 1.36e4 rad/s (8 el.): 0.41, 0.46 (Newmark), 0.50 (HHT) at h = 1e-4 s, so ~25 iterations
    # take an O(1) increment below the 1e-8 tolerance (measured at most 13-15); the cap is 50.
    assert 1.2e4 < m["omega_max_rad_s"] < 1.45e4
    assert m["h_omega_max"] < 2 and m["outer_rate_estimate"] < 0.55
    assert 1 <= m["outer_iterations_mean"] <= m["outer_iterations_max"] <= 25
    assert m["outer_iterations_max"] < m["max_outer_iterations"]
    # Counts: fixed steps, none rejected; one eq.-5 solve per outer iteration.
    assert m["steps_accepted"] == m["n_steps"] and m["steps_rejected"] == 0
    assert m["force_evaluations"] == pytest.approx(m["outer_iterations_mean"] * m["n_steps"])
    assert m["inner_iterations_max"] < m["max_inner_iterations"]
    # Energy: no dissipation (Newmark) or only HHT's O(h²)-small damping of the vibrations. By
    # 20 ms the bar exchanges 0.022 J of potential energy; the trapezoidal rule's error
    # ~(ω₁h)²·U with ω₁ ≈ 28 rad/s and U ≈ 8e-4 J is ~6e-9 J ≈ 3e-9 m g L/2. Measured 1.1e-10
    # (Newmark) and 3.1e-9 (HHT) of m g L/2; 1e-7 leaves a factor 30.
    assert m["energy_error_rel_mgL2"] < 1e-7
    assert m["energy_error_max_J"] == pytest.approx(m["energy_error_rel_mgL2"] * mgl2)
    assert 0 < m["strain_energy_max_J"] < 0.05 * mgl2
    # Constraints: the spherical joint fixes node 0's position coordinates, a linear
    # constraint, so all three levels hold to round-off (measured exactly 0), far below the
    # inner tolerance 1e-12.
    res = m["constraint_residual_max"]
    assert res["position"] < 1e-12 and res["velocity"] < 1e-12 and res["acceleration"] < 1e-12
    # Area ratio at the joint (Nanson): starts at exactly 1 (undeformed). The joint section
    # carries a reaction of the order of the bar's weight m g = 12 N over A = 4e-4 m², i.e.
    # σ ≲ 3e4 Pa and strains ≲ σ/E = 1.5e-3; with ν = 0.3 the area changes by ≲ 1e-3.
    # Measured: contraction to 1 − 4.0e-5 (6 and 8 elements, both methods).
    assert 1 - 1e-3 < m["area_ratio_min"] < 1 - 1e-6
    assert 1 - 1e-12 < m["area_ratio_max"] < 1 + 1e-6
    # Mid-point deflection: just after release the beam away from the joint is in free fall,
    # end B at g and the chord's mid-point at g/2, so the material mid-point leaves the chord
    # at g/2: δ ≈ g t²/4 = 0.98 mm at 20 ms, below the chord (δ > 0 along y × chord). The
    # joint's bending wave slows this only later (a quarter of the first bending period is
    # 56 ms). Measured 1.08 mm (ratio 1.10); the band ±50 % catches a wrong sign, a wrong
    # unit or a wrong material point.
    ratio = m["midpoint_deflection_t1_m"] / (9.81 * FLEX_T1**2 / 4)
    assert 0.5 < ratio < 1.5
    assert m["midpoint_deflection_max_abs_m"] == pytest.approx(m["midpoint_deflection_t1_m"])
    # The tip stays at the bar's length from the joint: axial strain ≲ 1e-4 here and the chord
    # shortens by ~(8/3)δ²/L ≈ 8e-6 m from bending (measured |r_tip| − L = −3e-6 m).
    tip = np.asarray(m["tip_position_t1_m"])
    assert abs(np.linalg.norm(tip) - 0.4) < 4e-5
    assert tip[2] < 0 and abs(tip[1]) < 1e-12  # it falls (−z) and stays in the x–z plane
    assert m["compile_time_s"] >= 0 and m["run_time_s"] > 0


@pytest.mark.slow
def test_paper_flexible_meshes_and_methods_agree(paper):
    runs = paper[1]["examples"]["flexible_pendulum"]["runs"]
    nm, hht, nm6 = runs["beam8_newmark"], runs["beam8_hht_alpha_-0.1"], runs["beam6_newmark"]
    # Newmark and HHT α = −0.1 are both second order; over 20 ms at h = 1e-4 s they differ by
    # O(α h²) on the motion (measured: tip 9e-9 m, δ 9e-9 m apart, 1e-5 relative). 1e-6 m.
    assert np.allclose(nm["tip_position_t1_m"], hht["tip_position_t1_m"], atol=1e-6)
    assert nm["midpoint_deflection_t1_m"] == pytest.approx(hht["midpoint_deflection_t1_m"],
                                                           rel=1e-3)  # fmt: skip
    # 6 against 8 elements: mesh error of the smooth early deflection (measured 0.4 % in δ,
    # 2e-5 m at the tip, which the coarser mesh makes fall slightly faster); 5 % and 1e-4 m.
    assert nm6["midpoint_deflection_t1_m"] == pytest.approx(nm["midpoint_deflection_t1_m"],
                                                            rel=0.05)  # fmt: skip
    assert np.allclose(nm6["tip_position_t1_m"], nm["tip_position_t1_m"], atol=1e-4)
    # HHT dissipates: its energy error exceeds the trapezoidal rule's.
    assert hht["energy_error_max_J"] > nm["energy_error_max_J"]


@pytest.mark.slow
def test_paper_flexible_adams(paper):
    """The explicit Adams baseline on the 8-element beam (Figs. 5 and 7's triangles)."""
    sec = paper[1]["examples"]["flexible_pendulum"]
    m, nm = sec["runs"][ADAMS_RUN], sec["runs"]["beam8_newmark"]
    mgl2 = sec["parameters"]["m_g_L_over_2_J"]
    assert "error" not in m and m["n_saved"] == 21 and m["n_coordinates"] == 108
    # No exact reference: Adams and TLISMNI must agree. TLISMNI's own methods differ by
    # 9e-9 m at the tip (Newmark vs HHT); Adams against Newmark, measured: tip 7.0e-8 m,
    # δ 6.2e-8 m, area ratio 1.6e-8. Bounds 1e-6 (as for Newmark vs HHT above).
    d = m["difference_from_beam8_newmark"]
    assert d["tip_position_max_m"] < 1e-6 and d["midpoint_deflection_max_m"] < 1e-6
    assert d["area_ratio_max"] < 1e-6
    assert m["midpoint_deflection_t1_m"] == pytest.approx(nm["midpoint_deflection_t1_m"],
                                                          rel=1e-3)  # fmt: skip
    # Energy held by the error control (measured 1.0e-8 of m g L/2; the bound of the
    # TLISMNI runs above, 1e-7); the linear joint constraint holds to round-off.
    assert m["energy_error_rel_mgL2"] < 1e-7
    assert m["energy_error_max_J"] == pytest.approx(m["energy_error_rel_mgL2"] * mgl2)
    res = m["constraint_residual_max"]
    assert res["position"] < 1e-12 and res["velocity"] < 1e-12 and res["acceleration"] < 1e-12
    # The explicit method's step is set by the beam's highest (axial) mode, not by the
    # tolerance: the same tolerance takes 12 ms steps on the rigid pendulum, here the mean
    # step is 4.3e-5 s, h·ω_max ≈ 0.59 (measured). Beyond h·ω_max ~ 1 the PECE pair is
    # unstable on these undamped modes; a mean above 2 would mean the highest mode is not
    # resolved, below 0.1 that the step control wastes steps.
    assert 0.1 < m["mean_step_s"] * nm["omega_max_rad_s"] < 2
    assert m["mean_step_s"] == pytest.approx(FLEX_T1 / m["n_steps"])
    # Counts: predictor per attempt, corrector per passed error test, one at t0.
    acc, rej = m["steps_accepted"], m["steps_rejected"]
    assert acc == m["n_steps"] and m["force_evaluations"] == 1 + 2 * acc + rej
    assert m["compile_time_s"] >= 0 and m["run_time_s"] > 0


@pytest.mark.slow
def test_paper_flexible_prints_summary(paper):
    text = paper[2]
    assert "== flexible_pendulum" in text and "hω_max" in text and "|δ|max mm" in text
    for run in (*FLEX_RUNS, ADAMS_RUN):
        assert run in text
    assert ", ".join(FLEX_FIGURES) in text
    assert "beam8_adams − beam8_newmark: tip" in text


def test_paper_flexible_warns_and_records_failures(tmp_path, capsys, monkeypatch):
    # The simulations and the frequency analysis are stubbed out: this runs the example's
    # bookkeeping only (and builds its two models). A pretended ω_max = 2e4 rad/s puts h·ω_max
    # at 2 (h = 1e-4 s): estimated outer-loop rates (1+α)β(hω)² of 1.0 (Newmark) and
    # 0.9·0.3025·4 = 1.089 (HHT α = −0.1), above the warning threshold; every simulation then
    # fails and each run records its error, like the rigid example, and no figure is drawn.
    def failing(*a, **k):
        raise tj.SimulationError(tj.RESULTS.outer_max_iterations, 7, 7e-4)

    monkeypatch.setattr(flexible, "highest_frequency", lambda model: 2.0e4)
    monkeypatch.setattr(flexible, "timed_simulate", failing)
    monkeypatch.setattr(flexible, "timed_adams", failing)
    cfg = PaperConfig(out=tmp_path, flex_dt=FLEX_DT, flex_t1=FLEX_T1)
    sec = jsonable(flexible.example_flexible_pendulum(cfg))
    err = capsys.readouterr().err
    assert sec["figures"] == [] and not list(tmp_path.iterdir())
    rates = {"beam6_newmark": 1.0, "beam8_newmark": 1.0, "beam8_hht_alpha_-0.1": 1.089}
    for key, m in sec["runs"].items():
        assert "outer loop" in m["error"] and "step 7" in m["error"], key
        assert m["figures"] == []
        if key == ADAMS_RUN:  # no outer loop, no warning
            assert "warning" not in m and "outer_rate_estimate" not in m
            continue
        assert m["outer_rate_estimate"] == pytest.approx(rates[key])
        assert "--flex-dt <=" in m["warning"] and f"flexible pendulum {key}: " in err
    buf = io.StringIO()
    print_summary({"examples": {"flexible_pendulum": sec}}, file=buf)
    assert buf.getvalue().count("FAILED: ") == 4


def test_paper_flex_dt_too_large_exits_2(tmp_path, capsys):
    # h·ω_max ≥ 2 for the 8-element beam beyond 1.47e-4 s: the outer loop cannot converge,
    # so the command refuses before running anything (nothing is written).
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        cli.main(["paper", "--out", str(out), "--flex-dt", "2e-4"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--flex-dt" in err and "h·ω_max < 2" in err
    assert not out.exists()


def test_pendulum_period_from_hermite_crossings():
    # x = cos(2π t / T) crosses zero at T/4 and 3T/4; with exact slopes the cubic Hermite
    # interpolant locates them to O(h⁴) — far below the linear interpolant's O(h²).
    T, h = 1.2231, 0.05
    ts = np.arange(0.0, 1.4, h)
    w = 2 * np.pi / T
    period, c = rigid.pendulum_period(ts, np.cos(w * ts), -w * np.sin(w * ts))
    assert c[:2] == pytest.approx([T / 4, 3 * T / 4], abs=1e-5)
    assert period == pytest.approx(T, rel=1e-5)
    # Too short a run for two crossings: no period.
    short = ts[ts < 0.6]
    assert rigid.pendulum_period(short, np.cos(w * short), -w * np.sin(w * short))[0] is None


def test_simulate_writes_npz_without_pickle(tmp_path, capsys):
    out = tmp_path / "run.npz"
    # 100 steps: the progress bar's 20 chunks are all 5 steps long, one compilation.
    code = cli.main(["simulate", "rigid_pendulum", "--t1", "0.4", "--dt", "4e-3", "--every", "5",
                     "--out", str(out)])  # fmt: skip
    assert code == 0
    assert str(out) in capsys.readouterr().out
    with np.load(out, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    S, N = 1 + 100 // 5, 100
    n, m = 7, 4
    assert data["ts"].shape == (S,) and data["ts"][-1] == pytest.approx(0.4)
    for k, shape in [("q", (S, n)), ("qd", (S, n)), ("qdd", (S, n)), ("lam", (S, m)),
                     ("outer_iterations", (N,)), ("inner_iterations", (N,))]:  # fmt: skip
        assert data[k].shape == shape, k
    for k in ("kinetic", "potential", "total", "residual_position", "residual_velocity",
              "residual_acceleration"):  # fmt: skip
        assert data[k].shape == (S,) and np.all(np.isfinite(data[k])), k
    assert list(data["coordinate_names"]) == tj.scenes.rigid_pendulum().coordinate_names()
    assert data["coordinate_names"].dtype.kind == "U"
    assert np.max(np.abs(data["total"] - data["total"][0])) < 1e-3
    assert np.max(data["residual_position"]) < 1e-11
    # the run's settings, recorded as JSON and read back as a dict
    settings = tj.load_results(out)["settings"]
    assert settings["scene"] == "rigid_pendulum" and settings["scene_params"]["length"] == 0.4
    assert (settings["dt"], settings["t0"], settings["t1"], settings["every"]) == (4e-3, 0, 0.4, 5)
    assert settings["rtol"] == settings["atol"] == 1e-8 and settings["integrator"] == "newmark"
    assert settings["solver"].startswith("TLISMNI(")
    assert settings["package_version"] == tj.__version__


def test_unknown_scene_lists_available(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["simulate", "no_such_scene", "--out", str(tmp_path / "x.npz")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "no_such_scene" in err
    for name in tj.scenes.SCENES:
        assert name in err
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize(
    "args",
    [["--dt", "-1"], ["--t0", "1", "--t1", "0.5"], ["--integrator", "hht", "--alpha", "0.5"],
     ["--every", "0"]],  # fmt: skip
)
def test_simulate_bad_arguments_exit_2(tmp_path, capsys, args):
    with pytest.raises(SystemExit) as e:
        cli.main(["simulate", "rigid_pendulum", "--out", str(tmp_path / "x.npz"), *args])
    assert e.value.code == 2
    assert "error" in capsys.readouterr().err


def test_simulate_failure_exits_1(tmp_path, capsys, monkeypatch):
    def failing(*a, **k):
        raise tj.SimulationError(tj.RESULTS.outer_max_iterations, 3, 0.003)

    monkeypatch.setattr(tj, "simulate", failing)
    with pytest.raises(SystemExit) as e:
        cli.main(["simulate", "rigid_pendulum", "--out", str(tmp_path / "x.npz")])
    assert e.value.code == 1
    err = capsys.readouterr().err
    assert "outer loop" in err and "step 3" in err
    assert not (tmp_path / "x.npz").exists()


# ---- `tlismni fit` --------------------------------------------------------------------------

# A small identification: the planar cable pendulum with 2 elements (its outer loop needs
# dt <= 5e-4), 100 steps to 50 ms sampled every 10 steps (11 tip positions, 22 values), E from
# 1.5x the truth 2e7 N/m², noise σ = 1e-5 m (the default), seed 0.
FIT_ARGS = ["fit", "--fixed", "n_elements=2", "--dt", "5e-4", "--t1", "0.05", "--every", "10",
            "--fit", "young=3e7", "--truth", "young=2e7"]  # fmt: skip


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    out = tmp_path_factory.mktemp("fit")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = cli.main([*FIT_ARGS, "--out", str(out)])
    assert code == 0
    return out, json.loads((out / "fit.json").read_text(encoding="utf-8")), buf.getvalue()


def test_fit_recovers_young_and_writes_results(fitted):
    out, r, text = fitted
    for name in ("fit_trajectory.png", "fit_convergence.png"):
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, name
    s = r["setup"]
    assert s["scene"] == "flexible_pendulum" and s["observe"] == "tip"
    assert s["fixed"] == {"element": "planar_cable", "n_elements": 2}
    assert (s["dt"], s["t1"], s["every"], s["noise_m"], s["seed"]) == (5e-4, 0.05, 10, 1e-5, 0)
    assert r["n_samples"] == 11 and r["truth"] == {"young": 2e7}
    assert r["initial"] == {"young": 3e7} and r["converged"] is True
    assert 1 <= r["iterations"] < 50
    assert len(r["losses"]) == len(r["history"]["young"]) == r["iterations"] + 1
    assert r["history"]["young"][0] == 3e7 and r["history"]["young"][-1] == r["params"]["young"]
    # From the start loss, E → 1.5 E moves the 22 tip values by 5.3e-4 m (root sum of
    # squares), i.e. |∂y/∂ln E| ≈ 1.3e-3 m: σ = 1e-5 m of noise gives a Cramér-Rao standard
    # deviation of ln E of σ/|∂y/∂ln E| ≈ 0.8 %. Measured 0.66 % (seed 0); 3 % is ~4σ, and a
    # wrong gradient or a fit that stalls at the start (50 % off) fails it.
    rel = abs(r["params"]["young"] / 2e7 - 1)
    assert rel < 0.03 and r["relative_error"]["young"] == pytest.approx(rel)
    # The misfit falls from the start's by > 100x to the noise floor.
    assert r["losses"][-1] == r["loss"] < r["losses"][0] / 100
    assert r["compile_time_s"] > 0 and r["run_time_s"] > 0
    assert set(r["machine"]) >= {"processor", "cpu_count", "jax_devices"}
    assert "young" in text and "rel. error" in text and "converged" in text


def _fit_error(capsys, tmp_path, args):
    with pytest.raises(SystemExit) as e:
        cli.main(["fit", "--out", str(tmp_path / "out"), *args])
    assert e.value.code == 2
    assert not (tmp_path / "out").exists()
    return capsys.readouterr().err


@pytest.mark.parametrize(
    "args, fix",
    [([], "--fit NAME=GUESS"),
     (["--fit", "young=3e7", "--data", "x.npz", "--truth", "young=2e7"], "one or the other"),
     (["--fit", "yung=3e7"], "has no parameter yung; it takes n_elements, element, length"),
     (["--fit", "young"], "expected NAME=VALUE (e.g. young=2e7)"),
     (["--fit", "young=abc"], "young: 'abc' is not a number"),
     (["--fixed", "n_elements"], "expected NAME=VALUE"),
     (["--fit", "n_elements=3"], "hold it with --fixed n_elements=VALUE"),
     (["--fit", "young=3e7", "--fixed", "young=2e7"], "drop one"),
     (["--fit", "young=-1"], "guesses must be > 0"),
     (["--fit", "young=3e7", "--truth", "density=7000"], "give a truth only for --fit"),
     (["--fit", "damping=1e-4"], "synthetic data needs --truth damping=VALUE"),
     (["--fit", "young=3e7", "--fixed", "element=rope"], "cannot build flexible_pendulum")],
)  # fmt: skip
def test_fit_bad_arguments_exit_2(tmp_path, capsys, args, fix):
    assert fix in _fit_error(capsys, tmp_path, args)


def test_fit_bad_data_files_exit_2(tmp_path, capsys):
    np.savez(tmp_path / "ts_only.npz", ts=np.linspace(0, 0.05, 11))
    (tmp_path / "corrupt.npz").write_bytes(b"PK\x03\x04 not really a zip archive")
    for name, fix in [("ts_only.npz", "missing array(s) y (it has ts)"),
                      ("corrupt.npz", "cannot read it as an .npz archive"),
                      ("absent.npz", "cannot read it")]:  # fmt: skip
        err = _fit_error(capsys, tmp_path, ["--fit", "young=3e7", "--data", str(tmp_path / name)])
        assert fix in err, name


def test_fit_not_converged_exits_1(tmp_path, capsys, monkeypatch):
    # Measured data (no truth) and a stand-in for tj.fit that stops without converging: the
    # results are still written, the exit code is 1.
    start_loss, fix = 2e-3, "raise --max-iterations"
    ts, y = np.linspace(0.0, 0.05, 11), np.full((11, 2), 0.4)
    np.savez(tmp_path / "data.npz", ts=ts, y=y)
    result = tj.FitResult(
        params={"young": 2.9e7}, initial={"young": 3e7}, loss=1e-3,
        losses=np.array([start_loss, 1e-3]), history={"young": np.array([3e7, 2.9e7])},
        iterations=1, converged=False, message="stopped after 1 iterations without converging",
        compile_time=0.1, run_time=0.1, prediction=y, initial_prediction=y,
    )  # fmt: skip
    monkeypatch.setattr(tj, "fit", lambda *a, **k: result)
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        cli.main(["fit", "--fit", "young=3e7", "--dt", "5e-4", "--data", str(tmp_path / "data.npz"),
                  "--out", str(out)])  # fmt: skip
    assert e.value.code == 1
    assert fix in capsys.readouterr().err
    r = json.loads((out / "fit.json").read_text(encoding="utf-8"))
    assert r["converged"] is False and r["truth"] is None and r["relative_error"] is None
    assert r["losses"][0] == start_loss
    assert r["setup"]["data"] == str(tmp_path / "data.npz") and r["setup"]["t1"] == 0.05
    assert (out / "fit_trajectory.png").exists() and (out / "fit_convergence.png").exists()


def test_help(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "paper" in text and "simulate" in text and "fit" in text


def test_python_dash_m():
    # -X importtime lists every module imported (on stderr): the help imports neither the
    # commands' work, nor the paper's examples, nor matplotlib.
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "tlismni_jax.cli", "simulate",
                        "--help"], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "rigid_pendulum" in r.stdout
    imported = {line.rsplit("|", 1)[-1].strip() for line in r.stderr.splitlines()
                if line.startswith("import time:")}  # fmt: skip
    assert "tlismni_jax.paper" in imported  # its FLEX_DT_MAX, standard library only
    heavy = ("matplotlib", "tlismni_jax.paper.", "tlismni_jax._commands")
    assert not [m for m in imported if m.startswith(heavy)]


def test_scene_names_are_the_scenes():
    # the parser spells the scenes out (building it imports none); they must be SCENES'
    assert list(cli.SCENE_NAMES) == sorted(tj.scenes.SCENES)


def test_paper_help_names_the_largest_flex_dt(capsys):
    with pytest.raises(SystemExit):
        cli.main(["paper", "--help"])
    assert f"at most {FLEX_DT_MAX:g} " in " ".join(capsys.readouterr().out.split())
