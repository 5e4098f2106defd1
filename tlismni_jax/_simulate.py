"""`simulate`: the driver, in the spirit of diffrax's `diffeqsolve`.

The time loop is a `lax.scan` (nested: chunks of `SaveAt.interval` steps) inside one
`eqx.filter_jit`; each step is `solver.step`, whose loops are `lax.while_loop`s. Failure of a
step freezes the state, is recorded with its step index and time, and at the top becomes one
clear error (`throw=True`) or is returned with the partial solution (`throw=False`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ._integrator.initial import check_init_result
from ._integrator.initial import init_compiled as initial_state
from ._integrator.newmark import AbstractNewmarkFamily
from ._integrator.outer.auto import strategy_name
from ._integrator.tlismni import TLISMNI, State, StepStats, default_solver
from ._misc import IdentityMemo, is_concrete
from ._model.model import Model
from ._programs import program
from ._results import RESULTS, succeeded
from ._saveat import SaveAt
from ._solution import Solution, per_step_stats
from ._thresholds import STEP_BUCKETS_PER_OCTAVE


class SimulationError(RuntimeError):
    """A step failed (its loops hit their caps or produced non-finite values).

    **Attributes:** `result` (the RESULTS item), `step` (index of the failed step), `t` (the
    time the failed step started from), `reason` (the message of `result`), `residual` (the
    failing loop's residual: the outer loop's last increment in units of its tolerance, or
    the inner loop's ‖C‖∞; None where the integrator does not report it).
    """

    def __init__(self, result, step, t, residual=None):
        self.result, self.step, self.t = result, step, t
        self.reason = RESULTS[result]
        self.residual = residual
        where = ""
        if residual is not None:
            if result == RESULTS.inner_max_iterations:
                where = f" [inner loop: ‖C‖∞ = {residual:.3g}]"
            elif result in (RESULTS.outer_max_iterations, RESULTS.outer_diverged):
                where = f" [outer loop: last increment {residual:.3g} × tolerance]"
        super().__init__(
            f"{self.reason}{where} (step {step}, from t = {t:.6g} s). Pass throw=False to get "
            "the partial solution."
        )


# ---- input checks ---------------------------------------------------------------------------


def check_real_scalar(name, v):
    """A real number (Python, NumPy, or an array of shape () and a real dtype): not a string
    (`float("1e-3")` would accept one silently), a bool or a complex number."""
    if not isinstance(v, (bool, np.bool_)):
        if isinstance(v, (int, float, np.integer, np.floating)):
            return
        dtype = getattr(v, "dtype", None)
        if dtype is not None and (jnp.issubdtype(dtype, jnp.integer)
                                  or jnp.issubdtype(dtype, jnp.floating)):  # fmt: skip
            return
    raise ValueError(f"{name} must be a real number (e.g. {name}=1e-3, not a string); got "
                     f"{v!r} of type {type(v).__name__}.")  # fmt: skip


def check_save_times(t0, t1, ts):
    """Save times `ts` in [t0, t1], non-decreasing (default `[t1]`), as NumPy while concrete
    (the jitted solves trace NumPy arrays too: no eager dispatch)."""
    if is_concrete(t0, t1):
        for name, v in (("t0", t0), ("t1", t1)):
            if np.ndim(v) != 0 or not np.isfinite(float(v)):
                raise ValueError(f"{name} must be a finite scalar; got {v!r}.")
        if float(t1) <= float(t0):
            raise ValueError(f"t1 must be > t0; got t0={float(t0)}, t1={float(t1)}.")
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


def check_model_and_solver(call, model, solver=None, *, scene=False):
    """The entry points' structural checks: `model` a `Model` (with `scene=True` also a
    function that builds one, as `sweep` takes) and `solver` a `TLISMNI` or None; swapped
    arguments are named as such. `call` is the entry point's signature, e.g.
    "simulate(model, solver, t0, t1, dt)", which every message quotes."""
    if isinstance(model, TLISMNI) or isinstance(solver, Model):
        raise ValueError(f"model and solver are swapped: call {call}, the "
                         f"{'scene' if scene else 'Model'} first, then the solver (e.g. "
                         "tj.TLISMNI()).")  # fmt: skip
    if not (isinstance(model, Model) or (scene and callable(model))):
        what = "a function that returns a Model (e.g. tj.scenes.rigid_pendulum) or " if scene \
            else ""  # fmt: skip
        raise ValueError(f"{call}: {'scene' if scene else 'model'} must be {what}a "
                         "tlismni_jax.Model (from ModelBuilder.build() or a scene such as "
                         f"tj.scenes.rigid_pendulum()); got {type(model).__name__}.")  # fmt: skip
    if solver is not None and not isinstance(solver, TLISMNI):
        hint = (f" Wrap the integrator: TLISMNI(integrator={type(solver).__name__}(...))."
                if isinstance(solver, AbstractNewmarkFamily) else "")  # fmt: skip
        raise ValueError(f"{call}: solver must be a tlismni_jax.TLISMNI, or None for the "
                         f"default; got {type(solver).__name__}.{hint}")  # fmt: skip


def time_grid(t0, t1, dt):
    for name, v in (("t0", t0), ("t1", t1), ("dt", dt)):
        check_real_scalar(name, v)
        if not is_concrete(v) or np.ndim(v) != 0:
            raise ValueError(
                f"{name} must be a Python or NumPy scalar (the number of steps is static). "
                "Under jax.jit pass it as a static argument, or use eqx.filter_jit."
            )
        if not math.isfinite(float(v)):
            raise ValueError(f"{name} must be finite; got {v}.")
    t0, t1, dt = float(t0), float(t1), float(dt)
    if dt <= 0:
        raise ValueError(f"dt must be > 0; got dt={dt}.")
    if t1 <= t0:
        raise ValueError(f"t1 must be > t0; got t0={t0}, t1={t1}.")
    n = max(1, math.ceil((t1 - t0) / dt - 1e-9))
    last = (t1 - t0) - (n - 1) * dt
    return t0, dt, n, last


def _leaf_names(tree):
    """(readable path, leaf) for the inexact array leaves, e.g. ('model.bodies.mass', ...)."""

    def name(path):
        out = ""
        for k in path:
            if isinstance(k, jax.tree_util.DictKey):
                out += f".{k.key}"
            elif isinstance(k, jax.tree_util.GetAttrKey):
                out += f".{k.name}"
            else:
                out += f"[{getattr(k, 'idx', k)}]"
        return out.lstrip(".")

    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [(name(p), x) for p, x in flat if eqx.is_inexact_array(x)]


#: Models whose concrete values passed `check_values` (a model is immutable, so one
#: simulated again is not checked again).
_PASSED = IdentityMemo(256)


def _check_structure(model, q0, qd0):
    if not isinstance(model, Model):  # every entry point passes its model through here
        raise ValueError("model must be a tlismni_jax.Model (from ModelBuilder.build() or a "
                         "scene such as tj.scenes.rigid_pendulum()), passed first: e.g. "
                         "simulate(model, solver, t0, t1, dt); got "
                         f"{type(model).__name__}.")  # fmt: skip
    n = model.n_coordinates
    for name, v in (("q0", q0), ("qd0", qd0)):
        if v is not None and jnp.shape(v) != (n,):
            raise ValueError(f"{name} must have shape ({n},); got {jnp.shape(v)}.")


def _value_checks(model, q0, qd0):
    """The value checks, `(finite, ranges)`: lists of `(ok(xp, a), message)` pairs, `ok`
    written for an array namespace `xp` (NumPy on concrete values: no eager JAX operation,
    as this runs before every public call; jnp under a trace) and `a` its `asarray`; each
    inexact leaf's finiteness (named), then the masses' and materials' physical ranges."""
    leaves = _leaf_names({"model": model, "q0": q0, "qd0": qd0})
    finite = [(lambda xp, a, x=x: xp.all(xp.isfinite(a(x))),
               f"{name} contains NaN or Inf; all parameters and the initial state must be "
               "finite.") for name, x in leaves]  # fmt: skip
    checks = []
    bodies = model.bodies
    if bodies is not None:
        def inertia_ok(xp, J):
            if J.ndim == 1:
                return xp.all(J > 0)
            sym = 0.5 * (J + xp.swapaxes(J, -1, -2))
            sym = xp.where(xp.isfinite(sym), sym, 0.0)  # (a non-finite leaf is named first)
            return xp.allclose(J, xp.swapaxes(J, -1, -2)) & xp.all(xp.linalg.eigvalsh(sym) > 0)

        checks += [
            (lambda xp, a: xp.all(a(bodies.mass) > 0), "Body masses must be positive."),
            (lambda xp, a: inertia_ok(xp, a(bodies.inertia)),
             "Body inertias must be symmetric positive definite."),
        ]  # fmt: skip
    for m in model.meshes:
        checks += [
            (lambda xp, a, m=m: xp.all((a(m.young) > 0) & (a(m.density) > 0) & (a(m.width) > 0)
                                       & (a(m.height) > 0)),
             f"Mesh {m.name!r}: E, density and the section sizes must be positive."),
            (lambda xp, a, m=m: xp.all((a(m.poisson) > -1) & (a(m.poisson) < 0.5)),
             f"Mesh {m.name!r}: Poisson's ratio must be in (-1, 0.5)."),
        ]  # fmt: skip
        if m.damping is not None:
            checks.append((lambda xp, a, m=m: xp.all(a(m.damping) >= 0),
                           f"Mesh {m.name!r}: damping must be >= 0."))  # fmt: skip
    return finite, checks


