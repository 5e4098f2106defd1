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


# ---- statics and linearized modes ---------------------------------------------------------------


def _kkt_residual(model, t):
    """(q, λ) ↦ [C_qᵀλ − Q(t, q, 0); C(q, t)]: zero at a static equilibrium."""

    def fn(y, args):
        q, lam = y
        qd = jnp.zeros_like(q)
        _, vjp = jax.vjp(lambda x: model.constraints(x, t), q)
        force = vjp(lam)[0] - model.generalized_forces(t, q, qd)
        return force, model.constraints(q, t)

    return fn


def static_equilibrium(model, q=None, t=0.0, *, tol=1e-12, max_steps=50):
    """The static equilibrium (q, λ) nearest `q` (default `model.q0`) under the model's
    velocity-independent forces at time t: C_qᵀλ = Q(t, q, 0), C(q, t) = 0.

    Newton's method on this KKT system with its exact Jacobian (autodiff), stopped when the
    update ‖Δq‖∞ ≤ tol·max(1, ‖q‖∞). (Not `optimistix.root_find`: its f-space test is
    absolute, while the round-off in an elastic force residual grows with the stiffness.)
    Host-side loop over jitted steps. Raises `RuntimeError` when it does not converge.

    **Returns:** `(q, lam)`.
    """
    q = model.q0 if q is None else jnp.asarray(q, model.dtype)
    t = jnp.asarray(t, q.dtype)
    n, m = q.shape[0], model.n_constraints
    fn = _kkt_residual(model, t)

    @jax.jit
    def newton_step(q, lam):
        flat = lambda y: jnp.concatenate(fn((y[:n], y[n:]), None))  # noqa: E731
        y = jnp.concatenate([q, lam])
        dy = -jnp.linalg.solve(jax.jacfwd(flat)(y), flat(y))
        return q + dy[:n], lam + dy[n:], jnp.max(jnp.abs(dy[:n]))

    lam = jnp.zeros(m, q.dtype)
    for _ in range(max_steps):
        q, lam, step = newton_step(q, lam)
        if not np.isfinite(float(step)):
            break
        if float(step) <= tol * max(1.0, float(jnp.max(jnp.abs(q)))):
            return q, lam
    raise RuntimeError(f"static_equilibrium did not converge in {max_steps} Newton steps "
                       f"(last update {float(step):.3e}).")  # fmt: skip


@eqx.filter_jit
def _linearization(model, q, lam, t):
    """K = ∂(C_qᵀλ − Q)/∂q, M and C_q at (q, t), one compiled program per model structure
    (op by op, a mesh's Jacobians cost hundreds of compilations of single operations)."""
    fn = _kkt_residual(model, t)
    K = jax.jacfwd(lambda x: fn((x, lam), None)[0])(q)
    return K, model.mass_matrix(q), kin.constraint_jacobian(model, q, t)


def natural_frequencies(model, q=None, lam=None, t=0.0, n_modes=None):
    """Natural frequencies ω (rad/s, ascending) and mode shapes of the model linearized about
    the configuration q (default `model.q0`) with multipliers λ (default: zero, an unloaded
    configuration; pass those of `static_equilibrium` for a loaded one).

    Stiffness K = ∂(C_qᵀλ − Q)/∂q by autodiff; the motion is restricted to the constraint
    tangent space by an orthonormal null-space basis N of C_q (SVD), and
    NᵀKN φ = ω² NᵀMN φ is solved with `scipy.linalg.eigh`. Host-side NumPy post-processing.

    **Returns:** `(omega, modes)` with modes as columns in q-space, M-orthonormal.
    """
    import scipy.linalg

    q = model.q0 if q is None else jnp.asarray(q, model.dtype)
    lam = jnp.zeros(model.n_constraints, q.dtype) if lam is None else jnp.asarray(lam, q.dtype)
    t = jnp.asarray(t, q.dtype)
    K, M, Cq = (np.asarray(x) for x in _linearization(model, q, lam, t))
    if model.n_constraints:
        _, s, vt = np.linalg.svd(Cq)
        rank = int(np.sum(s > s[0] * 1e-10)) if s.size else 0
        N = vt[rank:].T
    else:
        N = np.eye(q.shape[0])
    Kr, Mr = N.T @ K @ N, N.T @ M @ N
    w2, phi = scipy.linalg.eigh(0.5 * (Kr + Kr.T), 0.5 * (Mr + Mr.T))
    omega = np.sqrt(np.maximum(w2, 0.0))
    modes = N @ phi
    if n_modes is not None:
        omega, modes = omega[:n_modes], modes[:, :n_modes]
    return omega, modes


