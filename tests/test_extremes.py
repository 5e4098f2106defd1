"""Long runs and tight tolerances (issue 7): what must not drift or grow.

References: the trapezoidal rule (Newmark γ = 1/2, β = 1/4) on a conservative system has a
bounded energy error — no secular drift — and HHT-α (α < 0) only removes energy; the two
loops hold the constraints at every level to the inner/outer tolerances at every step, so the
residuals stay at that level however long the run (`benchmarks/long_run.py` runs 1000
periods; here 25 periods, the long variant is `slow`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj

DT = 4e-3


@pytest.fixture(scope="module")
def pendulum():
    return tj.scenes.rigid_pendulum()


def _long(model, integrator, periods, every=25):
    T = float(tj.scenes.rigid_pendulum_period())
    sol = tj.simulate(model, tj.TLISMNI(integrator=integrator), 0.0, periods * T, DT,
                      saveat=tj.SaveAt(steps=every))  # fmt: skip
    mass = float(np.sum(np.asarray(model.bodies.mass)))
    E = np.asarray(tj.energies(model, sol)["total"])
    R = {k: np.asarray(v) for k, v in tj.constraint_residuals(model, sol).items()}
    return sol, (E - E[0]) / (mass * 9.81 * 0.2), R


def _check_long_run(model, periods):
    # Newmark: bounded energy error (measured at dt = 4e-3: max 1.3e-4 of mgL/2 in every
    # quarter of the run) — the last quarter's excursion is no larger than the first's, up to
    # the sampling (a factor 1.5 allows for where the saved points fall in the swing).
    sol, dE, R = _long(model, tj.Newmark(), periods)
    q1, q4 = np.array_split(np.abs(dE), 4)[0], np.array_split(np.abs(dE), 4)[-1]
    assert q4.max() <= 1.5 * q1.max() and q1.max() < 1e-3, (q1.max(), q4.max())
    # Constraints at the tolerances everywhere, and not growing: position to the inner
    # tolerance (1e-12) plus round-off, velocity (eq. 10, a linear solve) to round-off,
    # acceleration to the outer tolerance (1e-8 relative to |q̈| ~ 10 m/s²).
    for k, bound in (("position", 1e-12), ("velocity", 1e-12), ("acceleration", 1e-6)):
        first, last = np.array_split(R[k], 4)[0], np.array_split(R[k], 4)[-1]
        assert R[k].max() < bound, (k, R[k].max())
        assert last.max() <= max(10 * first.max(), bound / 10), (k, first.max(), last.max())
    # HHT α = −0.1 dissipates: the energy at the end is below the start and never above it
    # beyond the constraint/outer tolerances.
    _, dE_hht, R_hht = _long(model, tj.HHT(alpha=-0.1), periods)
    assert dE_hht[-1] < 0 and dE_hht.max() < 1e-6, (dE_hht[-1], dE_hht.max())
    assert R_hht["position"].max() < 1e-12


def test_long_run_energy_bounded_and_residuals_flat(pendulum):
    _check_long_run(pendulum, 25)


@pytest.mark.slow
def test_long_run_1000_periods(pendulum):
    _check_long_run(pendulum, 1000)


@pytest.mark.slow  # the suite's time budget (15 min on 2 cores); run with -m slow
def test_tolerance_1e_13_converges_and_agrees(pendulum):
    """rtol = atol = 1e-13 in float64 (a few hundred ulps of q̈ ~ 10 m/s²): every step
    converges (to the tolerance or the round-off floor), and the trajectory agrees with the
    default 1e-8 run to within what 1e-8 allows (the outer-loop error in q̈ enters q through
    βh²: ~1e-8·10·βh² per step, far below 1e-9 m over 0.5 s)."""
    tight = tj.simulate(pendulum, tj.TLISMNI(rtol=1e-13, atol=1e-13), 0.0, 0.5, DT)
    loose = tj.simulate(pendulum, tj.TLISMNI(), 0.0, 0.5, DT)
    assert tight.result == tj.RESULTS.successful
    assert float(np.mean(tight.outer_iterations)) > float(np.mean(loose.outer_iterations))
    np.testing.assert_allclose(tight.q, loose.q, rtol=0, atol=1e-9)


def test_float32_flexible_pendulum_agrees_with_float64():
    """The 4-element planar cable pendulum (E = 2×10⁷) in float32, default solver, 300 steps
    of 1e-4 s: every step converges (the stiff elastic forces turn an ulp of q into a change
    of q̈ of 1e-3–1e-2 relative, far above float32's 10-ulp tolerance floor; the outer loop
    accepts that floor where βh²Δq̈ is below an ulp of q), and the tip agrees with the
    float64 run to 1e-6 m: float32's spacing at the 0.4 m tip is 3e-8 m, the accepted
    increments move q by < 1 ulp per step, and 300 such steps in a random walk reach
    √300 ≈ 17 ulps, 5e-7 m (measured 2.5e-7 m)."""
    tips = {}
    for dtype in (jnp.float32, jnp.float64):
        model = tj.scenes.flexible_pendulum(n_elements=4, element="planar_cable", dtype=dtype)
        sol = tj.simulate(model, tj.TLISMNI(), 0.0, 0.03, 1e-4, saveat=tj.SaveAt(steps=20))
        assert sol.result == tj.RESULTS.successful
        assert sol.q.dtype == dtype
        idx = model.meshes[0].index.array[-1, :2]
        tips[dtype] = np.asarray(jax.vmap(model.physical)(sol.q))[:, idx].astype(float)
    np.testing.assert_allclose(tips[jnp.float32], tips[jnp.float64], rtol=0, atol=1e-6)
