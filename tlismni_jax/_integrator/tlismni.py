"""The two-loop implicit sparse matrix numerical integration (TLISMNI) method, section 4.

One step from t_n to t_{n+1} = t_n + h solves the nonlinear system of eq. 8 (see
`../shared/paper/NOTES.md`) by two nested loops, without ever forming its Jacobian:

    Step 1  partition q = [q_i, q_d] by Gaussian elimination with full pivoting of C_q
            (kept from step to step; re-chosen when the dependent block becomes ill-conditioned)
    outer loop (lax.while_loop) on the accelerations and multipliers (q̈_k, λ_k):
      Step 3  Newmark/HHT formulas (eqs. 6–7) give q_i, q̇_i at t_{n+1} from q̈_i,k
      Step 4  inner loop (lax.while_loop): Newton–Raphson on C(q_i, q_d, t_{n+1}) = 0 for q_d
              (eq. 9); q_d starts from the Newmark prediction (section 5, item 5)
      Step 5  dependent velocities from C_q q̇ = −C_t (eq. 10)
      Step 2/6 eq. 5 (eq. 11 with HHT) at (q, q̇) gives q̈_{k+1}, λ_{k+1}; stop when
              ‖q̈_{k+1} − q̈_k‖ and ‖λ_{k+1} − λ_k‖ are below tolerance

A converged step satisfies eqs. 1 (or 11), 2, 3, 4, 6, 7 for the independent coordinates —
the system of eq. 8 — up to the tolerances, and the constraints at all three levels to the
inner tolerance and round-off. `TLISMNI.step` is a pure function of (model, state, dt).

Equations 9 and 10 are written in the paper as n × n systems [C_q; I_in] x = [rhs; 0]. The
identity rows fix the independent components, so the systems are solved in their exactly
equivalent reduced form C_qd x_d = rhs − C_qi x_i (with x_i = 0 in eq. 9).

Derivatives (`jax.grad`, `jax.jacfwd`) of a step are those of its converged solution, by the
implicit function theorem applied to each loop (`_inner_loop_jvp`, `_outer_loop_jvp`,
`_project_positions_jvp` at the end of this module; see `implicit.py`).
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from .._linalg import dense, range_space
from .._misc import add_rows, is_concrete, tol_floor
from .._results import RESULTS
from .._system import kinematics as kin
from . import implicit, newton
from .newmark import AbstractNewmarkFamily, Newmark


class State(eqx.Module):
    """The integrator state at one time: everything a step needs, nothing derived twice.

    `history` is what HHT-α carries to the next step: the eq.-5 accelerations q̄̈ at this time
    (state-space form), or (C_qᵀλ − Q) here (the literal eq. 11).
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




KEPT_CONTRACTION = 0.05
"""Modified Newton refreshes its kept matrix (at the current iterate) when a correction
reduced the residual by less than this factor. On the 8-element planar cable at h = 2.5e-4,
0.25 let the matrix age over hundreds of steps (3 → 7 evaluations per step). µs per step,
HHT / Newmark, one pinned CPU, this threshold for every correction (before
`KEPT_FIRST_CONTRACTION`):

- 0.02: 98 / 129 at h = 2e-3, 90 / 93 at 1e-3, 53 / 52 at 2.5e-4;
- 0.05: 98 / 95 at 2e-3, 82 / 81 at 1e-3;
- 0.1: 95 / 102, 81 / 77, 65 / 60.

`"newton"` takes 93–100 at every h (README, stop 24)."""

KEPT_FIRST_CONTRACTION = 0.3
"""The same test for a step's first correction, from the last step's accelerations q̈_n:
that one is limited by the nonlinearity over the step as well (a fresh matrix reduces the
residual only 58× at h = 2e-3 on the 8-element cable, a kept one 6.5×), so refreshing after
it pays only when it was far off. µs per step, HHT / Newmark, pinned, against 0.05 for it
too: 97 / 94 against 102 / 104 at 2e-3, 72 / 69 against 85 / 84 at 1e-3, level (±3) at
5e-4 and 2.5e-4 (5.6–5.9 evaluations per step against 4.7–5.5 there)."""

KEPT_CK_CHANGE = 0.25
"""Modified Newton keeps its matrix from the last step while c_K changed by at most this
fraction (an adaptive step size): see `TLISMNI._outer_aux0`."""


def _rarely(pred, fn, otherwise):
    """`fn()` where `pred` holds, else `otherwise`: `lax.cond` for a branch that is rarely
    taken, written as a `while` loop of at most one trip. Alone they are the same; under
    `vmap` (the members of a sweep) `cond` becomes `select` and runs `fn` for every member at
    every call, while the loop runs it only when some member's `pred` holds."""
    return lax.while_loop(lambda c: c[0], lambda c: (jnp.zeros_like(c[0]), fn()),
                          (pred, otherwise))[1]  # fmt: skip


def _inf_norm(x):
    return jnp.max(jnp.abs(x), initial=0.0)


def _solve_eq5(model, alpha, t, q, qd, Cq, history, linear_solver="dense", factors=None):
    """Eq. 5, or the literal eq. 11 of HHT: with μ = (1+α)λ,
    [[M, C_qᵀ], [C_q, 0]] [q̈; μ] = [(1+α)Q + α(C_qᵀλ − Q)_n ; Q_d].
    Returns q̈, λ and the force residual C_qᵀλ − Q (eq. 11's history term).
    `linear_solver`: "dense" (LU of the augmented matrix) or "sparse" (the range-space
    method with M solved block by block, `Model.mass_solve`, by back substitution with
    `factors` when given)."""
    Q = model.generalized_forces(t, q, qd)
    Qd = kin.acceleration_rhs(model, q, qd, t)
    rhs = (1 + alpha) * Q + alpha * history
    if linear_solver == "sparse":
        # 3-D bodies: M + C_nᵀWC_n for the normalization rows C_n (positive definite) and
        # r + C_nᵀW(Q_d)_n; the same solution, since C_n q̈ = (Q_d)_n.
        shift = model.normalization_shift(q)
        if shift is not None:
            w, grad_c = shift
            k = w.shape[0]
            idx = model.bodies.index.array
            rhs = add_rows(rhs, idx, (w * Qd[:k])[:, None] * grad_c)
        solve_M = lambda B: model.mass_solve(q, B, factors or None, shift)  # noqa: E731
        qdd, mu = range_space.solve_augmented(solve_M, Cq, rhs, Qd,
                                              separate=_constant_mass_and_jacobian(model))
    else:
        qdd, mu = dense.solve_augmented(model.mass_matrix(q), Cq, rhs, Qd)
    lam = mu / (1 + alpha)
    return qdd, lam, Cq.T @ lam - Q


def _constant_mass_and_jacobian(model) -> bool:
    """Meshes alone (a constant mass matrix) and a constant C_q (static)."""
    return model.bodies is None and model.n_constraints > 0 and model.constant_constraint_jacobian


