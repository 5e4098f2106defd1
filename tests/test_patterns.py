"""Structural sparsity patterns (`tlismni_jax._linalg.patterns`) against the numerical
nonzeros of M, C_q and the eq.-5 matrix formed densely (these small models only).

A structural pattern must contain every numerical nonzero at any configuration; we check at
q0 and at a random perturbation of it (which lifts accidental zeros, e.g. of a straight beam).
The patterns are structural supersets: assembled mass entries of a uniform mesh can cancel at
shared nodes (the cable's ±11l/210), and a centred section zeroes the first moments ∫y, ∫z of
the fully parameterized beam; both are kept in the pattern.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_joints_forces import build_zoo2, build_zoo3

import tlismni_jax as tj
from tlismni_jax._linalg import patterns
from tlismni_jax._system import kinematics as kin

MODELS = {
    "rigid_pendulum": lambda: tj.scenes.rigid_pendulum(),
    "beam": lambda: tj.scenes.flexible_pendulum(n_elements=3),
    "planar_cable": lambda: tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable"),
    "cholesky_cable": lambda: tj.scenes.flexible_pendulum(n_elements=3, element="cable",
                                                          cholesky=True),
    "zoo3": lambda: build_zoo3()[0],
    "zoo2": lambda: build_zoo2()[0],
}  # fmt: skip


@eqx.filter_jit
def dense_matrices(model, q):
    return model.mass_matrix(q), kin.constraint_jacobian(model, q, jnp.asarray(0.3, q.dtype))


def dense_nonzeros(A):
    r, c = np.nonzero(np.abs(np.asarray(A)) > 0)
    return r, c


@pytest.mark.parametrize("name", list(MODELS))
def test_patterns_contain_numerical_nonzeros(name):
    model = MODELS[name]()
    M_p, C_p = patterns.mass_pattern(model), patterns.constraint_pattern(model)
    A_p = patterns.augmented_pattern(model)
    n, m = model.n_coordinates, model.n_constraints
    assert M_p.shape == (n, n) and C_p.shape == (m, n) and A_p.shape == (n + m, n + m)
    assert A_p.nnz == M_p.nnz + 2 * C_p.nnz
    rng = np.random.default_rng(0)
    for q in (model.q0, model.q0 + 1e-2 * jnp.asarray(rng.standard_normal(n))):
        M, Cq = dense_matrices(model, q)
        assert np.all(M_p.contains(*dense_nonzeros(M))), "M"
        assert np.all(C_p.contains(*dense_nonzeros(Cq))), "C_q"
        A = np.block([[np.asarray(M), np.asarray(Cq).T], [np.asarray(Cq), np.zeros((m, m))]])
        assert np.all(A_p.contains(*dense_nonzeros(A))), "eq. 5"


def test_mesh_mass_pattern_is_banded_and_linear_in_elements():
    """M = m ⊗ I: each of the d directions couples the 2·slots nodal unknowns of an element,
    shared nodes overlapping — (n_el·(2s)² − (n_el − 1)·s²)·d entries."""
    def free_cable(n_el, cholesky=False):
        # M's pattern is the mesh's: unconstrained and unprojected (nothing to compile)
        b = tj.ModelBuilder(dim=3)
        b.add_beam("cable", element="cable", n_elements=n_el, length=0.4, width=0.02,
                   height=0.02, density=7800.0, young=2e7, cholesky=cholesky)  # fmt: skip
        return b.build(project=False)

    for n_el in (2, 9):
        s, d = 2, 3
        assert patterns.mass_pattern(free_cable(n_el)).nnz == \
            (n_el * (2 * s) ** 2 - (n_el - 1) * s**2) * d  # fmt: skip
    chol = free_cable(2, cholesky=True)
    assert patterns.mass_pattern(chol).nnz == chol.n_coordinates


def test_pattern_rejects_out_of_range_entries():
    with pytest.raises(ValueError, match="outside"):
        patterns.Pattern.from_pairs((2, 2), [0, 2], [0, 0])


# ---- static index patterns as slices (`_misc.take_rows`, `_misc.add_rows`) ---------------------

INDEX_CASES = [
    np.arange(3, 9),  # a mesh's block of q
    np.arange(20),  # the whole vector
    np.arange(2, 18, 3),  # evenly spaced
    np.array([5]),
    np.array([[4, 5, 6, 7]]),  # one joint's body coordinates
    np.array([[0, 1], [1, 2], [2, 3]]),  # a chain of elements' nodes
    np.array([[0, 1, 2, 3], [7, 8, 9, 10], [14, 15, 16, 17]]),  # evenly spaced bodies
    np.array([[0, 1], [3, 2]]),  # no pattern: gathered
    np.array([1, 3, 4]),  # no pattern: gathered
    np.array([[2, 3], [2, 3]]),  # a repeated row: gathered
]


@pytest.mark.parametrize("index", INDEX_CASES, ids=lambda i: str(i.tolist()))
def test_take_and_add_rows_equal_gather_and_scatter(index):
    """The slice forms are exact rewrites of `x[index]` and `x.at[index].add/set` (bitwise
    equal), and so are their derivatives (`jax.vjp`: the transpose of a slice is a pad, of
    a gather a scatter-add)."""
    from tlismni_jax._misc import add_rows, take_rows

    x = jnp.asarray(np.random.default_rng(0).normal(size=(20, 2)))
    out, pull = jax.vjp(lambda x: take_rows(x, index), x)
    ref, pull_ref = jax.vjp(lambda x: x[index], x)
    np.testing.assert_array_equal(out, ref)
    ct = jnp.asarray(np.random.default_rng(1).normal(size=ref.shape))
    np.testing.assert_array_equal(pull(ct)[0], pull_ref(ct)[0])
    if len(np.unique(index)) == index.size:  # (repeated indices: `.set` is ill-defined)
        v = jnp.asarray(np.random.default_rng(2).normal(size=index.shape + (2,)))
        np.testing.assert_array_equal(add_rows(x, index, v), x.at[index].add(v))
        np.testing.assert_array_equal(add_rows(x, index, v, set_=True), x.at[index].set(v))
