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