def _accelerations(model, integrator, t, q, qd, Cq, dep, ind, history, linear_solver, factors):
    """Step 6: the accelerations and multipliers at (q, q̇), and the new HHT history.

    Newmark: eq. 5. HHT, state-space form (default): the eq.-5 accelerations q̄̈ with the
    HHT weighting applied to the independent ones,
        q̈_i = (1 + α) q̄̈_i,{n+1} − α q̄̈_i,n,
    and q̈_d from C_q q̈ = Q_d — HHT-α applied to the ODE the independent coordinates obey.
    HHT, form "eq11": the paper's eq. 11 literally (see `HHT`)."""
    alpha = integrator.alpha
    if alpha != 0 and integrator.form == "eq11":
        return _solve_eq5(model, alpha, t, q, qd, Cq, history, linear_solver, factors)
    qbar, lam, _ = _solve_eq5(model, 0.0, t, q, qd, Cq, history, linear_solver, factors)
    if alpha == 0:
        return qbar, lam, qbar
    # α P (q̄̈ − q̄̈_n), with P the projection onto C_q x = 0 that keeps the independent part.
    b = alpha * (qbar - history)
    b = b.at[dep].set(dense.solve_dependent(Cq[:, dep], -Cq[:, ind] @ b[ind]), unique_indices=True)
    return qbar + b, lam, qbar


