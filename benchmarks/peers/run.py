"""Peers: the seed's scenes in MuJoCo and Exudyn, timed beside ours at matched accuracy.

    pip install .[peers]            # mujoco, exudyn
    python benchmarks/peers/run.py [--quick] [--tables meshes rigid3d batch] [--no-pin]
    (--quick: short sweeps, 2 rounds, rigid3d and batch unless --tables says otherwise)
    python benchmarks/peers/run.py --scenes rigid cable [--quick] [--all]   # work-precision

**Issue 30's tables** (the default): every code pinned to one core, runs interleaved, best
round after warm-up, ratios beside the targets:
- `meshes`: the planar cable, 16–1024 elements, per step, ours against Exudyn
  (`meshes.py`, run as its own process with `--no-profile`; its table is read from
  benchmarks/results/meshes.json);
- `rigid3d`: the seed's 3-D rigid pendulum `tj.scenes.rigid_pendulum()` at matched accuracy
  1e-3 … 1e-9 m: TLISMNI / Exudyn generalized-α (its defaults, and tuned), TLISMNI / MuJoCo
  RK4, the best driver of ours / MuJoCo RK4, per-step costs (`rigid3d.py`);
- `batch`: 256 of those pendulums over 0.5 s on one core, `tj.sweep` against MuJoCo's
  `rollout` at matched accuracy (`rigid3d.py`).
Writes benchmarks/results/rigid3d.{json,png} (and meshes.{json,png}).

**Work-precision** (`--scenes`): the older sweep below, on the planar twin of the rigid
pendulum (an extra scene: the claims above are made on the seed's 3-D one) and on the
8-element cable. A peer that is not installed is skipped (with a message); without either,
only our methods run. Prints tables and writes benchmarks/results/peers.{json,png}.

**Rigid pendulum, planar twin** (an extra scene; the seed's steel bar 0.4 × 0.02 × 0.02 m,
ρ = 7800 kg/m³, pinned at the centre of an end face, released from rest horizontal,
g = 9.81, 2 s). Error: the max over
the trajectory, every 0.01 s, of the CG position error (m), against our reference (explicit
Adams at rtol = atol = 1e-12; `reference` in benchmarks/work_precision.py). The exact motion
is the same for every code (a rigid body with the box's exact inertia), so all are measured
against this one reference; the most accurate MuJoCo run agrees with it to ~6e-12 m.
- ours: every method of benchmarks/work_precision.py on its planar pendulum (3 coordinates,
  2 constraints): TLISMNI Newmark/HHT at fixed dt, fixed-point outer loop; adaptive TLISMNI;
  explicit Adams adaptive (variable step and order) and fixed (order 4); diffrax Tsit5,
  Dopri8, Kvaerno5 on the independent-coordinate ODE; on the rigid pendulum also Tsit5 and
  Dopri8 as one jitted call (`eqx.filter_jit` of `tj.simulate`); on the cable, also
  TLISMNI's Newton outer loop (Kvaerno5 there only with --all: minutes per run, never the
  fastest).
- MuJoCo (mujoco_pendulum.py): a box body on a ball joint (the seed's 3-D model, 3 DOF,
  quaternion) and on a hinge (1 DOF); integrators RK4 (4th order), implicit, implicitfast,
  Euler (semi-implicit; all three 1st order for this undamped system) over a sweep of dt
  (dividing 0.01 s). Timed: the C stepping, one `mj_step(..., nstep=all)` call.
- Exudyn (exudyn_models.py): `ObjectRigidBody2D` + `ObjectJointRevolute2D` (the planar
  twin of ours) and `ObjectRigidBody` with Euler parameters + `ObjectJointSpherical` (3-D),
  generalized-α with ρ∞ = 1 and 0.9, fixed steps, modified Newton (Exudyn's default) at
  tolerance 1e-10 (looser tolerances fail or limit the error; tighter ones cost the same).

**Flexible pendulum**: `tj.scenes.flexible_pendulum(n_elements=8, element="planar_cable")`
(E = 2×10⁷, the bar's section, pinned at node 0, released horizontal, gravity −y, 1 s) and
8 Exudyn `ObjectANCFCable2D` elements on the same mesh (same nodes, cubic Hermite shape
functions, nodal coordinates (r, r_x), consistent mass matrix, EA = 8000 N, EI = E·h·w³/12 =
0.267 N m², ρA = 3.12 kg/m, gravity as a mass-proportional distributed load, the pin as two
coordinate constraints on node 0). Error: the max over the trajectory, every 0.01 s, of
the tip position error (m), of each code against its OWN converged reference (ours: diffrax
Dopri8 at 1e-11; Exudyn: Richardson extrapolation of generalized-α, ρ∞ = 1, at h and h/2,
whose accuracy is estimated from a third, coarser run). The difference between the two
references is reported too: the models are not identical. Where the formulations differ:
- axial strain: ours Green, ε = (|r_x|² − 1)/2; Exudyn's ε = |r_x| − 1 (they agree to first
  order; here ε ≲ 4e-3);
- curvature: ours k = r_x × r_xx / |r_x|³; Exudyn's K = r_x × r_xx / |r_x|² (a factor
  |r_x| = 1 + ε apart, so the bending moments differ by O(ε));
- quadrature: ours 5 Gauss points for the whole energy; Exudyn 5 points (order 9) for the
  axial and 3 (order 5) for the bending virtual work;
- mass matrix and gravity load are exact in both (4 Gauss points / first moments).
So the two converged motions differ by O(ε) of the bending deflection (2.5e-4 m measured);
"matched accuracy" means each code equally close to its own model's exact motion.
Exudyn's explicit solvers are left out of the table: with the pin eliminated
(`eliminateConstraints`) its RK44 converges to a motion 3.5e-2 m from its own
generalized-α one (and from ours); the released stiff bar's initial tip acceleration comes
out ~2 % low. The run reports that check (`exudyn_rk44_check` in the json).

**Matched accuracy**: for each level (1e-3 … 1e-9 m rigid; 1e-3 … 1e-7 cable, above 10× the
references' accuracy) and each method, the run time at that error, interpolated (log–log)
between neighbouring runs of its sweep, or the fastest run with error ≤ level; then each
code's fastest method, and the ratio ours / fastest peer (> 1: ours is slower). Our run
times are after compilation (compile time apart: first call − fastest later call); each
configuration is timed best-of-20 on the rigid pendulum and best-of-5 on the cable, the same
for every code (fewer once the timed runs add up to 5 s: a run over 5 s is timed once),
since the 2-core machine may be shared. The last tables are the cost per step
of each code and what a step and a call of ours pay before any physics.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

if "--no-pin" not in sys.argv and hasattr(os, "sched_setaffinity"):
    # one core for every code, before JAX starts its threads (which inherit the mask)
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]

import exudyn_models  # noqa: E402
import jax  # noqa: E402
import mujoco_pendulum  # noqa: E402
import work_precision as wp  # noqa: E402

OUT = HERE.parent / "results"
LEVELS = {"rigid": [10.0**-k for k in range(3, 10)], "cable": [10.0**-k for k in range(3, 10)]}
#: Timed runs per configuration, the best counts (fewer once they add up to BUDGET_S). The
#: rigid pendulum's runs take 1-20 ms, where the 2-core machine's noise is largest: best of
#: 5 moved our fastest call 2x between two runs of the benchmark (0.94 and 2.0 ms) while
#: MuJoCo's stayed at 1.04 ms, so every code there gets 20.
REPEAT, BUDGET_S = {"rigid": 20, "cable": 5}, 5.0


def err(y, ref):
    return float(np.max(np.linalg.norm(np.asarray(y) - ref[-len(y):], axis=-1)))


# ---- ours ------------------------------------------------------------------------------------


def our_steps(sol):
    """Step attempts: accepted and rejected steps, and adaptive TLISMNI's failed attempts
    (at fixed dt: all steps)."""
    s = sol.stats
    return int(s["num_steps"] + s["num_rejected_steps"] + s.get("num_failed_attempts", 0))


#: (scene, method) of work_precision.py left out unless --all: Kvaerno5 on the cable takes
#: minutes per run and is 15× slower than Dopri8 at matched accuracy there
#: (README's work-precision table), so it is never our fastest.
SKIP = {("cable", "diffrax Kvaerno5")}


def ours(scene, quick, everything=False):
    model, ts, runs = wp.methods(scene, quick)
    if not everything:
        left = sorted({label for label, *_ in runs if (scene, label) in SKIP})
        runs = [r for r in runs if (scene, r[0]) not in SKIP]
        for label in left:
            print(f"  ours {label}: left out on the {scene} (never the fastest; --all runs it)")
    _, _, observe = wp.SCENES[scene]
    t = time.perf_counter()
    ref = wp.reference(scene, model, ts)
    print(f"{scene}: our reference in {time.perf_counter() - t:.1f} s", flush=True)
    rows = []
    for label, family, param, fn in runs:
        try:
            (sol, evals), compile_s, run_s = wp.timed(fn, repeat=REPEAT[scene], budget_s=BUDGET_S)
            e = err(observe(model, sol), ref)
        except Exception as ex:  # a failed run is a data point too
            print(f"  ours {label:30s} {param:9.2e} failed: {type(ex).__name__}: {ex}"[:160])
            continue
        rows.append(dict(scene=scene, code="ours", method=label, param=param, error=e,
                         run_s=run_s, compile_s=compile_s, steps=our_steps(sol),
                         force_evaluations=evals))  # fmt: skip
        report(rows[-1])
    return rows, ref


def report(r):
    extra = f"compile {r['compile_s']:6.2f} s" if "compile_s" in r else (
        f"assemble {r['assemble_s'] * 1e3:6.2f} ms")  # fmt: skip
    print(f"  {r['code']:7s} {r['method']:34s} {r['param']:9.2e}  error {r['error']:9.2e} m  "
          f"run {r['run_s']:9.5f} s  {extra}  steps {r['steps']:8d}", flush=True)  # fmt: skip


# ---- peers -----------------------------------------------------------------------------------


def mujoco_rows(ref, quick):
    if not mujoco_pendulum.available():
        print("  MuJoCo is not installed (pip install .[peers]): skipped")
        return []
    rk4 = [1e-2, 5e-3, 2.5e-3, 2e-3, 1.25e-3, 1e-3, 5e-4, 2.5e-4, 1e-4]
    first = [1e-3, 5e-4, 2e-4, 1e-4, 5e-5, 2e-5, 1e-5]
    sweeps = [("ball", "RK4", rk4), ("ball", "implicit", first), ("ball", "implicitfast", first),
              ("ball", "Euler", first[:4]), ("hinge", "RK4", rk4),
              ("hinge", "implicitfast", first)]  # fmt: skip
    if quick:
        sweeps = [("ball", "RK4", [1e-2, 2.5e-3, 1e-3, 2.5e-4]),
                  ("ball", "implicit", [1e-3, 1e-4]), ("hinge", "RK4", [1e-2, 1e-3])]  # fmt: skip
    rows = []
    for joint, integ, dts in sweeps:
        for dt in dts:
            r = mujoco_pendulum.solve(dt, integ, joint, repeat=REPEAT["rigid"],
                                      budget_s=BUDGET_S)
            rows.append(dict(scene="rigid", code="MuJoCo", method=f"MuJoCo {joint} {integ}",
                             param=dt, error=err(r["y"], ref), run_s=r["run_s"],
                             sampled_s=r["sampled_s"], assemble_s=r["assemble_s"],
                             steps=r["steps"]))  # fmt: skip
            report(rows[-1])
    return rows


def exudyn_row(scene, model, label, h, ref, **kw):
    try:
        r = exudyn_models.solve(model, h, repeat=REPEAT[scene], budget_s=BUDGET_S, **kw)
    except RuntimeError as ex:
        print(f"  Exudyn  {label:34s} {h:9.2e}  failed: {ex}")
        return None
    row = dict(scene=scene, code="Exudyn", method=label, param=h, error=err(r["y"], ref),
               run_s=r["run_s"], assemble_s=r["assemble_s"], steps=r["steps"],
               newton_iterations=r.get("newton_iterations"))  # fmt: skip
    report(row)
    return row, r["y"]


def exudyn_rigid_rows(ref, quick):
    if not exudyn_models.available():
        print("  Exudyn is not installed (pip install .[peers]): skipped")
        return []
    hs = [1e-2, 5e-3, 2e-3, 1e-3, 5e-4, 2e-4, 1e-4, 5e-5, 2e-5, 1e-5, 5e-6]
    sweeps = [("rigid_2d", 1.0, hs), ("rigid_2d", 0.9, hs[:7]), ("rigid_3d", 1.0, hs[:10])]
    if quick:
        sweeps = [("rigid_2d", 1.0, [1e-2, 1e-3, 1e-4]), ("rigid_3d", 1.0, [1e-2, 1e-3])]
    rows = []
    for model, rho, sweep in sweeps:
        label = f"Exudyn {model[-2:]} gen-α ρ∞={rho:g}"
        for h in sweep:
            out = exudyn_row("rigid", model, label, h, ref, rho_inf=rho)
            if out:
                rows.append(out[0])
    return rows


def exudyn_cable(quick):
    """(rows, Exudyn's reference, its accuracy estimate, the RK44 check)."""
    if not exudyn_models.available():
        print("  Exudyn is not installed (pip install .[peers]): skipped")
        return [], None, None, None
    t = time.perf_counter()
    h3 = [4e-5, 2e-5, 1e-5] if quick else [1e-5, 5e-6, 2.5e-6]
    ys = [exudyn_models.solve("cable", h, repeat=1)["y"] for h in h3]
    rich = lambda a, b: (4 * b - a) / 3  # noqa: E731 (even powers of h: ρ∞ = 1 is symmetric)
    ref, coarser = rich(ys[1], ys[2]), rich(ys[0], ys[1])
    accuracy = err(coarser, ref)
    print(f"cable: Exudyn's reference (Richardson, h = {h3[1]:g}, {h3[2]:g}) in "
          f"{time.perf_counter() - t:.1f} s, accuracy ≈ {accuracy:.1e} m "
          f"(against h = {h3[0]:g}, {h3[1]:g})", flush=True)  # fmt: skip
    hs = [2e-3, 1e-3, 5e-4, 2e-4, 1e-4, 5e-5, 2e-5, 1e-5]
    sweeps = [(1.0, hs), (0.9, hs[:6])] if not quick else [(1.0, [1e-3, 2e-4, 5e-5])]
    rows = []
    for rho, sweep in sweeps:
        for h in sweep:
            out = exudyn_row("cable", "cable", f"Exudyn ANCFCable2D gen-α ρ∞={rho:g}", h, ref,
                             rho_inf=rho)  # fmt: skip
            if out:
                rows.append(out[0])
    r = exudyn_models.solve("cable", 5e-5, solver="RK44", repeat=1)
    check = dict(solver="RK44", h=5e-5, difference_to_generalized_alpha_reference=err(r["y"], ref))
    print(f"  Exudyn RK44 (pin eliminated), h = 5e-5: {check[list(check)[-1]]:.2e} m from its "
          "own generalized-α reference: left out", flush=True)  # fmt: skip
    return rows, ref, accuracy, check


# ---- matched accuracy ------------------------------------------------------------------------


def time_at(runs, level):
    """Run time of one method's sweep at error `level`: log–log interpolation between
    neighbouring runs of the sweep (in parameter order) that bracket it, or the fastest run
    with error ≤ level; (time, how) or (None, None)."""
    runs = sorted(runs, key=lambda r: -r["param"])
    best = (None, None)
    for r in runs:
        if r["error"] <= level and (best[0] is None or r["run_s"] < best[0]):
            best = (r["run_s"], f"{r['param']:.3g}")
    for a, b in zip(runs, runs[1:], strict=False):
        lo, hi = sorted((a, b), key=lambda r: r["error"])
        if lo["error"] <= level < hi["error"] and lo["error"] > 0:
            w = np.log(level / lo["error"]) / np.log(hi["error"] / lo["error"])
            t = float(np.exp((1 - w) * np.log(lo["run_s"]) + w * np.log(hi["run_s"])))
            if best[0] is None or t < best[0]:
                best = (t, f"{a['param']:.3g}–{b['param']:.3g}")
    return best


def fastest(rows, level):
    """(time, method, how) of the fastest method of `rows` at `level`."""
    out = (None, None, None)
    for m in sorted({r["method"] for r in rows}):
        t, how = time_at([r for r in rows if r["method"] == m], level)
        if t is not None and (out[0] is None or t < out[0]):
            out = (t, m, how)
    return out


def matched(rows, scene, levels):
    table = []
    codes = ["ours", "MuJoCo", "Exudyn"]
    for level in levels:
        entry = dict(level=level)
        for code in codes:
            t, m, how = fastest([r for r in rows if r["scene"] == scene and r["code"] == code],
                                level)  # fmt: skip
            entry[code] = dict(run_s=t, method=m, param=how)
        peers = [entry[c]["run_s"] for c in codes[1:] if entry[c]["run_s"] is not None]
        entry["ratio"] = (entry["ours"]["run_s"] / min(peers)
                          if peers and entry["ours"]["run_s"] is not None else None)  # fmt: skip
        table.append(entry)
    return table


def print_matched(scene, table):
    print(f"\n{scene}: fastest method of each code at matched accuracy (run s; ratio = ours / "
          "fastest peer, > 1: ours slower)")  # fmt: skip
    fmt = lambda e: ("—" if e["run_s"] is None else  # noqa: E731
                     f"{e['run_s']:.2e} {e['method']} [{e['param']}]")
    for e in table:
        ratio = "—" if e["ratio"] is None else f"{e['ratio']:.2f}"
        print(f"  {e['level']:.0e}  ratio {ratio:>7s}\n      ours   {fmt(e['ours'])}\n"
              f"      MuJoCo {fmt(e['MuJoCo'])}\n      Exudyn {fmt(e['Exudyn'])}")


def evaluations(r):
    """Force (right-hand side) evaluations of a run: ours counts them; Exudyn's Newton
    iterations each evaluate the residual once; MuJoCo's RK4 evaluates 4 per step, its
    Euler-type integrators 1."""
    if r.get("force_evaluations"):
        return r["force_evaluations"]
    if r.get("newton_iterations"):
        return r["newton_iterations"]
    if r["code"] == "MuJoCo":
        return r["steps"] * (4 if r["method"].endswith("RK4") else 1)
    return None


def per_step(rows):
    """The µs per step and per force evaluation of each method, from its longest run (the
    least fixed per-call cost)."""
    out = []
    for scene in sorted({r["scene"] for r in rows}):
        for m in sorted({r["method"] for r in rows if r["scene"] == scene}):
            r = max((x for x in rows if x["scene"] == scene and x["method"] == m),
                    key=lambda x: x["steps"])  # fmt: skip
            ev = evaluations(r)
            out.append(dict(scene=scene, code=r["code"], method=m, steps=r["steps"],
                            run_s=r["run_s"], us_per_step=1e6 * r["run_s"] / r["steps"],
                            evals_per_step=ev / r["steps"] if ev else None,
                            us_per_eval=1e6 * r["run_s"] / ev if ev else None))  # fmt: skip
    return out


def xla_overheads():
    """What a step of ours pays before any physics (µs): an XLA:CPU while-loop iteration
    with a trivial body; one with a 3×3 `jnp.linalg.solve` (LU as a LAPACK custom call); one
    with the same solve written out in jnp arithmetic (Cramer's rule, fused by XLA); and the
    Python dispatch of one small jitted call."""
    import jax.numpy as jnp

    n = 100_000
    A = jnp.eye(3) * 2.0 + 0.1

    def cramer(A, b):
        det = lambda M: (  # noqa: E731
            M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
            - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
            + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))
        return jnp.stack([det(A.at[:, i].set(b)) for i in range(3)]) / det(A)

    bodies = {
        "while_iteration_us": lambda i, x: x * 0.999999 + 1e-6,
        "lapack_solve3x3_iteration_us": lambda i, x: jnp.linalg.solve(A, x) + 1.0,
        "unrolled_solve3x3_iteration_us": lambda i, x: cramer(A, x) + 1.0,
    }
    out = {}
    x = jnp.ones(3)
    for name, body in bodies.items():
        f = jax.jit(lambda x, body=body: jax.lax.fori_loop(0, n, body, x))
        f(x).block_until_ready()
        best = np.inf
        for _ in range(5):
            t = time.perf_counter()
            f(x).block_until_ready()
            best = min(best, time.perf_counter() - t)
        out[name] = 1e6 * best / n
    small = jax.jit(lambda x: x * 2.0)
    small(x).block_until_ready()
    best = np.inf
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(1000):
            small(x).block_until_ready()
        best = min(best, (time.perf_counter() - t) / 1000)
    out["jit_dispatch_us"] = 1e6 * best
    return out


