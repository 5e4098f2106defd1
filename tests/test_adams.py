"""The explicit Adams baseline (`tj.simulate` with `tj.Adams()`, section 6's comparison method)
on the seed's 3-D rigid pendulum (`tj.scenes.rigid_pendulum()`, released horizontal, 0.3 s:
about a quarter period, over which the partition chosen at t0 stays nonsingular).

Reference: the adaptive mode at rtol = atol = 1e-13. Measured outside the suite against
`tj.ODE(diffrax.Dopri8())` at rtol = atol = 1e-12 (an independent integrator of the same
ODE): within 6.7e-13 in q and 5.3e-12 in q̇ at t1, far below every error tested here. It is the
same compiled program as the adaptive runs (traced tolerances), which saves the 9 s that
compiling Dopri8 takes; that the fixed mode converges to it at exactly its order is itself a
check of both.

Compile time dominates (5–9 s per program on 2 cores): each (order, number of steps) of the
fixed mode is one program, the adaptive mode one more, so the runs are module-scoped fixtures
shared by the tests.
"""

from __future__ import annotations

import diffrax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate

import tlismni_jax as tj

T = 0.3
TS = np.linspace(0.0, T, 5)  # on the grid of every fixed step below
N = (40, 80)  # steps per run in the convergence test
ORDERS = (2, 4)


def pendulum():
    return tj.scenes.rigid_pendulum()


def error(sol, ref):
    """max |q − q_ref|, |q̇ − q̇_ref| over all coordinates at t1."""
    return max(np.max(np.abs(np.asarray(sol.q[-1]) - ref[0])),
               np.max(np.abs(np.asarray(sol.qd[-1]) - ref[1])))  # fmt: skip


def pid(tol):
    """The adaptive mode's controller; JAX-array tolerances share one compiled program."""
    return diffrax.PIDController(rtol=jnp.asarray(tol), atol=jnp.asarray(tol))


def adaptive(tol):
    return tj.simulate(pendulum(), tj.Adams(), 0.0, T, saveat=tj.SaveAt(ts=TS),
                       stepsize_controller=pid(tol))  # fmt: skip


@pytest.fixture(scope="module")
def adaptive_runs():
    return {tol: adaptive(tol) for tol in (1e-6, 1e-8, 1e-13)}


@pytest.fixture(scope="module")
def reference(adaptive_runs):
    sol = adaptive_runs[1e-13]
    return np.asarray(sol.q[-1]), np.asarray(sol.qd[-1])


def fixed_runs(k):
    """Order k at the two steps of N (each run is one compiled program: the number of steps
    is static)."""
    return {(k, n): tj.simulate(pendulum(), tj.Adams(order=k), 0.0, T, T / n,
                                saveat=tj.SaveAt(ts=TS)) for n in N}  # fmt: skip


@pytest.fixture(scope="module")
def fixed4():
    return fixed_runs(4)


# Order 2 is the slow variant: two more compiled programs (~16 s) for the same mode.
@pytest.mark.parametrize("k", [pytest.param(2, marks=pytest.mark.slow), 4])  # ORDERS
def test_fixed_step_mode_converges_at_its_order(reference, fixed4, k):
    """Halving h (0.3/40 → 0.3/80) divides the error at t1 by 2^k (reference: the adaptive
    mode at 1e-13). Measured: observed orders 2.10 (k = 2: errors 1.4e-3, 3.3e-4) and 4.12
    (k = 4: 5.6e-6, 3.2e-7). The bound ±0.25 on log2(e_h / e_{h/2}) − k: the next term of
    the error expansion is O(h ω) smaller, h ω ≈ 0.05 (ω ≈ 7 rad/s at the bottom of the
    swing), which shifts the observed order by about 0.1 at these steps. The force
    evaluations are 1 (at t0) + k(k−1) (start-up block) + 2 per later step."""
    runs = fixed4 if k == 4 else fixed_runs(k)
    e = [error(runs[k, n], reference) for n in N]
    p = np.log2(e[0] / e[1])
    assert abs(p - k) < 0.25, (k, e, p)
    for n in N:
        sol = runs[k, n]
        assert sol.result == tj.RESULTS.successful
        assert int(sol.stats["num_steps"]) == n and int(sol.stats["num_rejected_steps"]) == 0
        assert int(sol.stats["num_force_evaluations"]) == 1 + k * (k - 1) + 2 * (n - (k - 1))
        assert int(sol.stats["order"]) == k


