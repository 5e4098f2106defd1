"""Compiled programs kept across processes: `program`, an `eqx.filter_jit` whose executable a
new process loads from disk without tracing or lowering anything.

JAX's persistent compilation cache saves the XLA compile, but a new process still traces
and lowers a program before it can look the program up, and for a simulation's time loop
that is most of a warm first result. Here the lookup key is computed from the inputs alone:

- the program (module and name), its `jax.jit` options, and the environment that shapes
  what it compiles to (the package's source and the current values of its module-level
  constants, the versions of Python, JAX, jaxlib, equinox, lineax and NumPy, every
  `jax.config` value, `XLA_FLAGS`, the devices, the CPU);
- every input's structure, with its static values: pytree node types, static fields
  (NumPy data hashed by value), and the dtype, shape and weak type of each array.

A key can stand for a program only where everything the program depends on is in it, so
the cache is used only when every function and class among the static inputs is this
package's own or a library's, whose code the key covers (the source hash and the versions):
a function from anywhere else (a user's force, a lambda) could change without its name
changing, and its inputs take the plain `eqx.filter_jit` path, as do traced inputs and
runs with several devices (where the inputs' placement decides where a program runs).

Executables are stored in `tlismni_programs/` inside JAX's compilation cache directory,
so the package's cache settings (`TLISMNI_JAX_CACHE`, `JAX_COMPILATION_CACHE_DIR`) govern
both; without a cache directory they are kept in memory only. A file that fails to load is
deleted and the program compiled again. Programs with host callbacks are never written
(their executables refer to functions of the process that compiled them).
"""

from __future__ import annotations

import ast
import dataclasses
import enum
import functools
import hashlib
import io
import os
import pickle
import platform
import re
import sys
import types
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
from jax._src import config

from ._misc import IdentityMemo

#: Bumped when the file format or the key's composition changes.
_FORMAT = 2
#: Bytes kept in the directory; the least recently used files beyond this are removed.
MAX_BYTES = 512 * 2**20
#: Top-level modules whose functions and classes may appear in a key (by name).
_TRUSTED = frozenset({"tlismni_jax", "jax", "jaxlib", "equinox", "lineax", "optimistix",
                      "numpy", "builtins", "math", "operator"})  # fmt: skip
_SCALARS = (type(None), bool, int, float, complex, str, bytes)
_DISTRIBUTIONS = ("jax", "jaxlib", "equinox", "lineax", "numpy")


class _Untrusted(Exception):
    """An input the key cannot stand for (see the module docstring)."""


def _array_text(a, by_value: bool) -> str:
    if isinstance(a, jax.core.Tracer):
        raise _Untrusted("traced")
    if by_value or isinstance(a, np.generic):
        v = np.ascontiguousarray(np.asarray(a))
        return f"v{v.dtype.str}{v.shape}{hashlib.sha256(v.tobytes()).hexdigest()}"
    return f"a{np.dtype(a.dtype).str}{tuple(a.shape)}{bool(getattr(a, 'weak_type', False))}"


def _trusted_name(obj) -> str:
    module = getattr(obj, "__module__", None) or ""
    if module.split(".")[0] not in _TRUSTED:
        raise _Untrusted(f"{module}.{getattr(obj, '__qualname__', obj)}")
    return f"{module}.{getattr(obj, '__qualname__', getattr(obj, '__name__', ''))}"


