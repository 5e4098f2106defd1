"""The written-out kernels for tiny matrices (`_linalg/small.py`), the closed-form rigid-body
mass blocks of the sparse path, the entrywise Euler-parameter maps and the ANCF strains from
constant shape-function bases — each against the plain formulation it replaces (LAPACK,
the dense mass matrix, E Ḡᵀ, per-point Jacobians): agreement to round-off, a few ulp times
the condition number."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tlismni_jax as tj
from tlismni_jax._linalg import small
from tlismni_jax._model import frames
from tlismni_jax._system import kinematics as kin


@pytest.mark.parametrize("n", [1, 2, 3, 4, 6])
def test_solve_matches_lapack(n):
    """Written out up to UNROLL_MAX = 4, LAPACK above; vector and matrix right-hand sides,
    vmapped (the sweep's use)."""
    rng = np.random.default_rng(n)
    A = rng.standard_normal((5, n, n)) + 0.5 * np.eye(n)
    b = rng.standard_normal((5, n, 2))
    x = jax.jit(jax.vmap(small.solve))(A, b)
    for k in range(5):
        tol = 1e-14 * np.linalg.cond(A[k]) * (1 + np.abs(x[k]).max())
        np.testing.assert_allclose(x[k], np.linalg.solve(A[k], b[k]), rtol=0, atol=tol)
        np.testing.assert_allclose(small.solve(A[k], b[k, :, 0]), x[k, :, 0], rtol=0, atol=tol)


def test_solve_pivots_and_flags_singular_matrices():
    """A zero leading entry needs the row exchange (no pivoting would divide by 0); a
    singular matrix gives non-finite entries, which the loops' finiteness checks catch."""
    P = jnp.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    b = jnp.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(small.solve(P, b), np.linalg.solve(P, b))
    # partial pivoting's purpose: a tiny pivot candidate is passed over
    A = jnp.array([[1e-20, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(small.solve(A, jnp.array([1.0, 2.0])), [1.0, 1.0], rtol=1e-15)
    S = jnp.array([[1.0, 2.0], [2.0, 4.0]])
    assert not np.all(np.isfinite(small.solve(S, jnp.array([1.0, 1.0]))))


def test_solve_gradient_matches_lapack():
    """Reverse mode through the written-out elimination equals that through LAPACK's."""
    rng = np.random.default_rng(3)
    A, b = jnp.asarray(rng.standard_normal((4, 4)) + 2 * np.eye(4)), jnp.ones(4)
    f = lambda solve: jax.grad(lambda A: jnp.sum(solve(A, b) ** 2))(A)  # noqa: E731
    np.testing.assert_allclose(f(small.solve), f(jnp.linalg.solve), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("shapes", [((3, 4), (4, 5)), ((4,), (4, 5)), ((3, 4), (4,)),
                                    ((4,), (4,))])  # fmt: skip
def test_matmul(shapes):
    rng = np.random.default_rng(0)
    a, b = (rng.standard_normal(s) for s in shapes)
    np.testing.assert_allclose(small.matmul(a, b), a @ b, rtol=1e-14, atol=1e-14)


def test_closed_form_small_inverse_and_determinant():
    """The 2 × 2 / 3 × 3 adjugate inverse and determinant (ANCF reference Jacobians, inertia
    tensors) against LAPACK on random matrices: ~10 ulp × the condition."""
    rng = np.random.default_rng(0)
    for n in (2, 3):
        for _ in range(5):
            A = rng.standard_normal((n, n)) + 2 * np.eye(n)
            np.testing.assert_allclose(small.inv(A), np.linalg.inv(A), rtol=0,
                                       atol=1e-13 * np.linalg.cond(A))  # fmt: skip
            np.testing.assert_allclose(small.det(A), np.linalg.det(A), rtol=1e-13)


def test_euler_maps_entrywise_equal_the_matrix_products():
    """A = E Ḡᵀ, A s, 2Eṗ and 2Ḡṗ written entry by entry, for non-unit p too (the inner
    loop's iterates leave the unit sphere)."""
    rng = np.random.default_rng(1)
    F = frames.Frame3D()
    for _ in range(5):
        p, pd, s = (jnp.asarray(rng.standard_normal(k)) for k in (4, 4, 3))
        A = frames.euler_E(p) @ frames.euler_G_bar(p).T
        qb, qdb = jnp.concatenate([jnp.zeros(3), p]), jnp.concatenate([jnp.zeros(3), pd])
        np.testing.assert_allclose(frames.euler_rotation(p), A, atol=1e-14)
        np.testing.assert_allclose(F.point(qb, s), A @ s, atol=1e-14)
        np.testing.assert_allclose(F.angular_velocity(qb, qdb), 2 * frames.euler_E(p) @ pd,
                                   atol=1e-14)  # fmt: skip
        np.testing.assert_allclose(F.body_angular_velocity(qb, qdb),
                                   2 * frames.euler_G_bar(p) @ pd, atol=1e-14)  # fmt: skip


def _tumbling_bar():
    """A 3-D bar with a full (non-diagonal in body axes: rotated box) inertia tensor."""
    b = tj.ModelBuilder(dim=3)
    Q = np.linalg.qr(np.random.default_rng(1).standard_normal((3, 3)))[0]
    bar = b.add_box("bar", size=(0.4, 0.05, 0.02), density=7800.0, position=(0.2, 0.0, 0.0),
                    orientation=jnp.asarray(Q * np.sign(np.linalg.det(Q))))  # fmt: skip
    b.add_spherical(b.ground, bar, point=(0.0, 0.0, 0.0))
    return b.build()


def test_closed_form_rigid_mass_blocks():
    """`mass_solve`'s closed-form Euler block, (4ḠᵀJ̄Ḡ + w∇c∇cᵀ)⁻¹ = ḠᵀJ̄⁻¹Ḡ/(4|p|⁴) +
    ∇c∇cᵀ/(w|∇c|⁴), against the dense shifted mass matrix — at |p| = 1.1, where the
    identities ḠḠᵀ = |p|²I and ḠᵀḠ + ppᵀ = |p|²I still hold; and a planar body's
    diagonal block."""
    model = _tumbling_bar()
    q = model.q0.at[3:].multiply(1.1)
    J = model.bodies.inertia.at[0, 0, 1].add(1e-4).at[0, 1, 0].add(1e-4)  # full tensor
    model = eqx.tree_at(lambda m: m.bodies.inertia, model, J)
    B = jnp.asarray(np.random.default_rng(2).standard_normal((7, 3)))

    @eqx.filter_jit
    def shifted_and_solved(model, q, B):
        Cq = kin.constraint_jacobian(model, q, 0.0)
        shift = model.normalization_shift(q)
        M = model.mass_matrix(q) + shift[0][0] * jnp.outer(Cq[0], Cq[0])
        return M, model.mass_solve(q, B, shift=shift)

    M, X = shifted_and_solved(model, q, B)
    np.testing.assert_allclose(M @ X, B, rtol=0, atol=1e-14 * np.linalg.cond(M))

    @eqx.filter_jit  # one program (eagerly, each operation would compile on its own)
    def shift_parts(model, q):
        return (model.bodies.mass_blocks(q), model.bodies.mass_traces(q),
                kin.constraint_jacobian(model, q, 0.0), model.bodies.normalization_gradients(q))

    # the shift's closed forms: tr M_b from the autodiff mass block, ∇c_b the row of C_q
    blocks, traces, Cq, gradients = shift_parts(model, q)
    np.testing.assert_allclose(traces, np.trace(blocks[0])[None], rtol=1e-14)
    np.testing.assert_array_equal(gradients[0], Cq[0])

    b = tj.ModelBuilder(dim=2)
    link = b.add_box("link", size=(0.3, 0.02), density=2700.0, position=(0.15, 0.0))
    b.add_revolute(b.ground, link, point=(0.0, 0.0))
    planar = b.build()
    B = jnp.asarray(np.random.default_rng(3).standard_normal((3, 2)))
    M, X, traces = eqx.filter_jit(lambda m, B: (m.mass_matrix(m.q0), m.mass_solve(m.q0, B),
                                                 m.bodies.mass_traces(m.q0)))(planar, B)
    np.testing.assert_allclose(M @ X, B, atol=1e-14)
    np.testing.assert_allclose(traces, np.trace(M)[None], rtol=1e-14)


@pytest.mark.parametrize("element", [
    "planar_cable", "beam",
    # the suite's time budget: the 3-D cable and planar beam share these code paths
    pytest.param("cable", marks=pytest.mark.slow),
    pytest.param("planar_beam", marks=pytest.mark.slow),
])  # fmt: skip
def test_strains_from_constant_bases_equal_per_point_jacobians(element):
    """The strains at all quadrature points from the constant shape-function bases
    (`ANCFMesh._strains`) equal those from the per-point Jacobian ∂r/∂X = eᵀ ∂S/∂X
    (`ANCFMesh._J`, by autodiff of the shape functions), for a randomly deformed
    element."""
    model = tj.scenes.flexible_pendulum(1, element)
    mesh = model.meshes[0]
    rng = np.random.default_rng(0)
    e0 = mesh._elements(mesh.e0)[0]
    e = e0 + 0.05 * jnp.asarray(rng.standard_normal(e0.shape))
    l = mesh._element_lengths()[0]
    which = "volume"
    strains = eqx.filter_jit(mesh._strains)(e, e0, l, which)

    @eqx.filter_jit
    def per_point(mesh, e, e0, l, points):
        def at(p):
            X = mesh._local_point(p, l)
            if not mesh.element.fully_parameterized:
                return _cable_strain(mesh, e, e0, X, l)
            F = mesh._J(e, X, l) @ jnp.linalg.inv(mesh._J(e0, X, l))
            return 0.5 * (F.T @ F - jnp.eye(F.shape[0]))

        return jax.vmap(at)(points)

    ref = per_point(mesh, e, e0, l, jnp.asarray(_rule_points(mesh, which)))
    np.testing.assert_allclose(strains, ref, rtol=1e-11, atol=1e-12)


def _rule_points(mesh, which):
    from tlismni_jax._model.ancf import gauss_rule

    el = mesh.element
    return gauss_rule(mesh.quadrature, [0.0] + [-0.5] * el.section_dims,
                      [1.0] + [0.5] * el.section_dims)[0]  # fmt: skip


def _cable_strain(mesh, e, e0, X, l):
    """(ε, k − k₀) at one point from autodiff of the shape functions (the reference)."""

    def kinematics(e):
        d1 = lambda x: mesh._J(e, x, l)[:, 0]  # noqa: E731
        rx, rxx = jax.jvp(d1, (X,), (jnp.ones_like(X),))
        k = rx[0] * rxx[1] - rx[1] * rxx[0] if rx.shape[0] == 2 else jnp.cross(rx, rxx)
        n2 = rx @ rx
        return n2, jnp.atleast_1d(k) / n2**1.5

    (n2, k), (n20, k0) = kinematics(e), kinematics(e0)
    return jnp.concatenate([((n2 - n20) / (2 * n20))[None], k - k0])


def _partition_by_swaps(Cq):
    """The textbook full-pivoting elimination, rows and columns swapped into place (the
    implementation before the masked one; reference for `test_partition_*`)."""
    m, n = Cq.shape
    A, colperm, pivots = np.array(Cq, float), np.arange(n), np.zeros(m)
    for k in range(m):
        sub = np.where(np.arange(m)[:, None] >= k, np.abs(A), -1.0)
        sub = np.where(np.arange(n)[None, :] >= k, sub, -1.0)
        i, j = divmod(int(np.argmax(sub)), n)  # first maximum, row-major
        A[[k, i]] = A[[i, k]]
        A[:, [k, j]] = A[:, [j, k]]
        colperm[[k, j]] = colperm[[j, k]]
        pivot = A[k, k]
        f = np.where(np.arange(m) > k, A[:, k] / (pivot if pivot != 0 else 1.0), 0.0)
        A = A - f[:, None] * A[k][None, :]
        pivots[k] = abs(pivot)
    return colperm[:m], np.sort(colperm[m:]), pivots


def _tie_heavy(rng, m, n):
    """Entries from {-1, 0, 1, 2}: many equal maxima, where the tie-break decides."""
    return rng.choice([-1.0, 0.0, 1.0, 2.0], size=(m, n))


@pytest.mark.parametrize("m, n", [(1, 3), (2, 3), (4, 7), (3, 9), (9, 12)])
def test_partition_equals_the_textbook_elimination(m, n):
    """The masked elimination (no swaps: `dense.full_pivot_partition`) picks the same
    columns in the same order, with the same pivots (to an ulp), as swapping rows and columns
    into place — on random matrices and on matrices full of ties (the first maximum of the
    permuted matrix in row-major order wins, as in the textbook algorithm); vmapped (the
    sweep's use) and, for m = 9, through the `fori_loop` form."""
    from tlismni_jax._linalg import dense

    rng = np.random.default_rng(10 * m + n)
    mats = [rng.standard_normal((m, n)) for _ in range(4)] + [_tie_heavy(rng, m, n)
                                                             for _ in range(12)]  # fmt: skip
    mats.append(np.hstack([np.eye(m), np.eye(m, n - m)]))  # a joint's unit blocks
    batch = jnp.asarray(np.stack(mats))
    dep, ind, piv = jax.jit(jax.vmap(dense.full_pivot_partition))(batch)
    for k, A in enumerate(mats):
        d0, i0, p0 = _partition_by_swaps(A)
        if np.min(p0) == 0:  # rank deficient: the zero pivots' columns are arbitrary
            r = int(np.sum(p0 > 0))
            np.testing.assert_array_equal(dep[k][:r], d0[:r])
            np.testing.assert_allclose(piv[k], p0, rtol=1e-13, atol=1e-15)
            continue
        np.testing.assert_array_equal(dep[k], d0)
        np.testing.assert_array_equal(ind[k], i0)
        # the same arithmetic; XLA may contract a multiply-add (an ulp)
        np.testing.assert_allclose(piv[k], p0, rtol=1e-13, atol=0)


def test_ascending_and_column_mask():
    from tlismni_jax._linalg import dense

    mask = np.array([0, 1, 1, 0, 1, 0, 0, 1], bool)
    np.testing.assert_array_equal(dense.ascending(jnp.asarray(mask), 4), np.nonzero(mask)[0])
    long = np.random.default_rng(0).random(dense.ASCENDING_BY_MASK_MAX + 7) < 0.9  # the sort
    np.testing.assert_array_equal(dense.ascending(jnp.asarray(long), int(long.sum())),
                                  np.nonzero(long)[0])  # fmt: skip
    np.testing.assert_array_equal(dense.column_mask(jnp.array([6, 2]), 8),
                                  np.isin(np.arange(8), [2, 6]))  # fmt: skip
