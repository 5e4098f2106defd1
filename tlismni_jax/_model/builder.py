"""`ModelBuilder`: write a mechanism in a few lines.

    b = ModelBuilder(dim=3, gravity=(0, 0, -9.81))
    bar = b.add_box("bar", size=(0.4, 0.02, 0.02), density=7800, position=(0.2, 0, 0))
    b.add_spherical(b.ground, bar, point=(0, 0, 0))
    model = b.build()          # q0, q̇0 projected onto the constraints

Joint and force geometry is given in *global* coordinates at the initial configuration (a
point, an axis) and converted to body-fixed data here. Numbers may be JAX arrays (so a whole
scene can be built inside `jax.vmap` or `jax.grad`); checks on values run when they are
concrete. Topology is checked always.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._misc import Index, default_float, is_concrete
from . import forces as F
from . import joints as J
from .ancf import ELEMENTS, ANCFMesh
from .bodies import RigidBodies
from .frames import FRAMES, euler_E, euler_from_rotation
from .model import Model

GROUND = -1

#: Default strategy against Poisson locking of the fully parameterized elements.
DEFAULT_POISSON_REMEDY = "centerline"


class BodyHandle(int):
    """What `add_body` and `add_box` return: the body's index (an int, usable wherever one
    is), which also remembers the body's name and the builder that made it, so that a
    handle passed to another builder is refused instead of naming that builder's body of the
    same index."""

    def __new__(cls, index: int, name: str, owner: object):
        handle = super().__new__(cls, index)
        handle.name, handle._owner = name, owner
        return handle

    def __reduce__(self):
        return BodyHandle, (int(self), self.name, self._owner)

    def __repr__(self):
        return f"BodyHandle({int(self)}, {self.name!r})"

    __str__ = int.__repr__  # str() and f-strings give the index, as for a plain int


class MeshHandle(NamedTuple):
    """What `add_beam` returns: refers to a flexible mesh in node joints and loads."""

    index: int
    name: str
    n_nodes: int


def _perp_frame(axis):
    """An orthonormal frame (u, v, w) with w along `axis` (columns)."""
    w = axis / jnp.linalg.norm(axis)
    helper = jnp.where(jnp.abs(w[0]) < 0.9, jnp.array([1.0, 0, 0]), jnp.array([0, 1.0, 0]))
    u = jnp.cross(helper, w)
    u = u / jnp.linalg.norm(u)
    v = jnp.cross(w, u)
    return jnp.stack([u, v, w], axis=1)


class ModelBuilder:
    """Collects bodies, joints and forces; `build()` returns a [`Model`][] with a consistent
    initial state.

    **Arguments:**

    - `dim`: 3 for spatial scenes (Euler-parameter bodies), 2 for planar scenes (x, y, φ).
    - `gravity`: the gravity vector (length `dim`).
    - `dtype`: floating dtype of the model (default float64 when x64 is enabled).
    """

    ground = GROUND

    def __init__(self, dim: int = 3, gravity=None, dtype=None):
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 (planar) or 3 (spatial); got {dim!r}.")
        self.dim = dim
        self.frame = FRAMES[dim]
        self.dtype = dtype or default_float()
        if gravity is None:
            gravity = (0.0, 0.0, -9.81) if dim == 3 else (0.0, -9.81)
        self.gravity = self._vec(gravity, "gravity")
        self._bodies: list[dict] = []
        self._meshes: list[dict] = []
        self._joints: list[tuple[type, str, dict]] = []
        self._forces: list[tuple[type, str, dict]] = []
        self._token = object()  # the owner of this builder's body handles

    # ---- helpers -----------------------------------------------------------------------------
    def _array(self, x, what, finite=True):
        """`x` as an array of the model's dtype: numbers only (a string such as "0.4" is
        refused, not parsed), and (`finite`) finite when concrete."""
        numeric = lambda d: jnp.issubdtype(d, jnp.integer) or jnp.issubdtype(d, jnp.floating)  # noqa: E731
        parts = list(x) if isinstance(x, (list, tuple)) else [x]
        if isinstance(x, (jax.Array, jax.core.Tracer)):
            ok = numeric(x.dtype)
        elif any(isinstance(p, (jax.Array, jax.core.Tracer)) for p in parts):
            # a sequence holding traced values (a scene built under jax.vmap): each entry a
            # number or a numeric array
            ok = all(numeric(p.dtype) if isinstance(p, (jax.Array, jax.core.Tracer)) else
                     isinstance(p, (int, float, np.number)) and not isinstance(p, bool)
                     for p in parts)  # fmt: skip
        else:
            try:
                a = np.asarray(x)
            except (TypeError, ValueError) as e:  # ragged nested lists
                raise ValueError(f"{what} must be a number or an array of numbers; got {x!r} "
                                 f"({e}).") from None  # fmt: skip
            ok = a.dtype.kind in "iuf"
        if not ok:
            raise ValueError(f"{what} must be a number or an array of numbers (not a string, "
                             f"a bool or None); got {x!r}.")  # fmt: skip
        x = jnp.asarray(x, dtype=self.dtype)
        if finite and is_concrete(x) and not np.all(np.isfinite(np.asarray(x))):
            raise ValueError(f"{what} must be finite; got {np.asarray(x)}.")
        return x

    def _vec(self, x, what, n=None):
        x = self._array(x, what)
        n = self.dim if n is None else n
        if x.shape != (n,):
            raise ValueError(f"{what} must have shape ({n},) (a {n}-vector in a {self.dim}-D "
                             f"builder); got {x.shape}.")  # fmt: skip
        return x

    def _axis(self, x, what="axis"):
        """A direction: a nonzero vector (its length is irrelevant)."""
        x = self._vec(x, what)
        if is_concrete(x) and not float(np.linalg.norm(np.asarray(x))) > 0:
            raise ValueError(f"{what} must be a nonzero vector (it gives a direction, e.g. "
                             f"{what}=(0, 0, 1)[:dim]); got {np.asarray(x).tolist()}.")  # fmt: skip
        return x

    def _check_body(self, body, what="body") -> int:
        if isinstance(body, MeshHandle):
            raise ValueError(f"{what} is the mesh handle of {body.name!r}, not a rigid body: "
                             "join a mesh node with add_node_spherical, add_node_rigid or "
                             "add_node_clamp.")  # fmt: skip
        if not isinstance(body, (int, np.integer)) or isinstance(body, bool):
            raise ValueError(f"{what} must be a body handle returned by add_body (an int), or "
                             f"builder.ground; got {body!r}.")  # fmt: skip
        if isinstance(body, BodyHandle) and body._owner is not self._token:
            raise ValueError(f"{what}: body {body.name!r} belongs to another ModelBuilder; use "
                             "the handle this builder's add_body/add_box returned (body handles "
                             "are per builder).")  # fmt: skip
        if body != GROUND and not (0 <= body < len(self._bodies)):
            raise ValueError(
                f"{what}={body} refers to a body that is not in the model (it has "
                f"{len(self._bodies)} bodies; use builder.ground for the ground)."
            )
        return int(body)

    def _pose(self, body):
        body = self._check_body(body)
        if body == GROUND:  # NumPy constants: nothing to compile
            return np.zeros(self.dim, self.dtype), np.eye(self.dim, dtype=self.dtype)
        b = self._bodies[body]
        return b["position"], b["rotation"]

    def _local_point(self, body, point):
        R, A = self._pose(body)
        return _point_to_body(A, R, self._vec(point, "point"))

    def _local_frame(self, body, Fglobal):
        return _to_body(self._pose(body)[1], Fglobal)

    def _name(self, kind, name, joint=True):
        """The element's name (default: its kind and a serial number); a name already taken
        by another joint (or force) is refused: constraint and force names label results."""
        if name is not None and not isinstance(name, str):
            raise ValueError(f"name must be a string; got {name!r}.")
        if name:
            items = self._joints if joint else self._forces
            if any(other == name for _, other, _ in items):
                raise ValueError(f"A {'joint' if joint else 'force'} named {name!r} already "
                                 "exists; give each one its own name.")  # fmt: skip
        return name or f"{kind}{len(self._joints) + len(self._forces)}"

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
        if not isinstance(name, str) or not name:
            raise ValueError(f"A body's name must be a non-empty string; got {name!r}.")
        if any(b["name"] == name for b in self._bodies) or any(
            m["name"] == name for m in self._meshes
        ):
            raise ValueError(f"A body or mesh named {name!r} already exists; give each body "
                             "its own name.")  # fmt: skip
        d = self.dim
        mass = self._array(mass, f"body {name!r}: mass", finite=False)
        if mass.shape != ():
            raise ValueError(f"body {name!r}: mass must be a scalar; got shape {mass.shape}.")
        inertia = self._array(inertia, f"body {name!r}: inertia", finite=False)
        if d == 3 and inertia.shape != (3, 3):
            raise ValueError(f"inertia of a 3-D body must be 3×3; got shape {inertia.shape}.")
        if d == 2 and inertia.shape != ():
            raise ValueError(f"inertia of a planar body is a scalar; got shape {inertia.shape}.")
        if is_concrete(mass, inertia):
            _check_mass_properties(name, np.asarray(mass), np.asarray(inertia))
        position = self._vec(position, "position")
        if d == 3:
            rot = jnp.eye(3, dtype=self.dtype) if orientation is None else orientation
            rot = jnp.asarray(rot, self.dtype)
            if rot.shape != (3, 3):
                raise ValueError("orientation of a 3-D body is a 3×3 rotation matrix.")
            omega = self._vec(angular_velocity if angular_velocity is not None else [0, 0, 0],
                              "angular_velocity")  # fmt: skip
            q, pd = _spatial_body_coordinates(position, rot, omega)
        else:
            phi = jnp.asarray(0.0 if orientation is None else orientation, self.dtype)
            c, s = jnp.cos(phi), jnp.sin(phi)
            rot = jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])
            omega = jnp.asarray(0.0 if angular_velocity is None else angular_velocity, self.dtype)
            pd = omega[None]
            q = jnp.concatenate([position, phi[None]])
        v = self._vec(velocity if velocity is not None else [0.0] * d, "velocity")
        qd = jnp.concatenate([v, pd])
        self._bodies.append(dict(name=name, mass=mass, inertia=inertia, position=position,
                                 rotation=rot, q=q, qd=qd))  # fmt: skip
        return BodyHandle(len(self._bodies) - 1, name, self._token)

    def add_box(self, name: str, *, size, density, position, orientation=None, **kw) -> int:
        """A homogeneous box of edge lengths `size` (body axes) and `density`: mass and
        inertia follow (m = ρabc, J = m/12 diag(b²+c², a²+c², a²+b²); planar: a, b)."""
        size = self._array(size, f"box {name!r}: size", finite=False)
        if size.shape != (self.dim,):
            raise ValueError(f"size must have shape ({self.dim},); got {size.shape}.")
        density = self._array(density, f"box {name!r}: density", finite=False)
        if is_concrete(size, density):
            if np.any(np.asarray(size) <= 0) or not np.all(np.isfinite(np.asarray(size))):
                raise ValueError(f"box {name!r}: size must be positive and finite; got {size}.")
            if not (np.all(np.isfinite(density)) and np.all(np.asarray(density) > 0)):
                raise ValueError(f"box {name!r}: density must be positive; got {density}.")
        if density.shape != ():
            raise ValueError(f"box {name!r}: density must be a scalar; got shape "
                             f"{density.shape}.")  # fmt: skip
        mass, inertia = _box_mass_properties(size, density)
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

    def add_spherical(self, body_i, body_j, point, name=None):
        """Spherical joint (3-D): the bodies share the global `point`."""
        if self.dim != 3:
            raise ValueError("add_spherical is 3-D; use add_revolute in a planar scene.")
        s_i, s_j = self._local_point(body_i, point), self._local_point(body_j, point)
        self._add_joint(J.Spherical, "spherical", name, body_i, body_j, s_i=s_i, s_j=s_j)

    def add_revolute(self, body_i, body_j, point, axis=None, name=None):
        """Revolute joint at global `point`: about `axis` in 3-D; a pin joint in the plane."""
        if self.dim == 2:
            s_i, s_j = self._local_point(body_i, point), self._local_point(body_j, point)
            self._add_joint(J.Spherical, "revolute", name, body_i, body_j, s_i=s_i, s_j=s_j)
            return
        self._framed(J.Revolute, "revolute", name, body_i, body_j, point, axis)

    def _require_3d(self, kind):
        if self.dim != 3:
            raise ValueError(f"A {kind} joint is not defined for dim={self.dim} (3-D only).")

    def _framed(self, cls, kind, name, body_i, body_j, point, axis, frame=None):
        self._require_3d(kind)
        if axis is None and frame is None:
            raise ValueError(f"A 3-D {kind} joint needs an axis.")
        Fg = _perp_frame(self._axis(axis)) if frame is None else frame
        self._add_joint(
            cls, kind, name, body_i, body_j,
            s_i=self._local_point(body_i, point), s_j=self._local_point(body_j, point),
            F_i=self._local_frame(body_i, Fg), F_j=self._local_frame(body_j, Fg),
        )  # fmt: skip

    def add_prismatic(self, body_i, body_j, point, axis, name=None):
        """Prismatic (translational) joint sliding along global `axis` through `point`."""
        if self.dim == 2:
            s_i, s_j = self._local_point(body_i, point), self._local_point(body_j, point)
            a = self._axis(axis)
            normal = jnp.stack([-a[1], a[0]]) / jnp.linalg.norm(a)
            n_j = self._pose(body_j)[1].T @ normal
            theta0 = self._angle(body_i) - self._angle(body_j)
            self._add_joint(J.PlanarPrismatic, "prismatic", name, body_i, body_j,
                            s_i=s_i, s_j=s_j, n_j=n_j, theta0=theta0)  # fmt: skip
            return
        self._framed(J.Prismatic, "prismatic", name, body_i, body_j, point, axis)

    def add_cylindrical(self, body_i, body_j, point, axis, name=None):
        """Cylindrical joint (3-D): rotation about and sliding along `axis`."""
        self._framed(J.Cylindrical, "cylindrical", name, body_i, body_j, point, axis)

    def add_universal(self, body_i, body_j, point, axis_i, axis_j, name=None):
        """Universal joint (3-D) at `point`; the cross axes `axis_i` (on body i) and `axis_j`
        (on body j) must be perpendicular."""
        self._require_3d("universal")
        ai, aj = self._axis(axis_i, "axis_i"), self._axis(axis_j, "axis_j")
        if is_concrete(ai, aj) and abs(float(ai @ aj)) > 1e-9 * float(
            jnp.linalg.norm(ai) * jnp.linalg.norm(aj)
        ):
            raise ValueError("A universal joint's cross axes must be perpendicular.")
        i, j = self._check_body(body_i), self._check_body(body_j)
        Fi, Fj = _perp_frame(ai), _perp_frame(aj)
        self._add_joint(
            J.Universal, "universal", name, i, j,
            s_i=self._local_point(i, point), s_j=self._local_point(j, point),
            F_i=self._local_frame(i, Fi), F_j=self._local_frame(j, Fj),
        )  # fmt: skip

    def add_fixed(self, body_i, body_j, point=None, name=None):
        """Fixed joint (3-D): no relative motion (a weld at `point`, default body i's CG)."""
        self._require_3d("fixed")
        i = self._check_body(body_i)
        point = self._pose(i)[0] if point is None else point
        self._framed(J.Fixed, "fixed", name, body_i, body_j, point, None,
                     frame=jnp.eye(3, dtype=self.dtype))  # fmt: skip

    def add_distance(self, body_i, body_j, point_i, point_j, length=None, name=None):
        """Distance constraint between two global points (default length: their distance)."""
        pi, pj = self._vec(point_i, "point_i"), self._vec(point_j, "point_j")
        length = jnp.linalg.norm(pi - pj) if length is None else self._array(length, "length")
        if is_concrete(length) and not float(length) > 0:
            raise ValueError(f"A distance constraint needs length > 0; got {float(length)}.")
        self._add_joint(J.Distance, "distance", name, body_i, body_j,
                        s_i=self._local_point(body_i, pi), s_j=self._local_point(body_j, pj),
                        length=length)  # fmt: skip

    def add_drive(self, body, coordinate, fn: Callable, params=(), relative_to=GROUND,
                  name=None):  # fmt: skip
        """Driving constraint q_body[c] − q_rel[c] = fn(t, params) on one coordinate, named by
        index or by name ('x', 'y', 'z', 'phi', ...); `fn` is a pure JAX function of t."""
        names = self.frame.coordinate_names
        c = coordinate
        if isinstance(coordinate, str) and coordinate in names:
            c = names.index(coordinate)
        if not isinstance(c, int) or not 0 <= c < len(names):
            raise ValueError(f"coordinate must be one of {names} or an index; got {coordinate!r}.")
        params = self._array(params, "params")
        _check_fn(fn, "add_drive", "fn(t, params) -> a scalar (the coordinate's prescribed "
                  "value; a drive depends on time only)", (self._spec(()), self._spec(params)),
                  ())  # fmt: skip
        self._add_joint(J.DriveCoordinate, "drive", name, body, relative_to,
                        coordinate=c, fn=fn, params=params)  # fmt: skip

    def add_angle_drive(self, body_i, body_j, axis, fn: Callable, params=(), name=None):
        """Driving constraint (3-D) on the rotation of body j relative to body i about the
        global `axis`: θ(q) = fn(t, params)."""
        self._require_3d("angle drive")
        Fg = _perp_frame(self._axis(axis))
        params = self._array(params, "params")
        _check_fn(fn, "add_angle_drive", "fn(t, params) -> a scalar (the prescribed angle in "
                  "radians; a drive depends on time only)", (self._spec(()), self._spec(params)),
                  ())  # fmt: skip
        self._add_joint(J.DriveAngle, "angle_drive", name, body_i, body_j,
                        F_i=self._local_frame(body_i, Fg), F_j=self._local_frame(body_j, Fg),
                        fn=fn, params=params)  # fmt: skip

    def _spec(self, like):
        """A stand-in for an argument of a user function, for `jax.eval_shape`: of shape
        `like` (a tuple), or of `like`'s shape (an array)."""
        shape = like if isinstance(like, tuple) else tuple(jnp.shape(like))
        return jax.ShapeDtypeStruct(shape, self.dtype)

    def _angle(self, body):
        body = self._check_body(body)
        return jnp.zeros((), self.dtype) if body == GROUND else self._bodies[body]["q"][2]

    # ---- forces ------------------------------------------------------------------------------
    def _add_force(self, cls, kind, name, **params):
        self._forces.append((cls, self._name(kind, name, joint=False), params))

    def add_spring_damper(self, body_i, body_j, point_i, point_j, stiffness, damping=0.0,
                          rest_length=None, name=None):  # fmt: skip
        """Linear spring-damper between two global points (rest length default: their
        initial distance)."""
        i, j = self._check_body(body_i, "body_i"), self._check_body(body_j, "body_j")
        pi, pj = self._vec(point_i, "point_i"), self._vec(point_j, "point_j")
        if is_concrete(pi, pj) and not float(np.linalg.norm(np.asarray(pi - pj))) > 0:
            raise ValueError("A spring-damper needs two distinct points: its line of action "
                             "is undefined at zero length (for a torsion spring use "
                             "add_rotational_spring_damper).")  # fmt: skip
        rest = jnp.linalg.norm(pi - pj) if rest_length is None else rest_length
        _check_nonnegative(stiffness=stiffness, damping=damping)
        self._add_force(F.SpringDamper, "spring", name, i=i, j=j,
                        s_i=self._local_point(i, pi), s_j=self._local_point(j, pj),
                        stiffness=stiffness, damping=damping, rest=rest)  # fmt: skip

    def add_rotational_spring_damper(self, body_i, body_j, stiffness, damping=0.0, axis=None,
                                     rest_angle=0.0, name=None):  # fmt: skip
        """Rotational spring-damper on the rotation of body j relative to body i (about the
        global `axis` in 3-D, measured from the initial configuration + `rest_angle`)."""
        i, j = self._check_body(body_i, "body_i"), self._check_body(body_j, "body_j")
        _check_nonnegative(stiffness=stiffness, damping=damping)
        if self.dim == 3:
            if axis is None:
                raise ValueError("A 3-D rotational spring-damper needs an axis.")
            Fg = _perp_frame(self._axis(axis))
        else:
            Fg = jnp.eye(3, dtype=self.dtype)
            rest_angle = rest_angle + self._angle(j) - self._angle(i)
        self._add_force(F.RotationalSpringDamper, "rotational_spring", name, i=i, j=j,
                        F_i=self._local_frame(i, Fg) if self.dim == 3 else Fg,
                        F_j=self._local_frame(j, Fg) if self.dim == 3 else Fg,
                        stiffness=stiffness, damping=damping, rest=rest_angle)  # fmt: skip

    def add_force(self, body, fn: Callable, point=None, params=(), name=None):
        """Applied force fn(t, q, q̇, params) (global components) at the global `point`
        (default: the centre of mass) of `body`."""
        b = self._check_body(body)
        if b == GROUND:
            raise ValueError("A force on the ground does nothing; pick a moving body.")
        _check_callable(fn, "fn")
        point = self._pose(b)[0] if point is None else point
        self._add_force(F.AppliedForce, "force", name, i=b, s=self._local_point(b, point), fn=fn,
                        params=self._array(params, "params"))  # fmt: skip

    def add_torque(self, body, fn: Callable, params=(), name=None):
        """Applied torque fn(t, q, q̇, params) (global components; scalar in the plane)."""
        b = self._check_body(body)
        if b == GROUND:
            raise ValueError("A torque on the ground does nothing; pick a moving body.")
        _check_callable(fn, "fn")
        self._add_force(F.AppliedTorque, "torque", name, i=b, fn=fn,
                        params=self._array(params, "params"))  # fmt: skip

    # ---- flexible bodies (ANCF) ---------------------------------------------------------------
    def add_beam(self, name: str, *, n_elements: int, length, width, height, density, young,
                 poisson=0.3, element: str | None = None, start=None, direction=None,
                 section_axis=None, damping=None, quadrature=None, poisson_remedy=None,
                 cholesky: bool = False) -> MeshHandle:  # fmt: skip
        """Add a straight flexible beam of `n_elements` equal ANCF elements sharing nodes.

        **Arguments:**

        - `length`, `width`, `height`: beam length and section sizes along the local y and z
          axes (planar elements: `width` in the plane, `height` the thickness).
        - `density`, `young`, `poisson`: ρ, E and ν of the Saint Venant–Kirchhoff material.
        - `element`: `"beam"` (3-D fully parameterized, default in 3-D), `"cable"` (3-D
          gradient deficient; square sections only), `"planar_beam"` (default in 2-D) or
          `"planar_cable"`.
        - `start`, `direction`: position of node 0 and the axis direction (default: origin,
          +x). `section_axis`: the local y axis in 3-D (default: perpendicular to the axis,
          in the horizontal plane z × x when possible).
        - `damping`: Kelvin–Voigt time constant c in seconds (default None: no damping).
        - `quadrature`: Gauss points (along, across y[, across z]) for the elastic energy;
          default the element's (exact for Saint Venant–Kirchhoff on straight elements).
        - `poisson_remedy`: `"centerline"` (default) or `"full"` (plain continuum mechanics,
          which locks for ν ≠ 0); see `tlismni_jax._model.ancf`.
        - `cholesky`: store the mesh in Cholesky coordinates (identity mass matrix).

        **Returns:** a `MeshHandle` for `add_node_*`.
        """
        if any(m["name"] == name for m in self._meshes) or any(
            b["name"] == name for b in self._bodies
        ):
            raise ValueError(f"A body or mesh named {name!r} already exists.")
        element = element or ("beam" if self.dim == 3 else "planar_beam")
        if element not in ELEMENTS:
            raise ValueError(f"element must be one of {sorted(ELEMENTS)}; got {element!r}.")
        kind = ELEMENTS[element]
        if kind.dim != self.dim:
            same = [k for k, v in ELEMENTS.items() if v.dim == self.dim]
            raise ValueError(f"The {element!r} element is {kind.dim}-D but the builder is "
                             f"{self.dim}-D; use one of {same}.")  # fmt: skip
        if isinstance(n_elements, bool) or not isinstance(n_elements, (int, np.integer)) \
                or n_elements < 1:  # fmt: skip
            raise ValueError(f"n_elements must be an integer >= 1; got {n_elements!r}.")
        vals = {k: jnp.asarray(v, self.dtype) for k, v in dict(
            length=length, width=width, height=height, density=density, young=young,
            poisson=poisson).items()}  # fmt: skip
        for k, v in vals.items():
            if v.shape != ():
                raise ValueError(f"beam {name!r}: {k} must be a scalar; got shape {v.shape}.")
        if is_concrete(*vals.values()):
            c = {k: float(v) for k, v in vals.items()}
            for k in ("length", "width", "height", "density", "young"):
                if not (np.isfinite(c[k]) and c[k] > 0):
                    label = {"young": "Young's modulus E"}.get(k, k)
                    raise ValueError(f"beam {name!r}: {label} must be positive and finite; "
                                     f"got {c[k]}.")  # fmt: skip
            if not -1.0 < c["poisson"] < 0.5:
                raise ValueError(f"beam {name!r}: Poisson's ratio must be in (-1, 0.5); got "
                                 f"{c['poisson']}.")  # fmt: skip
            if element == "cable" and not np.isclose(c["width"], c["height"], rtol=1e-12):
                raise ValueError(f"beam {name!r}: the 3-D cable element has no section "
                                 "orientation, so it needs a square section (width == height);"
                                 " use element='beam' for other sections.")  # fmt: skip
        if damping is not None:
            _check_nonnegative(damping=damping)
            damping = jnp.asarray(damping, self.dtype)
        if quadrature is None:
            quadrature = kind.default_quadrature
        quadrature = tuple(int(n) for n in quadrature)
        if len(quadrature) != kind.n_local or min(quadrature) < 1:
            raise ValueError(f"quadrature for the {element!r} element is {kind.n_local} "
                             "point counts >= 1 (along the axis, then across); got "
                             f"{quadrature}.")  # fmt: skip
        poisson_remedy = DEFAULT_POISSON_REMEDY if poisson_remedy is None else poisson_remedy
        if poisson_remedy not in ("full", "centerline"):
            raise ValueError(f"poisson_remedy must be 'full' or 'centerline'; got "
                             f"{poisson_remedy!r}.")  # fmt: skip
        frame = self._beam_frame(direction, section_axis)  # columns: local x, y[, z]
        start = self._vec(start if start is not None else [0.0] * self.dim, "start")
        n_nodes = int(n_elements) + 1
        e0 = _straight_beam_nodes(start, frame, vals["length"], n_nodes, kind.slots)
        self._meshes.append(dict(
            name=name, kind=kind, e0=e0, n_elements=int(n_elements), damping=damping,
            quadrature=quadrature, poisson_remedy=poisson_remedy, cholesky=bool(cholesky),
            **{k: v for k, v in vals.items() if k != "length"},
        ))  # fmt: skip
        return MeshHandle(len(self._meshes) - 1, name, n_nodes)

    def _beam_frame(self, direction, section_axis):
        if self.dim == 2:
            x = self._axis(direction if direction is not None else [1.0, 0.0], "direction")
            return _planar_beam_frame(x)
        x = self._axis(direction if direction is not None else [1.0, 0.0, 0.0], "direction")
        y = None if section_axis is None else self._axis(section_axis, "section_axis")
        if y is not None and is_concrete(x, y):
            a, b = np.asarray(x), np.asarray(y)
            if np.linalg.norm(np.cross(a, b)) <= 1e-9 * np.linalg.norm(a) * np.linalg.norm(b):
                raise ValueError(f"section_axis {b.tolist()} is parallel to the beam's "
                                 f"direction {a.tolist()}; give one across the beam.")  # fmt: skip
        return _spatial_beam_frame(x, y)

    def _check_node(self, mesh, node) -> tuple[int, int]:
        if not isinstance(mesh, MeshHandle) or not 0 <= mesh.index < len(self._meshes) \
                or self._meshes[mesh.index]["name"] != mesh.name:  # fmt: skip
            raise ValueError("mesh must be a handle returned by this builder's add_beam.")
        n = mesh.n_nodes
        if isinstance(node, bool) or not isinstance(node, (int, np.integer)) \
                or not -n <= node < n:  # fmt: skip
            raise ValueError(f"node {node!r} does not exist: mesh {mesh.name!r} has nodes "
                             f"0..{n - 1} (negative indices count from the end).")  # fmt: skip
        return mesh.index, int(node) % n

    def _node_q0(self, mesh, node):
        m = self._meshes[mesh]
        return m["e0"][node]  # (slots, d)

    def add_node_spherical(self, mesh, node, body=GROUND, point=None, name=None):
        """Hold an ANCF node's position at a point of `body` (default: the ground): a
        spherical joint in 3-D, a pin in the plane. `point` (global) defaults to the node's
        initial position."""
        k, node = self._check_node(mesh, node)
        b = self._check_body(body)
        point = self._node_q0(k, node)[0] if point is None else point
        self._joints.append((J.NodeSpherical, self._name("node_spherical", name),
                             dict(i=("node", k, node), j=b,
                                  s_j=self._local_point(b, point))))  # fmt: skip

    def add_node_rigid(self, mesh, node, body=GROUND, name=None):
        """Connect an ANCF node rigidly to `body` (its position and gradients follow the
        body); with the default `body=ground` this clamps the node."""
        k, node = self._check_node(mesh, node)
        b = self._check_body(body)
        e = self._node_q0(k, node)
        A = self._pose(b)[1]
        kind = self._meshes[k]["kind"]
        self._joints.append((J.NodeRigid, self._name("node_rigid", name), dict(
            i=("node", k, node), j=b, node_size=kind.node_size,
            s_j=self._local_point(b, e[0]), G_j=e[1:] @ A,
        )))  # fmt: skip

    def add_node_clamp(self, mesh, node, name=None):
        """Clamp an ANCF node: position and gradients fixed at their initial values."""
        self.add_node_rigid(mesh, node, GROUND, name=name or self._name("clamp", None))

    def add_node_force(self, mesh, node, fn: Callable, params=(), name=None):
        """Applied force fn(t, q, q̇, params) (global components) on an ANCF node's
        position; q and q̇ are the physical coordinates."""
        k, node = self._check_node(mesh, node)
        _check_callable(fn, "fn")
        self._add_force(F.NodeForce, "node_force", name, node=("node", k, node), fn=fn,
                        params=self._array(params, "params"))  # fmt: skip

    # ---- build -------------------------------------------------------------------------------
    def _mesh_offsets(self):
        off = len(self._bodies) * self.frame.n_coordinates
        out = []
        for m in self._meshes:
            out.append(off)
            off += m["e0"].size
        return out, off

    def _n_total(self):
        return self._mesh_offsets()[1]

    def _coord_index(self, ref):
        """Indices in the extended q of a rigid body, the ground, or a mesh node
        (`("node", mesh, node)`; `slots` restricts to the node's first vectors)."""
        if isinstance(ref, tuple):
            _, k, node = ref
            m = self._meshes[k]
            size = m["kind"].node_size
            start = self._mesh_offsets()[0][k] + node * size
            return np.arange(start, start + size)
        nc = self.frame.n_coordinates
        start = self._n_total() if ref == GROUND else ref * nc
        return np.arange(start, start + nc)

    def _build_meshes(self):
        offsets, _ = self._mesh_offsets()
        out = []
        for m, off in zip(self._meshes, offsets, strict=True):
            kind, n_el = m["kind"], m["n_elements"]
            n_nodes = n_el + 1
            out.append(ANCFMesh(
                e0=m["e0"].astype(self.dtype), width=m["width"], height=m["height"],
                density=m["density"], young=m["young"], poisson=m["poisson"],
                damping=m["damping"], element=kind, name=m["name"],
                connectivity=Index(np.stack([np.arange(n_el), np.arange(1, n_el + 1)], 1)),
                index=Index(off + np.arange(n_nodes * kind.node_size).reshape(n_nodes, -1)),
                quadrature=m["quadrature"], poisson_remedy=m["poisson_remedy"],
                cholesky=m["cholesky"],
            ))  # fmt: skip
        return tuple(out)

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
            bodies = RigidBodies(
                mass=jnp.stack([b["mass"] for b in self._bodies]).astype(dt),
                inertia=jnp.stack([b["inertia"] for b in self._bodies]).astype(dt),
                index=Index([self._coord_index(i) for i in range(len(self._bodies))]),
                frame=self.frame,
                names=tuple(b["name"] for b in self._bodies),
            )
        meshes = self._build_meshes()
        joints = tuple(self._group(cls, items, joint=True) for cls, items in _groups(self._joints))
        forces = tuple(self._group(cls, items, joint=False) for cls, items in _groups(self._forces))
        q0 = [b["q"] for b in self._bodies] + [m["e0"].reshape(-1) for m in self._meshes]
        qd0 = [b["qd"] for b in self._bodies] + [jnp.zeros(m["e0"].size, dt) for m in self._meshes]
        model = Model(
            bodies=bodies, joints=joints, forces=forces, gravity=self.gravity,
            q0=jnp.concatenate(q0).astype(dt), qd0=jnp.concatenate(qd0).astype(dt),
            frame=self.frame, meshes=meshes,
        )  # fmt: skip
        if any(m.cholesky for m in meshes):
            model = eqx.tree_at(lambda m: (m.q0, m.qd0), model, _stored_initial_state(model))
        return make_consistent(model, redundant=redundant) if project else model

    def _check_force_functions(self):
        """The applied loads' `fn(t, q, q̇, params)`, traced once on stand-ins (q has every
        coordinate, known only now): a wrong signature or output shape is a ValueError here,
        not an error from inside JAX at the first step."""
        n = self._n_total()
        torque = "a 3-vector" if self.dim == 3 else "a scalar"
        for cls, name, p in self._forces:
            if cls is F.AppliedTorque:
                what, shape = f"{torque} (the torque, global components)", \
                    ((3,) if self.dim == 3 else ())  # fmt: skip
            elif cls in (F.AppliedForce, F.NodeForce):
                what, shape = f"a {self.dim}-vector (the force, global components)", (self.dim,)
            else:
                continue
            args = (self._spec(()), self._spec((n,)), self._spec((n,)), self._spec(p["params"]))
            _check_fn(p["fn"], f"force {name!r}", f"fn(t, q, qd, params) -> {what}, with q and "
                      f"qd of shape ({n},)", args, shape)  # fmt: skip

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
                kw[key] = jnp.stack([jnp.asarray(p[key], self.dtype) for _, p in items])
        return cls(**kw)


# ---- the builder's arithmetic, compiled -------------------------------------------------------
# A model is built from concrete values (or traced ones, under jax.vmap). Executed op by op,
# every operation on a new shape is compiled on its own (dozens for a 3-D pendulum's
# build); as one function, it is one compilation.


@jax.jit
def _to_body(A, x):
    """Aᵀx: global vectors or frames into body axes."""
    return A.T @ x


@jax.jit
def _point_to_body(A, R, x):
    """Aᵀ(x − R): a global point in the axes of a body at R with rotation A."""
    return A.T @ (x - R)


@jax.jit
def _spatial_body_coordinates(position, rotation, omega):
    """q = (r, p) and ṗ = ½Eᵀω of a 3-D body (ω = 2Eṗ and EEᵀ = I)."""
    p = euler_from_rotation(rotation)
    return jnp.concatenate([position, p]), 0.5 * euler_E(p).T @ omega


@jax.jit
def _box_mass_properties(size, density):
    """m = ρabc, J = m/12 diag(b² + c², a² + c², a² + b²); planar: m = ρab, J = m(a² + b²)/12."""
    if size.shape[0] == 3:
        a, b, c = size[0], size[1], size[2]
        mass = density * a * b * c
        return mass, mass / 12 * jnp.diag(jnp.stack([b**2 + c**2, a**2 + c**2, a**2 + b**2]))
    a, b = size[0], size[1]
    mass = density * a * b  # per unit thickness
    return mass, mass / 12 * (a**2 + b**2)


@jax.jit
def _planar_beam_frame(x):
    x = x / jnp.linalg.norm(x)
    return jnp.stack([x, jnp.stack([-x[1], x[0]])], axis=1)


@jax.jit
def _spatial_beam_frame(x, y=None):
    """Columns x, y, z: the axis, the section axis y (made normal to x; default a
    horizontal one), z = x × y."""
    x = x / jnp.linalg.norm(x)
    if y is None:
        helper = jnp.where(jnp.abs(x[2]) < 0.9, jnp.array([0.0, 0, 1]), jnp.array([1.0, 0, 0]))
        y = jnp.cross(helper, x)
    else:
        y = y - (y @ x) * x
    y = y / jnp.linalg.norm(y)
    return jnp.stack([x, y, jnp.cross(x, y)], axis=1)


@functools.partial(jax.jit, static_argnums=(3, 4))
def _straight_beam_nodes(start, frame, length, n_nodes, slots):
    """Nodal coordinates (n_nodes, slots, d) of a straight, undeformed beam from `start`
    along frame[:, 0]: positions, then the gradients (the frame's columns)."""
    s = jnp.linspace(0.0, 1.0, n_nodes, dtype=start.dtype)[:, None] * length
    positions = start[None, :] + s * frame[:, 0][None, :]
    grads = jnp.broadcast_to(frame.T[: slots - 1], (n_nodes, slots - 1, start.shape[0]))
    return jnp.concatenate([positions[:, None, :], grads], axis=1)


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


def _check_callable(fn, what):
    if not callable(fn):
        raise ValueError(f"{what} must be a callable pure JAX function; got {type(fn).__name__}.")


def _check_fn(fn, where, signature, args, shape):
    """Trace a user function once on stand-ins for its arguments (`jax.eval_shape`: no
    compilation) and check that it returns one real array of `shape`."""
    _check_callable(fn, f"{where}: fn")
    try:
        out = jax.eval_shape(fn, *args)
    except Exception as e:  # any failure of the user's code, on arguments of the right kind
        raise ValueError(f"{where}: fn must be {signature}; calling it so failed with "
                         f"{type(e).__name__}: {e}") from e  # fmt: skip
    real = lambda d: jnp.issubdtype(d, jnp.floating) or jnp.issubdtype(d, jnp.integer)  # noqa: E731
    ok = isinstance(out, jax.ShapeDtypeStruct) and out.shape == shape and real(out.dtype)
    if not ok:
        got = (f"shape {out.shape} and dtype {out.dtype}" if isinstance(out, jax.ShapeDtypeStruct)
               else f"a {type(out).__name__}")  # fmt: skip
        raise ValueError(f"{where}: fn must be {signature}; it returned {got}, not shape "
                         f"{shape}.")  # fmt: skip


def _check_nonnegative(**values):
    for k, v in values.items():
        if is_concrete(v):
            a = np.asarray(v, dtype=float)
            if not np.all(np.isfinite(a)) or np.any(a < 0):
                raise ValueError(f"{k} must be finite and >= 0; got {v}.")


def _check_mass_properties(name, mass, inertia):
    if not (np.isfinite(mass) and mass > 0):
        raise ValueError(f"body {name!r}: mass must be positive and finite; got {mass}.")
    if not np.all(np.isfinite(inertia)):
        raise ValueError(f"body {name!r}: inertia must be finite; got {inertia}.")
    if inertia.ndim == 0:
        if not inertia > 0:
            raise ValueError(f"body {name!r}: polar moment of inertia must be > 0; got {inertia}.")
        return
    if not np.allclose(inertia, inertia.T, rtol=1e-10, atol=1e-14 * np.abs(inertia).max()):
        raise ValueError(f"body {name!r}: inertia tensor must be symmetric; got\n{inertia}.")
    ev = np.linalg.eigvalsh(inertia)
    if not np.all(ev > 0):
        raise ValueError(
            f"body {name!r}: inertia tensor must be positive definite; principal moments {ev}."
        )
    if ev[0] + ev[1] < ev[2] * (1 - 1e-12):
        raise ValueError(
            f"body {name!r}: principal moments {ev} violate the triangle inequality "
            "I1 + I2 >= I3; no physical body has this inertia."
        )


def make_consistent(model, t0=0.0, solver=None, redundant="remove"):
    """Return `model` with q0, q̇0 projected onto the position and velocity constraints at t0.

    With concrete values, a failed projection is analysed (`redundant_constraints`):
    constraints that cannot be met raise `ValueError` naming the conflicting equations;
    redundant equations are removed with a `RedundantConstraintsWarning`
    (`redundant="remove"`) or raise `ValueError` (`"error"`). Traced values (a scene built
    under `jax.vmap`) allow no such static decision: a failure is then a runtime error."""
    from .._integrator.tlismni import default_solver
    from .._results import RESULTS
    from .._simulate import check_init_result, initial_state
    from .redundancy import redundant_constraints, remove_redundant_constraints

    solver = default_solver() if solver is None else solver
    concrete = is_concrete(model)
    if concrete and model.n_constraints > model.n_coordinates:
        result = RESULTS.rank_deficient  # more equations than coordinates: redundant
    else:
        state, result = initial_state(model, solver, t0, None, None)
    if concrete and result != RESULTS.successful:
        report = redundant_constraints(model, None, t0, solver.rank_tol)
        if report.redundant and not report.conflicting and redundant == "error":
            raise ValueError(f"{RESULTS[RESULTS.rank_deficient]}\nRedundant: "
                             f"{', '.join(report.redundant)}.\n{report.describe()}")  # fmt: skip
        if report.conflicting or report.redundant:
            model = remove_redundant_constraints(model, None, t0, solver.rank_tol, stacklevel=4)
            state, result = initial_state(model, solver, t0, None, None)
    state = check_init_result(result, state)
    return eqx.tree_at(lambda m: (m.q0, m.qd0), model, (state.q, state.qd))
