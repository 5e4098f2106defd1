"""Sparsity patterns of the TLISMNI systems from the model's structure (section 5, item 1).

Every matrix of the two loops has a pattern fixed by the topology: which coordinates each rigid
body, mesh element and joint touches. The patterns are computed here once, on the host, from
the builder's static index arrays (`Index`) — as NumPy (row, col) arrays, never by forming a
dense n × n matrix — so that a sparse solver can analyse them at model build time:

- `mass_pattern`: M. A rigid body couples its own coordinates; a mesh element couples, for each
  spatial direction k, the k-components of its nodal vectors (M = m ⊗ I, m the scalar
  element mass matrix); a mesh in Cholesky coordinates has M = I on its block.
- `constraint_pattern`: C_q. Each joint's equations touch the coordinates of its two bodies
  (or nodes), excluding the ground; the Euler-parameter normalization of a 3-D body touches
  that body. On a mesh in Cholesky coordinates a node's physical coordinates depend on all
  later stored ones (`_cholesky_reach`), so its joints' rows fill in.
- `augmented_pattern`: the eq.-5 matrix [[M, C_qᵀ], [C_q, 0]].

Patterns are structural: they contain every entry that can be nonzero for some parameter
values and configurations (a superset of the numerical nonzeros at any one q).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Pattern:
    """A sparsity pattern: sorted, unique (row, col) pairs of a `shape` matrix."""

    shape: tuple[int, int]
    rows: np.ndarray
    cols: np.ndarray

    @classmethod
    def from_pairs(cls, shape, rows, cols):
        rows = np.asarray(rows, np.int64).reshape(-1)
        cols = np.asarray(cols, np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= shape[0] or cols.min() < 0
                          or cols.max() >= shape[1]):  # fmt: skip
            raise ValueError(f"pattern entries fall outside the {shape} matrix.")
        key = np.unique(rows * shape[1] + cols)
        return cls(tuple(shape), key // shape[1], key % shape[1])

    @property
    def nnz(self) -> int:
        return int(self.rows.size)

    @property
    def density(self) -> float:
        return self.nnz / max(1, self.shape[0] * self.shape[1])

    def contains(self, rows, cols) -> np.ndarray:
        """Whether each (row, col) pair is in the pattern."""
        key = np.asarray(rows, np.int64) * self.shape[1] + np.asarray(cols, np.int64)
        mine = self.rows * self.shape[1] + self.cols
        return np.isin(key, mine)


def _blocks(groups):
    """(rows, cols) of the dense blocks idx × idx for each index vector in `groups`."""
    rows, cols = [], []
    for idx in groups:
        idx = np.asarray(idx).reshape(-1)
        rows.append(np.repeat(idx, idx.size))
        cols.append(np.tile(idx, idx.size))
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rows), np.concatenate(cols)


def mass_pattern(model) -> Pattern:
    """The pattern of M (n × n)."""
    n = model.n_coordinates
    body_rows, body_cols = _blocks([] if model.bodies is None else model.bodies.index.array)
    rows, cols = [body_rows], [body_cols]
    for mesh in model.meshes:
        index = mesh.index.array  # (nodes, slots·d)
        if mesh.cholesky:  # M = I on the block
            rows.append(index.reshape(-1))
            cols.append(index.reshape(-1))
            continue
        d, k = mesh.element.dim, mesh.element.slots
        # per element: its 2·slots nodal unknowns in each direction, (n_el, 2·slots, d)
        el = index.reshape(-1, k, d)[mesh.connectivity.array].reshape(-1, 2 * k, d)
        shape = (el.shape[0], 2 * k, 2 * k, d)
        rows.append(np.broadcast_to(el[:, :, None, :], shape).reshape(-1))
        cols.append(np.broadcast_to(el[:, None, :, :], shape).reshape(-1))
    return Pattern.from_pairs((n, n), np.concatenate(rows), np.concatenate(cols))


def _cholesky_reach(model):
    """{coordinate: the stored coordinates it depends on} for meshes in Cholesky coordinates.

    Joints act on the physical nodal coordinates e = (L⁻ᵀ ⊗ I) p; L⁻ᵀ is upper triangular (and
    structurally full above the diagonal for a banded L), so the k-component of scalar unknown
    a depends on the k-components of every scalar unknown b ≥ a — the price of M = I."""
    reach = {}
    for mesh in model.meshes:
        if not mesh.cholesky:
            continue
        d = mesh.element.dim
        per_dir = mesh.index.array.reshape(-1, d)  # (nodes·slots, d), scalar unknown order
        for a in range(per_dir.shape[0]):
            for k in range(d):
                reach[int(per_dir[a, k])] = per_dir[a:, k]
    return reach


def constraint_pattern(model) -> Pattern:
    """The pattern of C_q (m × n); ground coordinates (index ≥ n) are dropped."""
    n, m = model.n_coordinates, model.n_constraints
    reach = _cholesky_reach(model)
    rows, cols = [], []
    row = 0
    if model.bodies is not None and model.bodies.n_constraints:
        for idx in model.bodies.index.array:  # one normalization equation per 3-D body
            rows.append(np.full(idx.size, row))
            cols.append(idx)
            row += 1
    for joint in model.joints:
        k = joint.n_equations
        for qi, qj in zip(joint.index_i.array, joint.index_j.array):
            touched = np.concatenate([np.ravel(qi), np.ravel(qj)])
            touched = touched[touched < n]
            if reach:
                touched = np.unique(np.concatenate(
                    [touched] + [reach[int(i)] for i in touched if int(i) in reach]))
            rows.append(np.repeat(np.arange(row, row + k), touched.size))
            cols.append(np.tile(touched, k))
            row += k
    if row != model.n_all_constraints:
        raise ValueError(f"internal: {row} constraint rows counted, the model has "
                         f"{model.n_all_constraints}.")  # fmt: skip
    if not rows:
        return Pattern.from_pairs((m, n), [], [])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    if model.constraint_rows is not None:  # redundant equations removed: renumber the rest
        new = np.full(row, -1)
        new[model.constraint_rows.array] = np.arange(m)
        keep = new[rows] >= 0
        rows, cols = new[rows[keep]], cols[keep]
    return Pattern.from_pairs((m, n), rows, cols)


def augmented_pattern(model) -> Pattern:
    """The pattern of the eq.-5 matrix [[M, C_qᵀ], [C_q, 0]] ((n + m) × (n + m))."""
    n, m = model.n_coordinates, model.n_constraints
    M, C = mass_pattern(model), constraint_pattern(model)
    rows = np.concatenate([M.rows, C.cols, n + C.rows])
    cols = np.concatenate([M.cols, n + C.rows, C.cols])
    return Pattern.from_pairs((n + m, n + m), rows, cols)
