"""`fit`: identify scene parameters from measured motion, with derivatives and an optimizer.

The loss is a relative least-squares misfit between measurements and the simulation's
prediction of them, Σ r² with the residual r = (prediction − y)/‖y‖. Its derivatives come
from differentiating `simulate` (implicit differentiation of every converged step, forward
or reverse mode). The optimizer is an optimistix least-squares solver (Levenberg–Marquardt,
Gauss–Newton: they use the residual's Jacobian), an optimistix minimiser, our L-BFGS (optax's
direction, a backtracking line search) or any optax optimizer. Parameters are optimized in
log space by default, θ = θ₀ exp(u): they stay positive, and every parameter has the same
scale whatever its units (E ~ 10⁷ N/m² beside a damping time ~ 10⁻³ s).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._integrator.outer.auto import FixedPointOrNewton, strategy_name
from ._integrator.tlismni import TLISMNI, default_solver
from ._results import RESULTS
from ._saveat import SaveAt
from ._simulate import run_fixed_step as simulate

_TRANSFORMS = ("log", "linear")


@dataclass(frozen=True)
class FitResult:
    """What `fit` found and what it cost.

    - `params`: the fitted parameters; `initial`: the starting guesses.
    - `loss`: the final misfit Σ(prediction − y)² / Σy²; `losses`: per iteration (the
      starting loss first); `history`: each parameter's value per iteration.
    - `iterations`: optimizer iterations (accepted steps); `evaluations`: simulations run
      with their derivatives, the starting point's and rejected trial points' included.
    - `converged`: the optimizer's stopping test passed before `max_iterations` (the
      parameters stopped moving); `False` with the reason in `message` otherwise (out of
      iterations, no decrease found, an optimistix solver's failure). `fit` returns
      either way, with the last accepted point: the caller decides what a partial result
      is worth (`tlismni fit` writes it and exits with status 1).
    - `compile_time`, `run_time`: seconds (run time excludes compilation).
    - `prediction`, `initial_prediction`: the observation predicted at `params` and at
      `initial`, shaped like the data.
    - `outer_strategy`: the outer loop every simulation of the fit ran (its name, as
      `Solution.stats["outer_strategy"]`; see `fit`'s `solver`).
    """

    params: dict
    initial: dict
    loss: float
    losses: np.ndarray
    history: dict
    iterations: int
    converged: bool
    message: str
    compile_time: float
    run_time: float
    prediction: np.ndarray = field(repr=False)
    initial_prediction: np.ndarray = field(repr=False)
    evaluations: int | None = None
    outer_strategy: str | None = None


def _sampling(ts, dt):
    """(t0, t1, every) of a uniform sample grid that lies on the step grid, or ValueError."""
    ts = np.asarray(ts, dtype=float)
    if ts.ndim != 1 or ts.size < 2 or not np.all(np.isfinite(ts)):
        raise ValueError("data times must be a 1-D array of at least 2 finite values.")
    spacing = np.diff(ts)
    if np.any(spacing <= 0) or not np.allclose(spacing, spacing[0], rtol=1e-9, atol=0):
        raise ValueError("data times must be increasing and uniformly spaced (resample the "
                         "measurements onto a uniform grid first).")  # fmt: skip
    ratio = spacing[0] / dt
    every = int(round(ratio))
    if every < 1 or abs(ratio - every) > 1e-6 * max(ratio, 1.0):
        raise ValueError(f"the data spacing {spacing[0]:g} s must be a whole multiple of dt "
                         f"= {dt:g} s; choose dt = spacing / k.")  # fmt: skip
    return float(ts[0]), float(ts[-1]), every


def fit(
    scene: Callable,
    params0: Mapping[str, float],
    data,
    observe: Callable,
    *,
    dt: float,
    fixed: Mapping | None = None,
    solver: TLISMNI | None = None,
    optimizer=None,
    transform: str | Mapping[str, str] = "log",
    max_iterations: int = 50,
    xtol: float = 1e-7,
    checkpoint: int | None = None,
    callback: Callable | None = None,
) -> FitResult:
    """Fit the parameters `params0` of `scene` to measurements.

    **Arguments:**

    - `scene`: builds the model, `scene(**fixed, **params) -> Model` — e.g.
      `tlismni_jax.scenes.flexible_pendulum`. Any keyword it takes as a float can be fitted.
    - `params0`: `{name: initial guess}` for the parameters to identify.
    - `data`: `(ts, y)`: measurement times (uniform, spacing a multiple of `dt`; the
      simulation runs from `ts[0]` to `ts[-1]`) and measurements, `y.shape[0] == len(ts)`.
    - `observe`: `observe(model, solution) -> prediction` shaped like `y`, e.g.
      `lambda m, sol: tlismni_jax.beam_position(m, sol, xi=1.0)` (the tip trajectory).
    - `dt`: the time step.
    - `fixed`: other keyword arguments of `scene`, held fixed.
    - `solver`: default `TLISMNI()`. Its default outer loop, [`FixedPointOrNewton`][], takes
      its structural rule here (Newton for a model with meshes, the fixed point for rigid
      bodies without force elements): the fit compiles one program for every parameter value
      it will try, and a contraction estimate at the starting guess would not hold where
      the fit goes (ρ grows in proportion to the stiffness it identifies: a fixed point
      chosen at E₀ with ρ₀ = 0.25 diverges from 4E₀, and the line search would back off from
      a stiffer truth as from a failed simulation).
      `FitResult.outer_strategy` names the strategy; pass `outer=tj.FixedPoint()` to
      choose it yourself.
    - `optimizer`: None (default): L-BFGS, optax's `scale_by_lbfgs` direction with a
      backtracking line search driven from Python (`_lbfgs`: one compiled program for the
      loss and its gradient). Or any optax `GradientTransformation`, updated once per
      iteration at the gradient; optimizers that take extra arguments (`optax.lbfgs()`'s
      line search) receive `value`, `grad` and `value_fn`, and compile the gradient again
      inside their own loop. Or an optimistix least-squares solver
      (`optimistix.LevenbergMarquardt(rtol, atol)`, `GaussNewton`: they use the residual's
      forward-mode Jacobian) or minimiser (`optimistix.BFGS`), stepped from Python.
    - `transform`: `"log"` (θ = θ₀ eˣ, positive parameters; default) or `"linear"`
      (θ = θ₀ + |θ₀| x, or θ₀ + x when θ₀ = 0) — one for all, or `{name: transform}`.
    - `max_iterations`, `xtol`: stop after `max_iterations`, or when no parameter moved by
      more than `xtol` (relative) in an iteration.
    - `checkpoint`: passed to `simulate` (memory of long runs in reverse mode).
    - `callback`: called as `callback(iteration, loss, params)` after each iteration.

    **Returns:** a [`FitResult`][]. A trial point where the simulation fails (e.g. a line
    search step to a stiffness the step size cannot carry) counts as infinite loss, so the
    line search backs off from it; a failure at the starting guess is a `ValueError`.
    """
    if not params0:
        raise ValueError("params0 must name at least one parameter to fit.")
    fixed = dict(fixed or {})
    names = list(params0)
    if clash := set(names) & set(fixed):
        raise ValueError(f"parameters {sorted(clash)} are both fitted and fixed.")
    transforms = {n: transform for n in names} if isinstance(transform, str) else dict(transform)
    for n in names:
        tr = transforms.setdefault(n, "log")
        if tr not in _TRANSFORMS:
            raise ValueError(f"transform for {n!r} must be one of {_TRANSFORMS}; got {tr!r}.")
        v = float(params0[n])
        if not math.isfinite(v) or (tr == "log" and v <= 0):
            raise ValueError(f"initial {n} = {v} must be finite, and positive for the 'log' "
                             "transform (use transform={name: 'linear'} otherwise).")  # fmt: skip
    if not (isinstance(max_iterations, int) and max_iterations >= 1):
        raise ValueError("max_iterations must be an integer >= 1.")
    ts, y = data
    y = jnp.asarray(y)
    if y.shape[0] != np.shape(ts)[0]:
        raise ValueError(f"data: {np.shape(ts)[0]} times but y has {y.shape[0]} rows.")
    t0, t1, every = _sampling(ts, float(dt))
    solver = default_solver() if solver is None else solver
    theta0 = {n: float(params0[n]) for n in names}
    scale = jnp.sum(y**2)
    if not float(scale) > 0:
        raise ValueError("the measurements y are all zero; the relative misfit is undefined.")

    def to_params(u):
        out = {}
        for n in names:
            if transforms[n] == "log":
                out[n] = theta0[n] * jnp.exp(u[n])
            else:
                out[n] = theta0[n] + (abs(theta0[n]) or 1.0) * u[n]
        return out

    ran = []  # the outer strategy, named while the simulation is traced

    def predict(u):
        model = scene(**fixed, **to_params(u))
        run = _outer_for_fit(solver, model)
        ran.append(strategy_name(run.outer))
        sol = simulate(model, run, t0, t1, dt, saveat=SaveAt(steps=every), throw=False,
                       checkpoint=checkpoint)  # fmt: skip
        pred = jnp.asarray(observe(model, sol))
        if pred.shape != y.shape:
            raise ValueError(f"observe returned shape {pred.shape}; the data y has shape "
                             f"{y.shape}.")  # fmt: skip
        return pred, sol.result == RESULTS.successful

    def loss_and_prediction(u):
        pred, ok = predict(u)
        misfit = jnp.sum((pred - y) ** 2) / scale
        return jnp.where(ok, misfit, jnp.inf), pred

    u = {n: jnp.zeros((), jnp.result_type(float)) for n in names}
    losses, history = [], {n: [theta0[n]] for n in names}

    def started(value):
        if not math.isfinite(value):
            raise ValueError(f"the simulation fails at the starting guess {theta0}: choose "
                             "another start, or a smaller dt.")  # fmt: skip
        losses.append(value)

    def record(it, u, value):
        params = {n: float(v) for n, v in to_params(u).items()}
        for n in names:
            history[n].append(params[n])
        losses.append(value)
        if callback is not None:
            callback(it, value, params)
        return params

    kind = _kind(optimizer)
    if kind in ("least_squares", "minimise"):
        norm = jnp.sqrt(scale)

        def fn(u, c):
            """optimistix's `fn(y, args) -> (out, aux)`: the residual c·r (least squares) or
            the loss c²·Σr² (minimise), c a weight `_optimistix` sets; aux = (Σr², the
            prediction). A failed simulation's residual is infinite, so a trust region or a
            line search rejects the point and shrinks."""
            pred, ok = predict(u)
            r = (pred - y) / norm
            loss = jnp.where(ok, jnp.sum(r**2), jnp.inf)
            out = jnp.where(ok, c * r, jnp.inf) if kind == "least_squares" else c**2 * loss
            return out, (loss, pred)

        (u, value, pred, initial_prediction, it, evaluations, converged, message,
         compile_time, run_time) = _optimistix(optimizer, fn, u, max_iterations, started,
                                               record)  # fmt: skip
    else:
        # The one compiled program of these paths: loss, prediction and gradient together.
        # The optimizer's logic runs outside it (see `_lbfgs`), so the reverse-mode
        # simulation is traced and compiled once, not once per call site of an in-graph
        # line search.
        value_and_grad = jax.jit(jax.value_and_grad(loss_and_prediction, has_aux=True))
        calls = []

        def evaluate(u):
            calls.append(None)
            (value, pred), grad = value_and_grad(u)
            grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
            return float(value), pred, grad

        start = time.perf_counter()
        value, initial_prediction, grad = evaluate(u)
        first = time.perf_counter()
        started(value)
        initial_prediction = np.asarray(initial_prediction)
        compile_time = _compile_part(value_and_grad, u, start, first)
        run_start = time.perf_counter()
        if kind == "lbfgs":
            u, value, pred, it, converged, message = _lbfgs(
                evaluate, u, value, initial_prediction, grad, max_iterations, xtol, record)
        else:
            u, value, pred, it, converged, message = _optax(
                optimizer, loss_and_prediction, evaluate, u, value, initial_prediction, grad,
                max_iterations, xtol, record)  # fmt: skip
        run_time = time.perf_counter() - run_start
        evaluations = len(calls)
    return FitResult(
        params={n: float(v) for n, v in to_params(u).items()}, initial=theta0, loss=value,
        losses=np.asarray(losses), history={n: np.asarray(v) for n, v in history.items()},
        iterations=it, converged=converged, message=message, compile_time=compile_time,
        run_time=run_time, prediction=np.asarray(pred),
        initial_prediction=np.asarray(initial_prediction), evaluations=evaluations,
        outer_strategy=ran[-1] if ran else None,
    )  # fmt: skip


def _outer_for_fit(solver, model):
    """`solver` with [`FixedPointOrNewton`][] resolved by its structural rule (what a traced
    `simulate` takes), so that the fit can name it."""
    if not isinstance(solver.outer, FixedPointOrNewton):
        return solver
    return dataclasses.replace(solver, outer=solver.outer.structural(model))


def _kind(optimizer):
    """Which driver runs `optimizer`: "lbfgs" (None), "least_squares" or "minimise" (an
    optimistix solver), "optax" (anything else: an optax GradientTransformation)."""
    if optimizer is None:
        return "lbfgs"
    import optimistix as optx

    if isinstance(optimizer, optx.AbstractLeastSquaresSolver):
        return "least_squares"
    if isinstance(optimizer, optx.AbstractMinimiser):
        return "minimise"
    if isinstance(optimizer, optx.AbstractIterativeSolver):
        raise ValueError(f"optimizer {type(optimizer).__name__} is an optimistix root finder or "
                         "fixed-point solver; fit needs a least-squares solver (e.g. "
                         "optimistix.LevenbergMarquardt) or a minimiser (optimistix.BFGS).")
    if not (hasattr(optimizer, "init") and hasattr(optimizer, "update")):
        raise ValueError(f"optimizer must be None, an optimistix least-squares solver or "
                         f"minimiser, or an optax GradientTransformation; got {optimizer!r}.")
    return "optax"


ARMIJO = 1e-4
"""Sufficient decrease of the backtracking line search: L(u + s d) ≤ L(u) + ARMIJO s ∇L·d."""
MAX_BACKTRACKS = 40


def _vdot(a, b):
    return float(sum(jnp.vdot(a[k], b[k]) for k in a))


def _max_abs(a):
    return max(float(jnp.max(jnp.abs(v))) for v in a.values())


def _lbfgs(evaluate, u, value, pred, grad, max_iterations, xtol, record):
    """L-BFGS: the direction from optax's `scale_by_lbfgs` (the two-loop recursion over the
    last 10 steps), the step from a backtracking line search (sufficient decrease, quadratic
    interpolation safeguarded to [0.1, 0.5] of the last trial, halving at a failed
    simulation). Without curvature pairs yet (the first iteration, or after a restart) the
    direction is the steepest descent scaled to a unit step in the largest component: in
    log-parameters a factor e, which the line search shortens as needed.

    Our own loop rather than `optax.lbfgs`: its zoom line search evaluates the loss and
    gradient at two call sites inside a compiled `while_loop` (and `value_and_grad_from_state`
    at a third), and each call site compiles the whole reverse-mode simulation anew — three
    copies, ~3× the compile time of the single program `evaluate` runs here. Each trial
    point is one call of that program; the curvature pairs come only from accepted steps."""
    import optax

    lbfgs = optax.scale_by_lbfgs()
    precondition = jax.jit(lbfgs.update)
    state, fresh = lbfgs.init(u), True

    def direction(u, grad, state, fresh):
        """−H∇L (H from the curvature pairs in `state`), its slope ∇L·d, the new state."""
        p, new_state = precondition(grad, state, u)
        if fresh:
            p = jax.tree.map(lambda x: x / max(_max_abs(p), 1e-300), p)
        d = jax.tree.map(jnp.negative, p)
        return d, _vdot(grad, d), new_state

    for it in range(1, max_iterations + 1):
        d, slope, new_state = direction(u, grad, state, fresh)
        if not slope < 0:  # not a descent direction (a curvature pair with sᵀy ≤ 0): restart
            d, slope, new_state = direction(u, grad, lbfgs.init(u), True)
        if not slope < 0:  # zero gradient: a stationary point
            return u, value, pred, it - 1, True, f"converged: zero gradient at iteration {it - 1}"
        state, fresh = new_state, False
        s, size = 1.0, _max_abs(d)
        for _ in range(MAX_BACKTRACKS):
            if s * size <= xtol:  # no step longer than xtol decreases the loss
                return (u, value, pred, it - 1, True,
                        f"converged: parameters changed by <= {xtol:g} (relative) at "
                        f"iteration {it - 1}")  # fmt: skip
            trial = jax.tree.map(lambda a, b: a + s * b, u, d)  # noqa: B023
            v_new, p_new, g_new = evaluate(trial)
            if math.isfinite(v_new) and v_new <= value + ARMIJO * s * slope:
                break
            if math.isfinite(v_new):  # minimizer of the quadratic through L(u), slope, L(trial)
                s_q = -slope * s**2 / (2 * (v_new - value - slope * s))
                s = min(max(s_q, 0.1 * s), 0.5 * s)
            else:
                s = 0.5 * s
        else:
            return u, value, pred, it - 1, False, "the line search found no decrease"
        u, value, pred, grad = trial, v_new, p_new, g_new
        record(it, u, value)
        if s * size <= xtol:
            return (u, value, pred, it, True,
                    f"converged: parameters changed by <= {xtol:g} (relative) at iteration {it}")
    return u, value, pred, it, False, f"stopped after {it} iterations without converging"


def _optax(optimizer, loss_and_prediction, evaluate, u, value, pred, grad, max_iterations,
           xtol, record):  # fmt: skip
    """A user's optax optimizer, one `update` per iteration at the gradient of `evaluate`.
    Optimizers that take extra arguments (a line search) receive `value`, `grad` and
    `value_fn`; a line search inside `update` compiles the simulation's gradient again."""
    import optax

    def loss_fn(u):
        return loss_and_prediction(u)[0]

    @jax.jit
    def update(u, state, value, grad):
        updates, state = optimizer.update(grad, state, u, value=value, grad=grad,
                                          value_fn=loss_fn)  # fmt: skip
        return optax.apply_updates(u, updates), state

    # optax's initial state has weak-typed leaves (e.g. L-BFGS's line-search info) that the
    # updated state lacks: made strong, `update` compiles once instead of again at iteration 2.
    state = jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(x)), optimizer.init(u))
    for it in range(1, max_iterations + 1):
        u_new, state = update(u, state, jnp.asarray(value), grad)
        step = _max_abs(jax.tree.map(jnp.subtract, u_new, u))
        u = u_new
        value, pred, grad = evaluate(u)
        params = record(it, u, value)
        if not all(math.isfinite(p) for p in jax.tree.leaves(params)):
            break
        if step <= xtol:
            return (u, value, pred, it, True,
                    f"converged: parameters changed by <= {xtol:g} (relative) at iteration {it}")
    return u, value, pred, it, False, f"stopped after {it} iterations without converging"


