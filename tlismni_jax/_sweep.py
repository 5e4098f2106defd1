"""`sweep`: a batch of simulations that differ in parameters or initial state, in one
compiled call — `jax.vmap` of the whole of `simulate` (model construction, consistent
initialization, the time loop), optionally sharded over several devices. TLISMNI at constant
steps, or the explicit Adams predictor–corrector (fixed or adaptive steps).

Two programs, neither with a host callback, both kept programs (`_programs.program`: a new
process loads them from disk without tracing or compiling them): the members' models
(`scene` vmapped; the check of each build's consistent initial state is left to the
member's own `init`, `deferred_init_checks`), and the time loop, whose members' value
checks come back from it as codes, raised at the top of `sweep`.

Every member runs with `throw=False`: a member that fails carries its own result code,
failed step and time, and the others are untouched (vmap keeps converged or failed members'
carries fixed by `select`). Two consequences of vmapping `lax.while_loop`s, measured in
`benchmarks/sweep.py`: each step's loops run until the slowest member of the batch has
converged, and `lax.cond` becomes `select` (both branches are evaluated).
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Callable, Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool

from . import _sweep_workers
from ._baselines.adams import traced_run as adams_run
from ._driver import ODE, Adams, adams_plan
from ._integrator.initial import deferred_init_checks
from ._integrator.newmark import AbstractNewmarkFamily
from ._integrator.outer.auto import (
    FixedPointOrNewton,
    OuterChoice,
    strategy_name,
    traced_contraction,
)
from ._integrator.tlismni import TLISMNI, default_solver
from ._misc import is_concrete
from ._model.model import Model
from ._programs import program
from ._results import RESULTS
from ._saveat import SaveAt
from ._simulate import check_model_and_solver, integrate, time_grid, value_check_code
from ._solution import Solution
from ._thresholds import CPU_CHUNK_SIZE

_AXIS = "batch"


class SweepError(RuntimeError):
    """Members of a sweep failed. **Attributes:** `failed` (a list of
    `(index, result, step, t)`, with `step = -1` for a failure of the initialization) and
    `solution` (the whole [`SweepSolution`][], the members that succeeded included)."""

    def __init__(self, solution: SweepSolution):
        self.solution = solution
        self.failed = solution.failures()
        super().__init__(solution.summary(max_listed=10))


class SweepSolution(eqx.Module):
    """The batch of trajectories of a [`sweep`][]: the fields of [`Solution`][] with a
    leading batch axis of size B (`q` is `(B, S, n)`, `result` holds B codes, ...).

    **Fields:** `solution`: one batched `Solution`, whose fields `ts`, `q`, `qd`, `qdd`,
    `lam`, `outer_iterations`, `inner_iterations`, `repartitioned`, `result`, `t_final`,
    `stats`, `failed_step`, `final_state` are also attributes of the sweep solution;
    `models`: the members' models, one batched `Model` (for post-processing under
    `jax.vmap`, e.g. `jax.vmap(tj.midpoint_deflection)(sol.models, sol.q)`); `params`: the
    swept parameters, `{name: (B, ...)}` (empty when only `q0`/`qd0` varied). A member
    whose initialization failed (`RESULTS.inconsistent_initial_state` or `rank_deficient`)
    has `failed_step = 0`, `t_final = t0` and NaN trajectories.

    **Methods:** `member(i)` (one member's `Solution`), `member_model(i)` (its `Model`),
    `succeeded` (a `(B,)` mask), `failures()`, `summary()`, `raise_if_failed()`.
    """

    solution: Solution
    models: Model
    params: dict

    ts = property(lambda self: self.solution.ts)
    q = property(lambda self: self.solution.q)
    qd = property(lambda self: self.solution.qd)
    qdd = property(lambda self: self.solution.qdd)
    lam = property(lambda self: self.solution.lam)
    outer_iterations = property(lambda self: self.solution.outer_iterations)
    inner_iterations = property(lambda self: self.solution.inner_iterations)
    repartitioned = property(lambda self: self.solution.repartitioned)
    result = property(lambda self: self.solution.result)
    failed_step = property(lambda self: self.solution.failed_step)
    t_final = property(lambda self: self.solution.t_final)
    stats = property(lambda self: self.solution.stats)
    final_state = property(lambda self: self.solution.final_state)

    @property
    def batch_size(self) -> int:
        return int(self.failed_step.shape[0])

    def __len__(self) -> int:
        return self.batch_size

    @property
    def succeeded(self) -> Bool[Array, " B"]:
        """Which members ran to t1 without a failure."""
        return self.result == RESULTS.successful

    def _index(self, i):
        if not -self.batch_size <= i < self.batch_size:
            raise IndexError(f"member {i} is out of range for a sweep of {self.batch_size}.")
        return i

    def member(self, i: int) -> Solution:
        """Member `i`'s [`Solution`][] (what `simulate(..., throw=False)` returns for it)."""
        i = self._index(i)
        return jax.tree.map(lambda x: x[i] if hasattr(x, "shape") else x, self.solution)

    def member_model(self, i: int) -> Model:
        """Member `i`'s `Model` (as its scene built it)."""
        i = self._index(i)
        return jax.tree.map(lambda x: x[i], self.models)

    def failures(self) -> list[tuple[int, RESULTS, int, float]]:
        """`(index, result, failed_step, t_final)` of every failed member (concrete only):
        the failed step's index and start time (0 and t0 for a failed initialization)."""
        codes = np.asarray(self.result._value)
        ok = codes == np.asarray(RESULTS.successful._value)
        steps, ts = np.asarray(self.failed_step), np.asarray(self.t_final)
        return [(int(i), jax.tree.map(lambda x: x[i], self.result), int(steps[i]), float(ts[i]))
                for i in np.nonzero(~ok)[0]]  # fmt: skip

    def _label(self, i):
        parts = []
        for k, v in self.params.items():
            a = np.asarray(v[i])
            parts.append(f"{k}={a.item():.6g}" if a.ndim == 0 else f"{k}={a.tolist()}")
        return f"member {i}" + (f" ({', '.join(parts)})" if parts else "")

    def summary(self, max_listed: int = 20) -> str:
        """A line per failed member (up to `max_listed`) after a count, e.g.
        `"sweep of 4 members: 3 succeeded, 1 failed\\n  member 3 (g=1e+07): The outer loop
        ... (step 0, from t = 0 s)"`."""
        failed = self.failures()
        B = self.batch_size
        lines = [f"sweep of {B} member{'s' * (B != 1)}: {B - len(failed)} succeeded, "
                 f"{len(failed)} failed"]  # fmt: skip
        for i, result, step, t in failed[:max_listed]:
            where = ("at initialization" if result in _INIT_FAILURES
                     else f"step {step}, from t = {t:.6g} s")  # fmt: skip
            lines.append(f"  {self._label(i)}: {RESULTS[result]} ({where})")
        if len(failed) > max_listed:
            lines.append(f"  ... and {len(failed) - max_listed} more (sol.failures() lists all)")
        return "\n".join(lines)

    def raise_if_failed(self) -> SweepSolution:
        """Raise [`SweepError`][] listing the failed members, if any; else return `self`."""
        if not bool(np.all(np.asarray(self.succeeded))):
            raise SweepError(self)
        return self


_INIT_FAILURES = (RESULTS.inconsistent_initial_state, RESULTS.rank_deficient)

# ---- input handling ---------------------------------------------------------------------------


def _batch_size(params, q0, qd0):
    sizes = {}
    for name, v in params.items():
        shape = jnp.shape(v)
        if len(shape) < 1:
            raise ValueError(f"params[{name!r}] must have a leading batch axis (one value per "
                             "member); put shared values in fixed=.")  # fmt: skip
        if not jnp.issubdtype(jnp.result_type(v), jnp.inexact):
            raise ValueError(f"params[{name!r}] must be a float array; integer or structural "
                             "keywords (n_elements, element) go in fixed= (they fix the program's "
                             "shapes).")  # fmt: skip
        sizes[f"params[{name!r}]"] = shape[0]
    for name, v in (("q0", q0), ("qd0", qd0)):
        ndim = None if v is None else jnp.ndim(v)
        if ndim == 2:
            sizes[name] = jnp.shape(v)[0]
        elif ndim not in (None, 1):
            raise ValueError(f"{name} must have shape (n,) (shared) or (B, n) (one per member); "
                             f"got {jnp.shape(v)}.")  # fmt: skip
    if not sizes:
        raise ValueError("Nothing to sweep: give params={name: (B,) array} and/or a batch of "
                         "initial states q0/qd0 of shape (B, n).")  # fmt: skip
    if len(set(sizes.values())) != 1:
        raise ValueError(f"The batch sizes disagree: {sizes}. Every swept parameter and "
                         "batched q0/qd0 needs the same leading size B.")  # fmt: skip
    B = next(iter(sizes.values()))
    if B < 1:
        raise ValueError("The batch is empty (B = 0).")
    return B


def _check_finite(named):
    """NaN/Inf in the swept inputs (concrete): a ValueError naming the members."""
    for name, v in named:
        if v is None or not is_concrete(v):
            continue
        a = np.asarray(v)
        if a.ndim == 1 and name in ("q0", "qd0"):  # shared by all members
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} contains NaN or Inf.")
            continue
        rows = np.nonzero(~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1))[0]
        if rows.size:
            raise ValueError(f"{name} is not finite for members {rows[:10].tolist()}"
                             f"{' ...' * (rows.size > 10)}; every swept value must be finite.")


