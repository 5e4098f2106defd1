"""The banded Cholesky kernel and the range-space eq.-5 solver against dense LAPACK
(reference: `jnp.linalg.cholesky` / `jnp.linalg.solve`; agreement to round-off, ≤ 1e-12
relative for these well-conditioned matrices).

The kernels and their references run inside one `jax.jit` per test (as the drivers run
them): called eagerly, every operation of a kernel would compile on its own."""

from __future__ import annotations

import functools

import equinox as eqx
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


@functools.partial(jax.jit, static_argnums=1)
def _factor_and_solves(A, b, r):
    L = banded.cholesky(banded.to_band(A, b))
    return (L, banded.to_band(jnp.linalg.cholesky(A), b), banded.solve(L, r),
            jnp.linalg.solve(A, r), banded.solve(L, r[:, 0]), jnp.linalg.solve(A, r[:, 0]))


@pytest.mark.parametrize("n, b", [(1, 0), (5, 0), (6, 1), (17, 3), (40, 7)])
def test_factor_and_solve_match_dense(n, b):
    A = random_spd_band(n, b)
    r = jnp.asarray(np.random.default_rng(1).standard_normal((n, 3)))
    L, L_ref, x, x_ref, x0, x0_ref = _factor_and_solves(A, b, r)
    np.testing.assert_allclose(L, L_ref, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(x, x_ref, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(x0, x0_ref, rtol=1e-11, atol=1e-12)


def test_mesh_mass_matrix_factor_and_vmap_and_grad():
    """The cable mesh's scalar mass matrix (half-bandwidth 2·slots − 1 = 3): the solve equals
    the dense one, vmaps over right-hand sides and differentiates like it."""
    mesh = tj.scenes.flexible_pendulum(n_elements=6, element="planar_cable").meshes[0]
    m = mesh.mass_scalar()
    np.testing.assert_allclose(m, m.T, atol=0)
    r = np.linspace(-1.0, 1.0, m.shape[0])
    R = np.stack([r, r**2, np.cos(r)])

    @jax.jit
    def banded_and_dense(m, r, R):
        band = banded.to_band(m, 3)
        solve = lambda band, r: banded.solve(banded.cholesky(band), r)  # noqa: E731
        return (
            (solve(band, r), jnp.linalg.solve(m, r)),
            (jax.vmap(solve, in_axes=(None, 0))(band, R), jnp.linalg.solve(m, R.T).T),
            (jax.grad(lambda s: jnp.sum(solve(s * band, r) ** 2))(1.0),
             jax.grad(lambda s: jnp.sum(jnp.linalg.solve(s * m, r) ** 2))(1.0)),
        )  # fmt: skip

    for ours, dense in banded_and_dense(m, r, R):  # solve, vmap over right-hand sides, grad
        np.testing.assert_allclose(ours, dense, rtol=1e-10)


def test_range_space_solve_matches_dense_augmented():
    n, m = 12, 3
    A = random_spd_band(n, 2)
    rng = np.random.default_rng(2)
    Cq = jnp.asarray(rng.standard_normal((m, n)))
    rq, rc = jnp.asarray(rng.standard_normal(n)), jnp.asarray(rng.standard_normal(m))

    @jax.jit
    def solves(A, Cq, rq, rc):
        L = banded.cholesky(banded.to_band(A, 2))
        mass_solve = lambda B: banded.solve(L, B)  # noqa: E731
        return (range_space.solve_augmented(mass_solve, Cq, rq, rc),
                tj._linalg.dense.solve_augmented(A, Cq, rq, rc),
                range_space.solve_augmented(mass_solve, Cq[:0], rq, rc[:0]),
                jnp.linalg.solve(A, rq))  # fmt: skip

    (x, mu), (x_ref, mu_ref), (x0, mu0), x0_ref = solves(A, Cq, rq, rc)
    np.testing.assert_allclose(x, x_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(mu, mu_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(x0, x0_ref, rtol=1e-10)
    assert mu0.shape == (0,)


# Slow (the suite's 15-minute budget): in CI the sparse path's trajectory is compared with
# the dense one's in test_gradient_through_the_sparse_path_equals_the_dense_one (loss and
# gradient of the planar cable), and runs in test_factor_once_gives_the_numbers_of_refactoring.
@pytest.mark.slow
@pytest.mark.parametrize("element, cholesky", [
    ("planar_cable", False), ("cable", True), ("beam", False),
])  # fmt: skip
def test_sparse_path_matches_dense_path(element, cholesky):
    """TLISMNI(linear_solver=tj.RangeSpace()) — eq. 5 by the range-space method with the
    banded mesh mass factor — gives the dense path's trajectory to round-off."""
    model = tj.scenes.flexible_pendulum(n_elements=3, element=element, cholesky=cholesky)
    dt = 1e-4 if element == "beam" else 2.5e-4
    runs = [tj.simulate(model, tj.TLISMNI(linear_solver=s), 0.0, 20 * dt, dt)
            for s in (tj.Dense(), tj.RangeSpace())]  # fmt: skip
    scale = float(jnp.max(jnp.abs(runs[0].qdd)))
    np.testing.assert_allclose(runs[1].q, runs[0].q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(runs[1].qdd, runs[0].qdd, rtol=0, atol=1e-9 * scale)
    direct = model.mass_solve(model.q0, jnp.ones(model.n_coordinates))
    np.testing.assert_allclose(model.mass_matrix(model.q0) @ direct, 1.0, rtol=1e-9)


def test_sparse_path_shifts_euler_parameter_blocks():
    """3-D bodies: M's Euler-parameter block is singular; the sparse path solves with
    M_b + w ∇c∇cᵀ of the normalization row and the matching right-hand side, which leaves
    eq. 5's solution unchanged — the seed's 3-D pendulum runs as on the dense path (to
    round-off amplified by the outer loop's 1e-8 tolerance; measured 1e-15)."""
    model = tj.scenes.rigid_pendulum()
    runs = [tj.simulate(model, tj.TLISMNI(linear_solver=s), 0.0, 0.05, 1e-3)
            for s in (tj.Dense(), tj.RangeSpace())]  # fmt: skip
    np.testing.assert_allclose(runs[1].q, runs[0].q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(runs[1].lam, runs[0].lam, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="normalization_shift"):
        model.mass_solve(model.q0, jnp.ones(model.n_coordinates))
    with pytest.raises(ValueError, match=r"Auto\(\), Dense\(\) or RangeSpace\(\)"):
        tj.TLISMNI(linear_solver="lu")


def test_triangular_halves_and_band_storage_match_dense():
    """`solve_lower`/`solve_upper` are L⁻¹ and L⁻ᵀ, `matmul_upper` is Lᵀ,
    `matmul_symmetric` is A, `from_band` inverts `to_band` — against dense algebra, to
    round-off."""
    A = random_spd_band(23, 3, seed=4)
    r = jnp.asarray(np.random.default_rng(5).standard_normal((23, 2)))

    @jax.jit
    def halves(A, r):
        L = banded.cholesky(banded.to_band(A, 3))
        Ld = banded.from_band(L)
        return L, Ld, banded.to_band(Ld, 3), (
            (banded.solve_lower(L, r), jnp.linalg.solve(Ld, r), 1e-12),
            (banded.solve_upper(L, r), jnp.linalg.solve(Ld.T, r), 1e-12),
            (banded.matmul_upper(L, r), Ld.T @ r, 1e-13),
            (banded.matmul_symmetric(banded.to_band(A, 3), r), A @ r, 1e-13),
            (banded.matmul_symmetric(banded.to_band(A, 3), r[:, 0]), A @ r[:, 0], 1e-13),
            (banded.solve_upper(L, banded.matmul_upper(L, r[:, 0])), r[:, 0], 1e-12))

    L, Ld, L_again, pairs = halves(A, r)
    np.testing.assert_allclose(Ld @ Ld.T, A, rtol=0, atol=1e-13 * float(jnp.max(A)))
    np.testing.assert_array_equal(L_again, L)
    for ours, ref, rtol in pairs:
        np.testing.assert_allclose(ours, ref, rtol=float(rtol))


def test_reverse_mode_constraint_jacobian_equals_forward_mode():
    """With m = 2 constraints against n = 16 coordinates C_q comes from m reverse passes;
    it is the same matrix as n forward passes (jax.jacfwd), to round-off."""
    from tlismni_jax._system import kinematics

    model = tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable", cholesky=True)
    q = model.q0 + 1e-2 * jnp.sin(jnp.arange(model.n_coordinates))
    both = jax.jit(lambda m, q: (kinematics.constraints_and_jacobian(m, q, 0.0),
                                 (m.constraints(q, 0.0), jax.jacfwd(m.constraints)(q, 0.0))))
    (C, Cq), (C_ref, Cq_fwd) = both(model, q)
    assert Cq.shape == (2, 16)
    np.testing.assert_allclose(Cq, Cq_fwd, rtol=0, atol=1e-15)
    np.testing.assert_allclose(C, C_ref, rtol=0, atol=0)


def test_auto_is_sparse_and_explicit_choices_are_kept():
    """`Auto` takes the sparse path for every model, alone or in a batch; an explicit
    choice is kept by `linear_solver_for` and `for_batch`."""
    auto = tj.TLISMNI()
    small = tj.scenes.flexible_pendulum(n_elements=1, element="planar_cable")  # n = 8
    big = tj.scenes.flexible_pendulum(n_elements=16, element="planar_cable")  # n = 68
    rigid = tj.scenes.rigid_pendulum()
    for model in (small, big, rigid):
        assert auto.linear_solver_for(model) == tj.RangeSpace()
        assert auto.for_batch(model).linear_solver == tj.RangeSpace()
    assert tj.TLISMNI(linear_solver=tj.Dense()).for_batch(rigid).linear_solver == tj.Dense()
    assert tj.TLISMNI(linear_solver=tj.Dense()).linear_solver_for(big) == tj.Dense()
    assert tj.TLISMNI(linear_solver=tj.RangeSpace()).linear_solver_for(small) == tj.RangeSpace()


# Slow: two programs for an option's equivalence; the default (factor once) runs in every
# sparse-path test, and test_factor_is_the_inverse_up_to_dense_max... checks the factor's form.
@pytest.mark.slow
def test_factor_once_gives_the_numbers_of_refactoring():
    """`reuse_factorization` (the default) factors the mesh mass matrix at init and carries
    the factor in the state; refactoring in every solve gives the same trajectory (the same
    arithmetic, so to the last bits up to XLA's fusion choices)."""
    model = tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable")
    runs = [tj.simulate(model, tj.TLISMNI(linear_solver=tj.RangeSpace(), reuse_factorization=r),
                        0.0, 5e-3, 2.5e-4) for r in (True, False)]  # fmt: skip
    np.testing.assert_allclose(runs[0].q, runs[1].q, rtol=0, atol=1e-15)
    state, _ = tj.TLISMNI(linear_solver=tj.RangeSpace()).init(model, 0.0)
    k = model.meshes[0].n_scalar  # 8 rows: the factor is the dense inverse (banded.DENSE_MAX)
    assert len(state.factors) == 1 and state.factors[0].shape == (k, k)
    assert tj.TLISMNI(linear_solver=tj.Dense()).init(model, 0.0)[0].factors == ()


@pytest.mark.parametrize("n, b", [(8, 3), (64, 3), (65, 3)])
def test_factor_is_the_inverse_up_to_dense_max_and_the_band_factor_above(n, b):
    """`banded.factor` + `solve_factored`: the dense inverse for ≤ DENSE_MAX rows, the
    chunked factor above; both solve as LAPACK's dense solve, to round-off (the test
    matrices' condition number is ~3)."""
    A = random_spd_band(n, b, seed=n)
    r = jnp.asarray(np.random.default_rng(2).standard_normal((n, 3)))

    @jax.jit
    def factored_and_dense(A, r):
        F = banded.factor(banded.to_band(A, b))
        return F, banded.solve_factored(F, r), jnp.linalg.solve(A, r)

    F, x, x_ref = factored_and_dense(A, r)
    if n <= banded.DENSE_MAX:
        assert F.shape == (n, n)
    else:
        assert isinstance(F, banded.BlockFactor) and F.n == n
    np.testing.assert_allclose(x, x_ref, rtol=1e-12, atol=1e-13)


@jax.jit
def _cholesky_inverses(A, B):
    from tlismni_jax._linalg import dense

    return dense.cholesky_inverse(A), dense.cholesky_inverse(B)


def test_cholesky_inverse_is_the_inverse_of_lapacks_factor():
    """`dense.cholesky_inverse` (our LAPACK-free kernel) against NumPy's Cholesky factor
    inverted (reference: LAPACK potrf, then inv): to round-off on a matrix of condition
    number ~3e4 (relative 1e-10 leaves 3e4 × ε a margin of 1e2); exactly lower triangular;
    non-finite for a matrix that is not positive definite, as the loops' checks expect."""
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.standard_normal((16, 16)))
    A = Q @ np.diag(np.logspace(0, 4.5, 16)) @ Q.T
    indefinite = A - 2.0 * np.eye(16)  # its smallest eigenvalue is 1 - 2
    X, Y = _cholesky_inverses(jnp.asarray(A), jnp.asarray(indefinite))
    ref = np.linalg.inv(np.linalg.cholesky(A))
    np.testing.assert_allclose(X, ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
    assert np.all(np.triu(np.asarray(X), 1) == 0)
    np.testing.assert_allclose(X.T @ X @ A, np.eye(16), atol=1e-9)
    assert not np.all(np.isfinite(Y))


def test_dense_inverse_of_an_ancf_mass_matrix_solves_as_back_substitution():
    """The 8-element planar cable's scalar mass matrix (18 rows, condition number 3.2e5:
    the slope coordinates' masses scale as l²): its explicit inverse and the band
    substitutions give the same solution to 6e-16 relative (measured), bounded here at
    1e-14 — the inverse loses nothing measurable."""
    m = tj.scenes.flexible_pendulum(n_elements=8, element="planar_cable").meshes[0]
    r = jnp.asarray(np.random.default_rng(3).standard_normal((m.n_scalar, 3)))

    @eqx.filter_jit
    def inverse_and_band(m, r):
        return (banded.solve_factored(banded.factor(m.mass_band()), r),
                banded.solve(banded.cholesky(m.mass_band()), r))  # fmt: skip

    x_inv, x_band = inverse_and_band(m, r)
    np.testing.assert_allclose(x_inv, x_band, rtol=0, atol=1e-14 * float(jnp.max(jnp.abs(x_band))))


def _shapes(jaxpr):
    """Every intermediate shape of a jaxpr, sub-jaxprs (loops, conds, calls) included."""
    from jax.extend import core

    for eqn in jaxpr.eqns:
        yield from (v.aval.shape for v in eqn.outvars if hasattr(v.aval, "shape"))
        for p in eqn.params.values():
            for sub in p if isinstance(p, (tuple, list)) else (p,):
                if isinstance(sub, core.ClosedJaxpr):
                    yield from _shapes(sub.jaxpr)
                elif isinstance(sub, core.Jaxpr):
                    yield from _shapes(sub)


def test_no_n_by_n_array_in_a_sparse_step_of_a_256_element_beam():
    """Issue 5's structural test: in the jaxpr of one sparse-path step (and of `init`) of a
    256-element fully parameterized 3-D beam (n = 3084) no intermediate is n × n: none has
    two axes of n/2 or more, nor one of n²/2 or more (a flattened one). The dense path's
    jaxpr, traced the same way, has its n × n mass matrix — the check can fail. The default
    outer loop takes Newton on this traced mesh, whose element Hessians at the quadrature
    points (n_el × 45 × 9 × 9 × 3 × 3) grow with the mesh, O(n), yet hold more entries than
    n²/2 at this size: counting entries alone would flag them. (Tracing only: nothing is
    compiled or run.)"""
    model = tj.scenes.flexible_pendulum(n_elements=256, element="beam")
    n = model.n_coordinates
    assert n == 3084

    def big_shapes(linear_solver):
        solver = tj.TLISMNI(linear_solver=linear_solver)
        init = jax.make_jaxpr(lambda m: solver.init(m, 0.0))(model)
        state = jax.eval_shape(lambda m: solver.init(m, 0.0)[0], model)
        step = jax.make_jaxpr(lambda m, s: solver.step(m, s, 1e-5))(model, state)
        shapes = set(_shapes(init.jaxpr)) | set(_shapes(step.jaxpr))
        # (n − m) × n counts too
        return {s for s in shapes
                if sum(d >= n / 2 for d in s) >= 2 or any(d >= n * n / 2 for d in s)}

    assert big_shapes(tj.RangeSpace()) == set()
    assert (n, n) in big_shapes(tj.Dense())


# Slow: two gradient programs. The sparse path, the default, is held to finite differences in
# CI by tests/test_gradients.py; the dense path's forward run by
# test_sparse_path_shifts_euler_parameter_blocks above.
@pytest.mark.slow
def test_gradient_through_the_sparse_path_equals_the_dense_one():
    """Reverse mode through sparse-path steps (implicit differentiation of the loops, then the
    banded scans and the factor computed at init) gives the dense path's gradient with
    respect to E and ρ of a 2-element planar cable, to round-off amplified by the loops' 1e-8
    tolerances. The sparse path is the default, so test_gradients.py checks it against
    finite differences; this holds the dense path to it."""

    def loss(p, linear_solver):
        model = tj.scenes.flexible_pendulum(n_elements=2, element="planar_cable", young=p[0],
                                            density=p[1])  # fmt: skip
        sol = tj.simulate(model, tj.TLISMNI(linear_solver=linear_solver), 0.0, 2e-3, 5e-4)
        return jnp.sum(sol.q[-1] ** 2) + 1e-6 * jnp.sum(sol.lam[-1] ** 2)

    p = jnp.array([2e7, 7800.0])
    paths = {"dense": tj.Dense(), "sparse": tj.RangeSpace()}
    out = {s: jax.jit(jax.value_and_grad(loss), static_argnums=1)(p, paths[s])
           for s in ("dense", "sparse")}  # fmt: skip
    # The forward runs: the same trajectory to round-off (the final state and multipliers).
    np.testing.assert_allclose(out["sparse"][0], out["dense"][0], rtol=1e-12)
    g = {s: v[1] for s, v in out.items()}
    np.testing.assert_allclose(g["sparse"], g["dense"], rtol=1e-7)
    assert np.all(np.abs(np.asarray(g["dense"])) > 0)