def call_overhead(quick):
    """Our cheapest rigid runs through the public API against the same call inside one
    `eqx.filter_jit` (no host checks, one dispatch): the Python-side cost per call (s). Both
    return the whole solution: returning only `q` would let XLA drop the saved states'
    post-processing from the jitted call (it read 1.56 against 3.1 ms at stop 19)."""
    import diffrax
    import equinox as eqx
    import jax.numpy as jnp

    import tlismni_jax as tj

    model = wp.planar_pendulum()
    ts = jnp.asarray(np.round(np.arange(0, 2.0 + 1e-12, wp.SAVE_DT), 10))
    tol = jnp.asarray(1e-5)

    at_ts = tj.SaveAt(t0=False, t1=False, ts=ts)
    ctrl = diffrax.PIDController(rtol=tol, atol=tol)

    def tsit5(m, throw=True):
        return tj.simulate(m, tj.ODE(diffrax.Tsit5()), 0.0, 2.0, saveat=at_ts,
                           stepsize_controller=ctrl, throw=throw)  # fmt: skip

    def adams(m, throw=True):
        return tj.simulate(m, tj.Adams(), 0.0, 2.0, saveat=at_ts, stepsize_controller=ctrl,
                           throw=throw)  # fmt: skip

    out = {}
    for name, f in (("diffrax Tsit5 tol 1e-5", tsit5), ("Adams adaptive tol 1e-5", adams)):
        jitted = eqx.filter_jit(lambda m, f=f: f(m, throw=False))
        times = []
        for g in (lambda: f(model), lambda: jitted(model)):
            _, _, run = wp.timed(g, repeat=10 if not quick else 3)
            times.append(run)
        out[name] = dict(public_s=times[0], one_jit_s=times[1])
    return out