def _resolve_devices(devices):
    if devices is None:
        return None
    if isinstance(devices, str):
        if devices != "all":
            raise ValueError(f'devices must be None, "all" or a list of jax devices; got '
                             f"{devices!r}.")  # fmt: skip
        devices = jax.devices()
    devices = list(devices)
    if not devices:
        raise ValueError("devices is empty.")
    return jax.sharding.Mesh(np.array(devices), (_AXIS,))


# ---- the compiled program ---------------------------------------------------------------------


def _member(model, solver, grid, saveat, q0, qd0):
    """One member: check (q0/qd0 shapes at trace time), initialize, integrate. Returns
    (solution, value-check code, its messages): the values' checks are returned as a code
    (`value_check_code`), not raised, so that the program has no host callback (JAX's
    persistent cache stores no program with one: a new process would compile it again)."""
    code, messages = value_check_code(model, q0, qd0)
    if isinstance(solver, Adams):
        tl = default_solver() if solver.tlismni is None else solver.tlismni
        t0 = grid.t0
        sol, init_result = adams_run(model, tl.for_batch(model), grid, q0, qd0)
    else:
        t0, dt, last_dt, n_steps = grid
        solver = solver.for_batch(model)
        state0, init_result = solver.init(model, t0, q0, qd0)
        sol = integrate(model, solver, state0, dt, last_dt, n_steps, saveat)
    init_ok = init_result == RESULTS.successful
    nan = lambda x: jnp.where(init_ok, x, jnp.nan)  # noqa: E731
    stats = dict(sol.stats, num_steps=jnp.where(init_ok, sol.stats["num_steps"], 0))
    return eqx.tree_at(
        lambda s: (s.ts, s.q, s.qd, s.qdd, s.lam, s.result, s.t_final, s.stats),
        sol,
        (nan(sol.ts), nan(sol.q), nan(sol.qd), nan(sol.qdd), nan(sol.lam),
         RESULTS.where(init_ok, sol.result, init_result),
         jnp.where(init_ok, sol.t_final, jnp.asarray(t0, sol.t_final.dtype)), stats),
    ), code, messages  # fmt: skip


