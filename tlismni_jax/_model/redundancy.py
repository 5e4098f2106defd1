"""Redundant constraints: found on concrete values, removed as static structure.

A planar four-bar built in 3-D with revolute joints has 23 equations (4 × 5 joint equations
and 3 Euler-parameter normalizations) on 21 coordinates, of which only 20 are independent on
its planar configurations: the out-of-plane equations (z-positions and axis tilts, 12 of
them) act on the 9 out-of-plane degrees of freedom of its three bodies, and 3 follow from
the others. C_q has rank 20 < 23 there, eqs. 5, 9 and 10 are singular, and the TLISMNI
partition (m dependent coordinates) does not exist.

The remedy here is the one of the classical codes (ADAMS, DADS): keep a maximal set of
independent equations and drop the rest, *provided* the dropped ones are implied by the kept
ones — they then hold along the motion without being imposed. This is a decision about the
structure of the model (how many equations, hence every array shape of the solver), so it is
taken once, on concrete values, and stored as static data: `Model.constraint_rows`.

- `redundant_constraints(model, q0)` analyses: it brings q0 onto C(q) = 0 by least-squares
  Gauss–Newton steps (minimum-norm, since C_q may be rank deficient), takes the numerical
  rank of C_q there by Gaussian elimination with full pivoting (`dense.independent_rows`,
  the solver's `rank_tol`), writes each dropped equation's row of C_q as a combination of
  the kept rows, and checks that the redundancy is structural — that the dropped equations
  keep holding when the configuration moves on the manifold of the kept ones (a singular
  configuration, where the rank drops at one point only, fails this test).
- `remove_redundant_constraints(model, q0)` returns the model with only the kept equations,
  after a `RedundantConstraintsWarning` that names the dropped ones. Conflicting
  constraints (no configuration satisfies them all) are a `ValueError` naming the
  equations that conflict.

Multipliers. With equations dropped, λ has one entry per kept equation; the dropped ones are
given λ = 0 (`Model.full_multipliers`). Rigid-body dynamics does not determine how a
redundantly constrained reaction is shared among the redundant equations (that takes the
joints' compliance), so the per-joint reactions of a joint with dropped rows are one
admissible split; the generalized reaction forces C_qᵀλ = Q − M q̈ are unique, and equal to
those of any non-redundant model of the same mechanism.
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import numpy as np

from .._linalg import dense
from .._misc import Index
from .._programs import program
from .._results import RESULTS

#: The default relative pivot below which C_q counts as rank deficient: `TLISMNI().rank_tol`,
#: the test `TLISMNI.init` applies (the model layer imports nothing above it; a test checks
#: that the two agree).
RANK_TOL = 1e-9


class RedundantConstraintsWarning(UserWarning):
    """Redundant constraint equations were found and removed (see
    `remove_redundant_constraints`). Turn it into an error with
    `warnings.simplefilter("error", tlismni_jax.RedundantConstraintsWarning)`, or build with
    `ModelBuilder.build(redundant="error")`."""


@dataclasses.dataclass(frozen=True)
class ConstraintRedundancy:
    """What `redundant_constraints` found.

    **Fields:**

    - `names`: every equation (`Model.all_constraint_names()`).
    - `rank`: the numerical rank of C_q at `q`.
    - `kept`: indices of a maximal set of independent equations (ascending).
    - `combinations`: for each redundant equation, its row of C_q as a combination of kept
      rows, {kept name: coefficient} (coefficients below 1e-8 of the largest are left out).
    - `conflicting`: {name: residual} of the equations that cannot hold together (empty when
      the constraints can be met): their residuals at the least-squares configuration.
    - `structural`: whether the dropped equations keep holding on the manifold of the kept
      ones (False: q is a singular configuration, not a redundantly constrained model).
    - `q`: the configuration the rank was taken at (C(q) = 0 when consistent).
    - `residual`: ‖C(q)‖∞.
    """

    names: tuple[str, ...]
    rank: int
    kept: tuple[int, ...]
    combinations: dict
    conflicting: dict
    structural: bool
    q: np.ndarray
    residual: float

    @property
    def redundant(self) -> tuple[str, ...]:
        """Names of the equations that are combinations of the kept ones."""
        kept = set(self.kept)
        return tuple(n for i, n in enumerate(self.names) if i not in kept)

    @property
    def consistent(self) -> bool:
        return not self.conflicting

    def describe(self) -> str:
        """A readable account: which equations are redundant, as combinations of which."""
        lines = [f"C_q has rank {self.rank} of {len(self.names)} equations at the initial "
                 "configuration."]  # fmt: skip
        if self.conflicting:
            worst = sorted(self.conflicting.items(), key=lambda kv: -abs(kv[1]))
            lines.append("Conflicting equations (residual at the closest configuration, least "
                         "squares): " + ", ".join(f"{n} = {r:.3g}" for n, r in worst))  # fmt: skip
        for name, combo in self.combinations.items():
            terms = " ".join(f"{c:+.4g}·{k}" for k, c in combo.items()) or "0"
            lines.append(f"  {name}: row of C_q = {terms}")
        return "\n".join(lines)


def _full(model):
    """The model with every equation (no rows removed)."""
    return model if model.constraint_rows is None else dataclasses.replace(
        model, constraint_rows=None)  # fmt: skip


@program
def _C_and_Cq(model, q, t):
    """C and the dense C_q, by forward mode: the analysis is host-side, and runs once (its
    program kept across processes, `_programs`)."""
    Cq, C = jax.jacfwd(lambda x: (model.constraints(x, t),) * 2, has_aux=True)(q)
    return C, Cq


def _evaluate(model, q, t):
    C, Cq = _C_and_Cq(model, np.asarray(q, model.dtype), np.asarray(t, model.dtype))
    return np.asarray(C, float), np.asarray(Cq, float)


def _constraint_tol(q, inner_tol=1e-12):
    return max(inner_tol, 8 * np.finfo(float).eps * (1 + np.max(np.abs(q), initial=0.0)))


def _least_squares(model, q, t, rank_tol, rows=None, max_iter=100):
    """Minimum-norm Gauss–Newton steps q ← q − C_q⁺C (pseudo-inverse with relative cutoff
    `rank_tol`): quadratic convergence onto C = 0 when it can be met (rank deficiency
    included), else to a least-squares point, where C_qᵀC = 0 with C ≠ 0. `rows` restricts to
    some equations."""
    q = np.array(q, float)
    for _ in range(max_iter):
        C, Cq = _evaluate(model, q, t)
        if rows is not None:
            C, Cq = C[rows], Cq[rows]
        if np.max(np.abs(C), initial=0.0) <= _constraint_tol(q):
            break
        dq = np.linalg.lstsq(Cq, C, rcond=rank_tol)[0]
        q = q - dq
        if not np.all(np.isfinite(q)):
            break
        if np.max(np.abs(dq)) <= 8 * np.finfo(float).eps * (1 + np.max(np.abs(q))):
            break  # stagnated: a least-squares point
    return q


def redundant_constraints(model, q0=None, t0=0.0, rank_tol=None) -> ConstraintRedundancy:
    """Find the redundant and the conflicting equations of `model` near `q0`.

    **Arguments:**

    - `model`: a [`Model`][] (its removed equations, if any, are considered again).
    - `q0`: the approximate initial configuration (default `model.q0`); concrete values.
    - `t0`: the initial time.
    - `rank_tol`: relative pivot below which C_q counts as rank deficient (default
      `RANK_TOL`, which is `TLISMNI().rank_tol`, the test `TLISMNI.init` applies).

    **Returns:** a [`ConstraintRedundancy`][]. Host-side NumPy; not for use under jit.
    """
    rank_tol = RANK_TOL if rank_tol is None else float(rank_tol)
    full = _full(model)
    names = tuple(full.all_constraint_names())
    q0 = np.asarray(full.q0 if q0 is None else q0, float)
    q = _least_squares(full, q0, t0, rank_tol)
    C, Cq = _evaluate(full, q, t0)
    residual = float(np.max(np.abs(C), initial=0.0))
    first = full.bodies.n_constraints if full.bodies is not None else 0
    kept, _ = dense.independent_rows(Cq, rank_tol, first=first)
    dropped = np.setdiff1d(np.arange(len(names)), kept)

    combinations = {}
    for d in dropped:
        coef = np.linalg.lstsq(Cq[kept].T, Cq[d], rcond=None)[0]
        big = np.abs(coef) > 1e-8 * max(np.max(np.abs(coef), initial=0.0), 1e-300)
        combinations[names[d]] = {names[k]: float(c) for k, c, b in zip(kept, coef, big) if b}

    conflicting = {}
    if residual > _constraint_tol(q):
        # At a least-squares point C lies in the left null space of C_q: the equations with
        # a residual are those that pull against each other.
        scale = max(residual, 1e-300)
        conflicting = {names[i]: float(C[i]) for i in np.nonzero(np.abs(C) > 1e-6 * scale)[0]}

    structural = True
    if dropped.size and not conflicting:
        structural = _structural(full, q, t0, kept, dropped, rank_tol)
    return ConstraintRedundancy(names=names, rank=int(kept.size), kept=tuple(int(k) for k in kept),
                                combinations=combinations, conflicting=conflicting,
                                structural=structural, q=q, residual=residual)  # fmt: skip


def _structural(model, q, t, kept, dropped, rank_tol, n_probe=3, seed=0):
    """Whether the dropped equations keep holding on the manifold of the kept ones near q.

    Step a distance δ along random directions of the null space of the kept rows of C_q and
    return to the kept manifold (Gauss–Newton): a dropped equation that is a consequence of
    the kept ones stays at round-off; at a singular configuration (where the kept manifold
    is larger than the true one) it grows as δ² — curvature × δ², ≈ 1e-6 for δ = 1e-3 and
    O(1) curvature, against round-off 1e-15: the threshold 1e-4·δ² separates them."""
    _, Cq = _evaluate(model, q, t)
    _, s, vt = np.linalg.svd(Cq[kept])
    null = vt[kept.size:]
    if null.shape[0] == 0:
        return True
    rng = np.random.default_rng(seed)
    delta = 1e-3 * (1 + np.max(np.abs(q)))
    for _ in range(n_probe):
        v = null.T @ rng.standard_normal(null.shape[0])
        p = _least_squares(model, q + delta * v / np.linalg.norm(v), t, rank_tol, rows=kept)
        C, _ = _evaluate(model, p, t)
        if np.max(np.abs(C[dropped])) > 1e-4 * delta**2:
            return False
    return True


def remove_redundant_constraints(model, q0=None, t0=0.0, rank_tol=None, warn=True,
                                 stacklevel=2):  # fmt: skip
    """The model with its redundant equations removed (`Model.constraint_rows`).

    Redundant equations are those whose rows of C_q are linear combinations of the others
    at the consistent configuration nearest `q0` (`redundant_constraints`); they are kept
    out of C(q, t), so C_q has full row rank and TLISMNI's partition exists. They are implied
    by the kept ones (checked: structurally, on the manifold around q0), so the motion is
    that of the full model; `TLISMNI.init` checks them again at every initial state. The
    multipliers of the dropped equations are zero (`Model.full_multipliers`).

    **Arguments:** as `redundant_constraints`, and `warn`: emit a
    [`RedundantConstraintsWarning`][] naming the dropped equations (default True), at
    `stacklevel`.

    **Returns:** the model (unchanged when nothing is redundant). Raises `ValueError` for
    conflicting constraints (no configuration satisfies them all; the message names them)
    and for a singular initial configuration (the rank drops at that point only, so no
    equation may be dropped for the motion).
    """
    rep = redundant_constraints(model, q0, t0, rank_tol)
    if rep.conflicting:
        raise ValueError(f"{RESULTS[RESULTS.inconsistent_initial_state]}\n{rep.describe()}")
    if not rep.redundant:
        return _full(model)
    if not rep.structural:
        raise ValueError(
            "C_q is rank deficient at the initial configuration, but the dependent equations "
            "stop holding when the mechanism moves: this is a singular configuration (e.g. a "
            "linkage with all its links aligned), not a redundantly constrained model. Start "
            f"the motion away from it.\n{rep.describe()}"
        )
    reduced = dataclasses.replace(_full(model), constraint_rows=Index(np.asarray(rep.kept)))
    if warn:
        warnings.warn(
            f"{len(rep.redundant)} redundant constraint equation(s) removed: "
            f"{', '.join(rep.redundant)}. They are implied by the others (the motion is "
            "unchanged; their multipliers are set to zero).\n" + rep.describe(),
            RedundantConstraintsWarning,
            stacklevel=stacklevel,
        )
    return reduced