@pytest.mark.parametrize("mode", ["fixed", "adaptive"])
def test_constraints_hold_at_the_saved_times(fixed4, adaptive_runs, mode):
    """Position, velocity and acceleration constraints at every saved time: within the inner
    loop's tolerance (1e-12) and round-off. Reference: C = 0, C_q q̇ + C_t = 0,
    C_q q̈ = Q_d exactly (`tj.constraint_residuals`); energies are finite and defined."""
    sol = fixed4[4, N[1]] if mode == "fixed" else adaptive_runs[1e-8]
    np.testing.assert_allclose(sol.ts, TS, rtol=0, atol=1e-15)
    for level, r in tj.constraint_residuals(pendulum(), sol).items():
        assert float(np.max(r)) <= 1e-11, (level, np.max(r))
    energy = tj.energies(pendulum(), sol)
    total, kinetic = np.asarray(energy["total"]), np.asarray(energy["kinetic"])
    assert np.all(np.isfinite(total))
    assert np.max(np.abs(total - total[0])) < 1e-3 * np.max(kinetic)


def test_adaptive_mode_meets_tighter_tolerances_with_more_steps(adaptive_runs, reference):
    """rtol = atol 1e-6 → 1e-8: the error at t1 (reference: the adaptive mode at 1e-13,
    checked against Dopri8) falls at least 10× and the run takes more steps (measured:
    errors 5.8e-5 and 1.5e-7, 47 and 52 steps, 0 and 3 rejections, final orders 4 and 6).
    Rejections are counted, and each attempt costs one evaluation plus one more when
    accepted (a smooth run: no Newton failures)."""
    loose, tight = adaptive_runs[1e-6], adaptive_runs[1e-8]
    e_loose, e_tight = error(loose, reference), error(tight, reference)
    assert e_tight < 0.1 * e_loose, (e_loose, e_tight)
    assert e_loose < 1e-4 and e_tight < 1e-6, (e_loose, e_tight)
    assert int(tight.stats["num_steps"]) > int(loose.stats["num_steps"])
    assert int(loose.stats["num_rejected_steps"]) + int(tight.stats["num_rejected_steps"]) > 0
    for sol in (loose, tight):
        assert sol.result == tj.RESULTS.successful and float(sol.t_final) == T
        acc, rej = int(sol.stats["num_steps"]), int(sol.stats["num_rejected_steps"])
        assert int(sol.stats["num_force_evaluations"]) == 1 + 2 * acc + rej
        assert 1 <= int(sol.stats["order"]) <= 12


def plane_swing_cg_height(ts):
    """The seed bar's swing from the horizontal as the 1-DOF ODE I_O θ̈ = m g d cos θ (d = L/2,
    I_O = m (L² + H²)/12 + m d²), by scipy's DOP853 at rtol 1e-12: the CG height −d sin θ."""
    L, H, g = 0.4, 0.02, 9.81
    d = L / 2
    w2 = g * d / ((L**2 + H**2) / 12 + d**2)
    r = scipy.integrate.solve_ivp(lambda t, y: [y[1], w2 * np.cos(y[0])], (ts[0], ts[-1]),
                                  [0.0, 0.0], t_eval=ts, rtol=1e-12, atol=1e-14,
                                  method="DOP853")  # fmt: skip
    return -d * np.sin(r.y[0])


