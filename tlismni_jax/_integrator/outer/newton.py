"""Newton's method on F(a) = a − G(a) = 0 (the Newton matrix machinery is `../newton.py`)."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from .. import newton as matrix
from .base import AbstractOuterLoop, Carry, OuterProblem

JACOBIANS = ("structured", "iteration")


def check_jacobian(cls, jacobian):
    if jacobian not in JACOBIANS:
        raise ValueError(f"{cls}(jacobian=...) must be 'structured' or 'iteration'; "
                         f"got {jacobian!r}.")  # fmt: skip


def structured_matrix(problem: OuterProblem, c: Carry, consts, operator: bool):
    """The Newton matrix M + K̃ at the carry's outputs (`newton.assemble`); with `operator`,
    modified Newton's correction as one matrix where it applies (`newton.with_operator`)."""
    p = problem
    nm = matrix.assemble(p.model, p.linear_solver, p.t1, c.q, c.qd, c.lam, c.Cq, p.c_k, p.c_d,
                         consts)  # fmt: skip
    if operator:
        nm = matrix.with_operator(p.model, nm, c.q, c.Cq, p.dep, p.ind, consts)
    return nm


def evaluate(problem: OuterProblem, c: Carry, a) -> Carry:
    """Structured Newton: the evaluation at a and its residual test (C_q kept in the carry
    for the next correction)."""
    it = problem.G(a, c)[1]
    return problem.record(c, a, it, problem.residual_error(it, a, c), c.aux, keep_Cq=True)


def run_structured(problem: OuterProblem, advance, aux0) -> Carry:
    """Structured Newton's loop: the correction from the last evaluation (`advance(c)` gives
    the next point and the matrix kept), then the next evaluation. The first evaluation
    comes before the loop, so the loop ends right after a passing test: no correction (nor
    matrix) is computed after the last evaluation, and the body has no conditional, whose
    branches XLA cannot move loop invariants out of (the element Hessians' constant parts
    would be recomputed at every correction inside one)."""

    def body(c):
        a_next, aux = advance(c)
        return evaluate(problem, dataclasses.replace(c, aux=aux), a_next)

    init = problem.initial(aux0)
    return problem.loop(body, evaluate(problem, init, init.a))


def newton_update(a, jac, it, ind):
    """Newton on F(a) = a − G(a) = 0 with jac = I − G_a:  a ← a + (I − G_a)⁻¹ (G(a) − a)."""
    return a + jnp.linalg.solve(jac, it.qdd[ind] - a)


class Newton(AbstractOuterLoop):
    """Newton's method on a − G(a) = 0. Stops on the residual ‖G(a) − a‖∞
    (`OuterProblem.residual_error`).

    **Arguments:**

    - `jacobian`: how the Newton matrix is made, at every iteration.
        - `"structured"` (default): each iteration solves with the Newton matrix
          M + βh²K + γhD of structural dynamics bordered by C_q (`_integrator/newton.py`),
          K and D by autodiff: assembled densely (`jax.jacfwd`) on the dense path, from the
          element Hessians into each mesh's band on the sparse path — no step-size limit
          from stiffness, and the cost of a banded factorization per iteration.
        - `"iteration"`: the exact G_a by forward mode through one iteration (n − m
          directions, a dense (n − m) solve): for small systems.
    - `stall_factor`: see [`AbstractOuterLoop`][]; default 1e4.
    """

    jacobian: str = eqx.field(default="structured", static=True)
    stall_factor: float = eqx.field(default=1e4, static=True)

    def __check_init__(self):
        check_jacobian("Newton", self.jacobian)

    def run(self, problem: OuterProblem) -> Carry:
        p = problem
        empty = jnp.zeros(0, p.state.q.dtype)
        if self.jacobian == "iteration":

            def body(c):
                J, it = jax.jacfwd(p.G, has_aux=True)(c.a, c)
                jac = jnp.eye(c.a.shape[0], dtype=c.a.dtype) - J
                a_next = newton_update(c.a, jac, it, p.ind)
                return p.record(c, a_next, it, p.residual_error(it, c.a), c.aux)

            return p.loop(body, p.initial(empty))

        # The matrix's model-only parts, outside the loop.
        consts = matrix.constants(p.model, p.linear_solver, p.dep, p.ind)

        def advance(c):
            nm = structured_matrix(p, c, consts, operator=False)
            # The matrix is at this iterate, so its element blocks are K̃ here and can apply it.
            Kv = lambda v: matrix.apply_stiffness(p.model, p.t1, c.q, c.qd, c.lam, p.c_k,  # noqa: E731
                                                  p.c_d, v, nm)  # fmt: skip
            r = c.qdd[p.ind] - c.a
            return c.a + matrix.correction(p.model, nm, c.Cq, p.dep, p.ind, r, Kv), c.aux

        return run_structured(p, advance, empty)
