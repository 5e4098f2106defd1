"""Baseline: the constrained system as an ODE in the independent coordinates, solved by diffrax.

Coordinate partitioning (section 4, step 1) turns the index-3 DAE of eqs. 1–2 into an ODE:
with q = [q_i, q_d] and the dependent block C_qd nonsingular, C(q_i, q_d, t) = 0 fixes
q_d(q_i, t) (eq. 9), C_q q̇ = −C_t fixes q̇_d (eq. 10), and eq. 5 gives the accelerations. The
independent coordinates then obey the ODE

    d/dt [q_i, q̇_i] = [q̇_i, q̈_i(t, q_i, q̇_i)],

which any explicit or implicit ODE solver can integrate with error control — the classical
alternative to TLISMNI's implicit Newmark steps (generalized coordinate partitioning: Wehage and
Haug, J. Mech. Des. 104, 1982; Haug, *Computer-Aided Kinematics and Dynamics of Mechanical
Systems*, 1989).

The diffrax state is y = (q, q̇), full vectors. The vector field reads q_i, q̇_i from y,
solves eq. 9 for q_d by Newton's method started from y's q_d, and returns (q̇, q̈), both full.
The independent part is the exact reduced ODE. The dependent part of y is integrated too but
never read except as the Newton starting guess: it follows q_d(t) to about the ODE tolerance, so
Newton needs few iterations. The derivative of the Newton solve comes from the implicit
function theorem (`steps.inner_loop`) and does not depend on the guess, so diffrax's adjoints
(discretise-then-optimise `RecursiveCheckpointAdjoint`, optimise-then-discretise
`BacksolveAdjoint`) differentiate the reduced ODE. At the saved times the dependent
coordinates and velocities are solved again, so the returned configurations satisfy the
constraints at all three levels to round-off.

The partition follows the policy of the `tlismni` argument (`partition`), applied at each
right-hand side: by default the one full pivoting gives at y's configuration. On the
constraint manifold the vector field is the same in every partition, so a change needs no
hand-over; the 3-D pendulum's Euler parameters need it twice per period. With
`repartition=Fixed()` an event stops the run where the fixed block degrades
(`RESULTS.singular_partition`). `Solution.rcond` reports the conditioning of the
dependent block at the saved times.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._integrator import partition
from .._integrator.tlismni import TLISMNI, default_solver
from .._linalg import dense
from .._misc import is_concrete
from .._results import RESULTS
from .._simulate import (
    check_init_result,
    check_model_and_solver,
    check_save_times,
    check_values,
    initial_state,
    raise_if_failed,
)
from .._solution import Solution
from .._system import kinematics as kin
from .reduced import complete

if TYPE_CHECKING:
    import diffrax

# diffrax is imported by the functions that use it, not with this module: `simulate` routes
# through here, and its TLISMNI and Adams runs need no diffrax (a third of a second to import).


def _partition_at(model, tl, t, q, p0):
    """The partition the policy gives at configuration q (each right-hand side): a function
    of q alone, so the vector field stays a function of (t, y). `p0 = (dep, ind, rcond)` is
    the one chosen at t0. For `Fixed` it is p0 (the run's event stops where it degrades)."""
    dep0, ind0, ref0 = p0
    if partition.is_fixed(model) or isinstance(tl.repartition, partition.Fixed):
        return dep0, ind0
    Cq = kin.constraint_jacobian(model, q, t)
    dep, ind, _, _, _ = tl.repartition.update(Cq, dep0, ind0, ref0)
    return dep, ind


def _vector_field(treedef, static, tl):
    """d/dt (q, q̇) = (q̇, q̈), exact for the independent part, as a function of
    `args = (the model's array leaves, the partition at t0)`. Only arrays go into `args`: with
    an empty tuple anywhere in `args` (models have some) diffrax 0.7.2's `BacksolveAdjoint`
    fails in its backward solve ("Argument '()' ... is not a valid JAX type"). A failed
    Newton solve returns NaN, which diffrax's adaptive controllers treat as a rejected step.

    On the constraint manifold the field is the same in every partition; off it (by the
    integration error of y's dependent part) a change of partition moves it by as much,
    a jump the error control absorbs."""

    def f(t, y, args):
        leaves, p0 = args
        model = eqx.combine(jax.tree_util.tree_unflatten(treedef, leaves), static)
        dep, ind = _partition_at(model, tl, t, y[0], p0)
        q, qd, qdd, _, _, ok = complete(model, tl, t, *y, dep, ind)
        nan = jnp.array(jnp.nan, q.dtype)
        return jnp.where(ok, qd, nan), jnp.where(ok, qdd, nan)

    # Jitted: diffrax traces the vector field several times (step-size selection, the stages,
    # the adjoint's vjp); a jitted function reuses one jaxpr and its cached derivatives.
    return jax.jit(f)


def _degraded_event(treedef, static, tl):
    """`Fixed`: a terminating event where the fixed block C_qd degrades (`partition`)."""
    import diffrax


    def cond(t, y, args, **_):
        leaves, (dep0, ind0, ref0) = args
        model = eqx.combine(jax.tree_util.tree_unflatten(treedef, leaves), static)
        Cq = kin.constraint_jacobian(model, y[0], t)
        return tl.repartition.update(Cq, dep0, ind0, ref0)[4]

    return diffrax.Event(cond)


@eqx.filter_jit
def _solve(model, tl, state0, solver, t0, t1, dt0, ts, stepsize_controller, adjoint,
           max_steps: int, progress_meter):  # fmt: skip
    import diffrax

    p0 = (state0.dep, state0.ind, state0.rcond_ref)
    model = model.precompute()  # outside the solver's loop (`Model.precompute`)
    dynamic, static = eqx.partition(model, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(dynamic)
    args = (tuple(leaves), p0)
    term = diffrax.ODETerm(_vector_field(treedef, static, tl))
    watch = isinstance(tl.repartition, partition.Fixed) and not partition.is_fixed(model)
    event = _degraded_event(treedef, static, tl) if watch else None
    # diffrax's BacksolveAdjoint takes one SaveAt, not `subs`: t1 then ends the saved times.
    backsolve = isinstance(adjoint, diffrax.BacksolveAdjoint)
    if backsolve:
        saveat = diffrax.SaveAt(ts=jnp.append(ts, t1))
    else:
        saveat = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)])
    sol = diffrax.diffeqsolve(
        term, solver, t0, t1, dt0, (state0.q, state0.qd), args,
        saveat=saveat,
        stepsize_controller=stepsize_controller,
        adjoint=adjoint, max_steps=max_steps, throw=False, event=event,
        progress_meter=progress_meter,
    )  # fmt: skip
    stopped = jnp.array(False) if event is None else sol.event_mask
    result = RESULTS.where(stopped, RESULTS.singular_partition, _ours(sol.result))
    if backsolve:  # the times reached, the rest +inf: the run stopped after the last one
        t_final = jnp.where(sol.result == diffrax.RESULTS.successful, t1,
                            jnp.max(jnp.where(jnp.isfinite(sol.ts), sol.ts, t0)))  # fmt: skip
        ys = jax.tree.map(lambda y: y[:-1], sol.ys)
    else:
        t_final = sol.ts[1][-1]
        ys = sol.ys[0]
    reached = ts <= t_final

    # The projected configuration at the saved times (the state there is only approximate
    # in its dependent part), each in the partition the policy gives there.
    def complete_at(t, q, qd):
        dep, ind = _partition_at(model, tl, t, q, p0)
        q, qd, qdd, lam, Cq, _ = complete(model, tl, t, q, qd, dep, ind)
        return q, qd, qdd, lam, dense.dependent_block_rcond(lax.stop_gradient(Cq)[:, dep])

    q, qd, qdd, lam, rcond = jax.vmap(complete_at)(jnp.where(reached, ts, t0), *ys)
    nan = lambda x: jnp.where(reached.reshape((-1,) + (1,) * (x.ndim - 1)), x, jnp.nan)  # noqa: E731
    stats = dict(num_steps=sol.stats["num_accepted_steps"],
                 num_rejected_steps=sol.stats["num_rejected_steps"])  # diffrax's counts
    return Solution(ts=ts, q=nan(q), qd=nan(qd), qdd=nan(qdd), lam=nan(lam), result=result,
                    t_final=t_final, stats=stats, rcond=nan(rcond))


