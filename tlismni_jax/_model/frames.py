"""Kinematics of rigid reference frames: 3-D (position + Euler parameters) and planar (x, y, φ).

A frame kind knows how its coordinates place a body-fixed point in space, its rotation matrix
and its angular velocity. Everything else (Jacobians, mass matrices, quadratic-velocity terms)
is obtained from these maps by automatic differentiation.

3-D coordinates of a body: ``q_b = (R_x, R_y, R_z, e0, e1, e2, e3)``, where R is the global
position of the body's centre of mass and ``p = (e0, e1, e2, e3)`` are Euler parameters
(unit quaternion, scalar first). Following Shabana's notation,

    E(p)  = [-e,  ẽ + e0 I]      (3×4),   global angular velocity   ω = 2 E ṗ
    Ḡ(p)  = [-e, -ẽ + e0 I]      (3×4),   body angular velocity     ω̄ = 2 Ḡ ṗ
    A(p)  = E Ḡᵀ                           rotation matrix (body → global)

Planar coordinates: ``q_b = (R_x, R_y, φ)``, ``A(φ) = [[cos φ, −sin φ], [sin φ, cos φ]]``.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from .._misc import array_namespace

# The Euler-parameter maps are jitted: a constraint, force or kinetic term calls them several
# times under the same transformations (vmap of forward mode, inside loops), and a jitted
# function is traced once per shape and transformation, not at every call; XLA inlines it.


@jax.jit
def _skew(v):
    x, y, z = v[0], v[1], v[2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([zero, -z, y]), jnp.stack([z, zero, -x]), jnp.stack([-y, x, zero])]
    )


@jax.jit
def euler_E(p):
    """E(p) = [-e, ẽ + e0 I], the map ṗ ↦ ω/2 (global frame)."""
    e0, e = p[0], p[1:]
    return jnp.concatenate([-e[:, None], _skew(e) + e0 * jnp.eye(3, dtype=p.dtype)], axis=1)


@jax.jit
def euler_G_bar(p):
    """Ḡ(p) = [-e, -ẽ + e0 I], the map ṗ ↦ ω̄/2 (body frame)."""
    e0, e = p[0], p[1:]
    return jnp.concatenate([-e[:, None], -_skew(e) + e0 * jnp.eye(3, dtype=p.dtype)], axis=1)


@jax.jit
def euler_rotation(p):
    """Rotation matrix A(p) = E Ḡᵀ = (e0² − eᵀe) I + 2eeᵀ + 2e0ẽ for any p (exactly
    orthogonal on the unit sphere |p| = 1), written entry by entry: products of 3 × 4
    matrices are tiny dot calls, slow under `jax.vmap` of forward-mode tangents."""
    e0, e = p[0], p[1:]
    d = e0 * e0 - jnp.sum(e * e)
    eye = jnp.eye(3, dtype=p.dtype)
    return d * eye + 2 * e[:, None] * e[None, :] + 2 * e0 * _skew(e)


@jax.jit
def euler_rotate(p, s):
    """A(p) s = (e0² − eᵀe) s + 2(eᵀs) e + 2e0 e × s, elementwise (no matrix formed)."""
    e0, e = p[0], p[1:]
    return (e0 * e0 - jnp.sum(e * e)) * s + 2 * jnp.sum(e * s) * e + 2 * e0 * _cross(e, s)


def _turn(v, k):
    """(v[k], v[k+1], v[k+2]) cyclically, of a 3-vector: two slices and a concatenation."""
    return jnp.concatenate([v[k:], v[:k]])


@jax.jit
def _cross(a, b):
    """a × b = a_yzx b_zxy − a_zxy b_yzx, on whole vectors: a third of the operations of the
    product written out component by component (each component two slices and a squeeze),
    which forward and reverse mode then repeat per use."""
    return _turn(a, 1) * _turn(b, 2) - _turn(a, 2) * _turn(b, 1)


def euler_from_rotation(A):
    """Euler parameters of a rotation matrix (Shepperd's method, branch-free for jit; in
    NumPy for a concrete A, `array_namespace`)."""
    xp = array_namespace(A)
    A = xp.asarray(A)
    tr = xp.trace(A)
    # The four candidate (squared, times 4) components; pick the largest for stability.
    cands = xp.stack([1 + tr, 1 + 2 * A[0, 0] - tr, 1 + 2 * A[1, 1] - tr, 1 + 2 * A[2, 2] - tr])
    k = xp.argmax(cands)
    s = 2 * xp.sqrt(xp.maximum(cands[k], 1e-300))
    q0 = xp.stack(
        [s / 4, (A[2, 1] - A[1, 2]) / s, (A[0, 2] - A[2, 0]) / s, (A[1, 0] - A[0, 1]) / s]
    )
    q1 = xp.stack(
        [(A[2, 1] - A[1, 2]) / s, s / 4, (A[0, 1] + A[1, 0]) / s, (A[0, 2] + A[2, 0]) / s]
    )
    q2 = xp.stack(
        [(A[0, 2] - A[2, 0]) / s, (A[0, 1] + A[1, 0]) / s, s / 4, (A[1, 2] + A[2, 1]) / s]
    )
    q3 = xp.stack(
        [(A[1, 0] - A[0, 1]) / s, (A[0, 2] + A[2, 0]) / s, (A[1, 2] + A[2, 1]) / s, s / 4]
    )
    p = xp.stack([q0, q1, q2, q3])[k]
    return p * xp.sign(xp.where(p[0] == 0, 1.0, p[0]))


class AbstractFrame(eqx.Module):
    """How a rigid body's coordinates place it in space. Stateless; used as a static field."""

    dim: ClassVar[int]
    n_coordinates: ClassVar[int]
    coordinate_names: ClassVar[tuple[str, ...]]

    def ground(self, dtype):
        """Coordinates of the fixed ground frame."""
        raise NotImplementedError

    def position(self, qb):
        raise NotImplementedError

    def rotation(self, qb):
        raise NotImplementedError

    def angular_velocity(self, qb, qdb):
        """Global angular velocity (a 3-vector in 3-D, a scalar in the plane)."""
        raise NotImplementedError

    def body_angular_velocity(self, qb, qdb):
        raise NotImplementedError

    def point(self, qb, s):
        """Global position of the body-fixed point with local coordinates `s`."""
        return self.position(qb) + self.rotation(qb) @ s


