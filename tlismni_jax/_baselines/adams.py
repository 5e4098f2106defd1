"""Baseline: explicit Adams predictor–corrector on the independent coordinates (section 6).

The paper compares TLISMNI with an explicit Adams method. As in `diffrax_ode`, coordinate
partitioning (section 4, step 1) reduces eqs. 1–2 to the ODE of the independent coordinates

    y = [q_i, q̇_i],   y' = f(t, y) = [q̇_i, q̈_i(t, q_i, q̇_i)],

and every evaluation of f is one call of `reduced.complete`: the inner Newton loop (eq. 9,
`steps.inner_loop`) for q_d, the velocity solve (eq. 10) for q̇_d, and eq. 5 for q̈ and λ —
one force evaluation each. The dependent parts are never integrated: the full q, q̇ of the
latest evaluation are only the Newton starting guess of the next. At the saved times the state
is completed once more (as in the diffrax baseline), so the returned q, q̇, q̈ satisfy the
constraints at position, velocity and acceleration level to the inner tolerance / round-off.

The partition follows the policy of the `tlismni` argument (`partition`), applied after each
accepted step. A partition is valid only while its dependent block C_qd stays well
conditioned: the seed's 3-D pendulum's initial one (an Euler parameter dependent) degrades
at the far end of the first swing, where the reduced ODE is nearly singular and an error
controlled in q_i alone is not controlled in q_d.

**Re-partitioning** (the default policy, `EveryStep`): after each accepted step the
partition is chosen afresh at the new configuration (full pivoting of C_q, as in
`TLISMNI.init`), and where it differs the integration goes on in the new independent
coordinates without a restart. The Adams formulas are linear in the derivatives, so the
history of any coordinate is the same slice of the full history: the run keeps the full
(q̇, q̈) of its last K accepted steps (complete, consistent values), and the new y and its
history are gathered from them and from the complete state at the switch (no extra
evaluation; one m × n elimination per step). Order, step and error control carry on, in
both modes. Each saved time is completed in the partition of the step that served it
(fixed mode: the one full pivoting gives there). On the 3-D pendulum over 2 s the partition
changes 3 times, at the bottoms of the swing. (`OnIllConditioning`, switching only once
the block's conditioning has fallen to its `ratio` of its value at the choice,
gives errors 10–100× larger: the nearly singular stretch before each switch amplifies
them.) With `Fixed()` a run whose block degrades that far stops with
`RESULTS.singular_partition`.

**Fixed-step, fixed-order mode** (`dt`, `order` = k): PECE with the Adams–Bashforth k-step
predictor (order k) and the Adams–Moulton corrector of order k (the implicit (k−1)-step
formula on t_{n+1}, …, t_{n−k+2}), both evaluated:

    P: y^P = y_n + h Σ_{j<k} β*_j f_{n−j}      E: f^P = f(t_{n+1}, y^P)
    C: y_{n+1} = y_n + h (β_0 f^P + Σ_{1≤j<k} β_j f_{n+1−j})      E: f_{n+1} = f(t_{n+1}, y_{n+1})

Two force evaluations per step; global order k (the classical ABM pairs, e.g. AB4–AM4 for
k = 4). The k most recent derivatives live in a (k, 2 n_i) array in the `lax.scan` carry
(and in full, (k, 2n), for a change of partition).
*Start-up*: the first k − 1 steps are one block, solved by Picard iteration of the
collocation formulas y_j = y_0 + h Σ_i W_ji f_i (W: integrals over [0, j] of the Lagrange basis
on the nodes 0, …, k−1) — k sweeps, each evaluating f at the k − 1 new points in parallel.
Each sweep gains one power of h, so after k sweeps the start values are within O(h^{k+1}) of
the exact solution and the start-up does not lower the global order for any k (a ramp from
order 1 would cap it at 2, a classical RK4 start at 5). Cost: k(k−1) force evaluations, once.

**Adaptive mode** (`rtol`, `atol`): variable step size and order in the manner of
Shampine–Gordon's DE/STEP, inside one `lax.while_loop` (rejected steps are retried there):

- the same PECE pair, at order k, on the actual (variable) past times: the coefficients are
  the integrals of the Lagrange basis on the past nodes (Gauss–Legendre, exact), which is
  the quadrature DE's modified divided differences compute recursively (same polynomials,
  another algebra; O(k²) per coefficient set here, with k ≤ 12 that is immaterial);
- local error estimates at orders k−1, k and k+1 from differences of correctors of
  consecutive orders built on the same data (E_k = ‖y^C_{k+1} − y^C_k‖, in the weighted RMS
  norm with weights atol + rtol·max(|y_n|, |y_{n+1}|)); a step is accepted when E_k ≤ 1;
- order: lowered when E_{k−1} ≤ E_k, raised when E_{k+1} < E_k after k + 1 steps at
  constant h (DE also consults E_{k−2}; not done here); a start phase raises the order and
  doubles h every step from order 1 until the first failure or order reduction, as DE does;
- step: doubled when 2^{k+1} E ≤ 0.5, kept when E ≤ 0.5, else reduced by
  max(0.5, min(0.9, (0.5/E)^{1/(k+1)})); after a rejection halved (quartered, with order 1,
  from the third consecutive one). A failed Newton solve or a non-finite value in an
  evaluation counts as a rejection; the run fails (with that code; `nonfinite` when the
  error test alone drove the step down) only when the step underflows (h < 16 eps |t|).
- Unlike DE, the step advances with the order-k corrector (no local extrapolation) and
  the save times `ts` are served by the method's interpolant (the step's order-k
  polynomial in f, integrated: accurate to the local error); the last step is shortened
  to land on t1 exactly.
- Each iteration of the loop makes exactly one evaluation, for the predictor, the
  corrector or the completion of a save time the last step passed (`stage`). XLA compiles
  every call site of the model's functions apart, and one site instead of three about
  halves the compile time; the results are the same.

Measured on the seed's rigid pendulum (0.3 s, `tests/test_adams.py`): the fixed mode's
observed orders are 1.03, 2.10, 4.12 for k = 1, 2, 4; the adaptive mode's error at t1 falls
from 5.8e-5 to 1.4e-9 as rtol = atol goes from 1e-6 to 1e-10, in 47 → 58 steps (orders up to
12), about 2 evaluations per step.

Differentiation: the fixed mode is a `lax.scan` of differentiable evaluations (the Newton
solve by the implicit function theorem), so reverse mode can go through it; the adaptive
mode's `lax.while_loop` supports forward mode only. Neither is tested for gradients.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array

from .._integrator import partition
from .._integrator.tlismni import TLISMNI, default_solver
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

_MAX_ORDER = 12
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)  # exact for the degree ≤ 13 integrands
_GL_X, _GL_W = 0.5 * (_GL_X + 1.0), 0.5 * _GL_W  # on [0, 1]


# ---- the quadrature coefficients -------------------------------------------------------------


def _weights(s, k, theta):
    """w_j = ∫_0^θ L_j(u) du for the Lagrange basis L_j on the first `k` nodes of `s` (in
    units of the step, the current time at 0); zero for j ≥ k. `k` and `θ` may be traced.
    Then y(t_n + θh) = y_n + h Σ_j w_j f_j integrates the polynomial through (s_j, f_j)."""
    K = s.shape[0]
    j = jnp.arange(K)
    active = j < k
    mask = active[None, :] & (j[:, None] != j[None, :])  # [j, l]: l ≠ j, l active
    denom = jnp.where(mask, s[:, None] - s[None, :], 1.0)
    u = theta * jnp.asarray(_GL_X, s.dtype)
    factor = jnp.where(mask[None], (u[:, None, None] - s[None, None, :]) / denom[None], 1.0)
    w = theta * (jnp.asarray(_GL_W, s.dtype) @ jnp.prod(factor, axis=-1))
    return jnp.where(active, w, 0.0)


# ---- one evaluation of f -------------------------------------------------------------------


def _evaluate_full(model, tl, t, y, q, qd, dep, ind):
    """f(t, y) = (q̇_i, q̈_i) for y = (q_i, q̇_i), with the full (q, q̇) of the previous
    evaluation as the Newton guess. Returns (f, full q, q̇, q̈, λ, C_q, result code)."""
    ni = ind.shape[0]
    q = q.at[ind].set(y[:ni], unique_indices=True)
    qd = qd.at[ind].set(y[ni:], unique_indices=True)
    q, qd, qdd, lam, Cq, ok = complete(model, tl, t, q, qd, dep, ind)
    f = jnp.concatenate([qd[ind], qdd[ind]])
    finite = jnp.all(jnp.isfinite(f)) & jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(qd))
    code = RESULTS.where(ok, RESULTS.successful, RESULTS.inner_max_iterations)
    code = RESULTS.where(finite, code, RESULTS.nonfinite)
    return f, q, qd, qdd, lam, Cq, code


def _evaluate(model, tl, t, y, q, qd, dep, ind):
    """`_evaluate_full` without q̈, λ and C_q: (f, full q, full q̇, result code)."""
    f, q, qd, _, _, _, code = _evaluate_full(model, tl, t, y, q, qd, dep, ind)
    return f, q, qd, code


def _first_failure(a, b):
    return RESULTS.where(a == RESULTS.successful, b, a)


def _finish(model, tl, ts, buf_q, buf_qd, dep, ind):
    """The full consistent state at the saved times (a no-op Newton solve where the saved
    configuration is already complete), NaN where nothing was saved. Each in the partition
    full pivoting gives there: the one at t0 may be singular at a later saved time."""

    def complete_at(t, q, qd):
        d, i = (dep, ind) if partition.is_fixed(model) else partition.choose(
            kin.constraint_jacobian(model, q, t))[:2]
        return complete(model, tl, t, q, qd, d, i)

    q, qd, qdd, lam, _, _ = jax.vmap(complete_at)(ts, buf_q, buf_qd)
    saved = jnp.all(jnp.isfinite(buf_q), axis=1)[:, None]
    nan = jnp.array(jnp.nan, q.dtype)
    return (jnp.where(saved, q, nan), jnp.where(saved, qd, nan), jnp.where(saved, qdd, nan),
            jnp.where(saved, lam, nan))  # fmt: skip


# ---- fixed step, fixed order -----------------------------------------------------------------


class _FixedCarry(eqx.Module):
    y: Array
    q: Array
    qd: Array
    F: Array  # (k, 2 n_i): f_n, f_{n-1}, ..., f_{n-k+1}
    G: Array  # (k, 2 n): the full (q̇, q̈) behind F, for a change of partition
    dep: Array
    ind: Array
    rcond_ref: Array
    num_repartitions: Array
    buf_q: Array
    buf_qd: Array
    result: RESULTS
    t_final: Array
    num_steps: Array


def _any_failure(codes):
    """The first failure among a batch of result codes, or `successful`."""
    bad = codes != RESULTS.successful
    first = jax.tree.map(lambda v: v[jnp.argmax(bad)], codes)
    return RESULTS.where(jnp.any(bad), first, RESULTS.successful)


def _store(buf_q, buf_qd, hit, q, qd):
    return (jnp.where(hit[:, None], q[None], buf_q), jnp.where(hit[:, None], qd[None], buf_qd))


def _repartition(model, tl, c, t, t1, q, qd, G, Cq):
    """After an accepted step to t (complete state q, q̇; full history G, newest first; C_q
    at q): the partition policy (`AbstractPartitionPolicy.update`). Where the partition
    changes, y and the history F become slices of the complete state and of G (the Adams
    formulas are linear in f, so a coordinate's history is its slice of the full one); for
    `Fixed` a degraded block stops the run. Returns the carry's (y, F, dep, ind, rcond_ref,
    num_repartitions, result)."""
    n = q.shape[0]
    dep, ind, ref, changed, degraded = tl.repartition.update(Cq, c.dep, c.ind, c.rcond_ref)
    changed = changed & (t < t1)
    y = jnp.concatenate([q[c.ind], qd[c.ind]])
    y = jnp.where(changed, jnp.concatenate([q[ind], qd[ind]]), y)
    F = jnp.where(changed, G[:, jnp.concatenate([ind, n + ind])], c.F)
    result = RESULTS.where(degraded, RESULTS.singular_partition, c.result)
    return y, F, dep, ind, ref, c.num_repartitions + changed, result


@eqx.filter_jit
def _solve_fixed(model, tl, state0, h, n_steps: int, k: int, ts, save_index):
    model = model.precompute()  # outside the time loop (`Model.precompute`)
    dep, ind = state0.dep, state0.ind
    dtype = state0.q.dtype
    t0 = state0.t
    q0, qd0 = state0.q, state0.qd
    n = q0.shape[0]
    t1 = t0 + n_steps * h
    y0 = jnp.concatenate([q0[ind], qd0[ind]])
    f0 = jnp.concatenate([qd0[ind], state0.qdd[ind]])
    g0 = jnp.concatenate([qd0, state0.qdd])
    S = ts.shape[0]
    nan = jnp.full((S, n), jnp.nan, dtype)
    buf_q, buf_qd = _store(nan, nan, save_index == 0, q0, qd0)
    i32 = lambda x: jnp.array(x, jnp.int32)  # noqa: E731
    fixed = partition.is_fixed(model)

    if k > 1:  # start-up block: Picard iteration on the collocation formulas
        nodes = jnp.arange(k, dtype=dtype)
        W = jnp.stack([_weights(nodes, k, float(j)) for j in range(1, k)])  # (k-1, k)
        tj = t0 + h * jnp.arange(1, k, dtype=dtype)

        def sweep(c, _):
            Fs, Q, QD, _, _, _ = c
            Y = y0 + h * (W @ Fs)
            full = lambda t, y, q, qd: _evaluate_full(model, tl, t, y, q, qd, dep, ind)  # noqa: E731
            f, Q, QD, QDD, _, _, codes = jax.vmap(full)(tj, Y, Q, QD)
            code = _any_failure(codes)
            return (jnp.concatenate([f0[None], f]), Q, QD, QDD, Y, code), None

        Q = jnp.broadcast_to(q0, (k - 1, n))
        QD = jnp.broadcast_to(qd0, (k - 1, n))
        c0 = (jnp.broadcast_to(f0, (k, f0.shape[0])), Q, QD, jnp.zeros((k - 1, n), dtype),
              jnp.zeros((k - 1, y0.shape[0]), dtype), RESULTS.successful)  # fmt: skip
        (Fs, Q, QD, QDD, Y, result), _ = lax.scan(sweep, c0, None, length=k)
        for j in range(1, k):
            buf_q, buf_qd = _store(buf_q, buf_qd, save_index == j, Q[j - 1], QD[j - 1])
        ok = result == RESULTS.successful
        G = jnp.concatenate([g0[None], jnp.concatenate([QD, QDD], axis=1)])[::-1]
        carry = _FixedCarry(Y[-1], Q[-1], QD[-1], Fs[::-1], G, dep, ind, state0.rcond_ref,
                            i32(0), buf_q, buf_qd, result, jnp.where(ok, t0 + (k - 1) * h, t0),
                            jnp.where(ok, k - 1, 0).astype(jnp.int32))  # fmt: skip
    else:
        carry = _FixedCarry(y0, q0, qd0, f0[None], g0[None], dep, ind, state0.rcond_ref,
                            i32(0), buf_q, buf_qd, RESULTS.successful, t0, i32(0))  # fmt: skip

    zero = jnp.zeros((), dtype)
    wP = _weights(-jnp.arange(k, dtype=dtype), k, 1.0 + zero)  # nodes 0, −1, …, −(k−1)
    wC = _weights(1.0 - jnp.arange(k, dtype=dtype), k, 1.0 + zero)  # 1, 0, …, −(k−2)

    def step(c: _FixedCarry, i):
        t_new = t0 + (i + 1) * h
        yP = c.y + h * (wP @ c.F)
        fP, qP, qdP, code1 = _evaluate(model, tl, t_new, yP, c.q, c.qd, c.dep, c.ind)
        yC = c.y + h * (wC @ jnp.concatenate([fP[None], c.F[:-1]]))
        fC, qC, qdC, qddC, _, CqC, code2 = _evaluate_full(model, tl, t_new, yC, qP, qdP,
                                                          c.dep, c.ind)  # fmt: skip
        good = (c.result == RESULTS.successful) & (_first_failure(code1, code2)
                                                   == RESULTS.successful)  # fmt: skip
        result = RESULTS.where(c.result == RESULTS.successful, _first_failure(code1, code2),
                               c.result)  # fmt: skip
        keep = lambda a, b: jnp.where(good, a, b)  # noqa: E731
        buf_q, buf_qd = _store(c.buf_q, c.buf_qd, good & (save_index == i + 1), qC, qdC)
        new = _FixedCarry(yC, qC, qdC, jnp.concatenate([fC[None], c.F[:-1]]),
                          jnp.concatenate([jnp.concatenate([qdC, qddC])[None], c.G[:-1]]),
                          c.dep, c.ind, c.rcond_ref, c.num_repartitions, buf_q, buf_qd,
                          result, t_new, c.num_steps + 1)  # fmt: skip
        if not fixed:
            y, F, dep, ind, ref, n_rep, result = _repartition(model, tl, new, t_new, t1, qC,
                                                              qdC, new.G, CqC)  # fmt: skip
            new = eqx.tree_at(lambda c: (c.y, c.F, c.dep, c.ind, c.rcond_ref,
                                         c.num_repartitions, c.result),
                              new, (y, F, dep, ind, ref, n_rep, result))  # fmt: skip
        out = jax.tree.map(keep, new, c)
        return eqx.tree_at(lambda c: (c.buf_q, c.buf_qd, c.result), out,
                           (buf_q, buf_qd, RESULTS.where(good, new.result, result))), None

    carry, _ = lax.scan(step, carry, jnp.arange(k - 1, n_steps))
    q, qd, qdd, lam = _finish(model, tl, ts, carry.buf_q, carry.buf_qd, dep, ind)
    # A completed run's evaluations: the start-up block's k(k − 1), then two per step (PECE).
    stats = dict(num_steps=carry.num_steps, num_rejected_steps=i32(0),
                 num_force_evaluations=i32(1 + k * (k - 1) + 2 * (n_steps - (k - 1))),
                 num_repartitions=carry.num_repartitions, order=i32(k))  # fmt: skip
    return Solution(ts=ts, q=q, qd=qd, qdd=qdd, lam=lam, result=carry.result,
                    t_final=carry.t_final, stats=stats)


# ---- variable step, variable order ------------------------------------------------------------


class _Attempt(eqx.Module):
    t0: Array  # the step from t0 to t1 = t0 + h, at order k, from y0
    t1: Array
    h: Array
    k: Array
    y0: Array
    yk: Array  # the order-k corrector
    Fc: Array  # (K + 1, 2 n_i): f^P and the history: the nodes `sC` of the interpolant
    sC: Array
    q: Array  # the Newton guess: the predictor's (stage 1), the accepted state's (stage 2)
    qd: Array
    dep: Array  # the partition the step was taken in
    ind: Array
    k_acc: Array  # order, step and start-phase flag after acceptance
    h_acc: Array
    start: Array
    k_rej: Array  # order and step after a rejection
    h_rej: Array


class _Carry(eqx.Module):
    t: Array
    h: Array
    k: Array
    y: Array
    q: Array
    qd: Array
    F: Array  # (K, 2 n_i): f at the K most recent accepted times, newest first
    T: Array  # (K,): those times
    n_hist: Array  # how many of them are valid
    phase1: Array
    n_const: Array  # steps taken with the current h
    fails: Array  # consecutive rejections
    num_steps: Array
    num_rejected: Array
    nfe: Array
    result: RESULTS
    dep: Array  # the current partition
    ind: Array
    rcond_ref: Array
    num_repartitions: Array
    G: Array  # (K, 2n): the full (q̇, q̈) behind F, for a change of partition
    # The one evaluation of a loop iteration serves `stage`: 0 the predictor of a new
    # attempt, 1 its corrector, 2 the completion of a save time the last step passed.
    stage: Array
    a: _Attempt  # the attempt in progress (stage 1) or the step just taken (stage 2)
    save_i: Array  # the next save slot
    buf_q: Array  # (S, n) each: the complete state at the saved times
    buf_qd: Array
    buf_qdd: Array
    buf_lam: Array


def _rms(x):
    return jnp.sqrt(jnp.mean(x**2)) if x.shape[0] else jnp.zeros((), x.dtype)


def _start_step(y, f, rtol, atol):
    """A first order-1 step of about 1% of the scale of y over that of y'."""
    wt = atol + rtol * jnp.abs(y)
    d0, d1 = _rms(y / wt), _rms(f / wt)
    return jnp.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / jnp.maximum(d1, 1e-300))


