"""Results on disk: long runs written chunk by chunk (`simulate_to_disk`), resumed after a
kill, and read back without pickle (`load_results`).

A run directory holds one npz per chunk of `chunk_steps` steps and `manifest.json`:

    manifest.json     format, version, the run's settings and their hash, the chunks written
                      so far (file, first step, steps, SHA-256), the step index reached, the
                      integrator state to continue from, the result
    chunk_000000.npz  the chunk's saved rows (ts, q, qd, qdd, lam), its per-step counters,
                      its result, and the state at its end (to roll back to)

Every file is written to a temporary name, flushed to disk and moved into place
(`os.replace`), the chunk before the manifest that lists it: a process killed at any point
leaves the last manifest and every chunk it lists intact, and at worst one chunk that no
manifest lists yet, which a resume recomputes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import re
import warnings
import zipfile
import zlib
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._integrator.tlismni import TLISMNI, State, default_solver
from ._misc import is_concrete
from ._results import RESULTS
from ._saveat import SaveAt
from ._simulate import (
    check_init_result,
    check_model_and_solver,
    check_values,
    initial_state,
    integrate,
    keep_saved,
    prepared_state,
    raise_if_failed,
    snapshot,
    time_grid,
)
from ._solution import Solution, per_step_stats
from ._version import __version__

FORMAT = "tlismni_jax.simulate_to_disk"
VERSION = 1
MANIFEST = "manifest.json"
_SAVED = ("ts", "q", "qd", "qdd", "lam")
_PER_STEP = ("outer_iterations", "inner_iterations", "repartitioned")
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a zip with members, an empty zip


def _chunk_name(i: int) -> str:
    return f"chunk_{i:06d}.npz"


def _state_fields():
    """The State fields a run continues from. `factors` (the sparse path's factorization of
    the constant mass matrix) is not stored: it is recomputed, identically, at init; nor is
    `kept` (modified Newton's matrix, an iteration aid that `TLISMNI.prepare` remakes)."""
    return [f.name for f in dataclasses.fields(State) if f.name not in ("factors", "kept")]


# ---- files ------------------------------------------------------------------------------------


def _atomic_write(path: Path, data: bytes):
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _fix_hint(path) -> str:
    return (f"Recompute it: run simulate_to_disk(..., resume=True) on {Path(path).parent} again "
            "(or `tlismni simulate ... --resume`); for a single results file, rerun "
            "`tlismni simulate` to write it anew.")  # fmt: skip


def _read_npz(path: Path, data: bytes | None = None) -> dict:
    """Every array of an npz file, read in full (which checks each member's CRC), without
    pickle. Anything else — not a zip, truncated, corrupted, object arrays — is a ValueError
    naming the file."""
    try:
        data = path.read_bytes() if data is None else data
    except OSError as e:
        raise ValueError(f"cannot read {path}: {e}") from e
    if data[:4] not in _ZIP_MAGIC:
        raise ValueError(f"{path} is not an npz file (no zip signature at its start): "
                         "load_results reads the .npz files and run directories written by "
                         "`tlismni simulate` and tlismni_jax.simulate_to_disk.")  # fmt: skip
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except ValueError as e:
        if "pickle" in str(e):
            raise ValueError(f"{path} holds object (pickled) arrays, which load_results does "
                             "not read: only numeric and string arrays.") from e  # fmt: skip
        raise ValueError(f"{path} is corrupted ({e}). {_fix_hint(path)}") from e
    except (zipfile.BadZipFile, EOFError, OSError, KeyError, zlib.error) as e:
        raise ValueError(f"{path} is truncated or corrupted ({type(e).__name__}: {e}). "
                         f"{_fix_hint(path)}") from e  # fmt: skip


def _encode(a) -> dict:
    """An array as JSON, exactly: floats by their shortest round-trip repr (non-finite
    values as the strings 'nan', 'inf', '-inf')."""
    a = np.asarray(a)
    flat = a.reshape(-1).tolist()
    if a.dtype.kind == "f":
        flat = [x if math.isfinite(x) else repr(x) for x in flat]
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": flat}


def _decode(d: dict) -> np.ndarray:
    dtype = np.dtype(d["dtype"])
    data = [float(x) for x in d["data"]] if dtype.kind == "f" else d["data"]
    return np.array(data, dtype=dtype).reshape(d["shape"])


# ---- the run's identity -----------------------------------------------------------------------


def _fingerprint(tree) -> str:
    """SHA-256 of a pytree: its structure (static fields included, memory addresses removed)
    and every leaf's dtype, shape and bytes."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    h = hashlib.sha256(re.sub(r" at 0x[0-9a-fA-F]+", "", str(treedef)).encode())
    for x in leaves:
        if isinstance(x, (jax.Array, np.ndarray, np.generic)):
            a = np.asarray(x)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(np.ascontiguousarray(a).tobytes())
        else:
            h.update(repr(x).encode())
    return h.hexdigest()


def _settings(model, solver, t0, t1, dt, n_steps, saveat, chunk_steps, q0, qd0) -> dict:
    fp = lambda x: None if x is None else _fingerprint(jnp.asarray(x))  # noqa: E731
    return {
        "t0": t0, "t1": float(t1), "dt": dt, "n_steps": n_steps, "chunk_steps": chunk_steps,
        "saveat": {"t0": saveat.t0, "every": saveat.interval, "t1_only": saveat.ends_only},
        "n_coordinates": model.n_coordinates, "n_constraints": model.n_constraints,
        "dtype": str(model.dtype), "model": _fingerprint(model), "solver": _fingerprint(solver),
        "q0": fp(q0), "qd0": fp(qd0),
    }  # fmt: skip


def _settings_hash(settings: dict) -> str:
    return _sha256(json.dumps(settings, sort_keys=True).encode())


def _read_manifest(directory: Path) -> dict:
    path = directory / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{directory} has no {MANIFEST}: it is not a simulate_to_disk run "
                         "directory, or its run never completed a chunk.") from None  # fmt: skip
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is damaged ({e}). It is written atomically, so this is not "
                         "an interrupted write: restore it, or start the run over with "
                         "resume=False (`tlismni simulate` without --resume, into a new "
                         "directory).") from e  # fmt: skip
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"{path} is not a {FORMAT} manifest.")
    if manifest.get("version") != VERSION:
        raise ValueError(f"{path} has format version {manifest.get('version')!r}; this "
                         f"tlismni_jax reads version {VERSION}. Rerun with resume=False.")
    return manifest


def _write_manifest(directory: Path, manifest: dict):
    text = json.dumps(manifest, indent=1, allow_nan=False, ensure_ascii=False)
    _atomic_write(directory / MANIFEST, (text + "\n").encode("utf-8"))


def _verified_chunks(directory: Path, manifest: dict, *, strict: bool):
    """The listed chunks' arrays, in order, each checked against its SHA-256. `strict`: a
    missing or damaged chunk is a ValueError; else the valid prefix is returned with the
    reason the rest was dropped."""
    out = []
    for entry in manifest["chunks"]:
        path = directory / entry["file"]
        try:
            if not path.exists():
                raise ValueError(f"chunk {path} (listed in {MANIFEST}) is missing. "
                                 f"{_fix_hint(path)}")  # fmt: skip
            data = path.read_bytes()
            if _sha256(data) != entry["sha256"]:
                raise ValueError(f"chunk {path} is corrupted: its SHA-256 does not match "
                                 f"{MANIFEST}. {_fix_hint(path)}")  # fmt: skip
            out.append(_read_npz(path, data))
        except ValueError as e:
            if strict:
                raise
            return out, str(e)
    return out, None


# ---- reading ----------------------------------------------------------------------------------


#: The arrays without which a file is not a results file (`load_results`).
REQUIRED = ("ts", "q")


def _package_version() -> str:
    return __version__


def settings_array(settings: dict) -> np.ndarray:
    """A run's settings as an npz member: a JSON string (npz files hold no dicts without
    pickle). `load_results` turns it back into the dict."""
    return np.asarray(json.dumps(settings, sort_keys=True, allow_nan=False), dtype=np.str_)


def _read_settings(path, a) -> dict:
    try:
        settings = json.loads(str(np.asarray(a)))
    except (json.JSONDecodeError, TypeError) as e:
        raise ValueError(f"{path}: its settings array is not the JSON a results file records "
                         f"({e}). {_fix_hint(path)}") from e  # fmt: skip
    if not isinstance(settings, dict):
        raise ValueError(f"{path}: its settings array is not a JSON object. {_fix_hint(path)}")
    return settings


def load_results(path, *, allow_incomplete: bool = False) -> dict:
    """Read results written by `tlismni simulate` (an `.npz` file) or by
    [`simulate_to_disk`][] (a run directory), without pickle.

    **Arguments:**

    - `path`: the `.npz` file or the run directory.
    - `allow_incomplete`: a run directory whose run has not reached t1 (killed, not yet
      resumed) is a `ValueError` unless this is True; then the chunks written so far are
      returned.

    **Returns:** `{name: np.ndarray}`, and `settings`, a dict of the run's settings where
    the file records them. An npz file: its arrays (it must hold at least `ts` and `q`);
    `tlismni simulate` records the scene and its parameters, the solver, t0, t1, dt, the
    tolerances and the package version. A run directory: `ts`, `q`, `qd`, `qdd`, `lam`
    (saved rows), `outer_iterations`, `inner_iterations`, `repartitioned` (per step),
    `result` (the RESULTS code, 0 = successful), `result_message`, `failed_step`, `t_fail`,
    `complete`, `steps_done`, `n_steps`, `coordinate_names`, `constraint_names`, and
    `settings` (the manifest's, with the `metadata` given to `simulate_to_disk`).

    A file that is not an npz, is truncated or corrupted (zip CRC, or the chunk's SHA-256 in
    the manifest), holds pickled objects, or a chunk the manifest lists but that is missing:
    `ValueError` naming the file and what to do.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path} does not exist.")
    if not path.is_dir():
        arrays = _read_npz(path)
        if missing := [k for k in REQUIRED if k not in arrays]:
            raise ValueError(f"{path} is not a results file: it has no {' or '.join(missing)} "
                             f"array (it holds {', '.join(sorted(arrays)) or 'no arrays'}). "
                             "load_results reads the .npz files of `tlismni simulate` (and any "
                             "npz with at least ts and q) and simulate_to_disk's run "
                             "directories.")  # fmt: skip
        if "settings" in arrays:
            arrays["settings"] = _read_settings(path, arrays["settings"])
        return arrays
    manifest = _read_manifest(path)
    if not manifest["complete"] and not allow_incomplete:
        raise ValueError(f"the run in {path} is incomplete ({manifest['steps_done']} of "
                         f"{manifest['settings']['n_steps']} steps): resume it "
                         "(simulate_to_disk(..., resume=True) or `tlismni simulate ... "
                         "--resume`), or pass allow_incomplete=True to load the chunks written "
                         "so far.")  # fmt: skip
    chunks, _ = _verified_chunks(path, manifest, strict=True)
    return _assemble(manifest, chunks)


