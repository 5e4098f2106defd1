"""The default outer loop: the fixed point where it safely contracts, Newton elsewhere.

The fixed point's iteration matrix is about −M⁻¹(c_K K + c_D D) (c_K = (1+α)βh²,
c_D = (1+α)γh; K, D the stiffness and damping of the forces and of the constraint reactions),
so it converges while the spectral radius ρ of that operator, ≈ βh²ω²_max, is below 1.
`contraction_estimate` measures ρ by power iteration at the run's initial state: forward-mode
products of the forces and banded mass solves, no matrix formed.
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..._misc import IdentityMemo, is_concrete
from ..._programs import Program
from .base import AbstractOuterLoop, Carry, OuterProblem
from .fixed_point import FixedPoint
from .newton import Newton


class OuterChoice(NamedTuple):
    """What [`FixedPointOrNewton`][] chose for a run: the strategy, the contraction
    estimate ρ (NaN where none was computed) and on what the choice rests: `"estimate"`,
    `"rigid"` (no mesh and no force element), `"traced"` (a model or step size under a JAX
    transformation: the structural rule) or `"explicit"` (another strategy was asked for)."""

    strategy: AbstractOuterLoop
    contraction: float
    basis: str


class FixedPointOrNewton(AbstractOuterLoop):
    """The default outer loop: [`FixedPoint`][] where its contraction estimate is safely
    below 1, [`Newton`][] elsewhere, chosen once per run before it compiles (a static
    choice: each strategy is its own program).

    The rule, applied by `TLISMNI.choose_outer` (which [`simulate`][] calls; [`sweep`][]
    applies it to its batch, and [`fit`][] takes the structural rule below):

    - a model without flexible meshes and force elements: the fixed point, with no estimate.
      Its only stiffness is that of its motion (gravity through the joint reactions, the
      velocity terms), ω_max of the order of its angular rates, which every step that
      resolves the motion keeps far below the fixed point's limit;
    - otherwise, with the model and the step concrete: the estimate ρ ≈ βh²ω²_max + γh‖M⁻¹D‖
      (`contraction_estimate`, at the run's consistent initial state and its step; with a
      `PIDController`, at `dtmax` when set, else at `dt0`, and a step the controller grows
      past the fixed point's limit fails, is rejected and shrinks), the fixed point when
      ρ ≤ `threshold`; above it `newton`, unless the stiffness is in force elements: the
      structured Newton matrix of the sparse path holds the meshes' element stiffness only
      (`_integrator/newton.py`), so it contracts no better than the fixed point on what
      the force elements add. That part's estimate (the meshes' elastic forces left out) is
      then made too, and above the threshold `exact_newton` is taken;
    - a traced model or step (inside `jax.grad`, `jax.vmap`, `fit`): no value to estimate
      from: `newton` for a model with meshes, `exact_newton` for one with force elements and
      no mesh. A bare `TLISMNI.step` applies the same structural rule. [`sweep`][] makes the
      choice before it traces: the estimate on every member (one vmapped program), the rule
      applied to the largest, so that one static strategy suits the whole batch.

    The choice is reported in `Solution.stats`: `outer_strategy` (the class name; runs
    outside transformations) and `outer_contraction` (ρ, NaN where not estimated).

    **Arguments:**

    - `threshold`: the largest ρ at which the fixed point is chosen; default 0.25. Near
      ρ the fixed point needs about ln(ε₀)/ln ρ iterations per step (8.4 at ρ = 0.23 on the
      8-element cable at dt = 1e-4, 13 at 0.5, 24 at 0.72) against Newton's 2–3 at about
      3.3× the cost each: the two break even near ρ ≈ 0.25. It also leaves a factor 4 for the
      estimate's error and for the stiffness growing over the run.
    - `fixed_point`: the strategy taken below the threshold; default `FixedPoint()`.
    - `newton`: the strategy taken above it (and on traced models); default `Newton()`:
      quadratic convergence, and the Newton program compiles faster than
      [`ModifiedNewton`][]'s, whose cheaper iterations pay on larger meshes at small steps
      (`newton=ModifiedNewton()`).
    - `exact_newton`: the strategy where the force elements' stiffness alone exceeds the
      threshold (and on traced models with force elements but no mesh); default
      `Newton(jacobian="iteration")`, whose Jacobian is the exact G_a.
    - `iterations`: power iterations of the estimate; default 20 (within 0.1 % of the
      closed-form ω²_max on the planar cables, whose top eigenvalues are well separated).
    """

    threshold: float = eqx.field(default=0.25, static=True)
    fixed_point: AbstractOuterLoop = FixedPoint()
    newton: AbstractOuterLoop = Newton()
    exact_newton: AbstractOuterLoop = Newton(jacobian="iteration")
    iterations: int = eqx.field(default=20, static=True)
    # (unused: a run takes the chosen strategy's own)
    stall_factor: float = eqx.field(default=100.0, static=True, repr=False)

    def __check_init__(self):
        if not (0 < self.threshold < 1):
            raise ValueError("FixedPointOrNewton needs 0 < threshold < 1 (the fixed point "
                             f"diverges at a contraction ≥ 1); got {self.threshold!r}.")
        for name in ("fixed_point", "newton", "exact_newton"):
            s = getattr(self, name)
            if not isinstance(s, AbstractOuterLoop) or isinstance(s, FixedPointOrNewton):
                raise ValueError(f"FixedPointOrNewton({name}=...) must be a strategy such as "
                                 f"FixedPoint(), Newton() or ModifiedNewton(); got {s!r}.")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"FixedPointOrNewton(iterations=...) must be an integer >= 1; "
                             f"got {self.iterations!r}.")  # fmt: skip

    @staticmethod
    def needs_estimate(model) -> bool:
        """Whether the model has a stiffness beyond that of its motion: a flexible mesh or a
        force element (a spring, a user force that may depend on q, q̇)."""
        return bool(model.meshes) or bool(model.forces)

    def structural(self, model) -> AbstractOuterLoop:
        """The rule without values (a traced model): the fixed point for a model without
        meshes and force elements, `newton` for one with meshes, `exact_newton` for force
        elements on rigid bodies alone."""
        if model.meshes:
            return self.newton
        return self.exact_newton if model.forces else self.fixed_point

    def choose(self, solver, model, state, dt) -> OuterChoice:
        """The strategy for a run of `model` from `state` (a `State`, or a function making
        one: called only when an estimate is needed) at step `dt`."""
        nan = float("nan")
        if not self.needs_estimate(model):
            return OuterChoice(self.fixed_point, nan, "rigid")
        traced = OuterChoice(self.structural(model), nan, "traced")
        if dt is None or not is_concrete(model, dt):
            return traced
        state = state() if callable(state) else state
        if not is_concrete(state):
            return traced
        rho = _remembered_estimate(solver, model, state, dt, self.iterations)
        rest = lambda: _remembered_estimate(solver, model, state, dt, self.iterations, False)  # noqa: E731
        return OuterChoice(self.decide(model, rho, rest), rho, "estimate")

    def decide(self, model, rho: float, rest) -> AbstractOuterLoop:
        """The strategy for the estimate `rho` (the largest over a batch), `rest()` giving the
        estimate without the meshes' elastic forces (asked for only for a model with both
        meshes and force elements above the threshold). A NaN estimate takes Newton."""
        if rho <= self.threshold:
            return self.fixed_point
        if not model.forces:
            return self.newton
        if not model.meshes:
            return self.exact_newton
        return self.newton if rest() <= self.threshold else self.exact_newton

    def run(self, problem: OuterProblem) -> Carry:
        """Reached only by a step whose solver was not resolved (`TLISMNI.step` resolves it):
        the structural choice, with its own options."""
        chosen = self.structural(problem.model)
        p = problem
        solver = dataclasses.replace(p.solver, outer=chosen)
        return chosen.run(OuterProblem(solver, p.model, p.state, p.h, p.dep, p.ind))

    def prepare(self, solver, model, state, dt=None):
        return self.structural(model).prepare(solver, model, state, dt)


def contraction_estimate(solver, model, state, dt, iterations: int = 20,
                         elastic: bool = True) -> float:
    """ρ, the spectral radius of M⁻¹(c_K K + c_D D) at `state` for the step `dt`, by
    `iterations` power iterations from a fixed pseudo-random vector: the fixed point's
    contraction per outer iteration, ≈ βh²ω²_max plus the damping's γh‖M⁻¹D‖ (c_K, c_D:
    `AbstractNewmarkFamily.newton_coefficients`). K = −∂(Q − C_qᵀλ)/∂q, D = −∂Q/∂q̇ by
    forward mode at (q, q̇, λ): the elastic and force-element stiffness and the constraint
    reactions' curvature. The motion is not restricted to the constraints' tangent space:
    the constrained frequencies interlace below the free ones, so ρ errs high (the free
    rigid pendulum's g-stiffness about its mass centre), never low by that. Concrete inputs;
    one compilation per model structure (at XLA's lowest optimization level: it runs once
    per call, in milliseconds, so compiling fast is what counts). With `elastic=False`, the
    meshes' elastic and damping forces are left out: what the structured Newton matrix of
    the sparse path does not hold."""
    c_k, c_d = (float(c) for c in solver.integrator.newton_coefficients(float(dt)))
    dtype = state.q.dtype
    v0 = np.random.default_rng(0).standard_normal(state.q.shape[0])
    dynamic, static = eqx.partition(model, eqx.is_array)
    factors = state.factors if state.factors else None
    args = (dynamic, state.t, state.q, state.qd, state.lam, factors,
            *(np.asarray(x, dtype) for x in (v0, c_k, c_d)))  # (NumPy: no eager programs)
    internal = None if elastic else (False,) * len(model.meshes)
    return float(_power_iteration(static, iterations, internal, *args))


#: Estimates already made, by model identity and (initial state's contents, step, solver
#: coefficients): a model run again (a benchmark loop, a parameter study on one model) pays
#: the estimate's few milliseconds once.
_ESTIMATES = IdentityMemo(64)


def _remembered_estimate(solver, model, state, dt, iterations, elastic=True):
    digest = hashlib.blake2b(digest_size=16)
    for x in (state.t, state.q, state.qd):
        digest.update(np.asarray(x).tobytes())
    key = (digest.digest(), float(dt), iterations, elastic,
           tuple(float(c) for c in solver.integrator.newton_coefficients(1.0)))
    rho = _ESTIMATES.get(model, key)
    if rho is None:
        rho = _ESTIMATES.put(model, contraction_estimate(solver, model, state, dt, iterations,
                                                         elastic), key)  # fmt: skip
    return rho


def _spectral_radius(static, iterations, internal, dynamic, t, q, qd, lam, factors, v0, c_k, c_d):
    model = eqx.combine(dynamic, static)
    shift = model.normalization_shift(q)

    def residual(q, qd):
        _, pullback = jax.vjp(lambda x: model.constraints(x, t), q)
        return model.generalized_forces(t, q, qd, internal=internal) - pullback(lam)[0]

    def apply(v):
        _, dr = jax.jvp(residual, (q, qd), (c_k * v, c_d * v))
        return -model.mass_solve(q, dr, factors, shift)

    def body(_, c):
        v, _ = c
        w = apply(v)
        norm = jnp.linalg.norm(w)
        return jnp.where(norm > 0, w / jnp.where(norm > 0, norm, 1), v), norm

    v = v0 / jnp.linalg.norm(v0)
    return lax.fori_loop(0, iterations, body, (v, jnp.zeros((), q.dtype)))[1]


def traced_contraction(solver, model, state, c_k, c_d, iterations: int = 20,
                       elastic: bool = True):  # fmt: skip
    """`contraction_estimate` as a traced JAX scalar, for a model and state under a
    transformation (`jax.vmap` over a sweep's members); `c_k`, `c_d` the step's
    `newton_coefficients`."""
    dtype = state.q.dtype
    v0 = jnp.asarray(np.random.default_rng(0).standard_normal(state.q.shape[0]), dtype)
    dynamic, static = eqx.partition(model, eqx.is_array)
    factors = state.factors if state.factors else None
    internal = None if elastic else (False,) * len(model.meshes)
    return _spectral_radius(static, iterations, internal, dynamic, state.t, state.q, state.qd,
                            state.lam, factors, v0, jnp.asarray(c_k, dtype),
                            jnp.asarray(c_d, dtype))  # fmt: skip


_power_iteration = Program(_spectral_radius,
                           compiler_options={"xla_backend_optimization_level": 0})


def strategy_name(strategy: AbstractOuterLoop) -> str:
    """How `Solution.stats` names a strategy: its class, and a Jacobian other than the
    structured one (`Newton(jacobian='iteration')`)."""
    name = type(strategy).__name__
    jacobian = getattr(strategy, "jacobian", "structured")
    return name if jacobian == "structured" else f"{name}(jacobian={jacobian!r})"
