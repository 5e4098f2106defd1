"""The seed's 3-D rigid pendulum against MuJoCo and Exudyn, one interleaved run (issue 30).

    pip install .[peers]
    python benchmarks/peers/rigid3d.py [--quick] [--rounds 5] [--tables rigid batch] [--no-pin]

(`python benchmarks/peers/run.py` prints these tables with the large-mesh one.)

**Scene**: `tj.scenes.rigid_pendulum()`: the steel bar 0.4 × 0.02 × 0.02 m, ρ = 7800, on a
spherical joint at the centre of an end face, released from rest horizontal, g = 9.81, 2 s;
ours in 7 coordinates (r and Euler parameters) with 4 constraints (the joint and the
normalization). MuJoCo: a box on a ball joint (quaternion, 3 DOF; `mujoco_pendulum.py`).
Exudyn: `ObjectRigidBody` with Euler parameters and `ObjectJointSpherical` (`exudyn_models.
rigid_3d`, 7 coordinates as ours).

**Error**: the max over the trajectory, every 0.01 s, of the CG position error (m). All codes
are measured against one reference, our explicit Adams at rtol = atol = 1e-12: the exact
motion is the same for every code (a rigid body with the box's exact inertia, no joint
compliance), and the run prints how close each peer's most accurate run comes to it (it is
each peer's own converged solution to that distance).

**Configurations**
- ours: `TLISMNI()` (the default: fixed-point outer loop, Newmark, rtol = atol = 1e-8) at
  fixed steps from 1e-2 down, through the public call and as one jitted call
  (`eqx.filter_jit` of `tj.simulate`: no host-side checks, one dispatch; what a user's
  jitted loss or loop compiles); explicit Adams (adaptive, and order 4 at fixed steps) and
  diffrax Tsit5 / Dopri8 (`tj.ODE`) as jitted calls: the "best driver" is the fastest of all.
- MuJoCo: RK4 over a sweep of dt (the table's peer), and its default integrator (Euler) and
  implicitfast; the C stepping alone (one `mj_step(nstep=all)` call).
- Exudyn: generalized-α at its default settings (ρ∞ = 0.9, modified Newton, relative
  tolerance 1e-8, absolute 1e-10) and tuned (ρ∞ = 1 and 0.9 at Newton tolerance 1e-10),
  all at fixed steps (its step reduction after a failed Newton solve off, so that a failure
  fails); `SolveDynamic` timed without the assembly. "Exudyn best" is the fastest of the
  three at each level.

**Timing**: ours are timed by the same call saving only the final state, where it takes the
same steps to the same final state (checked; the error comes from the call saving every
0.01 s), as MuJoCo's stepping is timed without its sampling; Exudyn's solve records its
sensor every 0.01 s. The process pins itself to one core (before JAX starts its threads); every
configuration is run once to compile and warm up (ours: compile time = first call − best
later call), then R rounds run every configuration once each, in turn, and the best round
of each counts: all codes see the same minutes of the machine. Matched accuracy: each
method's run time at an error level, interpolated log–log between neighbouring runs of its
sweep (or its fastest run at a smaller error); ratios > 1: ours slower.

**Batch** (`--tables batch`): 256 pendulums, initial angles evenly spaced in [0, 0.5] rad
below the horizontal, over 0.5 s, one core: `tj.sweep(rigid_pendulum, {"initial_angle": ...},
TLISMNI())` and with the explicit Adams PECE (`tj.Adams(order=k)`, k = 4, 5, 6, fixed steps
dividing 0.5 s; the fastest order at each level counts) (only the final state saved) against
MuJoCo's `rollout` (RK4, one MjData: one thread; output arrays preallocated) over a sweep of
steps each. Error: the max over the
members of the CG error at 0.5 s, against MuJoCo's RK4 at dt = 2.5e-4 on every member, the
exact motion to round-off: the full run checks it against our explicit Adams (order 4,
dt = 2.5e-4, vmapped) and prints the difference.

Writes benchmarks/results/rigid3d.{json,png} (`--tables batch` alone: rigid3d_batch.{json,png}).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

if __name__ == "__main__" and "--no-pin" not in sys.argv and hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # before JAX starts its threads

import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

import tlismni_jax as tj  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE)]
import exudyn_models  # noqa: E402
import mujoco_pendulum  # noqa: E402
from run import fastest, time_at  # noqa: E402  (matched accuracy, as the planar tables)

OUT = HERE.parent / "results"
T1, SAVE_DT = 2.0, 0.01
TS = np.round(np.arange(0, T1 + 1e-12, SAVE_DT), 10)
LEVELS = [10.0**-k for k in range(3, 10)]
#: issue 30's targets: (row, levels it applies to, bound)
TARGETS = {"TLISMNI / Exudyn gen-α (default)": (1e-3, 1e-6, 1.0),
           "TLISMNI / Exudyn gen-α (best)": (1e-3, 1e-6, 1.0),
           "best of ours / MuJoCo RK4": (1e-6, 1e-9, 1.0)}  # fmt: skip
BATCH, BATCH_T1, BATCH_ANGLES = 256, 0.5, (0.0, 0.5)
REF_DT = 2.5e-4  # MuJoCo RK4's error there is ~1e-13 m (RK4 at dt 1e-3: 3e-12 m)
BATCH_TARGET = 2.0


def err(y, ref):
    return float(np.max(np.linalg.norm(np.asarray(y) - ref, axis=-1)))


# ---- ours -------------------------------------------------------------------------------------


def cg(sol):
    return np.asarray(sol.q)[:, :3]  # the body's r is its centre of mass


def ours_configs(model, quick):
    """[(family, method, param, fn, fn_end)]: fn() saves every 0.01 s (for the error),
    fn_end() the final state alone (for the time, as MuJoCo's is timed: the same steps
    without sampling)."""
    out = []
    dts = [1e-2 / 2**k for k in range(8)]  # 1e-2 … 7.8e-5: 1e-3 … 1e-7 m
    if quick:
        dts = [1e-2, 2e-3, 5e-4]
    solver = tj.TLISMNI()
    at_ts, end = tj.SaveAt(t0=False, t1=False, ts=TS), tj.SaveAt(t0=False, steps=False)

    @eqx.filter_jit
    def tl_jit(model, dt, every):
        return tj.simulate(model, solver, 0.0, T1, dt, throw=False,
                           saveat=tj.SaveAt(steps=every) if every else end)  # fmt: skip

    for dt in dts:
        every = int(round(SAVE_DT / dt))

        def public(dt=dt, every=every):
            at = tj.SaveAt(steps=every) if every else end
            return tj.simulate(model, solver, 0.0, T1, dt, saveat=at)

        out.append(("TLISMNI", "TLISMNI() public call", dt, public,
                    lambda public=public: public(every=None)))  # fmt: skip
        if not quick and dt in (1e-2, 2.5e-3, 6.25e-4):  # (compilations per step size)
            out.append(("TLISMNI", "TLISMNI() jitted call", dt,
                        lambda dt=dt, every=every: tl_jit(model, dt, every),
                        lambda dt=dt: tl_jit(model, dt, None)))  # fmt: skip

    @eqx.filter_jit
    def adams_adaptive(model, tol, sampled):
        at = at_ts if sampled else end
        return tj.simulate(model, tj.Adams(), 0.0, T1, saveat=at, throw=False,
                           stepsize_controller=diffrax.PIDController(rtol=tol, atol=tol))

    @eqx.filter_jit
    def adams_fixed(model, dt, sampled):
        at = at_ts if sampled else end
        return tj.simulate(model, tj.Adams(order=4), 0.0, T1, dt, saveat=at, throw=False)

    tols = [1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11]
    if quick:
        tols = [1e-5, 1e-7, 1e-9]
    for tol in tols:
        out.append(("ours", "Adams adaptive, jitted call", tol,
                    lambda tol=tol: adams_adaptive(model, jnp.asarray(tol), True),
                    lambda tol=tol: adams_adaptive(model, jnp.asarray(tol), False)))  # fmt: skip
    for dt in ([5e-3, 1.25e-3] if not quick else []):  # (two compilations each: ~40 s)
        out.append(("ours", "Adams order 4 fixed, jitted call", dt,
                    lambda dt=dt: adams_fixed(model, dt, True),
                    lambda dt=dt: adams_fixed(model, dt, False)))  # fmt: skip
    odes = (("Tsit5", diffrax.Tsit5()), ("Dopri8", diffrax.Dopri8()))
    for name, ode in odes[:1] if quick else odes:
        @eqx.filter_jit
        def whole(model, tol, sampled, ode=ode):
            at = at_ts if sampled else end
            ctrl = diffrax.PIDController(rtol=tol, atol=tol)
            return tj.simulate(model, tj.ODE(ode), 0.0, T1, saveat=at, throw=False,
                               stepsize_controller=ctrl, max_steps=1_000_000)  # fmt: skip

        for tol in tols:
            out.append(("ours", f"diffrax {name}, jitted call", tol,
                        lambda tol=tol, whole=whole: whole(model, jnp.asarray(tol), True),
                        lambda tol=tol, whole=whole: whole(model, jnp.asarray(tol), False)))
    return out


def steps_and_evals(method, sol):
    s = sol.stats
    steps = int(s["num_steps"] + s.get("num_rejected_steps", 0))
    if method.startswith("TLISMNI"):
        return steps, int(s["num_outer_iterations"])
    if "Adams" in method:
        return steps, int(s["num_force_evaluations"])
    return steps, steps * (6 if "Tsit5" in method else 12)


def reference(model):
    s = tj.simulate(model, tj.Adams(), 0.0, T1, saveat=tj.SaveAt(t0=False, t1=False, ts=TS),
                    stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-12))
    assert bool(s.succeeded)
    return cg(s)


# ---- peers ------------------------------------------------------------------------------------


def mujoco_configs(quick):
    if not mujoco_pendulum.available():
        print("  MuJoCo is not installed (pip install .[peers]): skipped")
        return []
    rk4 = [1e-2, 5e-3, 2.5e-3, 2e-3, 1.25e-3, 1e-3, 5e-4, 2.5e-4, 1.25e-4, 1e-4]
    first = [2e-3, 1e-3, 5e-4, 2e-4, 1e-4, 5e-5, 2e-5]
    sweeps = [("RK4", rk4), ("Euler", first[:6]), ("implicitfast", first[:6])]
    if quick:
        sweeps = [("RK4", [1e-2, 2.5e-3, 1e-3, 2.5e-4]), ("Euler", [2e-3, 2e-4])]
    out = []
    for integ, dts in sweeps:
        for dt in dts:
            fam = "MuJoCo RK4" if integ == "RK4" else "MuJoCo other"
            out.append((fam, f"MuJoCo ball {integ}", dt,
                        lambda dt=dt, integ=integ: mujoco_pendulum.solve(
                            dt, integ, "ball", repeat=1), None))  # fmt: skip
    return out


def exudyn_configs(quick):
    if not exudyn_models.available():
        print("  Exudyn is not installed (pip install .[peers]): skipped")
        return []
    hs = [1e-2, 5e-3, 2e-3, 1e-3, 5e-4, 2e-4, 1e-4, 5e-5]
    variants = [("Exudyn default", "Exudyn gen-α defaults (ρ∞=0.9, tol 1e-8)",
                 dict(defaults=True)),
                ("Exudyn tuned", "Exudyn gen-α ρ∞=1, tol 1e-10", dict(rho_inf=1.0)),
                ("Exudyn tuned", "Exudyn gen-α ρ∞=0.9, tol 1e-10", dict(rho_inf=0.9))]
    if quick:
        hs, variants = [1e-2, 1e-3, 2e-4], variants[:2]
    out = []
    for fam, label, kw in variants:
        for h in hs:
            out.append((fam, label, h, lambda h=h, kw=kw: exudyn_models.solve(
                "rigid_3d", h, repeat=1, **kw), None))  # fmt: skip
    return out


# ---- the interleaved run ------------------------------------------------------------------------


def run_all(configs, ref, rounds):
    """Warm-up (compile) each configuration, then `rounds` rounds of every configuration in
    turn; rows with the best round's run time. Ours are timed by `fn_end` (the final state
    alone) where it takes the same steps to the same final state as `fn`, else by `fn`."""
    rows = []
    for fam, method, param, fn, fn_end in configs:
        t = time.perf_counter()
        try:
            out = fn()
            if not isinstance(out, dict):
                out = jax.block_until_ready(out)
                first = time.perf_counter() - t
                if fn_end is not None:
                    t = time.perf_counter()
                    end = jax.block_until_ready(fn_end())
                    first_end = time.perf_counter() - t
        except Exception as ex:  # a failed run is a data point too
            print(f"  {method:44s} {param:9.2e} failed: {type(ex).__name__}: {ex}"[:160])
            continue
        if isinstance(out, dict):  # a peer: its solve's own timing, its samples
            row = dict(family=fam, method=method, param=param, error=err(out["y"], ref[:, [0, 2]]),
                       steps=out["steps"], evals=out.get("newton_iterations"),
                       times=[], peer=True, fn=fn)  # fmt: skip
            if "RK4" in method:
                row["evals"] = 4 * out["steps"]
        else:
            if not bool(out.succeeded):
                print(f"  {method:44s} {param:9.2e} failed: {out.result}")
                continue
            steps, evals = steps_and_evals(method, out)
            same = (fn_end is not None and bool(end.succeeded)
                    and steps_and_evals(method, end)[0] == steps
                    and float(np.max(np.abs(np.asarray(end.q[-1]) - np.asarray(out.q[-1]))))
                    <= 1e-12)  # fmt: skip
            row = dict(family=fam, method=method, param=param, error=err(cg(out), ref),
                       steps=steps, evals=evals, first_s=first_end if same else first,
                       times=[], peer=False, timed="final state only" if same else "sampled",
                       fn=fn_end if same else fn)  # fmt: skip
        rows.append(row)
    for _ in range(rounds):
        for row in rows:
            fn = row["fn"]
            if row["peer"]:
                row["times"].append(fn()["run_s"])
            else:
                t = time.perf_counter()
                jax.block_until_ready(fn())
                row["times"].append(time.perf_counter() - t)
    for row in rows:
        del row["fn"]
        row["run_s"] = min(row["times"])
        if not row["peer"]:
            row["compile_s"] = max(row.pop("first_s") - row["run_s"], 0.0)
        row["us_per_step"] = 1e6 * row["run_s"] / row["steps"]
        row["evals_per_step"] = row["evals"] / row["steps"] if row["evals"] else None
        print(f"  {row['method']:44s} {row['param']:9.2e} error {row['error']:9.2e} m  "
              f"run {row['run_s'] * 1e3:9.3f} ms  {row['us_per_step']:7.2f} µs/step  "
              f"evals/step {row['evals_per_step'] or float('nan'):5.2f}"
              + (f"  compile {row['compile_s']:5.2f} s" if "compile_s" in row else "")
              + ("  (timed sampled)" if row.get("timed") == "sampled" else ""),
              flush=True)  # fmt: skip
    return rows


GROUPS = {
    "TLISMNI": lambda r: r["family"] == "TLISMNI",
    "best of ours": lambda r: not r["peer"],
    "Exudyn default": lambda r: r["family"] == "Exudyn default",
    "Exudyn best": lambda r: r["family"].startswith("Exudyn"),
    "MuJoCo RK4": lambda r: r["family"] == "MuJoCo RK4",
    "MuJoCo Euler (default)": lambda r: r["method"] == "MuJoCo ball Euler",
    "MuJoCo best": lambda r: r["family"].startswith("MuJoCo"),
}
RATIOS = {
    "TLISMNI / Exudyn gen-α (default)": ("TLISMNI", "Exudyn default"),
    "TLISMNI / Exudyn gen-α (best)": ("TLISMNI", "Exudyn best"),
    "TLISMNI / MuJoCo RK4": ("TLISMNI", "MuJoCo RK4"),
    "best of ours / MuJoCo RK4": ("best of ours", "MuJoCo RK4"),
    "best of ours / MuJoCo best": ("best of ours", "MuJoCo best"),
}


def matched(rows, levels=LEVELS):
    table = []
    for level in levels:
        e = dict(level=level)
        for g, sel in GROUPS.items():
            t, m, how = fastest([r for r in rows if sel(r)], level)
            e[g] = dict(run_s=t, method=m, param=how)
        e["ratios"] = {k: (e[a]["run_s"] / e[b]["run_s"]
                           if e[a]["run_s"] and e[b]["run_s"] else None)
                       for k, (a, b) in RATIOS.items()}  # fmt: skip
        table.append(e)
    return table


def target_of(name, level):
    if name not in TARGETS:
        return None
    lo, hi, bound = TARGETS[name]
    return bound if hi <= level * (1 + 1e-9) and level <= lo * (1 + 1e-9) else None


def ratio_table(table):
    """The issue's table: rows of ratios at each level, the target beside each."""
    fmt = lambda x: "—" if x is None else f"{x:.2f}"  # noqa: E731
    head = "| accuracy | " + " | ".join(f"{e['level']:.0e} m" for e in table) + " |"
    lines = [head, "|---" * (len(table) + 1) + "|"]
    for name in RATIOS:
        cells = []
        for e in table:
            r, tgt = e["ratios"][name], target_of(name, e["level"])
            cells.append(fmt(r) + ("" if tgt is None else
                                   f" (≤ {tgt:g}{' ✓' if r is not None and r <= tgt else ''})"))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def detail(table):
    lines = []
    for e in table:
        lines.append(f"  {e['level']:.0e} m:")
        for g in GROUPS:
            x = e[g]
            lines.append(f"      {g:24s} " + ("—" if x["run_s"] is None else
                         f"{x['run_s'] * 1e3:9.3f} ms  {x['method']} [{x['param']}]"))
    return "\n".join(lines)


