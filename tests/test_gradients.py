"""Gradients through `simulate`: implicit differentiation of every converged step.

Reference: central finite differences of the *whole* simulation. With the solver converged to
the round-off floor (rtol = atol = 1e-12), a central difference with relative step ε has
truncation error O(ε²) and solver noise O(δ/ε) with δ ≈ 1e-13 relative: at ε = 1e-4 both are
≲ 1e-8, well inside the issue's bound of 1e-6 relative. Forward (jacfwd) and reverse (grad)
mode evaluate the same linear map, so they agree to round-off (bound 1e-10).

One compiled loss per scene carries every parameter under test in one vector, and one program
gives its value and gradient (`value_and_grad`): the finite differences evaluate its value, so
each scene compiles once (a separate forward program would cost another compilation for runs
that take a fraction of a second). Forward mode (jacfwd) is the slow variant: its program
costs as much to compile as the gradient's (~55 s on the 2-core test machine), and reverse
mode is the transpose of the same custom JVP rules, which the finite differences check.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj

TIGHT = tj.TLISMNI(rtol=1e-12, atol=1e-12, inner_tol=1e-14)
FD_RTOL = 1e-6  # the bound for gradient vs finite difference
MODE_RTOL = 1e-10  # forward vs reverse mode


def central_difference(f, p, i, rel=1e-4, order=2):
    """Central difference of order 2 (truncation O(ε²)) or 4 (O(ε⁴): a step ~10× larger
    for the same truncation, hence ~10× less round-off δ/ε)."""
    e = np.zeros_like(p)
    e[i] = rel * (abs(p[i]) if p[i] != 0 else 1.0)
    d1 = float(f(p + e)) - float(f(p - e))
    if order == 2:
        return d1 / (2 * e[i])
    d2 = float(f(p + 2 * e)) - float(f(p - 2 * e))
    return (8 * d1 - d2) / (12 * e[i])


def check(f, grad, p, names, rel=None, order=None):
    """`rel`: the relative difference step per parameter (default 1e-4 each); `order`: the
    difference's order per parameter (default 2 each)."""
    p = np.asarray(p, dtype=float)
    g = np.asarray(grad(p))
    rel = [1e-4] * len(names) if rel is None else rel
    order = [2] * len(names) if order is None else order
    for i, name in enumerate(names):
        fd = central_difference(f, p, i, rel[i], order[i])
        assert abs(g[i] - fd) <= FD_RTOL * abs(fd), (name, g[i], fd, abs(g[i] / fd - 1))


# ---- the seed's rigid pendulum: length, density, initial velocity, an off-manifold q0 -------

# q0 perturbed off the constraint manifold along `_OFF` (the initial projection's derivative),
# and an initial velocity `v · _VEL` (projected onto the velocity constraints).
_OFF = np.array([1.0, -0.5, 0.3, 0.2, -0.1, 0.4, 0.1])
_VEL = np.array([0.0, 0.0, -0.2, 0.0, 0.3, 0.0, 0.1])
RIGID_NAMES = ["length", "density", "initial velocity", "q0 offset"]
RIGID_P = [0.4, 7800.0, 0.5, 1e-3]


def rigid_loss(p, solver=TIGHT, checkpoints=None):
    length, density, v, s = p[0], p[1], p[2], p[3]
    model = tj.scenes.rigid_pendulum(length=length, density=density)
    q0 = model.q0 + s * jnp.asarray(_OFF)
    adjoint = None if checkpoints is None else diffrax.RecursiveCheckpointAdjoint(checkpoints)
    sol = tj.simulate(model, solver, 0.0, 0.2, 1e-3, saveat=tj.SaveAt(steps=10), q0=q0,
                      qd0=v * jnp.asarray(_VEL), adjoint=adjoint)  # fmt: skip
    # CG trajectory and the pivot reaction (λ ∝ mass: the motion alone does not see it).
    return jnp.sum(sol.q[:, :3] ** 2) + 1e-6 * jnp.sum(sol.lam[:, :3] ** 2)


@pytest.fixture(scope="module")
def rigid():
    value_and_grad = jax.jit(jax.value_and_grad(rigid_loss))
    return (lambda p: value_and_grad(p)[0]), (lambda p: value_and_grad(p)[1])