def _assemble(manifest, chunks) -> dict:
    def cat(k, like):
        parts = [c[k] for c in chunks]
        return np.concatenate(parts) if parts else like

    n, m = manifest["settings"]["n_coordinates"], manifest["settings"]["n_constraints"]
    dtype = np.dtype(manifest["settings"]["dtype"])
    out = {k: cat(k, np.zeros((0,) if k == "ts" else (0, m if k == "lam" else n), dtype))
           for k in _SAVED}  # fmt: skip
    out.update({k: cat(k, np.zeros(0, bool if k == "repartitioned" else np.int32))
                for k in _PER_STEP})  # fmt: skip
    out.update(
        result=np.asarray(manifest["result"], np.int32),
        result_message=np.asarray(manifest["result_message"]
                                  or (RESULTS[RESULTS.successful] if manifest["complete"]
                                      else ""), np.str_),  # fmt: skip
        failed_step=np.asarray(manifest["failed_step"], np.int64),
        t_fail=np.asarray(np.nan if manifest["t_fail"] is None else manifest["t_fail"], dtype),
        complete=np.asarray(manifest["complete"]),
        steps_done=np.asarray(manifest["steps_done"], np.int64),
        n_steps=np.asarray(manifest["settings"]["n_steps"], np.int64),
        coordinate_names=np.asarray(manifest["coordinate_names"], np.str_),
        constraint_names=np.asarray(manifest["constraint_names"], np.str_),
    )
    out["settings"] = {**manifest["settings"], **manifest.get("metadata", {})}
    return out


