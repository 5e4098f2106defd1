"""Consistent initial conditions (`TLISMNI.init`): q0 projected onto the nearest point of
C(q, t0) = 0, q̇0 onto C_q q̇ + C_t = 0, q̈0 and λ0 from eq. 5, and the first partition.

The projection differentiates by the implicit function theorem (`_project_positions_jvp`;
see `implicit.py`). `init_compiled` is `TLISMNI.init` as one compiled program, shared by
`simulate`, the other drivers and `make_consistent` (`consistent.py`).
"""

from __future__ import annotations

import contextlib
import contextvars

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._linalg import dense
from .._misc import is_concrete
from .._programs import program
from .._results import RESULTS, succeeded
from .._system import kinematics as kin
from . import implicit, partition
from .state import State
from .steps import constraint_tol, inf_norm, solve_eq5


def initial_state(solver, model, t0, q0=None, qd0=None) -> tuple[State, RESULTS]:
    """`TLISMNI.init` traced: the state and its result code (see there)."""
    q = model.q0 if q0 is None else jnp.asarray(q0, model.dtype)
    qd = model.qd0 if qd0 is None else jnp.asarray(qd0, model.dtype)
    t0 = jnp.asarray(t0, q.dtype)
    m = model.n_constraints
    rank_tol = max(solver.rank_tol, 100 * float(jnp.finfo(q.dtype).eps))

    def full_rank(Cq):
        if m == 0:
            return jnp.array(True)
        piv = dense.full_pivot_partition(lax.stop_gradient(Cq))[2]
        return piv[-1] > rank_tol * piv[0]

    rank_ok_q0 = full_rank(kin.constraint_jacobian(model, q, t0))
    q, position_ok = _project_positions(model, q, t0, rank_ok_q0, solver=solver)
    Cq = kin.constraint_jacobian(model, q, t0)
    # Rank deficient at q0, or at a projected configuration that meets the constraints:
    # redundant constraints. (A projection that fails usually ends rank deficient too —
    # that is an unreachable configuration, reported as such.)
    rank_ok = rank_ok_q0 & (full_rank(Cq) | ~position_ok)

    v = kin.velocity_residual(model, q, qd, t0)
    qd = qd - Cq.T @ dense.solve_dependent(Cq @ Cq.T, v)
    linear_solver = solver.linear_solver_for(model)
    factors = linear_solver.mass_factors(model, solver.reuse_factorization)
    qdd, lam, residual = solve_eq5(model, linear_solver, 0.0, t0, q, qd, Cq, jnp.zeros_like(q),
                                   factors)  # fmt: skip
    dep, ind, rcond = partition.choose(Cq)
    if solver.integrator.alpha == 0 or solver.integrator.form != "eq11":
        residual = qdd

    result = RESULTS.where(position_ok, RESULTS.successful, RESULTS.inconsistent_initial_state)
    if model.constraint_rows is not None:
        holds = _dropped_rows_hold(model, q, t0, constraint_tol(solver.inner_tol, q))
        result = RESULTS.where(holds, result, RESULTS.redundant_constraints_violated)
    result = RESULTS.where(rank_ok, result, RESULTS.rank_deficient)
    return State(t0, q, qd, qdd, lam, residual, dep, ind, rcond, factors), result


def init_compiled(model, solver, t0, q0, qd0) -> tuple[State, RESULTS]:
    """`solver.init`, compiled: a consistent initial state and its result code.

    Compiled for `solver.for_init()`, the solver with the fields `init` does not read reset
    to their defaults: solvers that differ only in their outer loop or tolerances (the
    scene builder's default, a tight one for a reference, HHT in state-space form) share
    one compilation per model structure."""
    # t0 as an array: a Python float would be a static value of the program, compiled anew
    # for every start time.
    if isinstance(t0, (int, float, np.number)):
        t0 = np.asarray(t0, model.dtype)
    # (through the class: an equinox Module's bound method is itself a Module, and making
    # one costs a tenth of a millisecond per call)
    return _init_compiled(model, type(solver).for_init(solver), t0, q0, qd0)


# It runs once per simulation: compiled without LLVM's optimizations, in less than half the
# time, for a run time of milliseconds either way.
@program(compiler_options={"xla_backend_optimization_level": 0})
def _init_compiled(model, solver, t0, q0, qd0):
    return solver.init(model, t0, q0, qd0)


#: Set by `deferred_init_checks`.
_DEFERRED = contextvars.ContextVar("tlismni_jax_deferred_init_checks", default=False)


@contextlib.contextmanager
def deferred_init_checks():
    """Within it, a traced `check_init_result` leaves a failed initialization to the caller,
    who initializes again and reads the result code (`sweep` builds its members' models so:
    each member's own `init` reports its failure, and the program holds no host callback,
    which would keep it out of JAX's persistent cache)."""
    token = _DEFERRED.set(True)
    try:
        yield
    finally:
        _DEFERRED.reset(token)


