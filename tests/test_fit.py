"""The optimizer loops of `tj.fit` on closed-form functions (no simulation, so no compile).

`tj.fit` itself runs in `tests/test_cli.py` (E of the cable pendulum from noisy tip data) and
in `notebooks/04_parameter_identification.ipynb` (E and the damping time)."""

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
