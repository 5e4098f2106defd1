"""The builder as a new user finds it: joint geometry in body-local frames beside the global
form, explicit defaults (gravity, the planar box's thickness), and the consistent initial
state with q̈0 and λ0.

Most checks compare built models (`build(project=False)` compiles nothing); the planar
pendulum's projections share one compiled initialization."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj
from tlismni_jax._model import redundancy
from tlismni_jax._model.builder import _local_axis_frames, _perp_frame
from tlismni_jax._system import kinematics as kin


def _rot(axis, angle):
    """Rotation matrix about a unit axis (Rodrigues)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


# A bar tilted in space, its end on a revolute joint with the ground. The pivot and the axis in
# the bar's frame are what the global form computes: A^T (p - r) and A^T a.
A_BAR = _rot((1, 2, 3), 0.7)
R_BAR = np.array([0.1, -0.2, 0.3])
PIVOT = R_BAR + A_BAR @ np.array([-0.2, 0.0, 0.0])
AXIS = A_BAR @ np.array([0.0, 1.0, 0.0])


def _bar(b):
    return b.add_box("bar", size=(0.4, 0.02, 0.02), density=7800.0, position=R_BAR,
                     orientation=A_BAR)  # fmt: skip


def _revolute(form):
    b = tj.ModelBuilder(dim=3)
    bar = _bar(b)
    if form == "global":
        b.add_revolute(b.ground, bar, point=PIVOT, axis=AXIS)
    else:
        b.add_revolute(b.ground, bar, point_i=PIVOT, point_j=(-0.2, 0.0, 0.0), axis_i=AXIS,
                       axis_j=(0.0, 1.0, 0.0))  # fmt: skip
    return b.build(project=False)


@eqx.filter_jit
def _residual(model):
    return model.constraints(model.q0, 0.0)


def _assert_models_close(a, b, tol=1e-12):
    a, b = eqx.filter(a, eqx.is_array), eqx.filter(b, eqx.is_array)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=tol)


def test_local_revolute_equals_global():
    """A tilted 3-D bar on a revolute joint: same joint data, same q0, same residual."""
    g, loc = _revolute("global"), _revolute("local")
    _assert_models_close(g, loc)
    C = [np.asarray(_residual(m)) for m in (g, loc)]
    np.testing.assert_allclose(C[0], C[1], rtol=0, atol=1e-12)
    assert np.max(np.abs(C[1])) < 1e-12


def _pendulum_2d(form, pin_j=(-0.15, 0.0), project=True):
    b = tj.ModelBuilder(dim=2)
    link = b.add_box("link", size=(0.3, 0.02), density=2700.0, position=(0.1, -0.1),
                     orientation=-np.pi / 4)  # fmt: skip
    c, s = np.cos(-np.pi / 4), np.sin(-np.pi / 4)
    end = np.array([0.1, -0.1]) + np.array([[c, -s], [s, c]]) @ np.array([-0.15, 0.0])
    if form == "global":
        b.add_revolute(b.ground, link, point=end)
    else:
        b.add_revolute(b.ground, link, point_i=end, point_j=pin_j)
    return b.build(project=project)


@pytest.fixture(scope="module")
def pendulums():
    return _pendulum_2d("global"), _pendulum_2d("local")


def test_local_planar_pendulum_simulates_as_global(pendulums):
    """Same data, same consistent q0 and residual, same step."""
    g, loc = pendulums
    _assert_models_close(g, loc)
    C = [np.asarray(_residual(m)) for m in (g, loc)]
    np.testing.assert_allclose(C[0], C[1], rtol=0, atol=1e-12)
    sols = [tj.simulate(m, t1=1e-3, dt0=1e-3) for m in (g, loc)]
    np.testing.assert_allclose(np.asarray(sols[0].q), np.asarray(sols[1].q), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(sols[0].qd), np.asarray(sols[1].qd), rtol=0, atol=1e-12)


def test_local_points_need_not_hold_as_built():
    """A body-local pin that does not meet as built: `build` moves the link onto it."""
    assert np.max(np.abs(np.asarray(_residual(_pendulum_2d("local", (-0.16, 0.01), False))))) > 1e-3
    assert np.max(np.abs(np.asarray(_residual(_pendulum_2d("local", (-0.16, 0.01)))))) < 1e-12


