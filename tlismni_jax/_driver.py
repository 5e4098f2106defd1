"""One driver for every solver, in diffrax's shape:

    tj.simulate(model, solver, t0, t1, dt0, *, saveat, stepsize_controller, adjoint,
                progress_meter, max_steps, throw)

The solver is the method: [`TLISMNI`][] (the paper's implicit two-loop steps), [`Adams`][]
(the explicit predictor–corrector of section 6 on the independent coordinates) or [`ODE`][]
(the same reduced ODE for any diffrax solver). The step size is diffrax's
`stepsize_controller`: `diffrax.ConstantStepSize()` (fixed steps of `dt0`) or
`diffrax.PIDController(rtol=, atol=)` (error-controlled steps). Each combination runs the
integrator written for it (`_simulate`, `_adaptive`, `_baselines`); this module only checks
and routes the arguments, so that every run is asked for in one way.
"""

from __future__ import annotations

import math
import sys
from typing import TYPE_CHECKING, Any

import equinox as eqx
import numpy as np

from ._adaptive import run_adaptive
from ._baselines.adams import AdaptivePlan, FixedPlan, adaptive_plan, fixed_plan, run_adams
from ._baselines.diffrax_ode import run_ode
from ._integrator.newmark import AbstractNewmarkFamily
from ._integrator.tlismni import TLISMNI, default_solver
from ._misc import is_concrete
from ._model.model import Model
from ._saveat import SaveAt
from ._simulate import (
    check_model_and_solver,
    check_real_scalar,
    run_fixed_step,
    with_outer_stats,
)

if TYPE_CHECKING:
    import diffrax

CALL = "simulate(model, solver, t0, t1, dt0)"


def _is_diffrax(obj, *names) -> bool:
    """`isinstance(obj, diffrax.<name>)` for one of `names`, without importing diffrax
    (a third of a second; TLISMNI and Adams runs never need it): an instance of a diffrax
    class exists only once diffrax has been imported."""
    diffrax = sys.modules.get("diffrax")
    return diffrax is not None and isinstance(obj, tuple(getattr(diffrax, n) for n in names))


class Adams(eqx.Module):
    """The explicit Adams predictor–corrector (PECE) on the independent coordinates, the
    paper's comparison method (section 6; `_baselines/adams.py` gives the formulation).

    **Arguments:**

    - `order`: with constant steps, the order k of the AB(k)–AM(k) pair, 1..12.
    - `max_order`: with a `PIDController`, the highest order of the variable-order run.
    - `tlismni`: the [`TLISMNI`][] whose `init` gives the consistent initial state, whose
      `repartition` policy applies after each accepted step, and whose inner loop solves
      eq. 9 at each evaluation; default `TLISMNI()`.
    """

    order: int = eqx.field(default=4, static=True)
    max_order: int = eqx.field(default=12, static=True)
    tlismni: TLISMNI | None = None


class ODE(eqx.Module):
    """The reduced ODE of the independent coordinates, d/dt (q_i, q̇_i) = (q̇_i, q̈_i),
    integrated by a diffrax solver (`_baselines/diffrax_ode.py` gives the formulation).

    **Arguments:**

    - `solver`: a diffrax ODE solver, e.g. `diffrax.Tsit5()` (default) or `diffrax.Dopri8()`.
    - `tlismni`: as in [`Adams`][]; its `repartition` policy applies at each right-hand side.
    """

    solver: Any
    tlismni: TLISMNI | None = None

    def __init__(self, solver=None, tlismni: TLISMNI | None = None):
        import diffrax  # here, not at import: only ODE runs need it

        self.solver = diffrax.Tsit5() if solver is None else solver
        self.tlismni = tlismni
        if not isinstance(self.solver, diffrax.AbstractSolver):
            raise ValueError(f"ODE(solver) takes a diffrax solver (e.g. diffrax.Tsit5()); got "
                             f"{type(self.solver).__name__}.")  # fmt: skip


def _controller(solver, stepsize_controller, dt0):
    """The step-size controller: None for constant steps (the default but for ODE), else
    the `diffrax.PIDController` (its `rtol`, `atol`, `dtmin`, `dtmax`)."""
    if stepsize_controller is None and isinstance(solver, ODE):
        import diffrax

        return diffrax.PIDController(rtol=1e-8, atol=1e-8)
    if stepsize_controller is None or _is_diffrax(stepsize_controller, "ConstantStepSize"):
        if dt0 is None:
            raise ValueError(f"{CALL}: constant steps need dt0, the step (e.g. dt0=1e-3); or "
                             "pass stepsize_controller=diffrax.PIDController(rtol=..., "
                             "atol=...) for error-controlled steps.")  # fmt: skip
        return None
    if _is_diffrax(stepsize_controller, "PIDController"):
        return stepsize_controller
    raise ValueError(f"{CALL}: stepsize_controller must be diffrax.ConstantStepSize() or "
                     f"diffrax.PIDController(rtol=..., atol=...); got "
                     f"{type(stepsize_controller).__name__}.")  # fmt: skip


