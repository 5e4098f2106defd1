"""`tj.sweep`: a batch of rigid pendulums over the initial angle in one compiled call, with one
member that fails, against single runs, the exact period, and a run sharded over two devices.

One sweep is compiled per module: 4 members, h = 4 ms to t1 = 1 s (250 steps; both zero
crossings of the CG x coordinate, at T/4 and 3T/4 ≤ 0.92 s, are inside). Member 2 has
g = 10⁷ m/s²: its ω h ≈ 24 (against 0.024 for the others) breaks the step-size limit of the
loops and it fails at step 0.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import tlismni_jax as tj  # noqa: E402

DT, T1 = 4e-3, 1.0
ANGLES = np.array([0.0, 0.8, 0.4, 1.4])  # rad below the horizontal
G = np.array([9.81, 9.81, 1e7, 9.81])
FAILING = 2
FIELDS = ("ts", "q", "qd", "qdd", "lam", "outer_iterations", "inner_iterations")


def assert_ulps(actual, desired, msg):
    """Equal to 1e-13 of the array's largest finite magnitude (~500 ulp: round-off of the
    batched arithmetic, propagated over the run), NaN where NaN."""
    desired = np.asarray(desired)
    finite = desired[np.isfinite(desired)]
    scale = np.abs(finite).max() if finite.size else 0.0
    np.testing.assert_allclose(actual, desired, rtol=1e-13, atol=1e-13 * scale, err_msg=msg)


@pytest.fixture(scope="module")
def swept():
    params = {"initial_angle": ANGLES, "g": G}
    return tj.sweep(tj.scenes.rigid_pendulum, params, None, 0.0, T1, DT)


def test_members_equal_single_runs(swept):
    assert swept.batch_size == len(ANGLES) and swept.q.shape[:2] == (4, round(T1 / DT) + 1)
    for i in range(len(ANGLES)):
        # The member's own model (built inside the sweep), run alone: the time loop under
        # vmap against the single one. (An eager build costs seconds of op-by-op compiles.)
        model = swept.member_model(i)
        a = ANGLES[i]  # CG at L/2 along the bar, rotated by a about y: Euler parameters
        q0 = [0.2 * np.cos(a), 0.0, -0.2 * np.sin(a), np.cos(a / 2), 0.0, np.sin(a / 2), 0.0]
        np.testing.assert_allclose(model.q0, q0, rtol=0, atol=1e-15)
        assert float(model.gravity[-1]) == -G[i]
        # The solver a sweep runs each member with (`auto` resolved for a batch: the
        # sparse path of eq. 5, `TLISMNI.for_batch`).
        single = tj.simulate(model, tj.TLISMNI().for_batch(model), 0.0, T1, DT, throw=False)
        member = swept.member(i)
        # vmap keeps each member's iterations its own (converged members are frozen by
        # select), so only the batched arithmetic could change round-off — a few ulp of
        # each field's largest entry (XLA vectorizes the elementwise kernels for the batch
        # shape) — also for the failed member's frozen state.
        for k in FIELDS:
            assert_ulps(getattr(member, k), getattr(single, k), f"member {i}, {k}")
        assert int(member.result._value) == int(single.result._value)
        assert int(member.failed_step) == int(single.failed_step)


def test_outer_choice_in_the_stats(swept):
    """The rigid pendulum (no mesh, no force element) takes the fixed point without an
    estimate; the stats say so, for the batch and for each member (as `simulate`'s)."""
    assert swept.stats["outer_strategy"] == "FixedPoint"
    assert swept.stats["outer_contraction"].shape == (len(ANGLES),)
    assert np.all(np.isnan(swept.stats["outer_contraction"]))
    member = swept.member(0).stats
    assert member["outer_strategy"] == "FixedPoint" and np.isnan(member["outer_contraction"])


def test_chunked_batch_equals_one_vmap(swept):
    """`chunk_size=2` runs the 4 members as a `lax.map` over two vmapped chunks of 2 (the
    failing member in the second): each member's arithmetic is unchanged, so the results
    equal the one-vmap sweep's to a few ulp (XLA vectorizes the elementwise kernels for the
    batch shape; measured: 3.5e-14 relative at most), failure included. (A remainder, e.g.
    chunks of 3 and 1, is vmapped apart by `lax.map`: one more compiled member program.)"""
    params = {"initial_angle": ANGLES, "g": G}
    chunked = tj.sweep(tj.scenes.rigid_pendulum, params, None, 0.0, T1, DT, chunk_size=2)
    for k in FIELDS:
        assert_ulps(getattr(chunked, k), getattr(swept, k), k)
    np.testing.assert_array_equal(chunked.failed_step, swept.failed_step)
    np.testing.assert_array_equal(chunked.succeeded, swept.succeeded)


def test_failed_member_reported_alone(swept):
    ok = np.asarray(swept.succeeded)
    assert ok.tolist() == [i != FAILING for i in range(4)]
    assert np.asarray(swept.failed_step).tolist() == [-1 if i != FAILING else 0 for i in range(4)]
    assert (np.asarray(swept.t_final)[ok] == T1).all() and swept.t_final[FAILING] == 0.0
    [(index, result, step, t)] = swept.failures()
    assert (index, step, t) == (FAILING, 0, 0.0) and result != tj.RESULTS.successful
    text = swept.summary()
    assert text.startswith("sweep of 4 members: 3 succeeded, 1 failed")
    assert f"member {FAILING} (initial_angle=0.4, g=1e+07)" in text and "step 0" in text
    with pytest.raises(tj.SweepError, match=f"member {FAILING}") as info:
        swept.raise_if_failed()
    assert info.value.failed[0][0] == FAILING and info.value.solution is swept
    # the failed member's state is frozen at the consistent initial state
    np.testing.assert_array_equal(swept.q[FAILING, -1], swept.q[FAILING, 0])


def test_period_per_member_matches_exact(swept):
    # Each member's period from the two zero crossings of the CG x coordinate (T/4, 3T/4),
    # against the elliptic-integral period at amplitude π/2 − θ₀ from the vertical. The
    # trapezoidal rule lengthens the period of x'' = −ω²x by (ωh)²/12 + O(h⁴): 4.9e-5 with
    # the bar's small-swing ω₀ = 6.06 rad/s. Large swings add a finite-amplitude term
    # (measured ratio to (ω₀h)²/12: 1.31 at 90°, 1.33 at 44°, 1.10 at 10°), so the error
    # must lie in [1, 1.5] (ω₀h)²/12; an O(h) or wrong-physics error is ≥ 1e-3.
    L, height, g = 0.4, 0.02, 9.81
    w0 = np.sqrt(g * L / 2 / ((L**2 + height**2) / 12 + L**2 / 4))
    bound = (w0 * DT) ** 2 / 12
    for i in np.nonzero(np.asarray(swept.succeeded))[0]:
        ts, x, xd = (np.asarray(a) for a in (swept.ts[i], swept.q[i, :, 0], swept.qd[i, :, 0]))
        c = tj.zero_crossings(ts, x, xd)
        T = 2 * (c[1] - c[0])
        exact = tj.scenes.rigid_pendulum_period(L, height, g, amplitude=np.pi / 2 - ANGLES[i])
        assert bound <= (T - exact) / exact <= 1.5 * bound, (i, (T - exact) / exact / bound)


_SHARDED = """\
import json, sys
import numpy as np
import jax
import tlismni_jax as tj
params = {{"initial_angle": np.array({angles}), "g": np.array({g})}}
sol = tj.sweep(tj.scenes.rigid_pendulum, params, None, 0.0, {t1}, {dt}, devices="all")
three = tj.sweep(tj.scenes.rigid_pendulum, {{k: v[:3] for k, v in params.items()}}, None, 0.0,
                 {t1}, {dt}, devices="all")  # padded to 4: the same program
np.savez(sys.argv[1], **{{k: np.asarray(getattr(sol, k)) for k in {fields}}},
         **{{"three_" + k: np.asarray(getattr(three, k)) for k in {fields}}},
         result=np.asarray(sol.result._value))
print(json.dumps({{"devices": len(jax.devices()),
                  "q_devices": len(sol.q.sharding.device_set),
                  "result_devices": len(sol.result._value.sharding.device_set),
                  "batch_axis_sharded": sol.q.sharding.spec == jax.P("batch"),
                  "shards": [list(s.data.shape) for s in sol.q.addressable_shards]}}))
"""


def test_sharded_over_two_devices_equals_unsharded(swept, tmp_path):
    script = tmp_path / "sharded.py"
    script.write_text(_SHARDED.format(angles=ANGLES.tolist(), g=G.tolist(), t1=T1, dt=DT,
                                      fields=FIELDS))  # fmt: skip
    # The flag must be set before jax initializes: a fresh interpreter.
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    out = tmp_path / "sharded.npz"
    proc = subprocess.run([sys.executable, str(script), str(out)], env=env, capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info["devices"] == 2 and info["q_devices"] == 2 and info["result_devices"] == 2
    assert info["batch_axis_sharded"]
    assert info["shards"] == [[2, round(T1 / DT) + 1, 7]] * 2  # two members on each device
    data = np.load(out, allow_pickle=False)
    # Each device runs the same per-member program on its half of the batch: equal to
    # round-off (XLA vectorizes the kernels for 2 members per device against 4: measured
    # 2e-14 on |q̈| ≈ 18, ~5 ulp, with the models built by their own program; bitwise when
    # they were built inside the time loop's). B = 3 is padded to 4 with a copy of the
    # last member, and stripped.
    for k in FIELDS:
        assert_ulps(data[k], getattr(swept, k), k)
        assert_ulps(data["three_" + k], getattr(swept, k)[:3], k)
    np.testing.assert_array_equal(data["result"], np.asarray(swept.result._value))


def test_workers_equal_one_process(swept):
    """`workers=2`: members 0–1 and 2–3 swept in two worker processes and joined in order.
    Each member's arithmetic is that of a vmapped chunk of 2, so the results equal the
    one-process sweep's to a few ulp (as `test_chunked_batch_equals_one_vmap`; measured
    bitwise), and the failing member is reported at its own index, with its parameters."""
    params = {"initial_angle": ANGLES, "g": G}
    try:
        split = tj.sweep(tj.scenes.rigid_pendulum, params, None, 0.0, T1, DT, workers=2)
        for k in FIELDS:
            assert_ulps(getattr(split, k), getattr(swept, k), k)
        np.testing.assert_array_equal(split.failed_step, swept.failed_step)
        np.testing.assert_array_equal(split.succeeded, swept.succeeded)
        assert split.failures()[0][0] == FAILING
        assert f"member {FAILING} (initial_angle=0.4, g=1e+07)" in split.summary()
        np.testing.assert_array_equal(split.models.gravity, swept.models.gravity)
        assert isinstance(split.q, jax.Array) and split.params.keys() == params.keys()
        assert split.stats["outer_strategy"] == "FixedPoint"  # chosen once, for the batch
        with pytest.raises(tj.SweepError, match=f"member {FAILING}"):
            tj.sweep(tj.scenes.rigid_pendulum, params, None, 0.0, T1, DT, workers=2,
                     throw=True)  # the same workers and programs: no new compile
    finally:
        tj.close_workers()


_DISTRIBUTED = """\
import sys
import numpy as np
import tlismni_jax as tj
tj.initialize_distributed()  # from what tj.launch puts in the environment
import jax
k = jax.process_index()
params = {{"initial_angle": np.array({angles}), "g": np.array({g})}}
try:  # process 1 given other angles: both processes refuse, before compiling
    tj.sweep(tj.scenes.rigid_pendulum, {{"initial_angle": params["initial_angle"] + k}}, None,
             0.0, {t1}, {dt}, distributed=True)
    sys.exit("no error")
except ValueError as err:
    assert "processes [1] were given other inputs" in str(err), err
sol = tj.sweep(tj.scenes.rigid_pendulum, params, None, 0.0, {t1}, {dt}, distributed=True)
three = tj.sweep(tj.scenes.rigid_pendulum, {{k: v[:3] for k, v in params.items()}}, None, 0.0,
                 {t1}, {dt}, distributed=True)  # slices of 2 (one padded): the same program
np.savez(sys.argv[1] + f"{{k}}.npz", **{{n: np.asarray(getattr(sol, n)) for n in {fields}}},
         **{{"three_" + n: np.asarray(getattr(three, n)) for n in {fields}}},
         result=np.asarray(sol.result._value), failed_step=np.asarray(sol.failed_step),
         gravity=np.asarray(sol.models.gravity), count=jax.process_count(),
         summary=sol.summary())
"""


_FALLING = """\
import sys
import numpy as np
import tlismni_jax as tj
tj.initialize_distributed()
import jax


def falling(g=9.81, vx=0.0):
    b = tj.ModelBuilder(dim=2, gravity=(0.0, -g))
    b.add_body("b", mass=1.0, inertia=1.0, position=(0.0, 0.0), velocity=(vx, 0.0))
    return b.build()


if __name__ == "__main__":
    params = {"g": np.array([9.81, 1.0, 3.0]), "vx": np.array([0.0, 1.0, 2.0])}
    try:  # process 1 given other values: both processes refuse, before compiling
        tj.sweep(falling, {"g": params["g"] + jax.process_index()}, distributed=True)
        sys.exit("no error")
    except ValueError as err:
        assert "processes [1] were given other inputs" in str(err), err
    sol = tj.sweep(falling, params, None, 0.0, 0.1, 1e-2, distributed=True)
    np.savez(sys.argv[1] + f"{jax.process_index()}.npz", ts=sol.ts, q=sol.q, qd=sol.qd,
             count=jax.process_count(), strategy=sol.stats["outer_strategy"])
"""


def test_distributed_over_two_processes_equals_one_process(tmp_path):
    """`distributed=True` in a job of 2 processes (`tj.launch`, one core each), on a body in
    free fall (no constraints: a small program, compiled in seconds): B = 3 is cut into 2
    slices of 2 (the second padded), each process sweeps its own, and every process
    receives the whole batch, equal to the one-process sweep (each member's arithmetic is
    that of a vmapped batch; measured bitwise: 1e-15 of O(1) values) and to the exact
    motion, which the trapezoidal rule reproduces under a constant force (x = vₓt,
    y = −gt²/2; 1e-15). Inputs that differ between processes are refused on every process."""
    script = tmp_path / "falling.py"
    script.write_text(_FALLING)
    assert tj.launch([script, tmp_path / "out"], 2, timeout=600) == [0, 0]
    namespace = {}
    exec(compile(_FALLING.split("if __name__")[0].replace("tj.initialize_distributed()", ""),
                 "falling", "exec"), namespace)  # the same scene function, here
    g, vx = np.array([9.81, 1.0, 3.0]), np.array([0.0, 1.0, 2.0])
    here = tj.sweep(namespace["falling"], {"g": g, "vx": vx}, None, 0.0, 0.1, 1e-2)
    t = np.asarray(here.ts[0])
    for k in range(2):
        data = np.load(tmp_path / f"out{k}.npz", allow_pickle=False)
        assert int(data["count"]) == 2 and str(data["strategy"]) == "FixedPoint"
        for n in ("ts", "q", "qd"):
            np.testing.assert_allclose(data[n], getattr(here, n), rtol=0, atol=1e-15, err_msg=n)
        np.testing.assert_allclose(data["q"][:, :, 0], vx[:, None] * t, rtol=0, atol=1e-15)
        np.testing.assert_allclose(data["q"][:, :, 1], -0.5 * g[:, None] * t**2, rtol=0,
                                   atol=1e-15)  # fmt: skip


@pytest.mark.slow
def test_distributed_rigid_pendulums_equal_one_process(swept, tmp_path):
    """The module's batch (with its failing member) over 2 processes: equal to the
    one-process sweep to a few ulp (each member's arithmetic is that of a vmapped batch of
    2, as with `workers=2`; measured bitwise), the failing member reported at its own index
    on every process. B = 3 is padded to 2 slices of 2 and stripped."""
    script = tmp_path / "job.py"
    script.write_text(_DISTRIBUTED.format(angles=ANGLES.tolist(), g=G.tolist(), t1=T1, dt=DT,
                                          fields=FIELDS))  # fmt: skip
    assert tj.launch([script, tmp_path / "out"], 2, timeout=600) == [0, 0]
    for k in range(2):
        data = np.load(tmp_path / f"out{k}.npz", allow_pickle=False)
        assert int(data["count"]) == 2
        for n in FIELDS:
            assert_ulps(data[n], getattr(swept, n), n)
            assert_ulps(data["three_" + n], getattr(swept, n)[:3], n)
        np.testing.assert_array_equal(data["result"], np.asarray(swept.result._value))
        np.testing.assert_array_equal(data["failed_step"], swept.failed_step)
        np.testing.assert_array_equal(data["gravity"], swept.models.gravity)
        assert f"member {FAILING} (initial_angle=0.4, g=1e+07)" in str(data["summary"])


def test_distributed_in_one_process_is_the_plain_sweep(swept):
    """Outside a multi-controller job (one process) `distributed=True` sweeps the whole
    batch here: the same program, the same numbers."""
    params = {"initial_angle": ANGLES, "g": G}
    same = tj.sweep(tj.scenes.rigid_pendulum, params, None, 0.0, T1, DT, distributed=True)
    for k in FIELDS:
        np.testing.assert_array_equal(getattr(same, k), getattr(swept, k), err_msg=k)


_EXIT = "import os, sys, time\nk = int(os.environ['TLISMNI_JAX_PROCESS_ID'])\n"


def test_launch_stops_the_job_when_a_process_fails(tmp_path):
    """A process that fails would leave the others waiting in a collective: `launch` stops
    them and names it; a job past its timeout is stopped too (no JAX in these scripts)."""
    script = tmp_path / "fail.py"
    script.write_text(_EXIT + "sys.exit(3) if k == 1 else time.sleep(300)\n")
    with pytest.raises(RuntimeError, match="process 1 of 2 exited with status 3"):
        tj.launch(script, 2)
    script.write_text(_EXIT + "time.sleep(300)\n")
    with pytest.raises(RuntimeError, match="timeout of 0.5 s"):
        tj.launch(script, 2, timeout=0.5)
    with pytest.raises(ValueError, match="processes >= 1"):
        tj.launch(script, 0)
    with pytest.raises(ValueError, match="needs coordinator_address"):
        tj.launch(script, 1, num_processes=2, first_process_id=1)
    with pytest.raises(ValueError, match="do not fit a job of num_processes = 2"):
        tj.launch(script, 2, num_processes=2, first_process_id=1, coordinator_address="h:1")


_HOSTS = """\
import sys
import numpy as np
import tlismni_jax as tj
tj.initialize_distributed()
import jax
from jax.experimental import multihost_utils
ids = multihost_utils.process_allgather(np.int32(jax.process_index()))
sys.exit(0 if ids.tolist() == [0, 1] and jax.process_count() == 2 else 1)
"""


def test_launch_over_two_hosts(tmp_path):
    """Two `launch` calls of one process each, as on two hosts: one job of 2 processes
    through the shared coordinator address, each with its own index."""
    import socket
    import threading

    script = tmp_path / "hosts.py"
    script.write_text(_HOSTS)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{s.getsockname()[1]}"
    codes = {}

    def host(k):
        codes[k] = tj.launch(script, 1, pin=False, timeout=300, coordinator_address=address,
                             num_processes=2, first_process_id=k)  # fmt: skip

    threads = [threading.Thread(target=host, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert codes == {0: [0], 1: [0]}


# ---- input errors (traced only, nothing compiled) ----------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(params={"initial_angle": np.zeros(3), "g": np.ones(2)}), "batch sizes disagree"),
        (dict(params={"initial_angle": np.array([0.0, np.nan, 0.1])}), r"members \[1\]"),
        (dict(params={"initial_angle": np.array([0, 1])}), "float array"),
        (dict(params={"initial_angle": 0.3}), "leading batch axis"),
        (dict(params={}), "Nothing to sweep"),
        (dict(params={"g": np.ones(2)}, fixed={"g": 9.81}), "both swept and fixed"),
        (dict(params={"g": np.ones(2)}, q0=np.zeros((2, 5))), r"shape \(7,\)"),
        (dict(params={"g": np.ones(2)}, devices="gpu"), "devices must be"),
        (dict(params={"g": np.ones(2)}, chunk_size=0), "chunk_size must be"),
        (dict(params={"g": np.ones(2)}, workers=0), "workers must be"),
        (dict(params={"g": np.ones(2)}, workers=2, devices="all"), "cannot be combined"),
        (dict(params={"g": np.ones(2)}, distributed=1), "distributed must be True or False"),
        (dict(params={"g": np.ones(2)}, distributed=True, workers=2), "neither workers="),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tj.sweep(tj.scenes.rigid_pendulum, t1=0.01, dt0=1e-3, **kwargs)


def test_workers_need_an_importable_scene():
    # pickle cannot send a lambda or a closure to a worker process: named at the call
    with pytest.raises(ValueError, match="top level of a module"):
        tj.sweep(lambda **kw: tj.scenes.rigid_pendulum(**kw), {"g": np.ones(2)}, t1=0.01,
                 dt0=1e-3, workers=2)  # fmt: skip


def test_model_scene_takes_no_params(swept):
    model = swept.member_model(0)
    with pytest.raises(ValueError, match="no keywords to sweep"):
        tj.sweep(model, {"g": np.ones(2)}, t1=0.01, dt0=1e-3)


@pytest.mark.slow
def test_batch_of_initial_states_equals_single_runs():
    """A Model and a (B, n) batch of q0: the initial angle set through q0 instead."""
    model = tj.scenes.rigid_pendulum()
    q0 = np.stack([np.asarray(tj.scenes.rigid_pendulum(initial_angle=a).q0) for a in ANGLES])
    sol = tj.sweep(model, q0=q0, t1=0.2, dt0=DT).raise_if_failed()
    for i in range(len(ANGLES)):
        single = tj.simulate(model, None, 0.0, 0.2, DT, q0=q0[i])
        np.testing.assert_allclose(sol.q[i], single.q, rtol=0, atol=1e-12)


def test_a_mesh_sweeps_on_the_sparse_path():
    """`linear_solver=tj.Auto()` runs a batch of meshes on the sparse path (`TLISMNI.for_batch`,
    as a single run does): a 2-element planar cable (n = 12) swept over E equals single
    runs to round-off (1e-12 on O(0.1) m coordinates), and the sparse and dense single runs
    agree to the outer tolerance's effect (the two factorizations differ in round-off,
    amplified by the 1e-8 outer loop). The batch's outer loop is the one the single run of
    its stiffer member takes: the fixed point, its estimate ρ = 0.22 ≤ 0.25 (member 0: 0.11;
    `tests/test_sweep_choice.py`)."""
    solver = tj.TLISMNI()
    fixed = {"n_elements": 2, "element": "planar_cable"}
    sol = tj.sweep(tj.scenes.flexible_pendulum, {"young": np.array([2e7, 4e7])}, solver,
                   0.0, 2e-3, 2.5e-4, fixed=fixed)  # fmt: skip
    model = sol.member_model(1)
    assert solver.linear_solver_for(model) == tj.RangeSpace()
    assert solver.for_batch(model).linear_solver == tj.RangeSpace()
    assert tj.TLISMNI(linear_solver=tj.Dense()).for_batch(model).linear_solver == tj.Dense()
    single = tj.simulate(model, solver, 0.0, 2e-3, 2.5e-4)
    assert sol.stats["outer_strategy"] == single.stats["outer_strategy"] == "FixedPoint"
    assert sol.member(1).stats["outer_strategy"] == "FixedPoint"
    np.testing.assert_allclose(sol.stats["outer_contraction"][1],
                               single.stats["outer_contraction"], rtol=1e-12)
    np.testing.assert_allclose(sol.member(1).q, single.q, rtol=0, atol=1e-12)
    dense = tj.simulate(model, tj.TLISMNI(linear_solver=tj.Dense()), 0.0, 2e-3, 2.5e-4)
    np.testing.assert_allclose(dense.q, single.q, rtol=0, atol=1e-10)
