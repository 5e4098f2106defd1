"""Bad input gets a clear message naming the problem, never a traceback from inside JAX."""

import diffrax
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


def test_success_reads_as_such_and_failures_still_raise():
    """`RESULTS.successful` prints as "successful" (equinox shows an item's message), and
    `error_if` raises only the failures' messages, under jit too."""
    assert repr(tj.RESULTS.successful).endswith("RESULTS<successful>")
    assert tj.RESULTS[tj.RESULTS.successful] == "successful"

    @jax.jit
    def check(x):
        result = tj.RESULTS.where(x > 0, tj.RESULTS.nonfinite, tj.RESULTS.successful)
        return result.error_if(x, result != tj.RESULTS.successful)

    assert float(check(-1.0)) == -1.0
    with pytest.raises(Exception, match="A non-finite value"):
        jax.block_until_ready(check(1.0))


def test_solution_succeeded(pendulum):
    z, zero = jnp.zeros(()), jnp.array(0)
    sol = tj.Solution(ts=z[None], q=pendulum.q0[None], qd=pendulum.qd0[None],
                      qdd=pendulum.q0[None], lam=jnp.zeros((1, 4)),
                      result=tj.RESULTS.successful, t_final=z,
                      stats=dict(num_steps=zero, num_rejected_steps=zero))  # fmt: skip
    assert bool(sol.succeeded) and int(sol.failed_step) == -1
    failed = eqx.tree_at(lambda s: s.result, sol, tj.RESULTS.max_steps_reached)
    assert not bool(failed.succeeded) and int(failed.failed_step) == 0


def test_defaults_and_init_views_are_built_once():
    """Building an equinox Module costs ~0.3 ms: the default solver and `for_init`'s views are
    cached, and equal solvers share one view."""
    from tlismni_jax._integrator.tlismni import default_solver

    assert default_solver() is default_solver() and default_solver() == tj.TLISMNI()
    view = tj.TLISMNI(rtol=1e-6, outer=tj.Newton()).for_init()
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
    with pytest.raises(ValueError, match="steps"):
        tj.SaveAt(steps=0)


def test_failed_step_is_reported_not_nan(pendulum):
    """A step whose outer loop hits its cap: throw=True raises with the step and time;
    throw=False returns the partial solution, frozen at the last good state."""
    solver = tj.TLISMNI(max_outer_iterations=1)  # one iteration can never meet the test
    with pytest.raises(tj.SimulationError, match=r"outer loop.*\(step 0, from t = 0 s\)"):
        tj.simulate(pendulum, solver, 0.0, 0.01, 1e-3)
    sol = tj.simulate(pendulum, solver, 0.0, 0.01, 1e-3, throw=False)
    assert sol.result == tj.RESULTS.outer_max_iterations and not bool(sol.succeeded)
    assert bool(eqx.tree_at(lambda s: s.result, sol, tj.RESULTS.successful).succeeded)
    assert int(sol.failed_step) == 0 and float(sol.t_final) == 0.0
    assert np.all(np.isfinite(np.asarray(sol.q)))
    np.testing.assert_array_equal(sol.q[-1], sol.q[0])


# ---- the catalogue: plausible mistakes, each a clear error naming the fix, before any compile --


class CLIError(Exception):
    """`tlismni ...` exited with an error; the message is what it printed on stderr."""


def _cli(*args):
    import contextlib
    import io

    from tlismni_jax import cli

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            cli.main([str(a) for a in args])
    except SystemExit as e:
        raise CLIError(f"exit {e.code}: {err.getvalue()}") from None
    raise AssertionError("the command line accepted the input")


def _b(dim=3):
    """A builder holding one bar, its handle."""
    b = tj.ModelBuilder(dim=dim)
    size, pos = ((0.4, 0.02, 0.02), (0.2, 0, 0)) if dim == 3 else ((0.4, 0.02), (0.2, 0))
    return b, b.add_box("bar", size=size, density=7800, position=pos)


def _with_force(fn, torque=False, dim=3):
    b, bar = _b(dim)
    (b.add_torque if torque else b.add_force)(bar, fn)
    return b.build()


def _other_builder(ctx):
    _, bar = _b()
    b, _ = _b()
    b.add_spherical(b.ground, bar, point=(0, 0, 0))


def _twice(first, second):
    b, bar = _b()
    first(b, bar)
    second(b, bar)