def _save_times(saveat: SaveAt, t0, t1, constant: bool):
    """The saved times of a run that saves at times (everything but TLISMNI's constant-step
    grid): `ts`, with t0 and t1 added as `saveat` asks; None where the driver's own default
    (t1) serves."""
    if saveat.steps not in (None, False) and not constant:
        raise ValueError("SaveAt(steps=...) saves on a constant step grid; with a "
                         "PIDController pass SaveAt(ts=...) (and t0=, t1=).")  # fmt: skip
    parts = []
    if saveat.t0:
        parts.append(np.atleast_1d(float(t0)))
    if saveat.ts is not None:
        parts.append(np.asarray(saveat.ts, dtype=float))
    if saveat.t1:
        parts.append(np.atleast_1d(float(t1)))
    if not parts:
        raise ValueError("SaveAt saves nothing: set t0=, t1=, ts= or steps=.")
    return np.unique(np.concatenate(parts))


def simulate(
    model,
    solver: TLISMNI | Adams | ODE | None = None,
    t0=0.0,
    t1=1.0,
    dt0=None,
    *,
    saveat: SaveAt = SaveAt(),
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
    progress_meter: diffrax.AbstractProgressMeter | None = None,
    max_steps: int | None = None,
    throw: bool = True,
    q0=None,
    qd0=None,
):
    """Integrate a multibody model from t0 to t1.

    **Arguments:**

    - `model`: a [`Model`][] (from [`ModelBuilder`][] or `tlismni_jax.scenes`).
    - `solver`: [`TLISMNI`][] (default `TLISMNI()`), [`Adams`][] or [`ODE`][].
    - `t0`, `t1`: the interval. With constant steps they and `dt0` are Python/NumPy
      scalars: they fix the number of steps, a static size.
    - `dt0`: the step of a constant-step run (TLISMNI shortens the last one to land on t1;
      Adams needs dt0 to divide t1 − t0); the first step tried by an adaptive one.
    - `saveat`: what to keep ([`SaveAt`][]): t0, t1, arbitrary times `ts`, or every k-th
      step of a constant-step run (`steps`).
    - `stepsize_controller`: `diffrax.ConstantStepSize()` (default for TLISMNI and Adams)
      or `diffrax.PIDController(rtol=, atol=)` (default for ODE, at 1e-8): local error
      control. TLISMNI and Adams read its `rtol`, `atol` and `dtmin`; ODE hands it to
      diffrax whole.
    - `adjoint`: how `jax.grad` differentiates the run. TLISMNI at constant steps and ODE:
      `diffrax.RecursiveCheckpointAdjoint(checkpoints=c)` keeps c states (about
      √n_steps is a good choice) and recomputes the steps between them in the backward
      pass; default: every step kept. ODE also takes `diffrax.BacksolveAdjoint()`.
    - `progress_meter`: `diffrax.TqdmProgressMeter()` shows a progress bar (TLISMNI at
      constant steps and ODE).
    - `max_steps`: the cap on (attempted) steps of an adaptive run, and on a constant-step
      Adams run; default 100 000.
    - `throw`: raise [`SimulationError`][] when the run fails; with `False`, return the
      partial solution with its `result` (`succeeded`), and `stats`.
    - `q0`, `qd0`: initial coordinates and velocities, overriding the model's; they are made
      consistent with the constraints at t0 first.

    **Returns:** a [`Solution`][]: `ts`, `q`, `qd`, `qdd`, `lam` at the saved times,
    `result` (`succeeded`), `t_final` and `stats` (steps, rejections, iterations, force
    evaluations, repartitions), with the per-step records the run keeps.
    """
    # A Model in the solver's place is named as swapped, whichever solver came first.
    check_model_and_solver(CALL, model, solver if isinstance(solver, (TLISMNI, Model)) else None)
    solver = default_solver() if solver is None else solver
    if not isinstance(solver, (TLISMNI, Adams, ODE)):
        hint = ""
        if _is_diffrax(solver, "AbstractSolver"):
            hint = " Wrap a diffrax solver: tj.ODE(diffrax.Tsit5())."
        elif isinstance(solver, AbstractNewmarkFamily):
            hint = f" Wrap the integrator: TLISMNI(integrator={type(solver).__name__}(...))."
        raise ValueError(f"{CALL}: solver must be tj.TLISMNI(...), tj.Adams(...) or "
                         f"tj.ODE(diffrax solver); got {type(solver).__name__}.{hint}")
    if not isinstance(saveat, SaveAt):
        raise ValueError(f"saveat must be a tlismni_jax.SaveAt; got {type(saveat).__name__}.")
    for name, v in (("t0", t0), ("t1", t1)) + ((("dt0", dt0),) if dt0 is not None else ()):
        check_real_scalar(name, v)
    if max_steps is not None and (isinstance(max_steps, bool)
                                  or not isinstance(max_steps, (int, np.integer))
                                  or max_steps < 1):  # fmt: skip
        raise ValueError(f"max_steps must be an integer >= 1; got {max_steps!r}.")
    controller = _controller(solver, stepsize_controller, dt0)
    constant = controller is None
    progress = progress_meter is not None and not _is_diffrax(progress_meter, "NoProgressMeter")
    steps_cap = 100_000 if max_steps is None else int(max_steps)
    init = dict(q0=q0, qd0=qd0, throw=throw)

    if isinstance(solver, ODE):
        if controller is None:
            import diffrax

            controller = diffrax.ConstantStepSize()
        ts = _save_times(saveat, t0, t1, constant=False) if is_concrete(t0, t1) else None
        return run_ode(model, solver.solver, t0, t1, dt0, ts=ts,
                       stepsize_controller=controller, adjoint=adjoint, max_steps=steps_cap,
                       tlismni=solver.tlismni, progress_meter=progress_meter, **init)
    _only_default(adjoint, progress, solver, constant)
    if isinstance(solver, Adams):
        if constant:
            ts = _grid_times(saveat, t0, t1, dt0)
            return run_adams(model, t0, t1, dt0, ts=ts, order=solver.order,
                             max_steps=steps_cap, tlismni=solver.tlismni, **init)
        ts = _save_times(saveat, t0, t1, constant=False)
        return run_adams(model, t0, t1, dt0, ts=ts, rtol=controller.rtol,
                         atol=controller.atol, max_order=solver.max_order,
                         max_steps=steps_cap, tlismni=solver.tlismni, **init)
    if constant:
        checkpoint = _checkpoint_every(adjoint, t0, t1, dt0)
        grid, rows = _fixed_step_rows(saveat, t0, t1, dt0)
        sol = run_fixed_step(model, solver, t0, t1, dt0, saveat=grid, progress=progress,
                             checkpoint=checkpoint, **init)
        return sol if rows is None else _rows(sol, rows)
    ts = _save_times(saveat, t0, t1, constant=False)
    keep = None if saveat.t1 or float(t1) in ts else np.arange(len(ts))  # it saves t1 too
    solver, choice = _adaptive_outer(model, solver, controller, t0, t1, dt0, q0, qd0)
    sol = run_adaptive(model, solver, t0, t1, rtol=controller.rtol, atol=controller.atol,
                       ts=ts if keep is None else np.append(ts, float(t1)), dt0=dt0,
                       dt_min=controller.dtmin, max_steps=steps_cap, **init)
    sol = with_outer_stats(sol, choice)
    return sol if keep is None else _rows(sol, keep)