@eqx.filter_jit
def _solve_adaptive(model, tl, state0, t1, h0, rtol, atol, K: int, max_steps: int, ts):
    model = model.precompute()  # outside the time loop (`Model.precompute`)
    # One `_evaluate_full` per loop iteration (predictor, corrector or the completion of a
    # save time, by `stage`): XLA compiles each call site of the model's functions apart, so
    # one site instead of three (predictor, corrector, and the completions at the saved
    # times) cuts the compile time by about half.
    dep0, ind0 = state0.dep, state0.ind
    dtype = state0.q.dtype
    ni = ind0.shape[0]
    t0, q0, qd0 = state0.t, state0.q, state0.qd
    y0 = jnp.concatenate([q0[ind0], qd0[ind0]])
    f0 = jnp.concatenate([qd0[ind0], state0.qdd[ind0]])
    n = q0.shape[0]
    eps = jnp.finfo(dtype).eps
    i32 = lambda x: jnp.array(x, jnp.int32)  # noqa: E731
    ok = RESULTS.successful

    if h0 is None:
        h0 = _start_step(y0, f0, rtol, atol)
    h0 = jnp.minimum(jnp.asarray(h0, dtype), t1 - t0)

    S = ts.shape[0]
    at_t0 = (ts <= t0)[:, None]  # the initial state is complete: saved as it is
    buf = [jnp.where(at_t0, x[None], jnp.nan) for x in (q0, qd0, state0.qdd, state0.lam)]
    zero = jnp.zeros((), dtype)
    a0 = _Attempt(
        t0=t0, t1=t0, h=zero, k=i32(1), y0=y0, yk=y0, Fc=jnp.zeros((K + 1, 2 * ni), dtype),
        sC=jnp.zeros((K + 1,), dtype), q=q0, qd=qd0, dep=dep0, ind=ind0, k_acc=i32(1),
        h_acc=zero, start=jnp.array(False), k_rej=i32(1), h_rej=zero,
    )  # fmt: skip
    c0 = _Carry(
        t=t0, h=h0, k=i32(1), y=y0, q=q0, qd=qd0,
        F=jnp.zeros((K, y0.shape[0]), dtype).at[0].set(f0), T=jnp.full((K,), t0, dtype),
        n_hist=i32(1), phase1=jnp.array(True), n_const=i32(0), fails=i32(0), num_steps=i32(0),
        num_rejected=i32(0), nfe=i32(1), result=ok, dep=dep0, ind=ind0,
        rcond_ref=state0.rcond_ref, num_repartitions=i32(0),
        G=jnp.zeros((K, 2 * n), dtype).at[0].set(jnp.concatenate([qd0, state0.qdd])),
        stage=i32(0), a=a0, save_i=jnp.sum(at_t0).astype(jnp.int32), buf_q=buf[0],
        buf_qd=buf[1], buf_qdd=buf[2], buf_lam=buf[3],
    )  # fmt: skip

    def cond(c: _Carry):
        attempt = (c.t < t1) & (c.num_steps + c.num_rejected < max_steps)
        return (c.result == ok) & ((c.stage != 0) | attempt)

    def reject(c: _Carry, code):
        """The attempt failed (error test or a failed evaluation, `code`)."""
        a = c.a
        underflow = a.h_rej < 16 * eps * jnp.maximum(jnp.abs(c.t), jnp.abs(t1))
        fail_code = RESULTS.where(code == ok, RESULTS.nonfinite, code)
        return eqx.tree_at(
            lambda c: (c.h, c.k, c.phase1, c.n_const, c.fails, c.num_rejected, c.result,
                       c.stage),
            c, (a.h_rej, a.k_rej, jnp.array(False), i32(0), c.fails + 1, c.num_rejected + 1,
                RESULTS.where(underflow, fail_code, c.result), i32(0)),
        )  # fmt: skip

    def predicted(c: _Carry, ev):
        """Stage 0: the error test on the correctors built on f^P; then the corrector's
        evaluation (stage 1) or a rejection."""
        fP, qP, qdP, _, _, _, code1 = ev
        k, h, sP = c.a.k, c.a.h, (c.T - c.t) / c.a.h
        sC = jnp.concatenate([jnp.ones((1,), dtype), sP])
        Fc = jnp.concatenate([fP[None], c.F])
        orders = jnp.clip(k + jnp.arange(-1, 3), 1, K + 1)  # k−1, k, k+1, k+2
        yC = c.y + h * (jax.vmap(lambda m: _weights(sC, m, 1.0))(orders) @ Fc)
        y_k = yC[1]
        scale = atol + rtol * jnp.maximum(jnp.abs(c.y), jnp.abs(y_k))
        E = jax.vmap(lambda d: _rms(d / scale))(yC[1:] - yC[:-1])  # E_{k−1}, E_k, E_{k+1}
        inf = jnp.array(jnp.inf, dtype)
        ok1 = (code1 == ok) & jnp.all(jnp.isfinite(E[1]))
        E_km1 = jnp.where(ok1 & (k > 1), E[0], inf)
        E_k = jnp.where(ok1, E[1], inf)
        has_kp1 = ok1 & (k + 1 <= c.n_hist) & (k < K)
        E_kp1 = jnp.where(has_kp1, E[2], inf)
        # order and step after acceptance
        lower = (k > 1) & (E_km1 <= E_k)
        start = c.phase1 & ~lower & (k < K)
        up = ~lower & ~start & has_kp1 & (E_kp1 < E_k) & (c.n_const >= k + 1)
        k_acc = k - lower.astype(k.dtype) + (start | up).astype(k.dtype)
        E_new = jnp.where(lower, E_km1, jnp.where(up, E_kp1, E_k))
        p = (k_acc + 1).astype(dtype)
        shrink = jnp.maximum(0.5, jnp.minimum(0.9, (0.5 / E_new) ** (1 / p)))
        h_acc = jnp.where(start | (2**p * E_new <= 0.5), 2 * h,
                          jnp.where(E_new <= 0.5, h, h * shrink))  # fmt: skip
        # after a rejection
        fails = c.fails + 1
        k_rej = jnp.where(fails >= 3, 1, jnp.where(lower, k - 1, k))
        h_rej = h * jnp.where(fails >= 3, 0.25, 0.5)
        a = eqx.tree_at(
            lambda a: (a.yk, a.Fc, a.sC, a.q, a.qd, a.k_acc, a.h_acc, a.start, a.k_rej,
                       a.h_rej),
            c.a, (y_k, Fc, sC, qP, qdP, k_acc.astype(k.dtype), h_acc, start,
                  k_rej.astype(k.dtype), h_rej),
        )  # fmt: skip
        c = eqx.tree_at(lambda c: (c.a, c.nfe), c, (a, c.nfe + 1))
        try_accept = E_k <= 1
        return lax.cond(try_accept, lambda c: eqx.tree_at(lambda c: c.stage, c, i32(1)),
                        lambda c: reject(c, code1), c)  # fmt: skip

    def corrected(c: _Carry, ev):
        """Stage 1: the corrector's evaluation; accept the step (then complete the save
        times it passed, stage 2) or reject it."""
        fC, qC, qdC, qddC, _, CqC, code2 = ev
        c = eqx.tree_at(lambda c: c.nfe, c, c.nfe + 1)
        a = c.a

        def accept(c: _Carry):
            h_next = a.h_acc
            c = eqx.tree_at(
                lambda c: (c.t, c.h, c.k, c.y, c.q, c.qd, c.F, c.T, c.n_hist, c.phase1,
                           c.n_const, c.fails, c.num_steps, c.a.q, c.a.qd),
                c, (a.t1, h_next, a.k_acc, a.yk, qC, qdC,
                    jnp.concatenate([fC[None], c.F[:-1]]),
                    jnp.concatenate([a.t1[None], c.T[:-1]]), jnp.minimum(c.n_hist + 1, K),
                    c.phase1 & a.start, jnp.where(h_next == a.h, c.n_const + 1, 0), i32(0),
                    c.num_steps + 1, qC, qdC),
            )  # fmt: skip
            pending = (c.save_i < S) & (ts[jnp.minimum(c.save_i, S - 1)] <= a.t1)
            c = eqx.tree_at(lambda c: c.stage, c, jnp.where(pending, 2, 0).astype(jnp.int32))
            if partition.is_fixed(model):
                return c
            G = jnp.concatenate([jnp.concatenate([qdC, qddC])[None], c.G[:-1]])
            c = eqx.tree_at(lambda c: c.G, c, G)
            out = _repartition(model, tl, c, a.t1, t1, qC, qdC, G, CqC)
            return eqx.tree_at(lambda c: (c.y, c.F, c.dep, c.ind, c.rcond_ref,
                                          c.num_repartitions, c.result), c, out)  # fmt: skip

        return lax.cond(code2 == ok, accept, lambda c: reject(c, code2), c)

    def completed(c: _Carry, ev):
        """Stage 2: the complete state at save slot `save_i`; more slots, or a new attempt."""
        _, q, qd, qdd, lam, _, _ = ev
        i = c.save_i
        c = eqx.tree_at(
            lambda c: (c.buf_q, c.buf_qd, c.buf_qdd, c.buf_lam, c.save_i),
            c, (c.buf_q.at[i].set(q), c.buf_qd.at[i].set(qd), c.buf_qdd.at[i].set(qdd),
                c.buf_lam.at[i].set(lam), i + 1),
        )  # fmt: skip
        pending = (i + 1 < S) & (ts[jnp.minimum(i + 1, S - 1)] <= c.a.t1)
        return eqx.tree_at(lambda c: c.stage, c, jnp.where(pending, 2, 0).astype(jnp.int32))

    def body(c: _Carry):
        # stage 0: set up the attempt (step, predictor)
        last = c.h >= t1 - c.t
        h = jnp.where(last, t1 - c.t, c.h)
        t_new = jnp.where(last, t1, c.t + h)
        yP = c.y + h * (_weights((c.T - c.t) / h, c.k, 1.0) @ c.F)
        new = eqx.tree_at(lambda a: (a.t0, a.t1, a.h, a.k, a.y0, a.dep, a.ind),
                          c.a, (c.t, t_new, h, c.k, c.y, c.dep, c.ind))  # fmt: skip
        a = jax.tree.map(lambda x, y: jnp.where(c.stage == 0, x, y), new, c.a)
        c = eqx.tree_at(lambda c: c.a, c, a)
        # stage 2: the save time and the step's interpolant there (its order-k polynomial
        # in f, integrated; the corrector itself at the step's end)
        t_s = ts[jnp.minimum(c.save_i, S - 1)]
        theta = (t_s - a.t0) / jnp.where(a.h > 0, a.h, 1.0)
        y_s = jnp.where(t_s >= a.t1, a.yk, a.y0 + a.h * (_weights(a.sC, a.k, theta) @ a.Fc))

        # the one evaluation
        def pick(x0, x1, x2):
            return jnp.where(c.stage == 0, x0, jnp.where(c.stage == 1, x1, x2))

        t_e = pick(t_new, a.t1, t_s)
        y_e = pick(yP, a.yk, y_s)
        q_e, qd_e = pick(c.q, a.q, a.q), pick(c.qd, a.qd, a.qd)
        dep_e, ind_e = pick(c.dep, c.dep, a.dep), pick(c.ind, c.ind, a.ind)
        ev = _evaluate_full(model, tl, t_e, y_e, q_e, qd_e, dep_e, ind_e)
        return lax.switch(c.stage, [predicted, corrected, completed], c, ev)

    c = lax.while_loop(cond, body, c0)
    result = RESULTS.where((c.t < t1) & (c.result == ok), RESULTS.max_steps_reached,
                           c.result)  # fmt: skip
    stats = dict(num_steps=c.num_steps, num_rejected_steps=c.num_rejected,
                 num_force_evaluations=c.nfe, num_repartitions=c.num_repartitions, order=c.k)
    return Solution(ts=ts, q=c.buf_q, qd=c.buf_qd, qdd=c.buf_qdd, lam=c.buf_lam,
                    result=result, t_final=c.t, stats=stats)


