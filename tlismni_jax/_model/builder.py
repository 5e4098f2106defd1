"""`ModelBuilder`: write a mechanism in a few lines.

    b = ModelBuilder(dim=3, gravity=(0, 0, -9.81))
    bar = b.add_box("bar", size=(0.4, 0.02, 0.02), density=7800, position=(0.2, 0, 0))
    b.add_spherical(b.ground, bar, point=(0, 0, 0))  # or point_i=(0, 0, 0), point_j=(-0.2, 0, 0)
    model = b.build()          # q0, q̇0 projected onto the constraints

Joint and force geometry comes in one of two forms, and is stored as body-fixed data:

- global: `point=`, `axis=` in global coordinates at the initial configuration, shared by
  the two bodies, so the joint holds as built;
- body-local: `point_i=` and `point_j=`, `axis_i=` and `axis_j=`, each in its own body's
  frame (the ground's frame is the global one), as Chrono, Exudyn and MuJoCo take them. The
  joint need not hold as built: `build()` moves the initial coordinates to the nearest
  configuration that meets every constraint (`make_consistent`), and constraints that no
  configuration meets are a `ValueError` naming them. Place the bodies near their
  assembled configuration: "nearest" is measured in the coordinates q.

Exactly one form per quantity (a point, an axis); both or neither is a `ValueError`. The
rotation about a body-local axis is referred to the initial configuration, as in the global
form (`_local_axis_frames`). Three elements had per-body global arguments before the local
forms existed and keep them: the points of `add_distance` and `add_spring_damper` and the
cross axes of `add_universal` are global unless `local=True` (`add_force` and
`add_node_spherical` take `local=True` for their point too).

Numbers may be JAX arrays (so a whole scene can be built inside `jax.vmap` or `jax.grad`);
checks on values run when they are concrete. Topology is checked always.

`build()` projects with `make_consistent` (the integrator's `TLISMNI.init`): the builder is
the one module of `_model` that sits above the integrator, a front end that assembles the
model's data (the rest of `_model`) and hands back a consistent model.

The flexible bodies' methods (`add_beam`, `add_node_*`) are in `mesh_builder`, the argument
checks in `builder_checks`; `ModelBuilder` inherits both.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import numpy as np

from .._integrator.consistent import make_consistent
from .._misc import Index, array_namespace, default_float, is_concrete, on_device
from . import forces as F
from . import joints as J
from .bodies import RigidBodies
from .builder_checks import (
    GROUND,
    BodyHandle,
    BuilderChecks,
    check_callable,
    check_fn,
    check_nonnegative,
)
from .builder_checks import MeshHandle as MeshHandle
from .builder_checks import RecompileWarning as RecompileWarning
from .frames import FRAMES, euler_from_rotation
from .mesh_builder import MeshBuilder
from .model import Model


def _perp_frame(axis):
    """An orthonormal frame (u, v, w) with w along `axis` (columns)."""
    xp = array_namespace(axis)
    w = axis / xp.linalg.norm(axis)
    helper = xp.where(xp.abs(w[0]) < 0.9, xp.array([1.0, 0, 0]), xp.array([0, 1.0, 0]))
    u = xp.cross(helper, w)
    u = u / xp.linalg.norm(u)
    v = xp.cross(w, u)
    return xp.stack([u, v, w], axis=1)


class ModelBuilder(MeshBuilder, BuilderChecks):
    """Collects bodies, joints and forces; `build()` returns a [`Model`][] with a consistent
    initial state.

    **Arguments:**

    - `dim`: 3 for spatial scenes (Euler-parameter bodies), 2 for planar scenes (x, y, φ).
    - `gravity`: the gravity vector (length `dim`). Default (None): standard gravity along
      −z in 3-D, (0, 0, −9.81), and along −y in the plane, (0, −9.81) — SI units, as the
      rest of the model should then be. `gravity=0` (or a zero vector): none.
    - `dtype`: floating dtype of the model (default float64 when x64 is enabled).
    """

    ground = GROUND

    def __init__(self, dim: int = 3, gravity=None, dtype=None):
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 (planar) or 3 (spatial); got {dim!r}.")
        self.dim = dim
        self.frame = FRAMES[dim]
        self.dtype = dtype or default_float()
        standard = (0.0, 0.0, -9.81) if dim == 3 else (0.0, -9.81)
        if gravity is None:
            gravity = standard
        elif isinstance(gravity, (int, float, np.number)) and not isinstance(gravity, bool):
            if gravity != 0:
                raise ValueError(f"gravity is a {dim}-vector, e.g. gravity={standard}; a "
                                 f"number only as gravity=0 (none); got {gravity!r}.")  # fmt: skip
            gravity = (0.0,) * dim
        self.gravity = self._vec(gravity, "gravity")
        self._bodies: list[dict] = []
        self._meshes: list[dict] = []
        self._joints: list[tuple[type, str, dict]] = []
        self._forces: list[tuple[type, str, dict]] = []
        self._token = object()  # the owner of this builder's body handles

    # ---- joint axes ----------------------------------------------------------------------------
    def _joint_frames(self, kind, body_i, body_j, axis, axis_i, axis_j):
        """F_i, F_j: joint frames (u, v, w) in body axes, w along the joint axis, from the
        global `axis` or the body-local `axis_i`, `axis_j` (3-D)."""
        if self._form(kind, "axis", axis, axis_i, axis_j) == "global":
            Fg = _perp_frame(self._axis(axis))
            return self._local_frame(body_i, Fg), self._local_frame(body_j, Fg)
        a_i, a_j = self._axis(axis_i, "axis_i"), self._axis(axis_j, "axis_j")
        return _local_axis_frames(self._pose(body_i)[1], self._pose(body_j)[1], a_i, a_j)

    # ---- bodies ------------------------------------------------------------------------------
    def add_body(self, name: str, *, mass, inertia, position, orientation=None, velocity=None,
                 angular_velocity=None) -> int:  # fmt: skip
        """Add a rigid body; returns its handle.

        **Arguments:**

        - `mass`: mass (> 0).
        - `inertia`: inertia tensor about the centre of mass in body axes (3×3, symmetric
          positive definite) in 3-D; the polar moment (> 0) in the plane.
        - `position`: global position of the centre of mass.
        - `orientation`: body-to-global rotation matrix (3-D) or angle φ (planar); identity.
        - `velocity`, `angular_velocity`: initial velocity of the centre of mass and global
          angular velocity (zero by default).
        """
        mass, inertia = self._mass_properties(name, mass, inertia)
        d = self.dim
        position = self._vec(position, "position")
        if d == 3:
            rot = np.eye(3, dtype=self.dtype) if orientation is None else orientation
            rot = array_namespace(rot).asarray(rot, self.dtype)
            if rot.shape != (3, 3):
                raise ValueError("orientation of a 3-D body is a 3×3 rotation matrix.")
            omega = self._vec(angular_velocity if angular_velocity is not None else [0, 0, 0],
                              "angular_velocity")  # fmt: skip
            q, pd = _spatial_body_coordinates(position, rot, omega)
        else:
            phi = 0.0 if orientation is None else orientation
            phi = array_namespace(phi).asarray(phi, self.dtype)
            xp = array_namespace(phi)
            c, s = xp.cos(phi), xp.sin(phi)
            rot = xp.stack([xp.stack([c, -s]), xp.stack([s, c])])
            omega = 0.0 if angular_velocity is None else angular_velocity
            omega = array_namespace(omega).asarray(omega, self.dtype)
            pd = omega[None]
            q = array_namespace(position, phi).concatenate([position, phi[None]])
        v = self._vec(velocity if velocity is not None else [0.0] * d, "velocity")
        qd = array_namespace(v, pd).concatenate([v, pd])
        self._bodies.append(dict(name=name, mass=mass, inertia=inertia, position=position,
                                 rotation=rot, q=q, qd=qd))  # fmt: skip
        return BodyHandle(len(self._bodies) - 1, name, self._token)

    def add_box(self, name: str, *, size, density, position, orientation=None, thickness=None,
                **kw) -> int:  # fmt: skip
        """A homogeneous box of edge lengths `size` (body axes) and `density`; mass and
        inertia follow. Other keywords as `add_body`.

        - 3-D: `size` = (a, b, c) and ρ = `density` per unit volume: m = ρabc,
          J = m/12 diag(b² + c², a² + c², a² + b²).
        - Planar: `size` = (a, b) in the plane and J = m(a² + b²)/12 about its normal. With
          `thickness` t (the extent normal to the plane), ρ is per unit volume: m = ρabt.
          Without it, ρ is the density per unit thickness (mass per unit area): m = ρab — a
          3-D density (kg/m³) then makes a plate 1 m thick.
        - `thickness`: planar boxes only (in 3-D `size` has the third edge).
        """
        size, density, thickness = self._box_arguments(name, size, density, thickness)
        mass, inertia = _box_mass_properties(size, density, thickness)
        return self.add_body(name, mass=mass, inertia=inertia, position=position,
                             orientation=orientation, **kw)  # fmt: skip

    # ---- joints ------------------------------------------------------------------------------
    def _add_joint(self, cls, kind, name, i, j, **params):
        if self.dim not in cls.dims:
            raise ValueError(f"A {kind} joint is not defined for dim={self.dim}.")
        i, j = self._check_body(i, "body_i"), self._check_body(j, "body_j")
        if i == GROUND and j == GROUND:
            raise ValueError(f"A {kind} joint between the ground and itself does nothing; "
                             "join a body.")  # fmt: skip
        if i == j:
            raise ValueError(f"A {kind} joint needs two different bodies; got body {i} "
                             "twice (use builder.ground for the fixed frame).")  # fmt: skip
        self._joints.append((cls, self._name(kind, name), dict(i=i, j=j, **params)))

    def add_spherical(self, body_i, body_j, point=None, name=None, *, point_i=None,
                      point_j=None):  # fmt: skip
        """Spherical joint (3-D): the bodies share a point, the global `point` or `point_i`
        (in body i's frame) and `point_j` (in body j's)."""
        if self.dim != 3:
            raise ValueError("add_spherical is 3-D; use add_revolute in a planar scene.")
        s_i, s_j = self._joint_points("spherical joint", body_i, body_j, point, point_i, point_j)
        self._add_joint(J.Spherical, "spherical", name, body_i, body_j, s_i=s_i, s_j=s_j)

    def add_revolute(self, body_i, body_j, point=None, axis=None, name=None, *, point_i=None,
                     point_j=None, axis_i=None, axis_j=None):  # fmt: skip
        """Revolute joint: in 3-D the bodies share a point and turn about a common axis; in
        the plane, a pin at a point.

        The point: the global `point`, or `point_i` and `point_j` in the frames of body i and
        body j. The axis (3-D only): the global `axis`, or `axis_i` and `axis_j` in the
        bodies' frames."""
        s_i, s_j = self._joint_points("revolute joint", body_i, body_j, point, point_i, point_j)
        if self.dim == 2:
            if axis_i is not None or axis_j is not None:
                raise ValueError("A planar revolute joint (a pin) turns about the normal of "
                                 "the plane: it takes no axis_i/axis_j.")  # fmt: skip
            self._add_joint(J.Spherical, "revolute", name, body_i, body_j, s_i=s_i, s_j=s_j)
            return
        F_i, F_j = self._joint_frames("revolute joint", body_i, body_j, axis, axis_i, axis_j)
        self._add_joint(J.Revolute, "revolute", name, body_i, body_j, s_i=s_i, s_j=s_j,
                        F_i=F_i, F_j=F_j)  # fmt: skip

    def _axial(self, cls, kind, name, body_i, body_j, point, axis, point_i, point_j, axis_i,
               axis_j):  # fmt: skip
        """A 3-D joint on a point and an axis, each in the global or the body-local form."""
        self._require_3d(kind)
        s_i, s_j = self._joint_points(f"{kind} joint", body_i, body_j, point, point_i, point_j)
        F_i, F_j = self._joint_frames(f"{kind} joint", body_i, body_j, axis, axis_i, axis_j)
        self._add_joint(cls, kind, name, body_i, body_j, s_i=s_i, s_j=s_j, F_i=F_i, F_j=F_j)

    def add_prismatic(self, body_i, body_j, point=None, axis=None, name=None, *, point_i=None,
                      point_j=None, axis_i=None, axis_j=None):  # fmt: skip
        """Prismatic (translational) joint: body j slides relative to body i along an axis
        through a point, without relative rotation.

        The point: the global `point`, or `point_i` and `point_j` in the frames of body i and
        body j. The axis: the global `axis`, or `axis_i` and `axis_j` in the bodies' frames.
        The relative rotation is locked at its initial value (with body-local axes: at the
        initial one once the axes are made parallel)."""
        if self.dim == 2:
            s_i, s_j = self._joint_points("prismatic joint", body_i, body_j, point, point_i,
                                          point_j)  # fmt: skip
            rel = self._angle(body_i) - self._angle(body_j)
            if self._form("prismatic joint", "axis", axis, axis_i, axis_j) == "global":
                a = self._axis(axis)
                xp = array_namespace(a)
                normal = xp.stack([-a[1], a[0]]) / xp.linalg.norm(a)
                n_j, theta0 = self._pose(body_j)[1].T @ normal, rel
            else:
                a_i, a_j = self._axis(axis_i, "axis_i"), self._axis(axis_j, "axis_j")
                n_j, theta0 = _planar_local_slide(a_i, a_j, rel)
            self._add_joint(J.PlanarPrismatic, "prismatic", name, body_i, body_j,
                            s_i=s_i, s_j=s_j, n_j=n_j, theta0=theta0)  # fmt: skip
            return
        self._axial(J.Prismatic, "prismatic", name, body_i, body_j, point, axis, point_i,
                    point_j, axis_i, axis_j)  # fmt: skip

    def add_cylindrical(self, body_i, body_j, point=None, axis=None, name=None, *,
                        point_i=None, point_j=None, axis_i=None, axis_j=None):  # fmt: skip
        """Cylindrical joint (3-D): rotation about and sliding along a common axis through a
        point. The point: the global `point`, or `point_i` and `point_j` in the frames of
        body i and body j; the axis: the global `axis`, or `axis_i` and `axis_j`."""
        self._axial(J.Cylindrical, "cylindrical", name, body_i, body_j, point, axis, point_i,
                    point_j, axis_i, axis_j)  # fmt: skip

    def add_universal(self, body_i, body_j, point=None, axis_i=None, axis_j=None, name=None, *,
                      point_i=None, point_j=None, local=False):  # fmt: skip
        """Universal joint (3-D) at a point, the global `point` or `point_i` and `point_j` in
        the frames of body i and body j. The cross axes `axis_i` (on body i) and `axis_j` (on
        body j) must be perpendicular: global by default (checked as built); with
        `local=True`, each in its body's frame (made perpendicular by `build()`)."""
        self._require_3d("universal")
        s_i, s_j = self._joint_points("universal joint", body_i, body_j, point, point_i, point_j)
        if axis_i is None or axis_j is None:
            raise ValueError("A universal joint needs its two cross axes, axis_i= and "
                             "axis_j=.")  # fmt: skip
        ai, aj = self._axis(axis_i, "axis_i"), self._axis(axis_j, "axis_j")
        i, j = self._check_body(body_i), self._check_body(body_j)
        if local:
            ai, aj = self._pose(i)[1] @ ai, self._pose(j)[1] @ aj  # global, as built
        elif is_concrete(ai, aj) and abs(float(ai @ aj)) > 1e-9 * float(
            np.linalg.norm(ai) * np.linalg.norm(aj)
        ):
            raise ValueError("A universal joint's cross axes must be perpendicular.")
        Fi, Fj = _perp_frame(ai), _perp_frame(aj)
        self._add_joint(
            J.Universal, "universal", name, i, j, s_i=s_i, s_j=s_j,
            F_i=self._local_frame(i, Fi), F_j=self._local_frame(j, Fj),
        )  # fmt: skip

    def add_fixed(self, body_i, body_j, point=None, name=None, *, point_i=None, point_j=None):
        """Fixed joint (3-D): no relative motion, a weld at a point — the global `point`, or
        `point_i` and `point_j` in the frames of body i and body j; default body i's centre
        of mass. The relative orientation is locked at the initial one."""
        self._require_3d("fixed")
        i = self._check_body(body_i, "body_i")
        if point is None and point_i is None and point_j is None:
            point = self._pose(i)[0]
        s_i, s_j = self._joint_points("fixed joint", body_i, body_j, point, point_i, point_j)
        Fg = np.eye(3, dtype=self.dtype)
        F_i, F_j = self._local_frame(body_i, Fg), self._local_frame(body_j, Fg)
        self._add_joint(J.Fixed, "fixed", name, body_i, body_j, s_i=s_i, s_j=s_j, F_i=F_i,
                        F_j=F_j)  # fmt: skip

    def add_distance(self, body_i, body_j, point_i, point_j, length=None, name=None, *,
                     local=False):  # fmt: skip
        """Distance constraint between a point of body i and a point of body j: global
        `point_i`, `point_j` by default; with `local=True`, each in its body's frame.
        `length` defaults to their initial distance."""
        i, j = self._check_body(body_i, "body_i"), self._check_body(body_j, "body_j")
        s_i, s_j, pi, pj = self._point_pair(i, j, point_i, point_j, local)
        length = (array_namespace(pi, pj).linalg.norm(pi - pj) if length is None
                  else self._array(length, "length"))  # fmt: skip
        if is_concrete(length) and not float(length) > 0:
            raise ValueError(f"A distance constraint needs length > 0; got {float(length)}.")
        self._add_joint(J.Distance, "distance", name, body_i, body_j, s_i=s_i, s_j=s_j,
                        length=length)  # fmt: skip

    def add_drive(self, body, coordinate, fn: Callable, params=(), relative_to=GROUND,
                  name=None):  # fmt: skip
        """Driving constraint q_body[c] − q_rel[c] − fn(t, params) = 0 on one coordinate c of
        `body`, relative to body `relative_to` (default: the ground).

        **Arguments:**

        - `coordinate`: an index, or a name of `frame.coordinate_names` ('x', 'y', 'z',
          'e0'…'e3' in 3-D; 'x', 'y', 'phi' in the plane).
        - `fn`: `fn(t, params) -> value`, a pure JAX function of the time `t` (a scalar
          array) and the `params` array, returning the coordinate's prescribed value (a
          scalar). A drive depends on time only; the loads' `fn(t, q, qd, params)` may
          depend on the state. Its time derivatives, ḟ in the velocity equation
          C_q q̇ = −C_t and f̈ in the acceleration equation C_q q̈ = Q_d, are taken by
          forward-mode autodiff (`jax.jvp` in t), so `fn` must be twice differentiable in t
          (a kink in ḟ is a jump in q̈ and λ). `build()` moves the initial coordinates onto
          fn(t0, params).
        - `params`: the array passed to `fn` (default empty): a leaf of the model, which
          `jax.grad`, `jax.vmap` and `fit` reach.
        """
        names = self.frame.coordinate_names
        c = coordinate
        if isinstance(coordinate, str) and coordinate in names:
            c = names.index(coordinate)
        if not isinstance(c, int) or not 0 <= c < len(names):
            raise ValueError(f"coordinate must be one of {names} or an index; got {coordinate!r}.")
        params = self._array(params, "params")
        check_fn(fn, "add_drive", "fn(t, params) -> a scalar (the coordinate's prescribed "
                  "value; a drive depends on time only)", (self._spec(()), self._spec(params)),
                  ())  # fmt: skip
        self._add_joint(J.DriveCoordinate, "drive", name, body, relative_to,
                        coordinate=c, fn=fn, params=params)  # fmt: skip

    def add_angle_drive(self, body_i, body_j, axis=None, fn: Callable = None, params=(),
                        name=None, *, axis_i=None, axis_j=None):  # fmt: skip
        """Driving constraint (3-D) on the rotation θ of body j relative to body i about an
        axis: θ(q) = fn(t, params), θ measured from the initial configuration (so fn(t0)
        should be 0). Combine it with a revolute joint on the same axis.

        **Arguments:**

        - `axis`: the global axis; or `axis_i` and `axis_j`, in the frames of body i and
          body j.
        - `fn`: `fn(t, params) -> angle`, a pure JAX function of the time `t` (a scalar
          array) and the `params` array, returning the prescribed angle in radians (a
          scalar). Its time derivatives (the velocity and acceleration equations) are taken
          by forward-mode autodiff in t (`jax.jvp`), so `fn` must be twice differentiable
          in t; it depends on time only.
        - `params`: the array passed to `fn` (default empty), a leaf of the model.
        """
        self._require_3d("angle drive")
        F_i, F_j = self._joint_frames("angle drive", body_i, body_j, axis, axis_i, axis_j)
        params = self._array(params, "params")
        check_fn(fn, "add_angle_drive", "fn(t, params) -> a scalar (the prescribed angle in "
                  "radians; a drive depends on time only)", (self._spec(()), self._spec(params)),
                  ())  # fmt: skip
        self._add_joint(J.DriveAngle, "angle_drive", name, body_i, body_j, F_i=F_i, F_j=F_j,
                        fn=fn, params=params)  # fmt: skip

    # ---- forces ------------------------------------------------------------------------------
    def _add_force(self, cls, kind, name, **params):
        self._forces.append((cls, self._name(kind, name, joint=False), params))

    def add_spring_damper(self, body_i, body_j, point_i, point_j, stiffness, damping=0.0,
                          rest_length=None, name=None, *, local=False):  # fmt: skip
        """Linear spring-damper between a point of body i and a point of body j: global
        `point_i`, `point_j` by default; with `local=True`, each in its body's frame. The
        rest length defaults to their initial distance."""
        i, j = self._check_body(body_i, "body_i"), self._check_body(body_j, "body_j")
        s_i, s_j, pi, pj = self._point_pair(i, j, point_i, point_j, local)
        if is_concrete(pi, pj) and not float(np.linalg.norm(np.asarray(pi - pj))) > 0:
            raise ValueError("A spring-damper needs two distinct points: its line of action "
                             "is undefined at zero length (for a torsion spring use "
                             "add_rotational_spring_damper).")  # fmt: skip
        rest = array_namespace(pi, pj).linalg.norm(pi - pj) if rest_length is None else rest_length
        check_nonnegative(stiffness=stiffness, damping=damping)
        self._add_force(F.SpringDamper, "spring", name, i=i, j=j, s_i=s_i, s_j=s_j,
                        stiffness=stiffness, damping=damping, rest=rest)  # fmt: skip

    def add_rotational_spring_damper(self, body_i, body_j, stiffness, damping=0.0, axis=None,
                                     rest_angle=0.0, name=None, *, axis_i=None,
                                     axis_j=None):  # fmt: skip
        """Rotational spring-damper on the rotation of body j relative to body i, measured
        from the initial configuration + `rest_angle`: in 3-D about the global `axis` or
        about `axis_i`, `axis_j` in the frames of body i and body j; in the plane about its
        normal (no axis)."""
        i, j = self._check_body(body_i, "body_i"), self._check_body(body_j, "body_j")
        check_nonnegative(stiffness=stiffness, damping=damping)
        if self.dim == 3:
            F_i, F_j = self._joint_frames("rotational spring-damper", i, j, axis, axis_i, axis_j)
        else:
            if axis_i is not None or axis_j is not None:
                raise ValueError("A planar rotational spring-damper acts about the normal of "
                                 "the plane: it takes no axis_i/axis_j.")  # fmt: skip
            F_i = F_j = np.eye(3, dtype=self.dtype)
            rest_angle = rest_angle + self._angle(j) - self._angle(i)
        self._add_force(F.RotationalSpringDamper, "rotational_spring", name, i=i, j=j,
                        F_i=F_i, F_j=F_j, stiffness=stiffness, damping=damping,
                        rest=rest_angle)  # fmt: skip

    def add_force(self, body, fn: Callable, point=None, params=(), name=None, *, local=False):
        """Applied force fn(t, q, q̇, params) (global components) at a point of `body`: the
        global `point` (default: the centre of mass); with `local=True`, `point` is in the
        body's frame."""
        b = self._check_body(body)
        if b == GROUND:
            raise ValueError("A force on the ground does nothing; pick a moving body.")
        check_callable(fn, "fn")
        if point is None:
            s = np.zeros(self.dim, self.dtype)
        else:
            s = self._vec(point, "point") if local else self._local_point(b, point)
        self._add_force(F.AppliedForce, "force", name, i=b, s=s, fn=fn,
                        params=self._array(params, "params"))  # fmt: skip

    def add_torque(self, body, fn: Callable, params=(), name=None):
        """Applied torque fn(t, q, q̇, params) (global components; scalar in the plane)."""
        b = self._check_body(body)
        if b == GROUND:
            raise ValueError("A torque on the ground does nothing; pick a moving body.")
        check_callable(fn, "fn")
        self._add_force(F.AppliedTorque, "torque", name, i=b, fn=fn,
                        params=self._array(params, "params"))  # fmt: skip

    # ---- build -------------------------------------------------------------------------------
    def build(self, project: bool = True, redundant: str = "remove"):
        """Assemble the [`Model`][]. With `project=True` (default) the initial state is made
        consistent (positions and velocities projected onto the constraints, `make_consistent`);
        constraints that cannot be met raise `ValueError` naming the conflicting equations.

        `redundant`: what to do with redundant equations (rows of C_q that are combinations of
        the others at the initial configuration, e.g. a planar four-bar built with 3-D
        revolute joints): `"remove"` (default) drops them with a
        `RedundantConstraintsWarning` that names them (`remove_redundant_constraints`);
        `"error"` raises `ValueError` instead."""
        if redundant not in ("remove", "error"):
            raise ValueError(f"redundant must be 'remove' or 'error'; got {redundant!r}.")
        if not self._bodies and not self._meshes:
            raise ValueError("The model has no bodies; add one with add_body, add_box or "
                             "add_beam.")  # fmt: skip
        self._check_force_functions()
        dt = self.dtype
        bodies = None
        if self._bodies:
            masses = [b["mass"] for b in self._bodies]
            inertias = [b["inertia"] for b in self._bodies]
            bodies = RigidBodies(
                mass=array_namespace(masses).stack(masses).astype(dt),
                inertia=array_namespace(inertias).stack(inertias).astype(dt),
                index=Index([self._coord_index(i) for i in range(len(self._bodies))]),
                frame=self.frame,
                names=tuple(b["name"] for b in self._bodies),
            )
        meshes = self._build_meshes()
        joints = tuple(self._group(cls, items, joint=True) for cls, items in _groups(self._joints))
        forces = tuple(self._group(cls, items, joint=False) for cls, items in _groups(self._forces))
        q0 = [b["q"] for b in self._bodies] + [m["e0"].reshape(-1) for m in self._meshes]
        qd0 = [b["qd"] for b in self._bodies] + [np.zeros(m["e0"].size, dt) for m in self._meshes]
        model = Model(
            bodies=bodies, joints=joints, forces=forces, gravity=self.gravity,
            q0=array_namespace(q0).concatenate(q0).astype(dt),
            qd0=array_namespace(qd0).concatenate(qd0).astype(dt),
            frame=self.frame, meshes=meshes,
        )  # fmt: skip
        model = on_device(model)  # the values computed in NumPy (`array_namespace`)
        if any(m.cholesky for m in meshes):
            model = eqx.tree_at(lambda m: (m.q0, m.qd0), model, _stored_initial_state(model))
        if not project:
            return model
        return make_consistent(model, redundant=redundant)

    def _group(self, cls, items, joint):
        names = tuple(name for name, _ in items)
        first = items[0][1]
        kw = dict(frame=self.frame, names=names)
        if "i" in first and cls not in (F.AppliedForce, F.AppliedTorque):
            kw["index_i"] = Index([self._coord_index(p["i"]) for _, p in items])
            kw["index_j"] = Index([self._coord_index(p["j"]) for _, p in items])
        static = {"coordinate", "fn", "node_size"}
        if cls is F.NodeForce:
            (_, p), = items
            idx = self._coord_index(p["node"])[: self.dim]
            return cls(names=names, index=Index(idx), fn=p["fn"], n=self._n_total(),
                       params=p["params"])  # fmt: skip
        if cls in (F.AppliedForce, F.AppliedTorque):
            (_, p), = items
            n = self._n_total()
            kw.update(index=Index(self._coord_index(p["i"])), fn=p["fn"], n=n, params=p["params"])
            if cls is F.AppliedForce:
                kw["s"] = p["s"]
            return cls(**kw)
        for key, value in first.items():
            if key in ("i", "j"):
                continue
            if key in static:
                kw[key] = value
            else:
                values = [p[key] for _, p in items]
                xp = array_namespace(values)
                kw[key] = xp.stack([xp.asarray(v, self.dtype) for v in values])
        return cls(**kw)


