"""The result of every run: one `Solution`, whatever the solver and step-size control."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._integrator.state import State
from ._misc import is_concrete
from ._results import RESULTS


class Solution(eqx.Module):
    """A trajectory and how it was computed, in the manner of diffrax's `Solution`.

    **Fields:**

    - `ts`: saved times, shape `(S,)`.
    - `q`, `qd`, `qdd`: coordinates, velocities, accelerations at `ts`, `(S, n)`.
    - `lam`: Lagrange multipliers at `ts`, `(S, m)`.
    - `result`: `RESULTS.successful`, or the first failure (`succeeded` says which, as a
      bool array, batched under `jax.vmap`).
    - `t_final`: the time the run reached: t1 when it succeeded, else the time of the last
      good state. After a failure the saved values repeat that state (TLISMNI at constant
      steps) or are NaN (the other runs).
    - `stats`: the run's counts, the same keys for every solver where they apply:
      `num_steps` (accepted steps before the first failure), `num_rejected_steps`,
      `num_outer_iterations` and `num_inner_iterations` (TLISMNI),
      `num_force_evaluations`, `num_repartitions`; and the solver's own: `order` (Adams),
      `num_failed_attempts`, `step_size_min`, `step_size_max` (error-controlled TLISMNI).
    - `final_state`: the TLISMNI integrator state at `t_final`, to continue a run (None
      from Adams and ODE).

    Per-step records, where the run keeps them (None otherwise):

    - `outer_iterations`, `inner_iterations`, `repartitioned`: per step `(N,)`, TLISMNI at
      constant steps (inner: summed over the step's outer iterations).
    - `failure_residual`: the failed step's residual (TLISMNI at constant steps): the inner
      loop's ‖C‖∞ when it failed, else the outer loop's last increment in units of its
      tolerance; NaN when no step failed.
    - `rcond`: the conditioning of the dependent block C_qd in use at `ts` (ODE; ≈ 0 means
      the partition has become singular).
    """

    ts: Float[Array, " S"]
    q: Float[Array, "S n"]
    qd: Float[Array, "S n"]
    qdd: Float[Array, "S n"]
    lam: Float[Array, "S m"]
    result: RESULTS
    t_final: Float[Array, ""]
    stats: dict
    final_state: State | None = None
    outer_iterations: Int[Array, " N"] | None = None
    inner_iterations: Int[Array, " N"] | None = None
    repartitioned: Bool[Array, " N"] | None = None
    failure_residual: Float[Array, ""] | None = None
    rcond: Float[Array, " S"] | None = None

    @property
    def succeeded(self) -> Bool[Array, "*B"]:
        """Whether the run reached t1 without a failure (`result == RESULTS.successful`); a
        NumPy array for a concrete solution."""
        if is_concrete(self.result):  # NumPy: an eager comparison compiles a program
            return np.asarray(self.result._value) == RESULTS.successful._value
        return self.result == RESULTS.successful

    @property
    def failed_step(self) -> Int[Array, "*B"]:
        """The index of the first failed step (the number of steps accepted before it), −1
        when the run succeeded; a NumPy array for a concrete solution."""
        steps = self.stats["num_steps"]
        if is_concrete(self.result, steps):
            return np.where(self.succeeded, -1, np.asarray(steps))
        return jnp.where(self.succeeded, -1, steps)


def per_step_stats(outer_iterations, inner_iterations, repartitioned, failed_step,
                   n_steps=None) -> dict:  # fmt: skip
    """`Solution.stats` of a constant-step TLISMNI run from its per-step records: the steps
    after a failure, and the padding past `n_steps` (default: every record), are not
    counted (their records are zero)."""
    outer = jnp.sum(outer_iterations, axis=-1)
    n = outer_iterations.shape[-1] if n_steps is None else n_steps
    return dict(num_steps=jnp.where(failed_step >= 0, failed_step, n),
                num_rejected_steps=jnp.zeros_like(outer), num_outer_iterations=outer,
                num_inner_iterations=jnp.sum(inner_iterations, axis=-1),
                num_force_evaluations=outer,  # one force evaluation per outer iteration
                num_repartitions=jnp.sum(repartitioned, axis=-1))  # fmt: skip
