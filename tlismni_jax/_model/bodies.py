"""Rigid bodies.

All rigid bodies of a model form one group whose physical parameters are arrays with a
leading body axis; every per-body quantity is computed once for the whole group with
`jax.vmap`. The reference point of each body is its centre of mass.

The mass matrix and the quadratic-velocity (Coriolis and centrifugal) forces are *derived*
from the kinetic energy T(q_b, q̇_b) by automatic differentiation (Lagrange's equations):

    M_b(q_b)  = ∂²T/∂q̇_b²
    Q_v,b     = ∂T/∂q_b − (∂²T/∂q̇_b ∂q_b) q̇_b

so that  M_b q̈_b = Q_v,b + (applied forces) + (constraint forces)  is Lagrange's equation.
For Euler parameters T = ½ m Ṙ·Ṙ + ½ ω̄ᵀ J̄ ω̄ with ω̄ = 2Ḡṗ, giving the classical
M_pp = 4ḠᵀJ̄Ḡ (singular along p; the normalization constraint pᵀp = 1 makes eq. 5 regular).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._misc import Index
from .frames import AbstractFrame


class RigidBodies(eqx.Module):
    """The rigid bodies of a model (3-D or planar, by `frame`).

    **Fields:**

    - `mass`: masses, shape `(nb,)`.
    - `inertia`: inertia about the centre of mass in body axes, `(nb, 3, 3)` in 3-D or the
      scalar polar moment `(nb,)` in the plane.
    - `index`: static `(nb, n_b)` indices of each body's coordinates in q.
    - `frame`: the frame kind (static).
    - `names`: body names (static).
    """

    mass: Float[Array, " nb"]
    inertia: Array
    index: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)

    @property
    def n_bodies(self) -> int:
        return len(self.names)

    @property
    def n_constraints(self) -> int:
        """Euler-parameter normalization: one equation per 3-D body, none in the plane."""
        return self.n_bodies if self.frame.dim == 3 else 0

    def constraint_names(self) -> list[str]:
        return [f"normalization({n})" for n in self.names] if self.frame.dim == 3 else []

    # ---- per-body pure functions -------------------------------------------------------
    def _kinetic(self, mass, inertia, qb, qdb):
        v = self.frame.position(qdb)  # Ṙ (the position map is linear)
        w = self.frame.body_angular_velocity(qb, qdb)
        rot = 0.5 * (w @ inertia @ w) if self.frame.dim == 3 else 0.5 * inertia * w * w
        return 0.5 * mass * (v @ v) + rot

    def _gather(self, x):
        return x[self.index.array]

    # ---- group quantities ----------------------------------------------------------------
    def kinetic_energy(self, q, qd):
        T = jax.vmap(self._kinetic)(self.mass, self.inertia, self._gather(q), self._gather(qd))
        return jnp.sum(T)

    def mass_blocks(self, q) -> Float[Array, "nb nc nc"]:
        """Per-body mass matrices ∂²T/∂q̇_b² (T is quadratic in q̇, so any q̇ gives it)."""
        qb = self._gather(q)

        def block(mass, inertia, qb):
            return jax.hessian(self._kinetic, argnums=3)(mass, inertia, qb, jnp.zeros_like(qb))

        return jax.vmap(block)(self.mass, self.inertia, qb)

    def quadratic_velocity_forces(self, q, qd) -> Float[Array, "nb nc"]:
        """Q_v = ∂T/∂q − (∂/∂q ∂T/∂q̇) q̇, per body."""

        def qv(mass, inertia, qb, qdb):
            dT_dq = jax.grad(self._kinetic, argnums=2)(mass, inertia, qb, qdb)
            p_of_q = lambda x: jax.grad(self._kinetic, argnums=3)(mass, inertia, x, qdb)  # noqa: E731
            _, dp = jax.jvp(p_of_q, (qb,), (qdb,))
            return dT_dq - dp

        return jax.vmap(qv)(self.mass, self.inertia, self._gather(q), self._gather(qd))

    def gravity_potential(self, q, gravity):
        R = jax.vmap(self.frame.position)(self._gather(q))
        return -jnp.sum(self.mass * (R @ gravity))

    def constraints(self, q):
        if self.frame.dim != 3:
            return jnp.zeros((0,), dtype=q.dtype)
        p = self._gather(q)[:, 3:]
        return jnp.sum(p * p, axis=1) - 1
