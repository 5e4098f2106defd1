"""`tj.simulate`, the one driver: every solver (TLISMNI with the fixed-point and the Newton
outer loops, Adams, a diffrax ODE solver) at constant and at error-controlled steps, on the
seed's rigid pendulum and a flexible pendulum, each against an independent reference; the
saving options; a second call with new parameter values compiles nothing."""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from agreement_cases import pendulum_plane_cg

import tlismni_jax as tj
from tlismni_jax import _simulate

T_RIGID = 0.25  # before the bottom of the swing: the partition of t0 serves throughout
TS = np.array([0.1, 0.2, T_RIGID])
PID = diffrax.PIDController(rtol=1e-8, atol=1e-8)

SOLVERS = {
    "tlismni_fixed_point": tj.TLISMNI(outer=tj.FixedPoint()),
    "tlismni_newton": tj.TLISMNI(outer=tj.Newton()),
    "adams": tj.Adams(),
    "ode_tsit5": tj.ODE(diffrax.Tsit5()),
}
#: (constant-step dt0, its error bound in m; the PIDController run's bound in m). The bounds
#: are 5–20× the measured errors: TLISMNI's trapezoidal rule at dt0 = 2.5e-3 errs by O(h²)
#: ≈ 1e-5 m, Adams (order 4) at 1e-2 by 2e-7, Tsit5 (order 5) at 1e-2 by 1e-8; at
#: rtol = atol = 1e-8 the error-controlled runs err by 1e-9 (Adams, Tsit5) and 1e-6
#: (TLISMNI: its estimate controls the local error of an O(h²) method, O(tol^(2/3))).
RIGID = {
    "tlismni_fixed_point": (2.5e-3, 1e-4, 2e-5),
    "tlismni_newton": (2.5e-3, 1e-4, 2e-5),
    "adams": (1e-2, 2e-6, 1e-7),
    "ode_tsit5": (1e-2, 2e-7, 1e-7),
}


@pytest.fixture(scope="module")
def rigid():
    return tj.scenes.rigid_pendulum()


def _controller(kind):
    return diffrax.ConstantStepSize() if kind == "constant" else PID


@pytest.mark.parametrize("kind", ["constant", "pid"])
@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if n == "tlismni_newton" else n
             for n in SOLVERS])  # Newton's outer loop runs on the cable in CI
def test_every_solver_on_the_rigid_pendulum(rigid, name, kind):
    """The CG height against the exact plane swing (Jacobi elliptic functions), within the
    bound of `RIGID`; the result, `succeeded` and `stats` read the same for every solver."""
    dt0, bound_constant, bound_pid = RIGID[name]
    sol = tj.simulate(rigid, SOLVERS[name], 0.0, T_RIGID, dt0 if kind == "constant" else None,
                      saveat=tj.SaveAt(t0=False, ts=TS), stepsize_controller=_controller(kind))
    np.testing.assert_allclose(np.asarray(sol.ts), TS, rtol=0, atol=1e-12)
    err = np.max(np.abs(np.asarray(sol.q)[:, 2] - pendulum_plane_cg(TS)[:, 2]))
    assert err < (bound_constant if kind == "constant" else bound_pid), err
    assert sol.result == tj.RESULTS.successful and bool(sol.succeeded)
    assert int(sol.stats["num_steps"]) > 0
    if kind == "constant":
        assert int(sol.stats["num_rejected_steps"]) == 0


@pytest.fixture(scope="module")
def cable():
    """Two planar ANCF cable elements released horizontal, 20 ms."""
    return tj.scenes.flexible_pendulum(n_elements=2, element="planar_cable")


T_CABLE = 0.02


@pytest.fixture(scope="module")
def cable_reference(cable):
    """TLISMNI at dt = 2.5e-5 with tight loops: within ~1e-9 m of the exact tip path here
    (second order; the tip moves ~2 mm in 20 ms)."""
    tight = tj.TLISMNI(outer=tj.Newton(), rtol=1e-12, atol=1e-12)
    sol = tj.simulate(cable, tight, 0.0, T_CABLE, 2.5e-5, saveat=tj.SaveAt(t0=False, steps=False))
    return np.asarray(tj.beam_position(cable, sol.q[-1], 1.0))


