"""Every joint type and force element against a closed-form answer.

To keep compilation (the dominant cost on CPU) small, the mechanisms are gathered into a few
models: one 3-D "zoo" and one planar "zoo" whose sub-mechanisms share no joint or force, so
each moves exactly as it would alone (M is block diagonal and C_q has one block per
sub-mechanism; the multipliers of one block do not see the others). Each zoo is simulated once
(module-scoped fixture) on the common grid h = DT, [0, T1]; the seed's spherical pendulum
scene is simulated on the same grid.

Tolerances. The trapezoidal Newmark rule (γ = 1/2, β = 1/4) is exact for constant
accelerations, and for a linear ODE in the independent coordinate it *is* the trapezoidal rule,
whose discrete solution is known in closed form (a Cayley transform). Those cases are held to
1e-10 (round-off and the solver tolerances). Everything else is O(h²); each such test states the
leading-order estimate, the error measured at h = DT, and the bound (≈ 2–3× the measurement).
Kinematic quantities fixed by the constraints (0-dof sub-mechanisms, drives, multipliers read
from eq. 5 at the converged state) are exact at every step up to the constraint tolerance.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.optimize
import scipy.special

import tlismni_jax as tj
from tlismni_jax._model.frames import euler_E, euler_rotation
from tlismni_jax._system import kinematics as kin

jax.config.update("jax_enable_x64", True)

G = 9.81
DT = 5e-3
T1 = 1.5  # 300 steps
EXACT = 1e-10  # constant accelerations / linear trapezoid / kinematics / residuals


# ---- small geometry helpers ----------------------------------------------------------------------


def rot(axis, angle):
    """Rotation matrix about `axis` by `angle` (Rodrigues)."""
    n = np.asarray(axis, float)
    n = n / np.linalg.norm(n)
    K = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def hermite_crossings(ts, x, xd):
    """Times where x(t) changes sign, from the cubic Hermite interpolant of (x, ẋ) on each step
    (interpolation error O(h⁴), below the integrator's O(h²))."""
    out = []
    for k in np.nonzero(np.sign(x[:-1]) * np.sign(x[1:]) < 0)[0]:
        h = ts[k + 1] - ts[k]

        def p(s, k=k, h=h):
            h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
            h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
            return h00 * x[k] + h10 * h * xd[k] + h01 * x[k + 1] + h11 * h * xd[k + 1]

        out.append(ts[k] + h * scipy.optimize.brentq(p, 0.0, 1.0, xtol=1e-15))
    return np.array(out)


def period_from_crossings(c):
    """Zero crossings of an oscillation are half a period apart: least-squares slope × 2."""
    assert len(c) >= 3, f"run too short: crossings {c}"
    return 2 * np.polyfit(np.arange(len(c)), c, 1)[0]


def trapezoid_linear(A, z0, h, n):
    """The trapezoidal rule's exact discrete solution of ż = A z: z_{k+1} = (I − hA/2)⁻¹(I + hA/2) z_k.
    (Newmark with γ = 1/2, β = 1/4 on a linear 2nd-order ODE is exactly this rule.)"""
    I = np.eye(len(z0))
    P = np.linalg.solve(I - 0.5 * h * A, I + 0.5 * h * A)
    out = [np.asarray(z0, float)]
    for _ in range(n):
        out.append(P @ out[-1])
    return np.array(out)


def oscillator_A(omega, zeta=0.0):
    return np.array([[0.0, 1.0], [-(omega**2), -2 * zeta * omega]])


# ---- per-body post-processing (NumPy, on a finished solution) ------------------------------------


class Bodies3D:
    """Poses, velocities and energies of the bodies of a 3-D solution."""

    def __init__(self, model, sol):
        self.q, self.qd, self.qdd = np.asarray(sol.q), np.asarray(sol.qd), np.asarray(sol.qdd)
        self.mass = np.asarray(model.bodies.mass)
        self.J = np.asarray(model.bodies.inertia)
        rotm = jax.jit(jax.vmap(euler_rotation))
        Emat = jax.jit(jax.vmap(euler_E))
        nb = len(self.mass)
        self.A = [np.asarray(rotm(self.q[:, 7 * k + 3 : 7 * k + 7])) for k in range(nb)]
        self.E = [np.asarray(Emat(self.q[:, 7 * k + 3 : 7 * k + 7])) for k in range(nb)]

    def R(self, k):
        return self.q[:, 7 * k : 7 * k + 3]

    def v(self, k):
        return self.qd[:, 7 * k : 7 * k + 3]

    def a(self, k):
        return self.qdd[:, 7 * k : 7 * k + 3]

    def omega(self, k):  # global angular velocity ω = 2 E ṗ
        return 2 * np.einsum("sij,sj->si", self.E[k], self.qd[:, 7 * k + 3 : 7 * k + 7])

    def alpha(self, k):  # ω̇ = 2 E p̈ (Ė ṗ = 0 for Euler parameters)
        return 2 * np.einsum("sij,sj->si", self.E[k], self.qdd[:, 7 * k + 3 : 7 * k + 7])

    def J_global(self, k):
        return np.einsum("sij,jk,slk->sil", self.A[k], self.J[k], self.A[k])

    def angular_momentum(self, k):
        return np.einsum("sij,sj->si", self.J_global(k), self.omega(k))

    def kinetic(self, k):
        w = self.omega(k)
        v = self.v(k)
        return 0.5 * self.mass[k] * np.sum(v * v, 1) + 0.5 * np.einsum(
            "si,sij,sj->s", w, self.J_global(k), w
        )

    def gravity_potential(self, k):
        return self.mass[k] * G * self.R(k)[:, 2]

    def angle_about(self, k, n):
        """Rotation angle of body k since t0 about the fixed global axis n (unwrapped), and
        its rate ω·n, for a body that rotates about n only."""
        n = unit(n)
        rel = np.einsum("sij,kj->sik", self.A[k], self.A[k][0])  # A(t) A(0)ᵀ
        u = unit(np.cross(n, [0.3, 0.1, 0.9]) if abs(n[2]) < 0.99 else np.cross(n, [1, 0, 0]))
        ur = rel @ u
        ang = np.arctan2(np.cross(u, ur) @ n, ur @ u)
        return np.unwrap(ang), self.omega(k) @ n


def cg_pendulum_reference(ts, io_over_m, d, theta0=0.0):
    """θ(t) below the horizontal of a physical pendulum released from rest at θ0:
    θ̈ = (g d / (I_O/m)) cos θ, integrated to 1e-12 (DOP853)."""
    k = G * d / io_over_m
    r = scipy.integrate.solve_ivp(lambda t, y: [y[1], k * np.cos(y[0])], (ts[0], ts[-1]),
                                  [theta0, 0.0], method="DOP853", rtol=1e-12, atol=1e-12,
                                  t_eval=ts)  # fmt: skip
    return r.y[0]


# ---- post-processing compiled once per model ------------------------------------------------------


@eqx.filter_jit
def _post(model, sol):
    """Per-constraint residuals at the three levels, the generalized constraint forces
    −C_qᵀλ and the package's own residual/energy summaries."""

    def one(t, q, qd, qdd, lam):
        Cq = kin.constraint_jacobian(model, q, t)
        return dict(
            pos=model.constraints(q, t),
            vel=kin.velocity_residual(model, q, qd, t),
            acc=kin.acceleration_residual(model, q, qd, qdd, t),
            fc=-Cq.T @ lam,
        )

    out = jax.vmap(one)(sol.ts, sol.q, sol.qd, sol.qdd, sol.lam)
    out["summary"] = tj.constraint_residuals(model, sol)
    out["energies"] = tj.energies(model, sol)
    return out


def _run(model):
    sol = tj.simulate(model, tj.TLISMNI(), 0.0, T1, DT, saveat=tj.SaveAt(every=1))
    post = jax.tree.map(np.asarray, _post(model, sol))
    return sol, post


def joint_of(constraint_name):
    return constraint_name.split("[")[0]


# ---- the 3-D zoo -----------------------------------------------------------------------------------

# 3-D pendulum bar: the seed's bar (0.4 × 0.02 × 0.02 m, steel)
BAR = dict(size=(0.4, 0.02, 0.02), density=7800.0)
BAR_L, BAR_H = 0.4, 0.02
BAR_IO_OVER_M = (BAR_L**2 + BAR_H**2) / 12 + (BAR_L / 2) ** 2

SLIDE_AXIS = rot((0, 0, 1), 0.7) @ np.array([math.cos(math.radians(30)), 0, -math.sin(math.radians(30))])
SPIN_OMEGA = 6.0
DIST_L, DIST_THETA0 = 0.25, math.radians(60)
CARDAN_BETA, CARDAN_RATE = math.radians(30), 2.0
DRIVE3_W, DRIVE3_A, DRIVE3_OM = 1.0, 0.3, 4.0
ZDRIVE_A, ZDRIVE_OM = 0.05, 7.0
TORSION_AXIS = unit((1, 1, 1))
TORSION_PERIOD = 0.6
TORSION_ZETA = 0.04
FREE_F1 = np.array([3.0, -2.0, 5.0])
FREE_F2 = np.array([0.0, 4.0, -1.0])
FREE_S = np.array([0.08, 0.0, 0.02])
FREE_V0 = np.array([1.0, 0.0, 2.0])
TORQUE_AXIS = unit((0, 1, 1))
TORQUE_VEC = 0.02 * TORQUE_AXIS + 0.5 * unit(np.cross(TORQUE_AXIS, (1, 0, 0)))  # ⟂ part reacted
SPRING3_AXIS = rot((0, 0, 1), -0.5) @ unit((1, 0, -1))
SPRING3_PERIOD = 0.5
WELD_OMEGA = np.array([1.5, -2.0, 3.0])
WELD_V0 = np.array([0.5, -0.3, 1.0])


def _drive3(t, p):
    return p[0] * t + p[1] * jnp.sin(p[2] * t)


def _zdrive(t, p):
    return p[0] * jnp.sin(p[1] * t)


def _cardan_drive(t, p):
    return p[0] * t


def _const_force(t, q, qd, p):
    return p


def _const_torque(t, q, qd, p):
    return p


def build_zoo3():
    b = tj.ModelBuilder(dim=3, gravity=(0.0, 0.0, -G))
    h = {}
    box = dict(size=(0.2, 0.1, 0.05), density=500.0)
    tilted = rot((1, 0, 0), 0.5) @ rot((0, 1, 0), 0.3)

    # prismatic: a tilted block sliding down an inclined axis through ground
    h["slider"] = b.add_box("slider", **box, position=(0, 0, 0),
                            orientation=rot((0, 0, 1), 0.4) @ rot((1, 0, 0), 0.3))  # fmt: skip
    b.add_prismatic(b.ground, h["slider"], (0, 0, 0), SLIDE_AXIS, name="slider_prismatic")

    # cylindrical: vertical axis through the CG of a box whose principal axes are tilted off it
    h["spinner"] = b.add_box("spinner", size=(0.3, 0.15, 0.08), density=1000.0,
                             position=(2, 0, 0), orientation=tilted,
                             angular_velocity=(0, 0, SPIN_OMEGA))  # fmt: skip
    b.add_cylindrical(b.ground, h["spinner"], (2, 0, 0), (0, 0, 1), name="spinner_cylindrical")

    # revolute pendulum: the seed's bar about the horizontal y axis, released horizontal
    h["rev_bar"] = b.add_box("rev_bar", **BAR, position=(0.2, 4, 0))
    b.add_revolute(b.ground, h["rev_bar"], (0, 4, 0), (0, 1, 0), name="rev_bar_revolute")

    # spherical pendulum: the seed's bar again, on a spherical joint
    h["sph_bar"] = b.add_box("sph_bar", **BAR, position=(0.2, 5, 0))
    b.add_spherical(b.ground, h["sph_bar"], (0, 5, 0), name="sph_bar_spherical")

    # distance constraint: the CG of a small cube held at DIST_L from a ground point
    anchor = np.array([6.0, 0, 0])
    cg = anchor + DIST_L * np.array([math.sin(DIST_THETA0), 0, -math.cos(DIST_THETA0)])
    h["dist"] = b.add_box("dist", size=(0.03, 0.03, 0.03), density=1000.0, position=cg,
                          orientation=tilted)  # fmt: skip
    b.add_distance(b.ground, h["dist"], anchor, cg, name="dist_distance")

    # universal-joint double pendulum (3-D motion)
    o = np.array([8.0, 0, 0])
    d1 = unit((0.3, 0.2, -1.0))
    d2 = unit((-0.2, 0.4, -1.0))
    e1 = o + 0.3 * d1
    A1 = rot(np.cross((0, 0, -1), d1), math.acos(-d1[2]))  # body z ↦ ... (any orientation)
    A2 = rot(np.cross((0, 0, -1), d2), math.acos(-d2[2]))
    h["uj1"] = b.add_box("uj1", size=(0.03, 0.03, 0.3), density=2000.0, position=o + 0.15 * d1,
                         orientation=A1, angular_velocity=(2.0, 0.0, 0.0))  # fmt: skip
    h["uj2"] = b.add_box("uj2", size=(0.03, 0.03, 0.3), density=2000.0, position=e1 + 0.15 * d2,
                         orientation=A2, angular_velocity=(0.0, -3.0, 1.0))  # fmt: skip
    b.add_universal(b.ground, h["uj1"], o, (1, 0, 0), unit(np.cross(d1, (1, 0, 0))),
                    name="uj1_universal")  # fmt: skip
    ax_i2 = unit(np.cross(d1, (0, 1, 0)))
    b.add_universal(h["uj1"], h["uj2"], e1, ax_i2, unit(np.cross(ax_i2, d2)),
                    name="uj2_universal")  # fmt: skip

    # Cardan shaft (0 dof): input shaft along x on a revolute, driven at θ1 = rate·t; output
    # shaft along a2 (angle β) joined by a universal joint at the origin O_c, its far end
    # held by two distance constraints
    oc = np.array([10.0, 0, 0])
    cb, sb = math.cos(CARDAN_BETA), math.sin(CARDAN_BETA)
    a2 = np.array([cb, 0, sb])
    n2 = np.array([-sb, 0, cb])
    h["shaft1"] = b.add_box("shaft1", size=(0.3, 0.03, 0.03), density=1000.0,
                            position=oc - (0.15, 0, 0))  # fmt: skip
    h["shaft2"] = b.add_box("shaft2", size=(0.3, 0.03, 0.03), density=1000.0,
                            position=oc + 0.15 * a2, orientation=np.c_[a2, (0, 1, 0), n2])  # fmt: skip
    b.add_revolute(b.ground, h["shaft1"], oc - (0.15, 0, 0), (1, 0, 0), name="shaft1_revolute")
    b.add_universal(h["shaft1"], h["shaft2"], oc, (0, 1, 0), n2, name="cardan_universal")
    far = oc + 0.3 * a2
    b.add_distance(b.ground, h["shaft2"], far + (0, 0.1, 0), far, name="shaft2_distance_a")
    b.add_distance(b.ground, h["shaft2"], far + 0.1 * n2, far, name="shaft2_distance_b")
    b.add_angle_drive(b.ground, h["shaft1"], (1, 0, 0), _cardan_drive, params=(CARDAN_RATE,),
                      name="shaft1_angle_drive")  # fmt: skip

    # welded pair tumbling freely
    r1, r2 = np.array([12.0, 0, 0]), np.array([12.15, 0.1, 0.05])
    w = WELD_OMEGA
    h["weld1"] = b.add_box("weld1", size=(0.2, 0.1, 0.05), density=800.0, position=r1,
                           orientation=rot((1, 2, 3), 0.4), velocity=WELD_V0,
                           angular_velocity=w)  # fmt: skip
    h["weld2"] = b.add_box("weld2", size=(0.1, 0.3, 0.05), density=1200.0, position=r2,
                           orientation=rot((3, -1, 1), 0.9),
                           velocity=WELD_V0 + np.cross(w, r2 - r1), angular_velocity=w)  # fmt: skip
    b.add_fixed(h["weld1"], h["weld2"], point=(12.1, 0.05, 0.0), name="weld_fixed")

    # 3-D angle drive: bar on a revolute about y at its end, θ = w t + A sin Ωt
    h["drv_bar"] = b.add_box("drv_bar", **BAR, position=(14.2, 0, 0))
    b.add_revolute(b.ground, h["drv_bar"], (14, 0, 0), (0, 1, 0), name="drv_bar_revolute")
    b.add_angle_drive(b.ground, h["drv_bar"], (0, 1, 0), _drive3,
                      params=(DRIVE3_W, DRIVE3_A, DRIVE3_OM), name="drv_bar_angle_drive")  # fmt: skip

    # coordinate drive: a block on a vertical prismatic, z = A sin Ωt
    h["zblock"] = b.add_box("zblock", **box, position=(16, 0, 0))
    b.add_prismatic(b.ground, h["zblock"], (16, 0, 0), (0, 0, 1), name="zblock_prismatic")
    b.add_drive(h["zblock"], "z", _zdrive, params=(ZDRIVE_A, ZDRIVE_OM), name="zblock_drive")

    # rotational spring(-dampers) about a skew axis through the CG (revolute there)
    for name, zeta in (("torsion", 0.0), ("torsion_damped", TORSION_ZETA)):
        pos = (18, 0, 0) if zeta == 0 else (18, 2, 0)
        h[name] = b.add_box(name, size=(0.3, 0.15, 0.08), density=1000.0, position=pos,
                            orientation=tilted, angular_velocity=3.0 * TORSION_AXIS)  # fmt: skip
        b.add_revolute(b.ground, h[name], pos, TORSION_AXIS, name=f"{name}_revolute")
        I_n = TORSION_AXIS @ tilted @ _box_inertia(1000.0, (0.3, 0.15, 0.08)) @ tilted.T @ TORSION_AXIS
        k = I_n * (2 * math.pi / TORSION_PERIOD) ** 2
        c = 2 * zeta * math.sqrt(k * I_n)
        b.add_rotational_spring_damper(b.ground, h[name], k, c, axis=TORSION_AXIS,
                                       name=f"{name}_spring")  # fmt: skip

    # free body: constant force at the CG and another at an offset point
    h["free"] = b.add_box("free", **box, position=(20, 0, 0), velocity=FREE_V0)
    b.add_force(h["free"], _const_force, params=FREE_F1, name="free_force_cg")
    b.add_force(h["free"], _const_force, point=np.array([20, 0, 0]) + FREE_S, params=FREE_F2,
                name="free_force_offset")  # fmt: skip

    # applied torque on a body on a revolute through its CG (skew axis, non-principal)
    h["torqued"] = b.add_box("torqued", size=(0.3, 0.15, 0.08), density=1000.0,
                             position=(22, 0, 0), orientation=tilted)  # fmt: skip
    b.add_revolute(b.ground, h["torqued"], (22, 0, 0), TORQUE_AXIS, name="torqued_revolute")
    b.add_torque(h["torqued"], _const_torque, params=TORQUE_VEC, name="torqued_torque")

    # linear spring along an inclined prismatic, under gravity
    p0 = np.array([24.0, 0, 0])
    h["spring3"] = b.add_box("spring3", **box, position=p0, orientation=tilted)
    b.add_prismatic(b.ground, h["spring3"], p0, SPRING3_AXIS, name="spring3_prismatic")
    m3 = 500.0 * 0.2 * 0.1 * 0.05
    k3 = m3 * (2 * math.pi / SPRING3_PERIOD) ** 2
    b.add_spring_damper(b.ground, h["spring3"], p0 - 0.5 * SPRING3_AXIS, p0, k3, 0.0,
                        rest_length=0.4, name="spring3_spring")  # fmt: skip
    return b.build(), h


def _box_inertia(rho, size):
    a, b_, c = size
    m = rho * a * b_ * c
    return m / 12 * np.diag([b_**2 + c**2, a**2 + c**2, a**2 + b_**2])


EXPECTED_3D = {
    "slider_prismatic": 5,
    "spinner_cylindrical": 4,
    "rev_bar_revolute": 5,
    "sph_bar_spherical": 3,
    "dist_distance": 1,
    "uj1_universal": 4,
    "uj2_universal": 4,
    "shaft1_revolute": 5,
    "cardan_universal": 4,
    "shaft2_distance_a": 1,
    "shaft2_distance_b": 1,
    "shaft1_angle_drive": 1,
    "weld_fixed": 6,
    "drv_bar_revolute": 5,
    "drv_bar_angle_drive": 1,
    "zblock_prismatic": 5,
    "zblock_drive": 1,
    "torsion_revolute": 5,
    "torsion_damped_revolute": 5,
    "torqued_revolute": 5,
    "spring3_prismatic": 5,
}


@pytest.fixture(scope="module")
def zoo3():
    model, h = build_zoo3()
    sol, post = _run(model)
    return SimpleNamespace(model=model, h=h, sol=sol, post=post, B=Bodies3D(model, sol),
                           ts=np.asarray(sol.ts), names=model.constraint_names())  # fmt: skip


# ---- the planar zoo --------------------------------------------------------------------------------

PSLIDE_ANGLE = math.radians(-35)
PDRIVE_OMEGA = 2.0
PSPRING_PERIOD = 0.5
PSPRING_V0 = 0.4
PSPRING_ZETA = 0.05
PTORSION_PERIOD = 0.4
PTORSION_W0 = 2.0
PTORSION_ZETA = 0.03
PTORQUE = 0.3
PFOLLOW_S = np.array([0.1, 0.03])
PFOLLOW_F = np.array([0.5, 2.0])
PBOX = dict(size=(0.2, 0.1), density=500.0)
PBOX_M = 500.0 * 0.2 * 0.1
PBOX_I = PBOX_M / 12 * (0.2**2 + 0.1**2)


def _pdrive(t, p):
    return p[0] * t


def build_zoo2():
    b = tj.ModelBuilder(dim=2, gravity=(0.0, -G))
    h = {}
    # planar prismatic: a block sliding down an incline
    h["pslider"] = b.add_box("pslider", **PBOX, position=(0, 0), orientation=0.3)
    b.add_prismatic(b.ground, h["pslider"], (0, 0), (math.cos(PSLIDE_ANGLE), math.sin(PSLIDE_ANGLE)),
                    name="pslider_prismatic")  # fmt: skip
    # planar pin-joint pendulum: the seed's bar (0.4 × 0.02), pin at one end, horizontal
    h["pbar"] = b.add_box("pbar", size=(BAR_L, BAR_H), density=7800.0, position=(0.2, 2))
    b.add_revolute(b.ground, h["pbar"], (0, 2), name="pbar_revolute")
    # driven bar: pin at the end and φ = ω t
    h["pdrv"] = b.add_box("pdrv", size=(BAR_L, BAR_H), density=7800.0, position=(0.2, 4))
    b.add_revolute(b.ground, h["pdrv"], (0, 4), name="pdrv_revolute")
    b.add_drive(h["pdrv"], "phi", _pdrive, params=(PDRIVE_OMEGA,), name="pdrv_drive")
    # springs on horizontal prismatic joints (undamped / damped)
    k = PBOX_M * (2 * math.pi / PSPRING_PERIOD) ** 2
    for name, zeta, y in (("pspring", 0.0, 6.0), ("pspring_damped", PSPRING_ZETA, 7.0)):
        h[name] = b.add_box(name, **PBOX, position=(0, y), velocity=(PSPRING_V0, 0))
        b.add_prismatic(b.ground, h[name], (0, y), (1, 0), name=f"{name}_prismatic")
        b.add_spring_damper(b.ground, h[name], (-0.5, y), (0, y), k,
                            2 * zeta * math.sqrt(k * PBOX_M), name=f"{name}_spring")  # fmt: skip
    # torsional oscillators: pinned at the CG, rotational spring(-damper) to ground
    kt = PBOX_I * (2 * math.pi / PTORSION_PERIOD) ** 2
    for name, zeta, y in (("ptorsion", 0.0, 8.0), ("ptorsion_damped", PTORSION_ZETA, 9.0)):
        h[name] = b.add_box(name, **PBOX, position=(0, y), orientation=0.2,
                            angular_velocity=PTORSION_W0)  # fmt: skip
        b.add_revolute(b.ground, h[name], (0, y), name=f"{name}_revolute")
        b.add_rotational_spring_damper(b.ground, h[name], kt, 2 * zeta * math.sqrt(kt * PBOX_I),
                                       name=f"{name}_spring")  # fmt: skip
    # constant torque on a body pinned at its CG
    h["ptorque"] = b.add_box("ptorque", **PBOX, position=(0, 10), orientation=-0.4)
    b.add_revolute(b.ground, h["ptorque"], (0, 10), name="ptorque_revolute")
    b.add_torque(h["ptorque"], lambda t, q, qd, p: p[0], params=(PTORQUE,), name="ptorque_torque")
    # follower force (body-fixed direction) at an offset point of a body pinned at its CG
    h["pfollow"] = b.add_box("pfollow", **PBOX, position=(0, 12))
    b.add_revolute(b.ground, h["pfollow"], (0, 12), name="pfollow_revolute")
    i_phi = 3 * h["pfollow"] + 2

    def follower(t, q, qd, p):
        c, s = jnp.cos(q[i_phi]), jnp.sin(q[i_phi])
        return jnp.stack([c * p[0] - s * p[1], s * p[0] + c * p[1]])

    b.add_force(h["pfollow"], follower, point=np.array([0, 12]) + PFOLLOW_S, params=PFOLLOW_F,
                name="pfollow_force")  # fmt: skip
    # planar distance pendulum (point mass)
    anchor = np.array([0.0, 14.0])
    cg = anchor + DIST_L * np.array([math.sin(DIST_THETA0), -math.cos(DIST_THETA0)])
    h["pdist"] = b.add_box("pdist", size=(0.03, 0.03), density=1000.0, position=cg,
                           orientation=0.7)  # fmt: skip
    b.add_distance(b.ground, h["pdist"], anchor, cg, name="pdist_distance")
    # free body with a constant force at its CG
    h["pfree"] = b.add_box("pfree", **PBOX, position=(0, 16), velocity=(0.3, 1.0),
                           angular_velocity=1.5)  # fmt: skip
    b.add_force(h["pfree"], _const_force, params=(2.0, -0.5), name="pfree_force")
    return b.build(), h


EXPECTED_2D = {
    "pslider_prismatic": 2,
    "pbar_revolute": 2,
    "pdrv_revolute": 2,
    "pdrv_drive": 1,
    "pspring_prismatic": 2,
    "pspring_damped_prismatic": 2,
    "ptorsion_revolute": 2,
    "ptorsion_damped_revolute": 2,
    "ptorque_revolute": 2,
    "pfollow_revolute": 2,
    "pdist_distance": 1,
}


@pytest.fixture(scope="module")
def zoo2():
    model, h = build_zoo2()
    sol, post = _run(model)
    return SimpleNamespace(model=model, h=h, sol=sol, post=post, ts=np.asarray(sol.ts),
                           q=np.asarray(sol.q), qd=np.asarray(sol.qd), qdd=np.asarray(sol.qdd),
                           lam=np.asarray(sol.lam), names=model.constraint_names())  # fmt: skip


@pytest.fixture(scope="module")
def scene():
    model = tj.scenes.rigid_pendulum()
    sol, post = _run(model)
    return SimpleNamespace(model=model, sol=sol, post=post, ts=np.asarray(sol.ts),
                           q=np.asarray(sol.q))  # fmt: skip