# The members' models, built apart from the time loop. A scene's `build()` checks its
# consistent initial state (`make_consistent`) with `eqx.error_if` when traced, a host
# callback; here that check is deferred to each member's own `init`, which reports a failed
# member (`deferred_init_checks`), so this program too is loaded from disk by a new process.
# (XLA's lowest optimization level compiles it no faster and runs it 8x slower: 24 against
# 2.8 ms for 256 seed pendulums.)
def _build(scene, fixed, params):
    with deferred_init_checks():
        return _build_program(scene, fixed, params)


@program
def _build_program(scene, fixed, params):
    """The members' models, `jax.vmap` of `scene(**fixed, **params_i)`: one batched Model."""
    return jax.vmap(lambda p: scene(**fixed, **p))(params)


@program
def _sweep_program(models, batched: bool, solver, grid, saveat, q0, qd0, mesh, chunk_size):
    """vmap of `_member` over the batched inputs (the models where `batched`, q0/qd0 of
    `(B, n)`), in chunks of `chunk_size` through `lax.map` when the batch is larger; with
    `mesh`, a `shard_map` over its one axis around it (each device runs the vmapped program
    on its slice of the batch). Returns (models `(B, ...)`, solution, value-check codes
    `(B,)`, their messages): no host callback anywhere."""
    m_axis = 0 if batched else None
    q_axis = None if q0 is None or q0.ndim == 1 else 0
    qd_axis = None if qd0 is None or qd0.ndim == 1 else 0
    # The unbatched array inputs travel as explicit arguments (replicated under shard_map).
    shared_dyn, shared_static = eqx.partition(solver, eqx.is_array)
    messages = [()]  # the value checks' texts, static (set as the member is traced)

    def batch(shared_dyn, models, q0, qd0):
        solver_ = eqx.combine(shared_dyn, shared_static)

        def one(m, a, b):
            sol, code, messages[0] = _member(m, solver_, grid, saveat, a, b)
            return m, sol, code

        axes = (m_axis, q_axis, qd_axis)
        xs = tuple(v if axis == 0 else None for v, axis in zip((models, q0, qd0), axes))
        members = jax.tree.leaves(xs)[0].shape[0]
        if chunk_size is None or members <= chunk_size:
            return jax.vmap(one, in_axes=axes)(models, q0, qd0)
        # Chunks of `chunk_size` members, one after the other (the remainder vmapped apart).
        def chunk_member(x):
            return one(*(v if axis is None else xi
                         for v, xi, axis in zip((models, q0, qd0), x, axes)))  # fmt: skip

        return lax.map(chunk_member, xs, batch_size=chunk_size)

    if mesh is None:
        return *batch(shared_dyn, models, q0, qd0), messages[0]
    P = jax.sharding.PartitionSpec
    spec = lambda axis: P(_AXIS) if axis == 0 else P()  # noqa: E731
    sharded = jax.shard_map(batch, mesh=mesh,
                            in_specs=(P(), spec(m_axis), spec(q_axis), spec(qd_axis)),
                            out_specs=P(_AXIS), check_vma=False)  # fmt: skip
    return *sharded(shared_dyn, models, q0, qd0), messages[0]


