"""Long runs that lose nothing: `tlismni simulate --chunk-steps` killed midway (SIGKILL) and
resumed ends with arrays identical to an uninterrupted run; `tj.load_results` reads the run
and refuses damaged files with a clear error.

Two subprocesses on the rigid pendulum (h = 1 ms to 0.3 s, chunks of 5 steps: 60 chunk
files) share a persistent compilation cache in tmp_path: the CLI run that is killed once two
chunk files exist (it compiles the time loop), then one process that resumes it with
`--resume`, makes the uninterrupted run into another directory, and tries to continue a run
with other settings (the errors are reported back as JSON). Each process costs a JAX import
and the scene's first build; compiling runs once.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import tlismni_jax as tj  # noqa: E402
from tlismni_jax import cli  # noqa: E402

DT, T1, K = 1e-3, 0.3, 5
N_CHUNKS = round(T1 / DT) // K
ARGS = ["simulate", "rigid_pendulum", "--dt", str(DT), "--t1", str(T1), "--chunk-steps", str(K)]

_SECOND = """\
import json, sys
import tlismni_jax as tj
from tlismni_jax import cli
args, killed, ref = json.loads(sys.argv[1])
cli.main([*args, "--out", killed, "--resume"])
cli.main([*args, "--out", ref])
model, solver = tj.scenes.rigid_pendulum(), tj.TLISMNI(rtol=1e-8, atol=1e-8)  # the CLI's
errors = {}
for name, kw in {"dt": dict(dt0=2e-3), "solver": dict(solver=tj.TLISMNI(rtol=1e-6, atol=1e-6)),
                 "every": dict(saveat=tj.SaveAt(steps=2)), "chunks": dict(chunk_steps=4)}.items():
    kw = {"solver": solver, "dt0": 1e-3, "chunk_steps": 5, **kw}
    try:
        tj.simulate_to_disk(model, kw.pop("solver"), 0.0, 0.3, directory=ref, **kw)
    except ValueError as e:
        errors[name] = str(e)
# a run that fails (g = 1e7: ω h ≈ 6, beyond the loops' reach): written up to the failure
try:
    tj.simulate_to_disk(tj.scenes.rigid_pendulum(g=1e7), solver, 0.0, 0.3, 1e-3,
                        directory=ref + "_failed", chunk_steps=5, progress=False)
except tj.SimulationError as e:
    errors["failed"] = [str(e), e.step]
