"""The multibody model: bodies, joints, forces and an initial state, as one equinox Module.

Physical parameters (masses, inertias, joint geometry, spring constants, gravity) and the
initial state `q0`, `qd0` are array leaves: `jax.grad` and `jax.vmap` reach them. The
topology (which coordinates each element touches) is static NumPy data fixed by the builder.

Coordinates q are laid out rigid body after rigid body, then the nodes of each flexible mesh;
`q_ext = [q, ground]` appends the coordinates of the ground frame so that joints to ground are
evaluated by the same gathers as any other. A mesh in Cholesky coordinates stores p = (Lᵀ⊗I)e
in q; `physical(q)` maps it back to nodal coordinates, and joints and force elements act on
the physical coordinates (their generalized forces pulled back through the same linear map by
autodiff).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._linalg import banded, small
from .._misc import Index, add_rows, take_rows
from .ancf import ANCFMesh
from .bodies import RigidBodies
from .forces import AbstractForce
from .frames import AbstractFrame
from .joints import AbstractJoint


class Model(eqx.Module):
    """A constrained multibody system  M q̈ + C_qᵀ λ = Q,  C(q, t) = 0.

    Build one with [`tlismni_jax.ModelBuilder`][] or take a ready-made scene from
    `tlismni_jax.scenes`.
    """

    bodies: RigidBodies | None
    joints: tuple[AbstractJoint, ...]
    forces: tuple[AbstractForce, ...]
    gravity: Float[Array, " d"]
    q0: Float[Array, " n"]
    qd0: Float[Array, " n"]
    frame: AbstractFrame = eqx.field(static=True)
    meshes: tuple[ANCFMesh, ...] = ()
    constraint_rows: Index | None = eqx.field(default=None, static=True)
    """The equations of `all_constraints` that `constraints` keeps (static, ascending), or
    None for all of them. Set by `remove_redundant_constraints` (and `ModelBuilder.build`)
    when some equations are linear combinations of the others at the initial configuration;
    the multipliers λ then belong to the kept equations (`constraint_names`), and
    `full_multipliers` gives the dropped ones λ = 0."""

    def precompute(self) -> Model:
        """This model with what its force evaluations take from the parameters alone computed
        once (`ANCFMesh.precompute`: the dense point maps of small meshes). The drivers
        (`simulate`, `sweep`, `simulate_to_disk`) call it
        inside their compiled programs, outside the time loop, where XLA would not hoist it
        (a loop invariant larger than its inputs). Differentiable: the cached arrays are
        functions of the parameters. The maps are remade on every call (a model edited after
        one keeps stale maps until the next: the drivers make them anew)."""
        if not self.meshes:
            return self
        return eqx.tree_at(lambda m: m.meshes, self, tuple(m.precompute() for m in self.meshes))

    # ---- sizes and names -------------------------------------------------------------------
    @property
    def n_coordinates(self) -> int:
        return int(self.q0.shape[-1])

    @property
    def n_all_constraints(self) -> int:
        """Every equation the bodies and joints define, redundant ones included."""
        rigid = self.bodies.n_constraints if self.bodies is not None else 0
        return rigid + sum(j.n_constraints for j in self.joints)

    @property
    def n_constraints(self) -> int:
        """The equations in C(q, t): `n_all_constraints` less those removed as redundant."""
        if self.constraint_rows is not None:
            return len(self.constraint_rows)
        return self.n_all_constraints

    @property
    def constant_constraint_jacobian(self) -> bool:
        """Whether C_q is the same at every q and t (static structure): no Euler-parameter
        normalizations and only affine joints (`AbstractJoint.affine`: drives of single
        coordinates, ANCF nodes pinned or clamped to the ground). The partition chosen at
        `init` then stays the one full pivoting would choose at every step."""
        if self.bodies is not None and self.bodies.n_constraints:
            return False
        return all(j.affine(self.n_coordinates) for j in self.joints)

    @property
    def n_dof(self) -> int:
        return self.n_coordinates - self.n_constraints

    @property
    def dtype(self):
        return self.q0.dtype

    def coordinate_names(self) -> list[str]:
        names = self.frame.coordinate_names
        out = [] if self.bodies is None else [f"{b}.{c}" for b in self.bodies.names for c in names]
        for mesh in self.meshes:
            out += mesh.coordinate_names()
        return out

    def all_constraint_names(self) -> list[str]:
        """Names of every equation, redundant ones included (the order of `all_constraints`)."""
        out = [] if self.bodies is None else self.bodies.constraint_names()
        for j in self.joints:
            out += j.constraint_names()
        return out

    def constraint_names(self) -> list[str]:
        """Names of the equations of C(q, t), in order: those of the multipliers λ."""
        names = self.all_constraint_names()
        if self.constraint_rows is None:
            return names
        return [names[i] for i in self.constraint_rows.array]

    @property
    def redundant_rows(self) -> np.ndarray:
        """Indices (into `all_constraints`) of the equations removed as redundant."""
        if self.constraint_rows is None:
            return np.zeros(0, np.int32)
        return np.setdiff1d(np.arange(self.n_all_constraints), self.constraint_rows.array)

    def redundant_constraint_names(self) -> list[str]:
        """The equations removed as redundant (empty when none were)."""
        names = self.all_constraint_names()
        return [names[i] for i in self.redundant_rows]

    def full_multipliers(self, lam: Float[Array, "... m"]) -> Float[Array, "... m_all"]:
        """λ over every equation of `all_constraints`, the removed redundant ones given λ = 0.
        The generalized reaction forces C_qᵀλ are the same with either; the split of a
        joint's reaction among redundant equations is not determined by rigid-body dynamics,
        and this is one admissible choice."""
        if self.constraint_rows is None:
            return lam
        lam = jnp.asarray(lam)
        out = jnp.zeros(lam.shape[:-1] + (self.n_all_constraints,), lam.dtype)
        return out.at[..., self.constraint_rows.array].set(lam)

    def mesh(self, name: str) -> ANCFMesh:
        """The flexible mesh called `name`."""
        for m in self.meshes:
            if m.name == name:
                return m
        raise ValueError(f"No mesh named {name!r}; the model has {[m.name for m in self.meshes]}.")

    def _extend(self, q):
        return jnp.concatenate([q, self.frame.ground(q.dtype)])

    @property
    def _has_cholesky(self) -> bool:
        return any(m.cholesky for m in self.meshes)

    def physical(self, q: Float[Array, " n"]) -> Float[Array, " n"]:
        """q with every Cholesky-coordinate mesh block mapped to its physical nodal
        coordinates (identity when no mesh uses Cholesky coordinates). Linear, so it maps
        velocities and accelerations too."""
        for m in self.meshes:
            if m.cholesky:
                idx = m.index.array.reshape(-1)
                q = q.at[idx].set(m.nodal(q[idx]).reshape(-1))
        return q

    def from_physical(self, q_phys: Float[Array, " n"]) -> Float[Array, " n"]:
        """The inverse of `physical`."""
        for m in self.meshes:
            if m.cholesky:
                idx = m.index.array.reshape(-1)
                q_phys = q_phys.at[idx].set(m.from_nodal(q_phys[idx]))
        return q_phys

    def _mesh_blocks(self, q):
        """Each mesh's block of q as stored (Cholesky coordinates where used: the mesh's own
        methods map them to nodal coordinates)."""
        return [take_rows(q, m.index.array.reshape(-1)) for m in self.meshes]

    # ---- the DAE's functions ----------------------------------------------------------------
    def all_constraints(self, q: Float[Array, " n"], t) -> Float[Array, " m_all"]:
        """Every equation: Euler-parameter normalizations first, then the joints."""
        q = self.physical(q)
        q_ext = self._extend(q)
        parts = [] if self.bodies is None else [self.bodies.constraints(q)]
        parts += [j.constraints(q_ext, t) for j in self.joints]
        return jnp.concatenate(parts) if parts else jnp.zeros((0,), q.dtype)

    def constraints(self, q: Float[Array, " n"], t) -> Float[Array, " m"]:
        """C(q, t): Euler-parameter normalizations first, then the joints; only the rows of
        `constraint_rows` when redundant equations were removed."""
        C = self.all_constraints(q, t)
        return C if self.constraint_rows is None else C[self.constraint_rows.array]

    def mass_matrix(self, q) -> Float[Array, "n n"]:
        """The dense mass matrix (block diagonal over bodies and meshes; the dense path for
        small systems). Mesh blocks are constant: m ⊗ I_d, or I in Cholesky coordinates."""
        n = self.n_coordinates
        M = jnp.zeros((n, n), dtype=q.dtype)
        if self.bodies is not None:
            idx = self.bodies.index.array
            M = M.at[idx[:, :, None], idx[:, None, :]].add(self.bodies.mass_blocks(q))
        for m in self.meshes:
            idx = m.index.array.reshape(-1)
            M = M.at[idx[:, None], idx[None, :]].add(m.mass_matrix().astype(q.dtype))
        return M

    def normalization_shift(self, q):
        """What makes the Euler-parameter blocks of M positive definite for `mass_solve`,
        or None (no 3-D bodies). A body's 4 × 4 block in p is singular along p (only the
        normalization constraint c_b(q) = p·p − 1 fixes that direction), so `mass_solve`
        factors M_b + w_b ∇c_b ∇c_bᵀ instead, w_b = tr M_b / (n_c |∇c_b|²) for a block of
        M_b's size. Returns (w, ∇c) with ∇c_b = ∂c_b/∂q_b = (0, 0, 0, 2p) — the bodies'
        normalization rows of C_q, per body — both in closed form (`RigidBodies.mass_traces`,
        `RigidBodies.normalization_gradients`): shapes (nb,), (nb, n_c)."""
        if self.bodies is None or not self.bodies.n_constraints:
            return None
        grad_c = self.bodies.normalization_gradients(q)
        n_c = grad_c.shape[1]
        return self.bodies.mass_traces(q) / (n_c * small.inner(grad_c, grad_c)), grad_c

    def mass_factors(self, lapack: bool = False) -> tuple:
        """What `mass_solve` factors, computed once: for each mesh `banded.factor` of its
        (constant) scalar mass matrix (the band Cholesky factor, or the dense inverse for
        a small mesh), None for a mesh in Cholesky coordinates (M = I). A pure function of
        the model, so its derivative reaches the mesh's density and geometry. `lapack`:
        for factors computed once, outside every loop (`banded.factor`)."""
        return tuple(None if m.cholesky else banded.factor(m.mass_band(), lapack=lapack)
                     for m in self.meshes)  # fmt: skip

    def mass_solve(self, q, B, factors=None, shift=None):
        """Solve M X = B (B of shape (n,) or (n, r)) block by block, never forming M: each
        body's block in closed form (`RigidBodies.solve_mass_blocks`), the factor of each
        mesh's scalar mass matrix (`banded.factor`; M = m ⊗ I_d; substitution only when
        `factors` from `mass_factors` is given, factored here otherwise), the identity for
        meshes in Cholesky coordinates.
        With 3-D bodies M is singular and `shift = normalization_shift(q)` is needed:
        the bodies' blocks are then M_b + w_b ∇c_b ∇c_bᵀ."""
        euler = self.bodies is not None and self.bodies.n_constraints > 0
        if euler and shift is None:
            raise ValueError("mass_solve: 3-D rigid bodies in Euler parameters have a singular "
                             "mass matrix; pass shift=model.normalization_shift(q).")
        if factors is None:
            factors = self.mass_factors()
        vector = B.ndim == 1
        B = B[:, None] if vector else B
        X = jnp.zeros_like(B)
        if self.bodies is not None:
            idx = self.bodies.index.array
            X = add_rows(X, idx, self.bodies.solve_mass_blocks(q, take_rows(B, idx), shift),
                         set_=True)  # fmt: skip
        for m, L in zip(self.meshes, factors, strict=True):
            idx = m.index.array.reshape(-1)
            if m.cholesky:
                X = add_rows(X, idx, take_rows(B, idx), set_=True)
                continue
            Bm = take_rows(B, idx).reshape(m.n_scalar, -1)  # rows: scalar unknowns; d × r
            X = add_rows(X, idx, banded.solve_factored(L, Bm).reshape(idx.size, -1), set_=True)
        return X[:, 0] if vector else X

    def _mesh_potential(self, q, internal=None):
        """Strain energy (of the meshes `internal` marks; default all) and gravity potential
        of the meshes, as a function of q."""
        V = jnp.zeros((), q.dtype)
        for i, (m, qm) in enumerate(zip(self.meshes, self._mesh_blocks(q), strict=True)):
            if internal is None or internal[i]:
                V = V + m.strain_energy(qm)
            V = V + m.gravity_potential(qm, self.gravity)
        return V

    def _mesh_dissipation(self, q, qd, internal=None):
        R = jnp.zeros((), q.dtype)
        for i, (m, qm, qdm) in enumerate(zip(self.meshes, self._mesh_blocks(q),
                                             self._mesh_blocks(qd), strict=True)):  # fmt: skip
            if m.damping is not None and (internal is None or internal[i]):
                R = R + m.dissipation(qm, qdm)
        return R

    def generalized_forces(self, t, q, qd, *, internal=None) -> Float[Array, " n"]:
        """Q(t, q, q̇): quadratic-velocity forces and gravity of the rigid bodies; elastic,
        damping and gravity forces of the meshes (−∂U/∂q, −∂R/∂q̇, by autodiff); the force
        elements. `internal` (a tuple of bools, one per mesh; default all True) leaves out
        the elastic and damping forces of the meshes it marks False (the Newton correction
        applies their stiffness from its element matrices instead)."""
        n = self.n_coordinates
        Q = jnp.zeros_like(q)
        if self.bodies is not None:
            Q = add_rows(Q, self.bodies.index.array,
                         self.bodies.quadratic_velocity_forces(q, qd))  # fmt: skip
            Q = Q - jax.grad(self.bodies.gravity_potential)(q, self.gravity)
        if self.meshes:
            Q = Q - jax.grad(self._mesh_potential)(q, internal)
            if any(m.damping is not None for m in self.meshes):
                Q = Q - jax.grad(self._mesh_dissipation, argnums=1)(q, qd, internal)
        if self.forces:
            def applied(q):
                q_ext = self._extend(q)
                qd_ext = jnp.concatenate([self.physical(qd),
                                          jnp.zeros(self.frame.n_coordinates, qd.dtype)])
                out = jnp.zeros_like(q)
                for f in self.forces:
                    out = out + f.generalized_force(t, q_ext, qd_ext)[:n]
                return out

            if self._has_cholesky:  # Q = Tᵀ Q_phys for the linear map q_phys = T q
                Q_phys = applied(self.physical(q))
                Q = Q + jax.linear_transpose(self.physical, q)(Q_phys)[0]
            else:
                Q = Q + applied(q)
        return Q

    # ---- energies -----------------------------------------------------------------------------
    def kinetic_energy(self, q, qd):
        T = jnp.zeros((), q.dtype) if self.bodies is None else self.bodies.kinetic_energy(q, qd)
        for m in self.meshes:
            idx = m.index.array.reshape(-1)
            T = T + m.kinetic_energy(q[idx], qd[idx])
        return T

    def potential_energy(self, q, t=0.0):
        """Gravity plus the potentials of conservative force elements (springs); the strain
        energy of flexible bodies is `strain_energy`."""
        V = jnp.zeros((), q.dtype)
        if self.bodies is not None:
            V = V + self.bodies.gravity_potential(q, self.gravity)
        for m, qm in zip(self.meshes, self._mesh_blocks(q), strict=True):
            V = V + m.gravity_potential(qm, self.gravity)
        q_ext = self._extend(self.physical(q))
        for f in self.forces:
            V = V + f.potential_energy(t, q_ext)
        return V

    def strain_energy(self, q):
        """Elastic strain energy of the flexible bodies (zero in a rigid model)."""
        U = jnp.zeros((), dtype=q.dtype)
        for m, qm in zip(self.meshes, self._mesh_blocks(q), strict=True):
            U = U + m.strain_energy(qm)
        return U
