"""Error check and step-size selection for TLISMNI (section 5, item 4): `run_adaptive`, what
`simulate` runs for TLISMNI with a `PIDController`.

Local error estimate (Zienkiewicz and Xie, Earthquake Eng. Struct. Dyn. 20, 1991). Newmark's
position update is exact through the h² term; its local error is the h³ term,

    e = (β − 1/6) h³ q⃛ ≈ (β − 1/6) h² (q̈_{n+1} − q̈_n),

available from the two accelerations a step has anyway: no extra force evaluation.

`rtol` and `atol` bound the global error of the run, not the error of a step: a step of
length h is accepted when its local error is within the share h/(t1 − t0) of the tolerance,

    err = max_i |e_i| / ((atol + rtol·max(|q_n,i|, |q_{n+1},i|)) · h/(t1 − t0)) ≤ 1,

so the local errors of all steps add up to at most the tolerance (error per unit step). A
per-step test (err without the factor) lets the global error of this second-order method
grow as tol^(2/3), 100–1000× the tolerance at 1e-6…1e-8 on the seed's pendulum. As
err = O(h²), the next step is h·min(5, max(0.2, 0.9·err^(−1/2))) (at most h/2 after a
rejection). A step whose loops fail (the outer fixed point does not
contract at this h, the inner Newton loop does not converge, a non-finite value) is rejected
too and retried with h/4, and later steps are capped just below the failed size (the cap
relaxing by 2% per accepted step): that is how the controller finds the step size the
fixed-point outer loop needs on a stiff system. Everything runs in one `lax.while_loop`;
rejected steps are retried inside it. Steps are shortened to land exactly on the save times.

The global error is then O(tol): a second-order method pays for it with steps of
O(tol^(1/2)).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._integrator.state import State
from ._integrator.tlismni import TLISMNI, default_solver
from ._misc import is_concrete
from ._results import RESULTS
from ._simulate import (
    check_init_result,
    check_model_and_solver,
    check_real_scalar,
    check_values,
    initial_state,
    raise_if_failed,
)
from ._solution import Solution


def _error_norm(beta, h, old: State, new: State, rtol, atol, span):
    """The local error in units of the step's share h/span of the tolerance."""
    e = (beta - 1.0 / 6.0) * h**2 * (new.qdd - old.qdd)
    scale = atol + rtol * jnp.maximum(jnp.abs(old.q), jnp.abs(new.q))
    return jnp.max(jnp.abs(e) / scale) * span / h


@eqx.filter_jit
def _integrate_adaptive(model, solver, state0, ts, rtol, atol, dt0, dt_min, max_steps: int):
    dtype = state0.q.dtype
    model = model.precompute()  # outside the time loop (`Model.precompute`)
    state0 = solver.prepare(model, state0)
    beta = solver.integrator.beta
    S = ts.shape[0]
    span = ts[-1] - state0.t  # the saved times end at t1
    out0 = jax.tree.map(lambda x: jnp.zeros((S,) + x.shape, x.dtype),
                        (state0.q, state0.qd, state0.qdd, state0.lam))  # fmt: skip

    def save(out, i, s):
        return jax.tree.map(lambda o, x: o.at[i].set(x), out, (s.q, s.qd, s.qdd, s.lam))

    # Save times equal to t0 are filled from the initial state.
    i0 = jnp.sum(ts <= state0.t)
    out0 = jax.tree.map(lambda o, x: jnp.where((ts <= state0.t).reshape((-1,) + (1,) * x.ndim),
                                               x[None], o),
                        out0, (state0.q, state0.qd, state0.qdd, state0.lam))  # fmt: skip
    zero, inf = jnp.array(0), jnp.array(jnp.inf, dtype)
    init = dict(state=state0, h=jnp.asarray(dt0, dtype), i=i0, out=out0, acc=zero, rej=zero,
                fail=zero, outer=zero, inner=zero, rep=zero, hmin=inf, hmax=-inf,
                result=RESULTS.successful, cap=inf)

    def cond(c):
        running = (c["i"] < S) & (c["result"] == RESULTS.successful)
        return running & (c["acc"] + c["rej"] < max_steps)

    def body(c):
        state, h = c["state"], c["h"]
        t_save = ts[jnp.minimum(c["i"], S - 1)]
        gap = t_save - state.t
        lands = h >= gap * (1 - 1e-12)
        h_try = jnp.where(lands, gap, h)
        new, stats = solver.step(model, state, h_try)
        ok = stats.result == RESULTS.successful
        err = jnp.where(ok, _error_norm(beta, h_try, state, new, rtol, atol, span), inf)
        accept = ok & (err <= 1)
        factor = jnp.clip(0.9 * err ** (-1.0 / 2.0), 0.2, 5.0)
        factor = jnp.where(ok, jnp.where(accept, factor, jnp.minimum(factor, 0.5)), 0.25)
        # A failed attempt caps later steps just below its size; the cap relaxes by 2% per
        # accepted step, so the controller probes the loops' limit rarely, not every step.
        cap = jnp.where(ok, jnp.where(accept, 1.02 * c["cap"], c["cap"]), 0.8 * h_try)
        h_next = h_try * factor
        h_next = jnp.where(accept & lands, jnp.maximum(h_next, h), h_next)  # clipped, not small
        h_next = jnp.minimum(h_next, cap)
        state = jax.tree.map(lambda a, b: jnp.where(accept, a, b), new, state)
        saved = accept & lands
        out = jax.tree.map(lambda a, b: jnp.where(saved, a, b), save(c["out"], c["i"], new),
                           c["out"])  # fmt: skip
        result = RESULTS.where(h_next < dt_min, RESULTS.step_size_too_small, c["result"])
        return dict(state=state, h=h_next, i=c["i"] + saved.astype(int), out=out,
                    acc=c["acc"] + accept, rej=c["rej"] + (~accept), fail=c["fail"] + (~ok),
                    outer=c["outer"] + stats.outer_iterations,
                    inner=c["inner"] + stats.inner_iterations,
                    rep=c["rep"] + (accept & stats.repartitioned),
                    hmin=jnp.where(accept, jnp.minimum(c["hmin"], h_try), c["hmin"]),
                    hmax=jnp.where(accept, jnp.maximum(c["hmax"], h_try), c["hmax"]),
                    result=result, cap=cap)  # fmt: skip

    c = lax.while_loop(cond, body, init)
    result = RESULTS.where((c["i"] < S) & (c["result"] == RESULTS.successful),
                           RESULTS.max_steps_reached, c["result"])  # fmt: skip
    q, qd, qdd, lam = c["out"]
    # Outer iterations are summed over all attempts; each is one evaluation of eq. 5.
    stats = dict(num_steps=c["acc"], num_rejected_steps=c["rej"],
                 num_outer_iterations=c["outer"], num_inner_iterations=c["inner"],
                 num_force_evaluations=c["outer"], num_repartitions=c["rep"],
                 num_failed_attempts=c["fail"], step_size_min=c["hmin"],
                 step_size_max=c["hmax"])  # fmt: skip
    return Solution(ts=ts, q=q, qd=qd, qdd=qdd, lam=lam, result=result,
                    t_final=c["state"].t, stats=stats, final_state=c["state"])