class TLISMNI(eqx.Module):
    """The TLISMNI solver.

    **Arguments:**

    - `integrator`: [`Newmark`][] (default: trapezoidal) or [`HHT`][].
    - `rtol`, `atol`: outer-loop tolerances; a step has converged when
      ‖Δq̈‖∞ ≤ atol + rtol‖q̈‖∞ and ‖C_qᵀΔλ‖∞ ≤ atol + rtol‖C_qᵀλ‖∞ for the increments of one
      outer iteration (fixed point, Anderson; the constraint force, which stays well defined
      where λ does not: at a change point, where C_q loses rank), or when the residual of the
      equation the Newton strategies solve is ‖G(a) − a‖∞ ≤ atol + rtol‖q̈‖∞ (a = q̈_i; λ is
      a function of a). When the decreasing increments stop decreasing while within
      `stall_factor` × the tolerance, or while βh²‖Δq̈‖∞ is below the resolution of the
      positions (max(inner_tol, ε‖q‖∞) over the dependent block's conditioning: float32 on
      stiff meshes, near-singular configurations), the iteration has reached the round-off
      floor (NOTES.md) and is accepted; a monotonically growing increment (divergence) never
      is.
    - `max_outer_iterations`: cap on the outer loop.
    - `inner_tol`: the inner Newton loop stops when ‖C(q, t)‖∞ ≤ inner_tol.
    - `max_inner_iterations`: cap on each inner loop.
    - `predict_dependent`: start the step's first inner loop from the Newmark prediction of
      the dependent coordinates (section 5, item 5); otherwise from their values at t_n.
      Later outer iterations start from the latest dependent coordinates either way.
    - `repartition`: when to choose the partition (step 1).
        - `"every_step"` (default): at the start of every step, as section 4 states it. The
          partition is then a function of the configuration alone, which keeps the
          trapezoidal rule time-reversible: on the seed's 3-D pendulum (whose Euler
          parameters force a switch twice per period) the energy error stays bounded
          (1.1e-5 J at h = 1e-3), where history-dependent switching drifts (4e-4 J per
          period with `"on_ill_conditioning"`; `benchmarks/partitioning.py`).
        - `"on_ill_conditioning"`: keep the partition (and with it the sparsity pattern of
          eqs. 9–10, section 5 item 1) until the dependent block's conditioning
          (`dense.dependent_block_rcond`) falls below `repartition_ratio` times its value
          when the partition was chosen.
        - `"never"`: the initial partition throughout (fails where it becomes singular).
    - `rank_tol`: relative pivot below which C_q counts as rank deficient (initialization).
    - `linear_solver`: how eq. 5 is solved.
        - `"dense"`: LU of the (n + m) augmented matrix. Best for small systems.
        - `"sparse"`: the range-space method — M solved block by block (banded Cholesky for
          ANCF meshes, closed form per rigid body; `Model.mass_solve`), then the m × m Schur
          complement; M is never formed and the cost per solve is linear in n. 3-D bodies'
          Euler-parameter blocks (singular) are shifted by their normalization rows,
          M_b + w ∇c∇cᵀ (`Model.normalization_shift`), which leaves the solution unchanged.
        - `"auto"` (default): sparse, for every model, alone or in a batch ([`sweep`][]);
          measured in `TLISMNI.linear_solver_for`.
    - `outer`: the outer loop on the accelerations (eq. 8 in the independent ones, a).
        - `"fixed_point"` (default, the paper's): a ← G(a), one outer iteration (steps
          3–6). Converges only while h is small against the highest natural period
          (contraction ≈ βh²ω²_max; `benchmarks/stability.py`).
        - `"anderson"`: the same fixed point, accelerated by Anderson mixing over the last
          `anderson_depth` iterates (no Jacobian; widens the convergent range of h a
          little and saves iterations where the fixed point converges slowly).
        - `"newton"`: Newton's method on a − G(a) = 0. With `newton_jacobian="structured"`
          (default) each iteration solves with the Newton matrix M + βh²K + γhD of
          structural dynamics bordered by C_q (`_integrator/newton.py`), K and D by
          autodiff: assembled densely (`jax.jacfwd`) on the dense path, from the element
          Hessians into each mesh's band on the sparse path — no step-size limit from
          stiffness, and the cost of a banded factorization per iteration. With
          `newton_jacobian="iteration"`, the exact G_a by forward mode through one
          iteration (n − m directions, a dense (n − m) solve): for small systems.
        - `"modified_newton"`: as `"newton"`, with the matrix (and its factorization) kept
          from iteration to iteration and from step to step (section 5, item 1) while the
          iteration contracts at least 20× per correction (`KEPT_CONTRACTION`; 3.3× for a
          step's first, `KEPT_FIRST_CONTRACTION`) and the
          step size stays within 25 % in c_K (`KEPT_CK_CHANGE`), refreshed at the current
          iterate when not: linear convergence, much cheaper iterations (back substitution;
          for a small mesh with affine constraints one matrix–vector product,
          `newton.with_operator`). The correction is `newton.kept_correction`, whose
          contraction is the matrix's relative staleness. Kept across steps by `simulate`,
          `simulate_adaptive`, `sweep` and `simulate_to_disk` (`TLISMNI.prepare`); a bare
          `step` on a state without `kept` makes the matrix at the step's start. Measured on
          the 8-element planar cable (`benchmarks/peers/interleaved.py`): at h ≤ 5e-4 it is
          the fastest strategy (5–6 evaluations per step against Newton's 3, at a fraction
          of the cost each), and at 1e-3 and 2e-3 faster than `"newton"` by 1.3× and
          1.03–1.07× (two runs). (With `"iteration"`, G_a from the step's first
          iteration, kept within the step.)
    - `anderson_depth`: how many past iterates Anderson mixing uses.
    - `newton_jacobian`: `"structured"` or `"iteration"` (see `outer`).
    - `stall_factor`: how far above the tolerance an iteration that has stopped improving
      (the round-off floor) is still accepted; None: 100 for the fixed point and Anderson,
      1e4 for the Newton strategies. The floor of the accelerations grows with the
      stiffness, as ε·ω²_max·|q|: measured ~50–400× the default tolerance for an
      8-element steel (E = 2×10¹¹) beam at dt = 1e-3, where Newton's quadratic convergence
      makes a stall unambiguous. A diverging iteration (growing increments) is never
      accepted.
    - `reuse_factorization`: on the sparse path, factor the (constant) mesh mass matrices
      once at `init` and reuse the factors in every solve (`State.factors`); False
      refactors in every solve (slower, the same numbers; for measuring the saving).

    Tolerances are floored at a few ulps of the model's dtype, so float32 runs never ask for
    convergence below round-off.
    """

    integrator: AbstractNewmarkFamily = Newmark()
    rtol: float = eqx.field(default=1e-8, static=True)
    atol: float = eqx.field(default=1e-8, static=True)
    max_outer_iterations: int = eqx.field(default=50, static=True)
    inner_tol: float = eqx.field(default=1e-12, static=True)
    max_inner_iterations: int = eqx.field(default=25, static=True)
    predict_dependent: bool = eqx.field(default=True, static=True)
    repartition: str = eqx.field(default="every_step", static=True)
    repartition_ratio: float = eqx.field(default=0.1, static=True)
    rank_tol: float = eqx.field(default=1e-9, static=True)
    linear_solver: str = eqx.field(default="auto", static=True)
    outer: str = eqx.field(default="fixed_point", static=True)
    reuse_factorization: bool = eqx.field(default=True, static=True)
    anderson_depth: int = eqx.field(default=5, static=True)
    newton_jacobian: str = eqx.field(default="structured", static=True)
    stall_factor: float | None = eqx.field(default=None, static=True)

    def __check_init__(self):
        if not (self.rtol >= 0 and self.atol >= 0 and self.rtol + self.atol > 0):
            raise ValueError("TLISMNI needs rtol >= 0, atol >= 0, not both zero.")
        if self.inner_tol <= 0:
            raise ValueError("TLISMNI needs inner_tol > 0.")
        if self.max_outer_iterations < 1 or self.max_inner_iterations < 1:
            raise ValueError("TLISMNI needs iteration caps >= 1.")
        if self.repartition not in ("every_step", "on_ill_conditioning", "never"):
            raise ValueError(
                "TLISMNI(repartition=...) must be 'every_step', 'on_ill_conditioning' or "
                f"'never'; got {self.repartition!r}."
            )
        if not (0 < self.repartition_ratio < 1):
            raise ValueError("TLISMNI needs 0 < repartition_ratio < 1.")
        if self.outer not in ("fixed_point", "anderson", "newton", "modified_newton"):
            raise ValueError("TLISMNI(outer=...) must be 'fixed_point', 'anderson', 'newton' "
                             f"or 'modified_newton'; got {self.outer!r}.")
        if self.newton_jacobian not in ("structured", "iteration"):
            raise ValueError("TLISMNI(newton_jacobian=...) must be 'structured' or 'iteration'; "
                             f"got {self.newton_jacobian!r}.")
        if not (isinstance(self.anderson_depth, int) and self.anderson_depth >= 1):
            raise ValueError("TLISMNI(anderson_depth=...) must be an integer >= 1; "
                             f"got {self.anderson_depth!r}.")
        if self.linear_solver not in ("auto", "dense", "sparse"):
            raise ValueError("TLISMNI(linear_solver=...) must be 'auto', 'dense' or 'sparse'; "
                             f"got {self.linear_solver!r}.")

    # ---- the linear solver for eq. 5 ----------------------------------------------------------
    def linear_solver_for(self, model) -> str:
        """`"dense"` or `"sparse"`: the path eq. 5 takes for `model` (a static choice).
        `"auto"` is sparse for every model: rigid bodies' blocks in closed form, mesh blocks
        by back substitution with the banded factor computed once at `init`, and the m × m
        Schur complement written out up to 4 × 4 (`_linalg/small.py`), against one LU of the
        (n + m) augmented matrix. Measured (2-core CPU, interleaved, best of 7; one eq.-5
        evaluation of the independent-coordinate ODE, `simulate_diffrax`'s vector field, in a
        compiled loop): planar pendulum (n = 3) 3.9 against 6–10 µs, 3-D pendulum (n = 7) 11–17
        against 30–37 µs, planar four-bar (n = 9) and 3-D four-bar (n = 21) level within the
        noise. TLISMNI steps (`simulate`, 1000 steps): planar pendulum 21 900 against
        10 100 steps/s; 3-D pendulum and four-bar level within the noise (3 000–3 700
        steps/s); every mesh faster sparse (1 planar cable element, n = 8: level; 8 elements,
        n = 36: 11 600 against 6 500 steps/s). Under `jax.vmap` the dense path's LU is one
        LAPACK call per member, while the sparse path is array operations across the batch.
        Initialization of a model without a mesh keeps the dense KKT projection
        (`_project`), which converges from far off the constraint manifold."""
        return "sparse" if self.linear_solver == "auto" else self.linear_solver

    def for_batch(self, model) -> TLISMNI:
        """This solver with `"auto"` resolved (`linear_solver_for(model)`): what [`sweep`][]
        runs each member with."""
        if self.linear_solver != "auto":
            return self
        return dataclasses.replace(self, linear_solver=self.linear_solver_for(model))

    @property
    def _stall_limit(self) -> float:
        if self.stall_factor is not None:
            return float(self.stall_factor)
        return 100.0 if self.outer in ("fixed_point", "anderson") else 1e4

    # ---- tolerances scaled to the dtype --------------------------------------------------------
    def _constraint_tol(self, q):
        eps = jnp.finfo(q.dtype).eps
        return jnp.maximum(self.inner_tol, 8 * eps * (1 + _inf_norm(q)))

    # ---- Step 1: coordinate partitioning ------------------------------------------------------
    # The partition is a discrete choice: no derivative flows through it (stop_gradient).
    def _partition(self, Cq):
        Cq = lax.stop_gradient(Cq)
        dep, ind, _ = dense.full_pivot_partition(Cq)
        return dep, ind, dense.dependent_block_rcond(Cq[:, dep])

    def _maybe_repartition(self, model, state, h):
        mode = self.repartition
        if mode == "never" or model.n_constraints == 0 or model.constant_constraint_jacobian:
            # (A constant C_q keeps the partition of `init`: a cable pinned to the ground
            # skips a full-pivoting elimination per step, 0–6 % of its Newton step.)
            return state.dep, state.ind, state.rcond_ref, jnp.array(False)
        if mode == "every_step":
            # Chosen at the predicted mid-step configuration, so that a step and its time
            # reverse see the same partition up to O(h²). (rcond_ref is not needed here.)
            q_mid = state.q + 0.5 * h * state.qd + 0.125 * h**2 * state.qdd
            Cq_mid = lax.stop_gradient(kin.constraint_jacobian(model, q_mid, state.t + h / 2))
            dep, ind, _ = dense.full_pivot_partition(Cq_mid)
            n = state.q.shape[0]
            changed = jnp.any(dense.column_mask(dep, n) != dense.column_mask(state.dep, n))
            return dep, ind, state.rcond_ref, changed
        # "on_ill_conditioning": keep the partition until its dependent block degrades.
        Cq = lax.stop_gradient(kin.constraint_jacobian(model, state.q, state.t))
        rcond = dense.dependent_block_rcond(Cq[:, state.dep])
        need = rcond < self.repartition_ratio * state.rcond_ref
        dep, ind, ref = _rarely(need, lambda: self._partition(Cq),
                                (state.dep, state.ind, state.rcond_ref))  # fmt: skip
        return dep, ind, ref, need

    # ---- Step 4: inner Newton loop (eq. 9) -----------------------------------------------------
    def _newton(self, model, q, t, dep):
        """Newton–Raphson on C(q_i, q_d, t) = 0 for q_d from q (eq. 9). Returns
        (q, C_q at q, iterations, converged)."""
        tol = self._constraint_tol(q)
        C, Cq = kin.constraints_and_jacobian(model, q, t)

        def cond(carry):
            q, C, Cq, it = carry
            bad = _inf_norm(C) > tol
            return bad & (it < self.max_inner_iterations) & jnp.all(jnp.isfinite(C))

        def body(carry):
            q, C, Cq, it = carry
            dq = dense.solve_dependent(Cq[:, dep], -C)
            q = q.at[dep].add(dq, unique_indices=True)
            C, Cq = kin.constraints_and_jacobian(model, q, t)
            return q, C, Cq, it + 1

        q, C, Cq, it = lax.while_loop(cond, body, (q, C, Cq, jnp.array(0)))
        return q, Cq, it, _inf_norm(C) <= tol

    def _inner_loop(self, model, q, t, dep):
        """Step 4, differentiable: `_newton`, with the tangent of its solution from the
        implicit function theorem (`_inner_loop_jvp`)."""
        return _inner_loop(model, q, t, dep, solver=self)

    # ---- Step 5: dependent velocities (eq. 10) -------------------------------------------------
    @staticmethod
    def _dependent_velocities(model, q, qd, t, Cq, dep, ind):
        Ct = kin.constraint_time_derivative(model, q, t)
        rhs = -Ct - Cq[:, ind] @ qd[ind]
        return qd.at[dep].set(dense.solve_dependent(Cq[:, dep], rhs), unique_indices=True)

    # ---- Steps 3–6: one outer iteration ----------------------------------------------------------
    def _iterate(self, model, state, h, dep, ind, qdd_k, q_prev, k):
        """One outer iteration from the accelerations q̈_k (only their independent part is
        used): Newmark (step 3), inner loop (step 4), velocities (step 5), eq. 5 (step 6).
        Returns (q, q̇, q̈, λ, history, inner iterations, inner converged, C_q at q)."""
        t1 = state.t + h
        # Step 3: independent coordinates and velocities from eqs. 6–7. The same formulas
        # predict the dependent ones for the first inner loop of the step (section 5,
        # item 5); later outer iterations start from the latest dependent coordinates,
        # which are closer once the outer loop settles (measured: 2.6 vs 3.4 inner
        # iterations per step at h = 1e-3, `benchmarks/predictor.py`).
        q_pred, qd_pred = self.integrator(h, state.q, state.qd, state.qdd, qdd_k)
        dep_mask = jnp.zeros(state.q.shape, bool).at[dep].set(True, unique_indices=True)
        use_latest = dep_mask & ((k > 0) | (not self.predict_dependent))
        q_start = jnp.where(use_latest, q_prev, q_pred)
        # Step 4: inner loop.
        q, Cq, n_inner, inner_ok = self._inner_loop(model, q_start, t1, dep)
        if _constant_mass_and_jacobian(model):
            # The same C_q as a function of the model alone: what eq. 5 and the Newton
            # operator derive from it (M⁻¹C_qᵀ, the Schur complement, B) XLA then computes
            # once, outside the loops.
            Cq = kin.constraint_jacobian(model, model.q0, jnp.zeros_like(t1))
        # Step 5: dependent velocities.
        qd = self._dependent_velocities(model, q, qd_pred, t1, Cq, dep, ind)
        # Step 6 (eq. 5 / 11).
        qdd, lam, history = _accelerations(model, self.integrator, t1, q, qd, Cq, dep, ind,
                                           state.history, self.linear_solver_for(model),
                                           state.factors)  # fmt: skip
        return q, qd, qdd, lam, history, n_inner, inner_ok, Cq

    # ---- the outer loop ------------------------------------------------------------------------
    def _outer_aux0(self, model, state, h, dep, ind, n_ind, consts=None):
        """The initial value of what a strategy carries from one outer iteration to the
        next: nothing (fixed point, Newton), Anderson's history, or the kept matrix of
        modified Newton."""
        dtype = state.q.dtype
        if self.outer == "anderson":
            z = jnp.zeros((self.anderson_depth, n_ind), dtype)
            return dict(dF=z, dG=z, f=jnp.zeros(n_ind, dtype), g=jnp.zeros(n_ind, dtype))
        if self.outer != "modified_newton":
            return jnp.zeros(0, dtype)  # (an array: the custom JVP's outputs must be arrays)
        if self.newton_jacobian == "iteration":
            return jnp.zeros((n_ind, n_ind), dtype)
        # Modified Newton's matrix, at the converged state the step starts from (t_n, q_n,
        # q̇_n, λ_n): the first iterate's multipliers come from the fixed-point map, which
        # for a stiff system is far off, and the curvature of the constraints weighs them.
        c_k, c_d = newton.coefficients(self.integrator, h)

        def fresh():
            Cq = kin.constraint_jacobian(model, state.q, state.t)
            nm = newton.assemble(model, self.linear_solver_for(model), state.t, state.q,
                                 state.qd, state.lam, Cq, c_k, c_d, consts)  # fmt: skip
            return newton.with_operator(model, nm, state.q, Cq, dep, ind, consts)

        if not state.kept:
            return fresh()
        # The matrix kept from the last step, unless it was made for another step size: a
        # relative change δ of c_K = (1+α)βh² contracts the stiff modes by only δ.
        nm, c_k_kept = state.kept
        stale = ~(jnp.abs(c_k_kept - c_k) <= KEPT_CK_CHANGE * c_k)
        return _rarely(stale, fresh, nm)

    def _outer_loop(self, model, state, h, dep, ind):
        """Iterate `_iterate` to convergence (a `lax.while_loop`). Returns the loop's carry."""
        dtype = state.q.dtype
        rtol, atol = tol_floor(dtype, self.rtol), tol_floor(dtype, self.atol)

        limit = self._stall_limit
        # Where the iteration has stalled, the floor its increments settle at: a q̈ increment
        # moves the positions by βh²Δq̈ (eq. 7), and one that moves them less than the step
        # resolves them is round-off (`_position_resolution`). A stall is accepted within
        # `limit` × the tolerance, or with the accelerations at that floor and the constraint
        # force resolved relatively no worse than they are (both are images of the same
        # round-off in q: M q̈ + C_qᵀλ = Q).
        beta_h2 = self.integrator.beta * h**2
        resolution = _position_resolution(self, model, state, dep)

        def at_floor(d_a):
            return beta_h2 * d_a <= resolution

        def error(qdd_new, lam_new, qdd_old, lam_old, Cq):
            """(err, stall_ok). The multipliers' increment is tested as the constraint force
            C_qᵀΔλ it makes: near a singular configuration (a change point) λ is ill-determined
            along the vanishing singular direction of C_q, while C_qᵀλ stays well defined."""
            d_a = _inf_norm(qdd_new - qdd_old)
            e_a = d_a / (atol + rtol * _inf_norm(qdd_new))
            e_l = _inf_norm(Cq.T @ (lam_new - lam_old)) / (atol + rtol * _inf_norm(Cq.T @ lam_new))
            floor = at_floor(d_a)
            stall_ok = (((e_a <= limit) | floor) & ((e_l <= limit) | (floor & (e_l <= e_a))))
            return jnp.maximum(e_a, e_l), stall_ok

        # The Newton strategies solve F(a) = a − G(a) = 0, and their test is its residual
        # at the point just evaluated: ‖G(a) − a‖∞ ≤ atol + rtol‖q̈‖∞. (For the fixed point
        # the residual is the increment, a_{k+1} − a_k.) The increment of the outputs,
        # G(a_k) − G(a_{k−1}), measures the error of the previous iterate, so testing it
        # costs one evaluation more: on the 8-element cable at dt = 2e-3 the residual is
        # within the tolerance at the third evaluation, while the increments (of q̈ and of
        # λ) are not until the fourth.
        newton_like = self.outer in ("newton", "modified_newton")
        structured_newton = newton_like and self.newton_jacobian == "structured"

        def residual(qdd_new, a):
            d_a = _inf_norm(qdd_new[ind] - a)
            e_a = d_a / (atol + rtol * _inf_norm(qdd_new))
            return e_a, (e_a <= limit) | at_floor(d_a)

        def cond(c):
            ok = c["inner_ok"] & c["finite"]
            return (~_converged(c)) & (c["k"] < self.max_outer_iterations) & ok

        def G(a, c):
            """One outer iteration from the independent accelerations a: (G(a), outputs)."""
            qdd_k = c["qdd"].at[ind].set(a, unique_indices=True)
            out = self._iterate(model, state, h, dep, ind, qdd_k, c["q"], c["k"])
            return out[2][ind], out

        linear_solver = self.linear_solver_for(model)
        c_k, c_d = newton.coefficients(self.integrator, h)
        # The matrix's model-only parts, outside the loop (and the refresh's conditional).
        consts = newton.constants(model, linear_solver, dep, ind) if structured_newton else None

        def structured_matrix(out):
            q, qd, _, lam = out[:4]
            nm = newton.assemble(model, linear_solver, state.t + h, q, qd, lam, out[7],
                                 c_k, c_d, consts)  # fmt: skip
            if self.outer == "modified_newton":
                nm = newton.with_operator(model, nm, q, out[7], dep, ind, consts)
            return nm

        def structured_step(a, out, nm):
            """a + Δ_i: the Newton correction with the matrix `nm` (`newton.correction`)."""
            q, qd, _, lam = out[:4]
            # Modified Newton's matrix may be stale: its correction solves for Mρ − K̃_oρ,
            # whose contraction is the staleness alone. Newton's matrix is at this iterate,
            # so its element blocks are K̃ here and can apply it.
            if self.outer == "modified_newton":
                return a + newton.kept_correction(model, nm, state.t + h, q, qd, lam, out[7],
                                                  dep, ind, out[2][ind] - a, c_k, c_d)  # fmt: skip
            Kv = lambda v: newton.apply_stiffness(model, state.t + h, q, qd, lam, c_k, c_d, v,  # noqa: E731
                                                  nm)  # fmt: skip
            return a + newton.correction(model, nm, out[7], dep, ind, out[2][ind] - a, Kv)

        def anderson(a, g, aux, k):
            """Anderson mixing (type II, depth `anderson_depth`) of the fixed point a ← g."""
            f = g - a
            dF, dG = aux["dF"], aux["dG"]
            slot = (k - 1) % dF.shape[0]
            push = k > 0
            dF = jnp.where(push, dF.at[slot].set(f - aux["f"]), dF)
            dG = jnp.where(push, dG.at[slot].set(g - aux["g"]), dG)
            # γ = argmin ‖f − ΔFᵀγ‖ over the stored differences (unused rows are zero, and
            # the minimum-norm solution gives them γ = 0).
            gam = jnp.linalg.lstsq(dF.T, f)[0]
            a_next = g - dG.T @ gam
            a_next = jnp.where(jnp.all(jnp.isfinite(a_next)), a_next, g)
            return a_next, dict(dF=dF, dG=dG, f=f, g=g)

        def iteration_newton(a, c):
            """Newton with G_a by forward mode through one iteration: the next point, the
            outputs at a and what is kept (modified Newton: I − G_a of the first iteration)."""
            if self.outer == "newton":
                J, out = jax.jacfwd(G, has_aux=True)(a, c)
                jac = jnp.eye(a.shape[0], dtype=a.dtype) - J
            else:  # modified Newton: I − G_a from the step's first iteration, kept
                def fresh():
                    J, out = jax.jacfwd(G, has_aux=True)(a, c)
                    return jnp.eye(a.shape[0], dtype=a.dtype) - J, out

                def kept():
                    return c["aux"], G(a, c)[1]

                jac, out = lax.cond(c["k"] == 0, fresh, kept)
            # Newton on F(a) = a − G(a) = 0:  a ← a + (I − G_a)⁻¹ (G(a) − a).
            kept = jac if self.outer == "modified_newton" else c["aux"]
            return a + jnp.linalg.solve(jac, out[2][ind] - a), out, kept

        def structured_advance(c):
            """The structured Newton correction from the carry's point a, whose outputs the
            carry holds, and the matrix used: for modified Newton the kept one unless the
            iteration has stopped contracting 4× per iteration (a stiff system amplifies the
            matrix's error by βh²ω²_max), then refreshed at the current iterate."""
            out = (c["q"], c["qd"], c["qdd"], c["lam"], None, None, None, c["Cq"])
            if self.outer == "newton":
                return structured_step(c["a"], out, structured_matrix(out)), c["aux"]
            # (c["k"] == 2: the step's first correction, from q̈_n, has just been tested)
            theta = jnp.where(c["k"] == 2, KEPT_FIRST_CONTRACTION, KEPT_CONTRACTION)
            slow = (c["k"] >= 2) & ~(c["err"] <= theta * c["err_prev"])
            nm = lax.cond(slow, lambda: structured_matrix(out), lambda: c["aux"])
            return structured_step(c["a"], out, nm), nm

        def record(c, a, out, err, aux):
            """The carry after an evaluation at a with outputs `out` and test value `err`."""
            q, qd, qdd, lam, history, n_inner, inner_ok, Cq = out
            finite = jnp.all(jnp.isfinite(qdd)) & jnp.all(jnp.isfinite(lam))
            new = dict(
                qdd=qdd, lam=lam, q=q, qd=qd, history=history, k=c["k"] + 1,
                n_inner=c["n_inner"] + n_inner, err=err[0], stall_ok=err[1], err_prev=c["err"],
                err_prev2=c["err_prev"], inner_ok=inner_ok, finite=finite, a=a, aux=aux,
            )  # fmt: skip
            return dict(new, Cq=Cq) if structured_newton else new

        def body(c):
            a = c["a"]
            if self.outer == "fixed_point":
                a_next, out = G(a, c)
                aux = c["aux"]
            elif self.outer == "anderson":
                g, out = G(a, c)
                a_next, aux = anderson(a, g, c["aux"], c["k"])
            else:
                a_next, out, aux = iteration_newton(a, c)
            qdd, lam = out[2], out[3]
            err = residual(qdd, a) if newton_like else error(qdd, lam, c["qdd"], c["lam"], out[7])
            return record(c, a_next, out, err, aux)

        def evaluate(c, a):
            """Structured Newton: the evaluation at a and its residual test."""
            out = G(a, c)[1]
            return record(c, a, out, residual(out[2], a), c["aux"])

        def newton_body(c):
            """Structured Newton: the correction from the last evaluation, then the next
            evaluation. The first evaluation comes before the loop, so the loop ends right
            after a passing test: no correction (nor matrix) is computed after the last
            evaluation, and the body has no conditional, whose branches XLA cannot move loop
            invariants out of (the element Hessians' constant parts, recomputed at every
            correction inside one: 30 against 20 µs per matrix on the 8-element cable)."""
            a_next, aux = structured_advance(c)
            return evaluate(dict(c, aux=aux), a_next)

        inf = jnp.array(jnp.inf, dtype)
        n_ind = ind.shape[0]
        init = dict(
            qdd=state.qdd, lam=state.lam, q=state.q, qd=state.qd,
            history=state.history, k=jnp.array(0), n_inner=jnp.array(0), err=inf,
            stall_ok=jnp.array(False),
            err_prev=inf, err_prev2=inf, inner_ok=jnp.array(True), finite=jnp.array(True),
            a=state.qdd[ind], aux=self._outer_aux0(model, state, h, dep, ind, n_ind, consts),
        )  # fmt: skip
        if structured_newton:
            return lax.while_loop(cond, newton_body, evaluate(init, init["a"]))
        return lax.while_loop(cond, body, init)

    # ---- one step -----------------------------------------------------------------------------
    def step(self, model, state: State, dt) -> tuple[State, StepStats]:
        """Advance `state` by `dt`. Pure: the same inputs give the same outputs, and a
        converged result satisfies eq. 8 to the tolerances. Differentiable in the model, the
        state and `dt` (forward and reverse mode) by implicit differentiation of eq. 8."""
        h = jnp.asarray(dt, state.q.dtype)
        dep, ind, rcond_ref, repartitioned = self._maybe_repartition(model, state, h)
        c = _outer_loop(model, state, h, dep, ind, solver=self)

        converged = _converged(c)
        result = RESULTS.where(converged, RESULTS.successful, RESULTS.outer_max_iterations)
        result = RESULTS.where(c["inner_ok"], result, RESULTS.inner_max_iterations)
        finite = c["finite"] & jnp.all(jnp.isfinite(c["q"])) & jnp.all(jnp.isfinite(c["qd"]))
        # Non-finite values while the increments are far above the tolerance (the relative
        # measure saturates at 1/rtol as the accelerations blow up): the outer iteration
        # diverged (the fixed point's contraction βh²ω²_max > 1); reported as such, with its
        # last finite increment.
        diverged = jnp.isfinite(c["err_prev"]) & (c["err_prev"] > 1e3)
        broken = RESULTS.where(diverged, RESULTS.outer_diverged, RESULTS.nonfinite)
        result = RESULTS.where(finite, result, broken)
        err = jnp.where(jnp.isfinite(c["err"]), c["err"], c["err_prev"])

        kept = state.kept
        if kept and self._keeps_matrix:
            c_k = lax.stop_gradient(newton.coefficients(self.integrator, h)[0])
            kept = (c["aux"], c_k)
        new_state = State(state.t + h, c["q"], c["qd"], c["qdd"], c["lam"], c["history"], dep,
                          ind, rcond_ref, state.factors, kept)  # fmt: skip
        res_c = _inf_norm(model.constraints(lax.stop_gradient(c["q"]), state.t + h))
        stats = StepStats(c["k"], c["n_inner"], repartitioned, result, err, res_c)
        return new_state, stats

    @property
    def _keeps_matrix(self) -> bool:
        return self.outer == "modified_newton" and self.newton_jacobian == "structured"

    def prepare(self, model, state: State) -> State:
        """`state` ready for a run of steps: modified Newton (structured) keeps its matrix
        from step to step in `State.kept`, which starts as the factored mass matrix
        (c_K = 0, so the first step makes the matrix for its step size). Other strategies
        keep nothing: `state` as it is. A state without `kept` still steps (modified Newton
        then makes its matrix at the start of every step)."""
        if not self._keeps_matrix or state.kept:
            return state
        zero = jnp.zeros((), state.q.dtype)
        Cq = kin.constraint_jacobian(model, state.q, state.t)
        nm = newton.assemble(model, self.linear_solver_for(model), state.t, state.q, state.qd,
                             state.lam, Cq, zero, zero)  # fmt: skip
        nm = newton.with_operator(model, nm, state.q, Cq, state.dep, state.ind)
        return dataclasses.replace(state, kept=(lax.stop_gradient(nm), zero))

    # ---- consistent initial conditions --------------------------------------------------------
    def _project(self, model, q0, t0, rank_ok):
        """The point of C(q, t0) = 0 nearest to q0: q = q0 − C_q(q)ᵀw with C(q, t0) = 0.

        Minimum-norm Gauss–Newton steps q ← q − C_qᵀ(C_q C_qᵀ)⁻¹C reach the manifold
        robustly (quadratically near it) but not at its nearest point. Then q − q0 is made
        normal to it:

        - dense path: Newton's method on the optimality (KKT) conditions
          F(q, w) = [q − q0 + C_q(q)ᵀw; C(q, t0)] = 0, whose matrix
          [[I + ∇²(wᵀC), C_qᵀ], [C_q, 0]] carries the curvature of the manifold: quadratic
          convergence from q0 far off the manifold (O(1) offsets, unnormalized Euler
          parameters), where the fixed point below contracts by about |w|·curvature per step
          and fails beyond the manifold's radius of curvature;
        - sparse path (no dense n × n): fixed-point steps
          q ← q0 − C_qᵀ(C_q C_qᵀ)⁻¹[C + C_q(q0 − q)], for q0 near the manifold.

        A consistent q0 passes through unchanged. The nearest point is what makes the result
        a smooth function of q0 and the model, with the derivative of
        `_project_positions_jvp`. Returns (q, w, converged)."""
        dense_kkt = self.linear_solver == "dense" or (self.linear_solver == "auto"
                                                      and not model.meshes)
        if dense_kkt and model.n_constraints:
            return self._project_newton(model, q0, t0, rank_ok)
        tol = self._constraint_tol(q0)
        step_tol = 8 * jnp.finfo(q0.dtype).eps * (1 + _inf_norm(q0))
        q = self._onto_manifold(model, q0, t0, rank_ok)

        def nearest(carry):
            q, _, _, it = carry
            C, Cq = kin.constraints_and_jacobian(model, q, t0)
            w = dense.solve_dependent(Cq @ Cq.T, C + Cq @ (q0 - q))
            q_new = q0 - Cq.T @ w
            return q_new, w, _inf_norm(q_new - q), it + 1

        def moving(carry):
            q, _, dq, it = carry
            return (dq > step_tol) & (it < 50) & jnp.all(jnp.isfinite(q)) & rank_ok

        w0 = jnp.zeros(model.n_constraints, q0.dtype)
        inf = jnp.array(jnp.inf, q0.dtype)
        q, w, _, _ = lax.while_loop(moving, nearest, (q, w0, inf, jnp.array(0)))
        C = model.constraints(q, t0)
        return q, w, (_inf_norm(C) <= tol) & jnp.all(jnp.isfinite(q))

    def _onto_manifold(self, model, q0, t0, rank_ok):
        """Minimum-norm Gauss–Newton steps q ← q − C_qᵀ(C_q C_qᵀ)⁻¹C from q0 until
        ‖C‖∞ ≤ the constraint tolerance (at most 50; stopped by a non-finite q or
        `rank_ok` false): a point on C(q, t0) = 0, not yet the nearest one."""
        tol = self._constraint_tol(q0)

        def gauss_newton(carry):
            q, C, it = carry
            _, Cq = kin.constraints_and_jacobian(model, q, t0)
            q = q - Cq.T @ dense.solve_dependent(Cq @ Cq.T, C)
            return q, model.constraints(q, t0), it + 1

        def off(carry):
            q, C, it = carry
            return (_inf_norm(C) > tol) & (it < 50) & jnp.all(jnp.isfinite(q)) & rank_ok

        C0 = model.constraints(q0, t0)
        return lax.while_loop(off, gauss_newton, (q0, C0, jnp.array(0)))[0]

    def _project_newton(self, model, q0, t0, rank_ok):
        """`_project` on the dense path: Gauss–Newton onto the manifold, then Newton on the
        KKT conditions of min ½|q − q0|² subject to C(q, t0) = 0.

        The two phases are one `lax.while_loop` whose body evaluates C, C_q and the
        curvature ∇²(wᵀC) = ∂(C_q(q)ᵀw)/∂q once, by one forward-mode Jacobian (`jax.jacfwd`
        of q ↦ (C(q), C_q(q)ᵀw)): each call site of the constraints is traced and compiled
        anew, and a model with many joints (the 3-D zoo of `tests/test_joints_forces.py`,
        n = 98) spent 18.5 s compiling a projection with five of them, and now spends 10 s
        (wall time of a first jitted call). The Gauss–Newton
        iterations compute the curvature they do not use; at O(n) forward directions that
        costs a few microseconds, run once per simulation."""
        tol = self._constraint_tol(q0)
        step_tol = 64 * jnp.finfo(q0.dtype).eps * (1 + _inf_norm(q0))
        n, m = q0.shape[0], model.n_constraints
        dtype = q0.dtype

        def derivatives(q, w):
            """C(q), C_q(q) and I + ∇²(wᵀC)(q)."""
            def f(x):
                C, pullback = jax.vjp(lambda y: model.constraints(y, t0), x)
                return (C, pullback(w)[0]), C

            (Cq, H), C = jax.jacfwd(f, has_aux=True)(q)
            return C, Cq, jnp.eye(n, dtype=dtype) + H

        def gauss_newton(q, w, C, Cq, H, it):
            """Phase 0: a minimum-norm step onto the manifold; on it (or after 50 steps),
            the least-squares multipliers of q − q0 start phase 1 at the same q."""
            on = (_inf_norm(C) <= tol) | (it >= 50)
            gram = Cq @ Cq.T
            rhs = jnp.where(on, Cq @ (q0 - q), C)
            y = dense.solve_dependent(gram, rhs)
            q_new = jnp.where(on, q, q - Cq.T @ y)
            return q_new, jnp.where(on, y, w), on.astype(int), jnp.array(jnp.inf, dtype)

        def kkt_newton(q, w, C, Cq, H, it):
            """Phase 1: Newton on F(q, w) = [q − q0 + C_qᵀw; C] = 0."""
            A = jnp.block([[H, Cq.T], [Cq, jnp.zeros((m, m), dtype)]])
            dz = jnp.linalg.solve(A, -jnp.concatenate([q - q0 + Cq.T @ w, C]))
            return q + dz[:n], w + dz[n:], jnp.array(1), _inf_norm(dz[:n])

        def body(carry):
            q, w, phase, _, it = carry
            C, Cq, H = derivatives(q, w)
            q, w, phase, dq = lax.cond(phase == 0, gauss_newton, kkt_newton, q, w, C, Cq, H, it)
            return q, w, phase, dq, it + 1

        def moving(carry):
            q, _, _, dq, it = carry
            return (dq > step_tol) & (it < 100) & jnp.all(jnp.isfinite(q)) & rank_ok

        init = (q0, jnp.zeros(m, dtype), jnp.array(0), jnp.array(jnp.inf, dtype), jnp.array(0))
        q, w, _, _, _ = lax.while_loop(moving, body, init)
        C = model.constraints(q, t0)
        return q, w, (_inf_norm(C) <= tol) & jnp.all(jnp.isfinite(q))

    def for_init(self) -> TLISMNI:
        """This solver with only what `init` reads: `inner_tol`, `rank_tol`,
        `linear_solver`, `reuse_factorization`, and the integrator where it changes the
        initial HHT history (HHT in the literal eq.-11 form). `init` gives the same state for
        both; `tlismni_jax.simulate` compiles its initialization for this one, so solvers
        that differ elsewhere share the compilation."""
        eq11 = self.integrator.alpha != 0 and self.integrator.form == "eq11"
        key = (self.integrator if eq11 else None, self.inner_tol, self.rank_tol,
               self.linear_solver, self.reuse_factorization)  # fmt: skip
        try:
            return _solver_for_init(*key)
        except TypeError:  # an unhashable field (an array in the integrator): not cached
            return _solver_for_init.__wrapped__(*key)

    def init(self, model, t0, q0=None, qd0=None) -> tuple[State, RESULTS]:
        """A consistent initial state from approximate q0, q̇0 (default: the model's).

        Positions are projected onto the nearest point of C(q, t0) = 0 (`_project`),
        velocities orthogonally onto C_q q̇ + C_t = 0, and q̈0, λ0 follow from eq. 5.
        The partition is chosen here. Returns the state and a result code
        (`rank_deficient`, `inconsistent_initial_state`, `redundant_constraints_violated` or
        `successful`).

        Redundant constraints are a static property of the model: a C_q without full row rank
        here is `rank_deficient`. `remove_redundant_constraints` (and `ModelBuilder.build`)
        decide on concrete values which equations to drop (`Model.constraint_rows`); for such
        a model the dropped equations are checked at the projected configuration too, since
        they follow from the kept ones only near the configuration they were decided at.

        Called outside a transformation (concrete model and states), it runs compiled
        (`tlismni_jax._simulate.initial_state`, shared with `simulate`): executed op by op,
        the projection's loops cost seconds — 19 s against 2.6 s compiled for a 3-element
        cable on the sparse path.
        """
        if is_concrete(model, q0, qd0, t0):
            from .._simulate import initial_state

            return initial_state(model, self, t0, q0, qd0)
        q = model.q0 if q0 is None else jnp.asarray(q0, model.dtype)
        qd = model.qd0 if qd0 is None else jnp.asarray(qd0, model.dtype)
        t0 = jnp.asarray(t0, q.dtype)
        m = model.n_constraints
        rank_tol = max(self.rank_tol, 100 * float(jnp.finfo(q.dtype).eps))

        def full_rank(Cq):
            if m == 0:
                return jnp.array(True)
            piv = dense.full_pivot_partition(lax.stop_gradient(Cq))[2]
            return piv[-1] > rank_tol * piv[0]

        rank_ok_q0 = full_rank(kin.constraint_jacobian(model, q, t0))
        q, position_ok = _project_positions(model, q, t0, rank_ok_q0, solver=self)
        Cq = kin.constraint_jacobian(model, q, t0)
        # Rank deficient at q0, or at a projected configuration that meets the constraints:
        # redundant constraints. (A projection that fails usually ends rank deficient too —
        # that is an unreachable configuration, reported as such.)
        rank_ok = rank_ok_q0 & (full_rank(Cq) | ~position_ok)

        v = kin.velocity_residual(model, q, qd, t0)
        qd = qd - Cq.T @ dense.solve_dependent(Cq @ Cq.T, v)
        linear_solver = self.linear_solver_for(model)
        factors = ()
        if linear_solver == "sparse" and self.reuse_factorization:
            factors = model.mass_factors()
        qdd, lam, residual = _solve_eq5(model, 0.0, t0, q, qd, Cq, jnp.zeros_like(q),
                                         linear_solver, factors)
        dep, ind, rcond = self._partition(Cq)
        if self.integrator.alpha == 0 or self.integrator.form != "eq11":
            residual = qdd

        result = RESULTS.where(position_ok, RESULTS.successful, RESULTS.inconsistent_initial_state)
        if model.constraint_rows is not None:
            result = RESULTS.where(_dropped_rows_hold(model, q, t0, self._constraint_tol(q)),
                                   result, RESULTS.redundant_constraints_violated)  # fmt: skip
        result = RESULTS.where(rank_ok, result, RESULTS.rank_deficient)
        return State(t0, q, qd, qdd, lam, residual, dep, ind, rcond, factors), result