# ---- the outer loop, chosen on the concrete batch ---------------------------------------------

#: The structure of a scene's model (for the choice's rule: meshes, force elements), by scene,
#: fixed keywords and swept shapes: found by tracing the scene once (`jax.eval_shape`).
_STRUCTURES: collections.OrderedDict = collections.OrderedDict()


def _structure(scene, fixed, params):
    if isinstance(scene, Model):
        return scene
    key = (scene, repr(sorted(fixed.items())),
           tuple((k, v.shape[1:], str(v.dtype)) for k, v in sorted(params.items())))
    try:
        hit = _STRUCTURES.get(key)
    except TypeError:  # an unhashable scene
        key, hit = None, None
    if hit is None:
        one = {k: jax.ShapeDtypeStruct(v.shape[1:], v.dtype) for k, v in params.items()}
        hit = eqx.filter_eval_shape(lambda p: scene(**fixed, **p), one)
        if key is not None:
            _STRUCTURES[key] = hit
            while len(_STRUCTURES) > 32:
                _STRUCTURES.popitem(last=False)
    return hit


def _contractions(scene, fixed, solver, t0, params, q0, qd0, c_k, c_d, iterations, rest):
    """Every member's contraction estimate ρ at its consistent initial state (and, with
    `rest`, ρ without the meshes' elastic forces), vmapped: `(B,)` arrays, NaN for a member
    whose initialization fails. It runs once per sweep, in milliseconds: compiled at XLA's
    lowest optimization level, as the single run's estimate is."""
    dynamic, static = eqx.partition((scene, fixed, solver), eqx.is_array)
    leaves, treedef = jax.tree.flatten(static)
    dtype = jnp.result_type(float)
    args = (dynamic, float(t0), params, q0, qd0, jnp.asarray(c_k, dtype), jnp.asarray(c_d, dtype))
    try:
        key = _Static(treedef, tuple(leaves))
        hash(key)
    except TypeError:  # an unhashable static leaf: compiled by equinox's filter instead
        return eqx.filter_jit(_member_contractions)(static, iterations, rest, *args)
    return _compiled_contractions(key, iterations, rest, *args)


class _Static:
    """The static part of (scene, fixed, solver) as a hashable key for `jax.jit`."""

    def __init__(self, treedef, leaves):
        self.treedef, self.leaves = treedef, leaves

    def __hash__(self):
        return hash((self.treedef, self.leaves))

    def __eq__(self, other):
        return (isinstance(other, _Static) and self.treedef == other.treedef
                and self.leaves == other.leaves)  # fmt: skip

    def tree(self):
        return jax.tree.unflatten(self.treedef, self.leaves)


def _member_contractions(static, iterations, rest, dynamic, t0, params, q0, qd0, c_k, c_d):
    static = static.tree() if isinstance(static, _Static) else static
    scene, fixed, solver = eqx.combine(dynamic, static)
    q_axis = None if q0 is None or q0.ndim == 1 else 0
    qd_axis = None if qd0 is None or qd0.ndim == 1 else 0

    def one(p, a, b):
        model = scene(**fixed, **p) if not isinstance(scene, Model) else scene
        code, _ = value_check_code(model, a, b)  # (no host callback: `_member`)
        state, result = solver.for_batch(model).init(model, t0, a, b)
        ok = (result == RESULTS.successful) & (code == 0)
        rho = lambda elastic: jnp.where(ok, traced_contraction(  # noqa: E731
            solver, model, state, c_k, c_d, iterations, elastic), jnp.nan)
        return rho(True), (rho(False) if rest else jnp.zeros((), c_k.dtype))

    return jax.vmap(one, in_axes=(0, q_axis, qd_axis))(params, q0, qd0)


_compiled_contractions = jax.jit(_member_contractions, static_argnums=(0, 1, 2, 4),
                                 compiler_options={"xla_backend_optimization_level": 0})


