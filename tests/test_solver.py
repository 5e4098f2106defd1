"""The TLISMNI step itself: eq. 8 at convergence, purity, partitioning, the predictor, HHT's
two forms, consistent initialization."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj
from tlismni_jax._system import kinematics as kin

T_EXACT = tj.scenes.rigid_pendulum_period()
MGD = 7800 * 0.4 * 0.02 * 0.02 * 9.81 * 0.2


@pytest.fixture(scope="module")
def model():
    return tj.scenes.rigid_pendulum()


@pytest.fixture(scope="module")
def stepped(model):
    """One step of h = 1e-2 from a moving state (t = 0.3 s, bar swinging)."""
    solver = tj.TLISMNI(rtol=1e-12, atol=1e-12)
    sol = tj.simulate(model, solver, 0.0, 0.3, 1e-2, saveat=tj.SaveAt(steps=False))
    state = sol.final_state
    step = jax.jit(lambda s: solver.step(model, s, 1e-2))
    return solver, state, step


def test_converged_step_satisfies_eq8(model, stepped):
    """The step's result solves the system of eq. 8 (NOTES.md): eq. 1, 2, 3, 4 for all
    coordinates and eqs. 6–7 for the independent ones."""
    solver, s0, step = stepped
    s1, stats = step(s0)
    assert stats.result == tj.RESULTS.successful
    h = 1e-2

    @eqx.filter_jit  # one program for the residuals (eagerly, each operation compiles)
    def residuals(model, s):
        t = s.t
        M = model.mass_matrix(s.q)
        Cq = kin.constraint_jacobian(model, s.q, t)
        Q = model.generalized_forces(t, s.q, s.qd)
        return (M @ s.qdd + Cq.T @ s.lam - Q, model.constraints(s.q, t),
                kin.velocity_residual(model, s.q, s.qd, t),
                kin.acceleration_residual(model, s.q, s.qd, s.qdd, t))  # fmt: skip

    eq1, pos, vel, acc = (np.max(np.abs(np.asarray(r))) for r in residuals(model, s1))
    assert eq1 < 1e-9  # outer tolerance 1e-12 × |Q| ~ 12 N
    assert pos < 1e-12 and vel < 1e-12 and acc < 1e-11
    a, b = (jax.tree.map(np.asarray, s) for s in (s0, s1))  # NumPy: no eager compilations
    i = b.ind
    qd_i = a.qd[i] + h * 0.5 * (a.qdd[i] + b.qdd[i])
    q_i = a.q[i] + h * a.qd[i] + h**2 / 4 * (a.qdd[i] + b.qdd[i])
    np.testing.assert_allclose(b.qd[i], qd_i, atol=1e-12)
    np.testing.assert_allclose(b.q[i], q_i, atol=1e-14)


def test_step_is_pure(stepped):
    _, s0, step = stepped
    a, b = step(s0), step(s0)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)


def test_without_repartitioning_the_pendulum_fails_at_the_far_horizontal(model):
    """With the initial partition (e0 dependent) kept, the dependent block becomes singular
    as e0 → 0 at the far turning point (t = T/2): the step fails, reported, not NaN."""
    sol = tj.simulate(model, tj.TLISMNI(repartition=tj.Fixed()), 0.0, 0.7, 1e-3, throw=False)
    assert sol.result != tj.RESULTS.successful
    assert abs(float(sol.t_final) - T_EXACT / 2) < 0.05
    assert np.all(np.isfinite(np.asarray(sol.q)))


def test_repartitioning_on_ill_conditioning_carries_the_pendulum_through(model):
    solver = tj.TLISMNI(repartition=tj.OnIllConditioning())
    sol = tj.simulate(model, solver, 0.0, T_EXACT, 1e-3)
    assert int(np.sum(sol.repartitioned)) >= 2
    res = tj.constraint_residuals(model, sol)
    assert max(float(np.max(r)) for r in res.values()) < 1e-10


def test_predictor_saves_inner_iterations(model):
    """Section 5, item 5: starting Newton from the Newmark prediction of the dependent
    coordinates needs fewer inner iterations than starting from their latest values."""
    runs = {p: tj.simulate(model, tj.TLISMNI(predict_dependent=p), 0.0, 0.5, 2e-3)
            for p in (True, False)}  # fmt: skip
    inner = {p: float(np.mean(s.inner_iterations)) for p, s in runs.items()}
    assert inner[True] < inner[False], inner
    np.testing.assert_allclose(runs[True].q, runs[False].q, atol=1e-8)


def test_literal_eq11_gains_energy_where_state_space_hht_dissipates(model):
    """The finding behind HHT's default form (see `HHT`): over one period at α = −0.1,
    h = 1e-3, the literal eq. 11 gains 0.17% of m g L/2 (halving with h: first order); the
    state-space form's error is the trapezoidal O(h²) one, ~1e-8 of m g L/2."""
    E = {}
    for form in ("eq11", "state_space"):
        solver = tj.TLISMNI(integrator=tj.HHT(alpha=-0.1, form=form))
        sol = tj.simulate(model, solver, 0.0, T_EXACT, 1e-3, saveat=tj.SaveAt(steps=False))
        E[form] = float(tj.energies(model, sol)["total"][-1])
    assert E["eq11"] > 1e-3 * MGD
    assert abs(E["state_space"]) < 1e-6 * MGD


