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

`factor` / `solve_factored` (the mass matrix's and the Newton matrix's solves) factor a large
band in chunks of `_chunk(b)` rows instead (`BlockFactor`): the band is block tridiagonal in
chunks of s ≥ 2b rows, so the factorization is a scan over chunks (one s × s Cholesky per
trip) and a solve is a batched product with the chunks' inverse diagonal blocks plus a scan
over chunks that carries only the b unknowns coupling one chunk to the next — n / s
sequential trips of b × b work, where a scan over rows makes n trips.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._thresholds import BAND_DENSE_MAX as DENSE_MAX
from .._thresholds import BAND_UNROLL as UNROLL
from .._thresholds import BAND_UNROLL_ALL_MAX as UNROLL_ALL_MAX
from . import dense


def factor(band, lapack: bool = False):
    """What `solve_factored` needs to solve with the SPD band matrix `band`: its chunked
    factor (`factor_blocked`), or for at most `DENSE_MAX` rows its dense inverse. Neither
    calls LAPACK (`dense.cholesky_inverse`) unless `lapack` (for a factor computed once,
    outside every loop)."""
    if band.shape[0] > DENSE_MAX:
        return factor_blocked(band, lapack=lapack)
    Linv = dense.cholesky_inverse(to_dense(band), lapack)
    return Linv.T @ Linv


def solve_factored(F, rhs):
    """Solve A x = rhs with F = `factor(A's band)`; rhs (n,) or (n, r)."""
    if isinstance(F, BlockFactor):
        return solve_blocked(F, rhs)
    return F @ rhs


# ---- chunked factorization -------------------------------------------------------------------


class BlockFactor(eqx.Module):
    """A band matrix's Cholesky factor L in chunks of s rows (P chunks, the last padded with
    identity rows): `inv` the inverse diagonal blocks L_jj⁻¹ (P, s, s); `lower` L_jj⁻¹ L_j,j−1
    restricted to the columns it reads, the last b of chunk j − 1 (P, s, b); `upper` L_jj⁻ᵀ
    L_j+1,jᵀ restricted to the first b of chunk j + 1 (P, s, b). `n`: the matrix's rows."""

    inv: jax.Array
    lower: jax.Array
    upper: jax.Array
    n: int = eqx.field(static=True)


def _chunk(b: int) -> int:
    """Rows per chunk for half-bandwidth b: at least 2b, so that only the first b rows of a
    chunk couple to the previous one and only its last b to the next; 16 or more, where a
    trip's fixed cost stops dominating (measured on the planar cable, b = 3 and 7)."""
    return max(16, 2 * b)