def test_repartitioning_carries_the_3d_pendulum_through_the_swing(adaptive_runs):
    """Over 1 s (past the bottoms of the swing at T/4 ≈ 0.31 s and 3T/4 ≈ 0.92 s) the default
    policy switches coordinates twice (once per bottom), and the CG height (reference: the
    plane 1-DOF ODE, scipy at 1e-12) is off by 1.1e-10 m at rtol = atol = 1e-10, as on the
    planar pendulum (4e-10 over 2 s at this tolerance). Bound: 1e-8 m, 90× the measured
    error. Constraints hold at every saved time in the partition of its step (1e-11, the
    inner tolerance), and the evaluation count is that of a run without switches (1 + 2 per
    accepted step + 1 per rejection: a switch costs none). The run reuses `adaptive_runs`'
    program (traced t1 and tolerances)."""
    del adaptive_runs  # only so that its program is compiled first
    t1 = 1.0
    ts = np.linspace(0.0, t1, 5)  # the shape of TS: the same compiled programs
    z_ref = plane_swing_cg_height(ts)
    iz = pendulum().coordinate_names().index("bar.z")
    switching = tj.simulate(pendulum(), tj.Adams(), 0.0, t1, saveat=tj.SaveAt(ts=ts),
                            stepsize_controller=pid(1e-10))  # fmt: skip
    e_switch = np.max(np.abs(np.asarray(switching.q)[:, iz] - z_ref))
    assert e_switch < 1e-8, e_switch
    assert int(switching.stats["num_repartitions"]) == 2
    for level, r in tj.constraint_residuals(pendulum(), switching).items():
        assert float(np.max(r)) <= 1e-11, (level, np.max(r))
    acc, rej = int(switching.stats["num_steps"]), int(switching.stats["num_rejected_steps"])
    assert int(switching.stats["num_force_evaluations"]) == 1 + 2 * acc + rej
    assert switching.result == tj.RESULTS.successful and float(switching.t_final) == t1


PERIOD = tj.scenes.rigid_pendulum_period()  # the plane swing's, exact: 1.23 s
ENDS = tj.SaveAt(t0=False, steps=False)  # t1 only


@pytest.mark.parametrize("mode", ["fixed", pytest.param("adaptive", marks=pytest.mark.slow)])
def test_fixed_partition_stops_where_its_block_degrades(mode):
    """With `repartition=tj.Fixed()` the partition of t0 (the Euler parameter e0 dependent)
    is kept; its block C_qd turns singular at the far end of the first swing (PERIOD/2),
    where the reduced ODE loses the error control of q_d (such a run returned 1.1e-4 m at
    rtol = 1e-10 as a success). The run stops with `singular_partition` once the block's
    conditioning falls below `Fixed().ratio` (0.1) of its value at t0, between the
    bottom (PERIOD/4) and PERIOD/2, with the saved times it reached finite and the others
    NaN; `throw=True` raises it."""
    solver = tj.Adams(order=4, tlismni=tj.TLISMNI(repartition=tj.Fixed()))
    pid8 = diffrax.PIDController(rtol=1e-8, atol=1e-8)
    step = dict(dt0=1e-2) if mode == "fixed" else dict(dt0=None, stepsize_controller=pid8)
    kw = dict(saveat=tj.SaveAt(ts=np.linspace(0.0, 1.0, 5)), **step)
    sol = tj.simulate(pendulum(), solver, 0.0, 1.0, throw=False, **kw)
    assert sol.result == tj.RESULTS.singular_partition
    assert PERIOD / 4 < float(sol.t_final) < PERIOD / 2, float(sol.t_final)
    reached = np.asarray(sol.ts) <= float(sol.t_final)
    assert np.all(np.isfinite(np.asarray(sol.q)[reached]))
    assert np.all(np.isnan(np.asarray(sol.q)[~reached]))
    with pytest.raises(tj.SimulationError, match="degraded"):
        tj.simulate(pendulum(), solver, 0.0, 1.0, **kw)