def _dropped_rows_hold(model, q, t, tol):
    """Whether the equations removed as redundant hold at q (where the kept ones do, to
    `tol`): they are then combinations of the kept ones there, satisfied to the kept
    equations' residual times the combination coefficients — 10⁴·tol allows for those."""
    C = lax.stop_gradient(model.all_constraints(q, t))[model.redundant_rows]
    return _inf_norm(C) <= 1e4 * tol


# ---- implicit differentiation of the loops (see implicit.py) ------------------------------------


def _converged(c):
    """The outer loop's stopping test: within tolerance, or at the round-off floor — the
    increments have stopped decreasing (a turn or a plateau, not a trend: a divergence grows
    monotonically), while within `TLISMNI.stall_factor` × the tolerance or, for the
    accelerations, within the positions' resolution (`c["stall_ok"]`, `_position_resolution`)."""
    turned = (c["err"] >= c["err_prev"]) & (c["err_prev"] <= c["err_prev2"])
    stalled = (c["k"] >= 3) & turned & c["stall_ok"]
    return (c["err"] <= 1) | stalled


def _position_resolution(solver, model, state, dep):
    """How finely a step resolves the positions: the inner loop stops at ‖C‖∞ ≤ inner_tol, and
    q itself is known to an ulp, so q_d is determined to max(inner_tol, ε‖q‖∞) over the
    dependent block's conditioning (`dense.dependent_block_rcond` at the step's start, which
    → 0 at a singular configuration). An outer increment that moves q by less than this is
    round-off: the fixed point's map is only that smooth. (Stiff elastic forces turn an ulp
    of q into a change of q̈ ~ ω²_max·ε|q|, which βh² brings back below an ulp wherever the
    fixed point contracts, βh²ω²_max < 1.)"""
    q = lax.stop_gradient(state.q)
    floor = jnp.maximum(solver.inner_tol, jnp.finfo(q.dtype).eps * _inf_norm(q))
    if model.n_constraints == 0:
        return floor
    if model.constant_constraint_jacobian:
        Cq = kin.constraint_jacobian(model, model.q0, jnp.zeros_like(state.t))
    else:
        Cq = kin.constraint_jacobian(model, q, lax.stop_gradient(state.t))
    return floor / dense.dependent_block_rcond(lax.stop_gradient(Cq)[:, dep])


