"""A sweep's programs have no host callbacks (issue 29): the members' value checks come back
from the time loop as codes, turned into one `ValueError` at the top of `sweep`, and each
build's initial-state check is left to the member's own `init`; so both programs are stored
on disk and a new process loads them instead of compiling them."""

from __future__ import annotations

from helpers import run_child

_CHILD = """
import json, sys
import jax
import numpy as np
import tlismni_jax as tj
from tlismni_jax import _sweep
misses = []
jax.monitoring.register_event_listener(
    lambda event, **_: misses.append(event) if event.endswith("cache_misses") else None)
if sys.argv[1] == "load":  # tracing the time loop now would fail
    def untraceable(*args):
        raise AssertionError("traced: the stored sweep program was not used")
    _sweep._sweep_program.__wrapped__ = untraceable
    _sweep._build_program.__wrapped__ = untraceable
P = {"initial_angle": np.array([0.0, 0.4]), "density": np.array([7800.0, 7800.0])}
sw = tj.sweep(tj.scenes.rigid_pendulum, P, t1=0.003, dt0=1e-3)
out = {"q": np.asarray(sw.q).tolist(), "ok": np.asarray(sw.succeeded).tolist()}
P["density"][1] = -1.0  # member 1: a negative mass, found in the program, raised here
try:
    tj.sweep(tj.scenes.rigid_pendulum, P, t1=0.003, dt0=1e-3)
except ValueError as err:
    out["error"] = str(err)
out["misses"] = len(misses)
print("RESULT", json.dumps(out))
"""


def _child(mode, cache):
    # (without XLA_FLAGS: one device, the kept programs' path)
    return run_child(_CHILD, mode, cache=cache, drop=("XLA_FLAGS",))


def test_a_new_process_loads_the_sweep_program(tmp_path):
    """A sweep in a fresh process, then in another whose programs (the members' models and
    the time loop) cannot be traced: it runs the stored executables (no compile of them, no
    miss in JAX's cache), with the same bits; a member with a negative density is a
    `ValueError` naming it, in both."""
    first = _child("compile", tmp_path)
    assert list((tmp_path / "tlismni_programs").glob("*.bin"))
    second = _child("load", tmp_path)
    assert second["misses"] == 0
    assert second["q"] == first["q"] and first["ok"] == [True, True]
    for out in (first, second):
        assert "1 of 2 members have invalid values" in out["error"]
        assert "member 1 (initial_angle=0.4, density=-1): Body masses must be positive" \
            in out["error"]  # fmt: skip
