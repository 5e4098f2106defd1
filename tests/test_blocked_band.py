"""The chunked band factorization (`banded.factor_blocked` / `solve_blocked`) and the chain
band assembly (`banded.chain_band`) against dense references: LAPACK's solve and a
scatter into the dense matrix. Each test runs its kernels and references in one `jax.jit`."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj
from tlismni_jax._linalg import banded

jax.config.update("jax_enable_x64", True)


def random_spd_band(n, b, seed=0):
    rng = np.random.default_rng(seed)
    A = np.tril(np.triu(rng.standard_normal((n, n)), -b), b)
    A = A @ A.T + n * np.eye(n)
    return jnp.asarray(np.tril(np.triu(A, -b), b))


@functools.partial(jax.jit, static_argnums=(1, 2, 4))
def _blocked_and_dense(A, b, s, r, lapack=False):
    F = banded.factor_blocked(banded.to_band(A, b), s, lapack=lapack)
    return (banded.solve_blocked(F, r), jnp.linalg.solve(A, r),
            banded.solve_blocked(F, r[:, 0]), jnp.linalg.solve(A, r[:, 0]))  # fmt: skip


# n a multiple of the chunk and not (padding), one chunk, b = 1 … 7, s = 2b and above; the
# chunks factored by our kernel and (`lapack`, the once-per-run mass factors) by LAPACK
@pytest.mark.parametrize("n, b, s, lapack", [(16, 1, 16, False), (50, 3, 16, False),
                                             (47, 7, 14, False), (96, 7, 16, False),
                                             (17, 3, 16, False), (47, 7, 14, True)])  # fmt: skip
def test_blocked_factor_solves_as_dense(n, b, s, lapack):
    A = random_spd_band(n, b, seed=n + b)
    r = jnp.asarray(np.random.default_rng(1).standard_normal((n, 3)))
    x, x_ref, x0, x0_ref = _blocked_and_dense(A, b, s, r, lapack)
    np.testing.assert_allclose(x, x_ref, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(x0, x0_ref, rtol=1e-12, atol=1e-13)


def test_blocked_factor_vmaps_and_differentiates_as_dense():
    """Under `vmap` over matrices (a sweep's members) and through `grad` of the matrix, with
    the chunks factored by our kernel and by LAPACK (the mass factors' path, whose
    derivative reaches the mesh's density)."""
    n, b = 40, 3
    As = jnp.stack([random_spd_band(n, b, seed=k) for k in range(3)])
    r = jnp.linspace(-1.0, 1.0, n)

    @jax.jit
    def both(As, r):
        out = []
        for lapack in (False, True):
            solve = lambda A: banded.solve_factored(  # noqa: E731
                banded.factor_blocked(banded.to_band(A, b), lapack=lapack), r)  # noqa: B023
            out += [jax.vmap(solve)(As), jax.grad(lambda s: jnp.sum(solve(s * As[0]) ** 2))(1.3)]  # noqa: B023
        loss_ref = lambda s: jnp.sum(jnp.linalg.solve(s * As[0], r) ** 2)  # noqa: E731
        return out, jax.vmap(lambda A: jnp.linalg.solve(A, r))(As), jax.grad(loss_ref)(1.3)

    out, X_ref, g_ref = both(As, r)
    for X, g in (out[:2], out[2:]):
        np.testing.assert_allclose(X, X_ref, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(g, g_ref, rtol=1e-10)


def test_blocked_factor_needs_chunks_of_twice_the_bandwidth():
    with pytest.raises(ValueError, match="s >= 2b"):
        banded.factor_blocked(banded.to_band(random_spd_band(20, 7), 7), 8)


@pytest.mark.parametrize("node_size", [1, 4, 6])
def test_chain_band_is_the_scattered_matrix(node_size):
    """`chain_band` of element matrices equals scattering them into the dense matrix (element
    e on nodes e, e + 1), in band storage."""
    k, n_el = node_size, 5
    rng = np.random.default_rng(k)
    A = rng.standard_normal((n_el, 2 * k, 2 * k))
    A = jnp.asarray(A + np.swapaxes(A, 1, 2))
    dofs = np.arange(n_el)[:, None] * k + np.arange(2 * k)[None, :]

    @jax.jit
    def both(A):
        dense = jnp.zeros(((n_el + 1) * k,) * 2).at[dofs[:, :, None], dofs[:, None, :]].add(A)
        return banded.chain_band(A, k), banded.to_band(dense, 2 * k - 1)

    band, ref = both(A)
    np.testing.assert_allclose(band, ref, rtol=0, atol=1e-14)


def test_newton_band_of_a_cable_factors_as_its_dense_matrix():
    """The 20-element planar cable's Newton band (`ANCFMesh.newton_band`, a chain) factored in
    chunks solves as the dense matrix it expands to."""
    mesh = tj.scenes.flexible_pendulum(n_elements=20, element="planar_cable").meshes[0]
    q = mesh.from_nodal(mesh.e0) + 1e-4 * jnp.sin(jnp.arange(mesh.n_coordinates))

    @jax.jit
    def both(q):
        band = mesh.newton_band(q, None, 2.5e-9, 0.0)
        r = jnp.cos(jnp.arange(band.shape[0], dtype=q.dtype))
        return (banded.solve_factored(banded.factor(band), r),
                jnp.linalg.solve(banded.to_dense(band), r))  # fmt: skip

    x, x_ref = both(q)
    np.testing.assert_allclose(x, x_ref, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(x_ref))))