def adams_plan(solver: Adams, saveat: SaveAt, t0, t1, dt0, stepsize_controller=None,
               max_steps: int | None = None) -> FixedPlan | AdaptivePlan:
    """What `simulate(model, solver, t0, t1, dt0, saveat=, stepsize_controller=)` runs for
    an Adams solver, checked (`ValueError`) and without a model: the fixed-step grid or the
    adaptive settings, with the save times as `simulate` gives them. For `sweep`, whose
    members run it traced (`_baselines.adams.traced_run`)."""
    controller = _controller(solver, stepsize_controller, dt0)
    steps_cap = 100_000 if max_steps is None else int(max_steps)
    if controller is None:
        return fixed_plan(t0, t1, dt0, _grid_times(saveat, t0, t1, dt0), solver.order,
                          steps_cap)  # fmt: skip
    return adaptive_plan(t0, t1, dt0, _save_times(saveat, t0, t1, constant=False),
                         controller.rtol, controller.atol, solver.max_order, steps_cap)


def _adaptive_outer(model, solver, controller, t0, t1, dt0, q0, qd0):
    """The outer strategy of an error-controlled run (`TLISMNI.choose_outer`), judged at the
    largest step the controller may take where it sets one (`dtmax`), else at the first
    (`dt0`, default (t1 − t0)/100 as `run_adaptive` takes it): a step grown past the fixed
    point's limit fails and is rejected, which shrinks it. The initial state is made only
    when the choice needs an estimate (`init` is compiled once, shared with the run)."""
    dt = controller.dtmax if controller.dtmax is not None else dt0
    if dt is None and is_concrete(t0, t1):
        dt = (float(t1) - float(t0)) / 100
    return solver.choose_outer(model, dt, lambda: solver.init(model, t0, q0, qd0)[0])


