"""The range-space method for eq. 5 (the sparse path, `TLISMNI(linear_solver=RangeSpace())`).

    [[M, C_qᵀ], [C_q, 0]] [q̈; μ] = [r_q; r_c]

with M symmetric positive definite: q̈ = M⁻¹(r_q − C_qᵀμ), and μ from the m × m Schur
complement S μ = C_q M⁻¹ r_q − r_c, S = C_q M⁻¹ C_qᵀ. It needs only solves with M — for an
ANCF mesh a banded Cholesky factor computed once per simulation (`banded.py`), back
substitution only thereafter — and a dense factorization of S (written out up to 4 × 4,
`small.solve`), which is small when the constraints are few (the flexible pendulum: m = 3
against n = 108 at 8 elements).
"""

from __future__ import annotations

import jax.numpy as jnp

from . import small


def solve_augmented(solve_M, Cq, rhs_q, rhs_c, separate=False):
    """Eq. 5 by the range-space method; `solve_M(B)` solves M X = B for B of shape (n, r).
    `separate`: solve for rhs_q and for C_qᵀ apart (else as one block of 1 + m columns), so
    that where M and C_q are loop invariants (constant C_q and mass), XLA computes
    M⁻¹C_qᵀ and the Schur complement once, outside the loop."""
    m = Cq.shape[0]
    if separate:
        x, Y = solve_M(rhs_q[:, None])[:, 0], solve_M(Cq.T)
    else:
        X = solve_M(jnp.concatenate([rhs_q[:, None], Cq.T], axis=1))  # (n, 1 + m)
        x, Y = X[:, 0], X[:, 1:]
    if m == 0:
        return x, jnp.zeros(0, rhs_q.dtype)
    S = Cq @ Y
    mu = small.solve(S, Cq @ x - rhs_c)
    return x - Y @ mu, mu
