"""The `tlismni` command line, run in-process through `main` (JAX compiles are shared).

The `paper` run is short (t1 = 1.4 s, h = 4 ms: 350 steps, both zero crossings of the CG x
coordinate at T/4 ≈ 0.306 s and 3T/4 ≈ 0.917 s are inside) and is made once per module.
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

DT, T1 = 4e-3, 1.4
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = cli.main(["paper", "--out", str(out), "--t1", str(T1), "--dt", str(DT)])
    assert code == 0
    return out, json.loads((out / "results.json").read_text(encoding="utf-8")), buf.getvalue()


def test_paper_writes_figures_and_results(paper):
    out, results, _ = paper
    for name in ("fig2_cg_vertical.png", "fig3_energy_balance.png"):
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, name
    assert set(results["machine"]) >= {"processor", "cpu_count", "jax_devices"}
    sec = results["examples"]["rigid_pendulum"]
    assert sec["figures"] == ["fig2_cg_vertical.png", "fig3_energy_balance.png"]
    assert sec["period_exact_s"] == pytest.approx(tj.scenes.rigid_pendulum_period())
    assert set(sec["methods"]) == {"newmark", "hht_alpha_-0.1"}


@pytest.mark.parametrize("method", ["newmark", "hht_alpha_-0.1"])
def test_paper_accuracy(paper, method):
    m = paper[1]["examples"]["rigid_pendulum"]["methods"][method]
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
        m["energy_error_rel_mgL2"] * paper[1]["examples"]["rigid_pendulum"]["parameters"][
            "m_g_L_over_2_J"]
    )
    # Constraints hold to the inner tolerance (1e-12) and round-off at all three levels.
    res = m["constraint_residual_max"]
    assert res["position"] < 1e-11 and res["velocity"] < 1e-11 and res["acceleration"] < 1e-11
    assert 1 <= m["outer_iterations_mean"] < 10
    assert m["inner_iterations_mean"] >= 1 and m["inner_iterations_mean_without_predictor"] >= 1
    assert m["compile_time_s"] >= 0 and m["run_time_s"] > 0


def test_paper_prints_summary(paper):
    text = paper[2]
    assert "rigid_pendulum" in text and "Newmark" in text and "HHT" in text
    assert "T err" in text and "results.json" in text


def test_pendulum_period_from_hermite_crossings():
    # x = cos(2π t / T) crosses zero at T/4 and 3T/4; with exact slopes the cubic Hermite
    # interpolant locates them to O(h⁴) — far below the linear interpolant's O(h²).
    T, h = 1.2231, 0.05
    ts = np.arange(0.0, 1.4, h)
    w = 2 * np.pi / T
    period, c = cli.pendulum_period(ts, np.cos(w * ts), -w * np.sin(w * ts))
    assert c[:2] == pytest.approx([T / 4, 3 * T / 4], abs=1e-5)
    assert period == pytest.approx(T, rel=1e-5)
    # Too short a run for two crossings: no period.
    short = ts[ts < 0.6]
    assert cli.pendulum_period(short, np.cos(w * short), -w * np.sin(w * short))[0] is None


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


def test_help(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "paper" in text and "simulate" in text


def test_python_dash_m():
    r = subprocess.run([sys.executable, "-m", "tlismni_jax.cli", "simulate", "--help"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "rigid_pendulum" in r.stdout
