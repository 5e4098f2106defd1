"""The multibody model: bodies, joints, forces and an initial state, as one equinox Module.

Physical parameters (masses, inertias, joint geometry, spring constants, gravity) and the
initial state `q0`, `qd0` are array leaves: `jax.grad` and `jax.vmap` reach them. The
topology (which coordinates each element touches) is static NumPy data fixed by the builder.

Coordinates q are laid out body after body; `q_ext = [q, ground]` appends the coordinates of
the ground frame so that joints to ground are evaluated by the same gathers as any other.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .bodies import RigidBodies
from .forces import AbstractForce
from .frames import AbstractFrame
from .joints import AbstractJoint


class Model(eqx.Module):
    """A constrained multibody system  M q̈ + C_qᵀ λ = Q,  C(q, t) = 0.

    Build one with [`tlismni_jax.ModelBuilder`][] or take a ready-made scene from
    `tlismni_jax.scenes`.
    """

    bodies: RigidBodies
    joints: tuple[AbstractJoint, ...]
    forces: tuple[AbstractForce, ...]
    gravity: Float[Array, " d"]
    q0: Float[Array, " n"]
    qd0: Float[Array, " n"]
    frame: AbstractFrame = eqx.field(static=True)

    # ---- sizes and names -------------------------------------------------------------------
    @property
    def n_coordinates(self) -> int:
        return int(self.q0.shape[-1])

    @property
    def n_constraints(self) -> int:
        return self.bodies.n_constraints + sum(j.n_constraints for j in self.joints)

    @property
    def n_dof(self) -> int:
        return self.n_coordinates - self.n_constraints

    @property
    def dtype(self):
        return self.q0.dtype

    def coordinate_names(self) -> list[str]:
        names = self.frame.coordinate_names
        return [f"{b}.{c}" for b in self.bodies.names for c in names]

    def constraint_names(self) -> list[str]:
        out = self.bodies.constraint_names()
        for j in self.joints:
            out += j.constraint_names()
        return out

    def _extend(self, q):
        return jnp.concatenate([q, self.frame.ground(q.dtype)])

    # ---- the DAE's functions ----------------------------------------------------------------
    def constraints(self, q: Float[Array, " n"], t) -> Float[Array, " m"]:
        """C(q, t): Euler-parameter normalizations first, then the joints."""
        q_ext = self._extend(q)
        parts = [self.bodies.constraints(q)] + [j.constraints(q_ext, t) for j in self.joints]
        return jnp.concatenate(parts)

    def mass_matrix(self, q) -> Float[Array, "n n"]:
        """The dense mass matrix (block diagonal; dense path for small systems)."""
        n = self.n_coordinates
        idx = self.bodies.index.array
        blocks = self.bodies.mass_blocks(q)
        M = jnp.zeros((n, n), dtype=q.dtype)
        return M.at[idx[:, :, None], idx[:, None, :]].add(blocks)

    def generalized_forces(self, t, q, qd) -> Float[Array, " n"]:
        """Q(t, q, q̇): quadratic-velocity forces, gravity and the force elements."""
        n = self.n_coordinates
        Q = jnp.zeros_like(q).at[self.bodies.index.array].add(
            self.bodies.quadratic_velocity_forces(q, qd)
        )
        Q = Q - jax.grad(self.bodies.gravity_potential)(q, self.gravity)
        if self.forces:
            q_ext = self._extend(q)
            qd_ext = jnp.concatenate([qd, jnp.zeros(self.frame.n_coordinates, qd.dtype)])
            for f in self.forces:
                Q = Q + f.generalized_force(t, q_ext, qd_ext)[:n]
        return Q

    # ---- energies -----------------------------------------------------------------------------
    def kinetic_energy(self, q, qd):
        return self.bodies.kinetic_energy(q, qd)

    def potential_energy(self, q, t=0.0):
        """Gravity plus the potentials of conservative force elements (springs)."""
        V = self.bodies.gravity_potential(q, self.gravity)
        q_ext = self._extend(q)
        for f in self.forces:
            V = V + f.potential_energy(t, q_ext)
        return V

    def strain_energy(self, q):
        """Elastic strain energy of flexible bodies (none in a rigid model)."""
        return jnp.zeros((), dtype=q.dtype)
