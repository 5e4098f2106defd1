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
function theorem (`TLISMNI._inner_loop`) and does not depend on the guess, so diffrax's adjoints
(discretise-then-optimise `RecursiveCheckpointAdjoint`, optimise-then-discretise
`BacksolveAdjoint`) differentiate the reduced ODE. At the saved times the dependent
coordinates and velocities are solved again, so the returned configurations satisfy the
constraints at all three levels to round-off.

The partition is the one `TLISMNI.init` chooses at t0, fixed for the whole run. It must stay
nonsingular along the trajectory (C_qd invertible). For the planar pendulums, whose dependent
coordinates are the pivot node's position, it always is; for the 3-D rigid pendulum in Euler
parameters it need not be (TLISMNI re-chooses its partition twice per period there).
`DiffraxSolution.rcond` reports the conditioning of C_qd at the saved times.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Float, Int

from .._integrator.tlismni import TLISMNI, _solve_eq5, default_solver
from .._linalg import dense
from .._misc import is_concrete
from .._simulate import check_init_result, check_values, initial_state


class DiffraxSolution(eqx.Module):
    """A trajectory from `simulate_diffrax`.

    **Fields:**

    - `ts`: saved times, `(S,)`.
    - `q`, `qd`, `qdd`: coordinates, velocities and accelerations at `ts`, `(S, n)`, with the
      dependent parts solved from the constraints (eqs. 9, 10 and 5).
    - `lam`: Lagrange multipliers at `ts`, `(S, m)`.
    - `rcond`: conditioning indicator of the fixed dependent block C_qd at `ts`
      (`dense.dependent_block_rcond`; ≈ 0 means the partition has become singular).
    - `num_steps`, `num_accepted_steps`, `num_rejected_steps`: diffrax's step counts.
    - `result`: diffrax's result code (`diffrax.RESULTS`).

    The fields `ts`, `q`, `qd`, `qdd` are those of a [`Solution`][], so `tj.beam_position`,
    `tj.energies` and `tj.constraint_residuals` take a `DiffraxSolution` too.
    """

    ts: Float[Array, " S"]
    q: Float[Array, "S n"]
    qd: Float[Array, "S n"]
    qdd: Float[Array, "S n"]
    lam: Float[Array, "S m"]
    rcond: Float[Array, " S"]
    num_steps: Int[Array, ""]
    num_accepted_steps: Int[Array, ""]
    num_rejected_steps: Int[Array, ""]
    result: diffrax.RESULTS


def _complete(model, tl, t, q, qd, dep, ind):
    """(q_i, q̇_i) from (q, q̇) → the full (q, q̇, q̈, λ) on the constraint manifold, and
    whether the Newton solve of eq. 9 converged. q's dependent part is only the starting
    guess of that solve (its derivative with respect to it is zero: `TLISMNI._inner_loop`)."""
    q, Cq, _, ok = tl._inner_loop(model, q, t, dep)
    qd = TLISMNI._dependent_velocities(model, q, qd, t, Cq, dep, ind)
    qdd, lam, _ = _solve_eq5(model, 0.0, t, q, qd, Cq, jnp.zeros_like(q),
                            tl.linear_solver_for(model))
    return q, qd, qdd, lam, Cq, ok


def _vector_field(treedef, static, tl):
    """d/dt (q, q̇) = (q̇, q̈), exact for the independent part, as a function of
    `args = (the model's array leaves, dep, ind)`. Only arrays go into `args`: with an empty
    tuple anywhere in `args` (models have some) diffrax 0.7.2's `BacksolveAdjoint` fails in
    its backward solve ("Argument '()' ... is not a valid JAX type"). A failed Newton solve
    returns NaN, which diffrax's adaptive controllers treat as a rejected step."""

    def f(t, y, args):
        leaves, dep, ind = args
        model = eqx.combine(jax.tree_util.tree_unflatten(treedef, leaves), static)
        q, qd, qdd, _, _, ok = _complete(model, tl, t, *y, dep, ind)
        nan = jnp.array(jnp.nan, q.dtype)
        return jnp.where(ok, qd, nan), jnp.where(ok, qdd, nan)

    # Jitted: diffrax traces the vector field several times (step-size selection, the stages,
    # the adjoint's vjp); a jitted function reuses one jaxpr and its cached derivatives
    # (measured: tracing BacksolveAdjoint's gradient took 17 CPU-s, now 6).
    return jax.jit(f)


