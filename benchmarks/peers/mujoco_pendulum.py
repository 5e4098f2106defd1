"""The seed's rigid pendulum in MuJoCo (https://mujoco.org).

One body with a box geom (0.4 × 0.02 × 0.02 m, density 7800: MuJoCo computes the mass
1.248 kg and the exact box inertia) and a ball joint (quaternion, 3 DOF) at the centre of
its end face, the origin; gravity −z; released from rest horizontal along +x, so the CG
swings in the x–z plane as in `tj.scenes.rigid_pendulum()`. `joint="hinge"` (axis y, 1 DOF)
gives the plane swing in minimal coordinates. Contacts are disabled (one geom, nothing to
touch), there is no joint damping or armature, so the model is the conservative pendulum.

`solve` steps it in C with `mujoco.mj_step(m, d, nstep=k)` between the sample times (every
0.01 s, so dt must divide 0.01) and reads the CG (`d.xipos`) after each call, for the error;
the time that counts is the same steps in one `mj_step` call (the C stepping alone, best of
`repeat`); `MjModel.from_xml_string` is the assembly, timed apart.
"""

from __future__ import annotations

import time

import numpy as np

try:
    import mujoco
except ImportError:  # the optional extra `pip install .[peers]`
    mujoco = None

SAVE_DT = 0.01
T1 = 2.0


def available():
    return mujoco is not None


def xml(dt, integrator, joint="ball"):
    return f"""
<mujoco model="rigid pendulum">
  <option timestep="{dt!r}" gravity="0 0 -9.81" integrator="{integrator}">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="bar">
      <joint name="pivot" type="{joint}" pos="0 0 0" axis="0 1 0"/>
      <geom type="box" size="0.2 0.01 0.01" pos="0.2 0 0" density="7800"/>
    </body>
  </worldbody>
</mujoco>"""


def solve(dt, integrator="RK4", joint="ball", repeat=3, budget_s=float("inf")):
    """CG positions `y` (x, z) every 0.01 s over 2 s from t = 0, shape (201, 2); `run_s`: the
    stepping alone, one `mj_step(m, d, nstep=all)` call (best of `repeat`, fewer once they
    have taken `budget_s`); `sampled_s`: the same steps in 200 calls with the CG read after
    each (what `y` comes from; the difference is Python's call overhead); `assemble_s`: the
    model compilation; `steps`."""
    every = int(round(SAVE_DT / dt))
    if abs(every * dt - SAVE_DT) > 1e-12:
        raise ValueError(f"dt must divide the save interval {SAVE_DT}; got {dt}.")
    t = time.perf_counter()
    m = mujoco.MjModel.from_xml_string(xml(dt, integrator, joint))
    d = mujoco.MjData(m)
    assemble_s = time.perf_counter() - t
    n = int(round(T1 / SAVE_DT))
    best, sampled, spent, y = np.inf, np.inf, 0.0, None
    for _ in range(repeat):
        mujoco.mj_resetData(m, d)
        mujoco.mj_forward(m, d)
        out = np.empty((n + 1, 3))
        out[0] = d.xipos[1]
        t = time.perf_counter()
        for i in range(1, n + 1):
            mujoco.mj_step(m, d, nstep=every)
            out[i] = d.xipos[1]
        sampled_s = time.perf_counter() - t
        end = d.qpos.copy()
        mujoco.mj_resetData(m, d)
        mujoco.mj_forward(m, d)
        t = time.perf_counter()
        mujoco.mj_step(m, d, nstep=n * every)
        run_s = time.perf_counter() - t
        if not np.array_equal(end, d.qpos):
            raise RuntimeError("MuJoCo: one call and the sampled calls end apart")
        if y is not None and not np.array_equal(y, out[:, [0, 2]]):
            raise RuntimeError("MuJoCo: a repeated run gave a different solution")
        y = out[:, [0, 2]]
        best, sampled = min(best, run_s), min(sampled, sampled_s)
        spent += run_s + sampled_s
        if spent >= budget_s:
            break
    if not np.all(np.isfinite(y)):
        raise RuntimeError(f"MuJoCo {integrator} diverged at dt = {dt:g}")
    return dict(y=y, run_s=best, sampled_s=sampled, assemble_s=assemble_s, steps=n * every)
