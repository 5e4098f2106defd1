"""The cable pendulum at equal steps: our implicit Newton steps and Exudyn's, timed in turn.

    pip install .[peers]
    python benchmarks/peers/interleaved.py [--rounds 7] [--steps 2e-3 1e-3 5e-4 2.5e-4] [--no-pin]

`run.py` times each code's whole sweep, one code after the other. On a shared machine whose
speed drifts 2–3× within minutes (measured: a third of the CPU time stolen by the host in
one stop), that can put one code in a fast minute and the other in a slow one. Here each
step size h is timed as R rounds of [ours, Exudyn], and each code's best round counts: the
two see the same machine. At the loose levels both codes are second-order implicit
integrators whose error at equal h is nearly equal (run.py: 3.75e-4 against 3.9e-4 m at
h = 2e-3, 4.7e-5 against 4.8e-5 m at 5e-4), so equal h is matched accuracy; the errors are
printed to show it (each code against its own converged reference, as in run.py).

- ours: `TLISMNI(HHT(α = −0.1) or Newmark(), outer=Newton() or ModifiedNewton())`, sparse
  path, default tolerances; compile time apart (the first call); the best of the four counts.
- Exudyn: `ObjectANCFCable2D`, generalized-α ρ∞ = 0.9 and 1, Newton tolerance 1e-10 (as
  run.py).

The process pins itself to one CPU (both codes then run on one core; Exudyn's solver is
single-threaded). On the 2-vCPU machine of stop 21 our run was 1.7–3× faster pinned than
free (XLA:CPU's thread pool costs more than it gives on programs of many tiny kernels),
and Exudyn's 1.2× (62 against 77 µs per step at h = 2e-3); `--no-pin` measures it free.

Writes benchmarks/results/peers_interleaved.{json,png}.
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
    # before JAX starts its threads, which inherit the mask
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

import tlismni_jax as tj  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parent.parent))
import exudyn_models  # noqa: E402
import work_precision as wp  # noqa: E402
from run import err  # noqa: E402

OUT = Path(__file__).parent.parent / "results"


def ours(model, integrator, dt, outer=tj.Newton()):
    solver = tj.TLISMNI(integrator, outer=outer)
    every = int(round(wp.SAVE_DT / dt))
    return lambda: tj.simulate(model, solver, 0.0, 1.0, dt, saveat=tj.SaveAt(steps=every))


def exudyn_reference():
    """Exudyn's converged motion: Richardson extrapolation at h = 5e-6 and 2.5e-6 (run.py)."""
    a, b = (exudyn_models.solve("cable", h, repeat=1)["y"] for h in (5e-6, 2.5e-6))
    return (4 * b - a) / 3


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--steps", type=float, nargs="+", default=[2e-3, 1e-3, 5e-4, 2.5e-4])
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    args = ap.parse_args(argv)
    if not exudyn_models.available():
        sys.exit("Exudyn is not installed: pip install .[peers]")
    t_start = time.perf_counter()
    build, _, observe = wp.SCENES["cable"]
    model = build()
    ts = np.round(np.arange(0, 1.0 + 1e-12, wp.SAVE_DT), 10)
    ref_ours, ref_exudyn = wp.reference("cable", model, ts), exudyn_reference()
    print(f"references in {time.perf_counter() - t_start:.0f} s", flush=True)
    ours_cfg = {"HHT -0.1 Newton": (tj.HHT(alpha=-0.1), tj.Newton()),
                "Newmark Newton": (tj.Newmark(), tj.Newton()),
                "HHT -0.1 mod. Newton": (tj.HHT(alpha=-0.1), tj.ModifiedNewton()),
                "Newmark mod. Newton": (tj.Newmark(), tj.ModifiedNewton())}
    rows = []
    for h in args.steps:
        fns, times, errors, compile_s = {}, {}, {}, {}
        for label, (integ, outer) in ours_cfg.items():
            fns[label] = ours(model, integ, h, outer)
            t = time.perf_counter()
            sol = jax.block_until_ready(fns[label]())
            compile_s[label] = time.perf_counter() - t
            errors[label] = err(observe(model, sol), ref_ours)
        for rho in (0.9, 1.0):
            label = f"Exudyn gen-α ρ∞={rho:g}"
            fns[label] = lambda rho=rho: exudyn_models.solve("cable", h, repeat=1, rho_inf=rho)
            errors[label] = err(fns[label]()["y"], ref_exudyn)
        for _ in range(args.rounds):
            for label, fn in fns.items():
                if label.startswith("Exudyn"):
                    run_s = fn()["run_s"]  # the solve alone (building and assembly apart)
                else:
                    t = time.perf_counter()
                    jax.block_until_ready(fn())
                    run_s = time.perf_counter() - t
                times.setdefault(label, []).append(run_s)
        best = {k: min(v) for k, v in times.items()}
        ours_best = min((k for k in best if not k.startswith("Exudyn")), key=best.get)
        peer_best = min((k for k in best if k.startswith("Exudyn")), key=best.get)
        row = dict(h=h, steps=int(round(1.0 / h)), best_s=best, median_s={
            k: float(np.median(v)) for k, v in times.items()}, error_m=errors,
            compile_s=compile_s, ours=ours_best, peer=peer_best,
            ratio=best[ours_best] / best[peer_best])  # fmt: skip
        rows.append(row)
        print(f"h = {h:g} ({row['steps']} steps)")
        for k in fns:
            print(f"  {k:22s} best {best[k] * 1e3:8.1f} ms  median {row['median_s'][k] * 1e3:8.1f}"
                  f" ms  {best[k] / row['steps'] * 1e6:7.1f} µs/step  error {errors[k]:.2e} m")
        print(f"  ratio ours / Exudyn (best / best): {row['ratio']:.2f}", flush=True)
    pinned = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    meta = dict(machine=platform.machine(), cpus=os.cpu_count(), affinity=pinned,
                jax=jax.__version__,
                exudyn=getattr(exudyn_models.exu, "__version__", None), rounds=args.rounds,
                wall_s=time.perf_counter() - t_start)  # fmt: skip
    OUT.mkdir(exist_ok=True)
    (OUT / "peers_interleaved.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    plot(rows, OUT / "peers_interleaved.png")
    print(f"wrote {OUT / 'peers_interleaved.json'} ({time.perf_counter() - t_start:.0f} s)")


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label in rows[0]["best_s"]:
        ax.loglog([r["error_m"][label] for r in rows], [r["best_s"][label] for r in rows], "o-",
                  label=label)  # fmt: skip
    ax.set_xlabel("max tip error (m), against each code's own reference")
    ax.set_ylabel("run time (s), best round")
    ax.set_title("cable pendulum, equal steps, timed in turn")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
