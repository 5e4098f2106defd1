"""Joints: kinematic constraints C(q, t) = 0 as pure JAX functions.

Each class is a *group* of joints of one type. Its geometric parameters are arrays with a
leading joint axis (jax.grad and jax.vmap reach them); which bodies it connects is static.
A joint's equations are written once, for one joint, in `_equations`; the group evaluates
them for all its joints at once with `jax.vmap`. No joint carries a Jacobian: C_q, C_t and
the acceleration right-hand side Q_d are obtained from C by autodiff (see `_system`).

Conventions. Body-fixed points `s_i`, `s_j` are in body axes relative to the centre of mass.
A joint frame on a body is a 3×3 matrix whose columns (u, v, w) are body-fixed unit vectors;
w is the joint axis. Ground is body −1, with coordinates of the identity frame at the origin.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._misc import Index, take_rows
from .frames import AbstractFrame, euler_from_rotation


class AbstractJoint(eqx.Module):
    """A group of `k` joints of one type between bodies i and j."""

    index_i: eqx.AbstractVar[Index]  # (k, n_b) coordinate indices into the extended q
    index_j: eqx.AbstractVar[Index]
    frame: eqx.AbstractVar[AbstractFrame]
    names: eqx.AbstractVar[tuple[str, ...]]

    n_equations: ClassVar[int]
    dims: ClassVar[tuple[int, ...]]  # frame dimensions the joint is defined for

    def _params(self) -> tuple[Array, ...]:
        """Per-joint parameter arrays, each with a leading joint axis."""
        raise NotImplementedError

    def _equations(self, qi, qj, t, *params):
        """The constraint equations of one joint, shape (n_equations,)."""
        raise NotImplementedError

    def affine(self, n_coordinates: int) -> bool:
        """Whether the equations are affine in q, so that their Jacobian is constant (static
        structure: the joint type and what it connects). False unless a type says so."""
        return False

    def _to_ground(self, n_coordinates: int) -> bool:
        """Whether body j of every joint in the group is the ground (its coordinates follow
        the model's in the extended q)."""
        return bool(np.all(np.asarray(self.index_j.array) >= n_coordinates))

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def n_constraints(self) -> int:
        return self.n_joints * self.n_equations

    def constraint_names(self) -> list[str]:
        return [f"{n}[{e}]" for n in self.names for e in range(self.n_equations)]

    def constraints(self, q_ext, t):
        qi = take_rows(q_ext, self.index_i.array)
        qj = take_rows(q_ext, self.index_j.array)
        params = self._params()
        axes = (0, 0, None) + (0,) * len(params)
        res = jax.vmap(self._equations, in_axes=axes)(qi, qj, t, *params)
        return res.reshape(-1)


def _axis_pair(F):
    return F[:, 0], F[:, 1], F[:, 2]


# ---- 3-D joints -----------------------------------------------------------------------------


class Spherical(AbstractJoint):
    """Coincident points: r_i(s_i) − r_j(s_j) = 0 (3 equations in 3-D, 2 in the plane; the
    planar form is the planar revolute joint)."""

    index_i: Index = eqx.field(static=True)
    index_j: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    s_i: Float[Array, "k d"]
    s_j: Float[Array, "k d"]

    dims: ClassVar[tuple[int, ...]] = (3, 2)

    @property
    def n_equations(self) -> int:  # type: ignore[override]
        return self.frame.dim

    def _params(self):
        return (self.s_i, self.s_j)

    def _equations(self, qi, qj, t, s_i, s_j):
        return self.frame.point(qi, s_i) - self.frame.point(qj, s_j)


class _FramedJoint(AbstractJoint):
    """A 3-D joint defined by a point and a joint frame (u, v, w) on each body."""

    index_i: Index = eqx.field(static=True)
    index_j: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    s_i: Float[Array, "k 3"]
    s_j: Float[Array, "k 3"]
    F_i: Float[Array, "k 3 3"]
    F_j: Float[Array, "k 3 3"]

    dims: ClassVar[tuple[int, ...]] = (3,)

    def _params(self):
        return (self.s_i, self.s_j, self.F_i, self.F_j)

    def _geometry(self, qi, qj, s_i, s_j, F_i, F_j):
        Ai, Aj = self.frame.rotation(qi), self.frame.rotation(qj)
        d = self.frame.point(qi, s_i) - self.frame.point(qj, s_j)
        return d, _axis_pair(Ai @ F_i), _axis_pair(Aj @ F_j)


class Revolute(_FramedJoint):
    """Spherical joint plus parallel axes: d = 0, u_j·w_i = 0, v_j·w_i = 0 (5 equations)."""

    n_equations: ClassVar[int] = 5

    def _equations(self, qi, qj, t, *p):
        d, (_, _, wi), (uj, vj, _) = self._geometry(qi, qj, *p)
        return jnp.concatenate([d, jnp.stack([uj @ wi, vj @ wi])])


class Cylindrical(_FramedJoint):
    """Parallel axes and the points on a common axis: u_j·w_i, v_j·w_i, u_j·d, v_j·d (4)."""

    n_equations: ClassVar[int] = 4

    def _equations(self, qi, qj, t, *p):
        d, (_, _, wi), (uj, vj, _) = self._geometry(qi, qj, *p)
        return jnp.stack([uj @ wi, vj @ wi, uj @ d, vj @ d])


class Prismatic(_FramedJoint):
    """Cylindrical joint without rotation about the axis: adds u_i·v_j = 0 (5 equations)."""

    n_equations: ClassVar[int] = 5

    def _equations(self, qi, qj, t, *p):
        d, (ui, _, wi), (uj, vj, _) = self._geometry(qi, qj, *p)
        return jnp.stack([uj @ wi, vj @ wi, uj @ d, vj @ d, ui @ vj])


class Universal(_FramedJoint):
    """Spherical joint with the cross axes w_i ⟂ w_j: d = 0, w_i·w_j = 0 (4 equations)."""

    n_equations: ClassVar[int] = 4

    def _equations(self, qi, qj, t, *p):
        d, (_, _, wi), (_, _, wj) = self._geometry(qi, qj, *p)
        return jnp.concatenate([d, (wi @ wj)[None]])


class Fixed(_FramedJoint):
    """No relative motion: d = 0, u_i·v_j = v_i·w_j = w_i·u_j = 0 (6 equations)."""

    n_equations: ClassVar[int] = 6

    def _equations(self, qi, qj, t, *p):
        d, (ui, vi, wi), (uj, vj, wj) = self._geometry(qi, qj, *p)
        return jnp.concatenate([d, jnp.stack([ui @ vj, vi @ wj, wi @ uj])])


# ---- planar joints ------------------------------------------------------------------------


class PlanarPrismatic(AbstractJoint):
    """Planar translational joint: φ_i − φ_j − θ₀ = 0 and n_j·d = 0, with n_j the body-j
    normal of the sliding axis (2 equations)."""

    index_i: Index = eqx.field(static=True)
    index_j: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    s_i: Float[Array, "k 2"]
    s_j: Float[Array, "k 2"]
    n_j: Float[Array, "k 2"]
    theta0: Float[Array, " k"]

    n_equations: ClassVar[int] = 2
    dims: ClassVar[tuple[int, ...]] = (2,)

    def _params(self):
        return (self.s_i, self.s_j, self.n_j, self.theta0)

    def _equations(self, qi, qj, t, s_i, s_j, n_j, theta0):
        d = self.frame.point(qi, s_i) - self.frame.point(qj, s_j)
        normal = self.frame.rotation(qj) @ n_j
        return jnp.stack([qi[2] - qj[2] - theta0, normal @ d])


# ---- joints for both dimensions -----------------------------------------------------------------


class Distance(AbstractJoint):
    """Fixed distance L between two body points: |d|² − L² = 0 (1 equation, L > 0)."""

    index_i: Index = eqx.field(static=True)
    index_j: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    s_i: Float[Array, "k d"]
    s_j: Float[Array, "k d"]
    length: Float[Array, " k"]

    n_equations: ClassVar[int] = 1
    dims: ClassVar[tuple[int, ...]] = (3, 2)

    def _params(self):
        return (self.s_i, self.s_j, self.length)

    def _equations(self, qi, qj, t, s_i, s_j, length):
        d = self.frame.point(qi, s_i) - self.frame.point(qj, s_j)
        return (d @ d - length**2)[None]


class DriveCoordinate(AbstractJoint):
    """Driving constraint: q_i[c] − q_j[c] − f(t, params) = 0 for one coordinate c of body i,
    relative to body j (ground for an absolute drive). One joint per group: `fn` is a
    user-supplied pure JAX function of time and its parameters."""

    index_i: Index = eqx.field(static=True)
    index_j: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    coordinate: int = eqx.field(static=True)
    fn: Callable = eqx.field(static=True)
    params: Array

    n_equations: ClassVar[int] = 1
    dims: ClassVar[tuple[int, ...]] = (3, 2)

    def _params(self):
        return (self.params,)

    def affine(self, n_coordinates):
        return True  # q_i[c] − q_j[c] − f(t)

    def _equations(self, qi, qj, t, params):
        c = self.coordinate
        return (qi[c] - qj[c] - self.fn(t, params))[None]


def _quat_mul(a, b):
    """Euler-parameter product (scalar first): A(a ⊗ b) = A(a) A(b)."""
    return jnp.concatenate([
        (a[0] * b[0] - a[1:] @ b[1:])[None],
        a[0] * b[1:] + b[0] * a[1:] + jnp.cross(a[1:], b[1:]),
    ])  # fmt: skip


def relative_angle(frame, qi, qj, F_i, F_j):
    """Rotation angle of body j relative to body i about the joint axis w.

    Planar: φ_j − φ_i (unbounded). 3-D: from the Euler parameters of the relative rotation of
    the joint frames, p_rel = (p_i ⊗ p_Fi)* ⊗ (p_j ⊗ p_Fj), as θ = 2 atan2(p_rel,w, p_rel,0).
    The body coordinates evolve continuously, so θ does too, over (−2π, 2π) — one full turn
    either way from the initial configuration (an arctan2 of the frame axes would wrap at ±π).
    """
    if frame.dim == 2:
        return qj[2] - qi[2]
    gi = _quat_mul(qi[3:], euler_from_rotation(F_i))
    gj = _quat_mul(qj[3:], euler_from_rotation(F_j))
    rel = _quat_mul(gi * jnp.array([1.0, -1.0, -1.0, -1.0], gi.dtype), gj)
    return 2 * jnp.arctan2(rel[3], rel[0])


class DriveAngle(AbstractJoint):
    """Driving constraint on the rotation θ of body j relative to body i about a joint axis
    (3-D), θ measured from the initial configuration (so f(t0) should be 0):

        sin(θ − f(t)) = (u_i × u_j)·w_i cos f − (u_i·u_j) sin f = 0.

    Near its solution this is θ − f(t) = 0 to first order (same Jacobian, so λ is the driving
    torque), and it needs no angle: a crank can turn any number of times. The Newton loop
    keeps the branch θ = f it starts on."""

    index_i: Index = eqx.field(static=True)
    index_j: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    fn: Callable = eqx.field(static=True)
    F_i: Float[Array, "k 3 3"]
    F_j: Float[Array, "k 3 3"]
    params: Array

    n_equations: ClassVar[int] = 1
    dims: ClassVar[tuple[int, ...]] = (3,)

    def _params(self):
        return (self.F_i, self.F_j, self.params)

    def _equations(self, qi, qj, t, F_i, F_j, params):
        ui, _, wi = _axis_pair(self.frame.rotation(qi) @ F_i)
        uj = self.frame.rotation(qj) @ F_j[:, 0]
        f = self.fn(t, params)
        return (jnp.cross(ui, uj) @ wi * jnp.cos(f) - (ui @ uj) * jnp.sin(f))[None]


# ---- joints on flexible (ANCF) nodes ----------------------------------------------------------
# Body i is a mesh node, whose coordinates are (r, r_x[, r_y, r_z]) in physical form; body j is
# a rigid body or the ground (the identity frame at the origin).


class NodeSpherical(AbstractJoint):
    """An ANCF node's position held at a point of body j: r_node − r_j(s_j) = 0 (a spherical
    joint in 3-D, a pin in the plane; `dim` equations)."""

    index_i: Index = eqx.field(static=True)
    index_j: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    s_j: Float[Array, "k d"]

    dims: ClassVar[tuple[int, ...]] = (3, 2)

    @property
    def n_equations(self) -> int:  # type: ignore[override]
        return self.frame.dim

    def _params(self):
        return (self.s_j,)

    def affine(self, n_coordinates):
        return self._to_ground(n_coordinates)  # r_node − (a fixed point)

    def _equations(self, qi, qj, t, s_j):
        return qi[: self.frame.dim] - self.frame.point(qj, s_j)


class NodeRigid(AbstractJoint):
    """An ANCF node rigidly connected to body j: its position and every gradient follow the
    body, r = r_j(s_j) and r_α = A_j ḡ_α with ḡ_α the gradients in body axes at the initial
    configuration (node_size equations). Connected to the ground it is a clamp."""

    index_i: Index = eqx.field(static=True)
    index_j: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    node_size: int = eqx.field(static=True)
    s_j: Float[Array, "k d"]
    G_j: Float[Array, "k g d"]

    dims: ClassVar[tuple[int, ...]] = (3, 2)

    @property
    def n_equations(self) -> int:  # type: ignore[override]
        return self.node_size

    def _params(self):
        return (self.s_j, self.G_j)

    def affine(self, n_coordinates):
        return self._to_ground(n_coordinates)  # a clamp: the node's coordinates fixed

    def _equations(self, qi, qj, t, s_j, G_j):
        d = self.frame.dim
        A = self.frame.rotation(qj)
        r = qi[:d] - self.frame.point(qj, s_j)
        grads = qi[d:].reshape(-1, d) - G_j @ A.T
        return jnp.concatenate([r, grads.reshape(-1)])
