"""Small shared helpers: static index arrays, dtype-aware tolerances, concreteness tests."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


class Index:
    """A read-only NumPy integer array that can live in a `static=True` equinox field.

    Topology (which coordinates a body, joint or force touches) is fixed when the model is
    built. It must never become a traced value, so it is stored as NumPy data and hashed by
    value; `jax.jit` then treats two models with the same topology as the same program.
    """

    __slots__ = ("array", "_hash")

    def __init__(self, array):
        a = np.array(array, dtype=np.int32)
        a.flags.writeable = False
        self.array = a
        self._hash = hash((a.shape, a.tobytes()))

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return (
            isinstance(other, Index)
            and self.array.shape == other.array.shape
            and bool(np.all(self.array == other.array))
        )

    def __len__(self):
        return len(self.array)

    def __repr__(self):
        return f"Index({self.array.tolist()})"


def is_concrete(*xs) -> bool:
    """True when none of the leaves of `xs` is a tracer (we are outside jit/vmap/grad)."""
    leaves = jax.tree_util.tree_leaves(xs)
    return not any(isinstance(x, jax.core.Tracer) for x in leaves)


def default_float():
    """float64 when JAX has x64 enabled (tlismni_jax enables it on import), else float32."""
    return jnp.result_type(float)


def tol_floor(dtype, tol, factor=10.0):
    """A tolerance no tighter than `factor` ulps of `dtype`: float32 runs never ask for
    convergence below round-off."""
    eps = float(jnp.finfo(dtype).eps)
    return max(float(tol), factor * eps)


def take_rows(x, index):
    """`x[index]` for a static NumPy integer array `index` (1-D, or 2-D of k columns giving
    `(len, k, ...)`), as slices where `index` (each column) counts up by one.

    A gather of constant indices stays a gather in XLA, and its gradient a scatter-add, which
    XLA:CPU runs row by row; under `vmap` (a sweep's members) the gather is repeated per
    member. Contiguous rows — a mesh's block of q, a chain of elements' nodes — are slices,
    whose gradient is a pad: both vectorize. Other patterns gather."""
    index = np.asarray(index)

    def run(col):
        return col.size > 0 and bool(np.all(np.diff(col) == 1))

    if index.ndim == 1 and run(index):
        start = int(index[0])
        return x if (start, index.size) == (0, x.shape[0]) else x[start:start + index.size]
    if index.ndim == 2 and all(run(c) for c in index.T):
        n = index.shape[0]
        return jnp.stack([x[int(c[0]):int(c[0]) + n] for c in index.T], axis=1)
    return x[index]