def _optimistix(solver, fn, u, max_iterations, started, record):
    """An optimistix solver stepped from Python: its `init`, then one compiled program per
    step (`solver.step` — one simulation with its derivatives at the trial point and the
    accept/reject decision — and `solver.terminate`), compiled once ahead of time so the
    compile time is measured apart. Stepping here rather than in `optimistix.least_squares`'s
    compiled loop gives `fit` its per-iteration history and callback at no extra cost.

    `fn(u, args) -> (residual or loss, (loss, prediction))`. A step returns the last
    accepted point and the aux of its input point, so each accepted point's loss arrives one
    step after it: the fit ends at the last point whose loss and prediction it has (after a
    convergence test, the point before the final, smaller-than-tolerance move).

    Returns (u, loss, prediction, initial prediction, iterations, evaluations, converged,
    message, compile time, run time); `started(loss)` is called with the starting point's
    loss, `record(iteration, u, loss)` at each accepted point."""
    import optimistix as optx

    options, tags, name = {}, frozenset(), type(solver).__name__
    start = time.perf_counter()
    c = jnp.ones((), jnp.result_type(float))
    f_struct, aux_struct = eqx.filter_eval_shape(fn, u, c)

    @eqx.filter_jit
    def step(y, state, c):
        y_new, state, aux = solver.step(fn, y, c, options, state, tags)
        done, result = solver.terminate(fn, y_new, c, options, state, tags)
        return y_new, state, aux, done, result

    # `init` reads only fn's shapes (it traces fn, once: a simulation's trace takes seconds),
    # so its state starts both runs below.
    state0 = solver.init(fn, u, c, options, f_struct, aux_struct, tags)
    step = step.lower(u, state0, c).compile()
    compile_time = time.perf_counter() - start

    # The solvers' first moves depend on the residual's scale (Levenberg–Marquardt's damping
    # λ = 1 against JᵀJ, BFGS's first step −∇L), and the data's sensitivity to a parameter
    # can be anything (~10⁻³ of the relative misfit per unit of log E for a cable): the
    # solver sees the residual relative to the starting one, Σ(c r)² = 1 at the start.
    *_, (value, pred), _, _ = step(u, state0, c)
    value = float(value)
    started(value)
    initial = (u, value, pred)
    if 0 < value < math.inf:
        c = jnp.asarray(1 / math.sqrt(value), c.dtype)
    state = state0

    start = time.perf_counter()
    best, it, evaluations, stalled = initial, 0, 1, 0
    pending, converged = False, False
    message = f"stopped after {max_iterations} iterations without converging"
    while True:
        u_new, state, (value, pred), done, result = step(u, state, c)
        value = float(value)  # the loss at u
        evaluations += 1
        if pending and not math.isfinite(value):  # accepted without a test (Gauss–Newton)
            message = (f"the simulation fails at a point {name} accepted; a solver that tests "
                       "its steps (LevenbergMarquardt) backs off from such points")
            break
        if pending:  # u was accepted at the previous step
            it += 1
            record(it, u, value)
            best = (u, value, pred)
        moved = any(bool(np.any(np.asarray(a) != np.asarray(b)))
                    for a, b in zip(jax.tree.leaves(u_new), jax.tree.leaves(u)))  # fmt: skip
        pending, stalled, u = moved, (0 if moved else stalled + 1), u_new
        if result != optx.RESULTS.successful:
            message = f"{name} failed: {optx.RESULTS[result]}"
            break
        if bool(done):
            converged = True
            message = f"converged: {name}'s rtol/atol test passed at iteration {it}"
            break
        if not all(bool(jnp.all(jnp.isfinite(v))) for v in jax.tree.leaves(u)):
            message = f"{name} stepped to non-finite parameters"
            break
        if it >= max_iterations:
            break
        if stalled > MAX_BACKTRACKS:
            message = f"{name} found no decrease in {MAX_BACKTRACKS} trial points"
            break
    run_time = time.perf_counter() - start
    u, value, pred = best
    return (u, value, pred, initial[2], it, evaluations, converged, message, compile_time,
            run_time)  # fmt: skip


def _compile_part(fn, u, start, first):
    """Compile time of the first call of `fn`: its total time minus one more run."""
    t = time.perf_counter()
    jax.block_until_ready(fn(u))
    return max((first - start) - (time.perf_counter() - t), 0.0)