def check_init_result(result, state):
    """Turn an initialization failure into `ValueError` (concrete) or a runtime check
    (traced; none within `deferred_init_checks`)."""
    if is_concrete(result._value):
        if not succeeded(result):
            raise ValueError(RESULTS[result])
        return state
    if _DEFERRED.get():
        return state
    return result.error_if(state, result != RESULTS.successful)


def _dropped_rows_hold(model, q, t, tol):
    """Whether the equations removed as redundant hold at q (where the kept ones do, to
    `tol`): they are then combinations of the kept ones there, satisfied to the kept
    equations' residual times the combination coefficients — 10⁴·tol allows for those."""
    C = lax.stop_gradient(model.all_constraints(q, t))[model.redundant_rows]
    return inf_norm(C) <= 1e4 * tol


# ---- the projection of q0 -------------------------------------------------------------------
def project(solver, model, q0, t0, rank_ok):
    """The point of C(q, t0) = 0 nearest to q0: q = q0 − C_q(q)ᵀw with C(q, t0) = 0.

    Minimum-norm Gauss–Newton steps q ← q − C_qᵀ(C_q C_qᵀ)⁻¹C reach the manifold
    robustly (quadratically near it) but not at its nearest point. Then q − q0 is made
    normal to it:

    - dense path: Newton's method on the optimality (KKT) conditions
      F(q, w) = [q − q0 + C_q(q)ᵀw; C(q, t0)] = 0, whose matrix
      [[I + ∇²(wᵀC), C_qᵀ], [C_q, 0]] carries the curvature of the manifold: quadratic
      convergence from q0 far off the manifold (O(1) offsets, unnormalized Euler
      parameters), where the fixed point below contracts by about |w|·curvature per step
      and fails beyond the manifold's radius of curvature;
    - sparse path (no dense n × n): fixed-point steps
      q ← q0 − C_qᵀ(C_q C_qᵀ)⁻¹[C + C_q(q0 − q)], for q0 near the manifold.

    A consistent q0 passes through unchanged. The nearest point is what makes the result
    a smooth function of q0 and the model, with the derivative of
    `_project_positions_jvp`. Returns (q, w, converged)."""
    if solver.linear_solver.dense_projection(model) and model.n_constraints:
        return _project_newton(solver, model, q0, t0, rank_ok)
    tol = constraint_tol(solver.inner_tol, q0)
    step_tol = 8 * jnp.finfo(q0.dtype).eps * (1 + inf_norm(q0))
    q = _onto_manifold(solver, model, q0, t0, rank_ok)

    def nearest(carry):
        q, _, _, it = carry
        C, Cq = kin.constraints_and_jacobian(model, q, t0)
        w = dense.solve_dependent(Cq @ Cq.T, C + Cq @ (q0 - q))
        q_new = q0 - Cq.T @ w
        return q_new, w, inf_norm(q_new - q), it + 1

    def moving(carry):
        q, _, dq, it = carry
        return (dq > step_tol) & (it < 50) & jnp.all(jnp.isfinite(q)) & rank_ok

    w0 = jnp.zeros(model.n_constraints, q0.dtype)
    inf = jnp.array(jnp.inf, q0.dtype)
    q, w, _, _ = lax.while_loop(moving, nearest, (q, w0, inf, jnp.array(0)))
    C = model.constraints(q, t0)
    return q, w, (inf_norm(C) <= tol) & jnp.all(jnp.isfinite(q))


def _onto_manifold(solver, model, q0, t0, rank_ok):
    """Minimum-norm Gauss–Newton steps q ← q − C_qᵀ(C_q C_qᵀ)⁻¹C from q0 until
    ‖C‖∞ ≤ the constraint tolerance (at most 50; stopped by a non-finite q or
    `rank_ok` false): a point on C(q, t0) = 0, not yet the nearest one."""
    tol = constraint_tol(solver.inner_tol, q0)

    def gauss_newton(carry):
        q, C, it = carry
        _, Cq = kin.constraints_and_jacobian(model, q, t0)
        q = q - Cq.T @ dense.solve_dependent(Cq @ Cq.T, C)
        return q, model.constraints(q, t0), it + 1

    def off(carry):
        q, C, it = carry
        return (inf_norm(C) > tol) & (it < 50) & jnp.all(jnp.isfinite(q)) & rank_ok

    C0 = model.constraints(q0, t0)
    return lax.while_loop(off, gauss_newton, (q0, C0, jnp.array(0)))[0]


