"""The steps of one TLISMNI outer iteration (section 4), one function each.

    Step 3  `newmark_update`: q_i, q̇_i at t_{n+1} from q̈_i,k (eqs. 6–7), and the start of
            the inner loop
    Step 4  `inner_loop`: Newton–Raphson on C(q_i, q_d, t_{n+1}) = 0 for q_d (eq. 9)
    Step 5  `dependent_velocities`: C_q q̇ = −C_t for q̇_d (eq. 10)
    Step 6  `accelerations`: eq. 5 (eq. 11 with HHT) at (q, q̇) for q̈_{k+1}, λ_{k+1}
    `iterate` composes them: one outer iteration. (Step 1, the partition, is
    `partition.at_step`; the loop on the iterations, steps 2/6's test, is `outer/`.)

Equations 9 and 10 are written in the paper as n × n systems [C_q; I_in] x = [rhs; 0]. The
identity rows fix the independent components, so the systems are solved in their exactly
equivalent reduced form C_qd x_d = rhs − C_qi x_i (with x_i = 0 in eq. 9).

The inner loop differentiates by the implicit function theorem (`_inner_loop_jvp`; see
`implicit.py`).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from .._linalg import dense
from .._system import kinematics as kin
from . import implicit
from .linear_solver import constant_mass_and_jacobian


def inf_norm(x):
    return jnp.max(jnp.abs(x), initial=0.0)


def constraint_tol(inner_tol, q):
    """`inner_tol`, floored at a few ulps of q's dtype."""
    eps = jnp.finfo(q.dtype).eps
    return jnp.maximum(inner_tol, 8 * eps * (1 + inf_norm(q)))


class Iterate(eqx.Module):
    """What one outer iteration (`iterate`) gives: the configuration, velocities,
    accelerations and multipliers at t_{n+1}, the HHT history, the inner loop's iterations
    and convergence, and C_q at q."""

    q: Float[Array, " n"]
    qd: Float[Array, " n"]
    qdd: Float[Array, " n"]
    lam: Float[Array, " m"]
    history: Float[Array, " n"]
    n_inner: Int[Array, ""]
    inner_ok: Bool[Array, ""]
    Cq: Float[Array, "m n"]


# ---- Step 3: Newmark ---------------------------------------------------------------------------
def newmark_update(integrator, predict_dependent, state, h, dep, qdd_k, q_prev, k):
    """Independent coordinates and velocities from eqs. 6–7 at q̈_k. The same formulas
    predict the dependent ones for the first inner loop of the step (section 5, item 5);
    later outer iterations start from the latest dependent coordinates `q_prev`, which are
    closer once the outer loop settles, so the inner loop needs fewer iterations
    (`benchmarks/predictor.py`). **Returns:** (the inner loop's start, q̇)."""
    q_pred, qd_pred = integrator(h, state.q, state.qd, state.qdd, qdd_k)
    dep_mask = jnp.zeros(state.q.shape, bool).at[dep].set(True, unique_indices=True)
    use_latest = dep_mask & ((k > 0) | (not predict_dependent))
    return jnp.where(use_latest, q_prev, q_pred), qd_pred


# ---- Step 4: inner Newton loop (eq. 9) ---------------------------------------------------------
def newton_dependent(solver, model, q, t, dep):
    """Newton–Raphson on C(q_i, q_d, t) = 0 for q_d from q (eq. 9), to `solver.inner_tol`
    within `solver.max_inner_iterations`. **Returns:** (q, C_q at q, iterations,
    converged)."""
    tol = constraint_tol(solver.inner_tol, q)
    C, Cq = kin.constraints_and_jacobian(model, q, t)

    def cond(carry):
        q, C, Cq, it = carry
        bad = inf_norm(C) > tol
        return bad & (it < solver.max_inner_iterations) & jnp.all(jnp.isfinite(C))

    def body(carry):
        q, C, Cq, it = carry
        dq = dense.solve_dependent(Cq[:, dep], -C)
        q = q.at[dep].add(dq, unique_indices=True)
        C, Cq = kin.constraints_and_jacobian(model, q, t)
        return q, C, Cq, it + 1

    q, C, Cq, it = lax.while_loop(cond, body, (q, C, Cq, jnp.array(0)))
    return q, Cq, it, inf_norm(C) <= tol


