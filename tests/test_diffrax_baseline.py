"""The diffrax baseline (`tj.simulate` with `tj.ODE(diffrax solver)`: the reduced ODE of the
independent coordinates) against TLISMNI, on the planar cable pendulum (2 elements, released
horizontal, 0.05 s).

Trajectory (saved every 0.01 s). Tsit5 at rtol = atol = 1e-10 is exact for this comparison:
it differs from rtol 1e-12 by 1.3e-12 in q (2.5e-14 m on the tip). TLISMNI's trapezoidal rule
is second order, so its error at dt is e(dt) ≈ (4/3)(q_dt − q_dt/2) (Richardson). Measured on
the tip: 8.6e-8 m at dt = 1.25e-4 and 2.2e-8 m at dt/2 (ratio 3.99); on all coordinates (the
slopes have the largest errors) 3.2e-6 and 8.0e-7, and the Richardson extrapolant
(4 q_dt/2 − q_dt)/3 is within 2.8e-9 of the diffrax solution, a thousandth of e(dt).

Gradient of L = ‖tip(t1)‖² with respect to E, measured against Tsit5 + RecursiveCheckpointAdjoint
at rtol 1e-12: RecursiveCheckpointAdjoint and BacksolveAdjoint at rtol 1e-10 are within 2.8e-9
and 4.8e-9 (2e-9 of each other). TLISMNI's `jax.grad` differs by 4.3e-3, 1.0e-3, 2.6e-4 at
dt = 2.5e-4, 1.25e-4, 6.25e-5 (ratios 4.13, 4.04): it differentiates the discrete solution,
whose derivative converges to that of the ODE at second order (`benchmarks/gradients_diffrax.py`
for longer runs). The gradient programs save t1 only: with one save time BacksolveAdjoint's
backward pass is one adjoint solve, not two (compile time).

Compile time dominates: forward and gradient runs are separate programs, each used by one test
(pytest-xdist would compile a fixture shared by tests on two workers twice).
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj

T = 0.05
TS = np.linspace(0.01, T, 5)
DT = 1.25e-4
E0 = 2e7
TIGHT = tj.TLISMNI(rtol=1e-12, atol=1e-12, inner_tol=1e-14)
ODE = diffrax.PIDController(rtol=1e-10, atol=1e-10)


def pendulum(young=E0):
    return tj.scenes.flexible_pendulum(n_elements=2, element="planar_cable", young=young)


def tlismni_run(dt, young=E0, saveat=None):
    saveat = tj.SaveAt(t0=False, steps=round(TS[0] / dt)) if saveat is None else saveat
    return tj.simulate(pendulum(young), TIGHT, 0.0, T, dt, saveat=saveat)


def diffrax_run(young=E0, ts=TS, adjoint=None):
    return tj.simulate(pendulum(young), tj.ODE(diffrax.Tsit5()), 0.0, T,
                       saveat=tj.SaveAt(t0=False, ts=ts), stepsize_controller=ODE,
                       adjoint=adjoint)  # fmt: skip


def final_tip_loss(run):
    """E ↦ ‖tip(t1)‖², the gradient tests' loss, for a run(E) saving t1 only."""
    return lambda young: jnp.sum(tj.beam_position(pendulum(young), run(young).q[-1], 1.0) ** 2)


def gradient(run):
    return float(jax.jit(jax.grad(final_tip_loss(run)))(jnp.asarray(E0)))


def tlismni_gradient(dt):
    return gradient(lambda E: tlismni_run(dt, E, tj.SaveAt(t0=False, steps=False)))


def diffrax_gradient(adjoint):
    return gradient(lambda E: diffrax_run(E, ts=[T], adjoint=adjoint))


@pytest.fixture(scope="module")
def ode_solution():
    return diffrax_run()


def test_trajectory_matches_tlismni_within_discretization_error(ode_solution):
    model = pendulum()
    q_h, q_h2 = (np.asarray(tlismni_run(dt).q) for dt in (DT, DT / 2))
    q_ode = np.asarray(ode_solution.q)
    np.testing.assert_allclose(ode_solution.ts, TS, rtol=0, atol=1e-15)
    tip = [np.asarray(tj.beam_position(model, q, 1.0)) for q in (q_h, q_h2, q_ode)]
    err_h, err_h2 = (np.max(np.abs(x - tip[2])) for x in tip[:2])
    estimate = 4 / 3 * np.max(np.abs(tip[0] - tip[1]))  # Richardson: e(dt) ≈ (4/3) Δ
    assert 0.9 * estimate <= err_h <= 1.1 * estimate, (err_h, estimate)
    assert 3.7 <= err_h / err_h2 <= 4.3, (err_h, err_h2)  # second order
    err_q = np.max(np.abs(q_h - q_ode))
    assert err_q < 1e-5, err_q  # 3.2e-6
    richardson = (4 * q_h2 - q_h) / 3
    assert np.max(np.abs(richardson - q_ode)) < 1e-2 * err_q  # measured 9e-4 of it


def test_diffrax_solution_satisfies_the_constraints(ode_solution):
    sol = ode_solution
    steps = int(sol.stats["num_steps"]) + int(sol.stats["num_rejected_steps"])  # diffrax's
    assert sol.result == tj.RESULTS.successful and steps < 1000
    for level, r in tj.constraint_residuals(pendulum(), sol).items():
        assert float(np.max(r)) <= 1e-13, level  # round-off (the pin's C is linear: 0)
    assert float(np.min(sol.rcond)) > 0.5  # the pivot node's block stays the identity


@pytest.fixture(scope="module")
def rca_gradient():
    return diffrax_gradient(diffrax.RecursiveCheckpointAdjoint())


