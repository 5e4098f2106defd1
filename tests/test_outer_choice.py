"""The default outer loop, `FixedPointOrNewton`: the fixed point where its contraction
estimate ρ ≈ βh²ω²_max (with damping) is at most 0.25, Newton elsewhere; the choice static,
made once per run, and reported in `Solution.stats`.

References: the estimate against closed forms (a spring-mass, ρ = (βh²k + γhc)/m; the planar
cable's highest constrained frequency from `natural_frequencies`); the default's run against
an explicit `Newton()` run (the same program, so the same numbers).
"""

from __future__ import annotations

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj
from tlismni_jax._driver import _adaptive_outer
from tlismni_jax._integrator.outer.auto import contraction_estimate

BETA, GAMMA = 0.25, 0.5  # the trapezoidal rule


def spring_mass(k, c=0.0):
    """A 1-kg body on a prismatic joint along x, held by a spring (k, damping c) stretched 0.1 m."""
    b = tj.ModelBuilder(dim=2, gravity=(0.0, 0.0))
    body = b.add_body("m", mass=1.0, inertia=1.0, position=(0.1, 0.0))
    b.add_prismatic(b.ground, body, (0.0, 0.0), (1.0, 0.0))
    b.add_spring_damper(b.ground, body, (-1.0, 0.0), (0.1, 0.0), stiffness=k, damping=c,
                        rest_length=1.0)  # fmt: skip
    return b.build()


@pytest.fixture(scope="module")
def cable16():
    """Issue 30's case: the 16-element planar cable at dt = 1e-4, where the fixed point's
    contraction is 1.96 (it diverges), 20 steps with the default and with Newton."""
    model = tj.scenes.flexible_pendulum(n_elements=16, element="planar_cable")
    dt = 1e-4
    default = tj.simulate(model, tj.TLISMNI(), 0.0, 20 * dt, dt)
    newton = tj.simulate(model, tj.TLISMNI(outer=tj.Newton()), 0.0, 20 * dt, dt)
    return model, default, newton


def test_default_converges_on_the_16_element_cable_at_dt_1e_4(cable16):
    """The default picks Newton there (ρ ≈ 1.96 > 0.25), converges, and reports the choice;
    its run is the explicit Newton run (one program): equal to round-off."""
    _, default, newton = cable16
    assert default.succeeded and int(default.stats["num_steps"]) == 20
    assert default.stats["outer_strategy"] == "Newton"
    assert 1.9 < default.stats["outer_contraction"] < 2.0
    assert newton.stats["outer_strategy"] == "Newton"
    assert np.isnan(newton.stats["outer_contraction"])  # explicit: nothing estimated
    np.testing.assert_allclose(default.q, newton.q, rtol=0, atol=1e-12)


def test_estimate_matches_the_cables_highest_frequency():
    """Against βh²ω²_max from `natural_frequencies` (the motion restricted to the
    constraints): measured ratio 1.022 on the 4-element cable (1.0004 on 8 elements). The
    estimate's free operator has the constrained frequencies interlaced below its own (ratio
    ≥ 1 up to the power iteration's approach from below, 20 iterations); the pin takes only
    a few per cent off the top mode of so short a mesh: bound [0.99, 1.05]."""
    model = tj.scenes.flexible_pendulum(n_elements=4, element="planar_cable")
    solver = tj.TLISMNI()
    state, _ = solver.init(model, 0.0)
    dt = 1e-4
    omega, _ = tj.natural_frequencies(model)
    ratio = contraction_estimate(solver, model, state, dt) / (BETA * dt**2 * omega[-1] ** 2)
    assert 0.99 < ratio < 1.05, ratio


@pytest.mark.parametrize("c", [0.0, 30.0])
def test_estimate_matches_a_spring_mass(c):
    """ρ = (βh²k + γhc)/m for the spring-mass (the damping term enters as γh‖M⁻¹D‖): the
    dominant mode is the spring's, the others (the constrained directions) have no stiffness,
    so 20 power iterations resolve it to round-off; bound 1e-6 relative."""
    k, h = 1e4, 1e-3
    model = spring_mass(k, c)
    solver = tj.TLISMNI()
    state, _ = solver.init(model, 0.0)
    exact = BETA * h**2 * k + GAMMA * h * c
    np.testing.assert_allclose(contraction_estimate(solver, model, state, h), exact, rtol=1e-6)


