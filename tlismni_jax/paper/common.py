"""What both of section 6's examples share: the TLISMNI integrators they are run with, the timing
of a run (compilation apart from run time) for TLISMNI and for the explicit Adams baseline, and
the saved states as one pytree type for the post-processing."""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

import tlismni_jax as tj


def integrators():
    """The integrators every example is run with: (key, label, integrator)."""
    return [
        ("newmark", "Newmark trapezoidal (γ=1/2, β=1/4)", tj.Newmark()),
        ("hht_alpha_-0.1", "HHT α=−0.1", tj.HHT(alpha=-0.1)),
    ]


def timed_simulate(model, solver, t0, t1, dt, **kwargs):
    """Run `simulate` twice with identical arguments: the first call compiles, the second is
    pure run time. Returns (solution, compile_time_s, run_time_s)."""
    times, sol = [], None
    for _ in range(2):
        start = time.perf_counter()
        sol = tj.simulate(model, solver, t0, t1, dt, **kwargs)
        jax.block_until_ready(sol.q)
        times.append(time.perf_counter() - start)
    return sol, max(times[0] - times[1], 0.0), times[1]


def timed_adams(model, t0, t1, ts, tol):
    """The adaptive explicit Adams baseline (`tj.Adams()` with a `PIDController`, rtol = atol
    = `tol`) saved at the distinct times of `ts`, timed without a second full run: a first
    call over [t0, t0 + 1e-6 (t1 − t0)] with as many save times compiles the same program
    (times and tolerances are traced; a few steps), then the run. Returns (solution,
    compile_time_s, run_time_s)."""
    ts = np.unique(np.asarray(ts, dtype=float))
    tol = jnp.asarray(tol)
    controller = diffrax.PIDController(rtol=tol, atol=tol)

    def run(t_end, save):
        return tj.simulate(model, tj.Adams(), t0, t_end, saveat=tj.SaveAt(t0=False, t1=False,
                           ts=save), stepsize_controller=controller)  # fmt: skip

    short = t0 + 1e-6 * (t1 - t0)
    start = time.perf_counter()
    jax.block_until_ready(run(short, np.linspace(t0, short, ts.size)).q)
    t_compile = time.perf_counter() - start
    start = time.perf_counter()
    sol = run(t1, ts)
    jax.block_until_ready(sol.q)
    return sol, t_compile, time.perf_counter() - start


class Trajectory(NamedTuple):
    """The saved states of a solution of any method (TLISMNI, Adams): what the post-processing
    reads, as one pytree type, so that its compiled programs serve every method."""

    ts: Any
    q: Any
    qd: Any
    qdd: Any


def trajectory(sol):
    return Trajectory(sol.ts, sol.q, sol.qd, sol.qdd)

