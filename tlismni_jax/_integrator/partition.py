"""Step 1's partition policy, one for every driver: TLISMNI and its adaptive driver, the Adams
predictor–corrector and the diffrax ODE of the independent coordinates.

The partition q = [q_i, q_d] comes from Gaussian elimination with full pivoting of C_q
(`dense.full_pivot_partition`). It is valid only while its dependent block C_qd is well
conditioned: eqs. 9 and 10 map an error δq_i into δq_d ≈ −C_qd⁻¹ C_qi δq_i, so as C_qd
degrades, an error controlled in q_i alone is no longer controlled in q. Euler parameters
make this routine: the seed's 3-D pendulum's initial block turns singular at the far end of
its first swing.

Policies, `TLISMNI(repartition=...)`, applied where each driver can change coordinates (each
step of TLISMNI, each accepted step of Adams, each right-hand side of the diffrax ODE):

- `"every_step"` (default): chosen afresh each time.
- `"on_ill_conditioning"`: kept until `dense.dependent_block_rcond` of C_qd falls below
  `ratio` times its value when the partition was chosen.
- `"never"`: kept. The reduced-ODE drivers stop with `RESULTS.singular_partition` where the
  block degrades as in `"on_ill_conditioning"`.

The partition is a discrete choice: no derivative flows through it.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from .._linalg import dense

POLICIES = ("every_step", "on_ill_conditioning", "never")


def choose(Cq):
    """The full-pivoting partition of C_q: `(dep, ind, rcond)`, rcond that of its C_qd."""
    Cq = lax.stop_gradient(Cq)
    dep, ind, _ = dense.full_pivot_partition(Cq)
    return dep, ind, dense.dependent_block_rcond(Cq[:, dep])


def update(policy: str, ratio: float, Cq, dep, ind, rcond_ref):
    """Apply `policy` at a configuration whose constraint Jacobian is `Cq`, given the current
    partition `(dep, ind)` and `rcond_ref`, the conditioning of its block when chosen.

    **Returns:** `(dep, ind, rcond_ref, changed, degraded)`: the partition to use from here,
    whether it differs from the current one (as a set of columns), and, for `"never"`,
    whether the kept block has degraded past `ratio` (the caller stops there)."""
    Cq = lax.stop_gradient(Cq)
    n = Cq.shape[1]
    no = jnp.array(False)
    if policy == "every_step":
        new_dep, new_ind, new_ref = choose(Cq)
        changed = jnp.any(dense.column_mask(new_dep, n) != dense.column_mask(dep, n))
        return new_dep, new_ind, new_ref, changed, no
    degraded = dense.dependent_block_rcond(Cq[:, dep]) < ratio * rcond_ref
    if policy == "never":
        return dep, ind, rcond_ref, no, degraded
    new_dep, new_ind, new_ref = lax.cond(degraded, lambda: choose(Cq),
                                         lambda: (dep, ind, rcond_ref))  # fmt: skip
    changed = jnp.any(dense.column_mask(new_dep, n) != dense.column_mask(dep, n))
    return new_dep, new_ind, new_ref, changed, no


def is_fixed(model) -> bool:
    """No policy applies: no constraints, or a constant C_q (a mesh pinned to the ground),
    whose partition from `TLISMNI.init` holds throughout."""
    return model.n_constraints == 0 or model.constant_constraint_jacobian
