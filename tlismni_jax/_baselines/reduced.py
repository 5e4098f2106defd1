"""The reduced ODE's state completion, shared by the Adams and diffrax drivers: from the
independent coordinates to the full state on the constraint manifold (eqs. 9, 10, 5)."""

from __future__ import annotations

import jax.numpy as jnp

from .._integrator import steps


def complete(model, tl, t, q, qd, dep, ind):
    """(q_i, q̇_i) from (q, q̇) → the full (q, q̇, q̈, λ) on the constraint manifold, and
    whether the Newton solve of eq. 9 converged. q's dependent part is only the starting
    guess of that solve (its derivative with respect to it is zero: `steps.inner_loop`)."""
    q, Cq, _, ok = steps.inner_loop(tl, model, q, t, dep)
    qd = steps.dependent_velocities(model, q, qd, t, Cq, dep, ind)
    qdd, lam, _ = steps.solve_eq5(model, tl.linear_solver_for(model), 0.0, t, q, qd, Cq,
                                  jnp.zeros_like(q))
    return q, qd, qdd, lam, Cq, ok
