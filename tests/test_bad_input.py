"""Bad input gets a clear message naming the problem, never a traceback from inside JAX."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj


@pytest.fixture(scope="module")
def pendulum():
    return tj.scenes.rigid_pendulum()


@pytest.mark.parametrize("dt", [0.0, -1e-3])
def test_nonpositive_dt(pendulum, dt):
    with pytest.raises(ValueError, match="dt must be > 0"):
        tj.simulate(pendulum, tj.TLISMNI(), 0.0, 1.0, dt)


@pytest.mark.parametrize("t1", [0.0, -1.0])
def test_t1_not_after_t0(pendulum, t1):
    with pytest.raises(ValueError, match="t1 must be > t0"):
        tj.simulate(pendulum, tj.TLISMNI(), 0.0, t1, 1e-3)


def test_traced_time_grid_is_refused(pendulum):
    """The number of steps is a static size: t1 traced under jit is a structural error."""
    with pytest.raises(ValueError, match="static argument"):
        jax.jit(lambda t1: tj.simulate(pendulum, tj.TLISMNI(), 0.0, t1, 1e-3).q)(1.0)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nonfinite_initial_state(pendulum, bad):
    q0 = np.asarray(pendulum.q0).copy()
    q0[0] = bad
    with pytest.raises(ValueError, match="q0 contains NaN or Inf"):
        tj.simulate(pendulum, tj.TLISMNI(), 0.0, 0.01, 1e-3, q0=q0)


def test_nonfinite_parameter_names_the_leaf(pendulum):
    model = eqx.tree_at(lambda m: m.gravity, pendulum, jnp.array([0.0, 0.0, jnp.nan]))
    with pytest.raises(ValueError, match=r"model.gravity contains NaN or Inf"):
        tj.simulate(model, tj.TLISMNI(), 0.0, 0.01, 1e-3)


def test_wrong_initial_state_shape(pendulum):
    with pytest.raises(ValueError, match=r"q0 must have shape \(7,\)"):
        tj.simulate(pendulum, tj.TLISMNI(), 0.0, 0.01, 1e-3, q0=np.zeros(6))


@pytest.mark.parametrize("mass", [0.0, -1.0, np.nan])
def test_nonpositive_mass(mass):
    b = tj.ModelBuilder()
    with pytest.raises(ValueError, match="mass must be positive"):
        b.add_body("b", mass=mass, inertia=np.eye(3), position=(0, 0, 0))


def test_nonpositive_mass_set_after_build(pendulum):
    model = eqx.tree_at(lambda m: m.bodies.mass, pendulum, -pendulum.bodies.mass)
    with pytest.raises(ValueError, match="masses must be positive"):
        tj.simulate(model, tj.TLISMNI(), 0.0, 0.01, 1e-3)


def test_bad_inertia_or_material_set_after_build(pendulum):
    """The value checks of every public call (`check_values`, NumPy on concrete values)."""
    J = pendulum.bodies.inertia.at[0, 2, 2].set(-1.0)
    with pytest.raises(ValueError, match="inertias must be symmetric positive definite"):
        tj.simulate(eqx.tree_at(lambda m: m.bodies.inertia, pendulum, J), tj.TLISMNI(),
                    0.0, 0.01, 1e-3)  # fmt: skip
    cable = tj.scenes.flexible_pendulum(n_elements=1, element="planar_cable")
    soft = eqx.tree_at(lambda m: m.meshes[0].poisson, cable, jnp.asarray(0.7))
    with pytest.raises(ValueError, match="Poisson's ratio must be in"):
        tj.simulate(soft, tj.TLISMNI(), 0.0, 0.01, 1e-3)


def test_defaults_and_init_views_are_built_once():
    """Building an equinox Module costs ~0.3 ms: the default solver and `for_init`'s views are
    cached, and equal solvers share one view."""
    from tlismni_jax._integrator.tlismni import default_solver

    assert default_solver() is default_solver() and default_solver() == tj.TLISMNI()
    view = tj.TLISMNI(rtol=1e-6, outer="newton").for_init()
    assert view is tj.TLISMNI().for_init()
    assert tj.TLISMNI(tj.HHT(alpha=-0.1, form="eq11")).for_init().integrator.alpha == -0.1


@pytest.mark.parametrize(
    "inertia, match",
    [
        (np.diag([1.0, 1.0, -1.0]), "positive definite"),
        (np.diag([1.0, 1.0, 0.0]), "positive definite"),
        (np.array([[1.0, 0.5, 0], [0.0, 1, 0], [0, 0, 1]]), "symmetric"),
        (np.diag([1.0, 1.0, 3.0]), "triangle inequality"),
        (np.eye(2), "3×3"),
    ],
)
def test_bad_inertia(inertia, match):
    b = tj.ModelBuilder()
    with pytest.raises(ValueError, match=match):
        b.add_body("b", mass=1.0, inertia=inertia, position=(0, 0, 0))


def test_planar_inertia_must_be_positive():
    b = tj.ModelBuilder(dim=2)
    with pytest.raises(ValueError, match="polar moment"):
        b.add_body("b", mass=1.0, inertia=-1.0, position=(0, 0))


@pytest.mark.parametrize("body", [1, 5, -2])
def test_joint_to_unknown_body(body):
    b = tj.ModelBuilder()
    b.add_box("bar", size=(0.4, 0.02, 0.02), density=7800, position=(0.2, 0, 0))
    with pytest.raises(ValueError, match="not in the model"):
        b.add_spherical(b.ground, body, point=(0, 0, 0))


def test_joint_body_handle_must_be_int():
    b = tj.ModelBuilder()
    with pytest.raises(ValueError, match="body handle"):
        b.add_spherical(b.ground, "bar", point=(0, 0, 0))


def test_joint_kind_not_in_dimension():
    b = tj.ModelBuilder(dim=2)
    bar = b.add_box("bar", size=(0.4, 0.02), density=1.0, position=(0.2, 0))
    with pytest.raises(ValueError, match="planar scene"):
        b.add_spherical(b.ground, bar, point=(0, 0))
    with pytest.raises(ValueError, match="not defined for dim=2"):
        b.add_cylindrical(b.ground, bar, point=(0, 0), axis=(1, 0))


def _bar(dim=3):
    b = tj.ModelBuilder(dim=dim)
    size = (0.4, 0.02, 0.02) if dim == 3 else (0.4, 0.02)
    pos = (0.2, 0, 0) if dim == 3 else (0.2, 0)
    return b, b.add_box("bar", size=size, density=7800, position=pos)


def test_redundant_constraints_are_detected():
    """A revolute joint on top of a spherical joint at the same point: C_q has rank 5 < 9."""
    b, bar = _bar()
    b.add_spherical(b.ground, bar, point=(0, 0, 0))
    b.add_revolute(b.ground, bar, point=(0, 0, 0), axis=(0, 1, 0))
    with pytest.raises(ValueError, match="redundant or conflicting"):
        b.build(redundant="error")  # the default removes them (tests/test_hard_configurations)


def test_redundant_planar_constraints_are_detected():
    """Two pins at the same point (a planar four-bar would be consistent but redundant too)."""
    b, bar = _bar(dim=2)
    b.add_revolute(b.ground, bar, point=(0, 0))
    b.add_revolute(b.ground, bar, point=(0, 0))
    with pytest.raises(ValueError, match="redundant or conflicting"):
        b.build(redundant="error")


def test_conflicting_constraints_cannot_be_made_consistent():
    """Pinned at one end, its tip (on a sphere of radius 0.4 about the pivot) held 0.5 from a
    ground point 2 m away: no configuration satisfies both."""
    b, bar = _bar()
    b.add_spherical(b.ground, bar, point=(0, 0, 0))
    b.add_distance(b.ground, bar, point_i=(0, 2.0, 0), point_j=(0.4, 0, 0), length=0.5)
    with pytest.raises(ValueError, match="could not be projected"):
        b.build()


def test_drive_rejects_unknown_coordinate():
    b, bar = _bar(dim=2)
    with pytest.raises(ValueError, match="coordinate must be one of"):
        b.add_drive(bar, "theta", lambda t, p: t)


def test_bad_solver_and_integrator_settings():
    with pytest.raises(ValueError, match="alpha in"):
        tj.HHT(alpha=-0.5)
    with pytest.raises(ValueError, match="alpha in"):
        tj.HHT(alpha=0.1)
    with pytest.raises(ValueError, match="gamma >= 1/2"):
        tj.Newmark(gamma=0.4)
    with pytest.raises(ValueError, match="repartition"):
        tj.TLISMNI(repartition="sometimes")
    with pytest.raises(ValueError, match="every"):
        tj.SaveAt(every=0)


def test_failed_step_is_reported_not_nan(pendulum):
    """A step whose outer loop hits its cap: throw=True raises with the step and time;
    throw=False returns the partial solution, frozen at the last good state."""
    solver = tj.TLISMNI(max_outer_iterations=1)  # one iteration can never meet the test
    with pytest.raises(tj.SimulationError, match=r"outer loop.*\(step 0, from t = 0 s\)"):
        tj.simulate(pendulum, solver, 0.0, 0.01, 1e-3)
    sol = tj.simulate(pendulum, solver, 0.0, 0.01, 1e-3, throw=False)
    assert sol.result == tj.RESULTS.outer_max_iterations
    assert int(sol.failed_step) == 0 and float(sol.t_fail) == 0.0
    assert np.all(np.isfinite(np.asarray(sol.q)))
    np.testing.assert_array_equal(sol.q[-1], sol.q[0])
