"""The paper's outer loop: the fixed-point iteration a ← G(a)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .base import AbstractOuterLoop, Carry, OuterProblem


class FixedPoint(AbstractOuterLoop):
    """The paper's outer loop: a ← G(a), one outer iteration (steps 3–6) per update.
    Converges only while h is small against the highest natural period (contraction
    ≈ βh²ω²_max; `benchmarks/stability.py`). Stops on the increments of one iteration
    (`OuterProblem.increment_error`).

    **Arguments:**

    - `stall_factor`: see [`AbstractOuterLoop`][]; default 100.
    """

    stall_factor: float = eqx.field(default=100.0, static=True)

    def run(self, problem: OuterProblem) -> Carry:
        def body(c):
            a_next, it = problem.G(c.a, c)
            return problem.record(c, a_next, it, problem.increment_error(it, c), c.aux)

        # (an array, not None: the carry's leaves are the custom JVP's outputs)
        return problem.loop(body, problem.initial(jnp.zeros(0, problem.state.q.dtype),
                                                  extrapolate=True))