# ---- the builder's arithmetic ------------------------------------------------------------------
# A model is built from concrete values (or traced ones, under jax.vmap): in NumPy for concrete
# ones (`array_namespace`), as executed op by op in JAX every operation on a new shape would
# compile a program of its own (dozens for a 3-D pendulum's build).


def _local_axis_frames(A_i, A_j, a_i, a_j):
    """Joint frames (u, v, w) in body axes, w along the body-local axes a_i and a_j.

    A frame about an axis leaves the rotation about it (u, v) to be chosen, and prismatic
    joints (their locked twist), angle drives and rotational springs (their zero angle)
    depend on it. It is referred to the initial configuration, as in the global form: body
    j's frame is `_perp_frame` of its axis as built, A_j a_j, and body i's is that frame
    turned by the smallest rotation taking A_j a_j to A_i a_i. Axes that agree as built
    give the global form's frames, and a zero relative rotation there."""
    xp = array_namespace(A_i, A_j, a_i, a_j)
    g_i, g_j = A_i @ a_i, A_j @ a_j
    g_i, g_j = g_i / xp.linalg.norm(g_i), g_j / xp.linalg.norm(g_j)
    F_j = _perp_frame(g_j)
    u = F_j[:, 0]
    c = g_j @ g_i
    # Rodrigues' rotation from g_j to g_i; for (nearly) opposite axes, whose smallest
    # rotation is a half turn about any normal, the half turn about u.
    turn = c > -1 + 1e-6
    x, y, z = xp.cross(g_j, g_i)
    o = xp.zeros_like(x)
    K = xp.stack([xp.stack([o, -z, y]), xp.stack([z, o, -x]), xp.stack([-y, x, o])])
    eye = xp.eye(3, dtype=g_i.dtype)
    R = xp.where(turn, eye + K + K @ K / xp.where(turn, 1 + c, 1.0),
                  2 * xp.outer(u, u) - eye)  # fmt: skip
    u_i = R @ u
    u_i = u_i - (u_i @ g_i) * g_i  # normal to g_i to round-off (and for the half turn)
    u_i = u_i / xp.linalg.norm(u_i)
    F_i = xp.stack([u_i, xp.cross(g_i, u_i), g_i], axis=1)
    return A_i.T @ F_i, A_j.T @ F_j


