"""tlismni_jax: a differentiable JAX implementation of the two-loop implicit sparse matrix
numerical integration (TLISMNI) method for constrained multibody systems.

The solver runs in float64 by default: importing this package enables JAX's x64 mode (set
the environment variable ``TLISMNI_JAX_X64=0`` before importing to leave JAX's setting as it
is). A model built with ``dtype=jnp.float32`` runs in float32.

Compiled programs are kept in JAX's persistent compilation cache, by default in
``~/.cache/tlismni_jax/xla`` (``$XDG_CACHE_HOME`` where set), so a new process loads what an
earlier one compiled; ``TLISMNI_JAX_CACHE=0`` turns that off, ``TLISMNI_JAX_CACHE=DIR``
chooses the directory, and a ``JAX_COMPILATION_CACHE_DIR`` of your own is kept.

Two XLA:CPU options are added to ``XLA_FLAGS`` when the package is imported before JAX's
backend starts (jaxlib 0.10):

- the elemental fusion emitter (``--xla_cpu_use_fusion_emitters=false``): about half the
  compile time, the same run time; ``TLISMNI_JAX_FAST_COMPILE=0`` leaves XLA's default;
- small loops compiled as one kernel each (``xla_cpu_small_while_loop_byte_threshold``,
  through ``--xla_backend_extra_options``, and XLA's YNNPACK dot fusions off,
  ``--xla_cpu_experimental_ynn_fusion_type=``): a loop whose iteration touches less than
  `SMALL_LOOP_BYTES` runs without a runtime dispatch per operation, which for a rigid
  system's loops and a mesh's Newton iterations is most of their time;
  ``TLISMNI_JAX_SMALL_LOOPS=0`` leaves XLA's defaults (1 KB, YNNPACK dots).

The public names load on first use (PEP 562), so that ``import tlismni_jax`` and the
``tlismni`` command line start without importing JAX.
"""

import importlib as _importlib
import os as _os
import sys as _sys
from typing import TYPE_CHECKING

from ._version import __version__ as __version__


def _configure_jax():
    """float64, and JAX's persistent compilation cache in the user's cache directory, so that
    a program compiled once (a scene's time loop: seconds) is loaded from disk by the next
    process. Through the environment for a JAX not yet imported (it reads these variables on
    import; child processes inherit them), else through `jax.config`. A cache directory the
    user chose (`JAX_COMPILATION_CACHE_DIR` or `jax.config`) is kept; `TLISMNI_JAX_CACHE=0`
    leaves the cache off, `TLISMNI_JAX_CACHE=DIR` puts it in DIR."""
    env = _os.environ
    jax = _sys.modules.get("jax")
    settings = {}
    if env.get("TLISMNI_JAX_X64", "1") != "0":
        settings["jax_enable_x64"] = True
    cache = env.get("TLISMNI_JAX_CACHE", "1")
    chosen = env.get("JAX_COMPILATION_CACHE_DIR") or (
        jax is not None and jax.config.jax_compilation_cache_dir)
    if cache != "0" and not chosen:
        if cache == "1":
            base = env.get("XDG_CACHE_HOME") or _os.path.join(_os.path.expanduser("~"), ".cache")
            cache = _os.path.join(base, "tlismni_jax", "xla")
        settings["jax_compilation_cache_dir"] = cache
        # Every program, not only those that took over 1 s to compile (JAX's default): a
        # model's build and first simulate also compile ~20 small programs, which load from
        # disk in a fraction of the time they take to compile.
        if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in env:
            settings["jax_persistent_cache_min_compile_time_secs"] = 0.0
    for name, value in settings.items():
        if jax is not None:
            jax.config.update(name, value)
        else:
            env[name.upper()] = "1" if value is True else str(value)


#: XLA:CPU emits fusions with its older elemental emitter instead of the MLIR fusion
#: emitters: a `simulate` program compiles in about half the time, and runs as fast (the
#: seed's pendulums, measured with `benchmarks/latency.py`). Applied only with the jaxlib
#: releases known to take the flag (an unknown XLA flag aborts the process).
_FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"
_FAST_COMPILE_JAXLIB = ("0.10.",)
#: XLA:CPU runs a while loop whose iteration's estimated memory traffic is below this many
#: bytes as one compiled kernel (`SmallWhileLoopHoistingPass`; XLA's default is 1 KB), where
#: it otherwise dispatches each of the body's kernels from its runtime at every iteration:
#: the rigid pendulum's step, about 400 small kernels, is dispatch-bound, and so are the
#: outer loops of the 16- and 64-element cables. Larger loops (a 256-element cable's) gain
#: too, but the beam's Newton program then compiles in twice the time, hence this bound
#: (`benchmarks/small_loops.py`, `benchmarks/latency.py`).
SMALL_LOOP_BYTES = 4_000_000
#: A loop that holds a YNNPACK fusion is never one kernel, and XLA:CPU fuses dots of the
#: sizes the two loops use (band chunks, Newton blocks) into YNNPACK calls; without them
#: those dots are compiled inline. Off with the threshold above, as one setting.
_NO_LIBRARY_DOTS_FLAG = "--xla_cpu_experimental_ynn_fusion_type="


