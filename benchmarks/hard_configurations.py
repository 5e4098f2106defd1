"""Hard configurations (issue 7): what TLISMNI does at singular positions, with redundant
constraints, far from the constraint manifold, and with HHT at the ends of its range.

Prints four tables and saves a plot (benchmarks/results/hard_configurations.png):

1. Singular positions, per repartition policy: a non-Grashof four-bar through the crank's
   toggle (g = 0), a parallelogram through its change point (g = 0; also with
   rtol = atol = 1e-6), the seed's 3-D pendulum spun about the vertical. Result code,
   failure time, partition switches, max |E − E0|/E0, max constraint residuals, compile and
   run time.
2. The planar crank-rocker built in 3-D with revolute joints (3 redundant equations removed)
   against the same linkage built planar: crank-angle difference per step size and of the
   Richardson extrapolants.
3. Initial states far from the manifold (the pendulum): distance moved, ‖C‖, the tangential
   part of q − q0 (KKT residual).
4. HHT-α on the spinning pendulum: observed order (differences between h, h/2, h/4) per α,
   and the energy lost by the flexible pendulum (3 planar ANCF cable elements, 0.2 s).

    python benchmarks/hard_configurations.py [--out benchmarks/results]
"""

import argparse
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import tlismni_jax as tj
from tlismni_jax._model.redundancy import _evaluate
from tlismni_jax._simulate import check_init_result, initial_state, integrate

POLICIES = {"never": tj.Fixed(), "on_ill_conditioning": tj.OnIllConditioning(),
            "every_step": tj.EveryStep()}  # fmt: skip

NON_GRASHOF = dict(crank=0.2, coupler=0.25, rocker=0.22, ground=0.35)
PARALLELOGRAM = dict(crank=0.1, coupler=0.3, rocker=0.1, ground=0.3)
CRANK_ROCKER = dict(crank=0.1, coupler=0.3, rocker=0.25, ground=0.3)


def run(model, solver, dt, n, every=1):
    """The compiled time loop with a traced dt; returns (solution, compile s, run s)."""
    state, result = initial_state(model, solver, 0.0, None, None)
    state = check_init_result(result, state)
    h = jnp.asarray(dt, model.dtype)
    times = []
    for _ in range(2):  # the first call compiles, the second is run time only
        t = time.perf_counter()
        sol = integrate(model, solver, state, h, h, n, tj.SaveAt(steps=every))
        jax.block_until_ready(sol.q)
        times.append(time.perf_counter() - t)
    return sol, times[0] - times[1], times[1]


CODES = ("successful", "outer_max_iterations", "outer_diverged", "inner_max_iterations",
         "nonfinite", "inconsistent_initial_state", "rank_deficient")


def code(result):
    """The RESULTS item's name."""
    return next((c for c in CODES if hasattr(tj.RESULTS, c) and result == getattr(tj.RESULTS, c)),
                "other")  # fmt: skip


def residuals(model, sol):
    pos = vel = 0.0
    for q, qd in zip(np.asarray(sol.q), np.asarray(sol.qd)):
        C, Cq = _evaluate(model, q, 0.0)
        pos, vel = max(pos, np.max(np.abs(C))), max(vel, np.max(np.abs(Cq @ qd)))
    return pos, vel


