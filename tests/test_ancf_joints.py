"""Joints between ANCF nodes and rigid bodies, against closed forms and conservation laws.

- A rigid block welded (`add_node_rigid`) to the tip of a stiff cantilever loads it with its
  weight: tip deflection m g L³/(3EI) + q L⁴/(8EI) (Euler–Bernoulli, tip load plus the beam's
  own weight q = ρ A g), and the block rotates with the tip slope.
- A rigid bar hung from a flexible pendulum's free end by a spherical joint
  (`add_node_spherical` to a body point): the joint holds at all three levels and the total
  energy (kinetic + gravity + strain) is conserved by the trapezoidal rule.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import tlismni_jax as tj  # noqa: E402

L, W, H, RHO = 0.4, 0.02, 0.02, 7800.0


def test_tip_block_static_deflection():
    # Planar: a 3-D cable carries no torsion, so a block welded to it could spin freely about
    # the axis (a singular static problem); in the plane the weld is fully determined.
    E, m_block, g = 2e11, 5.0, 9.81
    b = tj.ModelBuilder(dim=2, gravity=(0.0, -g))
    beam = b.add_beam("beam", n_elements=4, length=L, width=W, height=H, density=RHO,
                      young=E, element="planar_cable")  # fmt: skip
    b.add_node_clamp(beam, 0)
    block = b.add_body("block", mass=m_block, inertia=1e-3, position=(L, 0.0))
    b.add_node_rigid(beam, -1, block)
    model = b.build()
    q, _ = tj.static_equilibrium(model)
    I = H * W**3 / 12  # in-plane bending: width is the in-plane size
    q_beam = RHO * W * H * g
    expected = m_block * g * L**3 / (3 * E * I) + q_beam * L**4 / (8 * E * I)
    tip = np.asarray(tj.beam_position(model, q, 1.0))
    # The cubic Hermite cable is exact for the tip-load part and within O(h⁴) for the
    # distributed part (4 elements: < 1e-4 relative); the load is small (δ/L ≈ 2e-5), so
    # geometric nonlinearity is below 1e-6 relative.
    assert tip[1] == pytest.approx(-expected, rel=2e-4)
    # The block follows the tip: its centre stays at the node, its angle is the tip slope.
    names = model.coordinate_names()
    R = np.asarray(q)[[names.index("block.x"), names.index("block.y")]]
    np.testing.assert_allclose(R, tip, atol=1e-12)
    slope = m_block * g * L**2 / (2 * E * I) + q_beam * L**3 / (6 * E * I)
    assert float(q[names.index("block.phi")]) == pytest.approx(-slope, rel=2e-4)


@pytest.fixture(scope="module")
def beam_and_bar():
    b = tj.ModelBuilder(dim=3, gravity=(0.0, 0.0, -9.81))
    beam = b.add_beam("beam", n_elements=3, length=L, width=W, height=H, density=RHO,
                      young=2e7, element="cable")  # fmt: skip
    b.add_node_spherical(beam, 0, b.ground)
    bar = b.add_box("bar", size=(0.2, 0.02, 0.02), density=RHO, position=(L + 0.1, 0.0, 0.0))
    b.add_node_spherical(beam, -1, bar)  # at the node's position: the bar's end face centre
    model = b.build()
    sol = tj.simulate(model, t1=0.05, dt0=1e-4, saveat=tj.SaveAt(steps=10))
    return model, sol


def test_node_to_body_spherical_holds(beam_and_bar):
    model, sol = beam_and_bar
    R = tj.constraint_residuals(model, sol)
    # Position: the inner tolerance (1e-12, floored at 8 eps (1 + |q|)); velocity and
    # acceleration: round-off of the linear solves (n = 25).
    assert np.max(R["position"]) < 1e-11
    assert np.max(R["velocity"]) < 1e-10
    assert np.max(R["acceleration"]) < 1e-7
    names = model.coordinate_names()
    tip = np.asarray(tj.beam_position(model, sol, 1.0))
    q = np.asarray(sol.q)
    # The joint point on the bar is its end face centre, (−0.1, 0, 0) in body axes.
    from tlismni_jax._model.frames import euler_rotation

    Rb = q[:, [names.index(f"bar.{c}") for c in "xyz"]]
    P = q[:, [names.index(f"bar.e{k}") for k in range(4)]]
    ends = Rb + np.stack([np.asarray(euler_rotation(p)) @ np.array([-0.1, 0, 0]) for p in P])
    np.testing.assert_allclose(ends, tip, atol=1e-11)
    assert np.max(np.abs(tip[:, 2])) > 1e-3  # it did move


def test_node_to_body_energy(beam_and_bar):
    model, sol = beam_and_bar
    E = tj.energies(model, sol)
    total = np.asarray(E["total"])
    exchanged = np.ptp(np.asarray(E["potential"]))
    # Trapezoidal rule, smooth motion, h = 1e-4 over 0.05 s: the energy error is O(h²) relative
    # to the energy exchanged (measured ~1e-7 of it); 1e-5 leaves a margin of ~100.
    assert np.max(np.abs(total - total[0])) < 1e-5 * exchanged


def _jacobian_at(model, q, t):
    return np.asarray(jax.jacfwd(lambda x: model.constraints(x, t))(q))


def test_constant_constraint_jacobian_is_declared_where_it_holds():
    """`Model.constant_constraint_jacobian` (which lets the solver keep the partition of
    `init` instead of redoing full pivoting every step) is static structure: true for a cable
    pinned and clamped to the ground and for a single-coordinate drive of a planar block, where
    C_q is then the same at random configurations and times (exactly: the equations are affine
    in q); false as soon as a node is joined to a rigid body or the model has a revolute
    joint, whose C_q does vary."""
    rng = np.random.default_rng(0)

    def varies(model):
        q0 = np.asarray(model.q0)
        J0 = _jacobian_at(model, q0, 0.0)
        return max(np.max(np.abs(_jacobian_at(model, q0 + 0.1 * rng.standard_normal(q0.size),
                                              t) - J0)) for t in (0.0, 0.7))  # fmt: skip

    b = tj.ModelBuilder(dim=2, gravity=(0.0, -9.81))
    beam = b.add_beam("beam", n_elements=2, length=L, width=W, height=H, density=RHO,
                      young=2e7, element="planar_cable")  # fmt: skip
    b.add_node_spherical(beam, 0, b.ground)
    b.add_node_clamp(beam, -1)
    block = b.add_body("block", mass=1.0, inertia=1e-3, position=(0.0, 1.0))
    b.add_drive(block, "x", lambda t, p: p[0] * jnp.sin(t), params=(0.1,))
    constant = b.build(project=False)
    assert constant.constant_constraint_jacobian
    assert varies(constant) == 0.0

    b = tj.ModelBuilder(dim=2, gravity=(0.0, -9.81))
    beam = b.add_beam("beam", n_elements=2, length=L, width=W, height=H, density=RHO,
                      young=2e7, element="planar_cable")  # fmt: skip
    b.add_node_spherical(beam, 0, b.ground)
    bar = b.add_body("bar", mass=1.0, inertia=1e-3, position=(L + 0.1, 0.0))
    b.add_node_spherical(beam, -1, bar)  # a node joined to a rigid body
    hung = b.build(project=False)
    assert not hung.constant_constraint_jacobian
    assert varies(hung) > 0

    b = tj.ModelBuilder(dim=2, gravity=(0.0, -9.81))
    link = b.add_body("link", mass=1.0, inertia=1e-3, position=(0.5, 0.0))
    b.add_revolute(b.ground, link, point=(0.0, 0.0))
    revolute = b.build(project=False)
    assert not revolute.constant_constraint_jacobian
    assert varies(revolute) > 0
