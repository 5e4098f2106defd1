"""Compiled programs kept across processes (`tlismni_jax._programs`): the key stands for
what the program depends on, a new process runs a stored executable without tracing, and
what the key cannot stand for takes `eqx.filter_jit`'s path."""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import run_child

import tlismni_jax as tj
from tlismni_jax import _programs
from tlismni_jax._integrator import initial


def _key(*args):
    return _programs._key("test", "", args)


def _pendulum(k=None, **kw):
    """The seed's pendulum; with `k`, pushed by a user's function (closing over k)."""
    if k is None:
        return tj.scenes.rigid_pendulum(**kw)
    b = tj.ModelBuilder()
    bar = b.add_body("bar", mass=1.0, inertia=np.diag([0.1, 0.1, 0.01]), position=(0, 0, -0.5))
    b.add_spherical(b.ground, bar, point=(0, 0, 0))
    with warnings.catch_warnings():  # a fresh lambda per build, on purpose
        warnings.simplefilter("ignore", tj.RecompileWarning)
        b.add_force(bar, lambda t, q, qd, p: jnp.array([k, 0.0, 0.0]))
    return b.build(project=False)


def test_the_key_stands_for_structure_not_values():
    """Rebuilt with other parameter values: one key. Another shape, another static value
    (the integrator), another dtype: another key. A user's function: no key at all."""
    solver = tj.TLISMNI()
    base = _key(_pendulum(), solver)
    assert _key(_pendulum(density=7000.0, initial_angle=0.3), tj.TLISMNI()) == base
    assert _key(_pendulum(), tj.TLISMNI(integrator=tj.HHT(alpha=-0.1))) != base
    x = jnp.ones(3)
    assert _key(x) != _key(x.astype(jnp.float32)) and _key(x) != _key(jnp.ones(4))
    assert _key(np.float64(1.0)) != _key(np.float64(2.0))  # NumPy scalars: static values
    with pytest.raises(_programs._Untrusted):
        _key(_pendulum(k=1.0), solver)
    with pytest.raises(_programs._Untrusted):
        jax.vmap(lambda v: _key(v))(jnp.ones((2, 3)))


def test_the_key_follows_a_constant_set_at_run_time(monkeypatch):
    """A threshold set at run time (here the Newton path's dense-block size, imported from
    `_thresholds`) changes what a trace compiles, so it changes the key."""
    from tlismni_jax._integrator import newton

    x = jnp.ones(3)
    before = _key(x)
    monkeypatch.setattr(newton, "DENSE_BLOCK_MAX", 0)
    assert _key(x) != before
    monkeypatch.undo()
    assert _key(x) == before


def test_a_rebuilt_model_runs_the_same_executable(tmp_path, monkeypatch):
    """Two builds with other values trace the program once; a user's function (no key)
    takes `eqx.filter_jit` and still gives its own answer."""
    monkeypatch.setattr(_programs, "_directory", lambda: None)  # memory only
    traced = eqx.debug.assert_max_traces(initial._init_compiled.__wrapped__, max_traces=1)
    prog = _programs.Program(traced)
    solver = tj.TLISMNI().for_init()
    a = prog(_pendulum(), solver, 0.0, None, None)[0]
    b = prog(_pendulum(initial_angle=0.3), solver, 0.0, None, None)[0]
    assert eqx.debug.get_num_traces(traced) == 1
    assert float(a.q[2]) != float(b.q[2])
    pushed = _programs.Program(initial._init_compiled.__wrapped__)
    s1 = pushed(_pendulum(k=1.0), solver, 0.0, None, None)[0]
    s2 = pushed(_pendulum(k=2.0), solver, 0.0, None, None)[0]
    assert not pushed._memory and float(s2.qdd[0]) > float(s1.qdd[0])


_CHILD = """
import json, sys
import numpy as np
import tlismni_jax as tj
from tlismni_jax._integrator import initial
if sys.argv[1] == "load":  # tracing now would fail
    def untraceable(*args):
        raise AssertionError("traced: the stored executable was not used")
    initial._init_compiled.__wrapped__ = untraceable
state = tj.make_consistent(tj.scenes.rigid_pendulum(), return_state=True)[1]
print("RESULT", json.dumps(np.asarray(state.qdd).tolist()))
"""


def _child(mode, cache):
    return run_child(_CHILD, mode, cache=cache, timeout=300)


def test_a_new_process_runs_the_stored_executable(tmp_path):
    """The consistent initial state (the init program) in a fresh process, then in another
    whose program cannot be traced: it runs the stored executable, with the same bits."""
    first = _child("compile", tmp_path)
    assert list((tmp_path / "tlismni_programs").glob("*.bin"))
    assert _child("load", tmp_path) == first


def test_damaged_files_and_callbacks(tmp_path, monkeypatch):
    """A damaged file is removed and the program compiled again (or loaded from JAX's own
    cache, and then kept in memory only: an executable JAX loaded cannot be serialized
    again); a program with a host callback is kept in memory only (its executable refers
    to this process)."""
    monkeypatch.setattr(_programs, "_directory", lambda: tmp_path / "tlismni_programs")

    def double(x):
        return 2 * x

    def noisy(x):
        jax.debug.callback(lambda v: None, x)
        return 3 * x

    x = jnp.arange(3.0)
    prog = _programs.Program(double)
    np.testing.assert_array_equal(prog(x), 2 * x)
    (path,) = (tmp_path / "tlismni_programs").glob("*.bin")
    path.write_bytes(b"damaged")
    fresh = _programs.Program(double)
    np.testing.assert_array_equal(fresh(x), 2 * x)
    assert not path.exists() or path.read_bytes() != b"damaged"
    before = set((tmp_path / "tlismni_programs").glob("*.bin"))
    np.testing.assert_array_equal(_programs.Program(noisy)(x), 3 * x)
    assert set((tmp_path / "tlismni_programs").glob("*.bin")) == before


def test_identity_memo_remembers_by_identity_and_drops_the_least_recently_used():
    """`IdentityMemo` (the programs' descriptions and leaves, the checked models): a value
    is found for the same object only, never for an equal one or for a collected object whose
    `id` came back; beyond its size the entry used longest ago goes, so a model looked up at
    every call outlives the fresh states put after it."""
    import gc

    from tlismni_jax._misc import IdentityMemo

    class Obj:
        pass

    memo = IdentityMemo(2)
    a, b, c = Obj(), Obj(), Obj()
    memo.put(a, "a")
    memo.put(b, "b")
    assert memo.get(a) == "a" and memo.get(Obj()) is None
    memo.put(c, "c")  # a was used after b: b goes
    assert (memo.get(a), memo.get(b), memo.get(c)) == ("a", None, "c")
    assert memo.get(a, key=True) is None  # another key
    ident = id(c)
    del c
    gc.collect()
    reborn = [Obj() for _ in range(100)]  # (some may take the collected object's id)
    assert all(memo.get(x) is None for x in reborn if id(x) == ident)