@functools.lru_cache(maxsize=64)
def _solver_for_init(integrator, inner_tol, rank_tol, linear_solver, reuse_factorization):
    """`TLISMNI.for_init`, cached: building an equinox Module costs ~0.3 ms, paid on every
    public call otherwise."""
    return TLISMNI(integrator=Newmark() if integrator is None else integrator,
                   inner_tol=inner_tol, rank_tol=rank_tol, linear_solver=linear_solver,
                   reuse_factorization=reuse_factorization)  # fmt: skip


@functools.cache
def default_solver() -> TLISMNI:
    """`TLISMNI()`, built once: the default of every public entry point (an equinox Module
    is immutable, so one instance serves all; building it costs ~0.3 ms)."""
    return TLISMNI()


@eqx.filter_custom_jvp
def _inner_loop(model, q, t, dep, *, solver):
    return solver._newton(model, q, t, dep)


@_inner_loop.def_jvp
def _inner_loop_jvp(primals, tangents, *, solver):
    """Eq. 9 converged: q_i passes through and C(q_i, q_d, t) = 0 fixes q_d, so
    C_qd dq_d = −(C_qi dq_i + C_p dp + C_t dt), one solve with the block already formed."""
    model, q_start, t, dep = primals
    out = q, Cq, it, ok = solver._newton(model, q_start, t, dep)
    if implicit.all_none(tangents):
        return out, (None, None, None, None)
    t_model, t_q, t_t, _ = implicit.materialise(primals, tangents)
    t_q = t_q.at[dep].set(0.0, unique_indices=True)
    f = lambda m, x, s: m.constraints(x, s)  # noqa: E731
    _, dC = implicit.jvp(f, (model, q, t), (t_model, t_q, t_t))
    dq = t_q.at[dep].set(dense.solve_dependent(Cq[:, dep], -dC), unique_indices=True)
    _, dCq = implicit.jvp(kin.constraint_jacobian, (model, q, t), (t_model, dq, t_t))
    return out, (dq, dCq, None, None)


