"""Banded Cholesky factorization and triangular solves, in JAX (the sparse path of eq. 5).

Our own kernel, because JAX has none: `jax.scipy.linalg` has no banded solver, and
`jax.experimental.sparse.linalg.spsolve` neither vmaps nor runs natively on the CPU. The ANCF
scalar mass matrix m of a mesh (M = m ⊗ I) is symmetric positive definite and banded with
half-bandwidth b = 2·slots − 1 in node order, so it factors in O(N b²) and solves in O(N b)
— linear in the number of elements — and, being constant, it factors once per simulation.

Storage is LAPACK's lower band form: `band[i, k] = A[i, i − k]` for k = 0 … b (the entries
outside the matrix, k > i, must be zero). The loops are `lax.scan`s over rows carrying a
window of the last b rows, so everything here is jit-able, vmap-able and differentiable
(forward and reverse mode, through the scans). The substitutions' scans are unrolled
(`UNROLL`): each trip of a loop is a few XLA:CPU thunks.
"""

from __future__ import annotations

import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax import lax

from .._thresholds import BAND_DENSE_MAX as DENSE_MAX
from .._thresholds import BAND_UNROLL as UNROLL
from .._thresholds import BAND_UNROLL_ALL_MAX as UNROLL_ALL_MAX


def factor(band):
    """What `solve_factored` needs to solve with the SPD band matrix `band`: its band
    Cholesky factor, or for at most `DENSE_MAX` rows its dense inverse."""
    if band.shape[0] > DENSE_MAX:
        return cholesky(band)
    A = to_dense(band)
    return jsl.cho_solve(jsl.cho_factor(A, lower=True), jnp.eye(A.shape[0], dtype=A.dtype))


def solve_factored(F, rhs):
    """Solve A x = rhs with F = `factor(A's band)`; rhs (n,) or (n, r)."""
    if F.shape[0] > DENSE_MAX:
        return solve(F, rhs)
    return F @ rhs


def _unroll(n):
    return n if n <= UNROLL_ALL_MAX else UNROLL


def to_band(A, b: int):
    """Lower band storage of a dense symmetric matrix (for tests and small models)."""
    n = A.shape[0]
    i = np.arange(n)[:, None]
    k = np.arange(b + 1)[None, :]
    j = i - k
    return jnp.where(j >= 0, A[i, np.clip(j, 0, n - 1)], 0.0)


def to_dense(band):
    """The dense symmetric matrix of a band-stored one: one gather at static indices (for
    small blocks, `_integrator/newton.py`)."""
    n, w = band.shape
    i = np.arange(n)[:, None]
    j = np.arange(n)[None, :]
    lo, off = np.maximum(i, j), np.abs(i - j)
    inside = off < w
    return jnp.where(inside, band[lo, np.where(inside, off, 0)], 0.0)


def from_band(band):
    """The dense lower-triangular matrix of a band-stored one (for tests and small models)."""
    n, w = band.shape
    i = np.arange(n)[:, None]
    k = np.arange(w)[None, :]
    j = i - k
    rows, cols = np.broadcast_to(i, j.shape)[j >= 0], j[j >= 0]
    return jnp.zeros((n, n), band.dtype).at[rows, cols].set(band[j >= 0])


def cholesky(band):
    """The lower Cholesky factor L (A = L Lᵀ) of an SPD band matrix, in band storage."""
    n, w = band.shape
    b = w - 1
    dtype = band.dtype
    if b == 0:  # diagonal
        return jnp.sqrt(band)
    # window[r] holds row i − b + r of L in band storage; rows before 0 are the identity's,
    # so that the (zero) entries of A outside the matrix give zero entries of L.
    window0 = jnp.zeros((b, w), dtype).at[:, 0].set(1.0)

    def row(window, a_row):
        new = jnp.zeros(w, dtype)
        for k in range(b, 0, -1):  # L[i, i−k] for k = b … 1, left to right
            # Σ over l = i−b … j−1 of L[i, l] L[j, l], j = i − k. L[i, l] is new[i − l];
            # L[j, l] is window row (b − k) at offset j − l.
            m = b - k  # number of earlier columns in the band of row i left of j
            s = jnp.dot(new[k + 1 : k + 1 + m][::-1], window[b - k, 1 : 1 + m][::-1]) if m else 0.0
            new = new.at[k].set((a_row[k] - s) / window[b - k, 0])
        d = a_row[0] - jnp.sum(new[1:] ** 2)
        new = new.at[0].set(jnp.sqrt(d))
        return jnp.concatenate([window[1:], new[None]]), new

    _, L = lax.scan(row, window0, band)
    return L