def inner_loop(solver, model, q, t, dep):
    """Step 4, differentiable: `newton_dependent`, with the tangent of its solution from the
    implicit function theorem (`_inner_loop_jvp`)."""
    return _inner_loop(model, q, t, dep, solver=solver)


@eqx.filter_custom_jvp
def _inner_loop(model, q, t, dep, *, solver):
    return newton_dependent(solver, model, q, t, dep)


@_inner_loop.def_jvp
def _inner_loop_jvp(primals, tangents, *, solver):
    """Eq. 9 converged: q_i passes through and C(q_i, q_d, t) = 0 fixes q_d, so
    C_qd dq_d = −(C_qi dq_i + C_p dp + C_t dt), one solve with the block already formed."""
    model, q_start, t, dep = primals
    out = q, Cq, it, ok = newton_dependent(solver, model, q_start, t, dep)
    if implicit.all_none(tangents):
        return out, (None, None, None, None)
    t_model, t_q, t_t, _ = implicit.materialise(primals, tangents)
    t_q = t_q.at[dep].set(0.0, unique_indices=True)
    f = lambda m, x, s: m.constraints(x, s)  # noqa: E731
    _, dC = implicit.jvp(f, (model, q, t), (t_model, t_q, t_t))
    dq = t_q.at[dep].set(dense.solve_dependent(Cq[:, dep], -dC), unique_indices=True)
    _, dCq = implicit.jvp(kin.constraint_jacobian, (model, q, t), (t_model, dq, t_t))
    return out, (dq, dCq, None, None)


# ---- Step 5: dependent velocities (eq. 10) -----------------------------------------------------
def dependent_velocities(model, q, qd, t, Cq, dep, ind):
    """q̇ with its dependent part from C_q q̇ = −C_t (eq. 10), the independent part kept."""
    Ct = kin.constraint_time_derivative(model, q, t)
    rhs = -Ct - Cq[:, ind] @ qd[ind]
    return qd.at[dep].set(dense.solve_dependent(Cq[:, dep], rhs), unique_indices=True)


# ---- Step 6: eq. 5 ---------------------------------------------------------------------------
def solve_eq5(model, linear_solver, alpha, t, q, qd, Cq, history, factors=None):
    """Eq. 5, or the literal eq. 11 of HHT: with μ = (1+α)λ,
    [[M, C_qᵀ], [C_q, 0]] [q̈; μ] = [(1+α)Q + α(C_qᵀλ − Q)_n ; Q_d], by `linear_solver`
    (an `AbstractLinearSolver`; the sparse path solves by back substitution with `factors`
    when given). **Returns:** q̈, λ and the force residual C_qᵀλ − Q (eq. 11's history
    term)."""
    Q = model.generalized_forces(t, q, qd)
    Qd = kin.acceleration_rhs(model, q, qd, t)
    rhs = (1 + alpha) * Q + alpha * history
    qdd, mu = linear_solver.solve_augmented(model, q, Cq, rhs, Qd, factors)
    lam = mu / (1 + alpha)
    return qdd, lam, Cq.T @ lam - Q


def accelerations(model, integrator, linear_solver, t, q, qd, Cq, dep, ind, history, factors):
    """The accelerations and multipliers at (q, q̇), and the new HHT history.

    Newmark: eq. 5. HHT, state-space form (default): the eq.-5 accelerations q̄̈ with the
    HHT weighting applied to the independent ones,
        q̈_i = (1 + α) q̄̈_i,{n+1} − α q̄̈_i,n,
    and q̈_d from C_q q̈ = Q_d — HHT-α applied to the ODE the independent coordinates obey.
    HHT, form "eq11": the paper's eq. 11 literally (see `HHT`)."""
    alpha = integrator.alpha
    if alpha != 0 and integrator.form == "eq11":
        return solve_eq5(model, linear_solver, alpha, t, q, qd, Cq, history, factors)
    qbar, lam, _ = solve_eq5(model, linear_solver, 0.0, t, q, qd, Cq, history, factors)
    if alpha == 0:
        return qbar, lam, qbar
    # α P (q̄̈ − q̄̈_n), with P the projection onto C_q x = 0 that keeps the independent part.
    b = alpha * (qbar - history)
    b = b.at[dep].set(dense.solve_dependent(Cq[:, dep], -Cq[:, ind] @ b[ind]), unique_indices=True)
    return qbar + b, lam, qbar