def _planar_local_slide(a_i, a_j, rel):
    """A planar prismatic joint's n_j (the normal of body j's axis, body axes) and θ₀ from
    body-local axes: the axes are parallel (as lines) where φ_i − φ_j = α_j − α_i mod π, α
    the axes' angles in their bodies; θ₀ is the solution nearest the initial φ_i − φ_j
    (`rel`), which it equals when the axes agree as built."""
    xp = array_namespace(a_i, a_j, rel)
    n_j = xp.stack([-a_j[1], a_j[0]]) / xp.linalg.norm(a_j)
    delta = xp.arctan2(a_j[1], a_j[0]) - xp.arctan2(a_i[1], a_i[0])
    return n_j, delta + xp.pi * xp.round((rel - delta) / xp.pi)


def _spatial_body_coordinates(position, rotation, omega):
    """q = (r, p) and ṗ = ½Eᵀω = ½(−e·ω, e0 ω − e × ω) of a 3-D body (ω = 2Eṗ and
    EEᵀ = I, `frames.euler_E`)."""
    xp = array_namespace(position, rotation, omega)
    p = euler_from_rotation(rotation)
    e0, e = p[0], p[1:]
    pd = 0.5 * xp.concatenate([-xp.sum(e * omega)[None], e0 * omega - xp.cross(e, omega)])
    return xp.concatenate([position, p]), pd


