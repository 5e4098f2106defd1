"""The fixed point accelerated by Anderson mixing."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .base import AbstractOuterLoop, Carry, OuterProblem


class AndersonHistory(eqx.Module):
    """The last `depth` differences of the residuals f = g − a (`dF`) and of the images g
    (`dG`), row by row in a ring, and the latest f and g."""

    dF: Float[Array, "depth n_m"]
    dG: Float[Array, "depth n_m"]
    f: Float[Array, " n_m"]
    g: Float[Array, " n_m"]


class Anderson(AbstractOuterLoop):
    """The fixed point a ← G(a) accelerated by Anderson mixing (type II) over the last
    `depth` iterates: no Jacobian; widens the convergent range of h a little and saves
    iterations where the fixed point converges slowly. Stops on the increments of one
    iteration, as [`FixedPoint`][].

    **Arguments:**

    - `depth`: how many past iterates the mixing uses (an integer ≥ 1); default 5.
    - `stall_factor`: see [`AbstractOuterLoop`][]; default 100.
    """

    depth: int = eqx.field(default=5, static=True)
    stall_factor: float = eqx.field(default=100.0, static=True)

    def __check_init__(self):
        if not (isinstance(self.depth, int) and self.depth >= 1):
            raise ValueError(f"Anderson(depth=...) must be an integer >= 1; got {self.depth!r}.")

    def run(self, problem: OuterProblem) -> Carry:
        n_ind, dtype = problem.ind.shape[0], problem.state.q.dtype
        z = jnp.zeros((self.depth, n_ind), dtype)
        aux = AndersonHistory(dF=z, dG=z, f=jnp.zeros(n_ind, dtype), g=jnp.zeros(n_ind, dtype))

        def body(c):
            g, it = problem.G(c.a, c)
            a_next, aux = self._mix(c.a, g, c.aux, c.k)
            return problem.record(c, a_next, it, problem.increment_error(it, c), aux)

        return problem.loop(body, problem.initial(aux, extrapolate=True))

    @staticmethod
    def _mix(a, g, hist: AndersonHistory, k):
        """The next point from the fixed point's a ← g and the history."""
        f = g - a
        slot = (k - 1) % hist.dF.shape[0]
        push = k > 0
        dF = jnp.where(push, hist.dF.at[slot].set(f - hist.f), hist.dF)
        dG = jnp.where(push, hist.dG.at[slot].set(g - hist.g), hist.dG)
        # γ = argmin ‖f − ΔFᵀγ‖ over the stored differences (unused rows are zero, and the
        # minimum-norm solution gives them γ = 0).
        gam = jnp.linalg.lstsq(dF.T, f)[0]
        a_next = g - dG.T @ gam
        a_next = jnp.where(jnp.all(jnp.isfinite(a_next)), a_next, g)
        return a_next, AndersonHistory(dF=dF, dG=dG, f=f, g=g)