def test_rigid_pendulum_gradients_match_finite_differences(rigid):
    # The q0 offset s = 1e-3 moves the loss (≈ 0.8) by only 3.6e-6 per unit, so a central
    # difference's numerator is ~1e-11 and one ulp of the loss is 1e-5 of it at a step of
    # 1e-6 (measured: 3.1e-5 relative after a change of round-off; 1.7e-8 before). The
    # fourth-order difference at a step of 1e-4 has both errors below 1e-7 (measured
    # against steps 1e-5 … 3e-4: 3.5e-8 relative at 1e-4).
    check(*rigid, RIGID_P, RIGID_NAMES, rel=[1e-4, 1e-4, 1e-4, 1e-1], order=[2, 2, 2, 4])


@pytest.mark.slow  # the suite's time budget: a program as costly to compile as the gradient's
def test_rigid_pendulum_forward_mode_equals_reverse_mode(rigid):
    """jacfwd and grad evaluate the same linear map (the custom JVP rules, and their
    transpose): equal to round-off."""
    p = np.asarray(RIGID_P, dtype=float)
    J = np.asarray(jax.jit(jax.jacfwd(rigid_loss))(p))
    np.testing.assert_allclose(J, np.asarray(rigid[1](p)), rtol=MODE_RTOL, atol=0)


@pytest.mark.slow  # the suite's time budget (15 min on 2 cores); run with -m slow
def test_hht_checkpointed_gradient_matches_finite_difference():
    """HHT carries the eq.-5 accelerations of the previous step, so the history term is
    differentiated too; checkpointing (every 7th of the 200 steps kept) recomputes steps in
    the backward pass."""
    solver = tj.TLISMNI(tj.HHT(alpha=-0.1), rtol=1e-12, atol=1e-12, inner_tol=1e-14)
    rest = jnp.array(RIGID_P[1:])
    f = lambda p: rigid_loss(jnp.concatenate([p, rest]), solver, checkpoints=29)  # noqa: E731
    p = np.array([0.4])
    g = float(jax.jit(jax.grad(f))(p)[0])
    fd = central_difference(jax.jit(f), p, 0)
    assert abs(g - fd) <= FD_RTOL * abs(fd), (g, fd)


# ---- the flexible pendulum: E and density, as leaves of the Model ------------------------------


def flexible_loss(model, t1=0.05, dt=2.5e-4, solver=TIGHT):
    sol = tj.simulate(model, solver, 0.0, t1, dt, saveat=tj.SaveAt(steps=20))
    tip = tj.beam_position(model, sol, xi=1.0)
    return jnp.sum(tip**2) + 1e-4 * jnp.sum(sol.lam**2)


def check_leaves(loss, model, leaves):
    """`eqx.filter_grad` of a function of the Model itself against central differences of
    the named mesh leaves (perturbed with `eqx.tree_at`)."""
    value_and_grad = eqx.filter_jit(eqx.filter_value_and_grad(loss))
    g = value_and_grad(model)[1]
    f = lambda m: value_and_grad(m)[0]  # noqa: E731
    for name in leaves:
        get = lambda m, name=name: getattr(m.meshes[0], name)  # noqa: E731
        x = get(model)
        h = 1e-4 * x
        fd = (f(eqx.tree_at(get, model, x + h)) - f(eqx.tree_at(get, model, x - h))) / (2 * h)
        assert abs(get(g) - fd) <= FD_RTOL * abs(fd), (name, get(g), fd)
    return g


def test_flexible_pendulum_gradients_match_finite_differences():
    model = tj.scenes.flexible_pendulum(n_elements=2, element="planar_cable")
    g = check_leaves(flexible_loss, model, ["young", "density"])
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(eqx.filter(g, eqx.is_array)))


@pytest.mark.slow
def test_fully_parameterized_beam_gradient():
    """The paper's element kind (continuum mechanics, Poisson remedy), a short run. Its
    round-off floor lies above 1e-12 (the stress scale is larger), so rtol = atol = 1e-11:
    the finite-difference noise is then ~1e-11 / 1e-4 = 1e-7, still inside the bound."""
    model = tj.scenes.flexible_pendulum(n_elements=1, element="planar_beam")
    solver = tj.TLISMNI(rtol=1e-11, atol=1e-11, inner_tol=1e-14)
    check_leaves(lambda m: flexible_loss(m, t1=0.004, dt=1e-4, solver=solver), model,
                 ["young", "density"])  # fmt: skip
