"""Outer-loop strategies (`TLISMNI(outer=...)`, `_integrator/outer/`): the paper's fixed-point
iteration, Anderson mixing, and Newton's method on eq. 8 — with the structured Newton matrix
M + βh²K + γhD bordered by C_q (dense and banded), or the exact Jacobian of one iteration by
autodiff.

Reference: both solve the same nonlinear system of eq. 8 per step, so where both converge
their trajectories agree to the outer tolerance (1e-8 relative on q̈, a few 1e-11 m in q over
these 12 steps). The planar cable pendulum of 3 elements (E = 2×10⁷) is the stiff case: the
fixed point contracts only while βh²ω²_max < 1 (measured limit dt ≈ 2.5e-4 s); Newton has no
such limit.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj

STEPS = 12


@pytest.fixture(scope="module")
def cable():
    return tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable")


def run(model, outer, dt, **kw):
    return tj.simulate(model, tj.TLISMNI(outer=outer, **kw), 0.0, STEPS * dt, dt, throw=False)


def test_newton_solves_the_same_steps_in_fewer_iterations(cable):
    """Every strategy solves the same eq. 8: trajectories agree to the outer tolerance. The
    structured matrix takes 2 iterations per step, tested on the residual G(a) − a (3 on the
    increments of the outputs; measured), against 5 for the fixed point started from the
    extrapolated accelerations (`steps.start_accelerations`; 5–7 from q̈_n); Anderson no
    more than the fixed point."""
    fixed = run(cable, tj.FixedPoint(), 2.5e-4)
    assert fixed.result == tj.RESULTS.successful
    runs = {
        "newton dense": run(cable, tj.Newton(), 2.5e-4, linear_solver=tj.Dense()),
        "anderson": run(cable, tj.Anderson(), 2.5e-4),
    }
    for name, sol in runs.items():
        assert sol.result == tj.RESULTS.successful, name
        np.testing.assert_allclose(sol.q, fixed.q, rtol=0, atol=1e-10, err_msg=name)
    mean = lambda s: float(jnp.mean(s.outer_iterations))  # noqa: E731
    assert mean(runs["newton dense"]) <= 2.0 and mean(fixed) >= 2.5 * mean(runs["newton dense"])
    assert mean(runs["anderson"]) <= mean(fixed)


@pytest.mark.slow  # the suite's time budget (15 min on 2 cores); run with -m slow
def test_newton_converges_where_the_fixed_point_diverges(cable):
    """dt = 4e-3, 16× the fixed point's limit: it fails (a result code, not a silent NaN);
    Newton (the banded structured matrix, and the exact Jacobian of one iteration) and
    modified Newton converge, with the constraints held to the inner tolerance and the
    trapezoidal rule's energy error small against the energy exchanged (measured ~1e-4 of
    it)."""
    dt = 4e-3
    assert run(cable, tj.FixedPoint(), dt).result != tj.RESULTS.successful
    variants = {
        "newton banded": dict(outer=tj.Newton(), linear_solver=tj.RangeSpace()),
        "newton iteration": dict(outer=tj.Newton(jacobian="iteration")),
        "modified_newton": dict(outer=tj.ModifiedNewton()),
    }
    for outer, kw in variants.items():
        sol = tj.simulate(cable, tj.TLISMNI(**kw), 0.0, STEPS * dt, dt, throw=False)
        assert sol.result == tj.RESULTS.successful, outer
        res = tj.constraint_residuals(cable, sol)
        assert float(np.max(res["position"])) < 1e-11
        assert float(np.max(res["acceleration"])) < 1e-6
        E = tj.energies(cable, sol)
        exchanged = float(jnp.max(jnp.abs(E["kinetic"] - E["kinetic"][0])))
        drift = float(jnp.max(jnp.abs(E["total"] - E["total"][0])))
        assert drift < 1e-2 * exchanged, (outer, drift, exchanged)


def test_outer_strategy_is_validated():
    with pytest.raises(ValueError, match="outer-loop strategy"):
        tj.TLISMNI(outer="broyden")
    with pytest.raises(ValueError, match="'structured' or 'iteration'"):
        tj.Newton(jacobian="finite_differences")
    with pytest.raises(ValueError, match="'structured' or 'iteration'"):
        tj.ModifiedNewton(jacobian="finite_differences")
    with pytest.raises(ValueError, match="depth"):
        tj.Anderson(depth=0)
    with pytest.raises(ValueError, match="contraction"):
        tj.ModifiedNewton(contraction=2.0)


def test_failure_names_the_loop_its_residual_step_and_time(cable):
    """The fixed point at 16× its step limit diverges: one SimulationError naming the outer
    loop, its last finite increment (in tolerance units, > 1) and the step; throw=False
    returns the same as data, with the state frozen at the last good step."""
    dt = 4e-3
    sol = run(cable, tj.FixedPoint(), dt)
    assert sol.result == tj.RESULTS.outer_diverged
    assert int(sol.failed_step) == 0 and float(sol.t_final) == 0.0
    assert float(sol.failure_residual) > 1
    np.testing.assert_array_equal(sol.q[-1], sol.q[0])
    message = r"diverged.*outer loop: last increment .*\(step 0,"
    with pytest.raises(tj.SimulationError, match=message) as e:
        tj.simulate(cable, tj.TLISMNI(outer=tj.FixedPoint()), 0.0, STEPS * dt, dt)
    assert e.value.step == 0 and e.value.residual > 1


def test_newton_hht_converges_for_a_steel_cable_at_dt_1e_3():
    """Issue 7's target on the planar cable: E = 2×10¹¹ (steel), HHT α = −0.1, dt = 1e-3 —
    h·ω_max ≈ 100× the fixed point's limit. Newton (banded structured matrix) converges
    every step; the constraints hold to the inner tolerance; the fixed point fails."""
    steel = tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable", young=2e11)
    kw = dict(integrator=tj.HHT(alpha=-0.1), linear_solver=tj.RangeSpace())
    sol = run(steel, tj.Newton(), 1e-3, **kw)
    assert sol.result == tj.RESULTS.successful
    assert float(np.max(tj.constraint_residuals(steel, sol)["position"])) < 1e-11
    assert float(jnp.max(sol.outer_iterations)) <= 10
    assert run(steel, tj.FixedPoint(), 1e-3, **kw).result != tj.RESULTS.successful


@pytest.mark.parametrize("dense_block_max", [0, 64])
def test_sparse_newton_matrix_solves_as_the_dense_one(monkeypatch, dense_block_max):
    """The sparse path's Newton matrix M + c_K K + c_D D — mesh blocks in band storage
    (`DENSE_BLOCK_MAX = 0`) or, for meshes this small, as dense LAPACK blocks (64) — solves
    as the dense path's, assembled by `jax.jacfwd` of the whole force: the pin's constraint
    is linear, so no coupling is left out and the two are the same matrix (agreement to
    round-off, ~1e-12 relative for this steel cable's condition number ~1e4)."""
    from tlismni_jax._integrator import newton

    monkeypatch.setattr(newton, "DENSE_BLOCK_MAX", dense_block_max)
    steel = tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable", young=2e11)
    state, _ = tj.TLISMNI().init(steel, 0.0)
    rng = np.random.default_rng(0)
    # a strained configuration (small: in compression the geometric stiffness can make
    # M + c_K K indefinite, where neither Cholesky applies)
    q = state.q + 1e-5 * rng.standard_normal(state.q.shape)
    qd = rng.standard_normal(state.q.shape)
    c_k, c_d = tj.HHT(alpha=-0.1).newton_coefficients(1e-3)
    args = (0.0, q, qd, state.lam, None, c_k, c_d)
    B = jnp.asarray(rng.standard_normal((q.shape[0], 3)))
    # Compiled, not op by op (hundreds of single-operation compilations); defined here, so
    # that each value of the monkeypatched DENSE_BLOCK_MAX is traced anew.
    assemble = eqx.filter_jit(lambda s: newton.assemble(steel, s, *args))
    solve = eqx.filter_jit(lambda nm: newton._solve_matrix(steel, nm, B))
    paths = {"dense": tj.Dense(), "sparse": tj.RangeSpace()}
    X = {s: solve(assemble(paths[s])) for s in ("dense", "sparse")}
    scale = float(np.abs(X["dense"]).max())
    np.testing.assert_allclose(X["sparse"], X["dense"], rtol=1e-9, atol=1e-12 * scale)
    if dense_block_max:
        # The stiffness product of the correction: from the assembled element blocks (which
        # this dense, undamped mesh keeps, `newton._block_applied`) plus the forward-mode
        # product of the other forces, against the forward-mode product of the whole force.
        nm = assemble(tj.RangeSpace())
        assert nm.stiffness[0] is not None
        v = jnp.asarray(rng.standard_normal(q.shape[0]))
        apply = eqx.filter_jit(
            lambda m: newton.apply_stiffness(steel, 0.0, q, qd, state.lam, c_k, c_d, v, m))
        Kv = {k: apply(m) for k, m in (("blocks", nm), ("jvp", None))}
        scale = float(np.abs(Kv["jvp"]).max())
        np.testing.assert_allclose(Kv["blocks"], Kv["jvp"], rtol=0, atol=1e-12 * scale)



def test_newton_accepts_the_floor_once_its_corrections_have_converged():
    """The 64-element cable at rtol = atol = 1e-9: the residual G(a) − a settles above the
    tolerance (the stiff modes amplify round-off in a by up to βh²ω²_max) while the
    corrections fall below it. A step ends at the first evaluation after a correction within
    the tolerance whose contraction bounds the error it leaves (`residual_error`): measured
    at most 4 evaluations per step for Newton and 6 for modified Newton, where the turn of
    the residual alone took 5 and 9. Both solve the same steps: the positions agree to
    round-off (an accepted a moves q by βh²·δ < 1e-16 m per step)."""
    model = tj.scenes.flexible_pendulum(n_elements=64, element="planar_cable")
    dt, steps = 1e-4, 10
    runs = {name: tj.simulate(model, tj.TLISMNI(outer=outer, rtol=1e-9, atol=1e-9), 0.0,
                              steps * dt, dt)
            for name, outer in (("newton", tj.Newton()), ("modified", tj.ModifiedNewton()))}
    assert int(jnp.max(runs["newton"].outer_iterations)) <= 4, runs["newton"].outer_iterations
    assert int(jnp.max(runs["modified"].outer_iterations)) <= 6, runs["modified"].outer_iterations
    np.testing.assert_allclose(runs["modified"].q[-1], runs["newton"].q[-1], rtol=0, atol=1e-13)


def test_newton_starts_from_two_steps_back_where_the_accelerations_alternate():
    """`steps.newton_start`: q̈_{n−1} where q̈ turned by more than 120° in the last step
    (‖q̈_n + q̈_{n−1}‖∞ < ‖q̈_n − q̈_{n−1}‖∞/√3), else q̈_n; HHT always q̈_n."""
    from types import SimpleNamespace

    from tlismni_jax._integrator.steps import newton_start

    x = jnp.array([1.0, -2.0, 3.0])
    alternating = SimpleNamespace(qdd=x, history=-0.9 * x)
    smooth = SimpleNamespace(qdd=x, history=0.9 * x)
    np.testing.assert_array_equal(newton_start(tj.Newmark(), alternating), -0.9 * x)
    np.testing.assert_array_equal(newton_start(tj.Newmark(), smooth), x)
    np.testing.assert_array_equal(newton_start(tj.HHT(alpha=-0.1), alternating), x)
    quarter_turn = SimpleNamespace(qdd=jnp.array([1.0, 0.0]), history=jnp.array([0.0, 1.0]))
    np.testing.assert_array_equal(newton_start(tj.Newmark(), quarter_turn), quarter_turn.qdd)


def test_newton_on_a_stiff_mesh_needs_fewer_evaluations_from_the_alternating_start():
    """The 16-element cable at dt = 1e-3 (βh²ω²_max ≈ 200): the trapezoidal rule leaves its
    stiffest modes undamped, and their accelerations (the pinned end's slope) change sign
    from step to step. Started from q̈_n, Newton took 4 evaluations in 15 of these 20 steps
    (measured, mean 3.7); from q̈_{n−1} (`steps.newton_start`) at most 3 after the first.
    The start changes the path, not the solution: q agrees with a run at rtol = atol =
    1e-12 to 1e-12 (measured 1.3e-14; the default tolerance on q̈, 1e-8 of |q̈| ≤ 2.5e3,
    moves q by βh² times that, 6e-12, per step)."""
    model = tj.scenes.flexible_pendulum(n_elements=16, element="planar_cable")
    dt = 1e-3
    sol = tj.simulate(model, tj.TLISMNI(outer=tj.Newton()), 0.0, 20 * dt, dt)
    assert int(jnp.max(sol.outer_iterations[1:])) <= 3, sol.outer_iterations
    tight = tj.simulate(model, tj.TLISMNI(outer=tj.Newton(), rtol=1e-12, atol=1e-12), 0.0,
                        20 * dt, dt)  # fmt: skip
    np.testing.assert_allclose(sol.q[-1], tight.q[-1], rtol=0, atol=1e-12)