# ---- flexible-body outputs ---------------------------------------------------------------


def _mesh_and_blocks(model, q, mesh):
    if not model.meshes:
        raise ValueError("The model has no flexible meshes.")
    m = model.mesh(mesh) if isinstance(mesh, str) else model.meshes[mesh]
    q = getattr(q, "q", q)  # a Solution or an array of configurations
    q = jnp.asarray(q)
    return m, q


def _per_configuration(model, q, mesh, fn):
    m, q = _mesh_and_blocks(model, q, mesh)
    idx = m.index.array.reshape(-1)

    def one(x):
        return fn(m, x[idx])  # the mesh's stored block (its methods undo Cholesky)

    if q.ndim == 1:
        return one(q)
    return jax.vmap(one)(q.reshape(-1, q.shape[-1])).reshape(q.shape[:-1] + one(q[0]).shape)


def beam_position(model, q, xi, y=0.0, z=0.0, mesh=0):
    """Global position of the material point at fraction `xi` ∈ [0, 1] of the beam's length
    and section offsets (y, z) in metres, for q of shape (n,) or (..., n) or a `Solution`."""
    return _per_configuration(model, q, mesh, lambda m, x: m.position(x, xi, y, z))


@eqx.filter_jit
def deformation_gradient(model, q, xi, y=0.0, z=0.0, mesh=0):
    """Deformation gradient F = ∂r/∂r₀ at a material point (fully parameterized elements)."""
    return _per_configuration(model, q, mesh, lambda m, x: m.deformation_gradient(x, xi, y, z))


@eqx.filter_jit
def area_ratio(model, q, xi=0.0, y=0.0, z=0.0, mesh=0):
    """Deformed-to-reference area of the cross-section through a material point, by Nanson's
    formula da/dA = J |F⁻ᵀN| (Figs. 4–5 at the joint, xi = 0)."""
    return _per_configuration(model, q, mesh, lambda m, x: m.area_ratio(x, xi, y, z))


@eqx.filter_jit
def midpoint_deflection(model, q, mesh=0, normal=None):
    """Mid-point transverse deformation (Figs. 6–7): distance of the beam's material mid-point
    from the chord through its two ends (signed in the plane, or along `normal` × chord in
    space when `normal` is given)."""
    return _per_configuration(model, q, mesh, lambda m, x: m.midpoint_deflection(x, normal))


@eqx.filter_jit
def _mass_and_jacobian(model, q, t):
    return model.mass_matrix(q), kin.constraint_jacobian(model, q, t)


def system_nonzeros(model, q=None, t=0.0) -> dict:
    """Nonzero counts of M, C_q and the eq.-5 matrix [[M, C_qᵀ], [C_q, 0]] at q (default
    `model.q0`): the storage the paper's Cholesky coordinates (section 5, item 2) reduce.
    Counts entries with |a| > 0 of the matrices formed densely (host-side diagnostic)."""
    q = model.q0 if q is None else jnp.asarray(q, model.dtype)
    M, Cq = (np.asarray(x) for x in _mass_and_jacobian(model, q, jnp.asarray(t, q.dtype)))
    nnz_M, nnz_C = int(np.count_nonzero(M)), int(np.count_nonzero(Cq))
    return {"mass_matrix": nnz_M, "constraint_jacobian": nnz_C, "eq5": nnz_M + 2 * nnz_C,
            "n": int(M.shape[0]), "m": int(Cq.shape[0])}  # fmt: skip