def _choose_outer(scene, fixed, solver, t0, dt, params, q0, qd0, B):
    """`solver` with [`FixedPointOrNewton`][] resolved for the whole batch, the choice, and
    each member's estimate (`(B,)`, NaN where none was made): the rule of
    `FixedPointOrNewton.choose` applied to the largest estimate over the members (so the
    fixed point is taken only where every member contracts safely). Any other strategy is
    kept; a traced batch takes the structural rule (as `simulate` under a transformation)."""
    nan = np.full(B, np.nan)
    if isinstance(solver, Adams):
        return solver, None, nan
    outer = solver.outer
    if not isinstance(outer, FixedPointOrNewton):
        return solver, OuterChoice(outer, float("nan"), "explicit"), nan
    model = _structure(scene, fixed, params)
    if not outer.needs_estimate(model):
        choice = OuterChoice(outer.fixed_point, float("nan"), "rigid")
    elif not is_concrete(scene, params, q0, qd0):
        choice = OuterChoice(outer.structural(model), float("nan"), "traced")
    else:
        c_k, c_d = (float(c) for c in solver.integrator.newton_coefficients(float(dt)))
        rest = bool(model.meshes) and bool(model.forces)
        rhos, rests = _contractions(scene, fixed, solver, t0, params, q0, qd0, c_k, c_d,
                                    outer.iterations, rest)  # fmt: skip
        nan = np.asarray(rhos)
        finite = nan[np.isfinite(nan)]
        rho = float(finite.max()) if finite.size else float("nan")
        rest_max = lambda: float(np.nanmax(np.asarray(rests)))  # noqa: E731
        choice = OuterChoice(outer.decide(model, rho, rest_max), rho, "estimate")
    return dataclasses.replace(solver, outer=choice.strategy), choice, nan


def _with_choice(out: SweepSolution, choice, rhos) -> SweepSolution:
    """The choice in the stats, as `simulate` reports it: `outer_contraction` (each member's
    estimate, `(B,)`) and, for a concrete batch, `outer_strategy` (the strategy's name).
    An Adams sweep has no outer loop: nothing is added."""
    if choice is None:
        return out
    stats = dict(out.solution.stats, outer_contraction=jnp.asarray(rhos))
    if is_concrete(out.solution.stats):
        stats["outer_strategy"] = strategy_name(choice.strategy)
    else:
        stats.pop("outer_strategy", None)
    return dataclasses.replace(out, solution=dataclasses.replace(out.solution, stats=stats))


def _pad(x, pad):
    """Append `pad` copies of the last member (a valid model, unlike zeros)."""
    return jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x


# ---- public entry point -----------------------------------------------------------------------