def check_values(model, q0=None, qd0=None):
    """Wrong shapes of q0/q̇0 (`ValueError`); NaN/Inf in parameters or the initial state,
    and non-physical masses or materials (`_value_checks`): `ValueError` naming the leaf
    when the values are concrete; `eqx.error_if` checks when traced."""
    _check_structure(model, q0, qd0)
    if q0 is None and qd0 is None and _PASSED.get(model):  # (concrete: a traced one is new)
        return model
    if is_concrete({"model": model, "q0": q0, "qd0": qd0}):
        finite, ranges = _value_checks(model, q0, qd0)
        for ok, message in finite + ranges:
            if not bool(ok(np, np.asarray)):
                raise ValueError(message)
        if q0 is None and qd0 is None:
            _PASSED.put(model, True)
        return model
    finite, ranges = _value_checks(model, q0, qd0)
    if finite:
        all_finite = jnp.all(jnp.stack([ok(jnp, jnp.asarray) for ok, _ in finite]))
        model = eqx.error_if(model, ~all_finite,
                             "NaN or Inf in the model parameters or initial state.")  # fmt: skip
    for ok, message in ranges:
        model = eqx.error_if(model, ~ok(jnp, jnp.asarray), message)
    return model


def value_check_code(model, q0=None, qd0=None) -> tuple[jax.Array, tuple[str, ...]]:
    """`check_values`'s value checks as data, for a compiled program without host
    callbacks (`eqx.error_if` is one; JAX's persistent cache never stores such a program):
    `(code, messages)`, `code` an int32 array, 0 when every check passes, else `i + 1` for
    the first failed check, whose text is `messages[i]` (a static tuple: a non-finite leaf,
    named, then the masses' and materials' checks). The caller turns a nonzero code into
    its error. Shapes of q0/q̇0 are checked as in `check_values` (a `ValueError`)."""
    _check_structure(model, q0, qd0)
    finite, ranges = _value_checks(model, q0, qd0)
    checks = finite + ranges
    if not checks:
        return jnp.zeros((), jnp.int32), ()
    failed = ~jnp.stack([ok(jnp, jnp.asarray) for ok, _ in checks])
    code = jnp.where(jnp.any(failed), jnp.argmax(failed) + 1, 0).astype(jnp.int32)
    return code, tuple(message for _, message in checks)