def _unprojected(dim=3, **joint):
    """Two bodies, one joint, not projected: the joint's stored data."""
    b = tj.ModelBuilder(dim=dim)
    if dim == 3:
        one = b.add_box("one", size=(0.4, 0.1, 0.1), density=1000.0, position=(0.2, 0, 0),
                        orientation=_rot((0, 0, 1), 0.3))  # fmt: skip
        two = b.add_box("two", size=(0.4, 0.1, 0.1), density=1000.0, position=(0.5, 0.2, 0.1),
                        orientation=_rot((1, 1, 0), 0.4))  # fmt: skip
    else:
        one = b.add_box("one", size=(0.4, 0.1), density=1000.0, position=(0.2, 0), orientation=0.3)
        two = b.add_box("two", size=(0.4, 0.1), density=1000.0, position=(0.5, 0.2),
                        orientation=-0.5)  # fmt: skip
    return b, one, two


def _ramp(t, params):
    return 0.5 * t**2


def _no_force(t, q, qd, params):
    return jnp.zeros(3)


def _in_body(b, body, x, point=True):
    """A global point (or direction) in `body`'s frame as built."""
    p = b._bodies[body]
    A, r = np.asarray(p["rotation"]), np.asarray(p["position"])
    return A.T @ (np.asarray(x, float) - r) if point else A.T @ np.asarray(x, float)


@pytest.mark.parametrize(
    "kind",
    [
        "prismatic",
        "cylindrical",
        "fixed",
        "universal",
        "angle_drive",
        "rotational_spring",
        "spring",
        "distance",
        "force",
    ],
)
def test_local_forms_give_the_global_data_3d(kind):
    """Each element with points or axes: the body-local form, given the global form's
    geometry in body frames, stores the same data."""
    p, a = np.array([0.35, 0.1, 0.05]), np.array([1.0, 2.0, 2.0]) / 3
    models = []
    for local in (False, True):
        b, i, j = _unprojected()
        L = lambda body, x, point=True: _in_body(b, body, x, point)  # noqa: E731
        pts = dict(point_i=L(i, p), point_j=L(j, p)) if local else dict(point=p)
        axes = dict(axis_i=L(i, a, False), axis_j=L(j, a, False)) if local else dict(axis=a)
        if kind in ("prismatic", "cylindrical"):
            getattr(b, f"add_{kind}")(i, j, **pts, **axes)
        elif kind == "fixed":
            b.add_fixed(i, j, **pts)
        elif kind == "universal":
            n = np.cross(a, (0, 0, 1.0))
            ax = (L(i, a, False), L(j, n, False)) if local else (a, n)
            b.add_universal(i, j, **pts, axis_i=ax[0], axis_j=ax[1], local=local)
        elif kind == "angle_drive":
            b.add_revolute(i, j, point=p, axis=a)
            b.add_angle_drive(i, j, fn=_ramp, **axes)
        elif kind == "rotational_spring":
            b.add_spherical(i, j, point=p)
            b.add_rotational_spring_damper(i, j, 2.0, 0.1, **axes)
        elif kind in ("spring", "distance"):
            q = p + 0.1 * a
            ends = (L(i, p), L(j, q)) if local else (p, q)
            if kind == "spring":
                b.add_spring_damper(i, j, *ends, stiffness=10.0, local=local)
            else:
                b.add_distance(i, j, *ends, local=local)
        else:
            b.add_force(j, _no_force, point=L(j, p) if local else p, local=local)
        models.append(b.build(project=False))
    _assert_models_close(*models)


def test_local_prismatic_2d_gives_the_global_data():
    a, p = np.array([np.cos(0.2), np.sin(0.2)]), np.array([0.3, 0.1])
    models = []
    for local in (False, True):
        b, i, j = _unprojected(dim=2)
        if local:  # axis_i in the opposite sense: an axis is a line
            Ai, Aj = (np.asarray(b._bodies[k]["rotation"]) for k in (i, j))
            b.add_prismatic(i, j, point_i=_in_body(b, i, p), point_j=_in_body(b, j, p),
                            axis_i=-(Ai.T @ a), axis_j=Aj.T @ a)  # fmt: skip
        else:
            b.add_prismatic(i, j, point=p, axis=a)
        models.append(b.build(project=False))
    _assert_models_close(*models)