def run_adaptive(
    model,
    solver: TLISMNI | None = None,
    t0=0.0,
    t1=1.0,
    *,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    ts=None,
    dt0=None,
    dt_min=None,
    max_steps: int = 100_000,
    q0=None,
    qd0=None,
    throw: bool = True,
) -> Solution:
    """Integrate with TLISMNI steps whose size a local error estimate controls (the module
    docstring gives the estimator and the controller).

    **Arguments:**

    - `model`, `solver` (default `TLISMNI()`), `t0`, `t1`: as in [`simulate`][]. The solver's
      own `rtol`/`atol` are the loops' tolerances; keep them well below the ones here.
    - `rtol`, `atol`: the tolerance on the coordinates' global error (mixed absolute/relative;
      the module docstring: error per unit step).
    - `ts`: times to save, increasing in (t0, t1], t1 included; default `[t1]`. A time equal
      to t0 saves the initial state.
    - `dt0`: the first step tried (default (t1 − t0)/100); `dt_min`: the run fails with
      `RESULTS.step_size_too_small` when the step would fall below it (default
      1e-12·(t1 − t0)).
    - `max_steps`: cap on attempted steps (accepted + rejected).
    - `q0`, `qd0`, `throw`: as in `simulate`.

    **Returns:** a [`Solution`][].
    """
    check_model_and_solver("simulate(model, TLISMNI(), t0, t1, dt0, stepsize_controller=...)",
                           model, solver)  # fmt: skip
    solver = default_solver() if solver is None else solver
    for name, v in (("t0", t0), ("t1", t1), ("rtol", rtol), ("atol", atol)):
        check_real_scalar(name, v)
        if not is_concrete(v) or np.ndim(v) != 0 or not np.isfinite(float(v)):
            raise ValueError(f"{name} must be a finite Python or NumPy scalar; got {v!r}.")
    t0, t1 = float(t0), float(t1)
    if t1 <= t0:
        raise ValueError(f"t1 must be > t0; got t0={t0}, t1={t1}.")
    if rtol < 0 or atol < 0 or rtol + atol == 0:
        raise ValueError("PIDController needs rtol >= 0, atol >= 0, not both zero.")
    if abs(solver.integrator.beta - 1.0 / 6.0) < 1e-12:
        raise ValueError("The error estimate (β − 1/6)h²Δq̈ vanishes for β = 1/6 (the linear "
                         "acceleration method); use β = 1/4 (trapezoidal) or HHT.")
    for name, v in (("dt0", dt0), ("dt_min", dt_min)):
        if v is not None:
            check_real_scalar(name, v)
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) \
            or max_steps < 1:  # fmt: skip
        raise ValueError(f"max_steps must be an integer >= 1; got {max_steps!r}.")
    dt0 = (t1 - t0) / 100 if dt0 is None else float(dt0)
    dt_min = 1e-12 * (t1 - t0) if dt_min is None else float(dt_min)
    if not (dt0 > 0 and dt_min > 0):
        raise ValueError(f"dt0 and dt_min must be > 0; got dt0={dt0}, dt_min={dt_min}.")
    ts = np.array([t1]) if ts is None else np.asarray(ts, dtype=float)
    if ts.ndim != 1 or ts.size == 0 or not np.all(np.isfinite(ts)):
        raise ValueError("ts must be a non-empty 1-D array of finite times.")
    if np.any(np.diff(ts) <= 0) or ts[0] < t0 or ts[-1] != t1:
        raise ValueError(f"ts must increase strictly from within [t0, t1] = [{t0}, {t1}] and "
                         f"end at t1; got [{ts[0]}, ..., {ts[-1]}].")  # fmt: skip
    model = check_values(model, q0, qd0)
    state0, result = initial_state(model, solver, t0, q0, qd0)
    state0 = check_init_result(result, state0)
    # Tolerances and step bounds as arrays: a new value reuses the compiled loop.
    rtol, atol, dt0, dt_min = (jnp.asarray(v, model.dtype) for v in (rtol, atol, dt0, dt_min))
    sol = _integrate_adaptive(model, solver, state0, jnp.asarray(ts, model.dtype), rtol, atol,
                              dt0, dt_min, max_steps)  # fmt: skip
    return raise_if_failed(sol, sol.failed_step, sol.t_final) if throw else sol