def sweep(
    scene: Callable[..., Model] | Model,
    params: Mapping | None = None,
    solver: TLISMNI | Adams | None = None,
    t0=0.0,
    t1=1.0,
    dt0=1e-3,
    *,
    saveat: SaveAt = SaveAt(),
    q0=None,
    qd0=None,
    fixed: Mapping | None = None,
    devices=None,
    chunk_size: int | None = None,
    workers: int | None = None,
    distributed: bool = False,
    stepsize_controller=None,
    throw: bool = False,
) -> SweepSolution:
    """Simulate a batch of B scenes that differ in parameters and/or initial state, as one
    compiled program (`jax.vmap` of [`simulate`][] per member).

    **Arguments:**

    - `scene`: builds a member's model, `scene(**fixed, **params_i) -> Model` — e.g.
      `tlismni_jax.scenes.flexible_pendulum` — or a `Model` (then only `q0`/`qd0` vary).
      The function is part of the compiled program's identity: pass the same function
      object to reuse a compilation (a new lambda per call compiles anew).
    - `params`: `{name: array (B, ...)}`: the swept float keywords of `scene`, one row per
      member (for a grid, flatten it: `E, a = np.meshgrid(...); {"young": E.ravel(),
      "initial_angle": a.ravel()}`).
    - `solver`: shared by all members. [`TLISMNI`][] (default `TLISMNI()`), at constant
      steps of `dt0`: with `linear_solver=Auto()` every model takes the sparse path of eq. 5
      (`TLISMNI.for_batch`): it vectorizes across the batch, where the dense path's LU is
      one LAPACK call per member. A member then equals
      `simulate(model, solver.for_batch(model), ...)` to round-off. Or [`Adams`][], the
      explicit predictor–corrector on the independent coordinates: `Adams(order=k)` at
      constant steps (`dt0` must divide t1 − t0), or with `stepsize_controller=
      diffrax.PIDController(rtol=, atol=)` the variable-order, error-controlled run (each
      member its own steps; the batch's loop runs until its last member is done). A member
      equals `simulate(model, solver, t0, t1, dt0, saveat=, stepsize_controller=)` to
      round-off. Of high order, it reaches a given accuracy in far fewer steps on smooth
      rigid-body problems (the seed's pendulum: `benchmarks/README.md`); it is explicit,
      so a stiff mesh needs TLISMNI. Other solvers (`tj.ODE`, a bare integrator) are a
      `ValueError`.
    - `t0`, `t1`, `dt0`, `saveat`: as in `simulate` (the same time grid for every member).
    - `stepsize_controller`: `None` (default) or `diffrax.ConstantStepSize()`: constant
      steps. `diffrax.PIDController(...)`: with `solver=Adams(...)` only.
    - `q0`, `qd0`: initial coordinates/velocities overriding the models': shape `(n,)`
      (shared) or `(B, n)` (one per member); made consistent per member.
    - `fixed`: other keywords of `scene`, the same for all members. Integers and strings
      (`n_elements`, `element`) belong here: they fix the program's shapes.
    - `devices`: `None` (default): the default device. `"all"` or a list of devices: the
      batch axis is sharded over a 1-D `jax.sharding.Mesh` of them (`shard_map` with
      `PartitionSpec("batch")`, outputs `NamedSharding`-ed the same way); B is padded to a
      multiple of the device count with copies of the last member, and the padding is
      stripped. Results equal the unsharded run's. **CPU devices split from one CPU**
      (`XLA_FLAGS=--xla_force_host_platform_device_count=N`) are for tests only: with
      jaxlib 0.10.2 the sharded program hangs in XLA:CPU's runtime above small batches (2
      devices: the rigid pendulum from B = 320, the 8-element cable from B = 16; every
      thread idle, so no error is raised), although it doubles the throughput of one
      unchunked vmap where it completes (rigid pendulum, B = 256); to use a CPU's cores,
      pass `workers=` or run a job of processes with `distributed=True` instead. In a
      multi-controller job (`jax.distributed`), `"all"` lists every process's devices and
      the outputs are global arrays: gather them with
      `jax.experimental.multihost_utils.process_allgather(sol, tiled=True)` before
      `np.asarray` or `sol.member(i)`; `distributed=True` does that for you.
    - `chunk_size`: how many members run vmapped together; a larger batch (per device) runs
      as a `lax.map` over chunks of this size (the results are the same). `None`
      (default): `CPU_CHUNK_SIZE` = 64 on CPU devices, where a chunk whose working set fits
      the caches runs faster than one vmap of a large batch, and the whole batch on
      accelerators.
    - `workers`: `None` (default): one process. An integer N ≥ 2: the batch is split into N
      contiguous slices, each swept in its own worker process, and joined back in order
      (the same results as one process, to round-off). On a CPU this is how a sweep uses
      N cores of one machine from one ordinary script: one XLA:CPU program runs a multibody
      step's small operations on one core, and the in-process alternatives (`devices=` over
      split CPU devices, threads) hang with jaxlib 0.10.2. The workers are started on the
      first call ("spawn": each imports JAX and this package, a few seconds) and kept for
      later calls, each with its own compiled programs; `tlismni_jax.close_workers()` stops
      them. The scene and solver travel by pickle, so `scene` must be importable: a
      function of a module (e.g. `tj.scenes.flexible_pendulum`), not a lambda or a
      function defined in a notebook; a script that uses workers needs the
      `if __name__ == "__main__":` guard, as every program using `multiprocessing` does.
      Not combined with `devices=` or `distributed=`.
    - `distributed`: `False` (default). `True`: this call is one process's part of a
      multi-controller JAX job (`jax.distributed`; N processes on one host or several,
      every one calling `sweep` with the same inputs). Process k sweeps the k-th of N equal
      slices of the batch on its default device (B padded with copies of the last member),
      and every process receives the whole batch, joined in order
      (`multihost_utils.process_allgather`; the same results as one process, to round-off).
      Inputs that differ between processes are a `ValueError` on every process. Start the
      job with `tlismni_jax.launch(["script.py", ...], processes=N)` (N local processes,
      one core each; on several hosts, one `launch` per host with a shared
      `coordinator_address`), or on a cluster by its own launcher (SLURM, MPI); the script
      calls `tlismni_jax.initialize_distributed()` before it computes anything. The job
      and `workers=` run equally fast (`benchmarks/scale_out.py`); the job is for several
      hosts and launched scripts, the pool for a caller that is one process. With one process
      (the script run plainly) the whole batch runs here. CPU processes exchange data
      through JAX's `gloo` collectives. Not combined with `workers=` or `devices=`.
    - `throw`: `False` (default): return every member, failed ones marked (`sol.succeeded`,
      `sol.summary()`, `sol.raise_if_failed()`). `True`: raise [`SweepError`][] listing the
      failed members (the whole solution is attached to it).

    **Returns:** a [`SweepSolution`][]. Its `stats` report the outer loop as `simulate`'s
    do: [`FixedPointOrNewton`][] (the default) is resolved before the batch is traced, by
    the contraction estimate on every member (one vmapped program, milliseconds once
    compiled) and its rule applied to the largest (the fixed point only where every member
    contracts safely): `outer_strategy` (the strategy's name) and `outer_contraction` (each
    member's estimate, `(B,)`, NaN where none was made: a model without meshes and force
    elements, or another strategy asked for).

    Invalid values are a `ValueError` naming the members and what is wrong: a NaN swept
    value before anything is compiled; a non-finite or non-physical value of a member's
    model (a negative density, NaN from the scene) from the checks of `simulate`, which the
    compiled program returns as a code per member rather than raising (a program with a
    host callback is never stored on disk, so a new process would compile it again; this
    one is loaded).
    Cost: every step's loops run until the slowest member of the batch has converged, so a
    member that needs many iterations sets the pace of all; once a member has failed, its
    later steps are of zero length (and discarded) and cost next to nothing.
    """
    out = _sweep(scene, params, solver, t0, t1, dt0, saveat=saveat, q0=q0, qd0=qd0, fixed=fixed,
                 devices=devices, chunk_size=chunk_size, workers=workers,
                 distributed=distributed, stepsize_controller=stepsize_controller)
    out = _raise_on_values(out)
    return out.raise_if_failed() if throw else out


