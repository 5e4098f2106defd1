"""Large meshes: our step against Exudyn's on the planar cable, mesh by mesh (issue 30).

    pip install .[peers]
    python benchmarks/peers/meshes.py [--sizes 16 64 256 1024] [--quick] [--rounds 5]
                                      [--no-profile] [--no-pin]

The scene: `tj.scenes.flexible_pendulum(n_elements=N, element="planar_cable")` (E = 2e7, pinned
at node 0, released horizontal) and N Exudyn `ObjectANCFCable2D` elements on the same mesh
(exudyn_models.cable). 20 steps at dt = 1e-4, per step in µs.

- ours: `TLISMNI(outer=Newton())`, `TLISMNI(outer=ModifiedNewton())` at the default
  tolerances, and both at rtol = atol = 1e-6; the sparse path. Compile time (first call
  minus the best later one) apart from the run time (best round).
- Exudyn: generalized-α with its sparse solver (`EigenSparse`; `EigenSparseSymmetric` is not
  available in 1.13) at its default settings (ρ∞ = 0.9, modified Newton, relative tolerance
  1e-8), and at relative tolerance 1e-6.

Each code is checked against its own converged solution at the same step (ours: Newton at
rtol = atol = 1e-10, down to its round-off floor; Exudyn: full Newton at the tightest of
1e-12, 1e-11, 1e-10 it reaches): the tip position after 20 steps, in metres. The runs are
interleaved, R rounds of [every configuration], best round counts, both codes pinned to one
core (`os.sched_setaffinity`, before JAX starts its threads). On a shared machine the
absolute times drift; the ratios of one round are what compare. `ratio`: our faster default-
tolerance configuration over Exudyn's default, the best round's, beside issue 30's targets;
`fastest`: each code's fastest configuration (either tolerance) against the other's.

The profile (skip with --no-profile) times our step's pieces in isolation at each size, each
jitted alone, best of 20: the force evaluation, the Newton band's assembly, its factorization,
a solve with it, the mass matrix's solve; and the outer iterations per step.

Writes benchmarks/results/meshes.{json,png}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

if "--no-pin" not in sys.argv and hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

import tlismni_jax as tj  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
import exudyn_models  # noqa: E402

OUT = Path(__file__).resolve().parent.parent / "results"
DT, STEPS = 1e-4, 20
TARGETS = {16: 1.5, 64: 1.5, 256: 1.0, 1024: 1.0}
OURS = {
    "Newton": dict(outer=tj.Newton()),
    "mod. Newton": dict(outer=tj.ModifiedNewton()),
    "Newton 1e-6": dict(outer=tj.Newton(), rtol=1e-6, atol=1e-6),
    "mod. Newton 1e-6": dict(outer=tj.ModifiedNewton(), rtol=1e-6, atol=1e-6),
}


def ours(model, **kw):
    solver = tj.TLISMNI(**kw)

    def run():
        sol = tj.simulate(model, solver, 0.0, STEPS * DT, DT, saveat=tj.SaveAt(steps=False))
        return jax.block_until_ready(sol)

    return run


def tip(model, sol):
    return np.asarray(sol.q[-1])[np.asarray(model.meshes[0].index.array[-1, :2])]


def exudyn_run(n_el, tol=None, reference=False):
    """A closure running Exudyn's 20 steps; returns (run seconds, tip position)."""
    exu = exudyn_models.exu
    SC, mbs, sensor, cols = exudyn_models.cable(n_elements=n_el)
    mbs.Assemble()
    s = exu.SimulationSettings()
    ti = s.timeIntegration
    ti.endTime, ti.numberOfSteps, ti.verboseMode = STEPS * DT, STEPS, 0
    s.linearSolver.solverType = exu.LinearSolverType.EigenSparse
    if tol is not None:
        ti.newton.relativeTolerance = tol
    if reference:  # the converged solution: full Newton, tolerance `reference`
        ti.newton.relativeTolerance = ti.newton.absoluteTolerance = reference
        ti.newton.useModifiedNewton = False
    s.solution.file.write = False
    s.solution.sensors.writePeriod = DT
    s.show.statistics = s.show.computationTime = False

    def run():
        t = time.perf_counter()
        if not exu.SolveDynamic(mbs, s, solverType=exu.DynamicSolverType.GeneralizedAlpha):
            raise RuntimeError(f"Exudyn failed on {n_el} elements")
        run_s = time.perf_counter() - t
        return run_s, np.asarray(mbs.GetSensorStoredData(sensor))[-1, cols]

    return run


