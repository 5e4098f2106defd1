"""The `tlismni` command line.

    tlismni paper --out DIR [--dt 1e-3] [--t1 2.0] [--flex-dt 1e-4] [--flex-t1 1.0]
        Run the paper's examples (section 6) that exist so far — the rigid pendulum (--dt,
        --t1) and the flexible pendulum (--flex-dt, --flex-t1) — write their figures and a
        `results.json`, and print summary tables.
    tlismni simulate SCENE --out FILE.npz [--t0 0] [--t1 1] [--dt 1e-3]
                   [--integrator newmark|hht] [--alpha -0.05] [--tol 1e-8] [--every 1]
        Run one of `tlismni_jax.scenes.SCENES` and save the trajectory as an npz file (numeric
        arrays and string arrays only: it loads with `np.load(..., allow_pickle=False)`).
    tlismni simulate SCENE --out DIR --chunk-steps K [--resume] [the options above]
        The same run written to DIR chunk by chunk (`tlismni_jax.simulate_to_disk`: one npz
        per K steps and manifest.json); a run killed midway continues from its last chunk
        with --resume. Read it back with `tlismni_jax.load_results(DIR)`.
    tlismni fit --fit NAME=GUESS [--fit ...] --out DIR [--scene flexible_pendulum]
                [--fixed NAME=VALUE ...] [--dt 1.25e-4] [--observe tip|q]
                [--data FILE.npz | --truth NAME=VALUE ... [--noise 1e-5] [--seed 0]
                 [--t1 0.5] [--every 20]] [--max-iterations 50]
        Identify scene parameters (`tlismni_jax.fit`) from a measured trajectory (npz with
        arrays ts and y) or from synthetic noisy data; print a table, write `fit.json`,
        `fit_trajectory.png` and `fit_convergence.png`. Exit code 1 when it does not converge.

`python -m tlismni_jax.cli` is the same command.

This module parses and checks the arguments and nothing else: the work of `paper` is
`tlismni_jax.paper` (section 6's examples), that of `simulate` and `fit` is
`tlismni_jax._commands`. Each is imported only when its command runs, so that building the
parser (`tlismni --help`) imports neither JAX, matplotlib nor the experiments.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from .paper import FLEX_DT_MAX

#: The scenes the command line offers: `tlismni_jax.scenes.SCENES`'s names, spelled out so that
#: building the parser (`tlismni --help`) imports no scene (tests/test_cli.py checks the two
#: agree).
SCENE_NAMES = ("flexible_pendulum", "four_bar", "four_bar_3d", "rigid_pendulum")

#: What `tlismni fit --observe` can measure.
FIT_OBSERVE = ("tip", "q")

# ---- helpers shared by the subcommands ---------------------------------------------------------


def _float(s):
    try:
        return float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number (e.g. 1e-3); got {s!r}") from None


def _positive_float(s):
    v = _float(s)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0; got {s!r}")
    return v


def _finite_float(s):
    v = _float(s)
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be a finite number; got {s!r}")
    return v


def _positive_int(s):
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1; got {s!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1; got {s!r}")
    return v


def _error(parser, message):
    """argparse's exit 2 with `message`; a ValueError when called without a parser."""
    if parser is None:
        raise ValueError(message)
    parser.error(message)


def _check_out(parser, out, kind) -> Path:
    """Refuse an --out path that cannot be written, before any simulation: its parent must
    be an existing, writable directory (no directories are created above it), and `kind`
    says what `out` itself must be if it exists ('file' or 'dir')."""
    out = Path(out)
    parent = out.parent
    if not parent.exists():
        _error(parser, f"--out {out}: its parent directory {parent} does not exist; create it "
                       f"first (mkdir -p {parent}) or choose another --out")  # fmt: skip
    if not parent.is_dir():
        _error(parser, f"--out {out}: {parent} is a file, not a directory; choose another "
                       "--out")  # fmt: skip
    if not os.access(parent, os.W_OK | os.X_OK):
        _error(parser, f"--out {out}: the directory {parent} is not writable; choose another "
                       "--out")  # fmt: skip
    if kind == "file" and out.is_dir():
        _error(parser, f"--out {out} is a directory; give a file name (FILE.npz), or add "
                       "--chunk-steps K to write a chunked run into a directory")  # fmt: skip
    if kind == "dir" and out.exists() and not out.is_dir():
        _error(parser, f"--out {out} is an existing file, not a directory; choose a directory "
                       "(it is created if missing)")  # fmt: skip
    return out


def _scalar(s):
    """int, else float, else the string itself."""
    for convert in (int, float):
        try:
            return convert(s)
        except ValueError:
            pass
    return s


def _number(s):
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite; got {s!r}")
    return v