def _ours(result):
    """diffrax's result code as a [`RESULTS`][] item."""
    import diffrax

    codes = [(diffrax.RESULTS.max_steps_reached, RESULTS.max_steps_reached),
             (diffrax.RESULTS.dt_min_reached, RESULTS.step_size_too_small)]  # fmt: skip
    out = RESULTS.where(result == diffrax.RESULTS.successful, RESULTS.successful,
                        RESULTS.ode_solver_failed)  # fmt: skip
    for theirs, mine in codes:
        out = RESULTS.where(result == theirs, mine, out)
    return out


def run_ode(
    model,
    solver: diffrax.AbstractSolver | None = None,
    t0=0.0,
    t1=1.0,
    dt0=None,
    *,
    ts=None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
    max_steps: int = 100_000,
    q0=None,
    qd0=None,
    throw: bool = True,
    tlismni: TLISMNI | None = None,
    progress_meter: diffrax.AbstractProgressMeter | None = None,
) -> Solution:
    """Integrate a multibody model with a diffrax ODE solver on the independent coordinates
    (the module docstring gives the formulation).

    **Arguments:**

    - `model`: a [`Model`][].
    - `solver`: a diffrax ODE solver; default `diffrax.Tsit5()`.
    - `t0`, `t1`: the time interval; `dt0`: the initial step (`None`: chosen by the adaptive
      controller; required with `diffrax.ConstantStepSize`).
    - `ts`: times to save, non-decreasing in [t0, t1]; default `[t1]`.
    - `stepsize_controller`: default `diffrax.PIDController(rtol=1e-8, atol=1e-8)`, on all
      components of (q, q̇).
    - `adjoint`: how reverse mode differentiates the solve; default
      `diffrax.RecursiveCheckpointAdjoint()` (through the solver's steps), or
      `diffrax.BacksolveAdjoint()` (the continuous adjoint ODE, backwards in time).
    - `max_steps`: diffrax's cap on the number of steps.
    - `q0`, `qd0`: initial coordinates and velocities (default: the model's), made
      consistent with the constraints as in `simulate`.
    - `throw`: raise [`SimulationError`][] when the run fails; with `False`, check `result`
      and `t_final`.
    - `progress_meter`: diffrax's (default `diffrax.NoProgressMeter()`).
    - `tlismni`: the [`TLISMNI`][] whose `init` gives the consistent initial state and the
      partition at t0, whose `repartition` policy applies at each right-hand side, and whose
      inner loop (`inner_tol`, `max_inner_iterations`) solves eq. 9; default `TLISMNI()`.

    **Returns:** a [`Solution`][] (with `rcond`).

    The model and the initial state are passed to diffrax as `args` and `y0`, so `jax.grad`
    with respect to model parameters, `q0` and `qd0` works with either adjoint. A model without
    constraints works too (every coordinate is then independent: M q̈ = Q). As with
    `diffrax.diffeqsolve`, Python floats in `stepsize_controller` are compile-time constants:
    pass `rtol`/`atol` as JAX arrays to reuse one compilation across tolerances.
    """
    import diffrax

    call = "simulate(model, ODE(diffrax solver), t0, t1, dt0)"
    if isinstance(model, diffrax.AbstractSolver):
        raise ValueError(f"model and solver are swapped: call {call}, the Model first, then "
                         "the diffrax solver (e.g. diffrax.Tsit5()).")  # fmt: skip
    check_model_and_solver(call, model)
    tl = default_solver() if tlismni is None else tlismni
    if not isinstance(tl, TLISMNI):
        raise ValueError(f"tlismni must be a tlismni_jax.TLISMNI; got {type(tl).__name__}.")
    solver = diffrax.Tsit5() if solver is None else solver
    if not isinstance(solver, diffrax.AbstractSolver):
        raise ValueError(f"solver must be a diffrax solver (e.g. diffrax.Tsit5()); got "
                         f"{type(solver).__name__}. For TLISMNI use tlismni_jax.simulate.")
    if stepsize_controller is None:
        stepsize_controller = diffrax.PIDController(rtol=1e-8, atol=1e-8)
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    progress_meter = diffrax.NoProgressMeter() if progress_meter is None else progress_meter
    if not (isinstance(max_steps, int) and max_steps >= 1):
        raise ValueError(f"max_steps must be an integer >= 1; got {max_steps!r}.")
    ts = check_save_times(t0, t1, ts)

    model = check_values(model, q0, qd0)
    dtype = model.dtype
    # a concrete t0 as the Python float `simulate` passes: its compiled initialization is reused
    state0, result = initial_state(model, tl, float(t0) if is_concrete(t0) else t0, q0, qd0)
    xp = np if is_concrete(t0, t1, dt0) else jnp  # (see `_check_times`)
    t0, t1 = xp.asarray(t0, dtype), xp.asarray(t1, dtype)
    state0 = check_init_result(result, state0)
    dt0 = None if dt0 is None else xp.asarray(dt0, dtype)
    sol = _solve(model, tl, state0, solver, t0, t1, dt0, ts.astype(dtype), stepsize_controller,
                 adjoint, max_steps, progress_meter)  # fmt: skip
    return raise_if_failed(sol, sol.failed_step, sol.t_final) if throw else sol