# ---- public entry point -----------------------------------------------------------------------


def _check_order(name, v):
    if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool)
            and 1 <= v <= _MAX_ORDER):  # fmt: skip
        raise ValueError(f"{name} must be an integer in 1..{_MAX_ORDER}; got {v!r}.")
    return int(v)


def _check_tolerance(name, v):
    if is_concrete(v):
        if np.ndim(v) != 0 or not np.isfinite(float(v)) or float(v) < 0:
            raise ValueError(f"{name} must be a finite scalar >= 0; got {v!r}.")


def run_adams(
    model,
    t0=0.0,
    t1=1.0,
    dt=None,
    *,
    ts=None,
    order: int = 4,
    rtol=None,
    atol=None,
    max_order: int = _MAX_ORDER,
    max_steps: int = 100_000,
    q0=None,
    qd0=None,
    throw: bool = True,
    tlismni: TLISMNI | None = None,
) -> Solution:
    """Integrate a multibody model with an explicit Adams predictor–corrector (PECE) on the
    independent coordinates (the module docstring gives the formulation).

    **Arguments:**

    - `model`: a [`Model`][].
    - `t0`, `t1`: the time interval.
    - `dt`: fixed-step mode (no `rtol`/`atol`): the step, a Python/NumPy scalar dividing
      t1 − t0 (the number of steps is static). Adaptive mode: the initial step (optional;
      default from the scales of y and y' at t0).
    - `ts`: times to save, non-decreasing in [t0, t1]; default `[t1]`. In fixed-step mode they
      must lie on the step grid t0 + j·dt.
    - `order`: the order k of the fixed-step mode, 1 ≤ k ≤ 12 (the adaptive mode ignores it).
    - `rtol`, `atol`: the adaptive mode's tolerances (both, not both zero; JAX arrays reuse
      one compilation across tolerances).
    - `max_order`: the adaptive mode's highest order, 1..12 (the fixed mode ignores it).
    - `max_steps`: cap on the step attempts (adaptive) or on the steps (fixed mode).
    - `q0`, `qd0`: initial coordinates and velocities (default: the model's), made
      consistent with the constraints as in `simulate`.
    - `throw`: raise [`SimulationError`][] when an evaluation fails (inner Newton loop or a
      non-finite value, `max_steps` reached before t1); with
      `False`, check `result` and `t_final`.
    - `tlismni`: the [`TLISMNI`][] whose `init` gives the consistent initial state and the
      partition at t0, whose `repartition` policy applies after each accepted step (the
      module docstring: **Re-partitioning**), and whose inner loop (`inner_tol`,
      `max_inner_iterations`) solves eq. 9; default `TLISMNI()`.

    **Returns:** a [`Solution`][]; `stats` counts the force evaluations (each one eq.-9
    Newton solve, eq. 10 and eq. 5; the initial one included, the completions at `ts` not)
    and holds `order`, the order in use at the end.
    """
    check_model_and_solver("simulate(model, Adams(), t0, t1, dt0)", model)
    tl = default_solver() if tlismni is None else tlismni
    if not isinstance(tl, TLISMNI):
        raise ValueError(f"tlismni must be a tlismni_jax.TLISMNI; got {type(tl).__name__}.")
    adaptive = rtol is not None or atol is not None
    if adaptive and (rtol is None or atol is None):
        raise ValueError("The adaptive mode needs both rtol and atol (e.g. rtol=1e-8, "
                         "atol=1e-8); for the fixed-step mode pass dt and neither.")  # fmt: skip
    if not adaptive and dt is None:
        raise ValueError("Pass dt (fixed-step, fixed-order mode) or rtol and atol (adaptive "
                         "mode).")  # fmt: skip
    order = _check_order("order", order)
    max_order = _check_order("max_order", max_order)
    if not (isinstance(max_steps, (int, np.integer)) and max_steps >= 1):
        raise ValueError(f"max_steps must be an integer >= 1; got {max_steps!r}.")
    ts = check_save_times(t0, t1, ts)
    model = check_values(model, q0, qd0)
    dtype = model.dtype

    if adaptive:
        _check_tolerance("rtol", rtol)
        _check_tolerance("atol", atol)
        if is_concrete(rtol, atol) and float(rtol) + float(atol) <= 0:
            raise ValueError("rtol and atol must not both be zero.")
        if dt is not None and is_concrete(dt) and not (np.ndim(dt) == 0 and float(dt) > 0):
            raise ValueError(f"dt (the initial step) must be a scalar > 0; got {dt!r}.")
        t1a = jnp.asarray(t1, dtype)
        # a concrete t0 as the Python float `simulate` and `make_consistent` pass: the
        # compiled initialization (4–10 s per model) is then theirs, not a second one
        t0i = float(t0) if is_concrete(t0) else jnp.asarray(t0, dtype)
        state0, result = initial_state(model, tl, t0i, q0, qd0)
        state0 = check_init_result(result, state0)
        h0 = None if dt is None else jnp.asarray(dt, dtype)
        sol = _solve_adaptive(model, tl, state0, t1a, h0, jnp.asarray(rtol, dtype),
                              jnp.asarray(atol, dtype), max_order, int(max_steps),
                              ts.astype(dtype))  # fmt: skip
    else:
        plan = fixed_plan(t0, t1, dt, ts, order, max_steps)
        state0, result = initial_state(model, tl, plan.t0, q0, qd0)  # as `simulate` passes it
        state0 = check_init_result(result, state0)
        sol = _solve_fixed(model, tl, state0, jnp.asarray(plan.h, dtype), plan.n_steps, order,
                           jnp.asarray(plan.ts, dtype), jnp.asarray(plan.idx, jnp.int32))

    return raise_if_failed(sol, sol.failed_step, sol.t_final) if throw else sol