def per_step(rows):
    """µs per step and evaluations per step of each method, at its longest run."""
    out = []
    for m in dict.fromkeys(r["method"] for r in rows):
        r = max((x for x in rows if x["method"] == m), key=lambda x: x["steps"])
        out.append(dict(method=m, param=r["param"], steps=r["steps"], us_per_step=r["us_per_step"],
                        evals_per_step=r["evals_per_step"],
                        us_per_eval=(r["us_per_step"] / r["evals_per_step"]
                                     if r["evals_per_step"] else None),
                        compile_s=r.get("compile_s")))  # fmt: skip
    return out


def rigid(quick, rounds):
    model = tj.scenes.rigid_pendulum()
    t = time.perf_counter()
    ref = reference(model)
    print(f"rigid 3-D: reference (Adams, tol 1e-12) in {time.perf_counter() - t:.1f} s",
          flush=True)  # fmt: skip
    configs = ours_configs(model, quick) + mujoco_configs(quick) + exudyn_configs(quick)
    rows = run_all(configs, ref, rounds)
    table = matched(rows)
    agreement = {}
    for fam in ("MuJoCo RK4", "Exudyn default", "Exudyn tuned"):
        r = [x for x in rows if x["family"] == fam]
        if r:
            best = min(r, key=lambda x: x["error"])
            agreement[fam] = dict(method=best["method"], param=best["param"], error=best["error"])
    return dict(rows=rows, matched=table, per_step=per_step(rows), peers_closest=agreement)