def _beam(b, **kw):
    args = dict(n_elements=1, length=0.4, width=0.02, height=0.02, density=7800, young=2e7)
    return b.add_beam("beam", **{**args, **kw})


def _npz(ctx, name, **arrays):
    path = ctx.tmp / name
    np.savez(path, **arrays)
    return path


def _foreign_manifest(ctx):
    (ctx.tmp / "run").mkdir()
    (ctx.tmp / "run" / "manifest.json").write_text('{"format": "something else"}')
    return tj.load_results(ctx.tmp / "run")


def _sim(ctx, *args, **kw):
    return tj.simulate(ctx.model, tj.TLISMNI(), *args, **kw)


_PID = diffrax.PIDController(rtol=1e-6, atol=1e-6)

_ramp = lambda t, p: t  # noqa: E731
_zero3 = lambda t, q, qd, p: jnp.zeros(3)  # noqa: E731
# (name, exception, callable of the test's context, regex of the message)
# fmt: off
CATALOGUE = [
    # -- the builder --
    ("handle from another builder", ValueError, _other_builder, "belongs to another ModelBuilder"),
    ("zero-length revolute axis", ValueError, lambda c: (lambda b, h: b.add_revolute(
        b.ground, h, (0, 0, 0), axis=(0, 0, 0)))(*_b()), r"axis must be a nonzero vector"),
    ("zero-length planar prismatic axis", ValueError, lambda c: (lambda b, h: b.add_prismatic(
        b.ground, h, (0, 0), axis=(0, 0)))(*_b(2)), "axis must be a nonzero vector"),
    ("zero-length universal axis", ValueError, lambda c: (lambda b, h: b.add_universal(
        b.ground, h, (0, 0, 0), (1, 0, 0), (0, 0, 0)))(*_b()), "axis_j must be a nonzero"),
    ("non-perpendicular universal axes", ValueError, lambda c: (lambda b, h: b.add_universal(
        b.ground, h, (0, 0, 0), (1, 0, 0), (1, 1, 0)))(*_b()), "must be perpendicular"),
    ("drive returning a vector", ValueError, lambda c: (lambda b, h: b.add_drive(
        h, "x", lambda t, p: jnp.stack([t, t])))(*_b()),
     r"fn must be fn\(t, params\) -> a scalar.*returned shape \(2,\)"),
    ("drive with the forces' signature", ValueError, lambda c: (lambda b, h: b.add_drive(
        h, "x", lambda t, q, qd, p: t))(*_b()), r"fn\(t, params\) -> a scalar.*TypeError"),
    ("angle drive returning a vector", ValueError, lambda c: (lambda b, h: b.add_angle_drive(
        b.ground, h, (0, 1, 0), lambda t, p: jnp.zeros(2)))(*_b()), r"fn\(t, params\)"),
    ("drive fn not callable", ValueError,
     lambda c: (lambda b, h: b.add_drive(h, "x", 0.5))(*_b()), "must be a callable"),
    ("force with the drives' signature", ValueError,
     lambda c: _with_force(lambda t, p: jnp.zeros(3)),
     r"fn must be fn\(t, q, qd, params\) -> a 3-vector.*TypeError"),
    ("force returning a scalar", ValueError, lambda c: _with_force(lambda t, q, qd, p: t),
     r"fn\(t, q, qd, params\).*returned shape \(\)"),
    ("planar torque returning a vector", ValueError,
     lambda c: _with_force(_zero3, torque=True, dim=2),
     r"-> a scalar .*returned shape \(3,\)"),
    ("force on the ground", ValueError,
     lambda c: (lambda b, h: b.add_force(b.ground, _zero3))(*_b()),
     "force on the ground does nothing"),
    ("mass as a string", ValueError, lambda c: tj.ModelBuilder().add_body(
        "b", mass="1.0", inertia=np.eye(3), position=(0, 0, 0)), "mass must be a number"),
    ("position with NaN", ValueError, lambda c: tj.ModelBuilder().add_body(
        "b", mass=1.0, inertia=np.eye(3), position=(0, np.nan, 0)), "position must be finite"),
    ("2-vector point in 3-D", ValueError, lambda c: (lambda b, h: b.add_spherical(
        b.ground, h, point=(0, 0)))(*_b()), r"point must have shape \(3,\)"),
    ("orientation not 3x3", ValueError, lambda c: tj.ModelBuilder().add_body(
        "b", mass=1.0, inertia=np.eye(3), position=(0, 0, 0), orientation=np.eye(2)),
     "3×3 rotation matrix"),
    ("gravity of the wrong length", ValueError, lambda c: tj.ModelBuilder(gravity=(0, -9.81)),
     r"gravity must have shape \(3,\)"),
    ("dim 4", ValueError, lambda c: tj.ModelBuilder(dim=4), "dim must be 2 .* or 3"),
    ("body name not a string", ValueError, lambda c: tj.ModelBuilder().add_body(
        3, mass=1.0, inertia=np.eye(3), position=(0, 0, 0)), "name must be a non-empty string"),
    ("duplicate body name", ValueError, lambda c: (lambda b, h: b.add_box(
        "bar", size=(1, 1, 1), density=1, position=(0, 0, 0)))(*_b()), "named 'bar' already"),
    ("duplicate joint name", ValueError, lambda c: _twice(
        lambda b, h: b.add_spherical(b.ground, h, (0, 0, 0), name="pin"),
        lambda b, h: b.add_spherical(b.ground, h, (0.4, 0, 0), name="pin")),
     "joint named 'pin' already exists"),
    ("joint between a body and itself", ValueError, lambda c: (lambda b, h: b.add_spherical(
        h, h, (0, 0, 0)))(*_b()), "needs two different bodies"),
    ("joint between the ground and itself", ValueError, lambda c: (lambda b, h: b.add_spherical(
        b.ground, b.ground, (0, 0, 0)))(*_b()), "ground and itself"),
    ("body handle as a float", ValueError, lambda c: (lambda b, h: b.add_spherical(
        b.ground, 0.0, (0, 0, 0)))(*_b()), "must be a body handle"),
    ("mesh handle as a body", ValueError, lambda c: (lambda b, h: b.add_spherical(
        b.ground, _beam(b), (0, 0, 0)))(*_b()), "mesh handle of 'beam'.*add_node_spherical"),
    ("spring between coincident points", ValueError, lambda c: (lambda b, h: b.add_spring_damper(
        b.ground, h, (0, 0, 0), (0, 0, 0), stiffness=1.0))(*_b()), "two distinct points"),
    ("negative spring stiffness", ValueError, lambda c: (lambda b, h: b.add_spring_damper(
        b.ground, h, (0, 0, 0), (0.2, 0, 0), stiffness=-1.0))(*_b()),
     "stiffness must be finite and >= 0"),
    ("negative distance", ValueError, lambda c: (lambda b, h: b.add_distance(
        b.ground, h, (0, 0, 0), (0.4, 0, 0), length=-1.0))(*_b()), "length > 0"),
    ("box of negative size", ValueError, lambda c: tj.ModelBuilder().add_box(
        "b", size=(1, -1, 1), density=1, position=(0, 0, 0)), "size must be positive"),
    ("beam of zero elements", ValueError, lambda c: _beam(tj.ModelBuilder(), n_elements=0),
     "n_elements must be an integer >= 1"),
    ("unknown beam element", ValueError, lambda c: _beam(tj.ModelBuilder(), element="shell"),
     "element must be one of"),
    ("beam section axis along the beam", ValueError, lambda c: _beam(
        tj.ModelBuilder(), section_axis=(2, 0, 0)), "parallel to the beam's direction"),
    ("node out of range", ValueError, lambda c: (lambda b: b.add_node_clamp(_beam(b), 5))(
        tj.ModelBuilder()), "node 5 does not exist"),
    ("empty model", ValueError, lambda c: tj.ModelBuilder().build(), "no bodies"),
    ("unknown redundant policy", ValueError, lambda c: _b()[0].build(redundant="drop"),
     "redundant must be 'remove' or 'error'"),
    # -- the drivers --
    ("simulate(solver, model)", ValueError, lambda c: tj.simulate(tj.TLISMNI(), c.model),
     r"swapped: call simulate\(model, solver"),
    ("simulate(None)", ValueError, lambda c: tj.simulate(None, tj.TLISMNI()),
     r"simulate\(model, solver.*model must be a tlismni_jax.Model.*got NoneType"),
    ("an integrator as the solver", ValueError, lambda c: tj.simulate(c.model, tj.HHT()),
     r"TLISMNI\(integrator=HHT\(...\)\)"),
    ("dt as a string", ValueError, lambda c: _sim(c, 0.0, 1.0, "1e-3"),
     "dt0 must be a real number"),
    ("t1 as a string", ValueError, lambda c: _sim(c, 0.0, "2"), "t1 must be a real number"),
    ("t0 as a bool", ValueError, lambda c: _sim(c, True, 1.0), "t0 must be a real number"),
    ("dt NaN", ValueError, lambda c: _sim(c, 0.0, 1.0, np.nan), "dt must be finite"),
    ("saveat an int", ValueError, lambda c: _sim(c, saveat=5),
     "saveat must be a tlismni_jax.SaveAt"),
    ("backsolve adjoint for TLISMNI", ValueError, lambda c: _sim(
        c, 0.0, 0.01, 1e-3, adjoint=diffrax.BacksolveAdjoint()), "adjoint=BacksolveAdjoint"),
    ("velocities of the wrong shape", ValueError, lambda c: _sim(c, 0.0, 0.01, 1e-3,
                                                                   qd0=np.zeros(3)),
     r"qd0 must have shape \(7,\)"),
    ("adaptive simulate(solver, model)", ValueError, lambda c: tj.simulate(
        tj.TLISMNI(), c.model, stepsize_controller=_PID), r"swapped: call simulate\(model, solver"),
    ("adaptive rtol a string", ValueError, lambda c: _sim(
        c, stepsize_controller=diffrax.PIDController(rtol="1e-6", atol=1e-6)),
     "rtol must be a real number"),
    ("adaptive max_steps 0", ValueError, lambda c: _sim(c, stepsize_controller=_PID, max_steps=0),
     "max_steps must be an integer >= 1"),
    ("Adams simulate(None)", ValueError, lambda c: tj.simulate(None, tj.Adams(), 0.0, 1.0, 1e-3),
     r"simulate\(model, solver.*model must be a tlismni_jax.Model"),
    ("Adams simulate(solver, model)", ValueError, lambda c: tj.simulate(
        tj.Adams(), c.model, 0.0, 1.0, 1e-3),
     r"swapped: call simulate\(model, solver"),
    ("ODE simulate(None)", ValueError, lambda c: tj.simulate(None, tj.ODE()),
     r"simulate\(model, solver.*model must be a tlismni_jax.Model"),
    ("ODE simulate(solver, model)", ValueError, lambda c: tj.simulate(
        tj.ODE(diffrax.Tsit5()), c.model),
     r"swapped: call simulate\(model, solver"),
    ("diffrax solver simulate(solver, model)", ValueError, lambda c: tj.simulate(
        diffrax.Tsit5(), c.model),
     r"swapped: call simulate\(model, solver"),
    ("a bare diffrax solver", ValueError, lambda c: tj.simulate(c.model, diffrax.Tsit5()),
     r"Wrap a diffrax solver: tj.ODE\(diffrax.Tsit5\(\)\)"),
    ("ODE of a TLISMNI solver", ValueError, lambda c: tj.ODE(tj.TLISMNI()),
     r"ODE\(solver\) takes a diffrax solver"),
    ("simulate_to_disk swapped", ValueError, lambda c: tj.simulate_to_disk(
        tj.TLISMNI(), c.model, directory=c.tmp, chunk_steps=5),
     r"swapped: call simulate_to_disk\(model, solver, t0, t1, dt0, directory="),
    ("simulate_to_disk into a file", ValueError, lambda c: tj.simulate_to_disk(
        c.model, directory=_npz(c, "f.npz", ts=np.zeros(1)), chunk_steps=5),
     "exists and is not a directory"),
    ("sweep(solver)", ValueError, lambda c: tj.sweep(tj.TLISMNI()),
     r"swapped: call sweep\(scene, params, solver, t0, t1, dt0\)"),
    ("sweep params not a dict", ValueError, lambda c: tj.sweep(tj.scenes.rigid_pendulum,
                                                    tj.scenes.rigid_pendulum),
     "params must be a dict"),
    ("sweep a Model's keywords", ValueError, lambda c: tj.sweep(c.model, {"length": [0.3, 0.4]}),
     "there are no keywords to sweep"),
    ("sweep a scalar", ValueError, lambda c: tj.sweep(tj.scenes.rigid_pendulum, {"length": 0.4}),
     "must have a leading batch axis"),
    ("sweep a NaN member", ValueError, lambda c: tj.sweep(tj.scenes.rigid_pendulum,
                                              {"length": [0.3, np.nan]}),
     r"not finite for members \[1\]"),
    ("sweep batch sizes disagree", ValueError, lambda c: tj.sweep(
        tj.scenes.rigid_pendulum, {"length": [0.3, 0.4]}, q0=np.zeros((3, 7))),
     "batch sizes disagree"),
    ("sweep workers 0", ValueError, lambda c: tj.sweep(tj.scenes.rigid_pendulum, {"length": [0.3]},
                                           workers=0), "workers must be a positive integer"),
    # -- the files read --
    ("load_results of an unrelated npz", ValueError, lambda c: tj.load_results(
        _npz(c, "weights.npz", w=np.zeros(3))), r"not a results file: it has no ts or q"),
    ("load_results without q", ValueError,
     lambda c: tj.load_results(_npz(c, "t.npz", ts=np.zeros(3))),
     "has no q array"),
    ("load_results of broken settings", ValueError, lambda c: tj.load_results(_npz(
        c, "s.npz", ts=np.zeros(1), q=np.zeros((1, 7)), settings=np.array("{oops"))),
     "settings array is not the JSON"),
    ("load_results of a foreign manifest", ValueError, _foreign_manifest,
     "not a tlismni_jax.simulate_to_disk manifest"),
    # -- the command line: bad paths refused before anything is simulated --
    ("CLI --out under a missing parent", CLIError, lambda c: _cli(
        "simulate", "rigid_pendulum", "--out", c.tmp / "no" / "such" / "run.npz"),
     r"parent directory .*no/such does not exist"),
    ("CLI --out under a file", CLIError, lambda c: _cli(
        "simulate", "rigid_pendulum", "--out", _npz(c, "f.npz", ts=np.zeros(1)) / "run.npz"),
     "f.npz is a file, not a directory"),
    ("CLI --out an existing directory", CLIError, lambda c: _cli(
        "simulate", "rigid_pendulum", "--out", c.tmp), "is a directory; give a file name"),
    ("CLI chunked --out an existing file", CLIError, lambda c: _cli(
        "simulate", "rigid_pendulum", "--chunk-steps", 5,
        "--out", _npz(c, "f.npz", ts=np.zeros(1))), "is an existing file, not a directory"),
    ("CLI --dt not a number", CLIError, lambda c: _cli(
        "simulate", "rigid_pendulum", "--dt", "1ms", "--out", c.tmp / "r.npz"),
     "argument --dt: must be a number"),
    ("CLI --resume without --chunk-steps", CLIError, lambda c: _cli(
        "simulate", "rigid_pendulum", "--resume", "--out", c.tmp / "r.npz"),
     "give --chunk-steps too"),
    ("CLI paper --out under a missing parent", CLIError, lambda c: _cli(
        "paper", "--out", c.tmp / "no" / "figs"), "parent directory .* does not exist"),
    ("CLI fit --out under a file", CLIError, lambda c: _cli(
        "fit", "--fit", "young=3e7", "--out", _npz(c, "f.npz", ts=np.zeros(1)) / "fit"),
     "is a file, not a directory"),
    ("CLI fit --data missing", CLIError, lambda c: _cli(
        "fit", "--fit", "young=3e7", "--data", c.tmp / "none.npz", "--out", c.tmp / "fit"),
     "--data .*none.npz: cannot read it"),
    ("CLI fit --data without y", CLIError, lambda c: _cli(
        "fit", "--fit", "young=3e7", "--data", _npz(c, "d.npz", ts=np.zeros(3)),
        "--out", c.tmp / "fit"), r"missing array\(s\) y"),
]
# fmt: on


@pytest.fixture
def ctx(pendulum, tmp_path):
    class Ctx:
        model, tmp = pendulum, tmp_path

    return Ctx


def test_catalogue_is_large():
    assert len(CATALOGUE) >= 40 and len({name for name, *_ in CATALOGUE}) == len(CATALOGUE)


@pytest.mark.parametrize("exc, call, match", [case[1:] for case in CATALOGUE],
                         ids=[case[0] for case in CATALOGUE])  # fmt: skip
def test_catalogue(ctx, exc, call, match):
    """Each mistake raises at once, before anything is compiled (one compilation of the time
    loop takes several seconds; the bound leaves room for a loaded machine), with a message
    naming the problem and its fix."""
    import time

    start = time.perf_counter()
    with pytest.raises(exc, match=match):
        call(ctx)
    assert time.perf_counter() - start < 5.0
