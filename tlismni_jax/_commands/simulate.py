"""`tlismni simulate`'s work once its arguments are checked: run the scene, save the
trajectory (npz, or chunks through `simulate_to_disk`), print a one-line summary."""

from __future__ import annotations

import inspect
import sys

import diffrax
import numpy as np

import tlismni_jax as tj

from .._disk import MANIFEST, settings_array


def _run_settings(args, scene, solver) -> dict:
    """What the results file records of the run: the scene and its parameters (the scene's
    defaults: the command line sets none), the solver, the time grid, the tolerances and the
    package version (`load_results(...)["settings"]`)."""

    def plain(v):
        return v if v is None or isinstance(v, (bool, int, float, str)) else repr(v)

    params = {k: plain(p.default) for k, p in inspect.signature(scene).parameters.items()
              if p.default is not inspect.Parameter.empty}  # fmt: skip
    return {
        "command": "tlismni simulate", "scene": args.scene, "scene_params": params,
        "solver": repr(solver), "integrator": args.integrator,
        "alpha": args.alpha if args.integrator == "hht" else None,
        "rtol": args.tol, "atol": args.tol, "t0": args.t0, "t1": args.t1, "dt": args.dt,
        "every": args.every, "chunk_steps": args.chunk_steps,
        "package_version": tj.__version__,
    }  # fmt: skip


def make_solver(args, parser):
    """The TLISMNI solver of --integrator, --alpha and --tol (an invalid one exits 2)."""
    try:
        integrator = tj.Newmark() if args.integrator == "newmark" else tj.HHT(alpha=args.alpha)
        return tj.TLISMNI(integrator=integrator, rtol=args.tol, atol=args.tol)
    except ValueError as e:
        parser.error(str(e))


def run(args, parser, solver, out) -> int:
    """Run --scene with `solver` and save it to `out` (checked writable: a file, or with
    --chunk-steps a directory); `parser.error` reports bad input (exit 2). Returns the exit
    code: 1 when the simulation fails."""
    chunked = args.chunk_steps is not None
    if chunked and not args.resume and (out / MANIFEST).exists():
        parser.error(f"{args.out} already holds a run: pass --resume to continue it, or "
                     "choose another --out directory")  # fmt: skip
    scene = tj.scenes.SCENES[args.scene]
    model = scene()
    settings = _run_settings(args, scene, solver)
    try:
        saveat = tj.SaveAt(steps=args.every)
        if chunked:
            sol = tj.simulate_to_disk(model, solver, args.t0, args.t1, args.dt,
                                      directory=out, chunk_steps=args.chunk_steps,
                                      saveat=saveat, resume=True, progress=True,
                                      metadata=settings)  # fmt: skip
        else:
            sol = tj.simulate(model, solver, args.t0, args.t1, args.dt, saveat=saveat,
                              throw=True, progress_meter=diffrax.TqdmProgressMeter())  # fmt: skip
    except tj.SimulationError as e:
        print(f"tlismni simulate: simulation failed at step {e.step} (t = {e.t:.6g} s): "
              f"{e.reason}", file=sys.stderr)  # fmt: skip
        return 1
    except ValueError as e:
        parser.error(str(e))
    E = tj.energies(model, sol)
    R = tj.constraint_residuals(model, sol)
    arrays = {
        "ts": sol.ts,
        "q": sol.q,
        "qd": sol.qd,
        "qdd": sol.qdd,
        "lam": sol.lam,
        "outer_iterations": sol.outer_iterations,
        "inner_iterations": sol.inner_iterations,
        "repartitioned": sol.repartitioned,
        "kinetic": E["kinetic"],
        "potential": E["potential"],
        "strain": E["strain"],
        "total": E["total"],
        "residual_position": R["position"],
        "residual_velocity": R["velocity"],
        "residual_acceleration": R["acceleration"],
    }
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    if not chunked:
        arrays["coordinate_names"] = np.array(model.coordinate_names(), dtype=np.str_)
        arrays["constraint_names"] = np.array(model.constraint_names(), dtype=np.str_)
        arrays["settings"] = settings_array(settings)
        np.savez(out, **arrays)
    dE = float(np.max(np.abs(arrays["total"] - arrays["total"][0])))
    res = max(float(np.max(arrays[f"residual_{k}"])) for k in
              ("position", "velocity", "acceleration"))  # fmt: skip
    print(f"{args.scene}: {int(sol.stats['num_steps'])} steps, {len(arrays['ts'])} saved, "
          f"mean outer/inner iterations {arrays['outer_iterations'].mean():.2f}/"
          f"{arrays['inner_iterations'].mean():.2f}, max |dE| {dE:.3e} J, "
          f"max constraint residual {res:.2e}")  # fmt: skip
    print(f"wrote {out}" + (f" ({len(list(out.glob('chunk_*.npz')))} chunks and "
                            f"{MANIFEST})" if chunked else ""))  # fmt: skip
    return 0