def test_gradients_agree(rca_gradient):
    """TLISMNI's gradient at dt = 1.25e-4 is within its O(dt²) error of diffrax's
    (discretize-then-optimize, `RecursiveCheckpointAdjoint`; measured 1.0e-3)."""
    g_tl = tlismni_gradient(DT)
    assert rca_gradient > 0 and 0 < g_tl / rca_gradient - 1 < 2e-3, (g_tl, rca_gradient)


@pytest.mark.slow  # one more gradient program (~20 s); the RCA adjoint above covers the path
def test_backsolve_adjoint_agrees(rca_gradient):
    """diffrax's continuous adjoint (`BacksolveAdjoint`) through the constrained vector field
    agrees with its discrete one (measured 2e-9 apart; bound 1e-7)."""
    g_bs = diffrax_gradient(diffrax.BacksolveAdjoint())
    assert abs(g_bs / rca_gradient - 1) < 1e-7, (rca_gradient, g_bs)


@pytest.mark.slow
def test_tlismni_gradient_converges_at_second_order(rca_gradient):
    """TLISMNI's gradient error against the ODE's falls 4× per halving of dt (measured 4.13,
    4.04 from dt = 2.5e-4); Richardson extrapolation of the last two removes most of it."""
    g_ode = rca_gradient
    g = np.array([tlismni_gradient(dt) for dt in (2 * DT, DT, DT / 2)])
    e = np.abs(g / g_ode - 1)
    assert np.all((3.7 <= e[:-1] / e[1:]) & (e[:-1] / e[1:] <= 4.4)), e
    assert abs((4 * g[2] - g[1]) / 3 / g_ode - 1) < 0.1 * e[2], e


def test_unconstrained_model_falls_freely():
    """No constraints: every coordinate is independent and the ODE is M q̈ = Q. A free cable
    released from rest falls rigidly, r(t) = r0 − g t²/2 (no strain), which Tsit5 integrates
    exactly."""
    b = tj.ModelBuilder(dim=2, gravity=(0.0, -9.81))
    b.add_beam("cable", n_elements=1, length=0.4, width=0.02, height=0.02, density=7800.0,
               young=2e7, element="planar_cable")  # fmt: skip
    model = b.build()
    sol = tj.simulate(model, tj.ODE(), 0.0, 0.1, saveat=tj.SaveAt(ts=[0.0, 0.1]))
    tip = np.asarray(tj.beam_position(model, sol, 1.0))
    np.testing.assert_allclose(tip, [[0.4, 0.0], [0.4, -0.5 * 9.81 * 0.1**2]], atol=1e-13)
    assert sol.lam.shape == (2, 0)


# (ODE's keywords, simulate's keywords, message). Unsorted `ts` cannot occur: the driver sorts
# the `SaveAt` times.
@pytest.mark.parametrize(
    "ode, kwargs, match",
    [
        (dict(), dict(saveat=tj.SaveAt(ts=[0.0, 0.2])), r"ts must lie in \[t0, t1\]"),
        (dict(), dict(saveat=tj.SaveAt(ts=[-0.1, 0.05])), r"ts must lie in \[t0, t1\]"),
        (dict(), dict(saveat=tj.SaveAt(t0=False, t1=False, ts=[])), "non-empty"),
        (dict(), dict(t1=0.0), "t1 must be > t0"),
        (dict(solver=tj.TLISMNI()), dict(), "takes a diffrax solver"),
        (dict(), dict(q0=np.zeros(3)), r"q0 must have shape \(12,\)"),
        (dict(), dict(max_steps=0), "max_steps"),
        (dict(tlismni=diffrax.Tsit5()), dict(), "tlismni must be a tlismni_jax.TLISMNI"),
    ],
)
def test_bad_input(ode, kwargs, match):
    """Misuse fails before anything is compiled, with a message naming the fix."""
    kwargs = {"t1": 0.1, **kwargs}
    with pytest.raises(ValueError, match=match):
        tj.simulate(pendulum(), tj.ODE(**ode), 0.0, **kwargs)


def test_save_times_must_be_1d():
    with pytest.raises(ValueError, match="1-D"):
        tj.SaveAt(ts=[[0.05]])


def test_fixed_partition_stops_at_an_event_where_its_block_degrades():
    """The seed's 3-D pendulum with `repartition=tj.Fixed()`: the partition of t0 (e0
    dependent) turns singular at the far end of the first swing (half the exact period),
    where the reduced ODE no longer controls q_d's error (such a run returned 0.19 m at
    rtol = 1e-6 as a success). A terminating event stops the run once the block's
    conditioning falls below `Fixed().ratio` of its value at t0, after the bottom of the
    swing: `singular_partition`, the time reached, NaN at the save times beyond it."""
    period = tj.scenes.rigid_pendulum_period()
    model = tj.scenes.rigid_pendulum()
    solver = tj.ODE(diffrax.Tsit5(), tlismni=tj.TLISMNI(repartition=tj.Fixed()))
    kw = dict(saveat=tj.SaveAt(ts=np.linspace(0.0, 1.0, 5)),
              stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-6))  # fmt: skip
    sol = tj.simulate(model, solver, 0.0, 1.0, throw=False, **kw)
    assert sol.result == tj.RESULTS.singular_partition
    assert period / 4 < float(sol.t_final) < period / 2, float(sol.t_final)
    reached = np.asarray(sol.ts) <= float(sol.t_final)
    assert np.all(np.isfinite(np.asarray(sol.q)[reached]))
    assert np.all(np.isnan(np.asarray(sol.q)[~reached]))
    with pytest.raises(tj.SimulationError, match="degraded"):
        tj.simulate(model, solver, 0.0, 1.0, **kw)