# ---- main ------------------------------------------------------------------------------------


def meshes_table(quick, sizes=None):
    """Issue 30's large-mesh table: `meshes.py` in its own process (it pins itself to the
    core this one runs on), its rows read back from meshes.json; None if it failed."""
    cmd = [sys.executable, str(HERE / "meshes.py"), "--no-profile"] + (["--quick"] * quick)
    if sizes:
        cmd += ["--sizes", *map(str, sizes)]
    print("\n== large meshes: " + shlex.join(["python", *cmd[1:]]), flush=True)
    if subprocess.run(cmd).returncode != 0:
        print("meshes.py failed (above): its table is left out", flush=True)
        return None
    return json.loads((OUT / "meshes.json").read_text())["rows"]


def print_meshes(rows):
    print("\nlarge meshes: planar cable, 20 steps at dt 1e-4, µs per step, ours (the faster of "
          "Newton and modified Newton at the default tolerances) / Exudyn (its defaults)")
    print("| elements | ours | Exudyn | ratio | each code's fastest | target |\n"
          "|---|---|---|---|---|---|")
    for r in rows:
        us = r["us_per_step"]
        ours_us = min(v for k, v in us.items() if not k.startswith("Exudyn") and "1e-6" not in k)
        ok = " ✓" if r["target"] and r["ratio"] <= r["target"] else ""
        target = "—" if r["target"] is None else f"≤ {r['target']:g}"
        print(f"| {r['n_elements']} | {ours_us:.0f} | {us['Exudyn default']:.0f} | "
              f"{r['ratio']:.2f}{ok} | {r['ratio_fastest']:.2f} | {target} |")