# ---- Steps 3–6: one outer iteration -------------------------------------------------------------
def iterate(solver, model, state, h, dep, ind, qdd_k, q_prev, k) -> Iterate:
    """One outer iteration from the accelerations q̈_k (only their independent part is
    used): Newmark (step 3), inner loop (step 4), velocities (step 5), eq. 5 (step 6).
    `q_prev` is the latest configuration and `k` the iteration's index (the first starts
    the inner loop from the prediction)."""
    t1 = state.t + h
    q_start, qd_pred = newmark_update(solver.integrator, solver.predict_dependent, state, h,
                                      dep, qdd_k, q_prev, k)  # fmt: skip
    q, Cq, n_inner, inner_ok = inner_loop(solver, model, q_start, t1, dep)
    if constant_mass_and_jacobian(model):
        # The same C_q as a function of the model alone: what eq. 5 and the Newton
        # operator derive from it (M⁻¹C_qᵀ, the Schur complement, B) XLA then computes
        # once, outside the loops.
        Cq = kin.constraint_jacobian(model, model.q0, jnp.zeros_like(t1))
    qd = dependent_velocities(model, q, qd_pred, t1, Cq, dep, ind)
    qdd, lam, history = accelerations(model, solver.integrator, solver.linear_solver_for(model),
                                      t1, q, qd, Cq, dep, ind, state.history, state.factors)
    if solver.integrator.alpha == 0:
        # Newmark needs no history of its own: it carries q̈ one step back, from which the
        # outer loop starts the next step by extrapolation (`start_accelerations`).
        history = state.qdd
    return Iterate(q, qd, qdd, lam, history, n_inner, inner_ok, Cq)


def start_accelerations(integrator, state):
    """Where the outer loop starts: q̈_n for HHT; for Newmark (whose `history` is q̈ one
    step back) the linear extrapolation 2q̈_n − q̈_{n−1}, a step's change of q̈ closer
    (q̈_n for the first step, whose history is q̈_0). The fixed-point strategies converge
    to the same point from either; the better start saves about half an outer iteration per
    step and improves the Newmark prediction the first inner loop starts from."""
    if integrator.alpha != 0:
        return state.qdd
    return 2 * state.qdd - state.history


def newton_start(integrator, state):
    """Where Newton's outer loop starts: q̈_n, or for Newmark q̈ one step back when the last
    step's accelerations alternate. The trapezoidal rule keeps a mode it does not resolve
    (ωh ≫ 2) undamped, turning its q̈ by an angle θ → π per step; on a fine stiff mesh such
    a mode (the pinned end's slope) dominates q̈, and the residual amplifies a start's error
    in it by βh²ω² (10⁶–10⁷ on the 1024-element cable at dt = 1e-4), which Newton then needs
    two or three nonlinear corrections to remove. For a turn θ the errors of the two starts
    are 2 sin(θ/2) and 2 sin θ times the mode's amplitude, so q̈_{n−1} is the closer one for
    θ > 120°, that is where ‖q̈_n + q̈_{n−1}‖∞ < ‖q̈_n − q̈_{n−1}‖∞ / √3. Smooth motion (and a
    resolved mesh) keeps q̈_n. HHT damps such modes and its `history` is not q̈ one step
    back: it starts from q̈_n."""
    if integrator.alpha != 0:
        return state.qdd
    now, before = state.qdd, state.history
    turned = 3.0**0.5 * inf_norm(now + before) < inf_norm(now - before)
    return jnp.where(turned, before, now)
