"""The package's import graph: layers that only point down (issue 28's rule).

model → system → integrator → model construction (the builder, which projects with the
integrator's init) → driver → analysis, fit, sweep → applications, with the numerical
kernels and shared constants below them all. No import cycles, no imports of package modules
inside functions (except in the applications, where deferring them keeps `tlismni --help`
fast and nothing imports the application back), and no private names imported across
modules. The graph is read from the source with `ast`, so the test imports nothing.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "tlismni_jax"

#: Bottom to top; a module may import its own layer and those below it.
LAYERS = [
    ("foundation", ["_misc", "_programs", "_results", "_thresholds", "_version"]),
    ("numerical kernels", ["_linalg"]),
    ("model", ["_model"]),
    ("system", ["_system"]),
    ("integrator", ["_integrator"]),
    ("model construction", ["_model.builder"]),
    ("driver", ["_solution", "_saveat", "_simulate", "_adaptive", "_baselines", "_driver",
                "_disk"]),
    ("analysis, fit, sweep, scenes", ["_analysis", "_fit", "_sweep", "_sweep_workers",
                                      "scenes"]),
    ("applications and the package namespace", ["_records", "paper", "_commands", "cli", ""]),
]  # fmt: skip

APPLICATIONS = {"_records", "paper", "_commands", "cli", ""}


def _modules():
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _layer(module: str) -> int:
    """The layer of the longest entry of LAYERS that is `module` or a package above it."""
    best = None
    for i, (_, members) in enumerate(LAYERS):
        for entry in members:
            if entry == "" or module == entry or module.startswith(entry + "."):
                if best is None or len(entry) > len(best[1]):
                    best = (i, entry)
    if best is None:
        raise AssertionError(f"module {module!r} has no layer: add it to LAYERS")
    return best[0]


def _imports():
    """(importer, imported module, imported name or None, at module level?) for every
    import of a package module."""
    edges = []
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text())
        is_package = path.name == "__init__.py"
        top_level = {id(node) for node in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level == 0:
                    if not (node.module or "").startswith("tlismni_jax"):
                        continue
                    base = node.module.removeprefix("tlismni_jax").lstrip(".")
                else:
                    here = module.split(".") if module else []
                    keep = len(here) - (node.level - 1) - (0 if is_package else 1)
                    base = ".".join(here[:keep] + ([node.module] if node.module else []))
                for alias in node.names:
                    full = f"{base}.{alias.name}".lstrip(".")
                    target, name = (full, None) if full in MODULES else (base, alias.name)
                    edges.append((module, target, name, id(node) in top_level))
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.startswith("tlismni_jax"):
                        target = alias.name.removeprefix("tlismni_jax").lstrip(".")
                        edges.append((module, target, None, id(node) in top_level))
    return edges


EDGES = _imports()


def test_every_module_has_a_layer():
    for module in MODULES:
        _layer(module)


def test_layers_point_down():
    upward = [f"{a} (layer {LAYERS[_layer(a)][0]}) imports {b} (layer {LAYERS[_layer(b)][0]})"
              for a, b, _, _ in EDGES if _layer(b) > _layer(a)]  # fmt: skip
    assert not upward, "\n".join(upward)


def test_no_import_cycles():
    graph = {m: set() for m in MODULES}
    for a, b, _, top in EDGES:
        if top and a != b:
            graph[a].add(b)
    # A package's __init__ importing its submodules is not a cycle with them: Python runs it
    # first. Submodules importing their package's __init__ would be.
    for m in MODULES:
        graph[m] = {b for b in graph[m] if not (b.startswith(m + ".") or m == "")}
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == "open":
                cycles.append(" → ".join(stack[stack.index(n):] + [n]))
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, "\n".join(cycles)


def test_no_function_local_imports_below_the_applications():
    local = [f"{a} imports {b} inside a function" for a, b, _, top in EDGES
             if not top and a.split(".")[0] not in APPLICATIONS]  # fmt: skip
    assert not local, "\n".join(local)


def test_no_private_names_across_modules():
    private = [f"{a} imports {name} from {b}" for a, b, name, _ in EDGES
               if name and name.startswith("_") and not name.startswith("__") and a != b]
    assert not private, "\n".join(private)


@pytest.mark.parametrize("module", ["_model", "_system", "_linalg", "_integrator"])
def test_the_lower_layers_do_not_import_the_drivers(module):
    """The numerical core (model to integrator) runs without the driver layer: a user
    writing a time loop of their own needs only `TLISMNI.init` and `TLISMNI.step`."""
    driver = _layer("_simulate")
    bad = [f"{a} imports {b}" for a, b, _, _ in EDGES
           if a.split(".")[0] == module and _layer(b) >= driver]  # fmt: skip
    assert not bad, "\n".join(bad)


def test_the_package_namespace_loads_lazily():
    """`import tlismni_jax` imports no JAX (the `tlismni` command line starts in a fraction
    of a second); the first public name used loads its module, with float64 on."""
    import subprocess
    import sys

    code = ("import sys, tlismni_jax as tj; assert 'jax' not in sys.modules, 'jax imported'; "
            "tj.SaveAt; import jax; assert jax.config.read('jax_enable_x64')")  # fmt: skip
    env = {k: v for k, v in __import__("os").environ.items() if k != "JAX_ENABLE_X64"}
    subprocess.run([sys.executable, "-c", code], check=True, env=env)


def test_every_public_name_resolves():
    import tlismni_jax as tj

    for name in tj.__all__:
        assert getattr(tj, name) is not None, name
    with pytest.raises(AttributeError, match="tj.Adams"):
        tj.simulate_adams  # noqa: B018 -- a removed name says what replaces it


@pytest.mark.parametrize("setting", ["default", "off", "own"])
def test_the_persistent_compilation_cache(setting, tmp_path):
    """On by default in the user's cache directory, for programs of any compile time (JAX's
    default keeps only those over 1 s); `TLISMNI_JAX_CACHE=0` turns it off; a
    `JAX_COMPILATION_CACHE_DIR` of the user's own is kept, with JAX's defaults."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", "TLISMNI_JAX_CACHE",
                        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")}  # fmt: skip
    env["XDG_CACHE_HOME"] = str(tmp_path)
    expected = (str(tmp_path / "tlismni_jax" / "xla"), "0.0")
    if setting == "off":
        env["TLISMNI_JAX_CACHE"], expected = "0", ("None", "1.0")
    elif setting == "own":
        env["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path / "mine")
        expected = (env["JAX_COMPILATION_CACHE_DIR"], "1.0")
    code = ("import tlismni_jax, jax; print(jax.config.jax_compilation_cache_dir); "
            "print(jax.config.jax_persistent_cache_min_compile_time_secs)")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True,
                         capture_output=True, text=True).stdout.split()  # fmt: skip
    assert tuple(out) == expected