def test_local_axis_frames():
    """Axes that agree as built: the global form's frames. Any axes: w along each body's
    axis, orthonormal frames, and for (nearly) opposite axes too."""
    Ai, Aj = _rot((1, 0, 1), 0.4), _rot((0, 1, 1), -1.1)
    g = np.array([0.3, -0.4, 0.5])
    Fi, Fj = _local_axis_frames(Ai, Aj, Ai.T @ g * 2, Aj.T @ g)
    Fg = np.asarray(_perp_frame(jnp.asarray(g)))
    np.testing.assert_allclose(Fi, Ai.T @ Fg, atol=1e-14)
    np.testing.assert_allclose(Fj, Aj.T @ Fg, atol=1e-14)
    for ai, aj in [((1, 0, 0), (0, 1, 0)), ((1, 2, 3), (-1, -2, -3)), ((0, 0, 1), (1e-9, 0, -1))]:
        ai, aj = np.asarray(ai, float), np.asarray(aj, float)
        Fi, Fj = (np.asarray(F) for F in _local_axis_frames(Ai, Aj, ai, aj))
        for F, x in ((Fi, ai), (Fj, aj)):
            np.testing.assert_allclose(F.T @ F, np.eye(3), atol=1e-12)
            np.testing.assert_allclose(F[:, 2], x / np.linalg.norm(x), atol=1e-12)
            assert np.linalg.det(F) > 0


@pytest.mark.parametrize("call, match", [
    (lambda b, h: b.add_spherical(b.ground, h, point=(0, 0, 0), point_i=(0, 0, 0),
                                  point_j=(0, 0, 0)), "one form.*point=.*point_i= and point_j="),
    (lambda b, h: b.add_spherical(b.ground, h), "needs a point: point=.*point_i= and point_j="),
    (lambda b, h: b.add_spherical(b.ground, h, point_i=(0, 0, 0)), "point_j is missing"),
    (lambda b, h: b.add_revolute(b.ground, h, point=(0, 0, 0)), "needs an axis: axis="),
    (lambda b, h: b.add_revolute(b.ground, h, point=(0, 0, 0), axis=(0, 1, 0),
                                 axis_i=(0, 1, 0), axis_j=(0, 1, 0)), "axis in one form"),
    (lambda b, h: b.add_prismatic(b.ground, h, point=(0, 0, 0), axis_j=(1, 0, 0)),
     "axis_i is missing"),
    (lambda b, h: b.add_angle_drive(b.ground, h, fn=lambda t, p: t), "angle drive needs an axis"),
    (lambda b, h: b.add_rotational_spring_damper(b.ground, h, 1.0, axis=(0, 1, 0),
                                                 axis_i=(0, 1, 0), axis_j=(0, 1, 0)),
     "rotational spring-damper: give its axis in one form"),
    (lambda b, h: b.add_cylindrical(b.ground, h, point_i=(0, 0, 0), point_j=(0, 0, 0),
                                    axis_i=(0, 0, 0), axis_j=(1, 0, 0)),
     "axis_i must be a nonzero"),
])  # fmt: skip
def test_mixed_or_missing_forms_are_refused(call, match):
    b = tj.ModelBuilder(dim=3)
    h = b.add_box("bar", size=(0.4, 0.02, 0.02), density=7800, position=(0.2, 0, 0))
    with pytest.raises(ValueError, match=match):
        call(b, h)


def test_planar_elements_refuse_axes():
    b = tj.ModelBuilder(dim=2)
    h = b.add_box("bar", size=(0.4, 0.02), density=7800, position=(0.2, 0))
    with pytest.raises(ValueError, match="takes no axis_i"):
        b.add_revolute(b.ground, h, point=(0, 0), axis_i=(1, 0), axis_j=(1, 0))
    with pytest.raises(ValueError, match="takes no axis_i"):
        b.add_rotational_spring_damper(b.ground, h, 1.0, axis_i=(1, 0), axis_j=(1, 0))