def measure(n_el, rounds):
    model = tj.scenes.flexible_pendulum(n_elements=n_el, element="planar_cable")
    # (the accelerations' round-off floor grows as N⁴: accepted as a stall, within 1e7 × 1e-10)
    ref = tip(model, ours(model, outer=tj.Newton(stall_factor=1e7), rtol=1e-10, atol=1e-10,
                          max_outer_iterations=100)())  # fmt: skip
    ex_ref = None  # none if Exudyn's full Newton converges at none of these tolerances
    for tol in (1e-12, 1e-11, 1e-10, 1e-9, 1e-8):  # the tightest it reaches at this size
        try:
            ex_ref = exudyn_run(n_el, reference=tol)()[1]
            break
        except (exudyn_models.exu.SolverError, RuntimeError):
            continue
    fns, first, errors, iters = {}, {}, {}, {}
    for label, kw in OURS.items():
        fns[label] = ours(model, **kw)
        t = time.perf_counter()
        sol = fns[label]()
        first[label] = time.perf_counter() - t
        errors[label] = float(np.linalg.norm(tip(model, sol) - ref))
        iters[label] = float(sol.stats["num_outer_iterations"]) / STEPS
    ex = {"Exudyn default": exudyn_run(n_el), "Exudyn 1e-6": exudyn_run(n_el, tol=1e-6)}
    for label, fn in ex.items():
        tip_ex = fn()[1]
        errors[label] = np.nan if ex_ref is None else float(np.linalg.norm(tip_ex - ex_ref))
    times = {k: [] for k in (*fns, *ex)}
    for _ in range(rounds):
        for label, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[label].append(time.perf_counter() - t)
        for label, fn in ex.items():
            times[label].append(fn()[0])
    best = {k: min(v) for k, v in times.items()}
    # per round (the two codes in the same minute): defaults against defaults, and each
    # code's fastest configuration against the other's; the best round's
    def ratios(ours_keys, peer_keys):
        return [min(times[k][i] for k in ours_keys) / min(times[k][i] for k in peer_keys)
                for i in range(rounds)]  # fmt: skip

    default = ratios([k for k in OURS if "1e-6" not in k], ["Exudyn default"])
    fastest = ratios(list(OURS), list(ex))
    return dict(n_elements=n_el, n=model.n_coordinates, us_per_step={
        k: 1e6 * v / STEPS for k, v in best.items()}, compile_s={
        k: first[k] - best[k] for k in fns}, tip_error_m=errors, outer_per_step=iters,
        ratio=min(default), ratio_median=float(np.median(default)), ratio_fastest=min(fastest),
        target=TARGETS.get(n_el))  # fmt: skip


def _timed(f, *args, repeat=20):
    f = jax.jit(f)
    jax.block_until_ready(f(*args))
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t)
    return 1e6 * best


def profile(n_el):
    """Our step's pieces in isolation (µs): see the module docstring."""
    from tlismni_jax._linalg import banded

    model = tj.scenes.flexible_pendulum(n_elements=n_el, element="planar_cable")
    m = model.meshes[0]
    q, qd = model.q0, jnp.zeros_like(model.q0)
    idx = m.index.array.reshape(-1)
    consts = m.newton_constants()
    c_k = 0.25 * DT**2
    band_of = lambda q: m.newton_band(q[idx], None, c_k, 0.0, constants=consts)  # noqa: E731
    band = jax.jit(band_of)(q)
    F = jax.jit(banded.factor)(band)
    Fm = jax.jit(banded.factor)(m.mass_band())
    r = jnp.ones(band.shape[0])
    return {"forces": _timed(lambda q, qd: model.generalized_forces(0.0, q, qd), q, qd),
            "band assembly": _timed(band_of, q), "band factor": _timed(banded.factor, band),
            "band solve": _timed(banded.solve_factored, F, r),
            "mass solve": _timed(banded.solve_factored, Fm, jnp.ones((m.n_scalar, 2)))}


def table(rows):
    labels = list(rows[0]["us_per_step"])
    lines = [f"{'N':>5s} " + " ".join(f"{k:>17s}" for k in labels)
             + f" {'ratio':>6s} {'fastest':>7s} {'target':>6s}"]  # fmt: skip
    for r in rows:
        lines.append(f"{r['n_elements']:5d} " + " ".join(
            f"{r['us_per_step'][k]:17.0f}" for k in labels)
            + f" {r['ratio']:6.2f} {r['ratio_fastest']:7.2f} {r['target'] or np.nan:6.1f}")
    lines.append("tip error against each code's converged solution at the same step (m), "
                 "outer iterations per step, compile s:")  # fmt: skip
    for r in rows:
        lines.append(f"{r['n_elements']:5d} " + "  ".join(
            f"{k}: {v:.1e}" for k, v in r["tip_error_m"].items()))  # fmt: skip
        lines.append("      " + "  ".join(
            f"{k}: {r['outer_per_step'][k]:.2f} it, {r['compile_s'][k]:.1f} s"
            for k in r["outer_per_step"]))  # fmt: skip
    return "\n".join(lines)


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ns = [r["n_elements"] for r in rows]
    for k in rows[0]["us_per_step"]:
        ax.loglog(ns, [r["us_per_step"][k] for r in rows], "o-" if "Exudyn" in k else "s--",
                  label=k)  # fmt: skip
    ax.set_xlabel("elements N")
    ax.set_ylabel("µs per step (best round)")
    ax.set_title("planar cable, 20 steps at dt = 1e-4, one core")
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", nargs="+", type=int, default=[16, 64, 256, 1024])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="N = 16 and 64, 3 rounds")
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    args = ap.parse_args(argv)
    if not exudyn_models.available():
        sys.exit("Exudyn is not installed: pip install .[peers]")
    if args.quick:
        args.sizes, args.rounds = [16, 64], 3
    t0 = time.perf_counter()
    rows = []
    for n_el in args.sizes:
        rows.append(measure(n_el, args.rounds))
        if not args.no_profile:
            rows[-1]["profile_us"] = profile(n_el)
            print(f"{n_el:5d} profile (µs): " + "  ".join(
                f"{k} {v:.0f}" for k, v in rows[-1]["profile_us"].items()), flush=True)  # fmt: skip
        print(table(rows[-1:]), flush=True)
    print()
    print(table(rows))
    pinned = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    meta = dict(date=time.strftime("%Y-%m-%d"), machine=platform.processor() or platform.machine(),
                cpus=os.cpu_count(), affinity=pinned, jax=jax.__version__,
                exudyn=getattr(exudyn_models.exu, "__version__", None), rounds=args.rounds,
                load=os.getloadavg() if hasattr(os, "getloadavg") else None,
                wall_s=time.perf_counter() - t0, command=" ".join(sys.argv))  # fmt: skip
    OUT.mkdir(exist_ok=True)
    (OUT / "meshes.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    plot(rows, OUT / "meshes.png")
    print(f"wrote {OUT / 'meshes.json'} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