def _describe(x, out: list, by_value: bool, path: frozenset):
    """Append to `out` a text for `x` that determines the program `x` is traced into:
    arrays by aval (by value where `by_value`: static fields, closures), everything else by
    type and value. Raises `_Untrusted` for what it cannot vouch for."""
    t = type(x)
    if t in _SCALARS:
        out.append(f"{t.__name__}:{x!r}")
        return
    # Modules first, by their type: `isinstance` on a Module reads its attributes through
    # equinox's `__getattribute__`, a microsecond or two per check.
    module = issubclass(t, eqx.Module)
    if module:
        mine = _MODULES.get(x, by_value)
        if mine is not None:
            out.extend(mine)
            return
    elif isinstance(x, (jax.Array, np.ndarray, np.generic)):
        out.append(_array_text(x, by_value))
        return
    if id(x) in path or len(path) > 64:
        raise _Untrusted("a cycle")
    path = path | {id(x)}
    if module:  # immutable: described once (`_MODULES`)
        mine = []
        _describe_fields(x, mine, by_value, path)
        out.extend(_MODULES.put(x, mine, by_value))
        return
    if t in (tuple, list, frozenset, set):
        items = sorted(x, key=repr) if t in (frozenset, set) else x
        out.append(f"{t.__name__}[{len(x)}")
        for y in items:
            _describe(y, out, by_value, path)
        out.append("]")
    elif t is dict:
        out.append(f"dict[{len(x)}")
        for k in sorted(x, key=repr):
            _describe(k, out, True, path)
            _describe(x[k], out, by_value, path)
        out.append("]")
    elif isinstance(x, type):
        out.append("class:" + _trusted_name(x))
    elif isinstance(x, enum.Enum):
        out.append(f"enum:{_trusted_name(t)}.{x.name}")
    elif isinstance(x, types.FunctionType):
        out.append("function:" + _trusted_name(x))
        _describe((x.__defaults__, x.__kwdefaults__), out, True, path)
        for cell in x.__closure__ or ():
            try:
                _describe(cell.cell_contents, out, True, path)
            except ValueError:  # an empty cell
                out.append("empty")
    elif isinstance(x, types.MethodType):
        out.append("method")
        _describe(x.__func__, out, by_value, path)
        _describe(x.__self__, out, by_value, path)
    elif isinstance(x, functools.partial):
        out.append("partial")
        _describe((x.func, x.args, x.keywords), out, True, path)
    elif isinstance(x, (types.BuiltinFunctionType, np.ufunc)):
        out.append("builtin:" + _trusted_name(x))
    elif dataclasses.is_dataclass(x):
        _describe_fields(x, out, by_value, path)
    elif hasattr(x, "__wrapped__"):  # jax.jit, functools.wraps
        out.append("wrapped:" + _trusted_name(t))
        _describe(x.__wrapped__, out, by_value, path)
    elif t.__module__.split(".")[0] == "tlismni_jax" and hasattr(x, "__program_key__"):
        out.append("object:" + _trusted_name(t))  # e.g. `Index`
        _describe(x.__program_key__(), out, True, path)
    else:
        raise _Untrusted(f"an object of {t.__module__}.{t.__qualname__}")


def _describe_fields(x, out, by_value, path):
    out.append("dataclass:" + _trusted_name(type(x)))
    for f in dataclasses.fields(x):
        out.append(f.name)
        static = by_value or f.metadata.get("static", False)
        _describe(getattr(x, f.name, _Missing), out, static, path)


#: Descriptions of the equinox Modules seen lately, by identity: a model is described once,
#: not at every call.
_MODULES = IdentityMemo(256)


class _Missing:
    """Stands for a dataclass field not set on an instance."""


_CONSTANT = re.compile(r"^(_?[A-Z][A-Z0-9_]*)(?:: [^=]+)? = (.+)$", re.MULTILINE)