def issue30(args):
    import rigid3d

    t0 = time.perf_counter()
    rounds = 2 if args.quick else 5
    results = {}
    if "meshes" in args.tables:
        results["meshes"] = meshes_table(args.quick, args.mesh_sizes)
    if "rigid3d" in args.tables:
        results["rigid"] = rigid3d.rigid(args.quick, rounds)
    if "batch" in args.tables:
        results["batch"] = rigid3d.batch(args.quick, rounds)
    # all tables together at the end
    if results.get("meshes"):
        print_meshes(results["meshes"])
    if "rigid" in results:
        rigid3d.print_rigid(results["rigid"])
    if "batch" in results:
        rigid3d.print_batch(results["batch"])
    results["meta"] = dict(date=time.strftime("%Y-%m-%d"), machine=platform.machine(),
                           cpus=os.cpu_count(), affinity=sorted(os.sched_getaffinity(0)),
                           jax=jax.__version__, load=os.getloadavg(), rounds=rounds,
                           quick=args.quick, wall_s=time.perf_counter() - t0,
                           command=shlex.join(["python", "benchmarks/peers/run.py",
                                               *sys.argv[1:]]))  # fmt: skip
    OUT.mkdir(exist_ok=True)
    if "rigid" in results or "batch" in results:
        (OUT / "rigid3d.json").write_text(json.dumps(
            {k: v for k, v in results.items() if k != "meshes"}, indent=1))
        rigid3d.plot(results, OUT / "rigid3d.png")
        print(f"\nwrote {OUT / 'rigid3d.json'} and {OUT / 'rigid3d.png'}")
    print(f"({time.perf_counter() - t0:.0f} s)")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short sweeps (a couple of minutes)")
    ap.add_argument("--tables", nargs="+", default=None, choices=["meshes", "rigid3d", "batch"],
                    help="issue 30's tables (default: all three; with --quick rigid3d and "
                    "batch: meshes.py --quick compiles for minutes)")
    ap.add_argument("--mesh-sizes", nargs="+", type=int, default=None,
                    help="meshes.py's --sizes (default: its own)")
    ap.add_argument("--scenes", nargs="+", default=None, choices=["rigid", "cable"],
                    help="the work-precision sweep instead (rigid: the planar twin)")
    ap.add_argument("--all", action="store_true", help="also our methods in SKIP")
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    args = ap.parse_args(argv)
    if args.tables is None:
        args.tables = ["rigid3d", "batch"] if args.quick else ["meshes", "rigid3d", "batch"]
    if args.scenes is None:
        return issue30(args)
    t_start = time.perf_counter()
    rows, tables, notes = [], {}, {}
    for scene in args.scenes:
        print(f"\n== {scene} ==", flush=True)
        ours_rows, ref = ours(scene, args.quick, args.all)
        rows += ours_rows
        levels = LEVELS[scene]
        if scene == "rigid":
            rows += mujoco_rows(ref, args.quick)
            rows += exudyn_rigid_rows(ref, args.quick)
            for code in ("MuJoCo", "Exudyn"):
                best = min((r for r in rows if r["scene"] == scene and r["code"] == code),
                           key=lambda r: r["error"], default=None)  # fmt: skip
                if best:
                    notes[f"rigid_{code}_most_accurate"] = dict(method=best["method"],
                                                                param=best["param"],
                                                                error=best["error"])  # fmt: skip
        else:
            ex_rows, ex_ref, ex_acc, check = exudyn_cable(args.quick)
            rows += ex_rows
            if ex_ref is not None:
                diff = np.linalg.norm(ex_ref - ref, axis=-1)
                notes["cable_references_difference_m"] = dict(max=float(diff.max()),
                                                              at_t=float(np.argmax(diff) * 0.01),
                                                              final=float(diff[-1]))  # fmt: skip
                notes["cable_exudyn_reference_accuracy_m"] = ex_acc
                notes["exudyn_rk44_check"] = check
                print(f"cable: our reference and Exudyn's differ by up to {diff.max():.2e} m "
                      f"(t = {np.argmax(diff) * 0.01:.2f} s)", flush=True)  # fmt: skip
                levels = [lv for lv in levels if lv >= 10 * ex_acc]
        tables[scene] = matched(rows, scene, levels)
        print_matched(scene, tables[scene])

    steps = per_step(rows)
    print("\ncost per step and per force evaluation (each method's longest run)")
    for s in steps:
        ev = ("" if s["us_per_eval"] is None else
              f"  {s['evals_per_step']:5.2f} evals/step  {s['us_per_eval']:8.2f} µs/eval")
        print(f"  {s['scene']:6s} {s['code']:7s} {s['method']:34s} {s['steps']:9d} steps "
              f"{s['us_per_step']:9.2f} µs/step{ev}")
    overheads = xla_overheads()
    print("XLA:CPU overheads: " + ", ".join(f"{k} {v:.3f}" for k, v in overheads.items()))
    if "rigid" in args.scenes:
        overheads["calls"] = call_overhead(args.quick)
        for k, v in overheads["calls"].items():
            print(f"  {k}: public call {v['public_s'] * 1e3:.2f} ms, inside one jit "
                  f"{v['one_jit_s'] * 1e3:.2f} ms")

    meta = dict(machine=platform.machine(), processor=platform.processor(), cpus=os.cpu_count(),
                load_average=os.getloadavg(), device=str(jax.devices()[0]), jax=jax.__version__,
                mujoco=getattr(mujoco_pendulum.mujoco, "__version__", None),
                exudyn=getattr(exudyn_models.exu, "__version__", None), quick=args.quick,
                repeat=REPEAT, budget_s=BUDGET_S, wall_s=time.perf_counter() - t_start,
                command=shlex.join(["python", "benchmarks/peers/run.py",
                                    *(sys.argv[1:] if argv is None else argv)]))  # fmt: skip
    OUT.mkdir(exist_ok=True)
    results = dict(meta=meta, rows=rows, matched=tables, per_step=steps,
                   xla_overheads=overheads, notes=notes)  # fmt: skip
    (OUT / "peers.json").write_text(json.dumps(results, indent=1))
    plot(results, OUT / "peers.png")
    print(f"\nwrote {OUT / 'peers.json'} and {OUT / 'peers.png'} "
          f"({time.perf_counter() - t_start:.0f} s)")


