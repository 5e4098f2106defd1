"""Dense linear algebra for the two loops (small systems).

- `full_pivot_partition`: Gaussian elimination with full pivoting on C_q (section 4, step 1).
  Our own kernel because the partition is the point of it: the columns chosen as pivots are
  the dependent coordinates, the rest the independent ones; LAPACK's getrf pivots rows only.
- `solve_augmented`: eq. 5 (and eq. 11 with HHT) by a dense LU of the augmented matrix.
- `solve_once`: a solve that runs once per simulation (the initial projection), with no
  LAPACK call.
- `cholesky_inverse`: L⁻¹ of an SPD matrix's Cholesky factor, with no LAPACK call (the
  Newton matrices' mesh blocks and band chunks).
- `dependent_block_rcond`: a cheap conditioning indicator of the dependent block C_qd, used to
  decide when to re-partition.
- `independent_rows`: the numerical rank of C_q and a maximal set of independent equations
  (host-side NumPy, for the static decision on redundant constraints).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._thresholds import ASCENDING_BY_MASK_MAX
from . import small


@jax.jit  # traced once per shape: initialization calls it three times
def full_pivot_partition(Cq):
    """Partition the columns of C_q (m × n, m ≤ n) by Gaussian elimination with full pivoting.

    **Returns:** `(dep, ind, pivots)`: the m dependent column indices in pivot order, the
    n − m independent ones (ascending), and the absolute pivots (non-increasing for a
    well-posed problem; a pivot ≈ 0 means C_q is rank deficient). More equations than
    coordinates (m > n: redundant constraints) give pivots 0 for the rows beyond n.
    """
    m, n = Cq.shape
    if m == 0:  # an unconstrained system: every coordinate is independent
        return jnp.zeros(0, int), jnp.arange(n), jnp.zeros(0, Cq.dtype)
    if m > n:  # rank ≤ n < m; the partition is meaningless, report the deficiency
        dep, ind, piv = full_pivot_partition(Cq[:n])
        return dep, ind, jnp.concatenate([piv, jnp.zeros(m - n, Cq.dtype)])
    # The elimination never moves entries: the rows and columns already pivoted on are
    # masked out, and `pos_r`, `pos_c` track where each row and column would sit had they
    # been swapped into place, as in the textbook algorithm — whose tie-break, the first
    # maximum in row-major order of the permuted matrix, is kept: ties are common (joints'
    # unit entries) and decide the partition. Under `jax.vmap` (every step of every member
    # of a sweep: `repartition=EveryStep()`) swaps are scatters and gathers at traced
    # indices, which XLA:CPU runs member by member; masks and selects run across the batch.
    cols = np.arange(n)
    dtype = Cq.dtype

    def eliminate(k, carry):
        A, row_on, col_on, pos_r, pos_c, dep, pivots = carry
        score = jnp.where(row_on[:, None] & col_on[None, :], jnp.abs(A), -1.0)
        best = jnp.max(score)
        key = jnp.min(jnp.where(score == best, pos_r[:, None] * n + pos_c[None, :], m * n))
        i_at, j_at = pos_r == key // n, pos_c == key % n  # one-hot: the pivot's row, column
        row = jnp.sum(jnp.where(i_at[:, None], A, 0.0), axis=0)
        col = jnp.sum(jnp.where(j_at[None, :], A, 0.0), axis=1)
        pivot = jnp.sum(jnp.where(j_at, row, 0.0))
        safe = jnp.where(pivot == 0, 1.0, pivot)
        A = A - jnp.where(row_on & ~i_at, col / safe, 0.0)[:, None] * row[None, :]
        # the swaps k <-> i (rows) and k <-> j (columns), as positions
        i, j = key // n, key % n
        pos_r = jnp.where(pos_r == k, i, jnp.where(pos_r == i, k, pos_r))
        pos_c = jnp.where(pos_c == k, j, jnp.where(pos_c == j, k, pos_c))
        j_orig = jnp.sum(jnp.where(j_at, cols, 0))
        return (A, row_on & ~i_at, col_on & ~j_at, pos_r, pos_c, dep.at[k].set(j_orig),
                pivots.at[k].set(jnp.abs(pivot)))  # fmt: skip

    carry = (Cq, jnp.ones(m, bool), jnp.ones(n, bool), jnp.arange(m), jnp.arange(n),
             jnp.zeros(m, int), jnp.zeros(m, dtype))  # fmt: skip
    if m <= 8:  # written out: a loop's trips are thunks of their own
        for k in range(m):
            carry = eliminate(k, carry)
    else:
        carry = lax.fori_loop(0, m, eliminate, carry)
    _, _, col_on, _, _, dep, pivots = carry
    return dep, ascending(col_on, n - m), pivots





def ascending(mask, count):
    """The indices where `mask` (a 1-D boolean array with `count` true entries) holds, in
    ascending order: `jnp.nonzero(mask, size=count)` without a scatter — for short masks
    by ranks and selects (no sort: under vmap a sort runs member by member), else by a sort
    of n entries."""
    n = mask.shape[0]
    cols = np.arange(n)
    if n > ASCENDING_BY_MASK_MAX:
        return jnp.sort(jnp.where(mask, cols, n))[:count]
    rank = jnp.cumsum(mask) - 1
    hit = mask[None, :] & (rank[None, :] == np.arange(count)[:, None])  # (count, n)
    return jnp.sum(jnp.where(hit, cols, 0), axis=1)


def column_mask(index, n):
    """Boolean (n,): which of n columns `index` lists (any order)."""
    return jnp.any(index[:, None] == np.arange(n)[None, :], axis=0)


def dependent_block_rcond(B):
    """min |u_kk| / max |u_kk| of the partially pivoted LU of B (m × m): ≈ 0 when singular."""
    if B.shape[0] == 0:
        return jnp.ones((), B.dtype)
    if B.shape[0] <= small.UNROLL_MAX:  # made at every step: written out, no LAPACK call
        d = small.lu_diagonal(B)
    else:
        d = jnp.abs(jnp.diag(jax.scipy.linalg.lu_factor(B)[0]))
    return jnp.min(d) / jnp.maximum(jnp.max(d), jnp.finfo(B.dtype).tiny)


def solve_augmented(M, Cq, rhs_q, rhs_c):
    """Solve  [[M, C_qᵀ], [C_q, 0]] [q̈; μ] = [rhs_q; rhs_c]  (eq. 5) densely."""
    n, m = M.shape[0], Cq.shape[0]
    A = jnp.block([[M, Cq.T], [Cq, jnp.zeros((m, m), M.dtype)]])
    x = small.solve(A, jnp.concatenate([rhs_q, rhs_c]))
    return x[:n], x[n:]


def solve_once(A, b):
    """Solve A x = b (A n × n, b (n,) or (n, r)) by Gaussian elimination with partial
    pivoting in a `lax.fori_loop` over the columns: LAPACK's getrf's algorithm, unblocked.

    For solves that run once per simulation, up to a few hundred unknowns: a program with
    no LAPACK call is loaded by a new process without SciPy's LAPACK (a few tenths of a
    second, `_programs`), and the loop compiles to the same few operations for any n,
    where `small.solve` writes out n² of them. A singular A gives non-finite entries."""
    n = A.shape[0]
    vector = b.ndim == 1
    B = b[:, None] if vector else b
    dtype = jnp.result_type(A, B)
    M = jnp.concatenate([A.astype(dtype), B.astype(dtype)], axis=1)
    rows = jnp.arange(n)

    def eliminate(k, M):
        p = jnp.argmax(jnp.where(rows >= k, jnp.abs(M[:, k]), -1.0))
        row_k, row_p = M[k], M[p]
        M = M.at[k].set(row_p).at[p].set(row_k)
        factors = jnp.where(rows > k, M[:, k] / M[k, k], 0.0)
        return M - factors[:, None] * M[k][None, :]

    M = lax.fori_loop(0, n, eliminate, M)
    U, Y = M[:, :n], M[:, n:]

    def substitute(i, X):  # rows n-1, ..., 0; the rows of X not yet solved are zero
        k = n - 1 - i
        return X.at[k].set((Y[k] - U[k] @ X) / U[k, k])

    X = lax.fori_loop(0, n, substitute, jnp.zeros_like(Y))
    return X[:, 0] if vector else X


def cholesky_inverse(A, lapack: bool = False):
    """L⁻¹ for the Cholesky factor L (A = L Lᵀ, lower) of an SPD matrix A (s × s), by
    symmetric elimination on [A | I] in a `lax.fori_loop` over the rows: row k divided by
    the square root of its pivot makes the left half Lᵀ and the right half L⁻¹ (the
    elimination's lower-triangular multiplier E has E A = Lᵀ, so E = L⁻¹).

    Our own kernel, not LAPACK's potrf and trsm: XLA:CPU runs a while loop with no custom
    call as one compiled kernel (`SMALL_LOOP_BYTES`, `tlismni_jax/__init__.py`), and a
    LAPACK call anywhere inside the outer or the time loop keeps every operation of those
    loops a separately dispatched kernel. The loop itself is small enough to be one
    kernel wherever it runs. Unpivoted, as potrf: an A that is not positive definite gives
    non-finite entries, which the loops' finiteness checks report.

    `lapack`: potrf and trsm instead, for a factor computed once outside every loop (the
    mass matrices' at `init`, a program compiled without LLVM's optimizations, where the
    elimination loop runs as unoptimized scalar code: 1.9 of the 256-element cable's
    3.4 ms)."""
    if lapack:
        eye = jnp.eye(A.shape[0], dtype=A.dtype)
        return jax.scipy.linalg.solve_triangular(jnp.linalg.cholesky(A), eye, lower=True)
    s = A.shape[0]
    rows = jnp.arange(s)
    M = jnp.concatenate([A, jnp.eye(s, dtype=A.dtype)], axis=1)

    def eliminate(k, M):
        row = M[k] / jnp.sqrt(M[k, k])
        factors = jnp.where(rows > k, M[:, k] / M[k, k], 0.0)
        return (M - factors[:, None] * M[k][None, :]).at[k].set(row)

    return lax.fori_loop(0, s, eliminate, M)[:, s:]


def solve_dependent(B, rhs):
    """Solve C_qd x = rhs for the dependent components (eqs. 9 and 10 with I_in eliminated);
    written out for a block of up to `small.UNROLL_MAX` rows (`small.solve`)."""
    return small.solve(B, rhs)


def independent_rows(Cq, rank_tol, first=0):
    """A maximal set of linearly independent rows of C_q (m × n, any shape), by Gaussian
    elimination with full pivoting on concrete values (NumPy; a static decision, never
    traced). Elimination stops when the largest remaining entry is ≤ `rank_tol` times the
    first pivot — the test `TLISMNI.init` applies to the pivots of `full_pivot_partition`.

    The first `first` rows are eliminated first (each pivot is chosen among them while any
    is left), so that they are kept whenever they are independent of each other: the
    Euler-parameter normalizations, which `Model.normalization_shift` expects first. Ties
    (pivots equal to 1e-10) go to the row listed first, so of equally good equations the
    later ones are the ones left out.

    **Returns:** `(rows, pivots)`: the kept row indices (ascending; their number is the
    numerical rank) and the absolute pivots in elimination order.
    """
    A = np.array(Cq, dtype=float, copy=True)
    m, n = A.shape
    perm = np.arange(m)
    pivots: list[float] = []
    k, first = 0, min(first, m)
    while k < min(m, n):
        hi = first if k < first else m  # the priority rows first
        block = np.abs(A[k:hi, k:])
        # Among entries tied with the largest to 1e-10 (a symmetric mechanism's C_q has many
        # equal ones), the one of the earliest original row, then column: a choice that the
        # last bits of C_q (another compiler's rounding) cannot flip.
        tied = np.argwhere(block >= (1 - 1e-10) * block.max())
        i, j = tied[np.lexsort((tied[:, 1], perm[k + tied[:, 0]]))[0]]
        i, j = i + k, j + k
        p = abs(A[i, j])
        if p == 0 or (pivots and p <= rank_tol * pivots[0]):
            if k < first:  # a dependent priority row: go on with all rows
                first = k
                continue
            break
        A[[k, i]] = A[[i, k]]
        perm[[k, i]] = perm[[i, k]]
        A[:, [k, j]] = A[:, [j, k]]
        A[k + 1:, k:] -= np.outer(A[k + 1:, k] / A[k, k], A[k, k:])
        pivots.append(p)
        k += 1
    return np.sort(perm[:k]), np.array(pivots)
