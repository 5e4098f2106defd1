"""simulate under jax.jit, jax.vmap and forward-mode differentiation; float32 runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import pendulum_period

import tlismni_jax as tj

T1, DT = 0.3, 5e-3


@pytest.fixture(scope="module")
def model():
    return tj.scenes.rigid_pendulum()


def test_jit_matches_eager_call(model):
    direct = tj.simulate(model, tj.TLISMNI(), 0.0, T1, DT)
    jitted = jax.jit(lambda m: tj.simulate(m, tj.TLISMNI(), 0.0, T1, DT).q)(model)
    np.testing.assert_allclose(jitted, direct.q, rtol=0, atol=1e-13)


ANGLES = (0.0, 0.3, 0.6, 0.6)  # rad; members 2 and 3 differ only in density
DENSITIES = (7800.0, 7800.0, 7800.0, 2000.0)  # kg/m³


@pytest.fixture(scope="module")
def batched():
    """One `jax.vmap` of `simulate` over the scene's initial angle and density together (one
    compiled batched program serves both tests below)."""
    run = lambda a, r: tj.simulate(tj.scenes.rigid_pendulum(initial_angle=a, density=r),  # noqa: E731
                                   tj.TLISMNI(), 0.0, T1, DT).q  # fmt: skip
    return np.asarray(jax.vmap(run)(jnp.array(ANGLES), jnp.array(DENSITIES)))


def test_vmap_over_initial_angle_matches_single_runs(batched):
    for k, a in enumerate(ANGLES[:3]):
        single = tj.simulate(tj.scenes.rigid_pendulum(initial_angle=a), tj.TLISMNI(),
                             0.0, T1, DT).q  # fmt: skip
        np.testing.assert_allclose(batched[k], single, rtol=0, atol=1e-12)


def test_vmap_over_mass_leaves_the_motion_unchanged(batched):
    """A pendulum's motion does not depend on its density (mass and inertia scale together):
    the batch's members at 7800 and 2000 kg/m³ from the same angle."""
    np.testing.assert_allclose(batched[3, -1, 2], batched[2, -1, 2], rtol=1e-10)


@pytest.mark.slow  # forward mode: this and test_gradients.py (jacfwd = grad), both slow variants
def test_forward_mode_derivative_matches_finite_differences():
    """d z(T1)/d L by jax.jacfwd (implicit differentiation of each converged step) vs a
    central difference of the whole simulation. With the loops converged to the round-off
    floor (rtol = atol = 1e-12) a step of 1e-5 leaves truncation ~1e-10 and solver noise
    ~1e-13/1e-5 = 1e-8: bound 1e-6 relative. (At the default 1e-8 tolerance the noise,
    ~1e-8/ε, made this comparison depend on the iteration counts of the two runs.)"""
    solver = tj.TLISMNI(rtol=1e-12, atol=1e-12, inner_tol=1e-14)
    f = lambda L: tj.simulate(tj.scenes.rigid_pendulum(length=L), solver, 0.0, T1,  # noqa: E731
                              DT).q[-1, 2]  # fmt: skip
    d_ad = jax.jacfwd(f)(0.4)
    eps = 1e-5
    d_fd = (f(0.4 + eps) - f(0.4 - eps)) / (2 * eps)
    np.testing.assert_allclose(d_ad, d_fd, rtol=1e-6)


def test_float32_runs():
    """float32 model: the tolerances floor at its round-off; the period is still right to
    the integrator's O(h²) plus float32 round-off (measured ~1e-5 relative), and the
    constraints hold to float32 precision."""
    m32 = tj.scenes.rigid_pendulum(dtype=jnp.float32)
    assert m32.q0.dtype == jnp.float32
    T = tj.scenes.rigid_pendulum_period()
    sol = tj.simulate(m32, tj.TLISMNI(), 0.0, 0.8 * T, 2e-3)
    assert sol.q.dtype == jnp.float32
    assert sol.result == tj.RESULTS.successful
    assert abs(pendulum_period(sol) - T) / T < 5e-4
    res = tj.constraint_residuals(m32, sol)
    assert float(np.max(res["position"])) < 1e-5
    assert float(np.max(res["velocity"])) < 1e-4