def print_rigid(res):
    print("\nseed's 3-D rigid pendulum (tj.scenes.rigid_pendulum()), 2 s, matched accuracy "
          "(ratio = run time of ours / the peer's; > 1: ours slower; target in brackets)")
    print(ratio_table(res["matched"]))
    print(detail(res["matched"]))
    print("closest run of each peer to the shared reference (its own converged motion to "
          "that distance): " + ", ".join(f"{k} {v['param']:g}: {v['error']:.1e} m"
                                         for k, v in res["peers_closest"].items()))
    print("per step (each method's longest run): µs/step, evaluations/step, µs/evaluation, "
          "compile s")
    for s in res["per_step"]:
        ev = "" if s["evals_per_step"] is None else (
            f"  {s['evals_per_step']:5.2f} evals/step  {s['us_per_eval']:6.2f} µs/eval")
        c = "" if s["compile_s"] is None else f"  compile {s['compile_s']:5.2f} s"
        print(f"  {s['method']:44s} {s['steps']:7d} steps {s['us_per_step']:7.2f} µs/step{ev}{c}")


# ---- batch --------------------------------------------------------------------------------------


def _adams_batch(angles):
    @eqx.filter_jit
    def ref(a):
        def one(a):
            s = tj.simulate(tj.scenes.rigid_pendulum(initial_angle=a), tj.Adams(order=4), 0.0,
                            BATCH_T1, 2.5e-4, saveat=tj.SaveAt(steps=False), throw=False)
            return s.q[-1, :3], s.succeeded

        return jax.vmap(one)(a)

    parts = [ref(jnp.asarray(a)) for a in np.split(np.asarray(angles), len(angles) // 16)]
    assert all(bool(jnp.all(p[1])) for p in parts)
    return np.concatenate([np.asarray(p[0]) for p in parts])


def _mujoco_batch(dt, angles):
    """A closure running MuJoCo's rollout of the batch; returns (run s, final CGs (B, 3))."""
    mujoco = mujoco_pendulum.mujoco
    from mujoco import rollout

    m = mujoco.MjModel.from_xml_string(mujoco_pendulum.xml(dt, "RK4", "ball"))
    d = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    n_state = mujoco.mj_stateSize(m, spec)
    state0 = np.empty((len(angles), n_state))
    for i, a in enumerate(angles):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = [np.cos(a / 2), 0.0, np.sin(a / 2), 0.0]  # about +y: +x → (c, 0, −s)
        mujoco.mj_forward(m, d)
        mujoco.mj_getState(m, d, state0[i], spec)
    nstep = int(round(BATCH_T1 / dt))
    out = np.empty((len(angles), nstep, n_state))
    sens = np.empty((len(angles), nstep, 0))
    qpos = slice(1, 1 + m.nq)  # the state starts with time

    def run():
        t = time.perf_counter()
        rollout.rollout(m, d, state0, nstep=nstep, state=out, sensordata=sens)
        run_s = time.perf_counter() - t
        w, x, y, z = out[:, -1, qpos].T
        axis = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1)
        return run_s, 0.2 * axis  # the CG, half the bar's 0.4 m along its axis

    return run


def _sweep_batch(dt, angles, solver=None):
    params = {"initial_angle": jnp.asarray(angles)}

    def run():
        t = time.perf_counter()
        sol = jax.block_until_ready(tj.sweep(tj.scenes.rigid_pendulum, params, solver, 0.0,
                                             BATCH_T1, dt, saveat=tj.SaveAt(steps=False)))
        run_s = time.perf_counter() - t
        assert bool(np.all(np.asarray(sol.succeeded))), "a sweep member failed"
        return run_s, np.asarray(sol.q)[:, -1, :3]

    return run


#: `tj.sweep` with the explicit Adams PECE at fixed steps: (order, steps dividing 0.5 s).
BATCH_ADAMS = {4: [5e-2, 2.5e-2, 1.25e-2], 5: [5e-2, 2.5e-2], 6: [2.5e-2, 1.25e-2, 6.25e-3]}
BATCH_ADAMS_QUICK = {4: [2.5e-2]}


def batch(quick, rounds):
    angles = np.linspace(*BATCH_ANGLES, BATCH)
    t = time.perf_counter()
    if mujoco_pendulum.available():
        ref = _mujoco_batch(REF_DT, angles)()[1]
        what = f"MuJoCo RK4 at dt {REF_DT:g}"
        if not quick:  # the check that it is the exact motion: our Adams on every member
            check = err(ref, _adams_batch(angles))
            what += f"; our Adams (order 4, dt 2.5e-4) differs by {check:.1e} m"
    else:
        ref, what = _adams_batch(angles), "our Adams, order 4, dt 2.5e-4"
    print(f"batch: reference ({what}) in {time.perf_counter() - t:.1f} s", flush=True)
    dts_ours = [2.5e-2, 1e-2, 5e-3, 2.5e-3, 1e-3, 5e-4] if not quick else [5e-3]
    dts_mj = [1e-1, 5e-2, 2.5e-2, 1e-2, 5e-3, 2.5e-3] if not quick else [5e-2, 2.5e-2, 1e-2]
    cfgs = [("tj.sweep TLISMNI()", dt, _sweep_batch(dt, angles)) for dt in dts_ours]
    cfgs += [(f"tj.sweep Adams(order={k})", dt, _sweep_batch(dt, angles, tj.Adams(order=k)))
             for k, dts in (BATCH_ADAMS_QUICK if quick else BATCH_ADAMS).items() for dt in dts]
    if mujoco_pendulum.available():
        cfgs += [("MuJoCo rollout RK4", dt, _mujoco_batch(dt, angles)) for dt in dts_mj]
    rows = []
    for method, dt, fn in cfgs:
        t = time.perf_counter()
        _, y = fn()
        rows.append(dict(method=method, param=dt, error=err(y, ref), first_s=time.perf_counter()
                         - t, times=[], fn=fn, steps=int(round(BATCH_T1 / dt))))  # fmt: skip
    for _ in range(rounds):
        for r in rows:
            r["times"].append(r["fn"]()[0])
    for r in rows:
        del r["fn"]
        r["run_s"] = min(r["times"])
        r["compile_s"] = max(r.pop("first_s") - r["run_s"], 0.0)
        r["us_per_member_step"] = 1e6 * r["run_s"] / (BATCH * r["steps"])
        print(f"  {r['method']:22s} dt {r['param']:8.2e}: error {r['error']:9.2e} m  run "
              f"{r['run_s'] * 1e3:9.2f} ms  {r['us_per_member_step']:6.3f} µs/member-step  "
              f"first call {r['compile_s']:5.2f} s more", flush=True)  # fmt: skip
    table = []
    for level in [1e-3, 1e-4, 1e-5, 1e-6, 1e-7]:
        a = time_at([r for r in rows if r["method"] == "tj.sweep TLISMNI()"], level)
        # Adams: the fastest order at each level (`fastest`: interpolated within an order)
        c = fastest([r for r in rows if r["method"].startswith("tj.sweep Adams")], level)
        b = time_at([r for r in rows if r["method"].startswith("MuJoCo")], level)
        table.append(dict(level=level, sweep_s=a[0], sweep_dt=a[1], rollout_s=b[0],
                          rollout_dt=b[1], ratio=a[0] / b[0] if a[0] and b[0] else None,
                          adams_s=c[0], adams_method=c[1], adams_dt=c[2],
                          adams_ratio=c[0] / b[0] if c[0] and b[0] else None))  # fmt: skip
    return dict(rows=rows, matched=table, batch=BATCH, t1=BATCH_T1, angles=BATCH_ANGLES,
                reference=what)


def print_batch(res):
    print(f"\nbatch of {res['batch']} 3-D rigid pendulums over {res['t1']} s on one core: "
          f"tj.sweep / MuJoCo rollout (RK4) at matched accuracy (target ≤ {BATCH_TARGET:g})")
    fmt = lambda x, d: "—" if x is None else f"{x * 1e3:.1f} ms [dt {d}]"  # noqa: E731
    mark = lambda r: "—" if r is None else f"{r:.2f}" + (" ✓" if r <= BATCH_TARGET else "")  # noqa: E731
    print("| accuracy | tj.sweep TLISMNI() | tj.sweep Adams (fastest order) | MuJoCo rollout | "
          "ratio TLISMNI | ratio Adams |\n|---|---|---|---|---|---|")
    print(f"(reference: {res['reference']})")
    for e in res["matched"]:
        k = "" if e.get("adams_method") is None else e["adams_method"].split("=")[1].rstrip(")")
        adams = fmt(e.get("adams_s"), f"{e.get('adams_dt')}, order {k}")
        print(f"| {e['level']:.0e} m | {fmt(e['sweep_s'], e['sweep_dt'])} | {adams} | "
              f"{fmt(e['rollout_s'], e['rollout_dt'])} | {mark(e['ratio'])} | "
              f"{mark(e.get('adams_ratio'))} |")


# ---- main ---------------------------------------------------------------------------------------


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [k for k in ("rigid", "batch") if k in results]
    fig, axes = plt.subplots(1, len(panels), figsize=(8 * len(panels), 6), squeeze=False)
    colors = plt.get_cmap("tab20").colors
    for ax, key in zip(axes[0], panels, strict=True):
        rows = results[key]["rows"]
        for i, m in enumerate(dict.fromkeys(r["method"] for r in rows)):
            r = sorted((x for x in rows if x["method"] == m), key=lambda x: -x["param"])
            peer = r[0].get("peer", m.startswith("MuJoCo"))
            ax.loglog([x["run_s"] for x in r], [x["error"] for x in r],
                      "s--" if peer else "o-", color=colors[i % len(colors)], label=m,
                      markersize=4, linewidth=1)  # fmt: skip
        ax.set_xlabel("run time (s, best round; ours after compilation)")
        ax.set_ylabel("max CG error (m)")
        ax.set_title({"rigid": "seed's 3-D rigid pendulum, 2 s, one core",
                      "batch": f"{BATCH} pendulums, {BATCH_T1} s, one core"}[key])
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="short sweeps, 2 rounds")
    ap.add_argument("--rounds", type=int, default=None, help="timed rounds (default 5)")
    ap.add_argument("--tables", nargs="+", default=["rigid", "batch"], choices=["rigid", "batch"])
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    args = ap.parse_args(argv)
    rounds = args.rounds or (2 if args.quick else 5)
    t0 = time.perf_counter()
    results = {}
    if "rigid" in args.tables:
        results["rigid"] = rigid(args.quick, rounds)
        print_rigid(results["rigid"])
    if "batch" in args.tables:
        results["batch"] = batch(args.quick, rounds)
        print_batch(results["batch"])
    pinned = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    results["meta"] = dict(date=time.strftime("%Y-%m-%d"), machine=platform.machine(),
                           cpus=os.cpu_count(), affinity=pinned, jax=jax.__version__,
                           mujoco=getattr(mujoco_pendulum.mujoco, "__version__", None),
                           exudyn=getattr(exudyn_models.exu, "__version__", None),
                           rounds=rounds, quick=args.quick, load=os.getloadavg(),
                           wall_s=time.perf_counter() - t0,
                           command=" ".join(["python", *sys.argv]))  # fmt: skip
    OUT.mkdir(exist_ok=True)
    name = "rigid3d" if "rigid" in args.tables else "rigid3d_batch"  # (keeps the full run's)
    (OUT / f"{name}.json").write_text(json.dumps(results, indent=1))
    plot(results, OUT / f"{name}.png")
    print(f"wrote {OUT / (name + '.json')} and {OUT / (name + '.png')} "
          f"({time.perf_counter() - t0:.0f} s)")
    return results


if __name__ == "__main__":
    main()
