"""The banded Cholesky kernel and the range-space eq.-5 solver against dense LAPACK
(reference: `jnp.linalg.cholesky` / `jnp.linalg.solve`; agreement to round-off, ≤ 1e-12
relative for these well-conditioned matrices)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj
from tlismni_jax._linalg import banded, range_space


def random_spd_band(n, b, seed=0):
    rng = np.random.default_rng(seed)
    A = np.zeros((n, n))
    for k in range(1, b + 1):
        v = rng.uniform(-1, 1, n - k)
        A += np.diag(v, -k) + np.diag(v, k)
    A += np.diag(2.0 * b + 1.0 + rng.uniform(0, 1, n))  # diagonally dominant: SPD
    return jnp.asarray(A)


@pytest.mark.parametrize("n, b", [(1, 0), (5, 0), (6, 1), (17, 3), (40, 7)])
def test_factor_and_solve_match_dense(n, b):
    A = random_spd_band(n, b)
    L = banded.cholesky(banded.to_band(A, b))
    np.testing.assert_allclose(L, banded.to_band(jnp.linalg.cholesky(A), b), rtol=1e-12,
                               atol=1e-13)  # fmt: skip
    r = jnp.asarray(np.random.default_rng(1).standard_normal((n, 3)))
    np.testing.assert_allclose(banded.solve(L, r), jnp.linalg.solve(A, r), rtol=1e-11,
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(banded.solve(L, r[:, 0]), jnp.linalg.solve(A, r[:, 0]),
                               rtol=1e-11, atol=1e-12)  # fmt: skip


def test_mesh_mass_matrix_factor_and_vmap_and_grad():
    """The cable mesh's scalar mass matrix (half-bandwidth 2·slots − 1 = 3): the solve equals
    the dense one, vmaps over right-hand sides and differentiates like it."""
    mesh = tj.scenes.flexible_pendulum(n_elements=6, element="planar_cable").meshes[0]
    m = mesh.mass_scalar()
    band = banded.to_band(m, 3)
    np.testing.assert_allclose(m, m.T, atol=0)
    r = jnp.linspace(-1.0, 1.0, m.shape[0])
    solve = jax.jit(lambda band, r: banded.solve(banded.cholesky(band), r))
    np.testing.assert_allclose(solve(band, r), jnp.linalg.solve(m, r), rtol=1e-10)
    R = jnp.stack([r, r**2, jnp.cos(r)])
    np.testing.assert_allclose(jax.vmap(solve, in_axes=(None, 0))(band, R),
                               jnp.linalg.solve(m, R.T).T, rtol=1e-10)  # fmt: skip
    g = jax.grad(lambda s: jnp.sum(solve(s * band, r) ** 2))(1.0)
    g_dense = jax.grad(lambda s: jnp.sum(jnp.linalg.solve(s * m, r) ** 2))(1.0)
    np.testing.assert_allclose(g, g_dense, rtol=1e-10)


def test_range_space_solve_matches_dense_augmented():
    n, m = 12, 3
    A = random_spd_band(n, 2)
    rng = np.random.default_rng(2)
    Cq = jnp.asarray(rng.standard_normal((m, n)))
    rq, rc = jnp.asarray(rng.standard_normal(n)), jnp.asarray(rng.standard_normal(m))
    L = banded.cholesky(banded.to_band(A, 2))
    x, mu = range_space.solve_augmented(lambda B: banded.solve(L, B), Cq, rq, rc)
    x_ref, mu_ref = tj._linalg.dense.solve_augmented(A, Cq, rq, rc)
    np.testing.assert_allclose(x, x_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(mu, mu_ref, rtol=1e-10, atol=1e-12)
    x0, mu0 = range_space.solve_augmented(lambda B: banded.solve(L, B), Cq[:0], rq, rc[:0])
    np.testing.assert_allclose(x0, jnp.linalg.solve(A, rq), rtol=1e-10)
    assert mu0.shape == (0,)


@pytest.mark.parametrize("element, cholesky", [
    ("planar_cable", False), ("cable", True),
    pytest.param("beam", False, marks=pytest.mark.slow),
])  # fmt: skip
def test_sparse_path_matches_dense_path(element, cholesky):
    """TLISMNI(linear_solver="sparse") — eq. 5 by the range-space method with the banded mesh
    mass factor — gives the dense path's trajectory to round-off."""
    model = tj.scenes.flexible_pendulum(n_elements=3, element=element, cholesky=cholesky)
    dt = 1e-4 if element == "beam" else 2.5e-4
    runs = [tj.simulate(model, tj.TLISMNI(linear_solver=s), 0.0, 20 * dt, dt)
            for s in ("dense", "sparse")]  # fmt: skip
    scale = float(jnp.max(jnp.abs(runs[0].qdd)))
    np.testing.assert_allclose(runs[1].q, runs[0].q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(runs[1].qdd, runs[0].qdd, rtol=0, atol=1e-9 * scale)
    direct = model.mass_solve(model.q0, jnp.ones(model.n_coordinates))
    np.testing.assert_allclose(model.mass_matrix(model.q0) @ direct, 1.0, rtol=1e-9)


def test_sparse_path_refuses_euler_parameter_bodies():
    model = tj.scenes.rigid_pendulum()
    with pytest.raises(ValueError, match="linear_solver='dense'"):
        tj.simulate(model, tj.TLISMNI(linear_solver="sparse"), 0.0, 0.01, 1e-3)
    with pytest.raises(ValueError, match="'dense' or 'sparse'"):
        tj.TLISMNI(linear_solver="lu")