# ---- the compiled time loop -------------------------------------------------------------------


class _Carry(eqx.Module):
    state: State
    result: RESULTS
    failed_step: jax.Array
    residual: jax.Array
    i: jax.Array


def _step(model, solver, t0, dt, last_dt, n_steps, carry: _Carry):
    last = carry.i == n_steps - 1
    h = jnp.where(last, last_dt, dt)
    # The steps past n_steps pad the scan to its bucket's length (`step_bucket`): they run
    # as the steps after a failure do.
    ok = (carry.result == RESULTS.successful) & (carry.i < n_steps)

    # After a failure the steps still run, with h = 0 (their loops then converge at once),
    # and their results are discarded: the frozen state is kept and their statistics are
    # zero. A `lax.cond` skipping them would be cheaper for a failed run, but a conditional
    # around the step keeps XLA from hoisting the step's loop-invariant work (what it
    # computes from the model's parameters) out of the time loop, which would slow every
    # successful step. Under vmap (tlismni_jax.sweep) a cond would become a select that
    # runs the step anyway.
    new_state, stats = solver.step(model, carry.state, jnp.where(ok, h, jnp.zeros_like(h)))
    zero = jnp.zeros_like  # the statistics of a discarded step
    stats = StepStats(
        jnp.where(ok, stats.outer_iterations, zero(stats.outer_iterations)),
        jnp.where(ok, stats.inner_iterations, zero(stats.inner_iterations)),
        ok & stats.repartitioned,
        RESULTS.where(ok, stats.result, RESULTS.successful),
        jnp.where(ok, stats.outer_error, zero(stats.outer_error)),
        jnp.where(ok, stats.constraint_residual, zero(stats.constraint_residual)),
    )
    # Times from the grid t0 + (i+1) dt, not by accumulating dt (no drift in ts).
    t_grid = jnp.where(last, t0 + (n_steps - 1) * dt + last_dt, t0 + (carry.i + 1) * dt)
    new_state = eqx.tree_at(lambda s: s.t, new_state, t_grid)  # (kept only while ok)
    failed_now = ok & (stats.result != RESULTS.successful)
    keep = failed_now | ~ok  # the state before the first failure, exactly
    state = jax.tree.map(lambda a, b: jnp.where(keep, a, b), carry.state, new_state)
    result = RESULTS.where(failed_now, stats.result, carry.result)
    new = _Carry(
        state=state,
        result=result,
        failed_step=jnp.where(failed_now, carry.i, carry.failed_step),
        residual=jnp.where(failed_now, _failure_residual(stats), carry.residual),
        i=carry.i + 1,
    )
    return new, (stats.outer_iterations, stats.inner_iterations, stats.repartitioned)


