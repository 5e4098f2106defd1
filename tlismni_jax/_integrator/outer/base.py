"""The outer loop on the accelerations and multipliers (q̈_k, λ_k): its strategies' base, its
carry, what every strategy shares (`OuterProblem`), and its implicit differentiation.

A strategy ([`FixedPoint`][], [`Anderson`][], [`Newton`][], [`ModifiedNewton`][]) iterates
one outer iteration (`steps.iterate`, steps 3–6) to convergence in a `lax.while_loop`
(`AbstractOuterLoop.run`) and owns what it carries between iterations (`Carry.aux`), its
options and its stopping rule: the fixed point and Anderson test the increments of one
iteration (`OuterProblem.increment_error`), the Newton strategies the residual of the
equation they solve (`OuterProblem.residual_error`); both accept the round-off floor
(`converged`).
"""

from __future__ import annotations

import abc
import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int, PyTree

from ..._linalg import dense
from ..._misc import tol_floor
from ..._system import kinematics as kin
from .. import implicit
from ..steps import Iterate, inf_norm, iterate, newton_start, start_accelerations


class Carry(eqx.Module):
    """The outer loop's carry: the latest outputs of an iteration (q, q̇, q̈, λ, history),
    the iteration count `k` and inner iterations `n_inner`, the test values of the last
    three evaluations (`err`, `err_prev`, `err_prev2`, in units of the tolerance) and
    whether a stall at `err` would be accepted (`stall_ok`), (structured Newton) the size of
    the correction that led to the point just evaluated (`correction`) and whether it shows
    that point converged (`settled`), the health flags, the point `a` the next iteration
    evaluates at, the strategy's own `aux`, and (structured Newton) C_q at q."""

    qdd: Float[Array, " n"]
    lam: Float[Array, " m"]
    q: Float[Array, " n"]
    qd: Float[Array, " n"]
    history: Float[Array, " n"]
    k: Int[Array, ""]
    n_inner: Int[Array, ""]
    err: Float[Array, ""]
    stall_ok: Bool[Array, ""]
    err_prev: Float[Array, ""]
    err_prev2: Float[Array, ""]
    correction: Float[Array, ""]
    settled: Bool[Array, ""]
    inner_ok: Bool[Array, ""]
    finite: Bool[Array, ""]
    a: Float[Array, " n_m"]
    aux: PyTree
    Cq: Float[Array, "m n"] | None = None


def converged(c: Carry):
    """The outer loop's stopping test: within tolerance, or at the round-off floor while
    within the strategy's `stall_factor` × the tolerance or, for the accelerations, within
    the positions' resolution (`c.stall_ok`, `position_resolution`). The floor shows as test
    values that have stopped decreasing (a turn or a plateau, not a trend: a divergence grows
    monotonically), or, for structured Newton, as a residual left above the tolerance after
    the corrections themselves have converged (`c.settled`, `OuterProblem.residual_error`):
    that one is seen an evaluation after the floor is reached, the turn two or three later."""
    turned = (c.err >= c.err_prev) & (c.err_prev <= c.err_prev2)
    stalled = (c.k >= 3) & turned & c.stall_ok
    return (c.err <= 1) | stalled | (c.settled & c.stall_ok)


def position_resolution(solver, model, state, dep):
    """How finely a step resolves the positions: the inner loop stops at ‖C‖∞ ≤ inner_tol, and
    q itself is known to an ulp, so q_d is determined to max(inner_tol, ε‖q‖∞) over the
    dependent block's conditioning (`dense.dependent_block_rcond` at the step's start, which
    → 0 at a singular configuration). An outer increment that moves q by less than this is
    round-off: the fixed point's map is only that smooth. (Stiff elastic forces turn an ulp
    of q into a change of q̈ ~ ω²_max·ε|q|, which βh² brings back below an ulp wherever the
    fixed point contracts, βh²ω²_max < 1.)"""
    q = lax.stop_gradient(state.q)
    floor = jnp.maximum(solver.inner_tol, jnp.finfo(q.dtype).eps * inf_norm(q))
    if model.n_constraints == 0:
        return floor
    if model.constant_constraint_jacobian:
        Cq = kin.constraint_jacobian(model, model.q0, jnp.zeros_like(state.t))
    else:
        Cq = kin.constraint_jacobian(model, q, lax.stop_gradient(state.t))
    return floor / dense.dependent_block_rcond(lax.stop_gradient(Cq)[:, dep])


