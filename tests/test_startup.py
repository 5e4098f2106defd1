"""What a first result pays for beyond its own programs: a model's build and a simulate's
host work compile nothing op by op, and the one-time solves of the initialization need no
LAPACK (whose kernels a new process loads from SciPy before it can run a program calling
them)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import run_child

import tlismni_jax as tj
from tlismni_jax._linalg import dense

_CHILD = r"""
import json, logging, sys
import jax
import tlismni_jax as tj

names = []

class Names(logging.Handler):
    def emit(self, record):
        message = record.getMessage()
        if message.startswith("Compiling "):
            names.append(message.split()[1])

jax.config.update("jax_log_compiles", True)
logging.getLogger("jax").addHandler(Names())
logging.getLogger("jax").setLevel(logging.WARNING)
models = [tj.scenes.rigid_pendulum(initial_angle=0.2),
          tj.scenes.flexible_pendulum(n_elements=2, element="planar_cable")]
for model in models:
    sol = tj.simulate(model, tj.TLISMNI(), 0.0, 0.01, 1e-3)
    assert bool(sol.succeeded) and int(sol.failed_step) == -1
print("RESULT " + json.dumps(names))
"""

#: The compiled programs of a build and a simulate: the init, the time loop and the
#: outer loop's contraction estimate (kept programs, `_programs`: named after their key),
#: and the ANCF shape functions' derivatives at the quadrature points.
_PROGRAMS = ("jit(_init_compiled_", "jit(integrate_program_", "jit(_spectral_radius_",
             "jit(bases)")  # fmt: skip


def test_build_and_simulate_compile_no_operation_on_its_own():
    """In a fresh process, building the seed's rigid pendulum and a cable and simulating
    them compiles only their programs: every other operation runs in NumPy
    (`_misc.array_namespace`) or moves data with `jax.device_put`. (An eager `jax.numpy`
    operation would log a compile of its own, e.g. `jit(stack)`, whether or not JAX's
    persistent cache then holds it.)"""
    names = run_child(_CHILD)
    assert [n for n in names if not n.startswith(_PROGRAMS)] == []


@pytest.mark.parametrize("n", [1, 2, 5, 11, 40])
def test_solve_once_matches_lapack(n):
    """Partial pivoting (a zero leading entry needs a row swap), vector and matrix right-hand
    sides: equal to LAPACK's solve to a few ulps times the condition number, both being
    backward stable (Higham, *Accuracy and Stability of Numerical Algorithms*, §9)."""
    rng = np.random.default_rng(n)
    A = rng.standard_normal((n, n)) + n * np.eye(n) * (n == 1)
    if n > 1:
        A[0, 0] = 0.0
    b, B = rng.standard_normal(n), rng.standard_normal((n, 3))
    tol = 50 * np.finfo(float).eps * np.linalg.cond(A)
    for rhs in (b, B):
        x = np.asarray(jax.jit(dense.solve_once)(A, rhs))
        ref = np.linalg.solve(A, rhs)
        assert np.max(np.abs(x - ref)) <= tol * np.max(np.abs(ref))


def test_solve_once_of_a_singular_matrix_is_not_finite():
    assert not np.any(np.isfinite(np.asarray(dense.solve_once(jnp.zeros((3, 3)), jnp.ones(3)))))


def test_the_rigid_initialization_calls_no_lapack():
    """The seed's rigid pendulum: neither its initialization nor its time loop calls LAPACK,
    so a new process loads their executables without SciPy's LAPACK."""
    model = tj.scenes.rigid_pendulum()
    solver = tj.TLISMNI()
    text = jax.jit(lambda m: solver.for_init().init(m, 0.0, None, None)).lower(model).as_text()
    assert "lapack" not in text


@pytest.mark.parametrize("outer", [None, "modified_newton"])
def test_a_repeated_simulate_makes_no_module(outer, monkeypatch):
    """A public call made again builds no equinox Module on its host path: making one costs
    tens of microseconds (an equinox Module's bound method is itself a Module, made at
    every attribute access), and the host work of a short run on a small model is as
    large as its steps (benchmarks/README.md, large meshes). Counted at equinox's
    metaclass, through which every Module is made; the default solver (its outer loop
    chosen at the call) and an explicit strategy."""
    import equinox as eqx

    model = tj.scenes.rigid_pendulum()
    solver = tj.TLISMNI() if outer is None else tj.TLISMNI(outer=tj.ModifiedNewton())
    saveat = tj.SaveAt(steps=False)
    first = tj.simulate(model, solver, 0.0, 0.01, 1e-3, saveat=saveat)
    meta = type(eqx.Module)
    made = []
    original = meta.__call__

    def counting(cls, *args, **kwargs):
        made.append(cls.__name__)
        return original(cls, *args, **kwargs)

    monkeypatch.setattr(meta, "__call__", counting)
    again = tj.simulate(model, solver, 0.0, 0.01, 1e-3, saveat=saveat)
    monkeypatch.undo()
    assert made == []
    np.testing.assert_array_equal(again.q, first.q)