def _project_newton(solver, model, q0, t0, rank_ok):
    """`project` on the dense path: Gauss–Newton onto the manifold, then Newton on the
    KKT conditions of min ½|q − q0|² subject to C(q, t0) = 0.

    The two phases are one `lax.while_loop` whose body evaluates C, C_q and the
    curvature ∇²(wᵀC) = ∂(C_q(q)ᵀw)/∂q once, by one forward-mode Jacobian (`jax.jacfwd`
    of q ↦ (C(q), C_q(q)ᵀw)): each call site of the constraints is traced and compiled
    anew, and a model with many joints (the 3-D zoo of `tests/test_joints_forces.py`,
    n = 98) spent 18.5 s compiling a projection with five of them, and now spends 10 s
    (wall time of a first jitted call). The Gauss–Newton
    iterations compute the curvature they do not use; at O(n) forward directions that
    costs a few microseconds, run once per simulation."""
    tol = constraint_tol(solver.inner_tol, q0)
    step_tol = 64 * jnp.finfo(q0.dtype).eps * (1 + inf_norm(q0))
    n, m = q0.shape[0], model.n_constraints
    dtype = q0.dtype

    def derivatives(q, w):
        """C(q), C_q(q) and I + ∇²(wᵀC)(q)."""
        def f(x):
            C, pullback = jax.vjp(lambda y: model.constraints(y, t0), x)
            return (C, pullback(w)[0]), C

        (Cq, H), C = jax.jacfwd(f, has_aux=True)(q)
        return C, Cq, jnp.eye(n, dtype=dtype) + H

    def gauss_newton(q, w, C, Cq, H, it):
        """Phase 0: a minimum-norm step onto the manifold; on it (or after 50 steps),
        the least-squares multipliers of q − q0 start phase 1 at the same q."""
        on = (inf_norm(C) <= tol) | (it >= 50)
        gram = Cq @ Cq.T
        rhs = jnp.where(on, Cq @ (q0 - q), C)
        y = dense.solve_dependent(gram, rhs)
        q_new = jnp.where(on, q, q - Cq.T @ y)
        return q_new, jnp.where(on, y, w), on.astype(int), jnp.array(jnp.inf, dtype)

    def kkt_newton(q, w, C, Cq, H, it):
        """Phase 1: Newton on F(q, w) = [q − q0 + C_qᵀw; C] = 0."""
        A = jnp.block([[H, Cq.T], [Cq, jnp.zeros((m, m), dtype)]])
        dz = dense.solve_once(A, -jnp.concatenate([q - q0 + Cq.T @ w, C]))
        return q + dz[:n], w + dz[n:], jnp.array(1), inf_norm(dz[:n])

    def body(carry):
        q, w, phase, _, it = carry
        C, Cq, H = derivatives(q, w)
        q, w, phase, dq = lax.cond(phase == 0, gauss_newton, kkt_newton, q, w, C, Cq, H, it)
        return q, w, phase, dq, it + 1

    def moving(carry):
        q, _, _, dq, it = carry
        return (dq > step_tol) & (it < 100) & jnp.all(jnp.isfinite(q)) & rank_ok

    init = (q0, jnp.zeros(m, dtype), jnp.array(0), jnp.array(jnp.inf, dtype), jnp.array(0))
    q, w, _, _, _ = lax.while_loop(moving, body, init)
    C = model.constraints(q, t0)
    return q, w, (inf_norm(C) <= tol) & jnp.all(jnp.isfinite(q))


@eqx.filter_custom_jvp
def _project_positions(model, q0, t0, rank_ok, *, solver):
    q, _, ok = project(solver, model, q0, t0, rank_ok)
    return q, ok


@_project_positions.def_jvp
def _project_positions_jvp(primals, tangents, *, solver):
    """The nearest consistent point: F(q, w) = [q − q0 + C_q(q)ᵀw; C(q, t0)] = 0, so
    F_z dz = −F_p dp with z = (q, w), one dense (n + m) solve at the start of a run."""
    model, q0, t0, rank_ok = primals
    q, w, ok = project(solver, model, q0, t0, rank_ok)
    if model.n_constraints == 0:  # nothing to project: q = q0
        return (q, ok), (tangents[1], None)
    if implicit.all_none(tangents):
        return (q, ok), (None, None)
    n = q.shape[0]

    def F(z, model, q0, t0):
        x, mu = z[:n], z[n:]
        C, Cq = kin.constraints_and_jacobian(model, x, t0)
        return jnp.concatenate([x - q0 + Cq.T @ mu, C])

    z = jnp.concatenate([q, w])
    F_z = jax.jacfwd(F)(z, model, q0, t0)
    t_p = implicit.materialise((model, q0, t0), tangents[:3])
    _, dF = implicit.jvp(lambda m, x0, s: F(z, m, x0, s), (model, q0, t0), t_p)
    dz = -jnp.linalg.solve(F_z, dF)
    return (q, ok), (dz[:n], None)