@pytest.mark.parametrize(
    "name, kind, bound",
    [
        ("tlismni_newton", "constant", 1e-6),
        ("tlismni_newton", "pid", 1e-6),
        pytest.param("tlismni_fixed_point", "constant", 1e-6, marks=pytest.mark.slow),
        pytest.param("adams", "constant", 1e-6, marks=pytest.mark.slow),
        ("adams", "pid", 1e-6),
        ("ode_tsit5", "pid", 1e-6),
        pytest.param("ode_tsit5", "constant", 1e-6, marks=pytest.mark.slow),
    ],
)
def test_every_solver_on_the_cable_pendulum(cable, cable_reference, name, kind, bound):
    """The tip at t1 against the tight TLISMNI run. The constant steps are 1e-4 s (TLISMNI,
    O(h²): ~1e-7 m), 2e-5 s for the explicit methods (their stability limit is set by the
    axial mode, ω ≈ 1e4 rad/s); the error-controlled runs use rtol = atol = 1e-8."""
    explicit = name in ("adams", "ode_tsit5")
    dt0 = (2e-5 if explicit else 1e-4) if kind == "constant" else None
    sol = tj.simulate(cable, SOLVERS[name], 0.0, T_CABLE, dt0,
                      saveat=tj.SaveAt(t0=False, ts=[T_CABLE]),
                      stepsize_controller=_controller(kind))  # fmt: skip
    tip = np.asarray(tj.beam_position(cable, sol.q[-1], 1.0))
    assert np.max(np.abs(tip - cable_reference)) < bound
    assert bool(sol.succeeded)


def test_saving_options(rigid):
    """`SaveAt` on a constant step grid: every k-th step, arbitrary grid times, without t1;
    times off the grid are refused with the fix."""
    solver = SOLVERS["tlismni_fixed_point"]
    every = tj.simulate(rigid, solver, 0.0, 0.1, 1e-2, saveat=tj.SaveAt(steps=5))
    np.testing.assert_allclose(np.asarray(every.ts), [0.0, 0.05, 0.1], atol=1e-12)
    picked = tj.simulate(rigid, solver, 0.0, 0.1, 1e-2, saveat=tj.SaveAt(ts=[0.03, 0.07]))
    np.testing.assert_allclose(np.asarray(picked.ts), [0.0, 0.03, 0.07, 0.1], atol=1e-12)
    full = tj.simulate(rigid, solver, 0.0, 0.1, 1e-2)
    np.testing.assert_array_equal(np.asarray(picked.q)[[1, 2]], np.asarray(full.q)[[3, 7]])
    no_t1 = tj.simulate(rigid, solver, 0.0, 0.1, 1e-2, saveat=tj.SaveAt(steps=5, t1=False))
    np.testing.assert_allclose(np.asarray(no_t1.ts), [0.0, 0.05], atol=1e-12)
    np.testing.assert_array_equal(np.asarray(no_t1.q), np.asarray(every.q)[:2])
    assert int(every.stats["num_steps"]) == 10 and int(every.stats["num_rejected_steps"]) == 0
    with pytest.raises(ValueError, match="step grid"):
        tj.simulate(rigid, solver, 0.0, 0.1, 1e-2, saveat=tj.SaveAt(ts=[0.035]))
    with pytest.raises(ValueError, match="constant step grid"):
        tj.simulate(rigid, solver, 0.0, 0.1, saveat=tj.SaveAt(steps=2), stepsize_controller=PID)
    with pytest.raises(ValueError, match="need dt0"):
        tj.simulate(rigid, solver, 0.0, 0.1)


def test_new_values_compile_nothing(monkeypatch):
    """A second `simulate` of a model rebuilt with other parameter values (density, initial
    angle: the same structure), another initial velocity, and a new dt and t1 whose step
    count falls in the same bucket (21 and 23 steps: both scans are 24 long,
    `_simulate.step_bucket`) reuses the compiled time loop: it is traced once
    (`eqx.debug.assert_max_traces`)."""
    loop = eqx.debug.assert_max_traces(_simulate.integrate_program.__wrapped__, max_traces=1)
    monkeypatch.setattr(_simulate, "integrate_program", eqx.filter_jit(loop))
    solver = tj.TLISMNI()
    a = tj.scenes.rigid_pendulum()
    b = tj.scenes.rigid_pendulum(density=7000.0, initial_angle=0.3)
    sa = tj.simulate(a, solver, 0.0, 0.021, 1e-3)
    sb = tj.simulate(b, solver, 0.0, 0.024, 1.05e-3, qd0=jnp.zeros(7).at[4].set(0.1))
    assert eqx.debug.get_num_traces(loop) == 1
    assert float(sa.q[-1, 2]) != float(sb.q[-1, 2])
    assert sa.q.shape[0] == 22 and sb.q.shape[0] == 24  # t0 and every step, no padding
    assert (int(sa.stats["num_steps"]), int(sb.stats["num_steps"])) == (21, 23)
    assert sa.outer_iterations.shape == (21,) and float(sa.t_final) == 0.021
    np.testing.assert_allclose(np.asarray(sb.ts)[-2:], [22 * 1.05e-3, 0.024], rtol=0, atol=1e-15)


