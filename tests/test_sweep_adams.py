"""`tj.sweep` with the explicit Adams predictor-corrector (`tj.Adams`, issue 30's batch row):
each member equals the single `simulate` run to round-off, at fixed steps and with a
`PIDController`; solvers sweep cannot batch are a `ValueError` naming the fix."""

from __future__ import annotations

import diffrax
import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import tlismni_jax as tj  # noqa: E402

ANGLES = np.array([0.0, 0.5])
T1 = 0.02


def _members_equal_single_runs(sw, solver, **kwargs):
    for i in range(len(ANGLES)):
        single = tj.simulate(sw.member_model(i), solver, 0.0, T1, **kwargs)
        member = sw.member(i)
        for k in ("ts", "q", "qd", "qdd", "lam"):
            a, b = np.asarray(getattr(member, k)), np.asarray(getattr(single, k))
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * np.abs(b).max(),
                                       err_msg=f"member {i}, {k}")  # fmt: skip
        for k, v in single.stats.items():
            assert int(member.stats[k]) == int(v), (i, k)
        assert int(member.result._value) == int(single.result._value)


def test_fixed_step_members_equal_single_runs():
    """Order 3 at dt = 2 ms (10 steps, every one saved; the start-up block is 2 of them)."""
    solver = tj.Adams(order=3)
    sw = tj.sweep(tj.scenes.rigid_pendulum, {"initial_angle": ANGLES}, solver, 0.0, T1, 2e-3)
    assert sw.q.shape == (2, 11, 7) and bool(np.all(np.asarray(sw.succeeded)))
    assert "outer_strategy" not in sw.stats  # Adams has no outer loop
    _members_equal_single_runs(sw, solver, dt0=2e-3)


@pytest.mark.slow
def test_adaptive_members_equal_single_runs():
    """A `PIDController`: each member takes its own steps (the batch's loop runs until the
    last member is done; the others are frozen)."""
    solver = tj.Adams(max_order=5)
    pid = diffrax.PIDController(rtol=1e-6, atol=1e-6)
    at = tj.SaveAt(ts=np.array([0.01, T1]))
    sw = tj.sweep(tj.scenes.rigid_pendulum, {"initial_angle": ANGLES}, solver, 0.0, T1, None,
                  saveat=at, stepsize_controller=pid)  # fmt: skip
    _members_equal_single_runs(sw, solver, saveat=at, stepsize_controller=pid)


@pytest.mark.parametrize(
    "solver, kwargs, match",
    [
        (tj.ODE(diffrax.Tsit5()), {}, r"tj.Adams\(order=k\)"),
        (tj.Newmark(), {}, r"Wrap the integrator: TLISMNI\(integrator=Newmark"),
        (None, dict(stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-6)),
         r"is for solver=tj.Adams"),
        (tj.Adams(), dict(dt0=0.003), "dt must divide"),
        (tj.Adams(order=6), dict(dt0=0.005), "needs at least 5 steps"),
        (tj.Adams(tlismni=tj.Newmark()), {}, r"Adams\(tlismni=...\) must be"),
    ],
)
def test_unsupported_solvers_are_named(solver, kwargs, match):
    """Refused before anything is traced."""
    kw = dict(dict(dt0=1e-3), **kwargs)
    with pytest.raises(ValueError, match=match):
        tj.sweep(tj.scenes.rigid_pendulum, {"initial_angle": ANGLES}, solver, 0.0, T1, **kw)
