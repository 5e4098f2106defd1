"""Adaptive TLISMNI steps (`tj.simulate` with a `diffrax.PIDController`; section 5, item 4).

References: a fixed-step run at h = 1e-4 with the loops converged to 1e-12 (its own error,
O(h²), is ~1e-8 m against the errors checked here). The estimator is the local error of
Newmark's position update, O(h³), held below the step's share h/(t1 − t0) of the tolerance
(error per unit step), so the global error follows the tolerance: measured 0.37–0.41 tol
on the seed's pendulum over 2 s at 1e-4, 1e-6 and 1e-8, with O(tol^(−1/2)) steps.
"""

from __future__ import annotations

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj

T1 = 0.5
TS = np.linspace(0.1, T1, 5)
LOOPS = tj.TLISMNI(rtol=1e-11, atol=1e-11)


def pid(rtol=1e-6, atol=1e-6):
    """The error control on the coordinates."""
    return diffrax.PIDController(rtol=rtol, atol=atol)


@pytest.fixture(scope="module")
def pendulum():
    model = tj.scenes.rigid_pendulum()
    ref = tj.simulate(model, tj.TLISMNI(rtol=1e-12, atol=1e-12), 0.0, T1, 1e-4,
                      saveat=tj.SaveAt(steps=1000))  # fmt: skip
    np.testing.assert_allclose(ref.ts, np.concatenate([[0.0], TS]), atol=1e-12)
    runs = {tol: tj.simulate(model, LOOPS, 0.0, T1, saveat=tj.SaveAt(t0=False, ts=TS),
                             stepsize_controller=pid(tol, tol))
            for tol in (1e-5, 1e-7)}  # fmt: skip
    return model, ref, runs


def test_error_follows_the_tolerance(pendulum):
    model, ref, runs = pendulum
    err = {tol: float(jnp.max(jnp.abs(s.q - ref.q[1:]))) for tol, s in runs.items()}
    ratio = err[1e-5] / err[1e-7]
    assert 30 < ratio < 300, err  # O(tol): 100
    for tol, e in err.items():
        assert e < 3 * tol, err  # the tolerance is the global error's
    # steps O(tol^(-1/2)): 10×
    assert int(runs[1e-7].stats["num_steps"]) > 5 * int(runs[1e-5].stats["num_steps"])
    for s in runs.values():
        assert s.result == tj.RESULTS.successful
        np.testing.assert_array_equal(s.ts, TS)  # saved exactly at the requested times
        res = tj.constraint_residuals(model, s)
        assert float(np.max(res["position"])) < 1e-11
        assert float(np.max(res["velocity"])) < 1e-10


def test_the_controller_finds_the_fixed_point_step_limit_of_a_stiff_cable():
    """From dt0 = 1e-2 (40× what the fixed-point outer loop tolerates on this cable) failed
    attempts are rejected and retried smaller; the cap below the failed size keeps them rare
    (measured 15 failures for 145 accepted steps). Newton's outer loop has no such limit and
    no failed attempt. At rtol = atol = 1e-4 over 0.05 s the accuracy-limited step (measured
    6.8e-4) is above the fixed point's limit (5.1e-4)."""
    model = tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable")
    runs = {outer: tj.simulate(model, tj.TLISMNI(outer=outer), 0.0, 0.05, 1e-2,
                               saveat=tj.SaveAt(t0=False), stepsize_controller=pid(1e-4, 1e-4))
            for outer in (tj.FixedPoint(), tj.Newton())}  # fmt: skip
    fixed, newton = runs[tj.FixedPoint()], runs[tj.Newton()]
    assert fixed.result == tj.RESULTS.successful and newton.result == tj.RESULTS.successful
    f, n = fixed.stats, newton.stats
    assert 0 < int(f["num_failed_attempts"]) < 0.25 * int(f["num_steps"])
    assert float(f["step_size_max"]) < 1e-3
    assert int(n["num_failed_attempts"]) == 0
    assert float(n["step_size_max"]) > float(f["step_size_max"])
    # Both within the tolerance of the global error (measured difference 1e-5 m).
    np.testing.assert_allclose(newton.q[-1], fixed.q[-1], rtol=0, atol=2e-4)


def test_bad_arguments_name_the_fix():
    """Misuse of the adaptive mode raises with a message naming the fix."""
    model = tj.scenes.rigid_pendulum()
    with pytest.raises(ValueError, match="not both zero"):
        tj.simulate(model, None, 0.0, 1.0, stepsize_controller=pid(0.0, 0.0))
    with pytest.raises(ValueError, match="β = 1/6"):
        tj.simulate(model, tj.TLISMNI(integrator=tj.Newmark(beta=1 / 6)), 0.0, 1.0,
                    stepsize_controller=pid())  # fmt: skip
    with pytest.raises(tj.SimulationError, match="max_steps"):
        tj.simulate(model, None, 0.0, 1.0, stepsize_controller=pid(), max_steps=3)
