"""The peer models in Exudyn (https://github.com/jgerstmayr/EXUDYN): the seed's rigid pendulum
(2-D and 3-D) and the flexible pendulum with Exudyn's ANCF cable element.

- `rigid_2d`: `ObjectRigidBody2D` (node (x, y, φ)) and `ObjectJointRevolute2D` at the end of
  the bar: 3 coordinates and 2 constraints, as ours (`planar_pendulum` in
  benchmarks/work_precision.py); gravity −y.
- `rigid_3d`: `ObjectRigidBody` with Euler parameters (`NodeRigidBodyEP`: 7 coordinates and
  the normalization constraint) and `ObjectJointSpherical` at the centre of the end face
  (`tj.scenes.rigid_pendulum()`); gravity −z, the swing in the x–z plane.
- `cable`: 8 `ObjectANCFCable2D` elements on `NodePoint2DSlope1` nodes (r, r_x), node 0 held
  by two `CoordinateConstraint`s (a pin), gravity as a mass-proportional (distributed) load
  (`tj.scenes.flexible_pendulum(n_elements=8, element="planar_cable")`). The element differs
  from ours (`planar_cable`, tlismni_jax/_model/ancf.py) in its strain measures and
  quadrature; `run.py`'s docstring lists the differences.

`solve` runs `exu.SolveDynamic` with generalized-α (spectral radius ρ∞, fixed step h, Newton
tolerance as given) or the explicit RK44 (fixed step; Exudyn eliminates the cable's pin, a
coordinate constraint to ground), records the observable every 0.01 s with an internal
sensor, and times the solve by wall clock (best of `repeat`), without the assembly
(`mbs.Assemble`, timed apart). No files are written and no renderer is started.
"""

from __future__ import annotations

import time

import numpy as np

try:
    import exudyn as exu
    from exudyn import itemInterface as ei
except ImportError:  # the optional extra `pip install .[peers]`
    exu = None

SAVE_DT = 0.01
L, W, H, RHO, G = 0.4, 0.02, 0.02, 7800.0, 9.81


def available():
    return exu is not None


def _sensor(mbs, **kw):
    return mbs.AddSensor((ei.SensorBody if "bodyNumber" in kw else ei.SensorNode)(
        writeToFile=False, storeInternal=True,
        outputVariableType=exu.OutputVariableType.Position, **kw))  # fmt: skip


def rigid_2d():
    """(SystemContainer, mbs, sensor, columns of the CG in the sensor's data)."""
    SC = exu.SystemContainer()
    mbs = SC.AddSystem()
    m = RHO * L * W * H
    ground = mbs.AddObject(ei.ObjectGround())
    node = mbs.AddNode(ei.NodeRigidBody2D(referenceCoordinates=[L / 2, 0.0, 0.0]))
    body = mbs.AddObject(ei.ObjectRigidBody2D(mass=m, inertia=m * (L**2 + W**2) / 12,
                                              nodeNumber=node))  # fmt: skip
    m_ground = mbs.AddMarker(ei.MarkerBodyPosition(bodyNumber=ground, localPosition=[0, 0, 0]))
    m_end = mbs.AddMarker(ei.MarkerBodyPosition(bodyNumber=body, localPosition=[-L / 2, 0, 0]))
    mbs.AddObject(ei.ObjectJointRevolute2D(markerNumbers=[m_ground, m_end]))
    mbs.AddLoad(ei.LoadMassProportional(markerNumber=mbs.AddMarker(ei.MarkerBodyMass(
        bodyNumber=body)), loadVector=[0.0, -G, 0.0]))  # fmt: skip
    return SC, mbs, _sensor(mbs, bodyNumber=body, localPosition=[0, 0, 0]), [1, 2]


def rigid_3d():
    SC = exu.SystemContainer()
    mbs = SC.AddSystem()
    m = RHO * L * W * H
    inertia = [m * (W**2 + H**2) / 12, m * (L**2 + H**2) / 12, m * (L**2 + W**2) / 12, 0, 0, 0]
    ground = mbs.AddObject(ei.ObjectGround())
    node = mbs.AddNode(ei.NodeRigidBodyEP(referenceCoordinates=[L / 2, 0, 0, 1, 0, 0, 0]))
    body = mbs.AddObject(ei.ObjectRigidBody(mass=m, inertia=inertia,
                                            nodeNumber=node))  # fmt: skip
    m_ground = mbs.AddMarker(ei.MarkerBodyPosition(bodyNumber=ground, localPosition=[0, 0, 0]))
    m_end = mbs.AddMarker(ei.MarkerBodyPosition(bodyNumber=body, localPosition=[-L / 2, 0, 0]))
    mbs.AddObject(ei.ObjectJointSpherical(markerNumbers=[m_ground, m_end]))
    mbs.AddLoad(ei.LoadMassProportional(markerNumber=mbs.AddMarker(ei.MarkerBodyMass(
        bodyNumber=body)), loadVector=[0.0, 0.0, -G]))  # fmt: skip
    return SC, mbs, _sensor(mbs, bodyNumber=body, localPosition=[0, 0, 0]), [1, 3]


