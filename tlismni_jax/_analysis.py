"""Post-processing of a `Solution`: energies and constraint residuals at the three levels."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ._system import kinematics as kin


@eqx.filter_jit
def energies(model, sol) -> dict:
    """Kinetic, potential (gravity and springs), strain and total energy at the saved times.

    **Returns:** a dict of arrays of shape `(S,)` with keys `kinetic`, `potential`, `strain`,
    `total`.
    """
    T = jax.vmap(model.kinetic_energy)(sol.q, sol.qd)
    V = jax.vmap(model.potential_energy)(sol.q, sol.ts)
    U = jax.vmap(model.strain_energy)(sol.q)
    return {"kinetic": T, "potential": V, "strain": U, "total": T + V + U}


@eqx.filter_jit
def constraint_residuals(model, sol) -> dict:
    """‖·‖∞ of the constraints at the saved times, at position (C), velocity (C_q q̇ + C_t)
    and acceleration (C_q q̈ − Q_d) level. **Returns:** a dict of `(S,)` arrays with keys
    `position`, `velocity`, `acceleration`."""

    def one(t, q, qd, qdd):
        norm = lambda x: jnp.max(jnp.abs(x), initial=0.0)  # noqa: E731
        return (
            norm(model.constraints(q, t)),
            norm(kin.velocity_residual(model, q, qd, t)),
            norm(kin.acceleration_residual(model, q, qd, qdd, t)),
        )

    p, v, a = jax.vmap(one)(sol.ts, sol.q, sol.qd, sol.qdd)
    return {"position": p, "velocity": v, "acceleration": a}