def _rows(sol, rows):
    """The solution at some of its saved times."""
    rows = np.asarray(rows, int)
    return eqx.tree_at(lambda s: (s.ts, s.q, s.qd, s.qdd, s.lam), sol,
                       tuple(x[rows] for x in (sol.ts, sol.q, sol.qd, sol.qdd, sol.lam)))


def _fixed_step_rows(saveat: SaveAt, t0, t1, dt0):
    """TLISMNI's constant-step runs save every k-th step of the grid t0 + j·dt0 (the last
    step shortened to land on t1), and t1. Returns the `SaveAt` to run with and the rows of
    its output to keep (None: all). Times `ts` on the grid are saved every gcd of their step
    indices and picked; `t1=False` drops the final row unless it is a saved step."""
    if saveat.ts is None and saveat.t1:
        return saveat, None
    if not is_concrete(t0, t1, dt0):
        raise ValueError("SaveAt(ts=...) or SaveAt(t1=False) with constant steps needs "
                         "concrete t0, t1, dt0.")  # fmt: skip
    t0f, t1f, h = float(t0), float(t1), float(dt0)
    n = max(1, math.ceil((t1f - t0f) / h - 1e-9))
    if saveat.ts is None:
        k = saveat.interval
        idx = ([0] if saveat.t0 else []) + ([] if saveat.ends_only else list(range(k, n, k)))
    else:
        ts = _save_times(saveat, t0, t1, constant=True)
        grid = np.append(t0f + h * np.arange(n), t1f)
        idx = np.minimum(np.rint((ts - t0f) / h).astype(int), n)
        idx = np.where(np.abs(ts - t1f) <= 1e-9 * (t1f - t0f), n, idx)
        if np.any(np.abs(grid[idx] - ts) > 1e-9 * (t1f - t0f)):
            raise ValueError("With constant steps SaveAt(ts=...) must lie on the step grid "
                             "t0 + j·dt0 (or be t1); move them there, or use "
                             "diffrax.PIDController(...) for arbitrary save times.")
        idx = [int(i) for i in idx]
    if not idx:
        raise ValueError("SaveAt saves nothing: set t0=, t1=, ts= or steps=.")
    inner = [i for i in idx if 0 < i < n]
    k = math.gcd(*inner) if inner else n
    saved = list(range(0, n + 1, k)) + ([] if n % k == 0 else [n])
    return SaveAt(t0=True, steps=k), [saved.index(i) for i in idx]


def _only_default(adjoint, progress, solver, constant):
    """Options a driver has no use for are refused, not ignored."""
    name = type(solver).__name__
    tlismni_constant = isinstance(solver, TLISMNI) and constant
    if adjoint is not None and not (tlismni_constant and _is_diffrax(
            adjoint, "RecursiveCheckpointAdjoint")):  # fmt: skip
        raise ValueError(f"adjoint={type(adjoint).__name__}(...) applies to TLISMNI with "
                         "constant steps (RecursiveCheckpointAdjoint) and to ODE solvers; "
                         f"{name} with this step-size controller takes adjoint=None.")
    if progress and not tlismni_constant:
        raise ValueError(f"progress_meter applies to TLISMNI with constant steps and to ODE "
                         f"solvers; {name} with this step-size controller shows none.")


def _checkpoint_every(adjoint, t0, t1, dt0):
    """`RecursiveCheckpointAdjoint(checkpoints=c)` as TLISMNI's checkpoint interval: the
    time loop keeps about c states, one every ⌈n_steps / c⌉ steps."""
    if adjoint is None or adjoint.checkpoints is None:
        return None
    n_steps = max(1, math.ceil((float(t1) - float(t0)) / float(dt0) - 1e-9))
    return max(1, math.ceil(n_steps / int(adjoint.checkpoints)))


def _grid_times(saveat: SaveAt, t0, t1, dt0):
    """Adams' save times on its constant step grid: `ts`, or every `steps`-th step."""
    if saveat.ts is not None and saveat.steps not in (None, False):
        raise ValueError("SaveAt takes ts= or steps=, not both.")
    if saveat.ts is not None:
        return _save_times(saveat, t0, t1, constant=True)
    n = max(1, round((float(t1) - float(t0)) / float(dt0)))
    every = saveat.interval
    idx = [] if saveat.ends_only else list(range(every, n + 1, every))
    if saveat.t0:
        idx.insert(0, 0)
    if saveat.t1 and (not idx or idx[-1] != n):
        idx.append(n)
    idx = np.asarray(idx, int)
    ts = float(t0) + idx * ((float(t1) - float(t0)) / n)
    return np.where(idx == n, float(t1), ts)  # t1 itself, not t1 + round-off