@pytest.mark.parametrize("h_omega, chosen", [(0.5, "FixedPoint"),
                                             (2.2, "Newton(jacobian='iteration')")])
def test_spring_mass_choice_and_stats(h_omega, chosen):
    """ρ = βh²ω² = 0.0625 (the fixed point) and 1.21 (where the fixed point diverges,
    tests/test_solver.py): the default converges at both, and `stats` names the choice and
    ρ. The spring's stiffness is not in the structured Newton matrix of the sparse path
    (rigid blocks keep M_b), which does not converge there either: the exact Jacobian."""
    h = 1e-2
    model = spring_mass((h_omega / h) ** 2)
    sol = tj.simulate(model, tj.TLISMNI(), 0.0, 5 * h, h)
    assert sol.succeeded
    assert sol.stats["outer_strategy"] == chosen
    np.testing.assert_allclose(sol.stats["outer_contraction"], BETA * h_omega**2, rtol=1e-6)


def test_rigid_pendulum_keeps_the_fixed_point():
    """A model without meshes or force elements takes the fixed point without an estimate
    (its stiffness is that of its motion); the solver it runs is the plain
    `TLISMNI(outer=FixedPoint())`, so the rigid pendulum compiles the same program as
    before."""
    model = tj.scenes.rigid_pendulum()
    solver, choice = tj.TLISMNI().choose_outer(model, 1e-3, lambda: pytest.fail("no state"))
    assert isinstance(choice.strategy, tj.FixedPoint) and choice.basis == "rigid"
    assert np.isnan(choice.contraction)
    assert solver == tj.TLISMNI(outer=tj.FixedPoint())


def test_traced_models_take_the_structural_rule():
    """Under `jax.grad` the model's values are unknown when the program is chosen: a model
    with a mesh takes Newton, one with force elements on rigid bodies Newton with the exact
    Jacobian (a rigid one without force elements takes the fixed point, traced or not)."""
    seen = {}

    def loss(k):
        _, seen["spring"] = tj.TLISMNI().choose_outer(spring_mass(k), 1e-2, lambda: None)
        cable = tj.scenes.flexible_pendulum(n_elements=2, element="planar_cable", young=k)
        _, seen["cable"] = tj.TLISMNI().choose_outer(cable, 1e-4, lambda: None)
        return k

    jax.grad(loss)(jnp.asarray(4e3))
    assert seen["spring"].strategy == tj.Newton(jacobian="iteration")
    assert seen["cable"].strategy == tj.Newton() and seen["cable"].basis == "traced"


def test_adaptive_steps_judge_at_dtmax_else_dt0():
    """With a PIDController the estimate is taken at `dtmax` where set, else at `dt0`."""
    model = spring_mass(1e4)  # ω = 100: the fixed point up to h = 1e-2 (ρ = 0.25)
    solver = tj.TLISMNI()
    pid = diffrax.PIDController(rtol=1e-6, atol=1e-8)
    _, at_dt0 = _adaptive_outer(model, solver, pid, 0.0, 1.0, 5e-3, None, None)
    assert isinstance(at_dt0.strategy, tj.FixedPoint)
    np.testing.assert_allclose(at_dt0.contraction, BETA * 5e-3**2 * 1e4, rtol=1e-6)
    capped = diffrax.PIDController(rtol=1e-6, atol=1e-8, dtmax=5e-2)
    _, at_max = _adaptive_outer(model, solver, capped, 0.0, 1.0, 5e-3, None, None)
    assert at_max.strategy == tj.Newton(jacobian="iteration")


def test_explicit_strategies_and_options():
    """An explicit strategy is kept as given; the default's options are checked."""
    solver = tj.TLISMNI(outer=tj.Anderson())
    model = spring_mass(1e4)
    same, choice = solver.choose_outer(model, 1e-2, lambda: pytest.fail("no state"))
    assert same is solver and choice.basis == "explicit"
    assert isinstance(tj.TLISMNI().outer, tj.FixedPointOrNewton)
    cable = tj.scenes.flexible_pendulum(n_elements=2, element="planar_cable")
    picked = tj.FixedPointOrNewton(newton=tj.ModifiedNewton()).structural(cable)
    assert isinstance(picked, tj.ModifiedNewton)
    with pytest.raises(ValueError, match="threshold"):
        tj.FixedPointOrNewton(threshold=1.0)
    with pytest.raises(ValueError, match="newton"):
        tj.FixedPointOrNewton(newton=tj.FixedPointOrNewton())
