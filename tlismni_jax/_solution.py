"""The result of `simulate`."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._integrator.tlismni import State
from ._results import RESULTS


class Solution(eqx.Module):
    """A trajectory and how it was computed.

    **Fields:**

    - `ts`: saved times, shape `(S,)`.
    - `q`, `qd`, `qdd`: coordinates, velocities, accelerations at `ts`, `(S, n)`.
    - `lam`: Lagrange multipliers at `ts`, `(S, m)`.
    - `outer_iterations`, `inner_iterations`: per step `(N,)` (inner: summed over the step's
      outer iterations); `repartitioned`: per step, whether the partition was re-chosen.
    - `result`: `RESULTS.successful`, or the first failure (`succeeded`: whether it is
      the former, a bool array, batched under `jax.vmap`).
    - `failed_step`, `t_fail`: index and start time of the first failed step (−1 and NaN
      when none failed). After a failure the state is frozen: later saved values repeat the
      last good state.
    - `final_state`: the integrator state at the end, to continue a run.
    - `failure_residual`: the failed step's residual — the inner loop's ‖C‖∞ when it
      failed, else the outer loop's last increment in units of its tolerance (NaN when
      no step failed; None from code that does not record it).
    """

    ts: Float[Array, " S"]
    q: Float[Array, "S n"]
    qd: Float[Array, "S n"]
    qdd: Float[Array, "S n"]
    lam: Float[Array, "S m"]
    outer_iterations: Int[Array, " N"]
    inner_iterations: Int[Array, " N"]
    repartitioned: Bool[Array, " N"]
    result: RESULTS
    failed_step: Int[Array, ""]
    t_fail: Float[Array, ""]
    final_state: State
    failure_residual: Float[Array, ""] | None = None

    @property
    def n_steps(self) -> int:
        return int(self.outer_iterations.shape[-1])

    @property
    def succeeded(self) -> Bool[Array, "*B"]:
        """Whether the run reached t1 without a failure (`result == RESULTS.successful`)."""
        return self.result == RESULTS.successful

    @property
    def stats(self) -> dict:
        """The run's counts, the same keys as every solver's where they apply: steps taken
        (up to the first failed one), rejections (none at constant steps), outer and inner
        iterations, force evaluations (one per outer iteration: eq. 5), changes of the
        partition."""
        outer = jnp.sum(self.outer_iterations, axis=-1)
        n = self.outer_iterations.shape[-1]
        return dict(num_steps=jnp.where(self.failed_step >= 0, self.failed_step, n),
                    num_rejected_steps=jnp.zeros_like(outer), num_outer_iterations=outer,
                    num_inner_iterations=jnp.sum(self.inner_iterations, axis=-1),
                    num_force_evaluations=outer,
                    num_repartitions=jnp.sum(self.repartitioned, axis=-1))  # fmt: skip
