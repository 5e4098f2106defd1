"""Cross-driver agreement: every solver on every ready-made scene at its default setting and
two more tolerances, against an independent reference.

Drivers (all `tj.simulate`, each solver at its defaults): `tlismni` (`TLISMNI()`, constant
steps: the "tolerance" is the step h), `tlismni_pid` (`TLISMNI()` with
`diffrax.PIDController(rtol, atol)`), `adams_pid` and `adams` (`Adams()`, error-controlled,
and at constant steps at order 4), `tsit5_pid` (`ODE(diffrax.Tsit5())`). Scenes, references,
error metric and pass rule: `tests/agreement_cases.py` (shared with
`tests/test_agreement.py`). In short: a failure code passes; an adaptive success passes
when err ≤ 100·tol; a fixed-step success passes when its error is below the scene's
constant·hᵖ and the steps h, h/2, h/4 show the order p (2 for TLISMNI, 4 for Adams).

Tolerances are JAX arrays, so one compiled program serves all three of an adaptive driver;
each fixed step is its own program (the number of steps is static). Compile time is the
first call's time minus the second's (the same call again: run time only).

    python benchmarks/agreement.py [--out benchmarks/results] [--scenes a,b] [--drivers a,b]

Prints the table (markdown) and writes agreement.json and agreement.png under --out. The exit
status is 1 when any case fails.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import agreement_cases as ac  # noqa: E402


def timed(driver, scene, model, tol):
    t = time.perf_counter()
    r = ac.run(driver, scene, model, tol)
    return r, time.perf_counter() - t


def run_matrix(scene_names, drivers):
    rows = []
    scenes = ac.scenes()
    for name in scene_names:
        scene = scenes[name]
        model = scene.build()
        t = time.perf_counter()
        ref, ref_err = ac.reference(scene, model)
        print(f"# {name}: reference in {time.perf_counter() - t:.1f} s (error ≤ {ref_err:.1e})",
              flush=True)  # fmt: skip
        for driver in drivers:
            tols = ac.tolerances(driver, scene)
            case = []
            for i, tol in enumerate(tols):
                r, first = timed(driver, scene, model, tol)
                compile_s = run_s = None
                if i == 0 or driver in ac.FIXED_DRIVERS:  # a new program: time it again
                    _, run_s = timed(driver, scene, model, tol)
                    compile_s = max(first - run_s, 0.0)
                else:
                    run_s = first
                err = ac.max_error(r.values, ref)
                case.append(dict(driver=driver, scene=name, tol=tol, error=err, steps=r.steps,
                                 success=r.success, result=r.result, compile_s=compile_s,
                                 run_s=run_s, ref_error=ref_err))  # fmt: skip
            if driver in ac.FIXED_DRIVERS:
                const = scene.h2_constant if driver == "tlismni" else scene.h4_constant
                verdicts, orders = ac.fixed_step_verdicts(
                    tols, [c["error"] for c in case], [c["success"] for c in case],
                    ac.ORDER[driver], const, floor=10 * ref_err)
                for c, v, o in zip(case, verdicts, orders + [float("nan")]):
                    c.update(verdict=v, order=o, rule=f"err ≤ {const:g}·h^{ac.ORDER[driver]}")
            else:
                for c in case:
                    c.update(verdict=ac.verdict(c["success"], c["error"], c["tol"]),
                             order=float("nan"), rule=f"err ≤ {ac.ERROR_MULTIPLE:g}·tol")
            for c in case:
                print(_line(c), flush=True)
            rows += case
    return rows


HEADER = ("| driver | scene | tol / h | error | error/tol | steps | result | rule | order | "
          "compile (s) | run (s) | verdict |\n|---|---|---|---|---|---|---|---|---|---|---|---|")


def _line(c):
    ratio = c["error"] / c["tol"] if c["driver"] not in ac.FIXED_DRIVERS else float("nan")
    f = lambda x, fmt: "—" if x is None or not np.isfinite(x) else format(x, fmt)  # noqa: E731
    return (f"| {c['driver']} | {c['scene']} | {c['tol']:.2e} | {f(c['error'], '.2e')} | "
            f"{f(ratio, '.3g')} | {c['steps']} | {c['result']} | {c['rule']} | "
            f"{f(c['order'], '.2f')} | {f(c['compile_s'], '.1f')} | {f(c['run_s'], '.2f')} | "
            f"{c['verdict']} |")  # fmt: skip


def plot(rows, path):
    drivers = sorted({r["driver"] for r in rows}, key=ac.DRIVERS.index)
    fig, axes = plt.subplots(1, len(drivers), figsize=(4 * len(drivers), 3.8), squeeze=False)
    for ax, driver in zip(axes[0], drivers):
        for name in dict.fromkeys(r["scene"] for r in rows):
            rs = [r for r in rows if r["driver"] == driver and r["scene"] == name]
            ok = [r for r in rs if r["success"]]
            line, = ax.loglog([r["tol"] for r in ok], [r["error"] for r in ok], "o-",
                              label=name)  # fmt: skip
            bad = [r for r in rs if not r["success"]]
            if bad:
                ax.loglog([r["tol"] for r in bad], [1e-1] * len(bad), "x", color=line.get_color())
        t = np.array([min(r["tol"] for r in rows if r["driver"] == driver),
                      max(r["tol"] for r in rows if r["driver"] == driver)])  # fmt: skip
        if driver not in ac.FIXED_DRIVERS:
            ax.loglog(t, ac.ERROR_MULTIPLE * t, "k--", lw=1, label="100·tol")
            ax.loglog(t, t, "k:", lw=1, label="tol")
        ax.set_title(driver)
        ax.set_xlabel("step h (s)" if driver in ac.FIXED_DRIVERS else "rtol = atol")
        ax.set_ylabel("max error (m or rad); × = failure code")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--scenes", default=",".join(ac.scenes()))
    ap.add_argument("--drivers", default=",".join(ac.DRIVERS))
    args = ap.parse_args()
    t0 = time.perf_counter()
    print(HEADER)
    rows = run_matrix(args.scenes.split(","), args.drivers.split(","))
    wall = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "agreement.json").write_text(json.dumps(dict(rows=rows, wall_s=wall), indent=1))
    plot(rows, out / "agreement.png")
    failed = [r for r in rows if r["verdict"] != "pass"]
    print(f"\n{len(rows)} cases, {len(failed)} failed, {wall:.0f} s; "
          f"wrote {out / 'agreement.json'} and {out / 'agreement.png'}")
    for r in failed:
        print(f"FAIL: {r['driver']} on {r['scene']} at {r['tol']:.1e}: error {r['error']:.2e}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