def _assignment(convert):
    """An argparse type for NAME=VALUE; returns (name, convert(value))."""

    def parse(s):
        name, sep, value = (part.strip() for part in s.partition("="))
        if not (sep and name.isidentifier() and value):
            raise argparse.ArgumentTypeError(f"expected NAME=VALUE (e.g. young=2e7); got {s!r}")
        try:
            return name, convert(value)
        except argparse.ArgumentTypeError as e:
            raise argparse.ArgumentTypeError(f"{name}: {e}") from None

    return parse


def _non_negative_float(s):
    v = _float(s)
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0; got {s!r}")
    return v

# ---- the commands: checks here, the work in tlismni_jax.paper and tlismni_jax._commands ------


def cmd_paper(args, parser=None) -> int:
    if args.flex_dt > FLEX_DT_MAX:
        msg = (f"--flex-dt {args.flex_dt:g} is too large: the flexible pendulum's outer "
               f"fixed-point loop converges only while h·ω_max < 2, and ω_max ≈ 1.3e4 rad/s "
               f"for its 6- and 8-element beams (E = 2e7 N/m²); use --flex-dt <= "
               f"{FLEX_DT_MAX:g} (default 1e-4)")  # fmt: skip
        _error(parser, msg)
    out = _check_out(parser, args.out, "dir")
    out.mkdir(exist_ok=True)
    from . import paper
    from .paper.report import print_summary

    cfg = paper.PaperConfig(out=out, dt=args.dt, t1=args.t1, flex_dt=args.flex_dt,
                            flex_t1=args.flex_t1)  # fmt: skip
    results = paper.run(cfg)
    print_summary(results)
    print(f"wrote {out / 'results.json'} ({results['wall_time_s']:.1f} s)")
    return 1 if paper.failed(results) else 0


def cmd_simulate(args, parser) -> int:
    from ._commands import simulate

    if args.t1 <= args.t0:
        parser.error(f"--t1 must be greater than --t0; got t0={args.t0}, t1={args.t1}")
    solver = simulate.make_solver(args, parser)
    chunked = args.chunk_steps is not None
    if args.resume and not chunked:
        parser.error("--resume continues a chunked run: give --chunk-steps too")
    out = Path(args.out)
    if not chunked and out.suffix != ".npz" and out.name and not out.is_dir():
        out = out.with_name(out.name + ".npz")  # what np.savez would do; the real name
    out = _check_out(parser, out, "dir" if chunked else "file")
    return simulate.run(args, parser, solver, out)


def cmd_fit(args, parser) -> int:
    from ._commands import fit
    from .scenes import SCENES

    scene = SCENES[args.scene]
    fixed, guess, truth = fit.check_inputs(args, parser, scene)
    out = _check_out(parser, args.out, "dir")
    return fit.run(args, parser, scene, fixed, guess, truth, out)


