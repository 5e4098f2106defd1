"""MkDocs hooks for the documentation site (mkdocs.yml `hooks:`), and the command that
refreshes the site's data.

- The benchmarks page is the file `benchmarks/README.md`, named on the page in
  `pymdownx.snippets`' syntax (`--8<-- "benchmarks/README.md"`). The hook inserts it before
  MkDocs checks the page's links, and turns its links that leave the site
  (`../CHANGELOG.md`, relative to `benchmarks/`) into plain text: MkDocs would report them as
  broken, and the site does not include the change log.
- The included README gets the benchmark figures at the end of the sections named in
  `README_FIGURES` (a section that is missing fails the build, so a renamed heading is
  noticed).
- Figures are drawn at build time from the benchmark results committed in `docs/data/`, by
  the benchmark scripts' own plotting functions (`FIGURES`), and added to the site as
  `figures/NAME.png`. A page asks for one with a line `<!-- figure: NAME -->`, which becomes
  the image and a line saying where its data came from. No simulation runs in the build.
- `<!-- paper-results: EXAMPLE -->` becomes the table of that example of
  `docs/data/paper/results.json` (`rigid_pendulum`, `flexible_pendulum`): the numbers behind
  the paper's figures (`docs/data/paper/*.png`, as `tlismni paper` wrote them).

Refreshing the data (after running the benchmarks; see docs/benchmarks.md):

    python scripts/docs_hooks.py refresh stability scaling peers   # benchmarks/results/*.json
    python scripts/docs_hooks.py refresh --paper paper_results     # `tlismni paper --out ...`

copies the named results into `docs/data/`, each with a `docs` record of its source file, the
date it was written and the last commit before then.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import importlib.util
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "docs" / "data"

_OUTSIDE_LINK = re.compile(r"\[([^\]]+)\]\((\.\./[^)\s]+)\)")
_SNIPPET = re.compile(r'^--8<-- "(benchmarks/README\.md)"$', re.M)
_FIGURE = re.compile(r"^<!-- figure: ([a-z0-9_]+) -->$", re.M)
_PAPER = re.compile(r"^<!-- paper-results: ([a-z_]+) -->$", re.M)

#: name: (data file in docs/data, script, its plotting function, alt text). Each function
#: takes (results dict, output path) and reads nothing but the results.
FIGURES = {
    "stability_map": ("stability.json", "benchmarks/stability.py", "plot_map",
                      "Largest convergent step against Young's modulus, per outer loop"),
    "stability_iterations": ("stability.json", "benchmarks/stability.py", "plot",
                             "Outer iterations per step over the (E, dt) grid"),
    "peers": ("peers.json", "benchmarks/peers/run.py", "plot",
              "Error against run time: ours, MuJoCo and Exudyn"),
    "scaling": ("scaling.json", "benchmarks/scaling.py", "plot",
                "Time per step, memory and compile time against the number of elements"),
}  # fmt: skip

#: Section heading of benchmarks/README.md: the figures placed at the end of that section.
README_FIGURES = {
    "## Scaling with the mesh": ["scaling"],
    "## Peers: MuJoCo and Exudyn": ["peers"],
    "## Stiff systems: stability map": ["stability_iterations"],
}

#: The paper's figures as `tlismni paper` writes them: file name: caption.
PAPER_FIGURES = {
    "fig2_cg_vertical.png": "Fig. 2 — vertical position of the rigid bar's centre of gravity",
    "fig3_energy_balance.png": "Fig. 3 — energy balance of the rigid bar",
    "fig4_area_ratio.png": "Fig. 4 — area ratio of the cross-section at the joint",
    "fig5_area_ratio_methods.png": "Fig. 5 — the area ratio, TLISMNI against explicit Adams",
    "fig6_midpoint_measure.png": "Fig. 6 — how the mid-point deflection is measured",
    "fig7_midpoint_deflection.png": "Fig. 7 — mid-point transverse deflection",
    "fig_flex_energy_balance.png": "Energy balance of the flexible bar",
}

_rendered: dict[str, bytes] = {}  # keyed by data hash: `mkdocs serve` redraws only on change


def _load_script(script):
    """A benchmark script as a module, with this checkout first on sys.path (so that it plots
    with this checkout's package, whatever is installed)."""
    if str(ROOT) not in sys.path[:1]:
        sys.path.insert(0, str(ROOT))
    name = "_docs_" + script.replace("/", "_").removesuffix(".py")
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / script)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def render(name):
    """The PNG bytes of figure `name`, drawn from its data file."""
    data, script, function, _ = FIGURES[name]
    if not (DATA / data).exists():
        raise FileNotFoundError(f"docs/data/{data} is missing: run {script}, then `python "
                                f"scripts/docs_hooks.py refresh {Path(data).stem}`")
    text = (DATA / data).read_bytes()
    key = f"{name}:{hashlib.sha256(text).hexdigest()}"
    if key not in _rendered:
        plot = getattr(_load_script(script), function)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"{name}.png"
            plot(json.loads(text), path)
            _rendered[key] = path.read_bytes()
    return _rendered[key]


