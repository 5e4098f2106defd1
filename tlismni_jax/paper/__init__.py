"""The paper's numerical experiments (section 6), as `tlismni paper` runs them.

Each example is one function that takes a `PaperConfig`, runs the example with TLISMNI
(trapezoidal Newmark and HHT α = −0.1) and with the explicit Adams baseline, writes its
figures into `cfg.out` and returns its section of results.json:

- `rigid.example_rigid_pendulum`: the rigid bar on a spherical joint (Figs. 2–3);
- `flexible.example_flexible_pendulum`: the same bar made flexible, ANCF beam elements
  (Figs. 4–7).

`run(cfg)` runs `EXAMPLES` in order and writes results.json; `report.print_summary` prints
its tables. This module itself imports only the standard library (the examples load on first
use), so that the command line reads `FLEX_DT_MAX` without importing JAX.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

#: rtol = atol of the explicit Adams baseline (section 6's comparison method) in `tlismni
#: paper`: the loosest of 1e-6, 3e-7 and 1e-7 whose CG-height error on the rigid pendulum
#: (0–2 s) is below TLISMNI's at the default h = 1e-3 (measured: 6.4e-6 m, against 8.1e-6 m
#: for Newmark; 1e-6 gives 1.6e-5 m). On the flexible pendulum the explicit method's step is
#: bounded by stability (h ω_max ≲ 1), not by this tolerance.
ADAMS_TOL = 3e-7

#: Largest --flex-dt accepted. The outer loop is a fixed-point iteration on (q̈, λ) whose
#: contraction rate is about (1+α) β (h ω_max)² (β = 1/4 for the trapezoidal rule, (1−α)²/4
#: for HHT): it diverges once h ω_max ≥ 2 (Newmark) or 1.92 (HHT α = −0.1). The beam's highest
#: frequency at E = 2e7 N/m² is ω_max ≈ 1.28e4 rad/s with 6 elements and 1.36e4 with 8, so
#: beyond 1.5e-4 s no run can converge.
FLEX_DT_MAX = 1.5e-4


@dataclass(frozen=True)
class PaperConfig:
    out: Path
    dt: float = 1e-3
    t1: float = 2.0
    t0: float = 0.0
    flex_dt: float = 1e-4
    flex_t1: float = 1.0
    adams_tol: float = ADAMS_TOL


def _examples():
    """The paper's examples, in order: (name, function of a `PaperConfig` returning its
    results section)."""
    from .flexible import example_flexible_pendulum
    from .rigid import example_rigid_pendulum

    return [
        ("rigid_pendulum", example_rigid_pendulum),
        ("flexible_pendulum", example_flexible_pendulum),
    ]


def __getattr__(name):  # EXAMPLES imports the examples (and JAX) on first use
    if name == "EXAMPLES":
        return _examples()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def run(cfg: PaperConfig) -> dict:
    """Run every example into `cfg.out` (an existing directory) and write `results.json`
    there: the machine, the settings, each example's section and the wall time, JSON-safe
    (NaN as null). Returns what was written."""
    from .._records import jsonable, machine, write_json

    start = time.perf_counter()
    results = {
        "machine": machine(),
        "settings": {"t0": cfg.t0, "t1": cfg.t1, "dt": cfg.dt, "flex_t1": cfg.flex_t1,
                     "flex_dt": cfg.flex_dt},  # fmt: skip
        "examples": {},
    }
    for name, fn in _examples():
        results["examples"][name] = fn(cfg)
    results["wall_time_s"] = time.perf_counter() - start
    results = jsonable(results)
    write_json(cfg.out / "results.json", results)
    return results


def failed(results: dict) -> bool:
    """Whether any run of `run`'s results recorded an error."""
    return any("error" in m for sec in results["examples"].values()
               for group in ("methods", "runs") for m in sec.get(group, {}).values())  # fmt: skip
