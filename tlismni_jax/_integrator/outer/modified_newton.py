"""Modified Newton: Newton's method with the matrix kept across iterations and steps."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from ..._misc import rarely
from ..._system import kinematics as kin
from .. import newton as matrix
from ..steps import inf_norm
from .base import AbstractOuterLoop, Carry, OuterProblem
from .newton import check_jacobian, newton_update, run_structured, structured_matrix


class ModifiedNewton(AbstractOuterLoop):
    """As [`Newton`][], with the matrix (and its factorization) kept from iteration to
    iteration and from step to step (section 5, item 1) while the iteration contracts
    enough per correction and the step size stays near the one it was made for, refreshed
    at the current iterate when not: linear convergence, much cheaper iterations (back
    substitution; for a small mesh with affine constraints one matrix–vector product,
    `newton.with_operator`). The correction is `newton.kept_correction`, whose contraction
    is the matrix's relative staleness. Kept across steps by `simulate` (constant and
    error-controlled steps), `sweep` and `simulate_to_disk` (`TLISMNI.prepare`); a bare `step`
    on a state without `kept` makes the matrix at the step's start. It needs more
    evaluations per step than [`Newton`][], each at a fraction of the cost, so it pays most
    at small steps, where a kept matrix stays accurate (`benchmarks/peers/interleaved.py`).
    Stops on the residual, as [`Newton`][].

    **Arguments:**

    - `jacobian`: `"structured"` (default; see [`Newton`][]) or `"iteration"` (G_a from the
      step's first iteration, kept within the step).
    - `contraction`: the kept matrix is refreshed (at the current iterate) when the last
      two corrections reduced the residual by less than this factor per correction (their
      geometric mean: a kept matrix on a mesh whose unresolved modes alternate contracts
      unevenly, a slow correction often followed by a fast one). Default 0.05: a tighter
      one refreshes too often, a much looser one (0.25) lets the matrix age over hundreds
      of steps and more than doubles the evaluations per step.
    - `first_contraction`: the test for a step's first correction alone, from the step's
      start (`steps.newton_start`): that one is limited by the nonlinearity over the step as
      well (a fresh matrix reduces the residual only 58× at h = 2e-3 on the 8-element
      cable, a kept one 6.5×), so refreshing after it pays only when it was far off.
      Default 0.3, looser than `contraction` for that reason.
    - `ck_change`: the matrix from the last step is kept while c_K = (1+α)βh² changed by at
      most this fraction (an adaptive step size); default 0.25. A relative change δ of c_K
      contracts the stiff modes by only δ.
    - `keep_below`: the matrix is kept, however slow the contraction, while the residual
      is within this factor of the tolerance: there it is at or near its round-off floor
      (which on a fine stiff mesh lies above the tolerance), where a fresh matrix gains
      nothing and the stall test ends the step. Default 10.
    - `stall_factor`: see [`AbstractOuterLoop`][]; default 1e4.
    """

    jacobian: str = eqx.field(default="structured", static=True)
    contraction: float = eqx.field(default=0.05, static=True)
    first_contraction: float = eqx.field(default=0.3, static=True)
    ck_change: float = eqx.field(default=0.25, static=True)
    keep_below: float = eqx.field(default=10.0, static=True)
    stall_factor: float = eqx.field(default=1e4, static=True)

    def __check_init__(self):
        check_jacobian("ModifiedNewton", self.jacobian)
        for name in ("contraction", "first_contraction", "ck_change"):
            if not (0 < getattr(self, name) < 1):
                raise ValueError(f"ModifiedNewton needs 0 < {name} < 1; "
                                 f"got {getattr(self, name)!r}.")  # fmt: skip
        if not self.keep_below >= 0:
            raise ValueError(f"ModifiedNewton needs keep_below >= 0; got {self.keep_below!r}.")

    @property
    def _keeps_matrix(self) -> bool:
        return self.jacobian == "structured"

    def run(self, problem: OuterProblem) -> Carry:
        p = problem
        if self.jacobian == "iteration":
            n_ind = p.ind.shape[0]

            def body(c):
                def fresh():
                    J, it = jax.jacfwd(p.G, has_aux=True)(c.a, c)
                    return jnp.eye(c.a.shape[0], dtype=c.a.dtype) - J, it

                def kept():
                    return c.aux, p.G(c.a, c)[1]

                # I − G_a from the step's first iteration, kept
                jac, it = lax.cond(c.k == 0, fresh, kept)
                a_next = newton_update(c.a, jac, it, p.ind)
                return p.record(c, a_next, it, p.residual_error(it, c.a), jac)

            return p.loop(body, p.initial(jnp.zeros((n_ind, n_ind), p.state.q.dtype)))

        consts = matrix.constants(p.model, p.linear_solver, p.dep, p.ind)

        def advance(c):
            """The correction with the kept matrix unless the iteration has stopped
            contracting (a stiff system amplifies the matrix's error by βh²ω²_max), then
            refreshed at the current iterate. Its correction solves for Mρ − K̃_oρ, whose
            contraction is the staleness alone. The contraction is measured on ‖G(a) − a‖∞
            itself: the relative test value saturates at 1/rtol while the residual is as
            large as q̈, which the step's first residuals are on a stiff mesh."""
            nm, res_prev, res_prev2 = c.aux
            r = c.qdd[p.ind] - c.a
            res = inf_norm(r)
            slow = self.refresh(c.k, res, res_prev, res_prev2, c.err)
            nm = lax.cond(slow, lambda: structured_matrix(p, c, consts, operator=True),
                          lambda: nm)  # fmt: skip
            step = matrix.kept_correction(p.model, nm, p.t1, c.q, c.qd, c.lam, c.Cq, p.dep,
                                          p.ind, r, p.c_k, p.c_d)  # fmt: skip
            return c.a + step, (nm, res, jnp.where(slow, jnp.inf, res_prev))

        inf = jnp.array(jnp.inf, p.state.q.dtype)
        return run_structured(p, advance, (self._first_matrix(p, consts), inf, inf))

    def refresh(self, k, res, res_prev, res_prev2, err):
        """Whether to refresh the kept matrix after evaluation `k` (residuals ‖G(a) − a‖∞
        `res` now, `res_prev` and `res_prev2` one and two evaluations back, inf where none or
        where the matrix was refreshed; `err` the test value): after the step's first
        correction (k = 2, from the step's start) on that correction with
        `first_contraction`, later on the last two with `contraction`. On a mesh whose
        unresolved modes alternate, a kept matrix's slow correction is often followed by a
        fast one (the 1024-element cable at dt = 1e-4: 0.3, then 3e-4), so the rate is
        judged per correction over two."""
        first = k == 2
        rate = jnp.where(first, res / res_prev, jnp.sqrt(res / res_prev2))
        theta = jnp.where(first, self.first_contraction, self.contraction)
        return (k >= 2) & ~(rate <= theta) & ~(err <= self.keep_below)

    def _first_matrix(self, p: OuterProblem, consts):
        """The matrix the step starts with: kept from the last step (`State.kept`) unless it
        was made for another step size (`ck_change`), else made at the converged state the
        step starts from (t_n, q_n, q̇_n, λ_n): the first iterate's multipliers come from
        the fixed-point map, which for a stiff system is far off, and the curvature of the
        constraints weighs them."""
        s = p.state

        def fresh():
            return _matrix_at(p.model, p.linear_solver, s, p.c_k, p.c_d, p.dep, p.ind, consts)

        if not s.kept:
            return fresh()
        nm, c_k_kept = s.kept
        stale = ~(jnp.abs(c_k_kept - p.c_k) <= self.ck_change * p.c_k)
        return rarely(stale, fresh, nm)

    def prepare(self, solver, model, state, dt=None):
        """Structured: `State.kept` starts as the matrix for steps of `dt` at `state`, the
        one the first step would make (`_first_matrix`), so that it is made once per run;
        without `dt`, as the factored mass matrix (c_K = 0, so the first step makes the
        matrix for its step size)."""
        if not self._keeps_matrix or state.kept:
            return state
        if dt is None:
            c_k = c_d = jnp.zeros((), state.q.dtype)
        else:
            c_k, c_d = solver.integrator.newton_coefficients(jnp.asarray(dt, state.q.dtype))
        nm = _matrix_at(model, solver.linear_solver_for(model), state, c_k, c_d, state.dep,
                        state.ind)  # fmt: skip
        return dataclasses.replace(state, kept=lax.stop_gradient((nm, c_k)))

    def kept(self, solver, c: Carry, state, h):
        """Structured: the matrix the step ended with and the c_K it was made for."""
        if not (state.kept and self._keeps_matrix):
            return state.kept
        return c.aux[0], lax.stop_gradient(solver.integrator.newton_coefficients(h)[0])


def _matrix_at(model, linear_solver, state, c_k, c_d, dep, ind, consts=None):
    """Modified Newton's matrix M + c_K K + c_D D made at the converged `state` (t, q, q̇, λ),
    with its correction operator (`newton.with_operator`)."""
    Cq = kin.constraint_jacobian(model, state.q, state.t)
    nm = matrix.assemble(model, linear_solver, state.t, state.q, state.qd, state.lam, Cq, c_k,
                         c_d, consts)  # fmt: skip
    return matrix.with_operator(model, nm, state.q, Cq, dep, ind, consts)