print(json.dumps(errors))
"""


def _cli(out, *extra):
    return [sys.executable, "-m", "tlismni_jax.cli", *ARGS, "--out", str(out), *extra]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("long_runs")
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(root / "jax_cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}  # fmt: skip
    ref, killed, partial = root / "uninterrupted", root / "killed", root / "partial"

    proc = subprocess.Popen(_cli(killed), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 300
    while len(list(killed.glob("chunk_*.npz"))) < 2 and proc.poll() is None:
        assert time.monotonic() < deadline, "no chunk files appeared"
        time.sleep(0.001)
    proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate()
    assert proc.returncode == -signal.SIGKILL, f"the run ended before it was killed: {err}"
    shutil.copytree(killed, partial)  # as the kill left it

    second = subprocess.run([sys.executable, "-c", _SECOND, json.dumps(
        [ARGS, str(killed), str(ref)])], env=env, capture_output=True,
        text=True, timeout=600)  # fmt: skip
    assert second.returncode == 0, second.stderr[-3000:]
    errors = json.loads(second.stdout.strip().splitlines()[-1])
    return {"ref": ref, "killed": killed, "partial": partial, "second": second,
            "errors": errors}  # fmt: skip


def test_killed_and_resumed_equals_uninterrupted(runs):
    partial = json.loads((runs["partial"] / "manifest.json").read_text())
    # killed midway: at least one chunk listed, the run not finished
    assert not partial["complete"] and 1 <= len(partial["chunks"]) < N_CHUNKS
    a, b = tj.load_results(runs["ref"]), tj.load_results(runs["killed"])
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)  # identical, not close
    assert bool(a["complete"]) and int(a["result"]) == 0 and int(a["steps_done"]) == 300
    assert a["q"].shape == (301, 7) and a["ts"][-1] == pytest.approx(T1, abs=1e-15)
    assert len(list(runs["killed"].glob("chunk_*.npz"))) == N_CHUNKS
    assert not list(runs["killed"].glob(".*.tmp"))
    # the progress bars (tqdm on stderr) of the resumed and the uninterrupted run
    assert runs["second"].stderr.count("300/300") >= 2
    out = runs["second"].stdout
    assert out.count(f"({N_CHUNKS} chunks and manifest.json)") == 2


def test_resumed_run_is_physical(runs):
    # The resumed process computed the energies and constraint residuals of the whole run
    # (cmd_simulate's summary line). Trapezoidal rule on the released bar: the energy error is
    # an O(h²) oscillation, measured 1.1e-5 J = 4.5e-6 of m g L/2 = 2.45 J at h = 1 ms; the
    # constraints hold to the inner tolerance 1e-12.
    line = runs["second"].stdout.splitlines()[0]
    dE = float(re.search(r"max \|dE\| (\S+) J", line).group(1))
    residual = float(re.search(r"max constraint residual (\S+)", line).group(1))
    assert 0 < dE < 1e-4 * 2.45 and residual < 1e-11


def test_incomplete_run_is_refused_unless_asked(runs):
    with pytest.raises(ValueError, match="incomplete.*resume it"):
        tj.load_results(runs["partial"])
    part = tj.load_results(runs["partial"], allow_incomplete=True)
    full = tj.load_results(runs["ref"])
    n = int(part["steps_done"])
    assert 0 < n < 300 and not bool(part["complete"])
    np.testing.assert_array_equal(part["q"], full["q"][: n + 1])  # t0 row + n steps


def test_cli_refuses_to_overwrite_without_resume(runs):
    with pytest.raises(SystemExit) as info, contextlib.redirect_stderr(io.StringIO()) as err:
        cli.main([*ARGS, "--out", str(runs["ref"])])
    assert info.value.code == 2 and "--resume" in err.getvalue()


def test_settings_mismatch_names_the_difference(runs):
    # simulate_to_disk on the finished directory with one setting changed (in the second
    # subprocess, where the model is built already): a ValueError naming what differs.
    e = runs["errors"]
    assert sorted(e) == ["chunks", "dt", "every", "failed", "solver"]
    assert "different run (dt: 0.001 in the directory, 0.002 now; n_steps: 300" in e["dt"]
    assert "solver:" in e["solver"] and "resume=False" in e["solver"]
    assert "chunk_steps: 5 in the directory, 4 now" in e["chunks"]
    assert "multiple of saveat.interval" in e["every"]


def test_failed_run_is_recorded(runs):
    message, step = runs["errors"]["failed"]
    assert step == 0 and "(step 0, from t = 0 s)" in message
    r = tj.load_results(str(runs["ref"]) + "_failed")
    assert bool(r["complete"]) and int(r["result"]) != 0 and int(r["failed_step"]) == 0
    assert str(r["result_message"]) in message and int(r["steps_done"]) == K
    assert r["q"].shape == (K + 1, 7)  # the t0 row and the first chunk (frozen at the start)


# ---- damaged files ----------------------------------------------------------------------------


def _damaged_copy(runs, tmp_path, damage):
    d = tmp_path / "run"
    shutil.copytree(runs["ref"], d)
    damage(d / "chunk_000003.npz")
    return d


@pytest.mark.parametrize(
    "damage, match",
    [
        (lambda p: p.write_bytes(p.read_bytes()[:-100]), "chunk_000003.npz is corrupted"),
        (lambda p: p.write_bytes(p.read_bytes()[:200] + b"\xff\x00" + p.read_bytes()[202:]),
         "chunk_000003.npz is corrupted"),
        (lambda p: p.unlink(), "chunk_000003.npz.*is missing"),
    ],
    ids=["truncated", "flipped", "missing"],
)
def test_damaged_chunk_is_a_clear_error(runs, tmp_path, damage, match):
    d = _damaged_copy(runs, tmp_path, damage)
    with pytest.raises(ValueError, match=match) as info:
        tj.load_results(d)
    assert "resume=True" in str(info.value)


def test_damaged_manifest_is_a_clear_error(runs, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(runs["ref"], d)
    (d / "manifest.json").write_text('{"format": "tlismni_jax.simulate_to_disk", "vers')
    with pytest.raises(ValueError, match="manifest.json is damaged"):
        tj.load_results(d)
    (d / "manifest.json").unlink()
    with pytest.raises(ValueError, match="has no manifest.json"):
        tj.load_results(d)


def _npz(path, **arrays):
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def test_single_npz_files(tmp_path):
    ts, q = np.linspace(0, 1, 50), np.random.default_rng(0).standard_normal((50, 7))
    good = _npz(tmp_path / "good.npz", ts=ts, q=q, names=np.array(["a", "b"]))
    r = tj.load_results(good)
    np.testing.assert_array_equal(r["q"], q)
    np.testing.assert_array_equal(r["ts"], ts)
    data = good.read_bytes()

    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated.npz is truncated or corrupted"):
        tj.load_results(truncated)

    flipped = tmp_path / "flipped.npz"  # inside q's data: the zip CRC-32 catches it
    at = data.index(q.tobytes()[:16]) + 40
    flipped.write_bytes(data[:at] + bytes(b ^ 0xFF for b in data[at:at + 8]) + data[at + 8:])
    with pytest.raises(ValueError, match="flipped.npz is truncated or corrupted.*CRC"):
        tj.load_results(flipped)

    text = tmp_path / "notes.npz"
    text.write_text("not an array file\n")
    with pytest.raises(ValueError, match="notes.npz is not an npz file"):
        tj.load_results(text)

    pickled = _npz(tmp_path / "pickled.npz", obj=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="pickled"):
        tj.load_results(pickled)

    with pytest.raises(ValueError, match="does not exist"):
        tj.load_results(tmp_path / "nowhere.npz")


@pytest.mark.slow
def test_damaged_chunk_is_recomputed_on_resume(tmp_path):
    """In-process: a run whose chunk 3 is damaged resumes from chunk 2's stored state and
    ends identical to the undamaged run; and a chunked run equals one `simulate` call
    (the saved times to the last bit of t, everything else bitwise)."""
    model, solver = tj.scenes.rigid_pendulum(), tj.TLISMNI()
    kw = dict(chunk_steps=K, progress=False)
    ref = tj.simulate_to_disk(model, solver, 0.0, 0.05, DT, directory=tmp_path / "a", **kw)
    d = tmp_path / "b"
    shutil.copytree(tmp_path / "a", d)
    (d / "chunk_000003.npz").write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="recomputing from chunk 3"):
        again = tj.simulate_to_disk(model, solver, 0.0, 0.05, DT, directory=d, **kw)
    for k in ("ts", "q", "qd", "qdd", "lam"):
        np.testing.assert_array_equal(getattr(ref, k), getattr(again, k))
    single = tj.simulate(model, solver, 0.0, 0.05, DT)
    for k in ("q", "qd", "qdd", "lam"):
        np.testing.assert_array_equal(getattr(ref, k), getattr(single, k))
    np.testing.assert_allclose(ref.ts, single.ts, rtol=0, atol=1e-15)