@pytest.mark.parametrize("setting", ["default", "off", "loops off", "started", "own"])
def test_the_xla_flags(setting):
    """XLA:CPU's elemental fusion emitter and the small-loop settings are chosen (in
    `XLA_FLAGS`) when the package is imported before JAX's backend starts, with a jaxlib
    known to take them; each not with its variable 0 (`TLISMNI_JAX_FAST_COMPILE`,
    `TLISMNI_JAX_SMALL_LOOPS`), neither once the backend runs (XLA would not read them),
    and a user's own setting is kept."""
    import os
    import subprocess
    import sys
    from importlib.metadata import version

    import tlismni_jax

    ours = ("XLA_FLAGS", "TLISMNI_JAX_FAST_COMPILE", "TLISMNI_JAX_SMALL_LOOPS")
    env = {k: v for k, v in os.environ.items() if k not in ours}
    known = version("jaxlib").startswith(tlismni_jax._FAST_COMPILE_JAXLIB)
    fast = tlismni_jax._FAST_COMPILE_FLAG
    loops = ("--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold="
             f"{tlismni_jax.SMALL_LOOP_BYTES}")  # fmt: skip
    dots = tlismni_jax._NO_LIBRARY_DOTS_FLAG
    expected = [fast, loops, dots]
    code = "import tlismni_jax, os; print(os.environ.get('XLA_FLAGS', ''))"
    if setting == "off":
        env["TLISMNI_JAX_FAST_COMPILE"], expected = "0", [loops, dots]
    elif setting == "loops off":
        env["TLISMNI_JAX_SMALL_LOOPS"], expected = "0", [fast]
    elif setting == "started":
        code, expected = "import jax; jax.numpy.zeros(1); " + code, []
    elif setting == "own":
        env["XLA_FLAGS"] = "--xla_cpu_use_fusion_emitters=true"
        expected = ["--xla_cpu_use_fusion_emitters=true", loops, dots]
    if not known:
        expected = [f for f in expected if f not in (fast, loops, dots)]
    out = subprocess.run([sys.executable, "-c", code], env=env, check=True,
                         capture_output=True, text=True).stdout.strip()  # fmt: skip
    assert out == " ".join(expected)
