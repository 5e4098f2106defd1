"""The Newton matrix of the outer loop, M + c_K K + c_D D, and its solves.

The paper's outer loop is the fixed point a = G(a) of the independent accelerations a = q̈_i
(one outer iteration, steps 3–6). Newton's method on F(a) = a − G(a) needs (I − G_a)⁻¹; with

    G_a da = [S(−K̃ B da)]_i,   K̃ = c_K K + c_D D,   c_K = (1+α)βh²,  c_D = (1+α)γh,

where S solves eq. 5 with zero constraint right-hand side, B = [I; −C_qd⁻¹C_qi] maps
independent increments to full ones, K = −∂(Q − C_qᵀλ)/∂q (the tangent stiffness, with the
constraint forces' curvature) and D = −∂Q/∂q̇, the Newton correction Δ (C_qΔ = 0, Δ_i the
step in a) for the residual r = G(a) − a is, with ρ = B r,

    [[M + K̃, C_qᵀ], [C_q, 0]] [z; μ] = [K̃ ρ; 0],      Δ = ρ − z.

(Substitute Δ = B Δ_i into (I − G_a)Δ_i = r: Δ + S(K̃Δ) = ρ, and write z = S(K̃Δ); c_K and
c_D are the integrator's, `AbstractNewmarkFamily.newton_coefficients`.) This is
the Newton matrix of implicit structural dynamics, M + βh²K + γhD, bordered by the
constraints; the terms dropped are those of the velocity-level constraint derivatives
(O(h) relative to what is kept), so the iteration converges superlinearly in practice.

K̃ρ is one forward-mode product (exact, every coupling included), except that a mesh whose
block is dense, undamped and in physical coordinates (`_block_applied`) applies its element
stiffness as the matrix the assembly formed (K̃ = c_K K there, kept in `NewtonMatrix.stiffness`)
and the product runs over the other forces only: the same K̃ρ to round-off, for one matrix
product instead of a forward-mode pass through the element forces. The matrix M + K̃ is
assembled where the solve needs it:

- dense path: by `jax.jacfwd` (n directions), factored by LU — exact;
- sparse path: block diagonal in the blocks of `Model.mass_solve` — each mesh's element
  tangent stiffness and damping matrices by autodiff of the energy densities at the
  quadrature points (`ANCFMesh._element_hessians`), scattered into the mesh's band
  (`ANCFMesh.newton_band`) and factored in chunks (`banded.factor`)
  (a mesh of at most `DENSE_BLOCK_MAX` coordinates as the inverse of its dense Cholesky
  factor instead, `dense.cholesky_inverse`); the rigid bodies' blocks keep M_b. Couplings
  between blocks (joints' curvature, springs between bodies) enter only through K̃ρ: a
  quasi-Newton iteration whose contraction is set by those couplings, not by the element
  stiffness that limits the fixed point.

The 3-D bodies' Euler-parameter blocks are shifted by their normalization rows as in
`Model.normalization_shift`; with a zero constraint right-hand side the solution is unchanged.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from .._linalg import banded, dense, range_space, small
from .._system import kinematics as kin
from .._thresholds import DENSE_BLOCK_MAX, OPERATOR_MAX
from .linear_solver import Dense


def _dense_block(mesh) -> bool:
    return mesh.n_coordinates <= DENSE_BLOCK_MAX


def _block_applied(mesh) -> bool:
    """Whether the correction applies this mesh's K̃ as the assembled block: dense, physical
    coordinates, no damping (the band leaves out the damping force's dependence on q, which
    the forward-mode product includes)."""
    return _dense_block(mesh) and not mesh.cholesky and mesh.damping is None


class NewtonMatrix(eqx.Module):
    """A factored Newton matrix M + K̃ (shifted on the Euler-parameter blocks).

    Dense path: `lu`, `piv` of the n × n matrix. Sparse path: `bodies` (the shifted body
    blocks, or None) and `bands` (per mesh, the Cholesky factor of M + K̃ in its physical
    nodal coordinates: chunked, `banded.factor`, or for a mesh of at most `DENSE_BLOCK_MAX`
    coordinates the inverse L⁻¹ of its dense factor); `stiffness` (per mesh, its dense K̃ block where
    `_block_applied`, else None). `operator`: modified Newton's whole correction r ↦ Δ_i as
    an (n − m) × (n − m) matrix where `with_operator` formed it (the matrix then holds it
    alone), else None. `constrained`: where `with_operator` kept it for a constant C_q,
    ((M + K̃)⁻¹C_qᵀ, the Schur complement C_q(M + K̃)⁻¹C_qᵀ), else None.
    """

    lu: jax.Array | None = None
    piv: jax.Array | None = None
    bodies: jax.Array | None = None
    bands: tuple = ()
    stiffness: tuple = ()
    operator: jax.Array | None = None
    constrained: tuple | None = None


def _reaction_force(model, t, lam, internal=None):
    """F(q, q̇) = Q − C_qᵀλ with C_qᵀλ as a vector–Jacobian product (no m × n Jacobian);
    `internal` as in `Model.generalized_forces`."""

    def F(q, qd):
        Q = model.generalized_forces(t, q, qd, internal=internal)
        if not model.n_constraints:
            return Q
        _, vjp = jax.vjp(lambda x: model.constraints(x, t), q)
        return Q - vjp(lam)[0]

    return F


def apply_stiffness(model, t, q, qd, lam, c_k, c_d, v, nm: NewtonMatrix | None = None):
    """K̃ v = −(c_K ∂F/∂q + c_D ∂F/∂q̇) v, one forward-mode product; with `nm`, the meshes
    whose K̃ blocks it holds apply them and the product covers the other forces."""
    blocks = () if nm is None else nm.stiffness
    out = jnp.zeros_like(v)
    internal = None
    if any(S is not None for S in blocks):
        internal = tuple(S is None for S in blocks)
        for m, S in zip(model.meshes, blocks, strict=True):
            if S is not None:
                idx = m.index.array.reshape(-1)
                out = out.at[idx].add(S @ v[idx])
    F = _reaction_force(model, t, lam, internal)
    return out - jax.jvp(F, (q, qd), (c_k * v, c_d * v))[1]


def _euler_shift_dense(model, q, A):
    shift = model.normalization_shift(q)
    if shift is None:
        return A
    w, grad_c = shift
    idx = model.bodies.index.array
    blocks = w[:, None, None] * grad_c[:, :, None] * grad_c[:, None, :]
    return A.at[idx[:, :, None], idx[:, None, :]].add(blocks)


def constants(model, linear_solver, dep=None, ind=None) -> dict:
    """What `assemble` and `with_operator` take from the model alone (each mesh's
    `ANCFMesh.newton_constants` or, with point maps, its dense mass; where
    `_operator_applies`, the dense M and, given the partition, B and M B): computed once
    outside the outer loop, and passed in, so that a matrix refreshed inside a conditional
    branch does not recompute it (XLA moves loop invariants out of loops, not out of
    conditionals)."""
    if isinstance(linear_solver, Dense):
        return {}
    meshes = []
    for m in model.meshes:
        # (a mesh with point maps is assembled from them, `newton_dense`, where dense)
        mapped = m.point_maps is not None and not m.cholesky and _dense_block(m)
        mc = {} if mapped else m.newton_constants()
        if _dense_block(m):
            mc["dense_mass"] = m.mass_matrix()
        meshes.append(mc)
    out = dict(meshes=tuple(meshes))
    if _operator_applies(model):
        out["mass"] = model.mass_matrix(model.q0)  # constant: meshes alone
        if dep is not None:  # and so are B (C_q is constant) and M B
            Cq = kin.constraint_jacobian(model, model.q0, jnp.zeros((), model.q0.dtype))
            out["B"] = _lift_matrix(Cq, dep, ind)
            out["MB"] = out["mass"] @ out["B"]
    return out


def assemble(model, linear_solver, t, q, qd, lam, Cq, c_k, c_d, consts=None) -> NewtonMatrix:
    """Form and factor M + K̃ for `linear_solver` (resolved: [`Dense`][] or [`RangeSpace`][]);
    `consts` from `constants` (computed here if not given). (c_K, c_D) are the integrator's
    `AbstractNewmarkFamily.newton_coefficients`."""
    if isinstance(linear_solver, Dense):
        F = _reaction_force(model, t, lam)
        n = q.shape[0]
        J = jax.jacfwd(lambda s: -F(q + c_k * s, qd + c_d * s))(jnp.zeros(n, q.dtype))
        A = _euler_shift_dense(model, q, model.mass_matrix(q) + J)
        lu, piv = jsl.lu_factor(A)
        return NewtonMatrix(lu=lu, piv=piv)
    bodies = None
    if model.bodies is not None:
        bodies = model.bodies.mass_blocks(q)
        shift = model.normalization_shift(q)
        if shift is not None:
            w, grad_c = shift
            bodies = bodies + w[:, None, None] * grad_c[:, :, None] * grad_c[:, None, :]
    bands, stiffness = [], []
    mesh_consts = (consts or constants(model, linear_solver))["meshes"]
    for m, mc in zip(model.meshes, mesh_consts, strict=True):
        idx = m.index.array.reshape(-1)
        if _dense_block(m):
            K = m.newton_dense(q[idx], c_k, c_d, constants=mc)
            bands.append(dense.cholesky_inverse(K + mc["dense_mass"]))
            stiffness.append(K if _block_applied(m) else None)
            continue
        bands.append(banded.factor(m.newton_band(q[idx], qd[idx], c_k, c_d, constants=mc)))
        stiffness.append(None)
    return NewtonMatrix(bodies=bodies, bands=tuple(bands), stiffness=tuple(stiffness))


def _solve_matrix(model, nm: NewtonMatrix, B):
    """(M + K̃)⁻¹ B for B of shape (n, r)."""
    if nm.lu is not None:
        return jsl.lu_solve((nm.lu, nm.piv), B)
    X = jnp.zeros_like(B)
    if nm.bodies is not None:
        idx = model.bodies.index.array
        X = X.at[idx].set(jnp.linalg.solve(nm.bodies, B[idx]))
    for m, L in zip(model.meshes, nm.bands, strict=True):
        idx = m.index.array.reshape(-1)
        Bm = B[idx]
        d, r = m.element.dim, B.shape[1]
        if m.cholesky:  # stored p = (Lᵀ⊗I)e: (M+K̃)_p⁻¹ = (Lᵀ⊗I)(M+K̃)_e⁻¹(L⊗I)
            Lm = m.cholesky_factor()
            Bm = _matmul_lower(Lm, Bm.reshape(m.n_scalar, d * r)).reshape(-1, r)
        Xm = L.T @ (L @ Bm) if _dense_block(m) else banded.solve_factored(L, Bm)
        if m.cholesky:
            Xm = banded.matmul_upper(Lm, Xm.reshape(m.n_scalar, d * r)).reshape(-1, r)
        X = X.at[idx].set(Xm)
    return X


def _matmul_lower(L, x):
    """L x for a lower band factor L; x (n, r)."""
    n, w = L.shape
    i = jnp.arange(n)[:, None]
    k = jnp.arange(w)[None, :]
    behind = jnp.where((i - k >= 0)[..., None], x[jnp.clip(i - k, 0, n - 1)], 0.0)  # (n, w, r)
    return jnp.sum(L[..., None] * behind, axis=1)


def _lift(Cq, dep, ind, r):
    """ρ = B r: the full increment of the independent increment r that keeps C_q ρ = 0."""
    rho = jnp.zeros(Cq.shape[1], r.dtype).at[ind].set(r, unique_indices=True)
    if dep.shape[0]:
        rho_d = small.solve(Cq[:, dep], -Cq[:, ind] @ r)
        rho = rho.at[dep].set(rho_d, unique_indices=True)
    return rho


def _lift_matrix(Cq, dep, ind):
    """B = [I; −C_qd⁻¹C_qi] (n × (n − m), rows in coordinate order): `_lift` as a matrix."""
    n, n_ind = Cq.shape[1], ind.shape[0]
    B = jnp.zeros((n, n_ind), Cq.dtype).at[ind].set(jnp.eye(n_ind, dtype=Cq.dtype),
                                                     unique_indices=True)  # fmt: skip
    if Cq.shape[0]:
        B = B.at[dep].set(small.solve(Cq[:, dep], -Cq[:, ind]), unique_indices=True)
    return B


def _mass_times(model, q, v):
    """M(q) v block by block, M never formed: each body's block, each mesh's constant
    m ⊗ I_d (a dense product up to `DENSE_BLOCK_MAX` coordinates, a band product with the
    scalar mass band above: no scatter of element contributions), the identity in Cholesky
    coordinates."""
    out = jnp.zeros_like(v)
    if model.bodies is not None:
        idx = model.bodies.index.array
        out = out.at[idx].set(jnp.einsum("bij,bj->bi", model.bodies.mass_blocks(q), v[idx]))
    for m in model.meshes:
        idx = m.index.array.reshape(-1)
        if m.cholesky:
            Mv = v[idx]
        elif _dense_block(m):
            Mv = m.mass_matrix().astype(v.dtype) @ v[idx]
        else:  # m ⊗ I_d on the rows of scalar unknowns (coordinates ordered slot-major)
            V = v[idx].reshape(m.n_scalar, m.element.dim)
            Mv = banded.matmul_symmetric(m.mass_band().astype(v.dtype), V).reshape(-1)
        out = out.at[idx].set(Mv)
    return out


def _no_other_stiffness(model) -> bool:
    """Whether every stiffness is in the sparse path's matrix (static): meshes alone, no
    force elements, an affine C (so C_qqᵀλ = 0)."""
    return model.bodies is None and not model.forces and model.constant_constraint_jacobian


def _other_stiffness(model, t, q, qd, lam, c_k, c_d, v):
    """K̃_o v: the stiffness of every force the sparse path's matrix leaves out (all but the
    meshes' elastic and damping forces: the rigid bodies' forces, force elements, the
    joints' curvature C_qqᵀλ), one forward-mode product; exactly zero, and skipped, for a
    model of meshes alone with an affine C and no force elements (gravity is linear in the
    nodal coordinates)."""
    if _no_other_stiffness(model):
        return jnp.zeros_like(v)
    internal = (False,) * len(model.meshes) if model.meshes else None
    F = _reaction_force(model, t, lam, internal)
    return -jax.jvp(F, (q, qd), (c_k * v, c_d * v))[1]





def _operator_applies(model) -> bool:
    """Whether modified Newton's correction is a constant linear map of r while its matrix is
    kept: C_q constant (so B is), no stiffness outside the matrix (`_other_stiffness` zero),
    and a system small enough for an (n − m) × (n − m) matrix."""
    return model.n_coordinates <= OPERATOR_MAX and _no_other_stiffness(model)


def with_operator(model, nm: NewtonMatrix, q, Cq, dep, ind, consts=None) -> NewtonMatrix:
    """`nm` with `operator` = the matrix of r ↦ `kept_correction` where `_operator_applies`
    (else `nm`, with `constrained` for a constant C_q on the sparse path): the correction is
    then one matrix–vector product. Made once per
    kept matrix as matrix operations: M B for B = ρ(I) (n × (n − m); from `consts` when
    given, C_q being constant), the solves with n − m + m right-hand sides, the m × m Schur
    complement."""
    if not _operator_applies(model):
        if nm.lu is not None or not Cq.shape[0] or not model.constant_constraint_jacobian:
            return nm
        # C_q constant: a kept correction then needs one solve, not 1 + m.
        Y = _solve_matrix(model, nm, Cq.T)
        return dataclasses.replace(nm, constrained=(Y, Cq @ Y))
    n_ind, m = ind.shape[0], Cq.shape[0]
    if consts is not None and "MB" in consts:
        MB = consts["MB"]
    else:
        MB = model.mass_matrix(q) @ _lift_matrix(Cq, dep, ind)
    X = _solve_matrix(model, nm, jnp.concatenate([MB, Cq.T], axis=1))
    x, Y = X[:, :n_ind], X[:, n_ind:]
    if m:
        x = x - Y @ small.solve(Cq @ Y, Cq @ x)
    # The operator is all a kept correction reads: the factor is not carried along (the
    # outer and time loops copy what they carry).
    return NewtonMatrix(operator=x[ind])


def kept_correction(model, nm: NewtonMatrix, t, q, qd, lam, Cq, dep, ind, r, c_k, c_d):
    """The Newton step Δ_i for the residual r with a kept matrix Â = M + K̃_Â (modified
    Newton): with ρ = B r,

        [[Â, C_qᵀ], [C_q, 0]] [Δ; ·] = [M ρ − K̃_o ρ; 0],

    K̃_o the stiffness Â leaves out (`_other_stiffness`; none on the dense path). With Â at
    the current iterate this is `correction` rearranged (Δ = ρ − Â⁻¹(K̃_Â + K̃_o)ρ =
    Â⁻¹(Mρ − K̃_oρ)), the same step; with Â kept from an earlier iterate (or step) the
    iteration's error contracts by Â⁻¹(Â − A) — the matrix's relative staleness — where
    `correction`'s contracts by Â⁻¹(Â − A)M⁻¹K̃, amplified by βh²ω²_max (10⁴ and more on a
    stiff mesh). So a matrix can be kept across steps, and the correction needs no
    forward-mode pass through the element forces: back substitution, M ρ, and K̃_o ρ where
    the model has such forces."""
    if nm.operator is not None:
        return nm.operator @ r
    rho = _lift(Cq, dep, ind, r)
    rhs = _mass_times(model, q, rho)
    if nm.lu is None:
        rhs = rhs - _other_stiffness(model, t, q, qd, lam, c_k, c_d, rho)
    if nm.constrained is not None:
        Y, S = nm.constrained
        x = _solve_matrix(model, nm, rhs[:, None])[:, 0]
        return (x - Y @ small.solve(S, Cq @ x))[ind]
    x, _ = range_space.solve_augmented(lambda B: _solve_matrix(model, nm, B), Cq, rhs,
                                       jnp.zeros(Cq.shape[0], r.dtype))  # fmt: skip
    return x[ind]


def correction(model, nm: NewtonMatrix, Cq, dep, ind, r, Kv):
    """The Newton step Δ_i for the residual r = G(a) − a (see the module docstring), given
    `Kv(ρ)` = K̃ρ."""
    rho = _lift(Cq, dep, ind, r)
    rhs = Kv(rho)
    z, _ = range_space.solve_augmented(lambda B: _solve_matrix(model, nm, B), Cq, rhs,
                                       jnp.zeros(Cq.shape[0], r.dtype))  # fmt: skip
    return (rho - z)[ind]
