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

from .._linalg import small
from .._misc import Index, take_rows
from .frames import AbstractFrame, euler_G_bar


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
        # elementwise sums, not dots: tiny dot calls are slow under vmap
        rot = (0.5 * jnp.sum(inertia * w[:, None] * w[None, :]) if self.frame.dim == 3
               else 0.5 * inertia * w * w)  # fmt: skip
        return 0.5 * mass * jnp.sum(v * v) + rot

    def _gather(self, x):
        return take_rows(x, self.index.array)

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

    def mass_traces(self, q) -> Float[Array, " nb"]:
        """tr M_b per body, in closed form: d·m + tr J (planar) or 3m + 4|p|² tr J̄ (Euler
        parameters: M_θ = 4ḠᵀJ̄Ḡ and ḠḠᵀ = |p|² I), equal to the trace of `mass_blocks`."""
        if self.frame.dim == 2:
            return 2 * self.mass + self.inertia
        p = self._gather(q)[:, 3:]
        return 3 * self.mass + 4 * small.inner(p, p) * jnp.trace(self.inertia, axis1=1, axis2=2)

    def normalization_gradients(self, q) -> Float[Array, "nb nc"]:
        """∂c_b/∂q_b = (0, 0, 0, 2p) of the Euler-parameter normalizations c_b = p·p − 1
        (`constraints`): their rows of C_q, per body, in closed form."""
        p = self._gather(q)[:, 3:]
        return jnp.concatenate([jnp.zeros_like(p[:, :3]), 2 * p], axis=1)

    def solve_mass_blocks(self, q, B, shift=None) -> Float[Array, "nb nc r"]:
        """X_b = M_b⁻¹ B_b per body (B of shape (nb, n_c, r)), in closed form: no LAPACK call
        per body (under `jax.vmap`, per member). The reference point is the centre of mass,
        so M_b = diag(m I, M_θ) with M_θ = J (planar) or 4ḠᵀJ̄Ḡ (Euler parameters).

        The Euler block is singular along p and needs `shift = (w, ∇c)` from
        `Model.normalization_shift` (∇c_b = 2p on the rotational coordinates): it solves
        with 4ḠᵀJ̄Ḡ + w ∇c∇cᵀ, whose inverse is ḠᵀJ̄⁻¹Ḡ / (4|p|⁴) + ∇c∇cᵀ / (w|∇c|⁴)
        — because ḠḠᵀ = |p|² I, Ḡp = 0 and ḠᵀḠ + ppᵀ = |p|² I for any p."""
        mass = self.mass[:, None, None]
        if self.frame.dim == 2:
            return B / jnp.stack([self.mass, self.mass, self.inertia], axis=1)[:, :, None]
        w, grad_c = shift
        p, g = self._gather(q)[:, 3:], grad_c[:, 3:]
        G = jax.vmap(euler_G_bar)(p)  # (nb, 3, 4)
        J_inv = jax.vmap(small.inv)(self.inertia)
        Bp = B[:, 3:]
        p2 = small.inner(p, p)[:, None, None]
        g2 = small.inner(g, g)[:, None, None]
        # ḠᵀJ̄⁻¹Ḡ B and g gᵀB, products of 3 × 4 matrices written out (`small.matmul`: tiny
        # dot calls run member by member under vmap)
        GtJG = lambda G, Ji, Bp: small.matmul(G.T, small.matmul(Ji, small.matmul(G, Bp)))  # noqa: E731
        rot = jax.vmap(GtJG)(G, J_inv, Bp) / (4 * p2**2)
        gtB = jax.vmap(small.matmul)(g, Bp)  # (nb, r)
        rot = rot + g[:, :, None] * gtB[:, None, :] / (w[:, None, None] * g2**2)
        return jnp.concatenate([B[:, :3] / mass, rot], axis=1)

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
        return small.inner(p, p) - 1