def _chunk_indices(n: int, b: int, s: int):
    """Static gathers from band storage: for each chunk j, its diagonal block's lower half
    (offsets `kd` where `md`) and its block left of the diagonal (`ke` where `me`)."""
    P = -(-n // s)
    j = np.arange(P)[:, None, None]
    a = np.arange(s)[None, :, None]
    c = np.arange(s)[None, None, :]
    rows = np.broadcast_to(j * s + a, (P, s, s))
    kd, ke = a - c, a + s - c
    md = np.broadcast_to((kd >= 0) & (kd <= b), rows.shape)
    me = np.broadcast_to((ke <= b) & (j >= 1), rows.shape)
    return P, rows, np.where(md, kd, 0), md, np.where(me, ke, 0), me


def chunks(band, s: int):
    """The chunks' diagonal blocks D (P, s, s) and blocks left of the diagonal E (P, s, s) of
    the symmetric band matrix, padded to P·s rows with identity rows."""
    n, w = band.shape
    P, rows, kd, md, ke, me = _chunk_indices(n, w - 1, s)
    pad = jnp.zeros((P * s - n, w), band.dtype).at[:, 0].set(1.0)
    bp = jnp.concatenate([band, pad])
    lower = jnp.where(md, bp[rows, kd], 0.0)
    return lower + jnp.swapaxes(jnp.tril(lower, -1), 1, 2), jnp.where(me, bp[rows, ke], 0.0)


def factor_blocked(band, s: int | None = None, lapack: bool = False) -> BlockFactor:
    """The block Cholesky factorization of an SPD band matrix, chunk by chunk:
    L_j,j−1 = E_j L_j−1,j−1⁻ᵀ, L_jj = chol(D_j − L_j,j−1 L_j,j−1ᵀ). E_j is nonzero only in
    its first b rows and last b columns, and so is L_j,j−1 (the band has no fill), so a trip
    reads the last b × b corner of the previous L_jj and updates the first b × b of D_j.
    `lapack`: see `dense.cholesky_inverse`."""
    n, w = band.shape
    b = w - 1
    s = _chunk(b) if s is None else s
    if b == 0 or s < 2 * b:
        raise ValueError(f"factor_blocked needs 1 <= b and s >= 2b; got b = {b}, s = {s}.")
    D, E = chunks(band, s)
    corner = E[:, :b, s - b :]

    # The trip carries the inverse of the previous chunk's last b × b corner of L_jj, which
    # is the last corner of L_jj⁻¹ (L_jj is lower triangular).
    def trip(tail_inv, x):
        Dj, Ej = x
        C = Ej @ tail_inv.T
        inv = dense.cholesky_inverse(Dj.at[:b, :b].add(-C @ C.T), lapack)
        return inv[s - b :, s - b :], (inv, C)

    _, (inv, C) = lax.scan(trip, jnp.eye(b, dtype=band.dtype), (D, corner))
    lower = inv[:, :, :b] @ C
    C_next = jnp.concatenate([C[1:], jnp.zeros_like(C[:1])])
    upper = jnp.swapaxes(inv, 1, 2)[:, :, s - b :] @ jnp.swapaxes(C_next, 1, 2)
    return BlockFactor(inv, lower, upper, n)


def solve_blocked(F: BlockFactor, rhs):
    """Solve A x = rhs with F = `factor_blocked(A's band)`; rhs (n,) or (n, r). Forward:
    z_j = L_jj⁻¹ r_j for every chunk at once; the last b rows t_j of y_j = z_j − W_j t_j−1
    by a scan over chunks; then y for every chunk at once. Backward likewise, in reverse,
    on the first b rows."""
    P, s, _ = F.inv.shape
    b = F.lower.shape[-1]
    vector = rhs.ndim == 1
    r = rhs[:, None] if vector else rhs
    k = r.shape[1]
    r = jnp.concatenate([r, jnp.zeros((P * s - F.n, k), r.dtype)]).reshape(P, s, k)
    zero = jnp.zeros((b, k), r.dtype)

    def carry(T, z, reverse):
        def trip(t, x):
            Tj, zj = x
            t = zj - Tj @ t
            return t, t

        _, t = lax.scan(trip, zero, (T, z), reverse=reverse)
        if reverse:
            return jnp.concatenate([t[1:], zero[None]])
        return jnp.concatenate([zero[None], t[:-1]])

    z = F.inv @ r
    y = z - F.lower @ carry(F.lower[:, s - b :], z[:, s - b :], False)
    v = jnp.swapaxes(F.inv, 1, 2) @ y
    x = v - F.upper @ carry(F.upper[:, :b], v[:, :b], True)
    x = x.reshape(P * s, k)[: F.n]
    return x[:, 0] if vector else x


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


def chain_band(A, node_size: int):
    """The lower band (half-bandwidth 2·node_size − 1) of the matrix assembled from the
    element matrices A (elements, 2·node_size, 2·node_size) of a chain, element e joining
    nodes e and e + 1: each node's diagonal block and the block left of it as sums of
    shifted slices, then one gather at static indices (no scatter: XLA:CPU runs a
    scatter-add one update at a time)."""
    k = node_size
    zero = jnp.zeros_like(A[:1, :k, :k])
    diag = jnp.concatenate([A[:, :k, :k], zero]) + jnp.concatenate([zero, A[:, k:, k:]])
    left = jnp.concatenate([zero, A[:, k:, :k]])
    blocks = jnp.concatenate([diag, left], axis=2)  # (nodes, k, 2k)
    a = np.arange(k)[:, None]
    o = np.arange(2 * k)[None, :]
    # row a of a node, offset o: its own block's column a − o, or the left one's 2k + a − o
    col = np.where(o <= a, a - o, 2 * k + a - o)
    inside = o <= k + a
    rows = np.broadcast_to(a, col.shape)
    band = jnp.where(inside, blocks[:, rows, np.where(inside, col, 0)], 0.0)
    return band.reshape(-1, 2 * k)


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


def matmul_symmetric(band, x):
    """A x for the symmetric matrix A in lower band storage; x (n,) or (n, r): the band's
    upper half and diagonal (`matmul_upper`) plus its strictly lower half,
    Σ_{k≥1} A[i, i−k] x_{i−k}, as shifted copies (no loop, no scatter)."""
    out = matmul_upper(band, x)
    for k in range(1, band.shape[1]):
        behind = jnp.concatenate([jnp.zeros((k,) + x.shape[1:], x.dtype), x[:-k]])
        out = out + band[:, k].reshape((-1,) + (1,) * (x.ndim - 1)) * behind
    return out


def solve(L, rhs):
    """Solve A x = rhs with A = L Lᵀ (band factor from `cholesky`); rhs (n,) or (n, r)."""
    return solve_upper(L, solve_lower(L, rhs))
