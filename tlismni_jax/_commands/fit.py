"""`tlismni fit`'s work: the fitted and fixed parameters checked against the scene, measured
data read or synthetic data made, `tlismni_jax.fit` run, fit.json and the figures written and
a table printed."""

from __future__ import annotations

import inspect
import math
import sys
import time
import zipfile

import numpy as np

import tlismni_jax as tj

from .._records import fmt, jsonable, machine, write_json

#: Scene keywords `tlismni fit` holds fixed unless --fixed says otherwise.
FIT_DEFAULT_FIXED = {"flexible_pendulum": {"element": "planar_cable", "n_elements": 3}}


def _pairs(parser, items, option):
    out = {}
    for name, value in items or ():
        if name in out:
            parser.error(f"{option} {name}= is given twice; give each parameter once")
        out[name] = value
    return out


def observer(model, kind):
    """(observe(model, sol) -> (S, k) array, column labels, description) for --observe."""
    if kind == "q":
        return (lambda m, sol: sol.q), model.coordinate_names(), "coordinates q"
    if model.meshes:
        axes = ["x", "y", "z"][: model.meshes[0].element.dim]
        return (lambda m, sol: tj.beam_position(m, sol, xi=1.0)), axes, "tip position (xi = 1)"
    bodies = model.bodies
    dim = bodies.frame.dim
    idx = np.asarray(bodies.index.array)[0, :dim]  # a body's first coordinates: its CG position
    return ((lambda m, sol: sol.q[:, idx]), ["x", "y", "z"][:dim],
            f"CG position of body {bodies.names[0]!r}")  # fmt: skip


def check_inputs(args, parser, scene):
    """Validate the names and values; returns (fixed, guess, truth or None)."""
    keywords = inspect.signature(scene).parameters
    fixed = {**FIT_DEFAULT_FIXED.get(args.scene, {}), **_pairs(parser, args.fixed, "--fixed")}
    guess = _pairs(parser, args.fit, "--fit")
    truth = _pairs(parser, args.truth, "--truth")
    known = ", ".join(keywords)
    if not guess:
        parser.error("give at least one parameter to identify: --fit NAME=GUESS (e.g. --fit "
                     f"young=3e7); {args.scene} takes {known}")  # fmt: skip
    if args.data is not None and (truth or args.noise is not None or args.seed is not None):
        parser.error("--data gives measured data; --truth, --noise and --seed make synthetic "
                     "data: use one or the other")  # fmt: skip
    if args.data is not None and (args.t1 is not None or args.every is not None):
        parser.error("with --data the samples' times ts set the run: drop --t1 and --every")
    for option, names in (("--fixed", fixed), ("--fit", guess), ("--truth", truth)):
        if unknown := [n for n in names if n not in keywords]:
            parser.error(f"{option}: {args.scene} has no parameter {', '.join(unknown)}; it "
                         f"takes {known}")  # fmt: skip
    for name, v in guess.items():
        default = keywords[name].default
        if name == "dtype" or isinstance(default, (bool, int, str)):
            parser.error(f"--fit {name}: only float keywords can be fitted ({args.scene}'s "
                         f"{name} defaults to {default!r}); hold it with --fixed {name}=VALUE")
        if name in fixed:
            parser.error(f"--fit {name} is also held fixed (--fixed {name}=...): drop one")
        if v <= 0:
            parser.error(f"--fit {name}={v:g}: guesses must be > 0 (the fit works on "
                         "log(parameter))")  # fmt: skip
    if extra := sorted(set(truth) - set(guess)):
        parser.error(f"--truth {', '.join(extra)}: not fitted; give a truth only for --fit "
                     "parameters (hold the others with --fixed NAME=VALUE)")  # fmt: skip
    if args.data is not None:
        return fixed, guess, None
    for name in guess:
        if name not in truth:
            default = keywords[name].default
            if not isinstance(default, (int, float)) or isinstance(default, bool):
                parser.error(f"synthetic data needs --truth {name}=VALUE ({args.scene}'s "
                             f"default is {default!r}), or give measured data with --data")
            truth[name] = float(default)
    return fixed, guess, truth