@eqx.filter_custom_jvp
def _outer_loop(model, state, h, dep, ind, *, solver):
    return solver._outer_loop(model, state, h, dep, ind)


@_outer_loop.def_jvp
def _outer_loop_jvp(primals, tangents, *, solver):
    """Eq. 8 converged. Every output of a step is z = Z(a, p): one outer iteration
    (`TLISMNI._iterate`) from the independent accelerations a = q̈_i, with p the model, the
    state at t_n and h. The loop has converged to a fixed point a = G(a, p) = Z(a, p)_q̈,i, so

        (I − G_a) da = G_p dp,        dz = Z_a da + Z_p dp.

    Z_a is (n − m) forward-mode directions through one iteration (the inner loop inside it
    differentiates implicitly too); Z_p dp is one more. The loop iterations are never
    differentiated."""
    model, state, h, dep, ind = primals
    c = solver._outer_loop(model, state, h, dep, ind)
    floats = ("q", "qd", "qdd", "lam", "history")
    # (per leaf: modified Newton's kept matrix is a pytree, whose tangent is None leaf by leaf)
    none = {k: jax.tree.map(lambda _: None, v) for k, v in c.items()}
    if implicit.all_none(tangents):
        return c, none

    def Z(a, model, state, h):
        qdd_k = c["qdd"].at[ind].set(a, unique_indices=True)
        out = solver._iterate(model, state, h, dep, ind, qdd_k, c["q"], jnp.array(1))
        q, qd, qdd, lam, history = out[:5]
        return dict(q=q, qd=qd, qdd=qdd, lam=lam, history=history)

    a = c["qdd"][ind]
    Za = jax.jacfwd(lambda a: Z(a, model, state, h))(a)
    t_model, t_state, t_h = implicit.materialise((model, state, h), tangents[:3])
    _, dZ = implicit.jvp(lambda m, s, hh: Z(a, m, s, hh), (model, state, h),
                         (t_model, t_state, t_h))  # fmt: skip
    G_a = Za["qdd"][ind]
    da = jnp.linalg.solve(jnp.eye(a.shape[0], dtype=a.dtype) - G_a, dZ["qdd"][ind])
    t_out = dict(none, **{k: dZ[k] + Za[k] @ da for k in floats})
    return c, t_out