def _made(record):
    """'`command`, date, commit `sha`' of a `docs` record, the parts it has."""
    return ", ".join(x for x in (f"`{record['command']}`" if record.get("command") else "",
                                 record.get("written", ""),
                                 f"commit `{record['commit']}`" if record.get("commit") else "")
                     if x)  # fmt: skip


def _provenance(data, script, function):
    made = _made(json.loads((DATA / data).read_text(encoding="utf-8")).get("docs", {}))
    return (f"*Drawn when the site is built from [`{data}`](data/{data}) by `{function}` in "
            f"`{script}`" + (f"; data from {made}" if made else "") + ".*")


def _figure(match):
    name = match.group(1)
    data, script, function, alt = FIGURES[name]
    return f"![{alt}](figures/{name}.png)\n\n{_provenance(data, script, function)}"


def _fmt(x, spec):
    return "–" if x is None else format(x, spec)


def paper_table(example):
    """A Markdown table of one example of the paper's results.json and where it came from."""
    results = json.loads((DATA / "paper" / "results.json").read_text(encoding="utf-8"))
    sec = results["examples"][example]
    out = []
    if example == "rigid_pendulum":
        out += [f"t = {sec['t0']:g}–{sec['t1']:g} s, h = {sec['dt']:g} s, exact period "
                f"{sec['period_exact_s']:.6f} s:", "",
                "| method | period error | max CG-height error | max abs(E − E0) | "
                "max residual pos / vel / acc | outer / inner iterations per step | "
                "steps (rejected) / force evaluations |",
                "|---|---|---|---|---|---|---|"]  # fmt: skip
        for m in sec["methods"].values():
            if "error" in m:
                out.append(f"| {m.get('label', '')} | failed: {m['error']} ||||||")
                continue
            res = m.get("constraint_residual_max", {})
            out.append(
                f"| {m['label']} | {_fmt(m.get('period_rel_error'), '.1e')} | "
                f"{_fmt(m.get('cg_z_max_deviation_from_reference_m'), '.1e')} m | "
                f"{_fmt(m.get('energy_error_max_J'), '.1e')} J | "
                + " / ".join(_fmt(res.get(k), ".1e") for k in ("position", "velocity",
                                                              "acceleration"))
                + f" | {_fmt(m.get('outer_iterations_mean'), '.2f')} / "
                f"{_fmt(m.get('inner_iterations_mean'), '.2f')} | "
                f"{_fmt(m.get('n_steps'), 'd')} ({_fmt(m.get('steps_rejected'), 'd')}) / "
                f"{_fmt(m.get('force_evaluations'), 'd')} |")  # fmt: skip
    else:
        p = sec.get("parameters", {})
        out += [f"E = {p.get('young', 0):g} N/m², ν = {p.get('poisson', 0):g}, "
                f"t = {sec['t0']:g}–{sec['t1']:g} s, h = {sec['dt']:g} s:", "",
                "| run | h·ω_max | max abs(E − E0) | outer iterations mean / max | "
                "max mid-point deflection | area ratio at the joint min / max | "
                "steps (rejected) / force evaluations |",
                "|---|---|---|---|---|---|---|"]  # fmt: skip
        for key, m in sec["runs"].items():
            if "error" in m:
                out.append(f"| {key} | failed: {m['error']} ||||||")
                continue
            deflection = m.get("midpoint_deflection_max_abs_m")
            out.append(
                f"| {m.get('label', key)} | {_fmt(m.get('h_omega_max'), '.2f')} | "
                f"{_fmt(m.get('energy_error_max_J'), '.1e')} J | "
                f"{_fmt(m.get('outer_iterations_mean'), '.1f')} / "
                f"{_fmt(m.get('outer_iterations_max'), 'd')} | "
                f"{_fmt(None if deflection is None else 1e3 * deflection, '.2f')} mm | "
                f"{_fmt(m.get('area_ratio_min'), '.5f')} / "
                f"{_fmt(m.get('area_ratio_max'), '.5f')} | "
                f"{_fmt(m.get('n_steps'), 'd')} ({_fmt(m.get('steps_rejected'), 'd')}) / "
                f"{_fmt(m.get('force_evaluations'), 'd')} |")  # fmt: skip
    made = _made(results.get("docs", {}))
    out += ["", "*Table written when the site is built from "
            "[`paper/results.json`](data/paper/results.json)"
            + (f"; data from {made}" if made else "") + ".*"]  # fmt: skip
    return "\n".join(out)