def cable(n_elements=8, young=2e7, reduced_integration=False):
    SC = exu.SystemContainer()
    mbs = SC.AddSystem()
    A, I = W * H, H * W**3 / 12  # bending in the plane, about the out-of-plane axis
    l = L / n_elements
    nodes = [mbs.AddNode(ei.NodePoint2DSlope1(referenceCoordinates=[k * l, 0.0, 1.0, 0.0]))
             for k in range(n_elements + 1)]  # fmt: skip
    for k in range(n_elements):
        el = mbs.AddObject(ei.ObjectANCFCable2D(
            length=l, massPerLength=RHO * A, bendingStiffness=young * I,
            axialStiffness=young * A, nodeNumbers=[nodes[k], nodes[k + 1]],
            useReducedOrderIntegration=int(reduced_integration)))  # fmt: skip
        mbs.AddLoad(ei.LoadMassProportional(markerNumber=mbs.AddMarker(ei.MarkerBodyMass(
            bodyNumber=el)), loadVector=[0.0, -G, 0.0]))  # fmt: skip
    ground = mbs.AddNode(ei.NodePointGround(referenceCoordinates=[0, 0, 0]))
    m_ground = mbs.AddMarker(ei.MarkerNodeCoordinate(nodeNumber=ground, coordinate=0))
    for c in (0, 1):  # the pin: r(node 0) = 0
        mbs.AddObject(ei.CoordinateConstraint(markerNumbers=[
            m_ground, mbs.AddMarker(ei.MarkerNodeCoordinate(nodeNumber=nodes[0], coordinate=c))]))
    return SC, mbs, _sensor(mbs, nodeNumber=nodes[-1]), [1, 2]


MODELS = {"rigid_2d": (rigid_2d, 2.0), "rigid_3d": (rigid_3d, 2.0), "cable": (cable, 1.0)}


def settings(t1, h, *, rho_inf=1.0, newton_tol=1e-10, defaults=False):
    """Exudyn simulation settings: fixed step h, no output files; `defaults`: Exudyn's own
    spectral radius and Newton tolerances (ρ∞ = 0.9, relative 1e-8, absolute 1e-10) instead
    of `rho_inf`, `newton_tol`."""
    s = exu.SimulationSettings()
    ti = s.timeIntegration
    ti.startTime, ti.endTime = 0.0, t1
    ti.numberOfSteps = int(round(t1 / h))
    ti.verboseMode = 0
    ti.adaptiveStep = False  # no step reduction on a Newton failure: a failure fails
    ti.automaticStepSize = False
    if not defaults:
        ti.generalizedAlpha.spectralRadius = rho_inf
        # Newton's stopping test (relative to the initial residual, and absolute); Exudyn's
        # default 1e-8 is swept around by the caller, since it bounds the reachable error.
        ti.newton.relativeTolerance = newton_tol
        ti.newton.absoluteTolerance = newton_tol
    s.solution.file.write = False
    s.solution.sensors.writePeriod = SAVE_DT
    s.show.statistics = False
    s.show.computationTime = False
    return s


#: solver names → exu.DynamicSolverType members
SOLVERS = {"generalized_alpha": "GeneralizedAlpha", "RK44": "RK44"}


def solve(model, h, *, solver="generalized_alpha", rho_inf=1.0, newton_tol=1e-10,
          defaults=False, repeat=3, budget_s=float("inf"), **model_kw):
    """Build, assemble and solve `model` ("rigid_2d", "rigid_3d", "cable"); returns a dict with
    `y` (samples every 0.01 s from t = 0, (S, 2)), `run_s` (best of `repeat` solves, fewer
    once they have taken `budget_s`),
    `assemble_s`, `steps` and `newton_iterations` (where Exudyn reports them). `defaults`:
    Exudyn's default spectral radius and Newton tolerances (`settings`)."""
    build, t1 = MODELS[model]
    t = time.perf_counter()
    SC, mbs, sensor, cols = build(**model_kw)
    mbs.Assemble()
    assemble_s = time.perf_counter() - t
    s = settings(t1, h, rho_inf=rho_inf, newton_tol=newton_tol, defaults=defaults)
    kind = getattr(exu.DynamicSolverType, SOLVERS[solver])
    best, spent, y = np.inf, 0.0, None
    for _ in range(repeat):
        t = time.perf_counter()
        try:
            ok = exu.SolveDynamic(mbs, s, solverType=kind)
        except exu.SolverError:
            ok = False
        run_s = time.perf_counter() - t
        if not ok:
            tol = "default" if defaults else f"{newton_tol:g}"
            raise RuntimeError(f"Exudyn {solver} failed at h = {h:g} (Newton tolerance "
                               f"{tol})")  # fmt: skip
        data = np.asarray(mbs.GetSensorStoredData(sensor))
        if y is not None and not np.array_equal(y, data[:, cols]):
            raise RuntimeError("Exudyn: a repeated solve gave a different solution")
        y, best, spent = data[:, cols], min(best, run_s), spent + run_s
        if spent >= budget_s:
            break
    stats = dict(steps=int(round(t1 / h)))
    if solver == "generalized_alpha":
        stats["newton_iterations"] = int(mbs.sys["dynamicSolver"].it.newtonStepsCount)
    n = int(round(t1 / SAVE_DT)) + 1
    if y.shape[0] != n or not np.allclose(data[:, 0], np.arange(n) * SAVE_DT, atol=1e-9):
        raise RuntimeError(f"Exudyn: the sensor has {y.shape[0]} samples, not {n} every "
                           f"{SAVE_DT} s")  # fmt: skip
    return dict(y=y, run_s=best, assemble_s=assemble_s, **stats)