class Frame3D(AbstractFrame):
    dim: ClassVar[int] = 3
    n_coordinates: ClassVar[int] = 7
    coordinate_names: ClassVar[tuple[str, ...]] = ("x", "y", "z", "e0", "e1", "e2", "e3")

    def ground(self, dtype):
        return jnp.array([0, 0, 0, 1, 0, 0, 0], dtype=dtype)

    def position(self, qb):
        return qb[:3]

    def rotation(self, qb):
        return euler_rotation(qb[3:])

    def point(self, qb, s):
        return qb[:3] + euler_rotate(qb[3:], s)

    def angular_velocity(self, qb, qdb):
        # 2 E ṗ = 2(−ṗ0 e + e0 ė + e × ė), elementwise
        e0, e, pd0, ed = qb[3], qb[4:], qdb[3], qdb[4:]
        return 2 * (e0 * ed - pd0 * e + _cross(e, ed))

    def body_angular_velocity(self, qb, qdb):
        # 2 Ḡ ṗ = 2(−ṗ0 e + e0 ė − e × ė), elementwise
        e0, e, pd0, ed = qb[3], qb[4:], qdb[3], qdb[4:]
        return 2 * (e0 * ed - pd0 * e - _cross(e, ed))


class FramePlanar(AbstractFrame):
    dim: ClassVar[int] = 2
    n_coordinates: ClassVar[int] = 3
    coordinate_names: ClassVar[tuple[str, ...]] = ("x", "y", "phi")

    def ground(self, dtype):
        return jnp.zeros(3, dtype=dtype)

    def position(self, qb):
        return qb[:2]

    def rotation(self, qb):
        c, s = jnp.cos(qb[2]), jnp.sin(qb[2])
        return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])

    def angular_velocity(self, qb, qdb):
        return qdb[2]

    def body_angular_velocity(self, qb, qdb):
        return qdb[2]


FRAMES = {3: Frame3D(), 2: FramePlanar()}