def test_consistent_initialization_projects_onto_the_manifold(model):
    """From a perturbed q0 and an arbitrary q̇0: the projected state satisfies the constraints
    at the three levels, and the position correction is normal to the manifold (it lies in the
    range of C_qᵀ to first order, so its component in the null space of C_q is second order)."""
    rng = np.random.default_rng(0)
    q0 = model.q0 + 1e-3 * rng.standard_normal(7)
    qd0 = rng.standard_normal(7)
    state, result = tj.TLISMNI().init(model, 0.0, q0, qd0)
    assert result == tj.RESULTS.successful
    assert float(jnp.max(jnp.abs(model.constraints(state.q, 0.0)))) < 1e-12
    assert float(jnp.max(jnp.abs(kin.velocity_residual(model, state.q, state.qd, 0.0)))) < 1e-12
    acc = kin.acceleration_residual(model, state.q, state.qd, state.qdd, 0.0)
    assert float(jnp.max(jnp.abs(acc))) < 1e-11
    Cq = np.asarray(kin.constraint_jacobian(model, state.q, 0.0))
    N = np.linalg.svd(Cq)[2][Cq.shape[0]:]  # null-space basis (rows)
    dq = np.asarray(state.q - q0)
    assert np.linalg.norm(N @ dq) < 1e-3 * np.linalg.norm(dq)
    # the velocity projection is orthogonal: the removed part lies in the range of C_qᵀ
    dv = np.asarray(state.qd - qd0)
    assert np.linalg.norm(N @ dv) < 1e-12


@pytest.mark.parametrize("h_omega, converges", [(1.0, True), (2.2, False)])
def test_outer_fixed_point_limit_is_reported(h_omega, converges):
    """The paper's outer loop is a fixed point whose error is multiplied by about −βh²ω² per
    iteration (NOTES.md): on a stiff spring-mass it converges for hω < 2 (β = 1/4) and
    diverges beyond. A divergence is reported as `outer_max_iterations` — never accepted by
    the round-off stagnation test."""
    k, h = (h_omega / 1e-2) ** 2, 1e-2  # m = 1 kg
    b = tj.ModelBuilder(dim=2, gravity=(0.0, 0.0))
    body = b.add_body("m", mass=1.0, inertia=1.0, position=(0.1, 0.0))
    b.add_prismatic(b.ground, body, (0.0, 0.0), (1.0, 0.0))
    b.add_spring_damper(b.ground, body, (-1.0, 0.0), (0.1, 0.0), stiffness=k, rest_length=1.0)
    sol = tj.simulate(b.build(), tj.TLISMNI(outer=tj.FixedPoint()), 0.0, 0.05, h, throw=False)
    if converges:
        assert sol.result == tj.RESULTS.successful
    else:
        assert sol.result == tj.RESULTS.outer_max_iterations
        assert int(sol.failed_step) == 0


def test_for_init_gives_the_same_initial_state():
    """`simulate` compiles `init` for `solver.for_init()` (shared between solvers that differ
    only in what `init` does not read): the state from an off-manifold q0 is the same, bit
    for bit, as the full solver's own `init` (compiled here for the full solver itself: an
    eager `init` call would run the shared program too)."""
    model = tj.scenes.rigid_pendulum()
    q0 = model.q0 + 1e-3 * jnp.arange(model.n_coordinates)
    solver = tj.TLISMNI(tj.HHT(alpha=-0.1), rtol=1e-11, atol=1e-11, outer=tj.Newton())
    view = solver.for_init()
    assert view == tj.TLISMNI().for_init() and view.outer == tj.FixedPointOrNewton()
    full, r_full = eqx.filter_jit(solver.init)(model, 0.0, q0)
    shared, r_shared = view.init(model, 0.0, q0)
    assert r_full == r_shared == tj.RESULTS.successful
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(shared)):
        np.testing.assert_array_equal(a, b)