@eqx.filter_jit
def _solve(model, tl, state0, solver, t0, t1, dt0, ts, stepsize_controller, adjoint,
           max_steps: int, throw: bool):  # fmt: skip
    dep, ind = state0.dep, state0.ind
    model = model.precompute()  # outside the solver's loop (`Model.precompute`)
    dynamic, static = eqx.partition(model, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(dynamic)
    args = (tuple(leaves), dep, ind)
    term = diffrax.ODETerm(_vector_field(treedef, static, tl))
    sol = diffrax.diffeqsolve(
        term, solver, t0, t1, dt0, (state0.q, state0.qd), args, saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=stepsize_controller, adjoint=adjoint, max_steps=max_steps,
        throw=throw,
    )  # fmt: skip
    # The projected configuration at the saved times (the state there is only approximate
    # in its dependent part).
    q, qd, qdd, lam, Cq, _ = jax.vmap(
        lambda t, q, qd: _complete(model, tl, t, q, qd, dep, ind))(sol.ts, *sol.ys)
    rcond = jax.vmap(lambda c: dense.dependent_block_rcond(lax.stop_gradient(c)[:, dep]))(Cq)
    return DiffraxSolution(
        ts=sol.ts, q=q, qd=qd, qdd=qdd, lam=lam, rcond=rcond,
        num_steps=sol.stats["num_steps"], num_accepted_steps=sol.stats["num_accepted_steps"],
        num_rejected_steps=sol.stats["num_rejected_steps"], result=sol.result,
    )  # fmt: skip


def _check_times(t0, t1, ts):
    if is_concrete(t0, t1):
        for name, v in (("t0", t0), ("t1", t1)):
            if np.ndim(v) != 0 or not np.isfinite(float(v)):
                raise ValueError(f"{name} must be a finite scalar; got {v!r}.")
        if float(t1) <= float(t0):
            raise ValueError(f"t1 must be > t0; got t0={float(t0)}, t1={float(t1)}.")
    # NumPy while concrete (the jitted solve traces NumPy arrays too): no eager dispatch
    xp = np if is_concrete(t1, ts) else jnp
    ts = xp.reshape(xp.asarray(t1), (1,)) if ts is None else xp.asarray(ts)
    if ts.ndim != 1 or ts.shape[0] == 0:
        raise ValueError(f"ts must be a non-empty 1-D array of times; got shape {ts.shape}.")
    if is_concrete(t0, t1, ts):
        a = np.asarray(ts, dtype=float)
        if not np.all(np.isfinite(a)):
            raise ValueError("ts must be finite.")
        if np.any(np.diff(a) < 0):
            raise ValueError("ts must be non-decreasing (sort the save times).")
        if a[0] < float(t0) or a[-1] > float(t1):
            raise ValueError(f"ts must lie in [t0, t1] = [{float(t0)}, {float(t1)}]; got "
                             f"[{a[0]}, {a[-1]}]. Widen [t0, t1] or drop those times.")  # fmt: skip
    return ts


def simulate_diffrax(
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
) -> DiffraxSolution:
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
    - `throw`: raise when diffrax fails; with `False`, check `result`.
    - `tlismni`: the [`TLISMNI`][] whose `init` gives the consistent initial state and the
      partition, and whose inner loop (`inner_tol`, `max_inner_iterations`) solves eq. 9;
      default `TLISMNI()`.

    **Returns:** a [`DiffraxSolution`][].

    The model and the initial state are passed to diffrax as `args` and `y0`, so `jax.grad`
    with respect to model parameters, `q0` and `qd0` works with either adjoint. A model without
    constraints works too (every coordinate is then independent: M q̈ = Q). As with
    `diffrax.diffeqsolve`, Python floats in `stepsize_controller` are compile-time constants:
    pass `rtol`/`atol` as JAX arrays to reuse one compilation across tolerances.
    """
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
    if not (isinstance(max_steps, int) and max_steps >= 1):
        raise ValueError(f"max_steps must be an integer >= 1; got {max_steps!r}.")
    ts = _check_times(t0, t1, ts)

    model = check_values(model, q0, qd0)
    dtype = model.dtype
    # a concrete t0 as the Python float `simulate` passes: its compiled initialization is reused
    state0, result = initial_state(model, tl, float(t0) if is_concrete(t0) else t0, q0, qd0)
    xp = np if is_concrete(t0, t1, dt0) else jnp  # (see `_check_times`)
    t0, t1 = xp.asarray(t0, dtype), xp.asarray(t1, dtype)
    state0 = check_init_result(result, state0)
    dt0 = None if dt0 is None else xp.asarray(dt0, dtype)
    return _solve(model, tl, state0, solver, t0, t1, dt0, ts.astype(dtype), stepsize_controller,
                  adjoint, max_steps, throw)  # fmt: skip