class FixedPlan(eqx.Module):
    """The fixed-step mode's grid (`fixed_plan`): `n_steps` steps of `h` from `t0` at order
    `order`, saving at `ts` (on the grid: step indices `idx`). A Module, so that a compiled
    program taking it is keyed by its static fields (`_programs`)."""

    t0: float = eqx.field(static=True)
    h: float = eqx.field(static=True)
    n_steps: int = eqx.field(static=True)
    order: int = eqx.field(static=True)
    ts: np.ndarray
    idx: np.ndarray


class AdaptivePlan(eqx.Module):
    """The adaptive mode's settings: from `t0` to `t1`, first step `h0` (None: chosen),
    tolerances, highest order, the cap on attempts, the save times `ts`."""

    t0: float = eqx.field(static=True)
    t1: float = eqx.field(static=True)
    h0: float | None = eqx.field(static=True)
    rtol: object
    atol: object
    max_order: int = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    ts: np.ndarray


def fixed_plan(t0, t1, dt, ts, order: int, max_steps: int) -> FixedPlan:
    """The fixed-step mode's checks (`ValueError` naming the fix) and grid."""
    for name, v in (("t0", t0), ("t1", t1), ("dt", dt)):
        if not is_concrete(v) or np.ndim(v) != 0 or not math.isfinite(float(v)):
            raise ValueError(f"{name} must be a finite Python or NumPy scalar in the "
                             "fixed-step mode (the number of steps is static).")  # fmt: skip
    t0f, t1f, dtf = float(t0), float(t1), float(dt)
    if dtf <= 0:
        raise ValueError(f"dt must be > 0; got dt={dtf}.")
    n_steps = max(1, round((t1f - t0f) / dtf))
    if abs(n_steps * dtf - (t1f - t0f)) > 1e-9 * (t1f - t0f):
        raise ValueError(f"dt must divide t1 − t0 = {t1f - t0f} in the fixed-step mode; "
                         f"use dt = (t1 − t0)/N, e.g. {(t1f - t0f) / n_steps!r}.")  # fmt: skip
    if n_steps < order - 1:
        raise ValueError(f"order {order} needs at least {order - 1} steps (its start-up "
                         f"block); got {n_steps}. Reduce dt or the order.")  # fmt: skip
    if n_steps > max_steps:
        raise ValueError(f"{n_steps} steps exceed max_steps = {max_steps}; raise "
                         "max_steps or increase dt.")  # fmt: skip
    h = (t1f - t0f) / n_steps
    if not is_concrete(ts):
        raise ValueError("ts must be concrete in the fixed-step mode (saved by step "
                         "index).")  # fmt: skip
    a = np.asarray(ts, dtype=float)
    idx = np.rint((a - t0f) / h).astype(np.int64)
    if np.any(np.abs(t0f + idx * h - a) > 1e-9 * (t1f - t0f)):
        raise ValueError("In the fixed-step mode ts must lie on the step grid t0 + j·dt; "
                         "move them there, or use the adaptive mode (rtol, atol) for "
                         "arbitrary save times.")  # fmt: skip
    return FixedPlan(t0f, h, n_steps, _check_order("order", order), t0f + idx * h, idx)