# ---- entry point -------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tlismni",
        description="TLISMNI multibody simulator (JAX): reproduce the paper's examples or run a "
        "scene.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser(
        "paper",
        help="run the paper's section-6 examples; write figures and results.json",
        description="Run the paper's section-6 examples that exist so far: the rigid pendulum "
        "(Newmark trapezoidal, HHT α=−0.1 and the explicit Adams method; fig2_cg_vertical.png, "
        "fig3_energy_balance.png) and the flexible pendulum (ANCF beam, 6 and 8 elements with "
        "Newmark, 8 with HHT α=−0.1 and with explicit Adams; fig4_area_ratio.png, "
        "fig5_area_ratio_methods.png, fig6_midpoint_measure.png, "
        "fig7_midpoint_deflection.png, fig_flex_energy_balance.png). Writes the figures and "
        "results.json to DIR and prints summary tables.",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--dt", type=_positive_float, default=1e-3,
                   help="rigid pendulum time step (s), default 1e-3")  # fmt: skip
    p.add_argument("--t1", type=_positive_float, default=2.0,
                   help="rigid pendulum end time (s), default 2.0")  # fmt: skip
    p.add_argument("--flex-dt", type=_positive_float, default=1e-4,
                   help=f"flexible pendulum time step (s), default 1e-4, at most {FLEX_DT_MAX:g} "
                   "(the outer loop needs h·ω_max < 2, ω_max ≈ 1.3e4 rad/s)")  # fmt: skip
    p.add_argument("--flex-t1", type=_positive_float, default=1.0,
                   help="flexible pendulum end time (s), default 1.0")  # fmt: skip

    names = SCENE_NAMES
    p = sub.add_parser(
        "simulate",
        help="run a scene and save the trajectory (.npz)",
        description="Run a scene from tlismni_jax.scenes.SCENES and save ts, q, qd, qdd, lam, "
        "iteration counts, energies and constraint residuals to an npz file (no pickle).",
    )
    p.add_argument("scene", metavar="SCENE", choices=names,
                   help="scene name; one of: " + ", ".join(names))  # fmt: skip
    p.add_argument("--t0", type=_finite_float, default=0.0, help="start time (s), default 0")
    p.add_argument("--t1", type=_finite_float, default=1.0, help="end time (s), default 1")
    p.add_argument("--dt", type=_positive_float, default=1e-3, help="time step (s), default 1e-3")
    p.add_argument("--integrator", choices=["newmark", "hht"], default="newmark",
                   help="newmark (trapezoidal) or hht, default newmark")  # fmt: skip
    p.add_argument("--alpha", type=_finite_float, default=-0.05,
                   help="HHT α in [−1/3, 0] (with --integrator hht), default −0.05")  # fmt: skip
    p.add_argument("--tol", type=_positive_float, default=1e-8,
                   help="outer-loop tolerance (sets rtol and atol), default 1e-8")  # fmt: skip
    p.add_argument("--every", type=_positive_int, default=1,
                   help="save every N-th step, default 1")  # fmt: skip
    p.add_argument("--out", required=True, metavar="FILE.npz|DIR",
                   help="output file; with --chunk-steps, a directory")  # fmt: skip
    p.add_argument("--chunk-steps", type=_positive_int, default=None, metavar="K",
                   help="write the run to the --out directory in chunks of K steps (one npz "
                   "each and manifest.json; K a multiple of --every), so that a killed run "
                   "can be resumed")  # fmt: skip
    p.add_argument("--resume", action="store_true",
                   help="continue the chunked run in the --out directory from its last "
                   "complete chunk (the settings must be the same)")  # fmt: skip

    p = sub.add_parser(
        "fit",
        help="identify scene parameters from a trajectory; write fit.json and figures",
        description="Fit float keywords of a scene (e.g. the flexible pendulum's young and "
        "damping) to a measured trajectory (--data) or to synthetic data made with --truth and "
        "noise, by tlismni_jax.fit (gradients through the simulation, L-BFGS on log θ). Prints "
        "a table, writes DIR/fit.json, DIR/fit_trajectory.png and DIR/fit_convergence.png; "
        "exits 1 when the fit does not converge.",
    )
    p.add_argument("--scene", choices=names, default="flexible_pendulum",
                   help="scene, default flexible_pendulum; one of: " + ", ".join(names))
    p.add_argument("--fixed", action="append", type=_assignment(_scalar), metavar="NAME=VALUE",
                   help="scene keyword held fixed (int, float or string; repeatable); the "
                   "flexible pendulum defaults to element=planar_cable n_elements=3")
    p.add_argument("--fit", action="append", type=_assignment(_number), metavar="NAME=GUESS",
                   help="parameter to identify and its starting guess (> 0; repeatable, at "
                   "least one), e.g. young=3e7")  # fmt: skip
    p.add_argument("--dt", type=_positive_float, default=1.25e-4,
                   help="time step (s), default 1.25e-4 (the planar cable's fixed-point outer "
                   "loop needs dt <= 2.5e-4 with 3 elements, 5e-4 with 2, and 1.25e-4 with "
                   "Kelvin-Voigt damping 3e-4 at E up to 3e7)")  # fmt: skip
    p.add_argument("--t1", type=_positive_float, default=None,
                   help="synthetic data: end time (s), default 0.5")
    p.add_argument("--every", type=_positive_int, default=None,
                   help="synthetic data: a sample every N steps, default 20 (2.5 ms)")
    p.add_argument("--observe", choices=FIT_OBSERVE, default="tip",
                   help="what is measured: tip (the beam's free end, xi = 1; a rigid scene's "
                   "first body's CG) or q (all coordinates); default tip")  # fmt: skip
    p.add_argument("--data", type=Path, metavar="FILE.npz",
                   help="measured data: arrays ts (uniform times, spacing a multiple of --dt) "
                   "and y (len(ts) rows shaped like --observe)")  # fmt: skip
    p.add_argument("--truth", action="append", type=_assignment(_number), metavar="NAME=VALUE",
                   help="synthetic data: the true value of a fitted parameter (repeatable; "
                   "default: the scene's default)")  # fmt: skip
    p.add_argument("--noise", type=_non_negative_float, default=None,
                   help="synthetic data: Gaussian noise σ (m), default 1e-5")
    p.add_argument("--seed", type=int, default=None,
                   help="synthetic data: noise seed, default 0")
    p.add_argument("--max-iterations", type=_positive_int, default=50,
                   help="optimizer iterations at most, default 50")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # the parser of the subcommand, for its error messages (usage line names the subcommand)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    commands = {"paper": cmd_paper, "simulate": cmd_simulate, "fit": cmd_fit}
    code = commands[args.command](args, sub.choices[args.command])
    if code:
        sys.exit(code)
    return code


if __name__ == "__main__":
    main()