def _box_mass_properties(size, density, thickness):
    """m = ρabc, J = m/12 diag(b² + c², a² + c², a² + b²); planar: m = ρab·thickness,
    J = m(a² + b²)/12 (`thickness` 1: ρ per unit thickness)."""
    xp = array_namespace(size, density, thickness)
    if size.shape[0] == 3:
        a, b, c = size[0], size[1], size[2]
        mass = density * a * b * c
        return mass, mass / 12 * xp.diag(xp.stack([b**2 + c**2, a**2 + c**2, a**2 + b**2]))
    a, b = size[0], size[1]
    mass = density * a * b * thickness
    return mass, mass / 12 * (a**2 + b**2)


@eqx.filter_jit
def _stored_initial_state(model):
    """q0 and q̇0 mapped to the stored coordinates (Cholesky coordinates where used): one
    compiled program, where op by op the mass matrix's band Cholesky factor costs dozens of
    compilations of single operations."""
    return model.from_physical(model.q0), model.from_physical(model.qd0)


def _groups(items):
    """Group joint/force specs by class (and node size, for node joints), in first-appearance
    order. Elements that carry a user function (drives, applied loads) form groups of one."""
    out: list[tuple[type, list]] = []
    for cls, name, params in items:
        if "fn" in params:
            out.append((cls, [(name, params)]))
            continue
        for c, group in out:
            first = group[0][1]
            if c is cls and "fn" not in first and first.get("node_size") == params.get(
                "node_size"
            ):
                group.append((name, params))
                break
        else:
            out.append((cls, [(name, params)]))
    return out