# ---- writing ----------------------------------------------------------------------------------


def _result_item(code: int) -> RESULTS:
    return eqx.tree_at(lambda r: r._value, RESULTS.successful, jnp.asarray(code, jnp.int32))


def _state_with(state0: State, values: dict) -> State:
    names = _state_fields()
    new = []
    for k in names:
        old, v = getattr(state0, k), np.asarray(values[k])
        if v.shape != old.shape or v.dtype != old.dtype:
            raise ValueError(f"the stored state's {k} has shape {v.shape} and dtype {v.dtype}; "
                             f"this run's has {old.shape}, {old.dtype}. Rerun with "
                             "resume=False.")  # fmt: skip
        new.append(jnp.asarray(v))
    return eqx.tree_at(lambda s: [getattr(s, k) for k in names], state0, new)


def _mismatch(old: dict, new: dict) -> str:
    keys = sorted(set(old) | set(new))
    diffs = [f"{k}: {old.get(k)!r} in the directory, {new.get(k)!r} now" for k in keys
             if old.get(k) != new.get(k)]  # fmt: skip
    return "; ".join(diffs)


def simulate_to_disk(
    model,
    solver: TLISMNI | None = None,
    t0=0.0,
    t1=1.0,
    dt0=1e-3,
    *,
    directory,
    chunk_steps: int,
    saveat: SaveAt = SaveAt(),
    q0=None,
    qd0=None,
    resume: bool = True,
    progress: bool = True,
    throw: bool = True,
    metadata: dict | None = None,
) -> Solution:
    """[`simulate`][], written to `directory` chunk by chunk so that a long run loses
    nothing when it is killed: run it again and it continues from its last complete chunk.

    **Arguments:** as `simulate` (`model`, `solver`, `t0`, `t1`, `dt0`, `saveat`, `q0`,
    `qd0`, `throw`), and

    - `directory`: where the chunks (`chunk_000000.npz`, ...) and `manifest.json` go
      (created if needed).
    - `chunk_steps`: steps per chunk — one compiled time loop, one file. A multiple of
      `saveat.interval`, so the saved rows are those of an unchunked run.
    - `resume`: `True` (default): if `directory` holds a run, continue it (a complete run is
      read back, not recomputed). Its settings — the model's and solver's values and
      structure, t0, t1, dt0, `saveat`, `chunk_steps`, `q0`, `qd0` — must be this call's, or
      it is a `ValueError` naming what differs. A chunk that is missing or damaged is
      recomputed from the chunk before it. `False`: start over, replacing the directory's
      run.
    - `progress`: a tqdm progress bar, advanced chunk by chunk.
    - `metadata`: a JSON-serializable dict recorded in the manifest beside the package
      version (the scene and its parameters, say: `tlismni simulate` records them), returned
      in `load_results(directory)["settings"]`; not part of the settings a resume compares.

    **Returns:** the whole run's [`Solution`][], read back from the chunks; identical to an
    uninterrupted run with the same `chunk_steps`, however often it was killed and resumed.
    (Against a single `simulate` call, saved times may differ in the last bit: each chunk
    counts its times from its own start.) Read a directory later with
    [`load_results`][].
    """
    check_model_and_solver("simulate_to_disk(model, solver, t0, t1, dt0, directory=, "
                           "chunk_steps=)", model, solver)  # fmt: skip
    solver = default_solver() if solver is None else solver
    if not isinstance(saveat, SaveAt):
        raise ValueError(f"saveat must be a tlismni_jax.SaveAt; got {type(saveat).__name__}.")
    if not (isinstance(chunk_steps, int) and chunk_steps >= 1):
        raise ValueError(f"chunk_steps must be an integer >= 1; got {chunk_steps!r}.")
    if not saveat.ends_only and chunk_steps % saveat.interval:
        raise ValueError(f"chunk_steps ({chunk_steps}) must be a multiple of saveat.interval "
                         f"({saveat.interval}), so that chunks save the rows an unchunked run "
                         "saves.")  # fmt: skip
    if not is_concrete(model, q0, qd0):
        raise ValueError("simulate_to_disk writes files as it goes: call it outside "
                         "jax.jit/vmap/grad (use simulate there).")  # fmt: skip
    metadata = {"package_version": _package_version(), **(metadata or {})}
    try:
        json.dumps(metadata, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"metadata must be a JSON-serializable dict (numbers, strings, "
                         f"lists, dicts; no NaN); {e}.") from None  # fmt: skip
    t0, dt, n_steps, last_dt = time_grid(t0, t1, dt0)
    model = check_values(model, q0, qd0)
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ValueError(f"directory {directory} exists and is not a directory.")
    directory.mkdir(parents=True, exist_ok=True)
    settings = _settings(model, solver, t0, t1, dt, n_steps, saveat, chunk_steps, q0, qd0)
    digest = _settings_hash(settings)

    manifest = None
    if (directory / MANIFEST).exists():
        if resume:
            manifest = _read_manifest(directory)
            if manifest["settings_hash"] != digest:
                raise ValueError(f"{directory} holds a different run ("
                                 f"{_mismatch(manifest['settings'], settings)}). Pass the same "
                                 "settings to continue it, resume=False to replace it, or "
                                 "another directory.")  # fmt: skip
        else:
            for old in directory.glob("chunk_*.npz"):
                old.unlink()
            (directory / MANIFEST).unlink()

    state0, result = initial_state(model, solver, t0, q0, qd0)
    state0 = check_init_result(result, state0)
    n_chunks = math.ceil(n_steps / chunk_steps)
    if manifest is None:
        manifest = {
            "format": FORMAT, "version": VERSION, "settings": settings, "settings_hash": digest,
            "n_chunks": n_chunks, "chunks": [], "steps_done": 0, "complete": False,
            "result": 0, "result_message": "", "failed_step": -1, "t_fail": None,
            "failure_residual": None, "state": None, "coordinate_names": model.coordinate_names(),
            "constraint_names": model.constraint_names(),
        }  # fmt: skip
        chunks, state = [], state0
    else:
        chunks, damage = _verified_chunks(directory, manifest, strict=False)
        if damage is None and manifest["state"] is not None:
            state = _state_with(state0, {k: _decode(v) for k, v in manifest["state"].items()})
        else:  # roll back to the end of the last good chunk (or to the start)
            if damage is not None:
                warnings.warn(f"{damage.split('. ')[0]}; recomputing from chunk {len(chunks)}.",
                              stacklevel=2)  # fmt: skip
            state = state0 if not chunks else _state_with(
                state0, {k: chunks[-1][f"state.{k}"] for k in _state_fields()})  # fmt: skip
            k = len(chunks)
            manifest.update(chunks=manifest["chunks"][:k], complete=False, result=0,
                            result_message="", failed_step=-1, t_fail=None,
                            failure_residual=None,
                            steps_done=min(k * chunk_steps, n_steps))  # fmt: skip

    manifest["metadata"] = metadata  # written with the next chunk's manifest
    from tqdm.auto import tqdm

    every = n_steps if saveat.ends_only else saveat.interval
    # Ready for the chunks (modified Newton's kept matrix): every chunk's program then takes
    # a state of one structure, the one each chunk hands to the next.
    state = prepared_state(model, solver, state)
    with tqdm(total=n_steps, initial=manifest["steps_done"], unit="step", desc="simulate",
              disable=not progress) as bar:  # fmt: skip
        while not manifest["complete"]:
            i = len(manifest["chunks"])
            first = i * chunk_steps
            n = min(chunk_steps, n_steps - first)
            final = first + n == n_steps
            at = SaveAt(t0=False, steps=n if saveat.ends_only else min(every, n))
            piece = integrate(model, solver, state, dt, last_dt if final else dt, n, at)
            if saveat.ends_only and not final:
                piece = keep_saved(piece, 0)
            arrays = {k: np.asarray(getattr(piece, k)) for k in _SAVED + _PER_STEP}
            if i == 0 and saveat.t0:
                for k, x in zip(_SAVED, snapshot(state0)):
                    arrays[k] = np.concatenate([np.asarray(x)[None], arrays[k]])
            failed = bool(piece.result != RESULTS.successful)
            step = int(piece.failed_step) + first if failed else -1
            arrays.update(result=np.asarray(piece.result._value), failed_step=np.asarray(step),
                          t_fail=np.asarray(np.where(failed, piece.t_final, np.nan)),
                          first_step=np.asarray(first))  # fmt: skip
            end = {k: np.asarray(getattr(piece.final_state, k)) for k in _state_fields()}
            arrays.update({f"state.{k}": v for k, v in end.items()})
            data = _npz_bytes(arrays)
            _atomic_write(directory / _chunk_name(i), data)
            manifest["chunks"].append({"file": _chunk_name(i), "first_step": first,
                                       "n_steps": n, "sha256": _sha256(data)})  # fmt: skip
            manifest.update(steps_done=first + n, complete=final or failed,
                            state={k: _encode(v) for k, v in end.items()})  # fmt: skip
            if failed:
                r = getattr(piece, "failure_residual", None)
                manifest.update(result=int(piece.result._value),
                                result_message=RESULTS[piece.result], failed_step=step,
                                t_fail=float(piece.t_final),
                                failure_residual=None if r is None else float(r))  # fmt: skip
            _write_manifest(directory, manifest)
            state = piece.final_state
            bar.update(n)

    if manifest["state"] is not None:
        state = _state_with(state0, {k: _decode(v) for k, v in manifest["state"].items()})
    data = _assemble(manifest, _verified_chunks(directory, manifest, strict=True)[0])
    r = manifest.get("failure_residual")
    residual = jnp.asarray(np.nan if r is None else r, data["ts"].dtype)
    per_step = tuple(jnp.asarray(data[k]) for k in _PER_STEP)
    sol = Solution(
        **{k: jnp.asarray(data[k]) for k in _SAVED},
        result=_result_item(manifest["result"]),
        t_final=state.t,
        stats=per_step_stats(*per_step, jnp.asarray(manifest["failed_step"])),
        final_state=state,
        **dict(zip(_PER_STEP, per_step)),
        failure_residual=residual,
    )
    if throw and manifest["result"] != 0:
        raise_if_failed(sol, manifest["failed_step"], manifest["t_fail"], residual)
    return sol

