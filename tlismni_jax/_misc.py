"""Small shared helpers: static index arrays, dtype-aware tolerances, concreteness tests."""

from __future__ import annotations

import weakref

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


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

    def __program_key__(self):
        """What a compiled program depends on (`_programs`; the hash is salted per process)."""
        return self.array

    def __repr__(self):
        return f"Index({self.array.tolist()})"


def is_concrete(*xs) -> bool:
    """True when none of the leaves of `xs` is a tracer (we are outside jit/vmap/grad)."""
    leaves = jax.tree_util.tree_leaves(xs)
    return not any(isinstance(x, jax.core.Tracer) for x in leaves)


def array_namespace(*xs):
    """NumPy when every leaf of `xs` is concrete, `jax.numpy` under a trace. For arithmetic
    outside compiled programs (building a model): executed op by op, each `jax.numpy`
    operation compiles a program of its own per shape, a few hundredths of a second each
    even when JAX's persistent cache holds it."""
    return np if is_concrete(xs) else jnp


def on_device(tree):
    """`tree` with its NumPy array leaves put on the default device (`jax.device_put`, which
    compiles nothing, where `jnp.asarray` compiles a program per dtype and shape)."""
    return jax.tree.map(
        lambda x: jax.device_put(x) if isinstance(x, (np.ndarray, np.generic)) else x, tree)


class IdentityMemo:
    """Values remembered by an object's identity (and a key), for immutable objects such as
    equinox Modules. Each entry holds a weak reference to its object, so a reused `id()` of
    a collected object never matches; beyond `size` entries the least recently used go."""

    def __init__(self, size: int):
        self._entries: dict = {}
        self._size = size

    def get(self, obj, key=()):
        """The value put for `obj` under `key`, or None."""
        hit = self._entries.pop((id(obj), key), None)
        if hit is None or hit[0]() is not obj:
            return None
        self._entries[id(obj), key] = hit  # (now the most recently used)
        return hit[1]

    def put(self, obj, value, key=()):
        self._entries[id(obj), key] = (weakref.ref(obj), value)
        while len(self._entries) > self._size:
            self._entries.pop(next(iter(self._entries)))
        return value


def default_float():
    """float64 when JAX has x64 enabled (tlismni_jax enables it on import), else float32."""
    return jnp.result_type(float)


def tol_floor(dtype, tol, factor=10.0):
    """A tolerance no tighter than `factor` ulps of `dtype`: float32 runs never ask for
    convergence below round-off."""
    eps = float(jnp.finfo(dtype).eps)
    return max(float(tol), factor * eps)


def _slices(index):
    """`index` (a static 1-D or 2-D integer array) as slices: a list of
    `(axis-1 position or None, start, stop, step)` whose results, stacked along axis 1 (2-D)
    or taken alone (1-D), give `x[index]`; None where `index` is no such pattern."""
    index = np.asarray(index)
    if index.size == 0 or index.ndim not in (1, 2):
        return None
    if index.ndim == 1:
        d = np.diff(index)
        if index.size == 1 or (d[0] > 0 and np.all(d == d[0])):
            step = int(d[0]) if index.size > 1 else 1
            return [(None, int(index[0]), int(index[-1]) + 1, step)]
        return None
    r, c = index.shape
    if r == 1 and (c == 1 or np.all(np.diff(index[0]) == 1)):  # one row, contiguous
        return [("row", int(index[0, 0]), int(index[0, -1]) + 1, 1)]
    d = np.diff(index, axis=0)
    if d[0, 0] > 0 and np.all(d == d[0, 0]):  # every column steps alike: c strided slices
        step = int(d[0, 0])
        return [(j, int(index[0, j]), int(index[-1, j]) + 1, step) for j in range(c)]
    return None


def take_rows(x, index):
    """`x[index]` for a static NumPy integer array `index` (1-D, or 2-D giving
    `(r, c, ...)`), as slices of `x` where `index` is an evenly spaced run (1-D), one
    contiguous row, or columns that step alike (2-D: a chain of elements' nodes, joints
    between evenly spaced bodies).

    A gather of constant indices stays a gather in XLA, and its gradient and Jacobian a
    scatter-add, which XLA:CPU runs element by element; under `vmap` (a sweep's members)
    it is repeated per member. Slices and their transposes (pads) vectorize across the
    batch, so a sweep runs faster with them (single runs are unchanged). Other patterns
    gather."""
    plan = _slices(index)
    if plan is None:
        return x[np.asarray(index)]
    if plan[0][0] is None:
        _, a, b, step = plan[0]
        return x if (a, b, step) == (0, x.shape[0], 1) else x[a:b:step]
    if plan[0][0] == "row":
        _, a, b, _ = plan[0]
        return x[a:b][None]
    return jnp.stack([x[a:b:step] for _, a, b, step in plan], axis=1)


def add_rows(x, index, values, *, set_=False):
    """`x.at[index].add(values)` (or `.set` with `set_=True`) for a static `index`, as a
    slice update where `index`, flattened, is one contiguous run (a mesh's block of q, the
    rows of consecutive bodies); `values` has `index`'s shape in front (see `take_rows`)."""
    index = np.asarray(index)
    flat = index.reshape(-1)
    plan = _slices(flat)
    if plan is None or plan[0][3] != 1:
        return x.at[index].set(values) if set_ else x.at[index].add(values)
    values = jnp.reshape(values, (flat.size,) + jnp.shape(values)[index.ndim:])
    _, a, b, _ = plan[0]
    if (a, b) == (0, x.shape[0]):
        return jnp.broadcast_to(values, x.shape).astype(x.dtype) if set_ else x + values
    return x.at[a:b].set(values) if set_ else x.at[a:b].add(values)


def rarely(pred, fn, otherwise):
    """`fn()` where `pred` holds, else `otherwise`: `lax.cond` for a branch that is rarely
    taken, written as a `while` loop of at most one trip. Alone they are the same; under
    `vmap` (the members of a sweep) `cond` becomes `select` and runs `fn` for every member at
    every call, while the loop runs it only when some member's `pred` holds."""
    return lax.while_loop(lambda c: c[0], lambda c: (jnp.zeros_like(c[0]), fn()),
                          (pred, otherwise))[1]  # fmt: skip
