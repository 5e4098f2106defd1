"""`fit`: identify scene parameters from measured motion, with gradients and optax.

The loss is a relative least-squares misfit between measurements and the simulation's
prediction of them; its gradient comes from reverse-mode differentiation of `simulate`
(implicit differentiation of every converged step), and optax minimizes it (L-BFGS with a
zoom line search by default). Parameters are optimized in log space by default,
θ = θ₀ exp(u): they stay positive, and every parameter has the same scale whatever its units
(E ~ 10⁷ N/m² beside a damping time ~ 10⁻³ s).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ._integrator.tlismni import TLISMNI
from ._results import RESULTS
from ._saveat import SaveAt
from ._simulate import simulate

_TRANSFORMS = ("log", "linear")


@dataclass(frozen=True)
class FitResult:
    """What `fit` found and what it cost.

    - `params`: the fitted parameters; `initial`: the starting guesses.
    - `loss`: the final misfit Σ(prediction − y)² / Σy²; `losses`: per iteration (the
      starting loss first); `history`: each parameter's value per iteration.
    - `iterations`: optimizer iterations; `converged`: the parameters stopped moving
      (relative change ≤ `xtol`) before `max_iterations`; `message` says which.
    - `compile_time`, `run_time`: seconds (run time excludes compilation).
    - `prediction`, `initial_prediction`: the observation predicted at `params` and at
      `initial`, shaped like the data.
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
    - `solver`: default `TLISMNI()`.
    - `optimizer`: an optax `GradientTransformation`; default `optax.lbfgs()`. Optimizers
      that take extra arguments (L-BFGS's line search) receive `value`, `grad` and
      `value_fn`.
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
    import optax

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
    solver = TLISMNI() if solver is None else solver
    optimizer = optax.lbfgs() if optimizer is None else optimizer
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

    def predict(u):
        model = scene(**fixed, **to_params(u))
        sol = simulate(model, solver, t0, t1, dt, saveat=SaveAt(every=every), throw=False,
                       checkpoint=checkpoint)  # fmt: skip
        pred = jnp.asarray(observe(model, sol))
        if pred.shape != y.shape:
            raise ValueError(f"observe returned shape {pred.shape}; the data y has shape "
                             f"{y.shape}.")  # fmt: skip
        return pred, sol.result == RESULTS.successful

    def loss_fn(u):
        pred, ok = predict(u)
        misfit = jnp.sum((pred - y) ** 2) / scale
        return jnp.where(ok, misfit, jnp.inf)

    value_and_grad = optax.value_and_grad_from_state(loss_fn)

    @jax.jit
    def update(u, state):
        value, grad = value_and_grad(u, state=state)
        grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        updates, state = optimizer.update(grad, state, u, value=value, grad=grad,
                                          value_fn=loss_fn)  # fmt: skip
        return optax.apply_updates(u, updates), state, value

    u = {n: jnp.zeros((), jnp.result_type(float)) for n in names}
    # optax's initial state has weak-typed leaves (e.g. L-BFGS's line-search info) that the
    # updated state lacks: made strong, `update` compiles once instead of again at iteration 2.
    state = jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(x)), optimizer.init(u))
    predict_jit = jax.jit(predict)

    start = time.perf_counter()
    initial_prediction, ok = predict_jit(u)
    if not bool(ok):
        raise ValueError(f"the simulation fails at the starting guess {theta0}: choose another "
                         "start, or a smaller dt.")  # fmt: skip
    initial_prediction = np.asarray(initial_prediction)
    first = time.perf_counter()
    jax.block_until_ready(update.lower(u, state).compile())
    compile_time = time.perf_counter() - first + _compile_part(predict_jit, u, start, first)

    losses, history = [], {n: [theta0[n]] for n in names}
    converged, it = False, 0
    run_start = time.perf_counter()
    for it in range(1, max_iterations + 1):
        u_new, state, value = update(u, state)
        losses.append(float(value))
        step = max(float(jnp.abs(u_new[n] - u[n])) for n in names)
        u = u_new
        params = {n: float(v) for n, v in to_params(u).items()}
        for n in names:
            history[n].append(params[n])
        if callback is not None:
            callback(it, float(value), params)
        if not all(math.isfinite(p) for p in params.values()):
            break
        if step <= xtol:
            converged = True
            break
    prediction = np.asarray(predict_jit(u)[0])
    final_loss = float(np.sum((prediction - np.asarray(y)) ** 2) / float(scale))
    losses.append(final_loss)
    run_time = time.perf_counter() - run_start
    params = {n: float(v) for n, v in to_params(u).items()}
    message = (f"converged: parameters changed by <= {xtol:g} (relative) at iteration {it}"
               if converged else f"stopped after {it} iterations without converging")  # fmt: skip
    return FitResult(
        params=params, initial=theta0, loss=final_loss, losses=np.asarray(losses),
        history={n: np.asarray(v) for n, v in history.items()}, iterations=it,
        converged=converged, message=message, compile_time=compile_time, run_time=run_time,
        prediction=prediction, initial_prediction=initial_prediction,
    )  # fmt: skip


def _compile_part(fn, u, start, first):
    """Compile time of the first `predict` call: its total time minus one more run."""
    t = time.perf_counter()
    jax.block_until_ready(fn(u))
    return max((first - start) - (time.perf_counter() - t), 0.0)