def _configure_xla():
    """`_FAST_COMPILE_FLAG` and the small-loop settings in `XLA_FLAGS`, which XLA reads
    when its CPU backend starts: so only before that (first computation), each unless
    `XLA_FLAGS` already sets it or its opt-out variable is 0 (see the module docstring)."""
    env = _os.environ
    flags = env.get("XLA_FLAGS", "")
    add = []
    wanted = lambda variable, flag: env.get(variable, "1") != "0" and flag not in flags  # noqa: E731
    if wanted("TLISMNI_JAX_FAST_COMPILE", "xla_cpu_use_fusion_emitters"):
        add.append(_FAST_COMPILE_FLAG)
    if wanted("TLISMNI_JAX_SMALL_LOOPS", "xla_backend_extra_options"):
        add.append("--xla_backend_extra_options="
                   f"xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}")
    if wanted("TLISMNI_JAX_SMALL_LOOPS", "xla_cpu_experimental_ynn_fusion_type"):
        add.append(_NO_LIBRARY_DOTS_FLAG)
    if not add:
        return
    if "jax" in _sys.modules:
        try:
            from jax._src import xla_bridge

            if xla_bridge._backends:  # started: the flag would not be read now
                return
        except (ImportError, AttributeError):
            return
    if not _jaxlib_version().startswith(_FAST_COMPILE_JAXLIB):
        return
    env["XLA_FLAGS"] = " ".join([flags, *add]).strip()


def _jaxlib_version() -> str:
    """jaxlib's version, read from `jaxlib/version.py` without importing jaxlib (or
    `importlib.metadata`: a tenth of a second each); "" when it cannot be read."""
    import importlib.util
    import re

    try:
        spec = importlib.util.find_spec("jaxlib")
        path = _os.path.join(_os.path.dirname(spec.origin), "version.py")
        with open(path) as f:
            match = re.search(r'^_version(?:: str)? = "([^"]+)"', f.read(), re.MULTILINE)
        return match.group(1) if match else ""
    except Exception:  # noqa: BLE001 - no jaxlib or another layout: leave XLA as it is
        return ""


_configure_jax()
_configure_xla()

#: Each public name and the module that defines it.
_EXPORTS = {
    "scenes": ".scenes",
    "area_ratio": "._analysis",
    "beam_position": "._analysis",
    "constraint_residuals": "._analysis",
    "deformation_gradient": "._analysis",
    "energies": "._analysis",
    "midpoint_deflection": "._analysis",
    "natural_frequencies": "._analysis",
    "static_equilibrium": "._analysis",
    "system_nonzeros": "._analysis",
    "zero_crossings": "._analysis",
    "load_results": "._disk",
    "simulate_to_disk": "._disk",
    "ODE": "._driver",
    "Adams": "._driver",
    "simulate": "._driver",
    "FitResult": "._fit",
    "fit": "._fit",
    "make_consistent": "._integrator.consistent",
    "AbstractLinearSolver": "._integrator.linear_solver",
    "Auto": "._integrator.linear_solver",
    "Dense": "._integrator.linear_solver",
    "RangeSpace": "._integrator.linear_solver",
    "HHT": "._integrator.newmark",
    "AbstractNewmarkFamily": "._integrator.newmark",
    "Newmark": "._integrator.newmark",
    "AbstractOuterLoop": "._integrator.outer",
    "Anderson": "._integrator.outer",
    "FixedPoint": "._integrator.outer",
    "FixedPointOrNewton": "._integrator.outer",
    "ModifiedNewton": "._integrator.outer",
    "Newton": "._integrator.outer",
    "AbstractPartitionPolicy": "._integrator.partition",
    "EveryStep": "._integrator.partition",
    "Fixed": "._integrator.partition",
    "OnIllConditioning": "._integrator.partition",
    "TLISMNI": "._integrator.tlismni",
    "State": "._integrator.tlismni",
    "StepStats": "._integrator.tlismni",
    "ELEMENTS": "._model.ancf",
    "ANCFMesh": "._model.ancf",
    "MeshHandle": "._model.builder",
    "ModelBuilder": "._model.builder",
    "Model": "._model.model",
    "ConstraintRedundancy": "._model.redundancy",
    "RedundantConstraintsWarning": "._model.redundancy",
    "RecompileWarning": "._model.builder",
    "redundant_constraints": "._model.redundancy",
    "remove_redundant_constraints": "._model.redundancy",
    "RESULTS": "._results",
    "SaveAt": "._saveat",
    "SimulationError": "._simulate",
    "Solution": "._solution",
    "SweepError": "._sweep",
    "SweepSolution": "._sweep",
    "sweep": "._sweep",
    "close_workers": "._sweep_workers",
    "initialize_distributed": "._sweep_workers",
    "launch": "._sweep_workers",
}

