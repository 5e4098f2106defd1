"""Linear algebra of tiny matrices, written out entry by entry.

The two loops solve many tiny systems: the dependent block C_qd of eqs. 9–10 is m × m (4 for
the seed's 3-D pendulum, 2 or 3 for the flexible pendulums), so is the Schur complement of
the sparse path of eq. 5, and the reference Jacobians of ANCF elements are 2 × 2 or 3 × 3.
A LAPACK call for each costs about a microsecond of overhead — and under `jax.vmap` (a
sweep) it stays one call per member, while these written-out forms are elementwise
operations on scalars that XLA fuses into one loop across the batch.

`solve` writes out the elimination up to `UNROLL_MAX` unknowns, where that beats the LAPACK
call alone and batched, and calls LAPACK above, where the written-out elimination's O(n³)
scalar operations outweigh the call's overhead and take far longer to compile.
`matmul` is the product of tiny matrices as elementwise operations, for the same reason.
"""

from __future__ import annotations

import jax.numpy as jnp

from .._thresholds import SMALL_UNROLL_MAX as UNROLL_MAX


def matmul(a, b):
    """a @ b for tiny matrices or vectors (1-D or 2-D operands), as a sum of elementwise
    products over the (short) contraction axis, unrolled. XLA:CPU runs each `dot_general`
    or `reduce` as its own call to a library kernel (or a naive loop for batched operands);
    under `jax.vmap` and forward-mode tangents — the shape-function products of ANCF
    elements, at every quadrature point of every element of every member of a sweep —
    those calls dominated the run (an 8-element cable swept at B = 256: 4 such dots were
    46% of it). Elementwise products and adds fuse with their neighbours into one loop."""
    a2 = a[None, :] if a.ndim == 1 else a
    b2 = b[:, None] if b.ndim == 1 else b
    out = a2[:, 0, None] * b2[None, 0, :]
    for k in range(1, a2.shape[1]):
        out = out + a2[:, k, None] * b2[None, k, :]
    if a.ndim == 1:
        out = out[0]
    if b.ndim == 1:
        out = out[..., 0]
    return out


def inner(a, b):
    """Σ_k a[..., k] b[..., k] over a short last axis (2–4: a point's coordinates, an Euler
    parameter vector), written out. A `reduce` over so short an axis is its own XLA:CPU
    kernel call (under `jax.vmap`: the cable's |r_x|² at every quadrature point was a tenth
    of an 8-element cable's swept step); the written-out sum fuses with its neighbours."""
    out = a[..., 0] * b[..., 0]
    for k in range(1, a.shape[-1]):
        out = out + a[..., k] * b[..., k]
    return out


def det(A):
    """det A of a 2 × 2 or 3 × 3 matrix, written out."""
    if A.shape == (2, 2):
        return A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    return jnp.dot(A[0], jnp.cross(A[1], A[2]))


def inv(A):
    """A⁻¹ of a 2 × 2 or 3 × 3 matrix by its adjugate (for well-conditioned matrices: the
    reference Jacobians of ANCF elements, rigid bodies' inertia tensors)."""
    if A.shape == (2, 2):
        adj = jnp.array([[A[1, 1], -A[0, 1]], [-A[1, 0], A[0, 0]]])
        return adj / det(A)
    # rows of A⁻¹ · det A are the cross products of A's columns
    c0, c1, c2 = A[:, 0], A[:, 1], A[:, 2]
    return jnp.stack([jnp.cross(c1, c2), jnp.cross(c2, c0), jnp.cross(c0, c1)]) / det(A)


