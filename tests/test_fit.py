"""The optimizer loops of `tj.fit` on closed-form functions (no simulation, so no compile).

`tj.fit` itself runs in `tests/test_cli.py` (E of the cable pendulum from noisy tip data) and
in `notebooks/04_parameter_identification.ipynb` (E and the damping time)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import optax
import pytest

jax.config.update("jax_enable_x64", True)

from tlismni_jax import _fit  # noqa: E402


def _evaluator(f, calls=None):
    """`evaluate(u) -> (loss, prediction, grad)` of `fit`, for a function of u = {"x": (2,)}."""
    vg = jax.jit(jax.value_and_grad(lambda u: f(u["x"])))

    def evaluate(u):
        if calls is not None:
            calls.append(u["x"])
        value, grad = vg(u)
        grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        return float(value), u["x"], grad

    return evaluate


def _run(driver, f, x0, *args, max_iterations=200, xtol=1e-10, calls=None):
    evaluate = _evaluator(f, calls)
    u = {"x": jnp.asarray(x0, float)}
    value, pred, grad = evaluate(u)
    record = lambda it, u, value: {"x0": float(u["x"][0])}  # noqa: E731
    return driver(*args, evaluate, u, value, pred, grad, max_iterations, xtol, record)


def rosenbrock(x):
    return (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2


def test_lbfgs_finds_the_rosenbrock_minimum():
    # The classic start (−1.2, 1): L-BFGS with a sufficient-decrease line search needs some
    # 30–50 iterations (Nocedal & Wright, §7.2, report 34–46 for m = 3–20 with a Wolfe
    # search). The minimum is (1, 1) with L = 0; xtol = 1e-10 stops within ~1e-8 of it.
    u, value, _, it, converged, message = _run(_fit._lbfgs, rosenbrock, [-1.2, 1.0])
    assert converged and "converged" in message
    assert jnp.allclose(u["x"], 1.0, atol=1e-6) and value < 1e-12
    assert it < 100


def test_lbfgs_backs_off_from_a_failed_simulation():
    # L = (x − 0.3)² (+ the same in the second component), "failing" (L = inf) beyond 0.9:
    # the first step is the unit steepest-descent step, to x = 1, where the loss is
    # infinite; the line search halves it to 0.5 and goes on to the minimum at 0.3.
    def f(x):
        loss = jnp.sum((x - 0.3) ** 2)
        return jnp.where(jnp.any(x > 0.9), jnp.inf, loss)

    calls = []
    u, value, _, it, converged, _ = _run(_fit._lbfgs, f, [0.0, 0.0], calls=calls)
    assert jnp.allclose(calls[1], 1.0)  # calls[0] is the starting point
    assert converged and jnp.allclose(u["x"], 0.3, atol=1e-8) and value < 1e-15
    assert all(math.isfinite(float(jnp.sum(c))) for c in calls)


def test_lbfgs_reports_a_stationary_start():
    u, value, _, it, converged, message = _run(_fit._lbfgs, rosenbrock, [1.0, 1.0])
    assert (it, converged, value) == (0, True, 0.0) and "zero gradient" in message


def test_lbfgs_stops_at_max_iterations():
    *_, it, converged, message = _run(_fit._lbfgs, rosenbrock, [-1.2, 1.0], max_iterations=3)
    assert (it, converged) == (3, False) and "without converging" in message


@pytest.mark.parametrize("optimizer", [optax.sgd(0.25), optax.lbfgs()])
def test_optax_optimizers_are_accepted(optimizer):
    # A user's optax optimizer, updated once per iteration at the gradient: gradient descent
    # on L = |x − c|² with rate 0.25 halves the error per iteration; optax's own L-BFGS
    # (zoom line search, `value_fn` passed in) lands on a quadratic's minimum at once.
    c = jnp.array([0.5, -2.0])
    loss = lambda x: jnp.sum((x - c) ** 2)  # noqa: E731
    u, value, _, it, converged, _ = _run(_fit._optax, loss, [3.0, 1.0], optimizer, _fit_loss(c),
                                         xtol=1e-9)  # fmt: skip
    assert converged and jnp.allclose(u["x"], c, atol=1e-8)
    assert it < 40


def _fit_loss(c):
    """`loss_and_prediction` of `fit`: (loss, prediction) of u."""
    return lambda u: (jnp.sum((u["x"] - c) ** 2), u["x"])


# ---- optimistix solvers (`_fit._optimistix`) -------------------------------------------------


def _optx_run(solver, residual, x0, *, max_iterations=200, fails=None, calls=None):
    """`_fit._optimistix` on u = {"x": (2,)} with fit's `fn`: the residual c·r(x) for a
    least-squares solver, the loss c²·Σr² for a minimiser, infinite where `fails(x)`."""
    import optimistix as optx

    least_squares = isinstance(solver, optx.AbstractLeastSquaresSolver)

    def fn(u, c):
        x = u["x"]
        if calls is not None:
            jax.debug.callback(lambda v: calls.append(v.copy()), x)
        r = residual(x)
        ok = True if fails is None else jnp.logical_not(fails(x))
        loss = jnp.where(ok, jnp.sum(r**2), jnp.inf)
        return (jnp.where(ok, c * r, jnp.inf) if least_squares else c**2 * loss), (loss, x)

    losses = []
    out = _fit._optimistix(solver, fn, {"x": jnp.asarray(x0, float)}, max_iterations,
                           losses.append, lambda it, u, value: losses.append(value))  # fmt: skip
    u, value, pred, initial_pred, it, evaluations, converged, message, *_ = out
    assert len(losses) == it + 1 and losses[-1] == value
    assert jnp.array_equal(initial_pred, jnp.asarray(x0, float))
    return u, value, it, evaluations, converged, message


def rosenbrock_residual(x):
    return jnp.stack([1 - x[0], 10 * (x[1] - x[0] ** 2)])


@pytest.mark.parametrize("name, max_it", [("LevenbergMarquardt", 60), ("GaussNewton", 5),
                                          ("BFGS", 80)])  # fmt: skip
def test_optimistix_solvers_find_the_rosenbrock_minimum(name, max_it):
    # Rosenbrock as the residual (1 − x₀, 10(x₁ − x₀²)): its Gauss–Newton model is exact in
    # the first component and the second is linear in x₁, so Gauss–Newton lands on (1, 1) in
    # two steps; Levenberg–Marquardt's damping follows the valley (~30 steps, 35 measured
    # in optimistix's own loop, as here); BFGS on the sum of squares ~35 accepted steps.
    import optimistix as optx

    solver = getattr(optx, name)(rtol=1e-10, atol=1e-10)
    u, value, it, evaluations, converged, message = _optx_run(solver, rosenbrock_residual,
                                                              [-1.2, 1.0])  # fmt: skip
    assert converged and name in message, message
    assert jnp.allclose(u["x"], 1.0, atol=1e-6) and value < 1e-12
    assert 1 <= it < max_it and evaluations >= it + 2


def test_levenberg_marquardt_backs_off_from_a_failed_simulation():
    # r = e^{3x} − e^{0.9} (root 0.3), "failing" (infinite residual) beyond 0.6. From −1
    # the trust region grows along the flat side and a trial point lands beyond 0.6: it is
    # rejected like any step that does not decrease the loss, and the solve goes on to 0.3.
    import optimistix as optx

    calls = []
    u, value, _, _, converged, _ = _optx_run(
        optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10), lambda x: jnp.exp(3 * x) - jnp.exp(0.9),
        [-1.0, -1.0], fails=lambda x: jnp.any(x > 0.6), calls=calls)  # fmt: skip
    assert any(c[0] > 0.6 for c in calls)
    # |x − 0.3| <= 1e-9 and r' = 3e^0.9 ≈ 7.4 at the root: Σr² <= 2 (7.4e-9)² ≈ 1e-16
    assert converged and jnp.allclose(u["x"], 0.3, atol=1e-9) and value < 1e-16


def test_gauss_newton_stops_at_a_failed_simulation():
    # Gauss–Newton accepts every step untested: at the failing point (x = 3.3 at its second
    # step) its next linear solve sees the infinite residual and optimistix reports it; the
    # fit keeps the last good point, with its finite loss.
    import optimistix as optx

    u, value, it, _, converged, message = _optx_run(
        optx.GaussNewton(rtol=1e-10, atol=1e-10), lambda x: jnp.exp(3 * x) - jnp.exp(0.9),
        [-1.0, -1.0], fails=lambda x: jnp.any(x > 0.6))  # fmt: skip
    assert not converged and "GaussNewton failed" in message and "non-finite" in message
    assert math.isfinite(value) and jnp.all(u["x"] <= 0.6)


def test_optimistix_stops_at_max_iterations():
    import optimistix as optx

    *_, it, _, converged, message = _optx_run(optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10),
                                              rosenbrock_residual, [-1.2, 1.0], max_iterations=3)
    assert (it, converged) == (3, False) and "without converging" in message


def test_fit_rejects_other_optimistix_solvers_and_strangers():
    import optimistix as optx

    with pytest.raises(ValueError, match="root finder or fixed-point solver"):
        _fit._kind(optx.Newton(rtol=1e-8, atol=1e-8))
    with pytest.raises(ValueError, match="optax GradientTransformation"):
        _fit._kind("lbfgs")
    assert _fit._kind(optax.adam(1e-3)) == "optax" and _fit._kind(None) == "lbfgs"
    assert _fit._kind(optx.LevenbergMarquardt(1e-8, 1e-8)) == "least_squares"
    assert _fit._kind(optx.BFGS(1e-8, 1e-8)) == "minimise"


def test_fit_resolves_the_default_outer_loop_by_structure():
    # The fit's one program serves every parameter value it tries, so the default takes its
    # structural rule (Newton for a mesh), which FitResult names; another strategy is kept.
    # The model's structure is traced only (nothing compiled).
    import equinox as eqx

    import tlismni_jax as tj

    cable = eqx.filter_eval_shape(lambda: tj.scenes.flexible_pendulum(n_elements=2,
                                                                      element="planar_cable"))
    assert _fit._outer_for_fit(tj.TLISMNI(), cable).outer == tj.Newton()
    rigid = eqx.filter_eval_shape(tj.scenes.rigid_pendulum)
    assert _fit._outer_for_fit(tj.TLISMNI(), rigid).outer == tj.FixedPoint()
    mine = tj.TLISMNI(outer=tj.FixedPoint())
    assert _fit._outer_for_fit(mine, cable) is mine
    assert "outer_strategy" in {f.name for f in dataclasses.fields(tj.FitResult)}