def load_data(parser, path):
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("not an .npz archive")
            if missing := sorted({"ts", "y"} - set(z.files)):
                parser.error(f"--data {path}: missing array(s) {', '.join(missing)} (it has "
                             f"{', '.join(z.files) or 'none'}); it needs ts (times, s) and y "
                             "(the measurements, one row per time)")  # fmt: skip
            return np.asarray(z["ts"], dtype=float), np.asarray(z["y"], dtype=float)
    except AttributeError:  # np.load gave a plain array (.npy) without a context manager
        parser.error(f"--data {path}: not an .npz archive with arrays ts and y")
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        parser.error(f"--data {path}: cannot read it as an .npz archive with arrays ts and y "
                     f"({e})")  # fmt: skip


def run(args, parser, scene, fixed, guess, truth, out) -> int:
    """Identify `guess`'s parameters of `scene` (`check_inputs`' checked values) and write the
    results to `out` (checked writable); `parser.error` reports bad input (exit 2). Returns
    the exit code: 1 when the fit does not converge or the synthetic data cannot be made."""
    # measured data read before anything is built or simulated: a bad file fails at once
    data = None if truth is not None else load_data(parser, args.data)
    try:
        model0 = scene(**fixed, **(truth or guess))
    except (TypeError, ValueError) as e:
        parser.error(f"cannot build {args.scene} with {fixed | (truth or guess)}: {e}")
    observe, columns, what = observer(model0, args.observe)
    solver = tj.TLISMNI()
    setup = {"scene": args.scene, "fixed": fixed, "observe": args.observe,
             "observation": what, "dt": args.dt, "max_iterations": args.max_iterations}  # fmt: skip

    if truth is None:
        ts, y = data
        setup.update(data=str(args.data), t0=float(ts[0]), t1=float(ts[-1]))
        clean, data_time = None, 0.0
    else:
        every = 20 if args.every is None else args.every
        t1 = 0.5 if args.t1 is None else args.t1
        n = math.floor(t1 / (every * args.dt) + 1e-9)
        if n < 1:
            parser.error(f"--t1 {t1:g} is shorter than one sample interval --every {every} × "
                         f"--dt {args.dt:g}; raise --t1 or lower --every")  # fmt: skip
        if abs(n * every * args.dt - t1) > 1e-9 * t1:
            print(f"tlismni fit: t1 = {n * every * args.dt:g} s (a whole number of samples "
                  f"every {every * args.dt:g} s)")  # fmt: skip
        ts = np.arange(n + 1) * (every * args.dt)
        noise = 1e-5 if args.noise is None else args.noise
        seed = 0 if args.seed is None else args.seed
        start = time.perf_counter()
        try:
            sol = tj.simulate(model0, solver, 0.0, ts[-1], args.dt, saveat=tj.SaveAt(steps=every))
        except tj.SimulationError as e:
            print(f"tlismni fit: the synthetic data's simulation (truth {truth}) failed at step "
                  f"{e.step} (t = {e.t:.6g} s): {e.reason}", file=sys.stderr)  # fmt: skip
            return 1
        clean = np.asarray(observe(model0, sol))
        data_time = time.perf_counter() - start
        y = clean + noise * np.random.default_rng(seed).standard_normal(clean.shape)
        setup.update(t0=0.0, t1=float(ts[-1]), every=every, noise_m=noise, seed=seed)

    try:
        res = tj.fit(scene, guess, (ts, y), observe, dt=args.dt, fixed=fixed, solver=solver,
                     max_iterations=args.max_iterations)  # fmt: skip
    except ValueError as e:
        parser.error(str(e))

    rel = None if truth is None else {n: abs(res.params[n] - truth[n]) / abs(truth[n])
                                      for n in guess}  # fmt: skip
    results = jsonable({
        "setup": setup, "params": res.params, "initial": res.initial, "truth": truth,
        "relative_error": rel, "loss": res.loss, "losses": res.losses, "history": res.history,
        "iterations": res.iterations, "converged": res.converged, "message": res.message,
        "compile_time_s": res.compile_time, "run_time_s": res.run_time,
        "data_time_s": data_time, "n_samples": len(ts), "machine": machine(),
    })  # fmt: skip
    out.mkdir(exist_ok=True)
    write_json(out / "fit.json", results)
    figures(out, ts, y, clean, res, truth, columns, what)

    print(f"{'parameter':<16} {'truth':>12} {'start':>12} {'fitted':>12} {'rel. error':>10}")
    for n in guess:
        t = None if truth is None else truth[n]
        print(f"{n:<16} {fmt(t, '12.5e'):>12} {res.initial[n]:12.5e} {res.params[n]:12.5e} "
              f"{fmt(None if rel is None else rel[n], '10.2e'):>10}")  # fmt: skip
    print(f"{res.message}; loss {res.losses[0]:.3e} -> {res.loss:.3e} (Σ(pred − y)²/Σy², "
          f"{len(ts)} samples of the {what}); compile {res.compile_time:.1f} s, "
          f"run {res.run_time:.1f} s")  # fmt: skip
    if stuck := [n for n in guess if np.all(res.history[n] == res.initial[n])]:
        print(f"note: {', '.join(stuck)} never moved from the start: the data may not depend "
              "on it (e.g. a rigid pendulum's motion does not depend on its density)")
    print(f"wrote {out / 'fit.json'}, fit_trajectory.png, fit_convergence.png")
    if not res.converged:
        print(f"tlismni fit: not converged: {res.message} (raise --max-iterations)",
              file=sys.stderr)  # fmt: skip
        return 1
    return 0