def plot(results, path):
    """Error against run time of every code's methods, per scene, from a results file alone
    (the documentation site renders it from its copy in docs/data/)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["rows"]
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    style = {"ours": "o-", "MuJoCo": "s--", "Exudyn": "^:"}
    colors = plt.get_cmap("tab20").colors
    fig, axes = plt.subplots(1, len(scenes), figsize=(8 * len(scenes), 6), squeeze=False)
    for ax, scene in zip(axes[0], scenes, strict=True):
        methods = sorted({(r["code"] != "ours", r["method"]) for r in rows if r["scene"] == scene})
        for i, (_, m) in enumerate(methods):
            r = sorted((x for x in rows if x["scene"] == scene and x["method"] == m),
                       key=lambda x: -x["param"])  # the sweep's order
            ax.loglog([x["run_s"] for x in r], [x["error"] for x in r], style[r[0]["code"]],
                      color=colors[i % len(colors)], label=m, markersize=4, linewidth=1)
        ax.set_xlabel("run time (s; ours after compilation)")
        ax.set_ylabel("max error over the trajectory (m)")
        ax.set_title({"rigid": "rigid pendulum, 2 s (CG)",
                      "cable": "cable pendulum, 8 elements, 1 s (tip)"}[scene])  # fmt: skip
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