def _failure_residual(stats):
    """The failing loop's residual: ‖C‖∞ for the inner loop, the outer increment (in units
    of the tolerance) otherwise."""
    inner = stats.result == RESULTS.inner_max_iterations
    return jnp.where(inner, stats.constraint_residual, stats.outer_error)


def snapshot(state: State):
    return (state.t, state.q, state.qd, state.qdd, state.lam)


def _scan(f, carry, length, segment):
    """`lax.scan` of `f` (no xs) `length` times. With `segment`, the scan runs in segments of
    `segment` iterations under `jax.checkpoint`: reverse mode stores the carry at segment
    boundaries only and recomputes the iterations inside a segment in the backward pass."""
    if segment is None or segment >= length:
        return lax.scan(f, carry, None, length=length)
    n_seg, rem = divmod(length, segment)
    seg = jax.checkpoint(lambda c: lax.scan(f, c, None, length=segment))
    carry, ys = lax.scan(lambda c, _: seg(c), carry, None, length=n_seg)
    ys = jax.tree.map(lambda y: y.reshape(-1, *y.shape[2:]), ys)
    if rem:
        carry, ys_rem = lax.scan(f, carry, None, length=rem)
        ys = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), ys, ys_rem)
    return carry, ys


def step_bucket(n: int) -> int:
    """The scan length that serves `n` steps (`_thresholds.STEP_BUCKETS_PER_OCTAVE`)."""
    if n <= 16:
        return n
    unit = 2 ** (n.bit_length() - 1) // STEP_BUCKETS_PER_OCTAVE
    return unit * -(-n // unit)


def integrate(model, solver, state0, dt, last_dt, n_steps: int, saveat: SaveAt,
              checkpoint: int | None = None):  # fmt: skip
    """`n_steps` steps from `state0` (the last of length `last_dt`), saving per `saveat`;
    with `checkpoint`, the time loop is checkpointed every `checkpoint` steps (`_scan`).

    The compiled program (`integrate_program`) has a scan of a bucketed length, with `dt`,
    `last_dt` and `n_steps` traced: runs whose step count falls in one bucket share it. Its
    padded rows and records are dropped here."""
    if saveat.ends_only or saveat.interval >= n_steps:
        k, n_chunks, rows = step_bucket(n_steps), 1, 1
    else:
        k = saveat.interval
        rows = -(-n_steps // k)
        n_chunks = step_bucket(rows)
    dtype = state0.q.dtype
    # The time arguments as NumPy: the program's call moves them to the device, where
    # `jnp.asarray` of a Python value would compile a program per dtype and shape.
    sol = integrate_program(model, solver, state0, np.asarray(dt, dtype),
                            np.asarray(last_dt, dtype), np.asarray(n_steps), k, n_chunks,
                            saveat.t0, checkpoint)  # fmt: skip
    rows += 1 if saveat.t0 else 0
    if rows == sol.ts.shape[0] and n_steps == sol.outer_iterations.shape[0]:
        return sol
    cut = _cut_host if is_concrete(sol) else (lambda x, m: x[:m])
    return eqx.tree_at(
        lambda s: (*_saved(s), s.outer_iterations, s.inner_iterations, s.repartitioned), sol,
        (*(cut(x, rows) for x in _saved(sol)),
         *(cut(x, n_steps) for x in (sol.outer_iterations, sol.inner_iterations,
                                     sol.repartitioned))),
    )  # fmt: skip


def _cut_host(x, m):
    """`x[:m]` of a concrete array, in NumPy on the CPU: an eager JAX slice compiles a
    program for each new length."""
    if all(d.platform == "cpu" for d in x.devices()):
        return jax.device_put(np.asarray(x)[:m])
    return x[:m]


@program
def integrate_program(model, solver, state0, dt, last_dt, n_steps, k: int, n_chunks: int,
                      save_t0: bool, checkpoint: int | None):  # fmt: skip
    """`n_chunks` chunks of `k` steps, a snapshot after each; the steps from `n_steps` on
    are padding (`_step`)."""
    nan = jnp.array(jnp.nan, state0.q.dtype)
    model = model.precompute()  # outside the time loop (`Model.precompute`)
    state0 = solver.prepare(model, state0, dt)
    carry = _Carry(state0, RESULTS.successful, jnp.array(-1), nan, jnp.array(0))
    step = lambda c, _: _step(model, solver, state0.t, dt, last_dt, n_steps, c)  # noqa: E731

    # Checkpoint segments: inside a save chunk when chunks are long, else whole chunks.
    inner = checkpoint if checkpoint is not None and checkpoint < k else None
    outer = None if checkpoint is None or inner is not None else max(1, checkpoint // k)

    def chunk(c, _):
        c, stats = _scan(step, c, k, inner)
        return c, (snapshot(c.state), stats)

    carry, (snaps, stats) = _scan(chunk, carry, n_chunks, outer)
    stats = jax.tree.map(lambda x: x.reshape(-1), stats)
    parts = [snaps]
    if save_t0:
        parts.insert(0, jax.tree.map(lambda x: x[None], snapshot(state0)))
    ts, q, qd, qdd, lam = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    return Solution(ts=ts, q=q, qd=qd, qdd=qdd, lam=lam, result=carry.result,
                    t_final=carry.state.t,
                    stats=per_step_stats(*stats, carry.failed_step, n_steps),
                    final_state=carry.state, outer_iterations=stats[0],
                    inner_iterations=stats[1], repartitioned=stats[2],
                    failure_residual=carry.residual)  # fmt: skip


@program
def prepared_state(model, solver, state):
    """`solver.prepare`, compiled (a chunked run prepares its state once, before the chunks),
    with the model as `integrate` sees it (`Model.precompute`)."""
    return solver.prepare(model.precompute(), state)


# ---- public entry point -----------------------------------------------------------------------


def run_fixed_step(
    model,
    solver: TLISMNI | None = None,
    t0=0.0,
    t1=1.0,
    dt=1e-3,
    *,
    saveat: SaveAt = SaveAt(),
    q0=None,
    qd0=None,
    throw: bool = True,
    progress: bool = False,
    checkpoint: int | None = None,
) -> Solution:
    """Integrate a multibody model from t0 to t1 with fixed steps dt (the last step is
    shortened to land on t1).

    **Arguments:**

    - `model`: a [`Model`][] (from [`ModelBuilder`][] or `tlismni_jax.scenes`).
    - `solver`: the integration method; default `TLISMNI()` (trapezoidal Newmark).
    - `t0`, `t1`, `dt`: Python/NumPy scalars (they fix the number of steps, a static size).
    - `saveat`: which steps to keep ([`SaveAt`][]).
    - `q0`, `qd0`: initial coordinates and velocities, overriding the model's; they are made
      consistent with the constraints at t0 first.
    - `throw`: raise [`SimulationError`][] if a step fails; with `False`, return the partial
      solution with `sol.result`, `sol.failed_step` and `sol.t_final` set.
    - `progress`: show a progress bar (tqdm). The run is then split into about 20 compiled
      chunks of equal length (one compilation, two with a shorter last chunk); the result is
      identical to an unsplit run. Needs concrete inputs (not under jit/vmap).
    - `checkpoint`: for reverse mode (`jax.grad`) over long runs: keep the state only every
      `checkpoint` steps and recompute the steps in between during the backward pass.
      Memory then grows as n_steps/checkpoint + checkpoint instead of n_steps (√n_steps
      is a good choice), for about one more forward pass of run time. It changes nothing
      in the forward result. `None` (default): store every step.

    **Returns:** a [`Solution`][].

    Works under `jax.jit` (pass t0, t1, dt statically), `jax.vmap` (over model parameters or
    initial states), and `jax.grad` / `jax.jacfwd` with respect to model parameters, `q0`
    and `qd0`. Derivatives are those of the discrete solution, by implicit differentiation
    of each converged step (`tlismni_jax._integrator.implicit`): the solver's iterations are
    not differentiated, so they cost one linear solve per step, not one per iteration.
    """
    check_model_and_solver("simulate(model, solver, t0, t1, dt)", model, solver)
    solver = default_solver() if solver is None else solver
    if not isinstance(saveat, SaveAt):
        raise ValueError(f"saveat must be a tlismni_jax.SaveAt; got {type(saveat).__name__}.")
    if checkpoint is not None and not (isinstance(checkpoint, int) and checkpoint >= 1):
        raise ValueError(f"checkpoint must be None or an integer >= 1; got {checkpoint!r}.")
    t0, dt, n_steps, last_dt = time_grid(t0, t1, dt)
    model = check_values(model, q0, qd0)
    state0, result = initial_state(model, solver, t0, q0, qd0)
    state0 = check_init_result(result, state0)
    solver, choice = type(solver).choose_outer(solver, model, dt, state0)  # (`init_compiled`)
    if progress and is_concrete(model, state0):
        sol = _integrate_with_progress(model, solver, state0, dt, last_dt, n_steps, saveat)
    else:
        sol = integrate(model, solver, state0, dt, last_dt, n_steps, saveat, checkpoint)
    sol = with_outer_stats(sol, choice)
    if throw:
        return raise_if_failed(sol)
    return sol


def with_outer_stats(sol, choice):
    """`sol` with the run's outer-loop choice in its stats: `outer_contraction` (the
    estimate ρ, NaN where none was made) and, for a run outside JAX transformations,
    `outer_strategy` (the strategy's name, `strategy_name`: a string, which no
    transformation could return)."""
    # In place: `sol` is this run's own, just returned by its program, and rebuilding the
    # Module would cost a tenth of a millisecond per call.
    if is_concrete(sol.stats):
        sol.stats["outer_strategy"] = strategy_name(choice.strategy)
    sol.stats["outer_contraction"] = choice.contraction
    return sol


def raise_if_failed(sol, step=None, t=None, residual=None):
    """`throw=True` for every integrator: a failed run raises one `SimulationError` (naming
    `step` and the time `t` it failed at; by default the solution's `failed_step`,
    `t_final` and `failure_residual`, read only on a failure) when the solution is
    concrete, or is marked by `eqx.error_if` under jit."""
    # (the fields read here, not the whole solution: flattening it costs tens of µs per call)
    if is_concrete(sol.result, sol.stats.get("num_steps"), sol.t_final, sol.failure_residual,
                   step, t, residual):
        if not succeeded(sol.result):
            if step is None:
                step, t, residual = sol.failed_step, sol.t_final, sol.failure_residual
            r = None if residual is None else float(residual)
            raise SimulationError(sol.result, int(step), float(t), r)
        return sol
    return sol.result.error_if(sol, sol.result != RESULTS.successful)


def _integrate_with_progress(model, solver, state0, dt, last_dt, n_steps, saveat, n_chunks=20):
    """The same time loop in chunks, with a progress bar between them."""
    from tqdm.auto import tqdm

    every = n_steps if saveat.ends_only else min(saveat.interval, n_steps)
    chunk = every * math.ceil(math.ceil(n_steps / n_chunks) / every)
    pieces, state, done = [], state0, 0
    with tqdm(total=n_steps, unit="step", desc="simulate") as bar:
        while done < n_steps:
            n = min(chunk, n_steps - done)
            final = done + n == n_steps
            at = SaveAt(t0=False, steps=n if saveat.ends_only else min(every, n))
            piece = integrate(model, solver, state, dt, last_dt if final else dt, n, at)
            if saveat.ends_only and not final:
                piece = keep_saved(piece, 0)  # t1_only: nothing saved mid-run
            pieces.append(piece)
            state, done = piece.final_state, done + n
            bar.update(n)
            if piece.result != RESULTS.successful:
                break
    sol = _concatenate(pieces)
    if saveat.t0:
        saved = tuple(jnp.concatenate([a[None], b]) for a, b in
                      zip(snapshot(state0), _saved(sol)))  # fmt: skip
        sol = eqx.tree_at(_saved, sol, saved)
    return sol


def _saved(sol):
    return (sol.ts, sol.q, sol.qd, sol.qdd, sol.lam)


def keep_saved(sol, k):
    return eqx.tree_at(_saved, sol, tuple(x[:k] for x in _saved(sol)))


def _concatenate(pieces):
    """One solution from consecutive chunks (a run stops at its first failed chunk)."""
    cat = lambda name: jnp.concatenate([getattr(p, name) for p in pieces])  # noqa: E731
    last = pieces[-1]
    done = sum(p.outer_iterations.shape[-1] for p in pieces[:-1])
    failed_step = jnp.where(last.succeeded, -1, done + last.failed_step)
    per_step = cat("outer_iterations"), cat("inner_iterations"), cat("repartitioned")
    return Solution(
        ts=cat("ts"), q=cat("q"), qd=cat("qd"), qdd=cat("qdd"), lam=cat("lam"),
        result=last.result, t_final=last.t_final,
        stats=per_step_stats(*per_step, failed_step), final_state=last.final_state,
        outer_iterations=per_step[0], inner_iterations=per_step[1],
        repartitioned=per_step[2], failure_residual=last.failure_residual,
    )  # fmt: skip
