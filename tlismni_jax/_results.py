"""Result codes. Loops never throw: failure travels as a `RESULTS` item and becomes one clear
error at the top (`simulate(..., throw=True)`), or is returned with the partial solution."""

import equinox as eqx
import numpy as np


class RESULTS(eqx.Enumeration):
    # A readable message for success too: a printed result shows `RESULTS<successful>`.
    # `error_if` raises only where its predicate (result != successful) holds, so this
    # message is never raised.
    successful = "successful"
    outer_max_iterations = (
        "The outer loop (eq. 5 fixed point on q̈, λ) did not converge within "
        "`max_outer_iterations`. Reduce `dt`, loosen `rtol`/`atol`, or raise the cap."
    )
    inner_max_iterations = (
        "The inner Newton loop (eq. 9, dependent coordinates) did not converge within "
        "`max_inner_iterations`. Reduce `dt`, or check for a singular configuration."
    )
    outer_diverged = (
        "The outer loop diverged (increments far above the tolerance, then non-finite values): "
        "the paper's "
        "fixed point contracts only while βh²ω²_max < 1, so `dt` is too large for this "
        "stiffness. Use TLISMNI(outer=Newton()), or reduce `dt`."
    )
    nonfinite = (
        "A non-finite value (NaN or Inf) appeared in the step. Reduce `dt` or check the "
        "model's forces and parameters."
    )
    step_size_too_small = (
        "The adaptive step size fell below `dt_min`: the error estimate or the loops keep "
        "rejecting steps. Loosen rtol/atol, lower dt_min, or check the model for stiffness "
        "the fixed-point outer loop cannot follow (TLISMNI(outer=Newton()))."
    )
    max_steps_reached = (
        "The adaptive integration reached `max_steps` attempted steps before t1. Raise "
        "max_steps or loosen rtol/atol."
    )
    rank_deficient = (
        "The constraint Jacobian C_q is rank deficient: the model has redundant or "
        "conflicting constraints. ModelBuilder.build() removes consistent redundant equations "
        "(and names them); for a model made otherwise call "
        "tlismni_jax.remove_redundant_constraints(model, q0), or remove the redundant joints."
    )
    inconsistent_initial_state = (
        "The initial state could not be projected onto the position constraints C(q, t0) = 0: "
        "no nearby configuration satisfies the joints. Check the joint definitions and q0."
    )
    redundant_constraints_violated = (
        "The equations removed as redundant (model.redundant_constraint_names()) do not hold at "
        "the projected initial configuration: there they are not combinations of the kept "
        "ones (conflicting constraints, or an initial state far from the one the redundancy "
        "was decided at). Call tlismni_jax.remove_redundant_constraints(model, q0) with this q0."
    )
    singular_partition = (
        "The dependent block C_qd of the fixed coordinate partition degraded along the "
        "trajectory (its conditioning fell below `Fixed(ratio)` times its value at t0), "
        "so the reduced equations no longer determine the motion accurately. Use a policy "
        "that re-chooses the partition: TLISMNI(repartition=EveryStep()), the default."
    )
    ode_solver_failed = (
        "The diffrax ODE solver failed (its step-size controller or nonlinear solver broke "
        "down). Loosen rtol/atol, pass a smaller dt0, or try another diffrax solver."
    )


def succeeded(result) -> bool:
    """Whether a concrete result code is `RESULTS.successful`, compared in NumPy (an eager
    comparison of JAX arrays compiles a program)."""
    return int(np.asarray(result._value)) == int(RESULTS.successful._value)