@eqx.filter_custom_jvp
def _project_positions(model, q0, t0, rank_ok, *, solver):
    q, _, ok = solver._project(model, q0, t0, rank_ok)
    return q, ok


@_project_positions.def_jvp
def _project_positions_jvp(primals, tangents, *, solver):
    """The nearest consistent point: F(q, w) = [q − q0 + C_q(q)ᵀw; C(q, t0)] = 0, so
    F_z dz = −F_p dp with z = (q, w), one dense (n + m) solve at the start of a run."""
    model, q0, t0, rank_ok = primals
    q, w, ok = solver._project(model, q0, t0, rank_ok)
    if model.n_constraints == 0:  # nothing to project: q = q0
        return (q, ok), (tangents[1], None)
    if implicit.all_none(tangents):
        return (q, ok), (None, None)
    n = q.shape[0]

    def F(z, model, q0, t0):
        x, mu = z[:n], z[n:]
        C, Cq = kin.constraints_and_jacobian(model, x, t0)
        return jnp.concatenate([x - q0 + Cq.T @ mu, C])

    z = jnp.concatenate([q, w])
    F_z = jax.jacfwd(F)(z, model, q0, t0)
    t_p = implicit.materialise((model, q0, t0), tangents[:3])
    _, dF = implicit.jvp(lambda m, x0, s: F(z, m, x0, s), (model, q0, t0), t_p)
    dz = -jnp.linalg.solve(F_z, dF)
    return (q, ok), (dz[:n], None)