class OuterProblem:
    """One step's outer loop as the strategies see it (built while tracing, never a
    pytree): the model, the state at t_n, h and the partition, the solver's tolerances, and
    the evaluations and tests every strategy uses."""

    def __init__(self, solver, model, state, h, dep, ind):
        self.solver, self.model, self.state, self.h = solver, model, state, h
        self.dep, self.ind = dep, ind
        dtype = state.q.dtype
        self.rtol, self.atol = tol_floor(dtype, solver.rtol), tol_floor(dtype, solver.atol)
        self.limit = float(solver.outer.stall_factor)
        self.linear_solver = solver.linear_solver_for(model)
        self.c_k, self.c_d = solver.integrator.newton_coefficients(h)
        self.t1 = state.t + h
        # Where the iteration has stalled, the floor its increments settle at: a q̈ increment
        # moves the positions by βh²Δq̈ (eq. 7), and one that moves them less than the step
        # resolves them is round-off (`position_resolution`). A stall is accepted within
        # `limit` × the tolerance, or with the accelerations at that floor and the constraint
        # force resolved relatively no worse than they are (both are images of the same
        # round-off in q: M q̈ + C_qᵀλ = Q).
        self.beta_h2 = solver.integrator.position_coefficient(h)
        self.resolution = position_resolution(solver, model, state, dep)

    def G(self, a, c: Carry):
        """One outer iteration from the independent accelerations a: (G(a), its outputs)."""
        qdd_k = c.qdd.at[self.ind].set(a, unique_indices=True)
        it = iterate(self.solver, self.model, self.state, self.h, self.dep, self.ind, qdd_k,
                     c.q, c.k)  # fmt: skip
        return it.qdd[self.ind], it

    def at_floor(self, d_a):
        return self.beta_h2 * d_a <= self.resolution

    def increment_error(self, it: Iterate, c: Carry):
        """The fixed point's test, on the increments of one iteration: (err, stall_ok, never
        settled, the carry's correction unchanged), as `record` takes it. The
        multipliers' increment is tested as the constraint force C_qᵀΔλ it makes: near a
        singular configuration (a change point) λ is ill-determined along the vanishing
        singular direction of C_q, while C_qᵀλ stays well defined."""
        rtol, atol, limit = self.rtol, self.atol, self.limit
        d_a = inf_norm(it.qdd - c.qdd)
        e_a = d_a / (atol + rtol * inf_norm(it.qdd))
        Cq = it.Cq
        e_l = inf_norm(Cq.T @ (it.lam - c.lam)) / (atol + rtol * inf_norm(Cq.T @ it.lam))
        floor = self.at_floor(d_a)
        stall_ok = (((e_a <= limit) | floor) & ((e_l <= limit) | (floor & (e_l <= e_a))))
        return jnp.maximum(e_a, e_l), stall_ok, jnp.array(False), c.correction

    def residual_error(self, it: Iterate, a, c: Carry | None = None):
        """The Newton strategies' test: the residual of F(a) = a − G(a) = 0 at the point just
        evaluated, ‖G(a) − a‖∞ ≤ atol + rtol‖q̈‖∞. (For the fixed point the residual is the
        increment, a_{k+1} − a_k.) The increment of the outputs, G(a_k) − G(a_{k−1}),
        measures the error of the previous iterate, so testing it costs one evaluation
        more: on the 8-element cable at dt = 2e-3 the residual is within the tolerance at
        the third evaluation, while the increments (of q̈ and of λ) are not until the
        fourth.

        With `c`, the carry whose point a was corrected to (structured Newton), also
        whether a has converged by its corrections: the last one, δ = a − c.a, and the
        error it leaves, θ/(1 − θ)‖δ‖∞ with the contraction θ = ‖δ‖∞ / (the one before),
        both within the tolerance (the error estimate of Hairer & Wanner, *Solving ODEs II*,
        IV.8; it holds for modified Newton's linear convergence too). On a stiff mesh the
        residual G(a) − a amplifies a's error by up to βh²ω²_max, round-off included: on the
        1024-element cable at dt = 1e-4 it settles at ~10 × the default tolerance, where the
        corrections are already 1e-3 of it."""
        d_a = inf_norm(it.qdd[self.ind] - a)
        tol = self.atol + self.rtol * inf_norm(it.qdd)
        e_a = d_a / tol
        stall_ok = (e_a <= self.limit) | self.at_floor(d_a)
        if c is None:
            return e_a, stall_ok, jnp.array(False), jnp.array(jnp.inf, d_a.dtype)
        step = inf_norm(a - c.a)
        theta = step / c.correction
        settled = (c.k >= 2) & (step <= tol) & (theta < 1) & (theta * step <= (1 - theta) * tol)
        return e_a, stall_ok, settled, step

    def record(self, c: Carry, a, it: Iterate, err, aux, keep_Cq=False) -> Carry:
        """The carry after an evaluation with outputs `it` and test `err` (`increment_error`
        or `residual_error`: the test value, `stall_ok`, `settled`, the correction), whose
        next point is `a`."""
        finite = jnp.all(jnp.isfinite(it.qdd)) & jnp.all(jnp.isfinite(it.lam))
        return Carry(qdd=it.qdd, lam=it.lam, q=it.q, qd=it.qd, history=it.history, k=c.k + 1,
                     n_inner=c.n_inner + it.n_inner, err=err[0], stall_ok=err[1],
                     err_prev=c.err, err_prev2=c.err_prev, correction=err[3],
                     settled=err[2], inner_ok=it.inner_ok,
                     finite=finite, a=a, aux=aux, Cq=it.Cq if keep_Cq else None)  # fmt: skip

    def initial(self, aux, extrapolate: bool = False) -> Carry:
        """The carry before the first iteration, at the state at t_n. The accelerations
        start from `steps.start_accelerations` with `extrapolate` (the fixed point: its
        iterations fall by about a seventh on the rigid pendulum), else from
        `steps.newton_start` (the Newton strategies: q̈_n, or q̈_{n−1} where a stiff mode
        the step does not resolve alternates; on the 1024-element cable at dt = 1e-4, 6
        evaluations per step fall to 4)."""
        s = self.state
        inf = jnp.array(jnp.inf, s.q.dtype)
        start = start_accelerations if extrapolate else newton_start
        qdd = start(self.solver.integrator, s)
        return Carry(qdd=qdd, lam=s.lam, q=s.q, qd=s.qd, history=s.history, k=jnp.array(0),
                     n_inner=jnp.array(0), err=inf, stall_ok=jnp.array(False), err_prev=inf,
                     err_prev2=inf, correction=inf, settled=jnp.array(False),
                     inner_ok=jnp.array(True), finite=jnp.array(True), a=qdd[self.ind],
                     aux=aux)  # fmt: skip

    def loop(self, body, init: Carry) -> Carry:
        """`lax.while_loop` of `body` from `init` until converged, failed or capped."""
        cap = self.solver.max_outer_iterations

        def cond(c):
            ok = c.inner_ok & c.finite
            return (~converged(c)) & (c.k < cap) & ok

        return lax.while_loop(cond, body, init)


