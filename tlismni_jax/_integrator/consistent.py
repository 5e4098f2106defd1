"""`make_consistent`: a model whose initial state satisfies its constraints.

Where the model layer meets the integrator: the projection is `TLISMNI.init`'s
(`initial.py`), and a failed projection is analysed by the model layer's redundancy
analysis (`_model/redundancy.py`), which decides which equations to drop.
`ModelBuilder.build` projects with it. Call it directly after editing a model's q0 or q̇0, or
for q̈0 and λ0 (`return_state=True`).
"""

from __future__ import annotations

import equinox as eqx

from .._misc import is_concrete
from .._model.redundancy import redundant_constraints, remove_redundant_constraints
from .._results import RESULTS, succeeded
from .initial import check_init_result, init_compiled
from .tlismni import default_solver


def make_consistent(model, t0=0.0, solver=None, redundant="remove", *, return_state=False):
    """The consistent initial state of `model` at `t0`: q0 projected onto the nearest point
    of C(q, t0) = 0, q̇0 onto C_q q̇ + C_t = 0, and q̈0, λ0 from eq. 5,
    `[[M, C_qᵀ], [C_q, 0]] [q̈; λ] = [Q; Q_d]` (the same `TLISMNI.init` that `simulate` runs).

    With concrete values, a failed projection is analysed (`redundant_constraints`):
    constraints that cannot be met raise `ValueError` naming the conflicting equations;
    redundant equations are removed with a `RedundantConstraintsWarning`
    (`redundant="remove"`) or raise `ValueError` (`"error"`). Traced values (a scene built
    under `jax.vmap`) allow no such static decision: a failure is then a runtime error.

    **Arguments:**

    - `model`: a [`Model`][].
    - `t0`: the initial time (drives and applied loads are evaluated there).
    - `solver`: the [`TLISMNI`][] whose `init` projects (its `inner_tol`, `rank_tol` and
      `linear_solver`); default `TLISMNI()`.
    - `redundant`: `"remove"` (default) or `"error"`, as above.
    - `return_state`: also return the integrator [`State`][] at t0.

    **Returns:** the model with `q0`, `qd0` replaced by the consistent q0, q̇0; with
    `return_state=True`, the pair `(model, state)`, where `state.q`, `state.qd`,
    `state.qdd` and `state.lam` are q0, q̇0, q̈0 and λ0 (λ0 one entry per kept equation,
    `model.constraint_names()`; `model.full_multipliers(state.lam)` adds zeros for the
    equations removed as redundant), so that M q̈0 + C_qᵀλ0 = Q and C_q q̈0 = Q_d.
    """
    if redundant not in ("remove", "error"):
        raise ValueError(f"redundant must be 'remove' or 'error'; got {redundant!r}.")
    solver = default_solver() if solver is None else solver
    concrete = is_concrete(model)
    if concrete and model.n_constraints > model.n_coordinates:
        result = RESULTS.rank_deficient  # more equations than coordinates: redundant
    else:
        state, result = init_compiled(model, solver, t0, None, None)
    if concrete and not succeeded(result):
        report = redundant_constraints(model, None, t0, solver.rank_tol)
        if report.redundant and not report.conflicting and redundant == "error":
            raise ValueError(f"{RESULTS[RESULTS.rank_deficient]}\nRedundant: "
                             f"{', '.join(report.redundant)}.\n{report.describe()}")  # fmt: skip
        if report.conflicting or report.redundant:
            model = remove_redundant_constraints(model, None, t0, solver.rank_tol, stacklevel=4)
            state, result = init_compiled(model, solver, t0, None, None)
    state = check_init_result(result, state)
    model = eqx.tree_at(lambda m: (m.q0, m.qd0), model, (state.q, state.qd))
    return (model, state) if return_state else model

