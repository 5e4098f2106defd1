"""Post-processing of a `Solution`: energies and constraint residuals at the three levels."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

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


def zero_crossings(ts, x, xd):
    """Times where a saved signal x(t) crosses zero, located on the cubic Hermite interpolant
    of (x, ẋ) on each step (interpolation error O(h⁴), below the integrators' O(h²)).
    NumPy post-processing, not for use under jit."""
    ts, x, xd = (np.asarray(a, dtype=float) for a in (ts, x, xd))
    out = []
    sign = np.sign(x)
    for k in np.nonzero(sign[:-1] * sign[1:] < 0)[0]:
        h = ts[k + 1] - ts[k]
        x0, x1, v0, v1 = x[k], x[k + 1], h * xd[k], h * xd[k + 1]

        def p(s):
            return ((2 * s**3 - 3 * s**2 + 1) * x0 + (s**3 - 2 * s**2 + s) * v0
                    + (-2 * s**3 + 3 * s**2) * x1 + (s**3 - s**2) * v1)  # fmt: skip

        out.append(ts[k] + h * scipy.optimize.brentq(p, 0.0, 1.0, xtol=1e-15))
    # A sample exactly at zero counts once (a touch without a sign change is no crossing).
    for k in np.nonzero(sign == 0)[0]:
        if 0 < k < len(x) - 1 and sign[k - 1] * sign[k + 1] < 0:
            out.append(ts[k])
    return np.sort(np.array(out))