def _read_source():
    """The package source's hash, and its module-level constants with their values in the
    source (`_constants`): {(module, name): value} for those written as a literal."""
    h = hashlib.sha256()
    constants = {}
    root = Path(__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        text = path.read_bytes()
        h.update(str(path.relative_to(root)).encode())
        h.update(text)
        parts = path.relative_to(root).with_suffix("").parts
        module = ".".join(("tlismni_jax", *parts[: -1 if parts[-1] == "__init__" else None]))
        for name, value in _CONSTANT.findall(text.decode("utf-8", "replace")):
            text = value.split("  #")[0].strip()  # (a comment after the value)
            if (module, text) in constants:  # another constant's name
                constants[module, name] = constants[module, text]
                continue
            try:
                constants[module, name] = ast.literal_eval(text)
            except (ValueError, SyntaxError):  # not a literal: its code is in the hash
                pass
    return h.hexdigest(), constants


#: The package's source, read when the package's modules are imported (their code is what
#: this process runs, even if the files change later).
_SOURCE, _SOURCE_CONSTANTS = _read_source()
_BY_NAME = {}
for (_, _name), _value in _SOURCE_CONSTANTS.items():  # names with one value everywhere
    _BY_NAME[_name] = _value if _BY_NAME.get(_name, _value) == _value else _Missing


_WATCHED: list = []  # (module, name, source value) for the loaded modules (`_constants`)
_WATCHED_FOR = [0]  # len(sys.modules) when _WATCHED was made


def _constants() -> str:
    """The package's module-level constants whose values differ from the source's (a
    threshold set at run time, e.g. by a test's monkeypatch, changes what a trace compiles
    without changing the source)."""
    if _WATCHED_FOR[0] != len(sys.modules):  # modules loaded since: watch theirs too
        _WATCHED.clear()
        for module, loaded in list(sys.modules.items()):
            if module.split(".")[0] != "tlismni_jax" or loaded is None:
                continue
            for name, value in vars(loaded).items():
                # its own constant, or one imported from another module under that name
                source = _SOURCE_CONSTANTS.get((module, name), _BY_NAME.get(name, _Missing))
                if name.isupper() and type(value) in _SCALARS and source is not _Missing:
                    _WATCHED.append((loaded, name, source))
        _WATCHED_FOR[0] = len(sys.modules)
    out = [f"{m.__name__}.{name}={getattr(m, name)!r}" for m, name, source in _WATCHED
           if getattr(m, name, source) != source]  # fmt: skip
    return "\n".join(sorted(out))


def _environment() -> str:
    """What shapes a compiled program besides its inputs (see the module docstring)."""
    # The versions of the libraries imported so far (`__version__`: `importlib.metadata`
    # takes a tenth of a second to import); one not imported has no code in any program.
    return _environment_of(tuple(getattr(sys.modules.get(name), "__version__", None)
                                 for name in _DISTRIBUTIONS))  # fmt: skip


@functools.cache
def _environment_of(versions) -> str:
    h = hashlib.sha256(f"format {_FORMAT}\n{sys.version}\n".encode())
    for name, version in zip(_DISTRIBUTIONS, versions):
        h.update(f"{name} {version}\n".encode())
    h.update(_SOURCE.encode())
    h.update(os.environ.get("XLA_FLAGS", "").encode())
    h.update(platform.machine().encode())
    try:
        with open("/proc/cpuinfo") as f:  # the instruction set the executable may use
            h.update(next((line for line in f if line.startswith("flags")), "").encode())
    except OSError:
        pass
    return h.hexdigest()


_CONFIG: list = [None, ""]  # (the values last seen, their text)


def _config() -> str:
    values = tuple(jax.config.values.items())
    if values != _CONFIG[0]:
        _CONFIG[:] = [values, repr(sorted((k, repr(v)) for k, v in values))]
    return _CONFIG[1]


def _key(name: str, options: str, args) -> str:
    config = _config()
    d = jax.devices()[0]
    backend = f"{d.platform} {d.device_kind} {d.client.platform_version}"
    out = [name, options, config, backend, _environment(), _constants()]
    _describe(args, out, False, frozenset())
    return hashlib.sha256("\x00".join(out).encode()).hexdigest()


def _directory() -> Path | None:
    base = jax.config.jax_compilation_cache_dir
    return Path(base) / "tlismni_programs" if base else None


def _flat_out_structure(out):
    """The output split as `filter_jit` returns it: (array leaves' treedef, the rest)."""
    dynamic, static = eqx.partition(out, eqx.is_array)
    return jax.tree.structure(dynamic), static


class _Entry:
    """An executable and its output's structure: (array leaves' treedef, the rest)."""

    def __init__(self, compiled, out_def, out_static):
        self.compiled = compiled  # a `jax.stages.Compiled` of the flat program
        self.out_def, self.out_static = out_def, out_static
        self._merge = None  # (the whole output's treedef, its leaves, where the arrays go)

    def __call__(self, leaves):
        out = self.compiled(*leaves)
        if self._merge is None:
            whole = eqx.combine(jax.tree.unflatten(self.out_def, out), self.out_static)
            all_leaves, treedef = jax.tree.flatten(whole)
            where = {id(x): i for i, x in enumerate(out)}
            slots = [(k, where[id(x)]) for k, x in enumerate(all_leaves) if id(x) in where]
            for k, _ in slots:  # (not kept alive by the template)
                all_leaves[k] = None
            self._merge = treedef, all_leaves, slots
            return whole
        # The static leaves put back by one unflatten of the whole output: `eqx.combine`
        # walks both halves, a tenth of a millisecond for a `Solution`.
        treedef, all_leaves, slots = self._merge
        merged = list(all_leaves)
        for k, i in slots:
            merged[k] = out[i]
        return jax.tree.unflatten(treedef, merged)


class _Memory(dict):
    """A program's executables in this process, emptied by `jax.clear_caches()` as JAX's own
    are (which returns their memory maps: see tests/conftest.py)."""

    def __init__(self):
        super().__init__()
        try:
            from jax._src import util

            util.register_cache(self, "tlismni_jax._programs")
        except (ImportError, AttributeError):  # a JAX without the registry: never emptied
            pass

    def __hash__(self):  # a key of JAX's registry (a WeakKeyDictionary): by identity
        return id(self)

    def __eq__(self, other):
        return self is other

    def cache_clear(self):
        self.clear()

    def cache_info(self):
        return f"{len(self)} executables"

    def cache_keys(self):
        return list(self)


class _CacheHits:
    """Counts the loads from JAX's persistent compilation cache (`jax.monitoring`)."""

    count = 0

    @classmethod
    def listen(cls, event, **_):
        if event == "/jax/compilation_cache/cache_hits":
            cls.count += 1


jax.monitoring.register_event_listener(_CacheHits.listen)


class Program:
    """`eqx.filter_jit(fn, **jit_options)`, whose executables are also kept by key (memory,
    then disk) for concrete inputs the key can stand for (the module docstring)."""

    def __init__(self, fn, **jit_options):
        functools.update_wrapper(self, fn)  # (sets `__wrapped__`, which `_compile` traces)
        self._jitted = eqx.filter_jit(fn, **jit_options)
        # Under a transformation the program is inlined into the caller's, whose compiler
        # options apply (JAX refuses options on a nested jit).
        self._traced = eqx.filter_jit(fn)
        self._jit_options = jit_options
        self._name = f"{fn.__module__}.{fn.__qualname__}"
        self._memory = _Memory()

    def __call__(self, *args, **kwargs):
        flat_args = _leaves(args) + jax.tree.leaves(kwargs)
        if any(isinstance(x, jax.core.Tracer) for x in flat_args):
            return self._traced(*args, **kwargs)
        # One device: an executable is bound to the devices it was compiled for, and with
        # several the inputs' placement decides where `jax.jit` runs.
        if kwargs or jax.device_count() != 1:
            return self._jitted(*args, **kwargs)
        try:
            key = _key(self._name, repr(sorted(self._jit_options.items())), args)
        except _Untrusted:
            return self._jitted(*args)
        # (the array leaves in the order of `eqx.partition`'s dynamic half)
        leaves = [x for x in flat_args if eqx.is_array(x)]
        entry = self._memory.get(key) or _load(key, len(leaves))
        if entry is None:
            dynamic, static = eqx.partition(args, eqx.is_array)
            entry = self._compile(key, leaves, jax.tree.structure(dynamic), static)
        self._memory[key] = entry
        return entry(leaves)

    def _compile(self, key, leaves, in_def, static) -> _Entry:
        structure = {}

        def flat(*xs):
            out = self.__wrapped__(*eqx.combine(jax.tree.unflatten(in_def, xs), static))
            structure["out"] = _flat_out_structure(out)
            return jax.tree.leaves(eqx.filter(out, eqx.is_array))

        # Named by the key, so that JAX's persistent cache holds this program under its
        # own entry: an executable that JAX loaded from there cannot be serialized again
        # (XLA:CPU then drops its kernels), so one is kept in memory only (`_store`).
        flat.__name__ = flat.__qualname__ = f"{self.__wrapped__.__name__}_{key[:16]}"
        hits = _CacheHits.count
        # Without Python tracebacks in the instructions' locations: they are a third of a
        # stored executable, and a new process parses all of it to load the program.
        with config.traceback_in_locations_limit(0), \
                config.include_full_tracebacks_in_locations(False):
            lowered = jax.jit(flat, **self._jit_options).lower(*leaves)
        compiled = lowered.compile()
        out_def, out_static = structure["out"]
        entry = _Entry(compiled, out_def, out_static)
        if _CacheHits.count == hits:
            _store(key, compiled, out_def, out_static)
        return entry


#: The leaves of the equinox Modules seen lately, by identity (`_leaves`).
_MODULE_LEAVES = IdentityMemo(256)


def _leaves(args) -> list:
    """`jax.tree.leaves(args)`, each Module's remembered: a model or a solver passed again
    is not flattened again (tens of microseconds each, at every call)."""
    out = []
    for x in args:
        if issubclass(type(x), eqx.Module):  # (`_describe`)
            leaves = _MODULE_LEAVES.get(x)
            if leaves is None:
                leaves = _MODULE_LEAVES.put(x, jax.tree.leaves(x))
            out.extend(leaves)
        else:
            out.extend(jax.tree.leaves(x))
    return out


def program(fn=None, **jit_options):
    """Decorator: `Program(fn, **jit_options)`."""
    if fn is None:
        return lambda f: Program(f, **jit_options)
    return Program(fn, **jit_options)


# ---- the directory ----------------------------------------------------------------------------


def _store(key, compiled, out_def, out_static):
    directory = _directory()
    if directory is None:
        return
    # Host callbacks (`jax.debug.callback`, `pure_callback`) point into this process.
    unloaded = getattr(compiled._executable, "_unloaded_executable", None)
    if unloaded is None or getattr(unloaded, "host_callbacks", None):
        return
    from jax.experimental import serialize_executable

    try:
        payload, _, _ = serialize_executable.serialize(compiled)
        # The output's structure, as an instance with placeholder leaves: treedefs of
        # equinox Modules do not pickle, the Modules themselves do.
        skeleton = jax.tree.unflatten(out_def, [0] * out_def.num_leaves)
        lapack = "lapack_" in compiled.as_text()
        data = pickle.dumps((_FORMAT, payload, skeleton, out_static, lapack))
    except Exception:  # noqa: BLE001 - not serializable: memory only
        return
    try:
        directory.mkdir(parents=True, exist_ok=True)
        path = directory / f"{key}.bin"
        tmp = directory / f".{key}.{os.getpid()}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, path)
        _prune(directory)
    except OSError:  # a read-only or full disk: memory only
        return


def _load(key, n_in) -> _Entry | None:
    directory = _directory()
    path = None if directory is None else directory / f"{key}.bin"
    if path is None or not path.exists():
        return None
    from jax._src.lax import linalg
    from jax.experimental import serialize_executable

    try:
        fmt, payload, skeleton, out_static, lapack = pickle.load(io.BytesIO(path.read_bytes()))
        if fmt != _FORMAT:
            raise ValueError("format")
        if lapack:
            # LAPACK calls resolve only once JAX has loaded LAPACK's kernels (from SciPy,
            # a few tenths of a second), which it does when it lowers one; this process
            # may have lowered none.
            linalg.initialize_lapack()
        out_def = jax.tree.structure(skeleton)
        in_tree = jax.tree.structure(((0,) * n_in, {}))
        flat_out = jax.tree.structure([0] * out_def.num_leaves)
        compiled = serialize_executable.deserialize_and_load(payload, in_tree, flat_out)
        os.utime(path)  # recently used (`_prune`)
        return _Entry(compiled, out_def, out_static)
    except Exception:  # noqa: BLE001 - a damaged or stale file: compile again
        path.unlink(missing_ok=True)
        return None


def _prune(directory: Path):
    files = []
    for path in directory.glob("*.bin"):
        try:
            st = path.stat()
        except OSError:  # removed by another process meanwhile
            continue
        files.append((st.st_mtime, st.st_size, path))
    total = sum(size for _, size, _ in files)
    for _, size, path in sorted(files):
        if total <= MAX_BYTES:
            break
        path.unlink(missing_ok=True)
        total -= size