def singular_positions():
    cases = {
        "non-Grashof four-bar, toggle": (
            tj.scenes.four_bar(**NON_GRASHOF, crank_angle=1.5, crank_speed=10.0, g=0.0),
            1e-3, 400, {}),
        "parallelogram, change point": (
            tj.scenes.four_bar(**PARALLELOGRAM, crank_angle=np.pi / 2, crank_speed=10.0,
                               g=0.0), 1e-3, 400, {}),
        "parallelogram, rtol = atol = 1e-6": (
            tj.scenes.four_bar(**PARALLELOGRAM, crank_angle=np.pi / 2, crank_speed=10.0,
                               g=0.0), 1e-3, 400, dict(rtol=1e-6, atol=1e-6)),
        "3-D pendulum spun at 4 rad/s": (
            tj.scenes.rigid_pendulum(angular_velocity=(0.0, 0.0, 4.0)), 2e-3, 600, {}),
    }  # fmt: skip
    rows, curves = [], {}
    for name, (model, dt, n, kw) in cases.items():
        for policy, rule in POLICIES.items():
            sol, tc, tr = run(model, tj.TLISMNI(repartition=rule, **kw), dt, n, every=5)
            E = np.asarray(tj.energies(model, sol)["total"])
            failed = not bool(sol.succeeded)
            ok = np.asarray(sol.ts) <= float(sol.t_final)  # the states before a failure
            E0 = E[0] if abs(E[0]) > 1e-12 else 1.0
            pos, vel = residuals(model, sol)
            rows.append(dict(case=name, policy=policy, result=code(sol.result),
                             t_fail=float(sol.t_final) if failed else np.nan,
                             switches=int(np.sum(sol.repartitioned)),
                             dE=np.max(np.abs(E[ok] - E[0])) / abs(E0), pos=pos, vel=vel,
                             compile=tc, run=tr))  # fmt: skip
            if policy == "every_step":
                curves[name] = (np.asarray(sol.ts)[ok], (E[ok] - E[0]) / abs(E0))
    print("\n| case | policy | result | fails at t (s) | switches | max abs(E-E0)/E0 | "
          "max abs(C) | max abs(C_q qd) | compile (s) | run (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        res = r["result"]
        tf = "—" if np.isnan(r["t_fail"]) else f"{r['t_fail']:.3f}"
        print(f"| {r['case']} | {r['policy']} | {res} | {tf} | {r['switches']} | "
              f"{r['dE']:.1e} | {r['pos']:.1e} | {r['vel']:.1e} | {r['compile']:.1f} | "
              f"{r['run']:.2f} |")  # fmt: skip
    return curves


def planar_vs_spatial():
    planar = tj.scenes.four_bar(**CRANK_ROCKER, crank_angle=1.0, crank_speed=5.0,
                                density=7800.0 * 0.02)  # fmt: skip
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        spatial = tj.scenes.four_bar_3d(**CRANK_ROCKER, crank_angle=1.0, crank_speed=5.0)
    print("\n" + str([x.message for x in w][0]).splitlines()[0])
    n, t_end = 800, 0.2
    theta = {}
    for key, m in (("planar", planar), ("3-D", spatial)):
        for dt in (1e-3, 5e-4, 2.5e-4):
            sol, tc, tr = run(m, tj.TLISMNI(), dt, n, every=1)
            k = int(round(t_end / dt))
            idx = np.arange(0, k + 1, int(round(1e-3 / dt)))[1:]  # t = 1 ms … 0.2 s
            q = np.asarray(sol.q)[idx]
            theta[key, dt] = q[:, 2] if key == "planar" else 2 * np.arctan2(q[:, 6], q[:, 3])
            print(f"{key:7s} dt = {dt:.2e}: compile {tc:.1f} s, run {tr:.2f} s, "
                  f"switches {int(np.sum(sol.repartitioned))}")
    print("\n| dt (s) | max abs(θ_planar − θ_3D) (rad) | Richardson (dt, dt/2) (rad) |")
    print("|---|---|---|")
    for dt in (1e-3, 5e-4, 2.5e-4):
        raw = np.max(np.abs(theta["planar", dt] - theta["3-D", dt]))
        rich = "—"
        if dt != 2.5e-4:
            r = {k: (4 * theta[k, dt / 2] - theta[k, dt]) / 3 for k in ("planar", "3-D")}
            rich = f"{np.max(np.abs(r['planar'] - r['3-D'])):.2e}"
        print(f"| {dt:.2e} | {raw:.2e} | {rich} |")
    return np.arange(1, theta["planar", 1e-3].size + 1) * 1e-3, {
        dt: theta["planar", dt] - theta["3-D", dt] for dt in (1e-3, 5e-4, 2.5e-4)}


def far_initial_states():
    model = tj.scenes.rigid_pendulum()
    print("\n| q0 offset (m) | Euler parameters × | abs(q − q0) | max abs(C) | tangential part "
          "of q − q0 | result |")
    print("|---|---|---|---|---|---|")
    for offset, scale in (((0.3, -0.1, 0.2), 1.5), ((0.6, 0.3, 0.0), 0.5),
                          ((1.0, -1.0, 1.0), 3.0), ((0.0, 0.0, 0.0), 1e-3)):  # fmt: skip
        q0 = np.asarray(model.q0).copy()
        q0[:3] += offset
        q0[3:] *= scale
        state, result = initial_state(model, tj.TLISMNI(), 0.0, jnp.asarray(q0), None)
        C, Cq = _evaluate(model, state.q, 0.0)
        null = np.linalg.svd(Cq)[2][Cq.shape[0]:]
        dq = np.asarray(state.q) - q0
        print(f"| {offset} | {scale} | {np.linalg.norm(dq):.3f} | {np.max(np.abs(C)):.1e} | "
              f"{np.linalg.norm(null @ dq) / np.linalg.norm(dq):.1e} | "
              f"{code(result)} |")  # fmt: skip


def hht():
    model = tj.scenes.rigid_pendulum(angular_velocity=(0.0, 0.0, 4.0))
    hs, n = [4e-3, 2e-3, 1e-3], 300
    print("\n| α | q diff (h, h/2) | (h/2, h/4) | ratio | observed order |")
    print("|---|---|---|---|---|")
    for alpha in (0.0, -0.1, -1 / 3):
        solver = tj.TLISMNI(integrator=tj.HHT(alpha=alpha), repartition=tj.Fixed(), rtol=1e-12,
                            atol=1e-12)  # fmt: skip
        q = {h: np.asarray(run(model, solver, h, n)[0].q[int(round(n * hs[-1] / h))]) for h in hs}
        d = [np.max(np.abs(q[a] - q[b])) for a, b in zip(hs, hs[1:])]
        print(f"| {alpha:.4g} | {d[0]:.2e} | {d[1]:.2e} | {d[0] / d[1]:.2f} | "
              f"{np.log2(d[0] / d[1]):.2f} |")  # fmt: skip
    flex = tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable")
    print("\n| α | flexible pendulum (3 planar cable elements, h = 2.5e-4): E(0) − E(0.2 s) (J) "
          "| max(E − E0) (J) | result |")
    print("|---|---|---|---|")
    for alpha in (0.0, -0.1, -1 / 3):
        sol, _, _ = run(flex, tj.TLISMNI(integrator=tj.HHT(alpha=alpha)), 2.5e-4, 800, every=20)
        E = np.asarray(tj.energies(flex, sol)["total"])
        print(f"| {alpha:.4g} | {E[0] - E[-1]:.3e} | {np.max(E - E[0]):.1e} | "
              f"{code(sol.result)} |")  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    curves = singular_positions()
    ts, diffs = planar_vs_spatial()
    far_initial_states()
    hht()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for name, (t, e) in curves.items():
        ax[0].plot(t, e, label=name)
    ax[0].set(xlabel="t (s)", ylabel="(E − E0)/E0", title="every_step: energy error")
    ax[0].legend(fontsize=7)
    for dt, d in diffs.items():
        ax[1].semilogy(ts, np.abs(d) + 1e-16, label=f"dt = {dt:.2e}")
    ax[1].set(xlabel="t (s)", ylabel="|θ_planar − θ_3D| (rad)",
              title="crank-rocker: planar vs 3-D (redundancy removed)")  # fmt: skip
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "hard_configurations.png", dpi=120)
    print(f"\nsaved {out / 'hard_configurations.png'}")


if __name__ == "__main__":
    main()