def _diag(L, rhs):
    """L's diagonal, broadcast against the rows of rhs ((n,) or (n, r))."""
    return L[:, 0].reshape((-1,) + (1,) * (rhs.ndim - 1))


def _weighted_rows(w, rows):
    """Σ_k w[k] rows[k] for w (b,) and rows (b, ...): a multiply and a sum, not a dot. Under
    `vmap` (a sweep's members) a dot this small is a batched library call per member; the
    elementwise form is one loop over the batch that XLA:CPU vectorizes."""
    return jnp.sum(w.reshape(w.shape + (1,) * (rows.ndim - 1)) * rows, axis=0)


def _shifted(x, k):
    """x[i + k] for every row i, zero past the end (a slice and a pad, not a gather)."""
    return jnp.concatenate([x[k:], jnp.zeros((k,) + x.shape[1:], x.dtype)])


def solve_lower(L, rhs):
    """Solve L y = rhs (forward substitution); rhs (n,) or (n, r), all columns in one
    sweep (the carry holds b rows of them)."""
    b = L.shape[1] - 1
    if b == 0:
        return rhs / _diag(L, rhs)

    # y_i = (r_i − Σ_k L[i, i−k] y_{i−k}) / L[i, i]; carry the last b rows of y.
    def forward(prev, args):
        l_row, r = args
        y = (r - _weighted_rows(l_row[1:], prev[::-1])) / l_row[0]
        return jnp.concatenate([prev[1:], y[None]]), y

    init = jnp.zeros((b,) + rhs.shape[1:], rhs.dtype)
    _, y = lax.scan(forward, init, (L, rhs), unroll=_unroll(L.shape[0]))
    return y


def _below(L):
    """(n, b) with entry [i, k−1] = L[i+k, i]: column i of L below the diagonal."""
    return jnp.stack([_shifted(L[:, k], k) for k in range(1, L.shape[1])], axis=1)


def solve_upper(L, rhs):
    """Solve Lᵀ x = rhs (back substitution); rhs (n,) or (n, r), all columns in one sweep."""
    b = L.shape[1] - 1
    if b == 0:
        return rhs / _diag(L, rhs)

    # x_i = (r_i − Σ_k L[i+k, i] x_{i+k}) / L[i, i]; carry the next b rows of x.
    def backward(nxt, args):
        col, r, d = args
        x = (r - _weighted_rows(col, nxt)) / d
        return jnp.concatenate([x[None], nxt[:-1]]), x

    init = jnp.zeros((b,) + rhs.shape[1:], rhs.dtype)
    xs = (_below(L), rhs, L[:, 0])
    _, x = lax.scan(backward, init, xs, reverse=True, unroll=_unroll(L.shape[0]))
    return x


def matmul_upper(L, x):
    """Lᵀ x: (Lᵀx)_i = Σ_k L[i+k, i] x_{i+k} (no loop: shifted copies and a sum); x (n,) or
    (n, r)."""
    n = L.shape[0]
    b = L.shape[1] - 1
    ahead = jnp.stack([_shifted(x, k) for k in range(1, b + 1)], axis=1)  # (n, b, ...)
    below = _below(L).reshape((n, b) + (1,) * (x.ndim - 1))
    return _diag(L, x) * x + jnp.sum(below * ahead, axis=1)


def solve(L, rhs):
    """Solve A x = rhs with A = L Lᵀ (band factor from `cholesky`); rhs (n,) or (n, r)."""
    return solve_upper(L, solve_lower(L, rhs))
