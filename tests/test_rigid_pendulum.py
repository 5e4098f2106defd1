"""The seed's rigid pendulum (section 6, Figs. 2–3) against physics.

Reference: the bar is a physical pendulum swinging in the x–z plane; its exact period for a
release from the horizontal is T = 4 √(I_O/(m g d)) K(sin²(π/4)), I_O = m(L² + h²)/12 + m d²,
d = L/2 (`scenes.rigid_pendulum_period`).
"""

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import fit_order, pendulum_period

import tlismni_jax as tj

T_EXACT = tj.scenes.rigid_pendulum_period()
MGD = 7800 * 0.4 * 0.02 * 0.02 * 9.81 * 0.2  # m g L/2, the energy scale (J)


@pytest.fixture(scope="module")
def model():
    return tj.scenes.rigid_pendulum()


def test_scene_data(model):
    m = 7800 * 0.4 * 0.02 * 0.02
    assert np.isclose(float(model.bodies.mass[0]), m, rtol=1e-14)
    J = np.asarray(model.bodies.inertia[0])
    expected = m / 12 * np.diag([0.02**2 + 0.02**2, 0.4**2 + 0.02**2, 0.4**2 + 0.02**2])
    np.testing.assert_allclose(J, expected, rtol=1e-14)
    np.testing.assert_allclose(model.q0, [0.2, 0, 0, 1, 0, 0, 0], atol=1e-15)
    assert model.n_coordinates == 7 and model.n_constraints == 4 and model.n_dof == 3


def test_period_converges_second_order(model):
    """Newmark trapezoidal: the period error falls as O(h²); the fitted order is 2 ± 0.15."""
    hs = np.array([8e-3, 4e-3, 2e-3])
    errors = []
    for h in hs:
        sol = tj.simulate(model, tj.TLISMNI(rtol=1e-10, atol=1e-10), 0.0, 0.8 * T_EXACT, h)
        errors.append(abs(pendulum_period(sol) - T_EXACT))
    order = fit_order(hs, errors)
    assert 1.85 < order < 2.15, (errors, order)
    # The trapezoidal rule's period error for ω h ≪ 1 is ≈ (ωh)²/12 relative; at h = 2e-3 the
    # measured relative error is ~1e-5, so 5e-5 leaves a factor 5.
    assert errors[-1] / T_EXACT < 5e-5


@pytest.fixture(scope="module")
def long_run(model):
    """Ten periods at h = 1e-3 with trapezoidal Newmark, saving every 5th step."""
    return tj.simulate(model, tj.TLISMNI(), 0.0, 10 * T_EXACT, 1e-3, saveat=tj.SaveAt(steps=5))


def test_energy_conserved_over_ten_periods(model, long_run):
    """Total energy stays within 2e-5 J (8e-6 of m g L/2) over 10 periods, without drift.
    Bound: the trapezoidal rule's O(h²) energy oscillation, measured 1.1e-5 J at h = 1e-3."""
    E = np.asarray(tj.energies(model, long_run)["total"])
    assert abs(E[0]) < 1e-14  # released from rest at the pivot height
    assert np.max(np.abs(E)) < 2e-5
    ts = np.asarray(long_run.ts)
    first = np.max(np.abs(E[ts < T_EXACT]))
    last = np.max(np.abs(E[ts > 9 * T_EXACT]))
    assert last < 1.2 * first  # bounded, not growing


def test_constraints_hold_at_all_levels(model, long_run):
    """Position, velocity and acceleration constraints ≤ 1e-10 at every saved step."""
    res = tj.constraint_residuals(model, long_run)
    for level, r in res.items():
        assert float(np.max(r)) <= 1e-10, level


def test_partition_switches_with_the_euler_parameters(long_run):
    """The dependent Euler parameter changes twice a period (e0 → 0 at the far horizontal)."""
    n_switch = int(np.sum(long_run.repartitioned))
    assert 18 <= n_switch <= 22


# α = −0.1 (the paper's) in CI; α = −0.3, another program of the same test, is the slow variant.
@pytest.mark.parametrize("alpha", [-0.1, pytest.param(-0.3, marks=pytest.mark.slow)])
def test_hht_dissipates_monotonically(model, alpha):
    """HHT-α with α < 0: the period-averaged total energy decreases strictly from period to
    period (averaging removes the O(h²) oscillation within a period), and more strongly for
    larger |α|. h = 5e-3 makes the dissipation visible above round-off."""
    T = T_EXACT
    sols = {a: tj.simulate(model, tj.TLISMNI(integrator=tj.HHT(a)), 0.0, 10 * T, 5e-3)
            for a in (alpha, 0.0)}  # fmt: skip
    means = {}
    for a, sol in sols.items():
        E, ts = np.asarray(tj.energies(model, sol)["total"]), np.asarray(sol.ts)
        means[a] = np.array([E[(ts >= i * T) & (ts < (i + 1) * T)].mean() for i in range(10)])
    assert np.all(np.diff(means[alpha]) < 0), means[alpha]
    assert np.all(means[alpha] < means[0.0])


def test_extrapolated_start_same_solution_fewer_iterations(model):
    """A Newmark step from a state mid-swing (after 50 steps of 2e-3), once from its carried
    history q̈_{n−1} (the outer loop starts from 2q̈_n − q̈_{n−1}, `steps.start_accelerations`)
    and once with the history set to q̈_n (a start from q̈_n): both solve eq. 8, so they agree
    to the outer tolerance (1e-8 relative on q̈: βh²·1e-8·|q̈| ≈ 1e-13 m in q, here within
    1e-12), and the extrapolated start, a step's change of q̈ closer, takes fewer
    iterations."""
    solver = tj.TLISMNI(outer=tj.FixedPoint())
    dt = 2e-3
    sol = tj.simulate(model, solver, 0.0, 50 * dt, dt, saveat=tj.SaveAt(steps=False))
    state = sol.final_state
    assert not np.allclose(state.history, state.qdd)  # q̈ one step back
    step = eqx.filter_jit(lambda s: solver.step(model.precompute(), s, jnp.asarray(dt)))
    new, stats = step(solver.prepare(model, state))
    old, old_stats = step(solver.prepare(model, dataclasses.replace(state, history=state.qdd)))
    assert stats.result == old_stats.result == tj.RESULTS.successful
    np.testing.assert_allclose(new.q, old.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(new.qdd, old.qdd, rtol=0, atol=1e-6 * float(jnp.abs(old.qdd).max()))
    np.testing.assert_array_equal(new.history, state.qdd)
    assert int(stats.outer_iterations) < int(old_stats.outer_iterations)
