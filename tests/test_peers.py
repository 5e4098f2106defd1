"""The peer models of benchmarks/peers (MuJoCo, Exudyn) against the physics of ours.

They need the optional extra (`pip install .[peers]`); CI does not install it, so there these
tests are skipped. Each checks a peer model against a closed-form answer that our scenes
satisfy too, so a wrong mass, inertia, joint or load in a peer model fails here:

- rigid pendulum: released from the horizontal, the CG crosses below the pivot at exactly
  T/4, with T the physical pendulum's period (`tj.scenes.rigid_pendulum_period`);
- cable: hanging under its own weight from the pin, the tip stretches by ρA g L²/(2 EA)
  (exact for Exudyn's strain ε = |r'| − 1, and the quadratic displacement is in the cubic
  elements' span); made very stiff, it swings as a slender rod, I_O = m L²/3.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

import tlismni_jax as tj

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks" / "peers"))

T_QUARTER = tj.scenes.rigid_pendulum_period() / 4


def crossing_time(t, x):
    """The first downward zero crossing of x(t), by linear interpolation between samples."""
    i = int(np.nonzero(x < 0)[0][0])
    return t[i - 1] + (t[i] - t[i - 1]) * x[i - 1] / (x[i - 1] - x[i])


@pytest.mark.parametrize("joint", ["ball", "hinge"])
def test_mujoco_quarter_period(joint):
    """RK4 at dt = 1e-4 (trajectory error ~1e-11 m); the linear interpolation between steps
    errs by at most a dt²/(8 v) ≈ 2e-8 s (5e-8 relative; measured 4e-12), so 1e-6 relative
    is a 20× margin."""
    mujoco = pytest.importorskip("mujoco")
    import mujoco_pendulum as mp

    dt = 1e-4
    m = mujoco.MjModel.from_xml_string(mp.xml(dt, "RK4", joint))
    d = mujoco.MjData(m)
    assert np.isclose(m.body_mass[1], 7800 * 0.4 * 0.02 * 0.02, rtol=1e-12)
    n = int(1.1 * T_QUARTER / dt)
    x = np.empty(n + 1)
    mujoco.mj_forward(m, d)
    x[0] = d.xipos[1, 0]
    for i in range(1, n + 1):
        mujoco.mj_step(m, d)
        x[i] = d.xipos[1, 0]
    t = dt * np.arange(n + 1)
    assert abs(crossing_time(t, x) / T_QUARTER - 1) < 1e-6


@pytest.mark.parametrize("model", ["rigid_2d", "rigid_3d"])
def test_exudyn_rigid_quarter_period(model):
    """Generalized-α (ρ∞ = 1, second order) at h = 5e-5: its position error is ~6e-8 m
    (2.3e-7 at 1e-4, measured), ~4e-8 s in time at v ≈ 1.7 m/s, 1e-7 relative (measured
    2e-8); 1e-6 is a 10× margin."""
    pytest.importorskip("exudyn")
    import exudyn as exu
    import exudyn_models as em

    h = 5e-5
    _, mbs, sensor, cols = getattr(em, model)()
    mbs.Assemble()
    s = em.settings(1.1 * T_QUARTER, h)
    s.solution.sensors.writePeriod = h
    assert exu.SolveDynamic(mbs, s)
    data = np.asarray(mbs.GetSensorStoredData(sensor))
    assert abs(crossing_time(data[:, 0], data[:, cols[0]]) / T_QUARTER - 1) < 1e-6


def _hanging_cable(young):
    import exudyn as exu
    import exudyn_models as em
    from exudyn import itemInterface as ei

    SC = exu.SystemContainer()
    mbs = SC.AddSystem()
    n, L, A = 8, em.L, em.W * em.H
    nodes = [mbs.AddNode(ei.NodePoint2DSlope1(referenceCoordinates=[0, -k * L / n, 0, -1]))
             for k in range(n + 1)]  # fmt: skip
    for k in range(n):
        el = mbs.AddObject(ei.ObjectANCFCable2D(
            length=L / n, massPerLength=em.RHO * A, bendingStiffness=young * em.H * em.W**3 / 12,
            axialStiffness=young * A, nodeNumbers=[nodes[k], nodes[k + 1]]))  # fmt: skip
        mbs.AddLoad(ei.LoadMassProportional(markerNumber=mbs.AddMarker(ei.MarkerBodyMass(
            bodyNumber=el)), loadVector=[0.0, -em.G, 0.0]))  # fmt: skip
    ground = mbs.AddMarker(ei.MarkerNodeCoordinate(nodeNumber=mbs.AddNode(ei.NodePointGround()),
                                                   coordinate=0))  # fmt: skip
    for c in (0, 1):
        mbs.AddObject(ei.CoordinateConstraint(markerNumbers=[
            ground, mbs.AddMarker(ei.MarkerNodeCoordinate(nodeNumber=nodes[0], coordinate=c))]))
    return SC, mbs, nodes


def test_exudyn_cable_hanging_stretch():
    """The static stretch is exact in the element (see the module docstring), so only the
    Newton tolerance (1e-10) and round-off remain: 1e-8 relative (measured 3e-13)."""
    pytest.importorskip("exudyn")
    import exudyn as exu
    import exudyn_models as em

    young = 2e7
    _, mbs, nodes = _hanging_cable(young)
    mbs.Assemble()
    s = exu.SimulationSettings()
    s.solution.file.write = False
    s.staticSolver.verboseMode = 0
    s.staticSolver.newton.relativeTolerance = s.staticSolver.newton.absoluteTolerance = 1e-10
    assert exu.SolveStatic(mbs, s)
    tip = mbs.GetNodeOutput(nodes[-1], exu.OutputVariableType.Position)
    stretch = -em.L - tip[1]
    expected = em.RHO * em.W * em.H * em.G * em.L**2 / (2 * young * em.W * em.H)
    assert abs(stretch / expected - 1) < 1e-8


def test_exudyn_cable_rigid_limit_quarter_period():
    """The benchmark's cable made stiff (E = 2×10¹¹): its tip crosses below the pin at the
    slender rod's T/4 (I_O = m L²/3, no section term). Flexibility shifts it by ~3e-5 at
    E = 2×10⁹ and ~2e-7 at 2×10¹¹ (measured), the time step (h = 5e-5, ρ∞ = 0.9) by less, so
    2e-6 relative is a 10× margin that still fails on a wrong mass, load or pin."""
    pytest.importorskip("exudyn")
    import exudyn as exu
    import exudyn_models as em

    quarter = tj.scenes.rigid_pendulum_period(height=0.0) / 4
    h = 5e-5
    _, mbs, sensor, cols = em.cable(young=2e11)
    mbs.Assemble()
    s = em.settings(1.05 * quarter, h, rho_inf=0.9, newton_tol=1e-6)  # 1e-8 fails at this E
    s.solution.sensors.writePeriod = h
    assert exu.SolveDynamic(mbs, s)
    data = np.asarray(mbs.GetSensorStoredData(sensor))
    assert abs(crossing_time(data[:, 0], data[:, cols[0]]) / quarter - 1) < 2e-6