def _with_figures(readme):
    """benchmarks/README.md with `README_FIGURES` placed at the end of their sections."""
    lines = readme.split("\n")
    for heading, names in README_FIGURES.items():
        if heading not in lines:
            raise ValueError(f"docs hook: benchmarks/README.md has no section {heading!r}")
        start = lines.index(heading)
        end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")),
                   len(lines))  # fmt: skip
        block = [x for name in names for x in ("", f"<!-- figure: {name} -->")] + [""]
        lines[end:end] = block
    return "\n".join(lines)


def on_page_markdown(markdown, page, config, files):
    def include(match):
        text = (ROOT / match.group(1)).read_text(encoding="utf-8")
        return _with_figures(_OUTSIDE_LINK.sub(r"\1", text))

    markdown = _SNIPPET.sub(include, markdown)
    markdown = _FIGURE.sub(_figure, markdown)
    return _PAPER.sub(lambda m: paper_table(m.group(1)), markdown)


def on_files(files, config):
    from mkdocs.structure.files import File

    for name in FIGURES:
        files.append(File.generated(config, f"figures/{name}.png", content=render(name)))
    return files


# ---- refreshing docs/data ---------------------------------------------------------------


def _record(source, command, commit=None):
    """Where a results file came from: its path, the date it was written and the last commit
    before then (the code it ran, up to uncommitted changes)."""
    mtime = source.stat().st_mtime
    if not commit:
        commit = subprocess.run(["git", "rev-list", "-1", f"--before={int(mtime)}", "HEAD"],
                                cwd=ROOT, capture_output=True, text=True).stdout.strip()[:7]
    written = _dt.datetime.fromtimestamp(mtime).date().isoformat()
    record = dict(source=str(source.relative_to(ROOT)) if source.is_relative_to(ROOT)
                  else source.name, written=written, commit=commit)  # fmt: skip
    if command:
        record["command"] = command
    return record


def refresh(names, paper=None, command=None, commit=None):
    """Copy benchmarks/results/NAME.json (and a `tlismni paper` output folder) into docs/data,
    each with its `docs` record."""
    DATA.mkdir(parents=True, exist_ok=True)
    for name in names:
        source = ROOT / "benchmarks" / "results" / f"{name}.json"
        results = json.loads(source.read_text(encoding="utf-8"))
        meta = results.get("meta", {})
        results["docs"] = _record(source, command or meta.get("command"), commit)
        (DATA / f"{name}.json").write_text(json.dumps(results, indent=1) + "\n",
                                           encoding="utf-8")  # fmt: skip
        print(f"docs/data/{name}.json <- {source}")
    if paper is not None:
        paper = Path(paper).resolve()
        (DATA / "paper").mkdir(exist_ok=True)
        results = json.loads((paper / "results.json").read_text(encoding="utf-8"))
        results["docs"] = _record(paper / "results.json",
                                  command or f"tlismni paper --out {paper.name}",
                                  commit)  # fmt: skip
        (DATA / "paper" / "results.json").write_text(json.dumps(results, indent=1) + "\n",
                                                     encoding="utf-8")  # fmt: skip
        for fig in PAPER_FIGURES:
            _shrink_png(paper / fig, DATA / "paper" / fig)
        print(f"docs/data/paper/ <- {paper}")


def _shrink_png(source, target):
    """The figure as a 256-colour palette PNG at most 1000 px wide (line plots lose nothing
    visible; about a third of the size), or copied as it is without Pillow."""
    try:
        from PIL import Image
    except ImportError:
        shutil.copyfile(source, target)
        return
    with Image.open(source) as im:
        im = im.convert("RGB")
        if im.width > 1000:  # wider than the page's text column
            im = im.resize((1000, round(im.height * 1000 / im.width)), Image.Resampling.LANCZOS)
        im.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(target, optimize=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description="Refresh the documentation's data (docs/data/).")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("refresh", help="copy benchmark results into docs/data/")
    r.add_argument("names", nargs="*", help="benchmarks/results/NAME.json to copy")
    r.add_argument("--paper", metavar="DIR", help="a `tlismni paper --out DIR` folder")
    r.add_argument("--command", help="the command that wrote the results, if they lack it")
    r.add_argument("--commit", help="the commit the run started at (default: the last commit "
                   "before the results were written)")
    args = ap.parse_args(argv)
    refresh(args.names, args.paper, args.command, args.commit)


if __name__ == "__main__":
    main()