_CALL = "sweep(scene, params, solver, t0, t1, dt0)"


def _check_solver(solver, stepsize_controller):
    """A solver `sweep` can batch: TLISMNI at constant steps, or Adams (constant steps or a
    `PIDController`); anything else is a `ValueError` naming the fix."""
    if solver is not None and not isinstance(solver, (TLISMNI, Adams)):
        if isinstance(solver, ODE):
            hint = (" tj.ODE's diffrax solvers are not batched by sweep: use tj.Adams(order=k) "
                    "(the same reduced ODE, explicit, of order k), or jax.vmap over "
                    "tj.simulate.")  # fmt: skip
        elif isinstance(solver, AbstractNewmarkFamily):
            hint = f" Wrap the integrator: TLISMNI(integrator={type(solver).__name__}(...))."
        else:
            hint = ""
        raise ValueError(f"{_CALL}: solver must be tj.TLISMNI(...) (default), or tj.Adams(...) "
                         f"for the explicit Adams predictor-corrector; got "
                         f"{type(solver).__name__}.{hint}")  # fmt: skip
    if isinstance(solver, Adams):
        if solver.tlismni is not None and not isinstance(solver.tlismni, TLISMNI):
            raise ValueError(f"Adams(tlismni=...) must be a tlismni_jax.TLISMNI; got "
                             f"{type(solver.tlismni).__name__}.")  # fmt: skip
    elif stepsize_controller is not None and type(stepsize_controller).__name__ != \
            "ConstantStepSize":  # fmt: skip
        raise ValueError(f"{_CALL}: a TLISMNI sweep runs constant steps of dt0; "
                         f"stepsize_controller={type(stepsize_controller).__name__}(...) is for "
                         "solver=tj.Adams(...) (error-controlled TLISMNI is not batched).")


def _sweep(scene, params, solver, t0, t1, dt0, *, saveat, q0, qd0, fixed, devices=None,
           chunk_size=None, workers=None, distributed=False, stepsize_controller=None):
    """`sweep` but for its last checks (`_raise_on_values`, `throw`): what a worker process
    or a process of a job runs for its slice (the caller reports the whole batch)."""
    check_model_and_solver(_CALL, scene, solver if isinstance(solver, (TLISMNI, Model)) else None,
                           scene=True)  # fmt: skip
    _check_solver(solver, stepsize_controller)
    solver = default_solver() if solver is None else solver
    if not isinstance(saveat, SaveAt):
        raise ValueError(f"saveat must be a tlismni_jax.SaveAt; got {type(saveat).__name__}.")
    for name, v in (("params", params), ("fixed", fixed)):
        if v is not None and not isinstance(v, Mapping):
            raise ValueError(f"{name} must be a dict {{name: value}} of scene keywords (e.g. "
                             f"params={{'length': np.linspace(0.3, 0.5, 8)}}); got "
                             f"{type(v).__name__}.")  # fmt: skip
    params = {} if params is None else dict(params)
    fixed = {} if fixed is None else dict(fixed)
    if isinstance(scene, Model):
        if params or fixed:
            raise ValueError("scene is a Model: there are no keywords to sweep; pass the scene "
                             "function (e.g. tj.scenes.rigid_pendulum) to sweep parameters.")
    elif callable(scene):
        if clash := set(params) & set(fixed):
            raise ValueError(f"keywords {sorted(clash)} are both swept and fixed.")
    else:
        raise ValueError(f"scene must be a function returning a Model, or a Model; got "
                         f"{type(scene).__name__}.")  # fmt: skip
    # lists and tuples as arrays (tracers and arrays stay as they are)
    params = {k: v if hasattr(v, "dtype") else np.asarray(v) for k, v in params.items()}
    B = _batch_size(params, q0, qd0)
    params = {k: jnp.asarray(v) for k, v in params.items()}
    q0 = None if q0 is None else jnp.asarray(q0)
    qd0 = None if qd0 is None else jnp.asarray(qd0)
    _check_finite([*((f"params[{k!r}]", v) for k, v in params.items()), ("q0", q0), ("qd0", qd0)])
    times = (t0, t1, dt0)
    if isinstance(solver, Adams):
        grid = adams_plan(solver, saveat, t0, t1, dt0, stepsize_controller)
        t0, dt = grid.t0, None
    else:
        t0, dt, n_steps, last_dt = time_grid(t0, t1, dt0)
        grid = (t0, dt, last_dt, n_steps)

    if workers is not None:
        if not (isinstance(workers, int) and not isinstance(workers, bool) and workers >= 1):
            raise ValueError(f"workers must be a positive integer or None; got {workers!r}.")
        if devices is not None:
            raise ValueError("workers= and devices= cannot be combined: pass one of them.")
    if not isinstance(distributed, bool):
        raise ValueError(f"distributed must be True or False; got {distributed!r}.")
    if distributed and (workers is not None or devices is not None):
        raise ValueError("distributed=True runs each process's slice on its own default device: "
                         "it takes neither workers= nor devices= (launch one process per core "
                         "or per accelerator instead).")  # fmt: skip
    if chunk_size is not None and not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ValueError(f"chunk_size must be a positive integer or None; got {chunk_size!r}.")
    solver, choice, rhos = _choose_outer(scene, fixed, solver, t0, dt, params, q0, qd0, B)
    kwargs = dict(saveat=saveat, fixed=fixed, chunk_size=chunk_size,
                  stepsize_controller=stepsize_controller)
    if workers is not None and workers > 1 and B > 1:
        _sweep_workers.check_picklable(scene, solver)
        out = _sweep_workers.run(_sweep, workers, B, scene, params, solver, *times, q0, qd0,
                                 kwargs)  # fmt: skip
        models, sol = out.models, out.solution
    elif distributed and B > 1 and jax.process_count() > 1:
        models, sol = _sweep_workers.run_distributed(_sweep, B, scene, params, solver, *times,
                                                     q0, qd0, kwargs)  # fmt: skip
    else:
        models, sol = _sweep_here(scene, fixed, solver, grid, saveat, params, q0, qd0, devices,
                                  chunk_size, B)  # fmt: skip
    return _with_choice(SweepSolution(solution=sol, models=models, params=params), choice, rhos)


