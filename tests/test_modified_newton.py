"""Modified Newton's kept matrix (`TLISMNI(outer=tj.ModifiedNewton())`, `_integrator/newton.py`).

References:
- `newton.kept_correction` is `newton.correction` rearranged: with the matrix Â = M + K̃_Â at
  the current iterate, ρ − Â⁻¹(K̃_Â + K̃_o)ρ = Â⁻¹(Mρ − K̃_oρ) exactly, so the two agree to
  round-off on any model; K̃_o (the stiffness outside Â: force elements, rigid bodies,
  joints' curvature) must be in both.
- `newton.with_operator` is the same linear map as a matrix.
- Both strategies solve the same eq. 8 per step, so their trajectories agree to the outer
  tolerance (1e-8 relative on q̈: a few 1e-11 m in q over these steps).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import tlismni_jax as tj  # noqa: E402
from tlismni_jax._integrator import newton  # noqa: E402
from tlismni_jax._system import kinematics as kin  # noqa: E402

L, W, H, RHO = 0.4, 0.02, 0.02, 7800.0
STEPS, DT = 12, 2.5e-4


@pytest.fixture(scope="module")
def cable():
    return tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable")


def cable_bar_spring():
    """A 3-D cable joined by a spherical joint to a bar (Euler parameters) hung on a spring:
    every kind of stiffness the sparse path's matrix leaves out (force element, rigid body,
    joint curvature)."""
    b = tj.ModelBuilder(dim=3, gravity=(0.0, 0.0, -9.81))
    beam = b.add_beam("beam", n_elements=2, length=L, width=W, height=H, density=RHO,
                      young=2e7, element="cable")  # fmt: skip
    b.add_node_spherical(beam, 0, b.ground)
    bar = b.add_box("bar", size=(0.2, 0.02, 0.02), density=RHO, position=(L + 0.1, 0.0, 0.0))
    b.add_node_spherical(beam, -1, bar)
    b.add_spring_damper(b.ground, bar, (L + 0.2, 0.0, 0.3), (0.1, 0.0, 0.0), stiffness=2e3)
    return b.build()


@eqx.filter_jit
def _both_corrections(model, state, h, r):
    """(correction, kept_correction) with the matrix at the state, for the residual r."""
    t, q, qd, lam = state.t, state.q, state.qd, state.lam
    c_k, c_d = tj.Newmark().newton_coefficients(h)
    Cq = kin.constraint_jacobian(model, q, t)
    nm = newton.assemble(model, tj.RangeSpace(), t, q, qd, lam, Cq, c_k, c_d)
    Kv = lambda v: newton.apply_stiffness(model, t, q, qd, lam, c_k, c_d, v, nm)  # noqa: E731
    full = newton.correction(model, nm, Cq, state.dep, state.ind, r, Kv)
    kept = newton.kept_correction(model, nm, t, q, qd, lam, Cq, state.dep, state.ind, r, c_k,
                                  c_d)  # fmt: skip
    # Without the stiffness outside the matrix: what the test must tell apart.
    no_other = newton.kept_correction(model, nm, t, q, qd, lam, Cq, state.dep, state.ind, r,
                                      0.0 * c_k, 0.0 * c_d)  # fmt: skip
    return full, kept, no_other


def test_kept_correction_is_newtons_step_with_a_fresh_matrix():
    model = cable_bar_spring()
    state, _ = tj.TLISMNI(outer=tj.Newton()).init(model, 0.0)
    # h = 2e-2: the stiffness outside the matrix (spring, joint curvature) weighs against M.
    r = jnp.asarray(np.random.default_rng(0).standard_normal(state.ind.shape[0]))
    full, kept, no_other = _both_corrections(model, state, 2e-2, r)
    scale = float(jnp.max(jnp.abs(full)))
    assert float(jnp.max(jnp.abs(kept - full))) < 1e-11 * scale  # measured 1.7e-16
    # With K̃_o left out the step is wrong at this h (measured: off by 1.07 of its size).
    assert float(jnp.max(jnp.abs(no_other - full))) > 0.1 * scale


@eqx.filter_jit
def _operator_and_solves(model, state, h, r):
    t, q, qd, lam = state.t, state.q, state.qd, state.lam
    c_k, c_d = tj.HHT(alpha=-0.1).newton_coefficients(h)
    Cq = kin.constraint_jacobian(model, q, t)
    nm = newton.assemble(model, tj.RangeSpace(), t, q, qd, lam, Cq, c_k, c_d)
    with_op = newton.with_operator(model, nm, q, Cq, state.dep, state.ind)
    args = (t, q, qd, lam, Cq, state.dep, state.ind, r, c_k, c_d)
    return newton.kept_correction(model, with_op, *args), newton.kept_correction(model, nm, *args)


def test_kept_operator_is_the_correction_as_a_matrix(cable):
    state, _ = tj.TLISMNI(outer=tj.ModifiedNewton()).init(cable, 0.0)
    assert newton._operator_applies(cable) and not newton._operator_applies(cable_bar_spring())
    r = jnp.asarray(np.random.default_rng(1).standard_normal(state.ind.shape[0]))
    by_operator, by_solves = _operator_and_solves(cable, state, 1e-3, r)
    np.testing.assert_allclose(by_operator, by_solves, rtol=0,
                               atol=1e-12 * float(jnp.max(jnp.abs(by_solves))))  # fmt: skip


def test_modified_newton_keeps_its_matrix_and_solves_the_same_steps(cable):
    newton_run = tj.simulate(cable, tj.TLISMNI(outer=tj.Newton()), 0.0, STEPS * DT, DT)
    solver = tj.TLISMNI(outer=tj.ModifiedNewton())
    sol = tj.simulate(cable, solver, 0.0, STEPS * DT, DT)
    np.testing.assert_allclose(sol.q, newton_run.q, rtol=0, atol=1e-10)
    nm, c_k = sol.final_state.kept
    assert float(c_k) == pytest.approx(float(solver.integrator.newton_coefficients(DT)[0]))
    assert nm.operator is not None and nm.operator.shape == (cable.n_dof,) * 2
    assert nm.bands == () and nm.stiffness == ()  # the operator alone is carried
    # Kept from step to step, the matrix makes more evaluations per step than Newton's
    # fresh one (measured 3 → 4–5 on the 8-element cable), never a failure.
    assert float(jnp.mean(sol.outer_iterations)) < 8


@eqx.filter_jit
def _step(model, solver, state, h):
    return solver.step(model, state, h)


def test_kept_matrix_is_remade_for_a_new_step_size(cable):
    """c_K = βh²: a step size whose c_K is more than 25 % off the kept one remakes the
    matrix (it would contract the stiff modes by only |1 − c_K/c_K,kept|)."""
    solver = tj.TLISMNI(outer=tj.ModifiedNewton())
    state, _ = solver.init(cable, 0.0)
    assert state.kept == ()
    state = tj._simulate.prepared_state(cable, solver, state)
    assert float(state.kept[1]) == 0.0  # the mass matrix, made for no step size
    c_k = lambda h: float(solver.integrator.newton_coefficients(h)[0])  # noqa: E731
    state, stats = _step(cable, solver, state, jnp.asarray(DT))
    assert stats.result == tj.RESULTS.successful
    assert float(state.kept[1]) == pytest.approx(c_k(DT))
    state, stats = _step(cable, solver, state, jnp.asarray(2 * DT))
    assert stats.result == tj.RESULTS.successful
    assert float(state.kept[1]) == pytest.approx(c_k(2 * DT))


def test_modified_newton_to_disk_is_the_unchunked_run(cable, tmp_path):
    """Chunks hand the kept matrix on, so a chunked run takes the same iterations as one
    loop (the same numbers to round-off)."""
    solver = tj.TLISMNI(outer=tj.ModifiedNewton())
    ref = tj.simulate(cable, solver, 0.0, STEPS * DT, DT)
    sol = tj.simulate_to_disk(cable, solver, 0.0, STEPS * DT, DT, directory=tmp_path,
                              chunk_steps=STEPS // 2, progress=False)  # fmt: skip
    np.testing.assert_allclose(sol.q, ref.q, rtol=0, atol=1e-13)


def test_gradient_through_the_kept_matrix_matches_finite_differences():
    """Reverse mode through 80 modified-Newton steps (the kept matrix rides in the state,
    with no tangent; the loops differentiate implicitly at their converged points): d(tip
    y at 0.02 s)/d(E scale) against a central difference at step 1e-4, whose truncation
    error is ~5e-10 relative (measured 5.7e-8 at step 1e-3, as h²); measured 5e-10. One
    compiled program (`value_and_grad`) gives the gradient and the differences' values: a
    separate forward program would cost a second compilation for runs of a fraction of a
    second."""
    solver = tj.TLISMNI(outer=tj.ModifiedNewton(), rtol=1e-12, atol=1e-12)

    def tip_y(s):
        model = tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable", young=2e7 * s)
        sol = tj.simulate(model, solver, 0.0, 80 * DT, DT, saveat=tj.SaveAt(steps=80))
        return tj.beam_position(model, sol, xi=1.0)[-1, 1]

    value_and_grad = jax.jit(jax.value_and_grad(tip_y))
    g = float(value_and_grad(1.0)[1])
    f = lambda s: value_and_grad(s)[0]  # noqa: E731
    fd = (float(f(1.0 + 1e-4)) - float(f(1.0 - 1e-4))) / 2e-4
    assert abs(g - fd) <= 1e-7 * abs(fd), (g, fd)


def test_prepare_for_the_step_makes_the_first_steps_matrix(cable):
    """`prepare(model, state, dt)` keeps the matrix for steps of dt at the initial state, the
    one the first step makes from a state prepared without dt (the mass matrix, c_K = 0, is
    then stale and replaced): c_K = βh² (trapezoidal, β = 1/4), and a step from either state
    gives the same solution to round-off."""
    solver = tj.TLISMNI(outer=tj.ModifiedNewton())
    dt = 2.5e-4

    @eqx.filter_jit
    def both():
        state, _ = solver.init(cable, 0.0)
        prepared = (solver.prepare(cable, state, dt), solver.prepare(cable, state))
        return [p.kept[1] for p in prepared], [solver.step(cable, p, dt)[0] for p in prepared]

    (ck_dt, ck_none), (a, b) = both()
    assert float(ck_dt) == pytest.approx(0.25 * dt**2, rel=1e-15)
    assert float(ck_none) == 0.0
    np.testing.assert_allclose(a.q, b.q, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.qdd, b.qdd, rtol=1e-12, atol=1e-12)


def test_refresh_judges_the_contraction_over_two_corrections():
    """`ModifiedNewton.refresh`: the step's first correction alone against
    `first_contraction`; later the geometric mean of the last two against `contraction`.
    The sequence is the 1024-element cable's at dt = 1e-4 with a kept matrix (residuals
    3.8e6, 206, 68, 0.02): the slow second correction (0.33) follows a fast first one, so the
    matrix is kept (a single-correction test refreshed it at nearly every step); two slow
    corrections in a row (0.3, 0.3) refresh it; near the floor (`keep_below`) nothing does."""
    mn = tj.ModifiedNewton()
    inf = jnp.inf
    err = 4.3e4
    assert not mn.refresh(1, 3.8e6, inf, inf, 1e8)  # no correction yet
    assert not mn.refresh(2, 206.0, 3.8e6, inf, err)  # first: 5e-5 ≤ 0.3
    assert mn.refresh(2, 3.0e6, 3.8e6, inf, 1e8)  # first: 0.79 > 0.3
    assert not mn.refresh(3, 68.0, 206.0, 3.8e6, err)  # 0.33 after 5e-5: mean 4e-3
    assert mn.refresh(4, 9.0, 30.0, 100.0, err)  # 0.3, then 0.3
    assert not mn.refresh(4, 9.0, 30.0, 100.0, 5.0)  # within keep_below of the tolerance
