"""How eq. 5 is solved: [`Dense`][], [`RangeSpace`][] or [`Auto`][] (`TLISMNI(linear_solver=...)`).

Eq. 5 (eq. 11 with HHT) is the augmented system [[M, C_qᵀ], [C_q, 0]] [q̈; μ] = [r; Q_d]
(`steps.solve_eq5` forms r and Q_d). The solver also decides the Newton matrix's path
(`newton.assemble`) and how `TLISMNI.init` projects onto the constraints.
"""

from __future__ import annotations

import abc

import equinox as eqx

from .._linalg import dense, range_space
from .._misc import add_rows


class AbstractLinearSolver(eqx.Module):
    """A way to solve eq. 5."""

    @abc.abstractmethod
    def resolve(self, model) -> Dense | RangeSpace:
        """The concrete path eq. 5 takes for `model` (a static choice): [`Dense`][] or
        [`RangeSpace`][]."""

    @abc.abstractmethod
    def dense_projection(self, model) -> bool:
        """Whether `TLISMNI.init` projects q0 by Newton's method on the dense KKT system
        (`initial._project_newton`) rather than the fixed point of the sparse path."""

    def solve_augmented(self, model, q, Cq, rhs, Qd, factors=None):
        """`[[M(q), C_qᵀ], [C_q, 0]] [q̈; μ] = [rhs; Q_d]`. **Returns:** `(q̈, μ)`."""
        return self.resolve(model).solve_augmented(model, q, Cq, rhs, Qd, factors)

    def mass_factors(self, model, reuse: bool):
        """What `init` factors once for every later solve (`State.factors`): the mesh mass
        matrices' factors on the sparse path when `reuse`, else `()`."""
        return self.resolve(model).mass_factors(model, reuse)


class Dense(AbstractLinearSolver):
    """LU of the (n + m) augmented matrix. Best for small systems."""

    def resolve(self, model) -> Dense:
        return self

    def dense_projection(self, model) -> bool:
        return True

    def solve_augmented(self, model, q, Cq, rhs, Qd, factors=None):
        return dense.solve_augmented(model.mass_matrix(q), Cq, rhs, Qd)

    def mass_factors(self, model, reuse: bool):
        return ()


class RangeSpace(AbstractLinearSolver):
    """The range-space method (the sparse path): M solved block by block (banded Cholesky
    for ANCF meshes, closed form per rigid body; `Model.mass_solve`), by back substitution
    with the factors computed once at `init` (`State.factors`), then the m × m Schur
    complement; M is never formed and the cost per solve is linear in n. 3-D bodies'
    Euler-parameter blocks (singular) are shifted by their normalization rows,
    M_b + w ∇c∇cᵀ (`Model.normalization_shift`), which leaves the solution unchanged."""

    def resolve(self, model) -> RangeSpace:
        return self

    def dense_projection(self, model) -> bool:
        return False

    def solve_augmented(self, model, q, Cq, rhs, Qd, factors=None):
        # 3-D bodies: M + C_nᵀWC_n for the normalization rows C_n (positive definite) and
        # r + C_nᵀW(Q_d)_n; the same solution, since C_n q̈ = (Q_d)_n.
        shift = model.normalization_shift(q)
        if shift is not None:
            w, grad_c = shift
            k = w.shape[0]
            idx = model.bodies.index.array
            rhs = add_rows(rhs, idx, (w * Qd[:k])[:, None] * grad_c)
        solve_M = lambda B: model.mass_solve(q, B, factors or None, shift)  # noqa: E731
        return range_space.solve_augmented(solve_M, Cq, rhs, Qd,
                                           separate=constant_mass_and_jacobian(model))

    def mass_factors(self, model, reuse: bool):
        return model.mass_factors(lapack=True) if reuse else ()


class Auto(AbstractLinearSolver):
    """[`RangeSpace`][] for every model, alone or in a batch ([`sweep`][]): rigid bodies'
    blocks in closed form, mesh blocks by back substitution with the banded factor computed
    once at `init`, and the m × m Schur complement written out up to 4 × 4
    (`_linalg/small.py`), against one LU of the (n + m) augmented matrix: never slower on
    the rigid models, faster on the small ones, where the LU's call overhead dominates, and
    on meshes, where the banded factor keeps the cost linear in the mesh size. Under
    `jax.vmap` the dense path's LU is one LAPACK call per member, while the sparse path is
    array operations across the batch. Initialization of a model without a mesh keeps the
    dense KKT projection, which converges from far off the constraint manifold."""

    def resolve(self, model) -> RangeSpace:
        return RangeSpace()

    def dense_projection(self, model) -> bool:
        return not model.meshes


def constant_mass_and_jacobian(model) -> bool:
    """Meshes alone (a constant mass matrix) and a constant C_q (static)."""
    return model.bodies is None and model.n_constraints > 0 and model.constant_constraint_jacobian