__all__ = sorted([*_EXPORTS, "__version__"])

#: Names of earlier versions, and what replaces them.
_REPLACED = {
    "simulate_adaptive": "tj.simulate(model, tj.TLISMNI(), t0, t1, dt0, "
                         "stepsize_controller=diffrax.PIDController(rtol=, atol=))",
    "simulate_adams": "tj.simulate(model, tj.Adams(), t0, t1, dt0)",
    "simulate_diffrax": "tj.simulate(model, tj.ODE(diffrax.Tsit5()), t0, t1, dt0)",
    "AdaptiveSolution": "tj.Solution",
    "AdamsSolution": "tj.Solution",
    "DiffraxSolution": "tj.Solution",
}  # fmt: skip


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        hint = f"; use {_REPLACED[name]}" if name in _REPLACED else ""
        raise AttributeError(f"module 'tlismni_jax' has no attribute {name!r}{hint}")
    value = _importlib.import_module(module, __name__)
    if module != f".{name}":  # a name defined in the module, not the module itself
        value = getattr(value, name)
    globals()[name] = value
    return value


def __dir__():
    return __all__


if TYPE_CHECKING:
    from . import scenes as scenes
    from ._analysis import area_ratio as area_ratio
    from ._analysis import beam_position as beam_position
    from ._analysis import constraint_residuals as constraint_residuals
    from ._analysis import deformation_gradient as deformation_gradient
    from ._analysis import energies as energies
    from ._analysis import midpoint_deflection as midpoint_deflection
    from ._analysis import natural_frequencies as natural_frequencies
    from ._analysis import static_equilibrium as static_equilibrium
    from ._analysis import system_nonzeros as system_nonzeros
    from ._analysis import zero_crossings as zero_crossings
    from ._disk import load_results as load_results
    from ._disk import simulate_to_disk as simulate_to_disk
    from ._driver import ODE as ODE
    from ._driver import Adams as Adams
    from ._driver import simulate as simulate
    from ._fit import FitResult as FitResult
    from ._fit import fit as fit
    from ._integrator.consistent import make_consistent as make_consistent
    from ._integrator.linear_solver import AbstractLinearSolver as AbstractLinearSolver
    from ._integrator.linear_solver import Auto as Auto
    from ._integrator.linear_solver import Dense as Dense
    from ._integrator.linear_solver import RangeSpace as RangeSpace
    from ._integrator.newmark import HHT as HHT
    from ._integrator.newmark import AbstractNewmarkFamily as AbstractNewmarkFamily
    from ._integrator.newmark import Newmark as Newmark
    from ._integrator.outer import AbstractOuterLoop as AbstractOuterLoop
    from ._integrator.outer import Anderson as Anderson
    from ._integrator.outer import FixedPoint as FixedPoint
    from ._integrator.outer import FixedPointOrNewton as FixedPointOrNewton
    from ._integrator.outer import ModifiedNewton as ModifiedNewton
    from ._integrator.outer import Newton as Newton
    from ._integrator.partition import AbstractPartitionPolicy as AbstractPartitionPolicy
    from ._integrator.partition import EveryStep as EveryStep
    from ._integrator.partition import Fixed as Fixed
    from ._integrator.partition import OnIllConditioning as OnIllConditioning
    from ._integrator.tlismni import TLISMNI as TLISMNI
    from ._integrator.tlismni import State as State
    from ._integrator.tlismni import StepStats as StepStats
    from ._model.ancf import ELEMENTS as ELEMENTS
    from ._model.ancf import ANCFMesh as ANCFMesh
    from ._model.builder import MeshHandle as MeshHandle
    from ._model.builder import ModelBuilder as ModelBuilder
    from ._model.builder import RecompileWarning as RecompileWarning
    from ._model.model import Model as Model
    from ._model.redundancy import ConstraintRedundancy as ConstraintRedundancy
    from ._model.redundancy import RedundantConstraintsWarning as RedundantConstraintsWarning
    from ._model.redundancy import redundant_constraints as redundant_constraints
    from ._model.redundancy import remove_redundant_constraints as remove_redundant_constraints
    from ._results import RESULTS as RESULTS
    from ._saveat import SaveAt as SaveAt
    from ._simulate import SimulationError as SimulationError
    from ._solution import Solution as Solution
    from ._sweep import SweepError as SweepError
    from ._sweep import SweepSolution as SweepSolution
    from ._sweep import sweep as sweep
    from ._sweep_workers import close_workers as close_workers
    from ._sweep_workers import initialize_distributed as initialize_distributed
    from ._sweep_workers import launch as launch