def adaptive_plan(t0, t1, dt, ts, rtol, atol, max_order: int, max_steps: int) -> AdaptivePlan:
    """The adaptive mode's checks (`ValueError` naming the fix), for concrete t0, t1."""
    _check_tolerance("rtol", rtol)
    _check_tolerance("atol", atol)
    if is_concrete(rtol, atol) and float(rtol) + float(atol) <= 0:
        raise ValueError("rtol and atol must not both be zero.")
    if dt is not None and not (is_concrete(dt) and np.ndim(dt) == 0 and float(dt) > 0):
        raise ValueError(f"dt (the initial step) must be a scalar > 0; got {dt!r}.")
    if not (isinstance(max_steps, (int, np.integer)) and max_steps >= 1):
        raise ValueError(f"max_steps must be an integer >= 1; got {max_steps!r}.")
    ts = check_save_times(t0, t1, ts)
    return AdaptivePlan(float(t0), float(t1), None if dt is None else float(dt), rtol, atol,
                        _check_order("max_order", max_order), int(max_steps),
                        np.asarray(ts, float))  # fmt: skip


def traced_run(model, tl: TLISMNI, plan: FixedPlan | AdaptivePlan, q0=None, qd0=None):
    """One Adams run as a traced function of the model and initial state, for a member of a
    vmapped batch (`sweep`): the initialization traced (`tl.init`, not its compiled
    program) and its result code returned, no checks and no errors. The same arithmetic as
    `run_adams` with `plan`. Returns `(Solution, init result)`."""
    dtype = model.dtype
    state0, result = tl.init(model, plan.t0, q0, qd0)
    if isinstance(plan, FixedPlan):
        sol = _solve_fixed(model, tl, state0, jnp.asarray(plan.h, dtype), plan.n_steps,
                           plan.order, jnp.asarray(plan.ts, dtype),
                           jnp.asarray(plan.idx, jnp.int32))  # fmt: skip
    else:
        h0 = None if plan.h0 is None else jnp.asarray(plan.h0, dtype)
        sol = _solve_adaptive(model, tl, state0, jnp.asarray(plan.t1, dtype), h0,
                              jnp.asarray(plan.rtol, dtype), jnp.asarray(plan.atol, dtype),
                              plan.max_order, plan.max_steps,
                              jnp.asarray(plan.ts, dtype))  # fmt: skip
    return sol, result