def _sweep_here(scene, fixed, solver, grid, saveat, params, q0, qd0, devices, chunk_size, B):
    """The batch in this process: on its default device, or sharded over `devices`.
    Returns (models, solution) with the value checks' codes and messages in its stats
    (`_VALUE_CODES`, `_VALUE_MESSAGES`)."""
    mesh = _resolve_devices(devices)
    pad = 0 if mesh is None else -B % mesh.devices.size
    padded = lambda v: v if v is None or v.ndim == 1 else _pad(v, pad)  # noqa: E731
    run_params = {k: _pad(v, pad) for k, v in params.items()}
    run_q0, run_qd0 = padded(q0), padded(qd0)
    if chunk_size is None:
        platforms = {d.platform for d in (jax.devices() if mesh is None else mesh.devices.flat)}
        chunk_size = CPU_CHUNK_SIZE if platforms == {"cpu"} else None
    batched = not isinstance(scene, Model)
    models = _build(scene, fixed, run_params) if batched else scene
    models, sol, codes, messages = _sweep_program(models, batched, solver, grid, saveat, run_q0,
                                                  run_qd0, mesh, chunk_size)  # fmt: skip
    if pad:
        models, sol, codes = jax.tree.map(lambda x: x[:B], (models, sol, codes))
    stats = dict(sol.stats, **{_VALUE_CODES: codes, _VALUE_MESSAGES: messages})
    return models, dataclasses.replace(sol, stats=stats)


#: Where the value checks' results travel in a slice's stats (from workers and the processes
#: of a job too) to the top of `sweep`, which removes them (`_raise_on_values`).
_VALUE_CODES, _VALUE_MESSAGES = "_value_check", "_value_check_messages"


def _raise_on_values(out: SweepSolution) -> SweepSolution:
    """The value checks of every member (`value_check_code`, computed in the program): one
    `ValueError` naming the members whose values are invalid and what is wrong; a traced
    batch is marked by `eqx.error_if` instead (outside the sweep's program)."""
    stats = dict(out.solution.stats)
    codes, messages = stats.pop(_VALUE_CODES), stats.pop(_VALUE_MESSAGES)
    out = dataclasses.replace(out, solution=dataclasses.replace(out.solution, stats=stats))
    if not is_concrete(codes):
        return eqx.error_if(out, jnp.any(codes != 0), "sweep: members have NaN or Inf or "
                            "non-physical values (masses, materials) in their parameters or "
                            "initial states.")  # fmt: skip
    codes = np.asarray(codes)
    bad = np.nonzero(codes)[0]
    if bad.size:
        lines = [f"  {out._label(int(i))}: {messages[int(codes[i]) - 1]}" for i in bad[:10]]
        more = [f"  ... and {bad.size - 10} more"] if bad.size > 10 else []
        raise ValueError("\n".join([f"sweep: {bad.size} of {len(codes)} member"
                                    f"{'s' * (len(codes) != 1)} have invalid values (fix "
                                    "them, or leave those members out):", *lines, *more]))
    return out