def solve(A, b):
    """Solve A x = b (A n × n, b (n,) or (n, r)): Gaussian elimination with partial pivoting
    written out on scalars for n ≤ `UNROLL_MAX`, `jnp.linalg.solve` (LAPACK getrf/getrs)
    above. For n = 2, Cramer's rule x = adj(A) b / det A as array expressions, which XLA
    fuses into a few kernels where the scalar elimination (its pivot selects, divisions
    and stacks) was a dozen; for 2 × 2 systems Cramer's rule is forward stable (Higham,
    *Accuracy and Stability of Numerical Algorithms*, §1.10.1), as the tests check against
    LAPACK. Differentiable (the written-out form by autodiff of its arithmetic). A singular
    A gives non-finite entries, as LAPACK's does, for the loops' finiteness checks."""
    n = A.shape[0]
    if n == 0:
        return b
    if n > UNROLL_MAX:
        return jnp.linalg.solve(A, b)
    vector = b.ndim == 1
    B = b[:, None] if vector else b
    r = B.shape[1]
    dtype = jnp.result_type(A, B)
    A, B = A.astype(dtype), B.astype(dtype)
    if n == 2:
        adj = jnp.stack([jnp.stack([A[1, 1], -A[0, 1]]), jnp.stack([-A[1, 0], A[0, 0]])])
        X = (adj[:, 0, None] * B[None, 0, :] + adj[:, 1, None] * B[None, 1, :]) / det(A)
        return X[:, 0] if vector else X
    # rows[i] = [a_i0, ..., a_i(n-1), b_i0, ..., b_i(r-1)] as scalars; columns left of the
    # diagonal are dropped as they are eliminated.
    rows = [[A[i, j] for j in range(n)] + [B[i, j] for j in range(r)] for i in range(n)]
    for k in range(n - 1):
        # Partial pivoting: each lower row trades places with row k when its entry in
        # column k is larger, so row k ends with the largest |a_ik|, i ≥ k.
        for i in range(k + 1, n):
            swap = jnp.abs(rows[i][k]) > jnp.abs(rows[k][k])
            top = [jnp.where(swap, x, y) for x, y in zip(rows[i][k:], rows[k][k:], strict=True)]
            low = [jnp.where(swap, y, x) for x, y in zip(rows[i][k:], rows[k][k:], strict=True)]
            rows[k], rows[i] = rows[k][:k] + top, rows[i][:k] + low
        for i in range(k + 1, n):
            f = rows[i][k] / rows[k][k]
            rows[i] = rows[i][: k + 1] + [
                x - f * y for x, y in zip(rows[i][k + 1 :], rows[k][k + 1 :], strict=True)
            ]
    # Back substitution.
    X = [[None] * r for _ in range(n)]
    for i in range(n - 1, -1, -1):
        for c in range(r):
            s = rows[i][n + c]
            for j in range(i + 1, n):
                s = s - rows[i][j] * X[j][c]
            X[i][c] = s / rows[i][i]
    X = jnp.stack([jnp.stack(x) for x in X])
    return X[:, 0] if vector else X


def lu_diagonal(A):
    """|u_kk| of the LU factorization with partial pivoting of A (n × n, n ≤ `UNROLL_MAX`),
    pivoted as LAPACK's getrf (the first largest |a_ik|, i ≥ k, swapped with row k), written
    out on scalars."""
    n = A.shape[0]
    rows = [[A[i, j] for j in range(n)] for i in range(n)]
    diag = []
    for k in range(n):
        # the pivot row p: the first largest |a_ik| (a strict comparison keeps the first)
        p, best = jnp.array(k), jnp.abs(rows[k][k])
        for i in range(k + 1, n):
            take = jnp.abs(rows[i][k]) > best
            p, best = jnp.where(take, i, p), jnp.where(take, jnp.abs(rows[i][k]), best)
        top = list(rows[k][k:])
        for i in range(k + 1, n):  # swap rows k and p
            at = p == i
            top = [jnp.where(at, x, y) for x, y in zip(rows[i][k:], top, strict=True)]
            rows[i] = rows[i][:k] + [jnp.where(at, y, x)
                                     for x, y in zip(rows[i][k:], rows[k][k:], strict=True)]
        rows[k] = rows[k][:k] + top
        diag.append(jnp.abs(top[0]))
        # a zero pivot (the column is zero from row k down) eliminates nothing, as getrf
        pivot = jnp.where(top[0] == 0, jnp.ones_like(top[0]), top[0])
        for i in range(k + 1, n):
            f = rows[i][k] / pivot
            rows[i] = rows[i][: k + 1] + [x - f * y for x, y in
                                          zip(rows[i][k + 1:], top[1:], strict=True)]
    return jnp.stack(diag)

