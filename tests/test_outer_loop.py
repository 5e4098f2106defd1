"""Outer-loop strategies (`TLISMNI(outer=...)`): the paper's fixed-point iteration against
Newton's method on eq. 8 with the Jacobian from autodiff (issue 7 groundwork).

Reference: both solve the same nonlinear system of eq. 8 per step, so where both converge
their trajectories agree to the outer tolerance (1e-8 relative on q̈, a few 1e-11 m in q over
these 12 steps). The planar cable pendulum of 3 elements (E = 2×10⁷) is the stiff case: the
fixed point contracts only while βh²ω²_max < 1 (measured limit dt ≈ 2.5e-4 s); Newton has no
such limit.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj

STEPS = 12


@pytest.fixture(scope="module")
def cable():
    return tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable")


def run(model, outer, dt):
    return tj.simulate(model, tj.TLISMNI(outer=outer), 0.0, STEPS * dt, dt, throw=False)


def test_newton_solves_the_same_steps_in_fewer_iterations(cable):
    fixed, newton = (run(cable, o, 2.5e-4) for o in ("fixed_point", "newton"))
    assert fixed.result == tj.RESULTS.successful and newton.result == tj.RESULTS.successful
    np.testing.assert_allclose(newton.q, fixed.q, rtol=0, atol=1e-10)
    # measured: 3 against 5–7 outer iterations per step (8.1 on average over 0.1 s)
    assert float(jnp.mean(newton.outer_iterations)) < 0.6 * float(jnp.mean(fixed.outer_iterations))


def test_newton_converges_where_the_fixed_point_diverges(cable):
    """dt = 4e-3, 16× the fixed point's limit: it fails (a result code, not a silent NaN);
    Newton and modified Newton converge, with the constraints held to the inner tolerance
    and the trapezoidal rule's energy error small against the energy exchanged (measured
    ~1e-4 of it)."""
    dt = 4e-3
    assert run(cable, "fixed_point", dt).result != tj.RESULTS.successful
    for outer in ("newton", "modified_newton"):
        sol = run(cable, outer, dt)
        assert sol.result == tj.RESULTS.successful, outer
        res = tj.constraint_residuals(cable, sol)
        assert float(np.max(res["position"])) < 1e-11
        assert float(np.max(res["acceleration"])) < 1e-6
        E = tj.energies(cable, sol)
        exchanged = float(jnp.max(jnp.abs(E["kinetic"] - E["kinetic"][0])))
        drift = float(jnp.max(jnp.abs(E["total"] - E["total"][0])))
        assert drift < 1e-2 * exchanged, (outer, drift, exchanged)


def test_outer_strategy_is_validated():
    with pytest.raises(ValueError, match="'fixed_point', 'newton' or 'modified_newton'"):
        tj.TLISMNI(outer="anderson")
