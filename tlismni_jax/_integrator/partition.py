"""Step 1's partition policy, one for every driver: TLISMNI and its adaptive driver, the Adams
predictor–corrector and the diffrax ODE of the independent coordinates.

The partition q = [q_i, q_d] comes from Gaussian elimination with full pivoting of C_q
(`dense.full_pivot_partition`). It is valid only while its dependent block C_qd is well
conditioned: eqs. 9 and 10 map an error δq_i into δq_d ≈ −C_qd⁻¹ C_qi δq_i, so as C_qd
degrades, an error controlled in q_i alone is no longer controlled in q. Euler parameters
make this routine: the seed's 3-D pendulum's initial block turns singular at the far end of
its first swing.

Policies, `TLISMNI(repartition=...)`, applied where each driver can change coordinates (each
step of TLISMNI, each accepted step of Adams, each right-hand side of the diffrax ODE):

- [`EveryStep`][] (default): chosen afresh each time.
- [`OnIllConditioning`][]: kept until `dense.dependent_block_rcond` of C_qd falls below
  `ratio` times its value when the partition was chosen.
- [`Fixed`][]: kept. The reduced-ODE drivers stop with `RESULTS.singular_partition` where the
  block degrades below `ratio` as in `OnIllConditioning`.

The partition is a discrete choice: no derivative flows through it.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jax import lax

from .._linalg import dense
from .._misc import rarely
from .._system import kinematics as kin


def choose(Cq):
    """The full-pivoting partition of C_q: `(dep, ind, rcond)`, rcond that of its C_qd."""
    Cq = lax.stop_gradient(Cq)
    dep, ind, _ = dense.full_pivot_partition(Cq)
    return dep, ind, dense.dependent_block_rcond(Cq[:, dep])


def _degraded(ratio, Cq, dep, rcond_ref):
    """Whether the block C_qd of partition `dep` has lost more than `ratio` of its
    conditioning `rcond_ref` at the choice."""
    return dense.dependent_block_rcond(Cq[:, dep]) < ratio * rcond_ref


def _changed(new_dep, dep, n):
    return jnp.any(dense.column_mask(new_dep, n) != dense.column_mask(dep, n))


class AbstractPartitionPolicy(eqx.Module):
    """When the partition of step 1 is re-chosen."""

    @abc.abstractmethod
    def update(self, Cq, dep, ind, rcond_ref):
        """Apply the policy at a configuration whose constraint Jacobian is `Cq`, given the
        current partition `(dep, ind)` and `rcond_ref`, the conditioning of its block when
        chosen (the reduced-ODE drivers: each accepted step, each right-hand side).

        **Returns:** `(dep, ind, rcond_ref, changed, degraded)`: the partition to use from
        here, whether it differs from the current one (as a set of columns), and, for
        [`Fixed`][], whether the kept block has degraded past `ratio` (the caller stops
        there)."""

    @abc.abstractmethod
    def at_step(self, model, state, h):
        """Step 1 of a TLISMNI step from `state` over `h` (a model with a varying C_q).

        **Returns:** `(dep, ind, rcond_ref, changed)`."""


class EveryStep(AbstractPartitionPolicy):
    """Choose the partition afresh at every step, as section 4 states it. The partition is
    then a function of the configuration alone, which keeps the trapezoidal rule
    time-reversible: on the seed's 3-D pendulum (whose Euler parameters force a switch twice
    per period) the energy error stays bounded (1.1e-5 J at h = 1e-3), where
    history-dependent switching drifts (4e-4 J per period with [`OnIllConditioning`][];
    `benchmarks/partitioning.py`)."""

    def update(self, Cq, dep, ind, rcond_ref):
        Cq = lax.stop_gradient(Cq)
        new_dep, new_ind, new_ref = choose(Cq)
        return new_dep, new_ind, new_ref, _changed(new_dep, dep, Cq.shape[1]), jnp.array(False)

    def at_step(self, model, state, h):
        # Chosen at the predicted mid-step configuration, so that a step and its time
        # reverse see the same partition up to O(h²). (rcond_ref is not needed here.)
        q_mid = state.q + 0.5 * h * state.qd + 0.125 * h**2 * state.qdd
        Cq_mid = lax.stop_gradient(kin.constraint_jacobian(model, q_mid, state.t + h / 2))
        dep, ind, _ = dense.full_pivot_partition(Cq_mid)
        changed = _changed(dep, state.dep, state.q.shape[0])
        return dep, ind, state.rcond_ref, changed


class OnIllConditioning(AbstractPartitionPolicy):
    """Keep the partition (and with it the sparsity pattern of eqs. 9–10, section 5 item 1)
    until the dependent block's conditioning (`dense.dependent_block_rcond`) falls below
    `ratio` times its value when the partition was chosen.

    **Arguments:**

    - `ratio`: in (0, 1); default 0.1.
    """

    ratio: float = eqx.field(default=0.1, static=True)

    def __check_init__(self):
        if not (0 < self.ratio < 1):
            raise ValueError(f"OnIllConditioning needs 0 < ratio < 1; got {self.ratio!r}.")

    def update(self, Cq, dep, ind, rcond_ref):
        Cq = lax.stop_gradient(Cq)
        degraded = _degraded(self.ratio, Cq, dep, rcond_ref)
        new_dep, new_ind, new_ref = lax.cond(degraded, lambda: choose(Cq),
                                             lambda: (dep, ind, rcond_ref))  # fmt: skip
        return new_dep, new_ind, new_ref, _changed(new_dep, dep, Cq.shape[1]), jnp.array(False)

    def at_step(self, model, state, h):
        Cq = lax.stop_gradient(kin.constraint_jacobian(model, state.q, state.t))
        need = _degraded(self.ratio, Cq, state.dep, state.rcond_ref)
        dep, ind, ref = rarely(need, lambda: choose(Cq), (state.dep, state.ind, state.rcond_ref))
        return dep, ind, ref, need


class Fixed(AbstractPartitionPolicy):
    """The initial partition throughout (TLISMNI fails where it becomes singular; the
    reduced-ODE drivers stop with `RESULTS.singular_partition` where the block's
    conditioning falls below `ratio` times its value at t0).

    **Arguments:**

    - `ratio`: in (0, 1); default 0.1.
    """

    ratio: float = eqx.field(default=0.1, static=True)

    def __check_init__(self):
        if not (0 < self.ratio < 1):
            raise ValueError(f"Fixed needs 0 < ratio < 1; got {self.ratio!r}.")

    def update(self, Cq, dep, ind, rcond_ref):
        degraded = _degraded(self.ratio, lax.stop_gradient(Cq), dep, rcond_ref)
        return dep, ind, rcond_ref, jnp.array(False), degraded

    def at_step(self, model, state, h):
        return state.dep, state.ind, state.rcond_ref, jnp.array(False)


def at_step(policy: AbstractPartitionPolicy, model, state, h):
    """Step 1: the partition for a step from `state` over `h` by `policy`:
    `(dep, ind, rcond_ref, repartitioned)`. A model without constraints or with a constant
    C_q keeps the partition of `init` (a cable pinned to the ground skips a full-pivoting
    elimination per step, 0–6 % of its Newton step)."""
    if is_fixed(model):
        return state.dep, state.ind, state.rcond_ref, jnp.array(False)
    return policy.at_step(model, state, h)


def is_fixed(model) -> bool:
    """No policy applies: no constraints, or a constant C_q (a mesh pinned to the ground),
    whose partition from `TLISMNI.init` holds throughout."""
    return model.n_constraints == 0 or model.constant_constraint_jacobian