def test_planar_box_thickness():
    rho, a, b_, t = 2700.0, 0.3, 0.02, 0.005
    b = tj.ModelBuilder(dim=2)
    thin = b.add_box("thin", size=(a, b_), density=rho, position=(0, 0), thickness=t)
    unit = b.add_box("unit", size=(a, b_), density=rho, position=(1, 0))
    m = {k: float(b._bodies[h]["mass"]) for k, h in (("thin", thin), ("unit", unit))}
    J = float(b._bodies[thin]["inertia"])
    assert m["thin"] == pytest.approx(rho * a * b_ * t, rel=1e-15)
    assert m["unit"] == rho * a * b_  # per unit thickness, as before
    assert J == pytest.approx(m["thin"] * (a**2 + b_**2) / 12, rel=1e-15)
    with pytest.raises(ValueError, match="thickness must be positive"):
        b.add_box("bad", size=(a, b_), density=rho, position=(0, 0), thickness=0.0)
    with pytest.raises(ValueError, match="thickness is for planar boxes"):
        tj.ModelBuilder(dim=3).add_box("c", size=(1, 1, 1), density=1, position=(0, 0, 0),
                                       thickness=0.1)  # fmt: skip


def test_gravity_defaults_and_none():
    np.testing.assert_array_equal(tj.ModelBuilder(dim=3).gravity, [0, 0, -9.81])
    np.testing.assert_array_equal(tj.ModelBuilder(dim=2).gravity, [0, -9.81])
    for dim in (2, 3):
        np.testing.assert_array_equal(tj.ModelBuilder(dim=dim, gravity=0).gravity, np.zeros(dim))
        np.testing.assert_array_equal(tj.ModelBuilder(dim=dim, gravity=(0,) * dim).gravity,
                                      np.zeros(dim))  # fmt: skip
    with pytest.raises(ValueError, match="a number only as gravity=0"):
        tj.ModelBuilder(dim=3, gravity=9.81)


@eqx.filter_jit
def _eq5_residuals(model, state):
    q, qd, t = state.q, state.qd, state.t
    M = model.mass_matrix(q)
    Cq = kin.constraint_jacobian(model, q, t)
    Q = model.generalized_forces(t, q, qd)
    Qd = kin.acceleration_rhs(model, q, qd, t)
    return M @ state.qdd + Cq.T @ state.lam - Q, Cq @ state.qdd - Qd, Cq @ qd


def test_make_consistent_returns_accelerations_and_multipliers(pendulums):
    """q̈0 and λ0 of eq. 5: M q̈ + C_qᵀλ = Q and C_q q̈ = Q_d; q̇0 on C_q q̇ = 0."""
    model, state = tj.make_consistent(pendulums[1], return_state=True)
    np.testing.assert_array_equal(model.q0, state.q)
    np.testing.assert_array_equal(model.qd0, state.qd)
    assert state.lam.shape == (model.n_constraints,)
    for r in _eq5_residuals(model, state):
        assert np.max(np.abs(np.asarray(r))) < 1e-10
    assert np.max(np.abs(np.asarray(state.qdd))) > 1  # it falls: not a trivial zero


def test_rank_tolerance_default_is_the_solvers():
    assert redundancy.RANK_TOL == tj.TLISMNI().rank_tol


def test_initial_euler_parameters_and_rates_reproduce_the_pose_and_omega():
    """The builder's closed forms (in NumPy for concrete values): p from A by Shepperd's
    method and ṗ = ½Eᵀω. Reference: the frame's own maps, A(p) = EḠᵀ and ω = 2Eṗ, must give
    back the rotation and the angular velocity to round-off (|ω| ≈ 4, so 1e-13)."""
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    A = Q * np.sign(np.linalg.det(Q))  # a proper rotation
    omega = rng.standard_normal(3) * 2
    b = tj.ModelBuilder()
    b.add_body("bar", mass=1.0, inertia=np.eye(3), position=(0.1, 0.2, 0.3), orientation=A,
               angular_velocity=omega)  # fmt: skip
    model = b.build(project=False)
    frame = model.bodies.frame
    q, qd = np.asarray(model.q0), np.asarray(model.qd0)
    np.testing.assert_allclose(np.asarray(frame.rotation(q)), A, atol=1e-14)
    np.testing.assert_allclose(np.asarray(frame.angular_velocity(q, qd)), omega, atol=1e-13)
    assert abs(q[3:] @ q[3:] - 1) < 1e-15 and abs(q[3:] @ qd[3:]) < 1e-14
