"""Work-precision: error against a high-accuracy reference versus run time and force evaluations.

    python benchmarks/work_precision.py [--quick] [--scenes rigid cable]

Scenes (both planar, so that the ODE baselines' partition, fixed at t0, stays nonsingular):

- `rigid`: the seed's bar (0.4 × 0.02 m, steel) on a pin at one end, released horizontal,
  2 s (the 3-D pendulum's plane swing: the same CG motion). Error: max over the trajectory
  (every 0.01 s) of the CG position error, m.
- `cable`: the flexible pendulum with 8 planar cable elements (E = 2×10⁷), 1 s. Error: max
  over the trajectory (every 0.01 s) of the tip position error, m.

Reference: the explicit Adams method at rtol = atol = 1e-12 (rigid; checked against diffrax's
Dopri8 in tests/test_adams.py) or diffrax Dopri8 at rtol = atol = 1e-11 (cable).

Methods: TLISMNI with Newmark (trapezoidal) and HHT (α = −0.1) over a range of fixed dt, with
the fixed-point and the Newton outer loop (on the cable, Newmark also with modified Newton and
with the dense eq. 5 / Newton matrix), and adaptive (`diffrax.PIDController`) over a range
of tolerances; the explicit Adams method (`tj.Adams`) adaptive (variable step and order) and
fixed (order 4); diffrax's Tsit5, Dopri8 (explicit) and Kvaerno5 (implicit) on the same
independent-coordinate ODE (`tj.ODE`); on the rigid pendulum also Tsit5 and Dopri8
as a jitted call (`eqx.filter_jit` around `tj.simulate`: the initialization and checks
inside the one program, as in a user's jitted loss or sweep). Each run is timed after
compilation (second call; compile = first call − second call). Force evaluations: one per
eq.-5 solve (TLISMNI: outer iterations; Adams: its count; diffrax: steps × stages, rejected
steps included).

Prints a table and writes benchmarks/results/work_precision.{json,png}.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import tlismni_jax as tj

OUT = Path(__file__).resolve().parent / "results"
SAVE_DT = 0.01


def planar_pendulum():
    b = tj.ModelBuilder(dim=2, gravity=(0.0, -9.81))
    bar = b.add_box("bar", size=(0.4, 0.02), density=7800.0, position=(0.2, 0.0))
    b.add_revolute(b.ground, bar, (0.0, 0.0), name="pin")
    return b.build()


SCENES = {
    # name: (model builder, t1, observable(model, sol) -> (S, d))
    "rigid": (planar_pendulum, 2.0,
              lambda m, s: np.asarray(s.q)[:, :2]),
    "cable": (lambda: tj.scenes.flexible_pendulum(n_elements=8, element="planar_cable"), 1.0,
              lambda m, s: np.asarray(tj.beam_position(m, s, xi=1.0))),
}  # fmt: skip


def timed(fn, repeat=1, budget_s=float("inf")):
    """(result, compile s, run s): the first call compiles, the next `repeat` are timed (the
    fastest counts; they stop early once they have taken `budget_s` together)."""
    t = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t
    run, spent = float("inf"), 0.0
    for _ in range(repeat):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        dt = time.perf_counter() - t
        run, spent = min(run, dt), spent + dt
        if spent >= budget_s:
            break
    return out, max(first - run, 0.0), run


#: Error levels (m) of the matched-accuracy table.
LEVELS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)


def time_at(rows, scene, method, error):
    """A method's run time at `error`: linear interpolation of log(run time) against
    log(error) between its measured points (sorted by error); None outside their range (no
    extrapolation) or with fewer than two points."""
    r = sorted((r for r in rows if r["scene"] == scene and r["method"] == method),
               key=lambda r: r["error"])  # fmt: skip
    le = np.log([x["error"] for x in r])
    if len(r) < 2 or not le[0] <= np.log(error) <= le[-1]:
        return None
    return float(np.exp(np.interp(np.log(error), le, np.log([x["run_s"] for x in r]))))


def matched_accuracy(rows, scene, levels=LEVELS, reference="Adams adaptive"):
    """{method: [its run time / the reference's run time at each error level, or None]}."""
    t_ref = [time_at(rows, scene, reference, e) for e in levels]
    out = {}
    for method in dict.fromkeys(r["method"] for r in rows if r["scene"] == scene):
        ts = [time_at(rows, scene, method, e) for e in levels]
        out[method] = [None if t is None or tr is None else t / tr for t, tr in zip(ts, t_ref)]
    return out


def diffrax_evals(sol, stages):
    return int(sol.stats["num_steps"] + sol.stats["num_rejected_steps"]) * stages


def pid(tol):
    """Error-controlled steps at rtol = atol = `tol`, traced: one compilation serves every
    tolerance."""
    return diffrax.PIDController(rtol=jnp.asarray(tol), atol=jnp.asarray(tol))


def methods(scene, quick):
    """(label, family, parameter, callable returning (solution, force evaluations))."""
    build, t1, _ = SCENES[scene]
    model = build()
    ts = np.round(np.arange(0, t1 + 1e-12, SAVE_DT), 10)
    at_ts = tj.SaveAt(t0=False, t1=False, ts=ts)
    after_t0 = tj.SaveAt(t0=False, t1=False, ts=ts[1:])
    out = []
    if scene == "rigid":
        dts = [2e-3, 1e-3, 5e-4, 2.5e-4, 1.25e-4] if not quick else [2e-3, 1e-3]
        newton_dts = []
    else:
        dts = [1e-4, 5e-5, 2.5e-5, 1.25e-5] if not quick else [2.5e-5]  # fixed point: hω < 2
        # from 2e-3: Exudyn's loosest step, so both sweeps reach the 1e-3 m level
        newton_dts = [2e-3, 1e-3, 5e-4, 2.5e-4, 1.25e-4] if not quick else [5e-4]
    tols = [1e-4, 1e-6, 1e-8, 1e-10] if not quick else [1e-5, 1e-7]

    def tl_fixed(solver, dt):
        every = int(round(SAVE_DT / dt))
        assert abs(every * dt - SAVE_DT) < 1e-12, "dt must divide the save interval"

        def run():
            s = tj.simulate(model, solver, 0.0, t1, dt, saveat=tj.SaveAt(steps=every))
            return s, int(np.sum(s.outer_iterations))

        return run

    for name, integ in (("Newmark", tj.Newmark()), ("HHT -0.1", tj.HHT(alpha=-0.1))):
        for dt in dts:
            out.append((f"TLISMNI {name}", "tlismni", dt, tl_fixed(tj.TLISMNI(integ), dt)))
        for dt in newton_dts:
            out.append((f"TLISMNI {name} Newton", "tlismni", dt,
                        tl_fixed(tj.TLISMNI(integ, outer=tj.Newton()), dt)))  # fmt: skip
        if name != "Newmark":
            continue
        # the other Newton variants a user would try for speed: the matrix kept while the
        # iteration contracts (modified Newton), and the dense eq. 5 / Newton matrix
        # (jacfwd + LU; at n = 36 below the banded kernels' loop overhead)
        for label, kw in (("mod. Newton", dict(outer=tj.ModifiedNewton())),
                          ("Newton, dense", dict(outer=tj.Newton(), linear_solver=tj.Dense())),
                          ("mod. Newton, dense", dict(outer=tj.ModifiedNewton(),
                                                      linear_solver=tj.Dense()))):  # fmt: skip
            for dt in newton_dts:
                out.append((f"TLISMNI {name} {label}", "tlismni", dt,
                            tl_fixed(tj.TLISMNI(integ, **kw), dt)))  # fmt: skip
    outer = tj.Newton() if scene == "cable" else tj.FixedPoint()
    for tol in tols:
        def adaptive(tol=tol):
            s = tj.simulate(model, tj.TLISMNI(rtol=1e-11, atol=1e-11, outer=outer), 0.0, t1,
                            stepsize_controller=diffrax.PIDController(rtol=tol, atol=tol),
                            saveat=after_t0)  # fmt: skip
            return s, int(s.stats["num_outer_iterations"])

        out.append((f"TLISMNI adaptive ({outer})", "tlismni", tol, adaptive))
    for tol in ([1e-3] if not quick else []) + tols:  # 1e-3: the table's loosest level
        def adams(tol=tol):
            s = tj.simulate(model, tj.Adams(), 0.0, t1, saveat=at_ts,
                            stepsize_controller=pid(tol))  # fmt: skip
            return s, int(s.stats["num_force_evaluations"])

        out.append(("Adams adaptive", "adams", tol, adams))
    if scene == "rigid":
        for dt in ([2e-3, 1e-3, 5e-4] if not quick else [1e-3]):
            def adams_fixed(dt=dt):
                s = tj.simulate(model, tj.Adams(order=4), 0.0, t1, dt, saveat=at_ts)
                return s, int(s.stats["num_force_evaluations"])

            out.append(("Adams order 4, fixed", "adams", dt, adams_fixed))
    for solver, stages, label in ((diffrax.Tsit5(), 6, "diffrax Tsit5"),
                                  (diffrax.Dopri8(), 12, "diffrax Dopri8"),
                                  (diffrax.Kvaerno5(), 7, "diffrax Kvaerno5")):  # fmt: skip
        for tol in tols:
            if label.endswith("Kvaerno5") and tol < 1e-6:
                continue  # its Newton solves dominate (72 s at 1e-6 on the cable): two points

            def dfx(solver=solver, tol=tol, stages=stages):
                s = tj.simulate(model, tj.ODE(solver), 0.0, t1, saveat=at_ts,
                                stepsize_controller=pid(tol), max_steps=2_000_000)  # fmt: skip
                return s, diffrax_evals(s, stages)

            out.append((label, "diffrax", tol, dfx))
    if scene == "rigid":
        # The same calls compiled whole, as a user's jitted function (a loss, a sweep)
        # compiles them: one program, no host-side work per call (the consistent
        # initialization's own dispatch, the value checks). On the rigid pendulum a call
        # takes ~1-3 ms, and that work is about half of it; on the cable it is noise.
        for solver, stages, label in ((diffrax.Tsit5(), 6, "diffrax Tsit5, jitted call"),
                                      (diffrax.Dopri8(), 12, "diffrax Dopri8, jitted call")):
            @eqx.filter_jit
            def whole(model, tol, solver=solver):
                ctrl = diffrax.PIDController(rtol=tol, atol=tol)
                return tj.simulate(model, tj.ODE(solver), 0.0, t1, saveat=at_ts,
                                   stepsize_controller=ctrl, max_steps=2_000_000,
                                   throw=False)  # fmt: skip

            # every decade: one compilation serves them all (tol is traced), and the
            # table's levels then lie on measured points rather than between them
            for tol in ([1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10] if not quick
                        else tols):  # fmt: skip
                def dfx_jit(whole=whole, tol=tol, stages=stages):
                    s = whole(model, jnp.asarray(tol))
                    if not bool(s.succeeded):
                        raise RuntimeError(f"diffrax failed: {s.result}")
                    return s, diffrax_evals(s, stages)

                out.append((label, "diffrax", tol, dfx_jit))
    return model, ts, out


def reference(scene, model, ts):
    _, t1, observe = SCENES[scene]
    at_ts = tj.SaveAt(t0=False, t1=False, ts=ts)
    if scene == "rigid":
        s = tj.simulate(model, tj.Adams(), 0.0, t1, saveat=at_ts, stepsize_controller=pid(1e-12))
    else:
        ctrl = diffrax.PIDController(rtol=1e-11, atol=1e-11)
        s = tj.simulate(model, tj.ODE(diffrax.Dopri8()), 0.0, t1, saveat=at_ts,
                        stepsize_controller=ctrl, max_steps=5_000_000)  # fmt: skip
    return observe(model, s)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    args = ap.parse_args(argv)
    rows = []
    for scene in args.scenes:
        model, ts, runs = methods(scene, args.quick)
        _, t1, observe = SCENES[scene]
        t = time.perf_counter()
        ref = reference(scene, model, ts)
        print(f"{scene}: reference in {time.perf_counter() - t:.1f} s", flush=True)
        for label, family, param, fn in runs:
            try:
                # the fastest of up to 3 timed calls (a loaded machine's spikes), one when
                # a call takes 2 s or more
                (sol, evals), compile_s, run_s = timed(fn, repeat=3, budget_s=2.0)
                y = observe(model, sol)
                r = ref[-y.shape[0]:]  # adaptive TLISMNI saves from the first step on
                err = float(np.max(np.linalg.norm(y - r, axis=-1)))
            except Exception as e:  # a failed run is a data point too
                print(f"  {label:28s} {param:9.2e} failed: {type(e).__name__}: {e}"[:160])
                continue
            row = dict(scene=scene, method=label, family=family, param=param, error=err,
                       run_s=run_s, compile_s=compile_s, force_evaluations=evals)  # fmt: skip
            rows.append(row)
            print(f"  {label:28s} {param:9.2e}  error {err:9.2e} m  run {run_s:8.4f} s  "
                  f"compile {compile_s:6.2f} s  evals {evals:9d}", flush=True)  # fmt: skip

    print("\nspeed ratio to adaptive Adams at matched accuracy (run time of Adams interpolated "
          "at the method's error / the method's run time; > 1: faster than Adams)")
    summary = {}
    for scene in args.scenes:
        adams = sorted((r for r in rows if r["scene"] == scene and r["method"] == "Adams adaptive"),
                       key=lambda r: r["error"])  # fmt: skip
        if len(adams) < 2:
            continue
        le, lt = np.log([r["error"] for r in adams]), np.log([r["run_s"] for r in adams])
        for r in rows:
            if r["scene"] != scene or r["method"] == "Adams adaptive":
                continue
            if not (le[0] <= np.log(r["error"]) <= le[-1]):
                continue  # outside Adams' measured range: no interpolation
            t_adams = float(np.exp(np.interp(np.log(r["error"]), le, lt)))
            ratio = t_adams / r["run_s"]
            summary.setdefault(scene, []).append(dict(method=r["method"], param=r["param"],
                                                      error=r["error"], ratio=ratio))  # fmt: skip
            print(f"  {scene:6s} {r['method']:28s} {r['param']:9.2e} error {r['error']:9.2e}"
                  f"  × {ratio:6.2f}")  # fmt: skip

    print("\nrun time / adaptive Adams' run time at matched accuracy (each method's log run "
          "time interpolated linearly in log error between its measured points, no "
          "extrapolation: '-' outside its range; > 1: slower than Adams)")
    matched = {}
    for scene in args.scenes:
        matched[scene] = table = matched_accuracy(rows, scene)
        print(f"  {scene:6s} {'error (m) ≈':28s}" + "".join(f"{e:>8.0e}" for e in LEVELS))
        for method, ratios in table.items():
            print(f"         {method:28s}" + "".join("       -" if x is None else f"{x:8.2f}"
                                                  for x in ratios))  # fmt: skip

    OUT.mkdir(exist_ok=True)
    meta = dict(machine=platform.machine(), device=str(jax.devices()[0]), jax=jax.__version__,
                cpu_count=os.cpu_count(), load_average_1_5_15=os.getloadavg(),
                command=shlex.join(["python", "benchmarks/work_precision.py",
                                    *(sys.argv[1:] if argv is None else argv)]))  # fmt: skip
    results = dict(meta=meta, rows=rows, summary=summary, levels=LEVELS, matched=matched)
    (OUT / "work_precision.json").write_text(json.dumps(results, indent=1))
    plot(results, OUT / "work_precision.png")
    print(f"\nwrote {OUT / 'work_precision.json'} and {OUT / 'work_precision.png'}")


def plot(results, path):
    """Error against run time and against force evaluations, per scene, from a results file
    alone."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["rows"]
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    fig, axes = plt.subplots(len(scenes), 2, figsize=(12, 4.5 * len(scenes)), squeeze=False)
    for i, scene in enumerate(scenes):
        labels = sorted({r["method"] for r in rows if r["scene"] == scene})
        for label in labels:
            r = sorted((x for x in rows if x["scene"] == scene and x["method"] == label),
                       key=lambda x: x["error"])  # fmt: skip
            for ax, key in zip(axes[i], ("run_s", "force_evaluations"), strict=True):
                ax.loglog([x["error"] for x in r], [x[key] for x in r], "o-", label=label)
        for ax, key in zip(axes[i], ("run time after compile (s)", "force evaluations"),
                           strict=True):  # fmt: skip
            ax.set_xlabel("max error over the trajectory (m)")
            ax.set_ylabel(key)
            ax.set_title(scene)
            ax.grid(True, which="both", alpha=0.3)
        axes[i][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