def test_a_new_start_time_compiles_nothing(monkeypatch):
    """A run from another t0 with the same number of steps reuses the initialization and
    the time loop: each is traced once (t0 reaches the initialization as an array, not as a
    static float). The scene is autonomous, so the second run is the first shifted in time
    (its steps differ by the round-off of t1 − t0)."""
    from tlismni_jax._integrator import initial

    init = eqx.debug.assert_max_traces(initial._init_compiled.__wrapped__, max_traces=1)
    loop = eqx.debug.assert_max_traces(_simulate.integrate_program.__wrapped__, max_traces=1)
    monkeypatch.setattr(initial, "_init_compiled", eqx.filter_jit(init))
    monkeypatch.setattr(_simulate, "integrate_program", eqx.filter_jit(loop))
    model = tj.scenes.rigid_pendulum()
    a = tj.simulate(model, None, 0.0, 0.021, 1e-3)
    b = tj.simulate(model, None, 0.5, 0.521, 1e-3)
    assert eqx.debug.get_num_traces(init) == eqx.debug.get_num_traces(loop) == 1
    np.testing.assert_allclose(np.asarray(b.ts), np.asarray(a.ts) + 0.5, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(b.q), np.asarray(a.q), rtol=0, atol=1e-12)


def test_padded_steps_change_nothing():
    """Steps past the run's end pad the scan to its bucket (`_simulate.step_bucket`): a run
    of 21 steps saving every 5th (5 chunks of 5 steps: 4 of them padding) has the same saved
    states, bit for bit, as the run saving every step, and ends at t1 exactly."""
    model = tj.scenes.rigid_pendulum()
    every = tj.simulate(model, None, 0.0, 0.021, 1e-3)
    fifth = tj.simulate(model, None, 0.0, 0.021, 1e-3, saveat=tj.SaveAt(steps=5))
    np.testing.assert_allclose(np.asarray(fifth.ts), [0, 0.005, 0.01, 0.015, 0.02, 0.021],
                               rtol=0, atol=1e-15)  # fmt: skip
    np.testing.assert_array_equal(np.asarray(fifth.q), np.asarray(every.q)[[0, 5, 10, 15, 20, 21]])
    np.testing.assert_array_equal(np.asarray(fifth.outer_iterations),
                                  np.asarray(every.outer_iterations))  # fmt: skip
    assert [_simulate.step_bucket(n) for n in (16, 17, 21, 33, 1000, 1025)] == \
        [16, 20, 24, 40, 1024, 1280]  # fmt: skip


def _pushed(fn, params=()):
    b = tj.ModelBuilder()
    bar = b.add_body("bar", mass=1.0, inertia=np.diag([0.1, 0.1, 0.01]), position=(0, 0, -0.5))
    b.add_spherical(b.ground, bar, point=(0, 0, 0))
    b.add_force(bar, fn, params=params)
    return b.build(project=False)


def _push(t, q, qd, p):
    return jnp.stack([p[0], 0.0, 0.0])


def test_a_fresh_function_with_known_code_warns_once():
    """Functions are static structure, compared by identity: a model rebuilt with a fresh
    lambda compiles again, and says so (`RecompileWarning`, once per code object); one
    function given again, its values in `params=`, is the same structure."""
    import warnings

    def build(k):
        return _pushed(lambda t, q, qd, p: jnp.array([k, 0.0, 0.0]))

    with warnings.catch_warnings():
        warnings.simplefilter("error", tj.RecompileWarning)
        build(1.0)
        a, b = _pushed(_push, jnp.array([1.0])), _pushed(_push, jnp.array([2.0]))
    with pytest.warns(tj.RecompileWarning, match="compiles again.*params="):
        build(2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", tj.RecompileWarning)
        build(3.0)  # warned once for this code
    assert jax.tree.structure(a) == jax.tree.structure(b)
