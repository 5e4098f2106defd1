"""float32 against float64, and tolerances down to 1e-13.

    python benchmarks/precision.py

For the seed's rigid pendulum (3-D bar on a spherical joint, 2 s, dt = 1e-3) and the planar
cable pendulum (3 elements, 0.2 s, dt = 1e-4, E = 2×10⁷; 0.05 s, dt = 2.5e-5, E = 2×10⁹),
each in float64 and float32, with rtol = atol from 1e-4 to 1e-13: the error of the trajectory
against the float64 run at the tightest tolerance that converges (1e-13 … 1e-10), as the max
over the saved points of the CG / tip position error (m); the constraint residual at position
level; mean outer iterations; compile and run time; and why a run failed. float32 tolerances
are floored at 10 ulps (1.2e-6, `_misc.tol_floor`), so its rows below that repeat.
Writes benchmarks/results/precision.json.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import tlismni_jax as tj

OUT = Path(__file__).resolve().parent / "results"
TOLS = [1e-4, 1e-6, 1e-8, 1e-10, 1e-12, 1e-13]


def scenes():
    def cable(E):
        return lambda dtype: tj.scenes.flexible_pendulum(
            n_elements=3, element="planar_cable", young=E, dtype=dtype)

    rigid = (lambda dtype: tj.scenes.rigid_pendulum(dtype=dtype), 2.0, 1e-3,
             lambda m, s: np.asarray(s.q, np.float64)[:, :3])
    tip = lambda m, s: np.asarray(tj.beam_position(m, s, xi=1.0), np.float64)  # noqa: E731
    return {"rigid": rigid, "cable E=2e7": (cable(2e7), 0.2, 1e-4, tip),
            "cable E=2e9": (cable(2e9), 0.05, 2.5e-5, tip)}


def timed(model, solver, t1, dt):
    t = time.perf_counter()
    sol = tj.simulate(model, solver, 0.0, t1, dt, saveat=tj.SaveAt(steps=20), throw=False)
    sol.q.block_until_ready()
    first = time.perf_counter() - t
    t = time.perf_counter()
    sol = tj.simulate(model, solver, 0.0, t1, dt, saveat=tj.SaveAt(steps=20), throw=False)
    sol.q.block_until_ready()
    run = time.perf_counter() - t
    return sol, first - run, run


def main():
    rows = []
    for name, (build, t1, dt, observe) in scenes().items():
        ref_model = build(jnp.float64)
        for ref_tol in (1e-13, 1e-12, 1e-11, 1e-10):  # the tightest that converges
            ref, _, _ = timed(ref_model, tj.TLISMNI(rtol=ref_tol, atol=ref_tol), t1, dt)
            if ref.result == tj.RESULTS.successful:
                break
        y_ref = observe(ref_model, ref)
        print(f"\n{name}: t1 = {t1} s, dt = {dt:g}; reference: float64 at tol {ref_tol:g}")
        print(f"{'dtype':8s} {'tol':>7s} {'ok':>3s} {'error (m)':>10s} {'|C|':>9s} "
              f"{'outer':>6s} {'compile s':>9s} {'run s':>7s}")
        for dtype in (jnp.float64, jnp.float32):
            model = build(dtype)
            for tol in TOLS:
                sol, c_s, r_s = timed(model, tj.TLISMNI(rtol=tol, atol=tol), t1, dt)
                ok = bool(sol.result == tj.RESULTS.successful)
                err = float(np.max(np.abs(observe(model, sol) - y_ref))) if ok else np.nan
                res = float(np.max(tj.constraint_residuals(model, sol)["position"]))
                it = float(np.mean(np.asarray(sol.outer_iterations)))
                dname = jnp.dtype(dtype).name
                why = "" if ok else f"{tj.RESULTS[sol.result][:40]}… at step {int(sol.failed_step)}"
                rows.append(dict(scene=name, dtype=dname, tol=tol, converged=ok, error_m=err,
                                 reference_tol=ref_tol, failure=why,
                                 residual=res, outer=it, compile_s=c_s, run_s=r_s))  # fmt: skip
                print(f"{dname:8s} {tol:7.0e} {'y' if ok else 'n':>3s} {err:10.2e} {res:9.1e} "
                      f"{it:6.2f} {c_s:9.1f} {r_s:7.3f} {why}", flush=True)
    OUT.mkdir(exist_ok=True)
    meta = dict(machine=f"{platform.machine()} {platform.processor()}")
    (OUT / "precision.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    print(f"wrote {OUT / 'precision.json'}")


if __name__ == "__main__":
    main()
