"""Constraint Jacobians and right-hand sides, all by automatic differentiation of C(q, t).

    C_q  = ∂C/∂q                          (m reverse or n forward passes, fewer wins)
    C_t  = ∂C/∂t                          (a jvp in t)
    C_q q̇ + C_t = d/dτ C(q + τq̇, t + τ)|₀              (eq. 3, one jvp)
    Q_d  = −d²/dτ² C(q + τq̇, t + τ)|₀                  (eq. 4: C_q q̈ = Q_d, a jvp of a jvp)

Along the line (q + τq̇, t + τ) the second derivative is (C_q q̇)_q q̇ + 2 C_qt q̇ + C_tt, so
C_q q̈ − Q_d is exactly the second time derivative of C along the motion. No Jacobian here is
derived by hand and none by finite differences.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def constraints_and_jacobian(model, q, t):
    """(C, C_q) at (q, t). C_q (m × n) is m vector–Jacobian products (reverse mode) when
    the constraints are fewer than half the coordinates — a flexible body hanging from a few
    joints: m = 3 against thousands — and n Jacobian–vector products (forward mode)
    otherwise. Forward mode would push an n × n identity of tangents through C; reverse
    mode pulls an m × m one back."""
    m, n = model.n_constraints, q.shape[-1]
    f = lambda x: model.constraints(x, t)  # noqa: E731
    if m == 0:
        return f(q), jnp.zeros((0, n), q.dtype)
    if 2 * m < n:
        C, pullback = jax.vjp(f, q)
        (Cq,) = jax.vmap(pullback)(jnp.eye(m, dtype=q.dtype))
        return C, Cq
    Cq, C = jax.jacfwd(lambda x: (f(x),) * 2, has_aux=True)(q)
    return C, Cq


def constraint_jacobian(model, q, t):
    return constraints_and_jacobian(model, q, t)[1]


def _along_motion(model, q, qd, t):
    """τ ↦ C(q + τq̇, t + τ)."""
    t = jnp.asarray(t, dtype=q.dtype)
    return lambda tau: model.constraints(q + tau * qd, t + tau)


def velocity_residual(model, q, qd, t):
    """C_q q̇ + C_t (eq. 3 holds when this is zero)."""
    zero = jnp.zeros((), q.dtype)
    return jax.jvp(_along_motion(model, q, qd, t), (zero,), (jnp.ones((), q.dtype),))[1]


def constraint_time_derivative(model, q, t):
    """C_t = ∂C/∂t."""
    return velocity_residual(model, q, jnp.zeros_like(q), t)


def acceleration_rhs(model, q, qd, t):
    """Q_d of eq. 4, so that C_q q̈ = Q_d."""
    g = _along_motion(model, q, qd, t)
    zero, one = jnp.zeros((), q.dtype), jnp.ones((), q.dtype)
    first = lambda tau: jax.jvp(g, (tau,), (one,))[1]  # noqa: E731
    return -jax.jvp(first, (zero,), (one,))[1]


def acceleration_residual(model, q, qd, qdd, t):
    """C_q q̈ − Q_d (eq. 4 holds when this is zero)."""
    return constraint_jacobian(model, q, t) @ qdd - acceleration_rhs(model, q, qd, t)
