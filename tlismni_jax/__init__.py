"""tlismni_jax: a differentiable JAX implementation of the two-loop implicit sparse matrix
numerical integration (TLISMNI) method for constrained multibody systems.

The solver runs in float64 by default: importing this package enables JAX's x64 mode (set
the environment variable ``TLISMNI_JAX_X64=0`` before importing to leave JAX's setting as it
is). A model built with ``dtype=jnp.float32`` runs in float32.
"""

import os as _os

import jax as _jax

if _os.environ.get("TLISMNI_JAX_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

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
from ._version import __version__ as __version__