def figures(out, ts, y, clean, res, truth, columns, what):
    """fit_trajectory.png (data, initial and fitted prediction) and fit_convergence.png."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    y2 = y.reshape(len(ts), -1)
    span = np.ptp(y2, axis=0)
    shown = sorted(np.argsort(-span)[: min(3, y2.shape[1])])  # the columns that move most
    fig, axes = plt.subplots(len(shown) + 1, 1, figsize=(8, 2.2 * len(shown) + 2.4),
                             sharex=True)  # fmt: skip
    pred, init = (np.asarray(p).reshape(len(ts), -1) for p in
                  (res.prediction, res.initial_prediction))  # fmt: skip
    for ax, j in zip(axes, shown, strict=False):
        ax.plot(ts, y2[:, j], "k.", ms=3, label="data")
        ax.plot(ts, init[:, j], "C1--", lw=1.2, label="initial guess")
        ax.plot(ts, pred[:, j], "C0-", lw=1.2, label="fitted")
        ax.set_ylabel(f"{columns[j]} (m)" if len(columns) <= 3 else columns[j])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=3)
    axes[0].set_title(f"{what}: data vs initial and fitted prediction", fontsize=10)
    for j in shown:
        axes[-1].plot(ts, pred[:, j] - y2[:, j], lw=1.0, label=columns[j])
    axes[-1].set_ylabel("fitted − data (m)" if len(columns) <= 3 else "fitted − data")
    axes[-1].set_xlabel("time t (s)")
    axes[-1].ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    axes[-1].legend(fontsize=8, ncol=3)
    axes[-1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fit_trajectory.png", dpi=120)
    plt.close(fig)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    its = np.arange(len(res.losses))
    a1.semilogy(its, np.maximum(res.losses, 1e-300), "ko-", ms=3)
    a1.set_ylabel("loss Σ(pred − y)²/Σy²")
    a1.grid(alpha=0.3)
    ref = truth or res.params
    for n, h in res.history.items():
        a2.semilogy(np.arange(len(h)), np.maximum(np.abs(h - ref[n]) / abs(ref[n]), 1e-17),
                    "o-", ms=3, label=n)  # fmt: skip
    a2.set_ylabel("|θ − θ_true| / θ_true" if truth else "|θ − θ_fitted| / θ_fitted")
    a2.set_xlabel("iteration")
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3)
    a1.set_title(f"fit convergence ({res.message})", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "fit_convergence.png", dpi=120)
    plt.close(fig)
