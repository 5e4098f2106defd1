"""What a TLISMNI step carries from one time to the next (`State`) and reports (`StepStats`)."""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array, Bool, Float, Int

from .._results import RESULTS


class State(eqx.Module):
    """The integrator state at one time: everything a step needs, nothing derived twice.

    `history` is what HHT-α carries to the next step: the eq.-5 accelerations q̄̈ at this time
    (state-space form), or (C_qᵀλ − Q) here (the literal eq. 11); for Newmark, q̈ one step
    back, from which the next step's outer loop starts (`steps.start_accelerations`).
    `dep`/`ind` are the current coordinate partition and `rcond_ref` the conditioning of the
    dependent block when the partition was chosen. `factors` is what the sparse path
    factored once at `init` and reuses in every step (`Model.mass_factors`; empty on the
    dense path): the mass matrix is constant, so each eq.-5 solve is back substitution only.
    `kept` is what modified Newton keeps from one step to the next (`TLISMNI.prepare`):
    the factored Newton matrix and the c_K it was made for; empty otherwise.
    """

    t: Float[Array, ""]
    q: Float[Array, " n"]
    qd: Float[Array, " n"]
    qdd: Float[Array, " n"]
    lam: Float[Array, " m"]
    history: Float[Array, " n"]
    dep: Int[Array, " m"]
    ind: Int[Array, " n_m"]
    rcond_ref: Float[Array, ""]
    factors: tuple = ()
    kept: tuple = ()


class StepStats(eqx.Module):
    """What one step cost and how it ended: `outer_error` is the last outer increment (the
    Newton strategies: residual) in units of the tolerance (≤ 1 when converged),
    `constraint_residual` ‖C(q_{n+1})‖∞."""

    outer_iterations: Int[Array, ""]
    inner_iterations: Int[Array, ""]
    repartitioned: Bool[Array, ""]
    result: RESULTS
    outer_error: Float[Array, ""]
    constraint_residual: Float[Array, ""]