def test_running_out_of_steps_is_a_result_code():
    """The adaptive mode capped at 3 step attempts stops short of t1 with
    `RESULTS.max_steps_reached` (and `throw=True` raises it as one SimulationError)."""
    kwargs = dict(saveat=ENDS, stepsize_controller=pid(1e-8), max_steps=3)
    sol = tj.simulate(pendulum(), tj.Adams(), 0.0, T, throw=False, **kwargs)
    assert sol.result == tj.RESULTS.max_steps_reached and float(sol.t_final) < T
    with pytest.raises(tj.SimulationError, match="max_steps"):
        tj.simulate(pendulum(), tj.Adams(), 0.0, T, **kwargs)


def test_failed_newton_solve_is_a_result_code_and_one_error():
    """With `max_inner_iterations=1`, Newton on eq. 9 (nonlinear: the Euler-parameter
    normalization and rotation) cannot converge from the previous configuration after a
    step of 0.1 s (reference: the result-code contract of `_results.py`). `throw=False`
    returns the code, with NaN at the save time t1 never reached; `throw=True` raises one
    `SimulationError` naming step 0 and t = 0."""
    solver = tj.Adams(order=1, tlismni=tj.TLISMNI(max_inner_iterations=1))
    sol = tj.simulate(pendulum(), solver, 0.0, T, 0.1, saveat=ENDS, throw=False)
    assert sol.result == tj.RESULTS.inner_max_iterations
    assert int(sol.stats["num_steps"]) == 0 and float(sol.t_final) == 0.0
    assert int(sol.failed_step) == 0
    assert np.all(np.isnan(np.asarray(sol.q)))
    with pytest.raises(tj.SimulationError, match=r"inner Newton loop.*step 0, from t = 0 s"):
        tj.simulate(pendulum(), solver, 0.0, T, 0.1, saveat=ENDS)


def _pid(rtol=1e-6, atol=1e-6):
    return dict(stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol))


# (solver, dt0 and simulate's keywords, message). Unsorted `ts` cannot occur: the driver sorts
# the `SaveAt` times.
@pytest.mark.parametrize(
    "solver, kwargs, match",
    [
        (tj.Adams(), dict(), "constant steps need dt0.*or pass stepsize_controller"),
        (tj.Adams(order=0), dict(dt0=0.01), "order must be an integer in 1..12"),
        (tj.Adams(order=13), dict(dt0=0.01), "order must be an integer in 1..12"),
        (tj.Adams(max_order=0), _pid(), "max_order must be an integer"),
        (tj.Adams(), dict(dt0=0.03), "dt must divide"),
        (tj.Adams(), dict(dt0=-0.01), "dt must be > 0"),
        (tj.Adams(order=6), dict(dt0=0.05), "needs at least 5 steps"),
        (tj.Adams(), dict(dt0=0.01, saveat=tj.SaveAt(ts=[0.015])), "step grid"),
        (tj.Adams(), dict(saveat=tj.SaveAt(ts=[0.2]), **_pid()), r"ts must lie in \[t0, t1\]"),
        (tj.Adams(), _pid(rtol=-1.0), "rtol must be a finite scalar >= 0"),
        (tj.Adams(), _pid(rtol=0.0, atol=0.0), "not both be zero"),
        (tj.Adams(), dict(dt0=0.01, max_steps=5), "exceed max_steps"),
        (tj.Adams(tlismni=diffrax.Tsit5()), dict(dt0=0.01), "tlismni must be a tlismni_jax"),
    ],
)
def test_bad_input(solver, kwargs, match):
    """Misuse fails before anything is compiled, with a message naming the fix."""
    kwargs = dict(kwargs)
    dt0 = kwargs.pop("dt0", None)
    with pytest.raises(ValueError, match=match):
        tj.simulate(pendulum(), solver, 0.0, 0.1, dt0, **kwargs)