class AbstractOuterLoop(eqx.Module):
    """A strategy for the outer loop on the independent accelerations a = q̈_i: the fixed
    point a = G(a) of one outer iteration (eq. 8 in a).

    **Arguments** (every strategy):

    - `stall_factor`: how far above the tolerance an iteration that has stopped improving
      (the round-off floor) is still accepted. The floor of the accelerations grows with the
      stiffness, as ε·ω²_max·|q|: measured ~50–400× the default tolerance for an 8-element
      steel (E = 2×10¹¹) beam at dt = 1e-3, where Newton's quadratic convergence makes a
      stall unambiguous. A diverging iteration (growing increments) is never accepted.
    """

    stall_factor: eqx.AbstractVar[float]

    @abc.abstractmethod
    def run(self, problem: OuterProblem) -> Carry:
        """Iterate to convergence (a `lax.while_loop`, `OuterProblem.loop`).

        **Returns:** the loop's final carry."""

    def prepare(self, solver, model, state, dt=None):
        """`state` ready for a run of steps of `dt` (`TLISMNI.prepare`): as it is, unless
        the strategy keeps something from step to step in `State.kept`."""
        return state

    def kept(self, solver, c: Carry, state, h):
        """What the step hands to the next in `State.kept`."""
        return state.kept


def outer_loop(solver, model, state, h, dep, ind) -> Carry:
    """The outer loop of `solver.outer`, differentiable by the implicit function theorem
    (`_outer_loop_jvp`)."""
    return _outer_loop(model, state, h, dep, ind, solver=solver)


def _run(solver, model, state, h, dep, ind):
    return solver.outer.run(OuterProblem(solver, model, state, h, dep, ind))


@eqx.filter_custom_jvp
def _outer_loop(model, state, h, dep, ind, *, solver):
    return _run(solver, model, state, h, dep, ind)


@_outer_loop.def_jvp
def _outer_loop_jvp(primals, tangents, *, solver):
    """Eq. 8 converged. Every output of a step is z = Z(a, p): one outer iteration
    (`steps.iterate`) from the independent accelerations a = q̈_i, with p the model, the
    state at t_n and h. The loop has converged to a fixed point a = G(a, p) = Z(a, p)_q̈,i, so

        (I − G_a) da = G_p dp,        dz = Z_a da + Z_p dp.

    Z_a is (n − m) forward-mode directions through one iteration (the inner loop inside it
    differentiates implicitly too); Z_p dp is one more. The loop iterations are never
    differentiated."""
    model, state, h, dep, ind = primals
    c = _run(solver, model, state, h, dep, ind)
    floats = ("q", "qd", "qdd", "lam", "history")
    # (per leaf: modified Newton's kept matrix is a pytree, whose tangent is None leaf by leaf)
    none = jax.tree.map(lambda _: None, c)
    if implicit.all_none(tangents):
        return c, none

    def Z(a, model, state, h):
        qdd_k = c.qdd.at[ind].set(a, unique_indices=True)
        it = iterate(solver, model, state, h, dep, ind, qdd_k, c.q, jnp.array(1))
        return {k: getattr(it, k) for k in floats}

    a = c.qdd[ind]
    Za = jax.jacfwd(lambda a: Z(a, model, state, h))(a)
    t_model, t_state, t_h = implicit.materialise((model, state, h), tangents[:3])
    _, dZ = implicit.jvp(lambda m, s, hh: Z(a, m, s, hh), (model, state, h),
                         (t_model, t_state, t_h))  # fmt: skip
    G_a = Za["qdd"][ind]
    da = jnp.linalg.solve(jnp.eye(a.shape[0], dtype=a.dtype) - G_a, dZ["qdd"][ind])
    t_out = dataclasses.replace(none, **{k: dZ[k] + Za[k] @ da for k in floats})
    return c, t_out
