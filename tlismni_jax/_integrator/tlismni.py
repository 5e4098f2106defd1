"""The two-loop implicit sparse matrix numerical integration (TLISMNI) method, section 4.

One step from t_n to t_{n+1} = t_n + h solves the nonlinear system of eq. 8 (written out in
the documentation's page on the method, `docs/method.md`) by two nested loops, without ever
forming its Jacobian:

    Step 1  partition q = [q_i, q_d] by Gaussian elimination with full pivoting of C_q
            (`partition.py`: the policy says when it is re-chosen)
    outer loop (`outer/`: a `lax.while_loop` on the accelerations and multipliers q̈_k, λ_k)
      Step 3  Newmark/HHT formulas (eqs. 6–7) give q_i, q̇_i at t_{n+1} from q̈_i,k
              (`steps.newmark_update`)
      Step 4  inner loop (lax.while_loop): Newton–Raphson on C(q_i, q_d, t_{n+1}) = 0 for q_d
              (eq. 9; `steps.inner_loop`); q_d starts from the Newmark prediction (section 5,
              item 5)
      Step 5  dependent velocities from C_q q̇ = −C_t (eq. 10; `steps.dependent_velocities`)
      Step 2/6 eq. 5 (eq. 11 with HHT) at (q, q̇) gives q̈_{k+1}, λ_{k+1}
              (`steps.accelerations`, by the `linear_solver.py` chosen); stop when
              ‖q̈_{k+1} − q̈_k‖ and ‖λ_{k+1} − λ_k‖ are below tolerance (or, for the Newton
              strategies, the residual)

A converged step satisfies eqs. 1 (or 11), 2, 3, 4, 6, 7 for the independent coordinates —
the system of eq. 8 — up to the tolerances, and the constraints at all three levels to the
inner tolerance and round-off. `TLISMNI.step` is a pure function of (model, state, dt);
`TLISMNI.init` (`initial.py`) makes a consistent initial state.

Derivatives (`jax.grad`, `jax.jacfwd`) of a step are those of its converged solution, by the
implicit function theorem applied to each loop (`steps._inner_loop_jvp`,
`outer.base._outer_loop_jvp`, `initial._project_positions_jvp`; see `implicit.py`).
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax.numpy as jnp
from jax import lax

from .._misc import is_concrete
from .._results import RESULTS
from . import initial, partition
from .linear_solver import AbstractLinearSolver, Auto
from .newmark import AbstractNewmarkFamily, Newmark
from .outer import AbstractOuterLoop, FixedPointOrNewton
from .outer.auto import OuterChoice
from .outer.base import converged, outer_loop
from .state import State as State
from .state import StepStats as StepStats
from .steps import inf_norm


class TLISMNI(eqx.Module):
    """The TLISMNI solver.

    **Arguments:**

    - `integrator`: [`Newmark`][] (default: trapezoidal) or [`HHT`][].
    - `rtol`, `atol`: outer-loop tolerances; a step has converged when
      ‖Δq̈‖∞ ≤ atol + rtol‖q̈‖∞ and ‖C_qᵀΔλ‖∞ ≤ atol + rtol‖C_qᵀλ‖∞ for the increments of one
      outer iteration ([`FixedPoint`][], [`Anderson`][]; the constraint force, which stays
      well defined where λ does not: at a change point, where C_q loses rank), or when the
      residual of the equation the Newton strategies solve is ‖G(a) − a‖∞ ≤ atol + rtol‖q̈‖∞
      (a = q̈_i; λ is a function of a). When the decreasing increments stop decreasing while
      within the strategy's `stall_factor` × the tolerance, or while βh²‖Δq̈‖∞ is below the
      resolution of the positions (max(inner_tol, ε‖q‖∞) over the dependent block's
      conditioning: float32 on stiff meshes, near-singular configurations), the iteration
      has reached the round-off floor (`docs/solvers.md`, Tolerances) and is accepted, as
      it is (structured Newton) within `stall_factor` once a correction and the error it
      leaves are within the tolerance; a monotonically growing increment (divergence)
      never is.
    - `max_outer_iterations`: cap on the outer loop.
    - `inner_tol`: the inner Newton loop stops when ‖C(q, t)‖∞ ≤ inner_tol.
    - `max_inner_iterations`: cap on each inner loop.
    - `predict_dependent`: start the step's first inner loop from the Newmark prediction of
      the dependent coordinates (section 5, item 5); otherwise from their values at t_n.
      Later outer iterations start from the latest dependent coordinates either way.
    - `repartition`: when to choose the partition (step 1; `_integrator/partition.py`):
      [`EveryStep`][] (default, as section 4 states it), [`OnIllConditioning`][] (`ratio`)
      or [`Fixed`][].
    - `rank_tol`: relative pivot below which C_q counts as rank deficient (initialization).
    - `linear_solver`: how eq. 5 is solved (`_integrator/linear_solver.py`): [`Dense`][]
      (LU of the augmented matrix; small systems), [`RangeSpace`][] (the sparse path: M
      block by block, then the m × m Schur complement) or [`Auto`][] (default: the range
      space for every model, alone or in a batch).
    - `outer`: the outer loop on the accelerations (eq. 8 in the independent ones, a;
      `_integrator/outer/`): [`FixedPointOrNewton`][] (default: the paper's fixed point
      where its contraction estimate βh²ω²_max (with damping) is at most 0.25 at the
      run's initial state and step, and on models without meshes or force elements;
      [`Newton`][] otherwise (with `jacobian="iteration"` where the stiffness is in force
      elements, which the structured matrix leaves out), and on traced models by the
      model's structure; the choice is static, made once per run (`choose_outer`), and
      reported in `Solution.stats`), [`FixedPoint`][] (the paper's), [`Anderson`][] (`depth`),
      [`Newton`][] (`jacobian="structured"` or `"iteration"`) or [`ModifiedNewton`][]
      (the matrix kept across iterations and steps). Each holds its own options,
      `stall_factor` among them.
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
    repartition: partition.AbstractPartitionPolicy = partition.EveryStep()
    rank_tol: float = eqx.field(default=1e-9, static=True)
    linear_solver: AbstractLinearSolver = Auto()
    outer: AbstractOuterLoop = FixedPointOrNewton()
    reuse_factorization: bool = eqx.field(default=True, static=True)

    def __check_init__(self):
        if not (self.rtol >= 0 and self.atol >= 0 and self.rtol + self.atol > 0):
            raise ValueError("TLISMNI needs rtol >= 0, atol >= 0, not both zero.")
        if self.inner_tol <= 0:
            raise ValueError("TLISMNI needs inner_tol > 0.")
        if self.max_outer_iterations < 1 or self.max_inner_iterations < 1:
            raise ValueError("TLISMNI needs iteration caps >= 1.")
        if not isinstance(self.repartition, partition.AbstractPartitionPolicy):
            raise ValueError("TLISMNI(repartition=...) must be a partition policy: EveryStep(), "
                             f"OnIllConditioning(ratio) or Fixed(); got {self.repartition!r}.")
        if not isinstance(self.outer, AbstractOuterLoop):
            raise ValueError("TLISMNI(outer=...) must be an outer-loop strategy: "
                             "FixedPointOrNewton(), FixedPoint(), Anderson(depth), "
                             "Newton(jacobian) or ModifiedNewton(); "
                             f"got {self.outer!r}.")  # fmt: skip
        if not isinstance(self.linear_solver, AbstractLinearSolver):
            raise ValueError("TLISMNI(linear_solver=...) must be Auto(), Dense() or RangeSpace(); "
                             f"got {self.linear_solver!r}.")

    def linear_solver_for(self, model):
        """The path eq. 5 takes for `model` (a static choice): `linear_solver` resolved
        (`AbstractLinearSolver.resolve`), [`Dense`][] or [`RangeSpace`][]."""
        return self.linear_solver.resolve(model)

    def for_batch(self, model) -> TLISMNI:
        """This solver with [`Auto`][] resolved (`linear_solver_for(model)`) and
        [`FixedPointOrNewton`][] by its structural rule (for a batch traced without a
        prior choice: [`sweep`][] resolves it on the concrete batch first)."""
        solver = self
        if isinstance(self.outer, FixedPointOrNewton):
            solver = _with_outer(self, self.outer.structural(model))
        if not isinstance(solver.linear_solver, Auto):
            return solver
        return dataclasses.replace(solver, linear_solver=solver.linear_solver_for(model))

    def choose_outer(self, model, dt, state) -> tuple[TLISMNI, OuterChoice]:
        """This solver with its outer strategy chosen for a run of `model` at step `dt` from
        `state` (a `State`, or a function that makes one, called only if the choice needs
        it), and the choice ([`FixedPointOrNewton`][]'s rule; any other strategy is kept
        as it is). The drivers call it once per run, before compiling."""
        if not isinstance(self.outer, FixedPointOrNewton):
            try:
                return self, _explicit_choice(self.outer)
            except TypeError:  # an unhashable field: not cached
                return self, _explicit_choice.__wrapped__(self.outer)
        choice = type(self.outer).choose(self.outer, self, model, state, dt)  # (`init_compiled`)
        return _with_outer(self, choice.strategy), choice

    # ---- one step -----------------------------------------------------------------------------
    def step(self, model, state: State, dt) -> tuple[State, StepStats]:
        """Advance `state` by `dt`. Pure: the same inputs give the same outputs, and a
        converged result satisfies eq. 8 to the tolerances. Differentiable in the model, the
        state and `dt` (forward and reverse mode) by implicit differentiation of eq. 8.
        [`FixedPointOrNewton`][] not yet chosen by `choose_outer` takes its structural
        rule (`FixedPointOrNewton.structural`) here."""
        if isinstance(self.outer, FixedPointOrNewton):
            return _with_outer(self, self.outer.structural(model)).step(model, state, dt)
        h = jnp.asarray(dt, state.q.dtype)
        # Step 1 (the partition is a discrete choice: no derivative flows through it).
        dep, ind, rcond_ref, repartitioned = partition.at_step(self.repartition, model, state, h)
        # Steps 2–6, to convergence.
        c = outer_loop(self, model, state, h, dep, ind)

        result = RESULTS.where(converged(c), RESULTS.successful, RESULTS.outer_max_iterations)
        result = RESULTS.where(c.inner_ok, result, RESULTS.inner_max_iterations)
        finite = c.finite & jnp.all(jnp.isfinite(c.q)) & jnp.all(jnp.isfinite(c.qd))
        # Non-finite values while the increments are far above the tolerance (the relative
        # measure saturates at 1/rtol as the accelerations blow up): the outer iteration
        # diverged (the fixed point's contraction βh²ω²_max > 1); reported as such, with its
        # last finite increment.
        diverged = jnp.isfinite(c.err_prev) & (c.err_prev > 1e3)
        broken = RESULTS.where(diverged, RESULTS.outer_diverged, RESULTS.nonfinite)
        result = RESULTS.where(finite, result, broken)
        err = jnp.where(jnp.isfinite(c.err), c.err, c.err_prev)

        kept = self.outer.kept(self, c, state, h)
        new_state = State(state.t + h, c.q, c.qd, c.qdd, c.lam, c.history, dep, ind, rcond_ref,
                          state.factors, kept)  # fmt: skip
        res_c = inf_norm(model.constraints(lax.stop_gradient(c.q), state.t + h))
        stats = StepStats(c.k, c.n_inner, repartitioned, result, err, res_c)
        return new_state, stats

    def prepare(self, model, state: State, dt=None) -> State:
        """`state` ready for a run of steps: [`ModifiedNewton`][] (structured) keeps its
        matrix from step to step in `State.kept`, which starts as the matrix for steps of
        `dt` at `state` (what the first step would make), or without `dt` as the factored
        mass matrix (c_K = 0, so the first step makes the matrix for its step size). Other
        strategies keep nothing: `state` as it is. A state without `kept` still steps
        (modified Newton then makes its matrix at the start of every step)."""
        if isinstance(self.outer, FixedPointOrNewton):
            return _with_outer(self, self.outer.structural(model)).prepare(model, state, dt)
        return self.outer.prepare(self, model, state, dt)

    # ---- consistent initial conditions --------------------------------------------------------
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

        Positions are projected onto the nearest point of C(q, t0) = 0 (`initial.project`),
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
        (`initial.init_compiled`, shared with `simulate`): executed op by op,
        the projection's loops cost far more than compiling them once.
        """
        if is_concrete(model, q0, qd0, t0):
            return initial.init_compiled(model, self, t0, q0, qd0)
        return initial.initial_state(self, model, t0, q0, qd0)


@functools.lru_cache(maxsize=64)
def _explicit_choice(outer) -> OuterChoice:
    """A named strategy's choice, made once (a Module's construction costs tens of µs, per
    call of a short run)."""
    return OuterChoice(outer, float("nan"), "explicit")


@functools.lru_cache(maxsize=64)
def _solver_for_init(integrator, inner_tol, rank_tol, linear_solver, reuse_factorization):
    """`TLISMNI.for_init`, cached: building an equinox Module costs ~0.3 ms, paid on every
    public call otherwise."""
    return TLISMNI(integrator=Newmark() if integrator is None else integrator,
                   inner_tol=inner_tol, rank_tol=rank_tol, linear_solver=linear_solver,
                   reuse_factorization=reuse_factorization)  # fmt: skip


def _with_outer(solver: TLISMNI, outer) -> TLISMNI:
    """`solver` with `outer`, cached (building an equinox Module costs ~0.3 ms, paid on every
    run otherwise)."""
    try:
        return _with_outer_cached(solver, outer)
    except TypeError:  # an unhashable field: not cached
        return dataclasses.replace(solver, outer=outer)


@functools.lru_cache(maxsize=64)
def _with_outer_cached(solver, outer):
    return dataclasses.replace(solver, outer=outer)


@functools.cache
def default_solver() -> TLISMNI:
    """`TLISMNI()`, built once: the default of every public entry point (an equinox Module
    is immutable, so one instance serves all; building it costs ~0.3 ms)."""
    return TLISMNI()
