"""Every joint type and force element against a closed-form answer.

To keep compilation (the dominant cost on CPU: ~3 s per joint/force group in 3-D) small, the
mechanisms are gathered into two models, a 3-D "zoo" and a planar one, whose sub-mechanisms
share no joint or force: M is block diagonal and C_q has one block per sub-mechanism, so each
moves as it would alone (the outer loop's convergence test is global, which only makes each
block converge at least as tightly). Each zoo, and the seed's `rigid_pendulum` scene, is
simulated once (module-scoped fixtures) with `tj.TLISMNI()` (trapezoidal Newmark) on the
common grid h = DT = 1e-2 on [0, T1 = 1.5 s]: the default solver for the planar zoo and the
scene, and for the 3-D zoo its fixed-point outer loop (`outer=tj.FixedPoint()`). The default
picks Newton's outer loop for the 3-D zoo (estimated contraction 0.36), whose program costs
2.3× the fixed point's to compile and run once (95 s against 41 s of CPU on the 2-core test
machine, 3 against 5.7 outer iterations per step); both solve eq. 8 to the same outer
tolerance, and what they compute here is what these tests check: the joints and forces, not
the outer loop (tests/test_outer_loop.py, tests/test_outer_choice.py). The zoos are built with
`project=False` (their initial states are consistent by construction, except the universal
double pendulum's velocities, which `simulate` projects); the closed forms start from sol.q[0].

Tolerances. The trapezoidal rule is exact for constant accelerations (held to 1e-10, scaled
by the size of the quantity where it is large), and for a linear ODE in the independent coordinate
Newmark (γ = 1/2, β = 1/4) *is* the trapezoidal rule, whose discrete solution is known in
closed form (held to 1e-7 of the amplitude: the outer-loop tolerance 1e-8 on q̈ sets the
floor). Kinematic quantities fixed by the constraints (0-dof sub-mechanisms, drives) and
multipliers read from eq. 5 at a converged state are exact at every step (1e-9 relative).
Everything else is O(h²): each such test states the leading-order estimate where there is one,
the error measured at h = 1e-2 (and at h = 5e-3 when the test was written: the ratios are
3.9–4.3, i.e. second order), and a bound of 1.5–2.5× the measurement.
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
import scipy.special

import tlismni_jax as tj
from tlismni_jax._model.frames import euler_E, euler_rotation
from tlismni_jax._system import kinematics as kin

jax.config.update("jax_enable_x64", True)

G = 9.81
DT = 1e-2
T1 = 1.5  # 150 steps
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


hermite_crossings = tj.zero_crossings  # cubic Hermite interpolant of (x, ẋ) per step


def period_from_crossings(c):
    """Zero crossings of an oscillation are half a period apart: least-squares slope × 2."""
    assert len(c) >= 3, f"run too short: crossings {c}"
    return 2 * np.polyfit(np.arange(len(c)), c, 1)[0]


def trapezoid_linear(A, z0, ts):
    """The trapezoidal rule's exact discrete solution of ż = A z on the grid ts:
    z_{k+1} = (I − h_k A/2)⁻¹ (I + h_k A/2) z_k. Newmark with γ = 1/2, β = 1/4 applied to a
    linear 2nd-order ODE is exactly this rule (x_{k+1} = x_k + h(ẋ_k + ẋ_{k+1})/2)."""
    I = np.eye(len(z0))
    out = [np.asarray(z0, float)]
    for h in np.diff(ts):
        out.append(np.linalg.solve(I - 0.5 * h * A, (I + 0.5 * h * A) @ out[-1]))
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
    r = scipy.integrate.solve_ivp(
        lambda t, y: [y[1], k * np.cos(y[0])],
        (ts[0], ts[-1]),
        [theta0, 0.0],
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        t_eval=ts,
    )
    return r.y[0]


# ---- post-processing compiled once per model -----------------------------------------------------


@eqx.filter_jit
def _post(model, sol, summary: bool):
    """Per-constraint residuals at the three levels (C, C_q q̇ + C_t, C_q q̈ − Q_d), the
    generalized constraint forces −C_qᵀλ, `tj.energies` and (`summary`) the package's
    `tj.constraint_residuals`."""

    def one(t, q, qd, qdd, lam):
        C, Cq = kin.constraints_and_jacobian(model, q, t)
        return dict(
            pos=C,
            vel=kin.velocity_residual(model, q, qd, t),
            acc=Cq @ qdd - kin.acceleration_rhs(model, q, qd, t),
            fc=-Cq.T @ lam,
        )

    out = jax.jit(jax.vmap(one))(sol.ts, sol.q, sol.qd, sol.qdd, sol.lam)  # one program
    out["energies"] = tj.energies(model, sol)
    if summary:
        out["summary"] = tj.constraint_residuals(model, sol)
    return out


def _run(model, summary=False, solver=tj.TLISMNI()):
    sol = tj.simulate(model, solver, 0.0, T1, DT, saveat=tj.SaveAt(steps=1))
    post = jax.tree.map(np.asarray, _post(model, sol, summary))
    return sol, post


def joint_of(constraint_name):
    return constraint_name.split("[")[0]


# ---- the 3-D zoo ---------------------------------------------------------------------------------

# 3-D pendulum bar: the seed's bar (0.4 × 0.02 × 0.02 m, steel)
BAR = dict(size=(0.4, 0.02, 0.02), density=7800.0)
BAR_L, BAR_H = 0.4, 0.02
BAR_IO_OVER_M = (BAR_L**2 + BAR_H**2) / 12 + (BAR_L / 2) ** 2

SLIDE_AXIS = rot((0, 0, 1), 0.7) @ np.array(
    [math.cos(math.radians(30)), 0, -math.sin(math.radians(30))]
)
SPIN_OMEGA = 6.0
DIST_L, DIST_THETA0 = 0.25, math.radians(60)
CARDAN_BETA, CARDAN_RATE = math.radians(30), 2.0
CARDAN_SHAFT2 = (0.3, 0.2, 0.2)  # a heavy output shaft (flywheel) for a sizeable drive torque
TORSION_AXIS = unit((1, 1, 1))
TORSION_PERIOD = 0.6
TORSION_ZETA = 0.04
FREE_F = np.array([3.0, 2.0, 4.0])
FREE_S = np.array([0.08, 0.0, 0.02])
FREE_V0 = np.array([1.0, 0.0, 2.0])
TORQUE_AXIS = unit((0, 1, 1))
TORQUE_VEC = 0.02 * TORQUE_AXIS + 0.5 * unit(np.cross(TORQUE_AXIS, (1, 0, 0)))  # ⟂ part reacted
UJ_D1, UJ_D2 = unit((0.3, 0.2, -1.0)), unit((-0.2, 0.4, -1.0))  # the bars' initial directions
WELD_OMEGA = np.array([1.5, -2.0, 3.0])
WELD_V0 = np.array([0.5, -0.3, 1.0])


def _ramp(t, p):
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
    h["slider"] = b.add_box(
        "slider", **box, position=(0, 0, 0), orientation=rot((0, 0, 1), 0.4) @ rot((1, 0, 0), 0.3)
    )
    b.add_prismatic(b.ground, h["slider"], (0, 0, 0), SLIDE_AXIS, name="slider_prismatic")

    # cylindrical: vertical axis through the CG of a box whose principal axes are tilted off it
    h["spinner"] = b.add_box(
        "spinner",
        size=(0.3, 0.15, 0.08),
        density=1000.0,
        position=(2, 0, 0),
        orientation=tilted,
        angular_velocity=(0, 0, SPIN_OMEGA),
    )
    b.add_cylindrical(b.ground, h["spinner"], (2, 0, 0), (0, 0, 1), name="spinner_cylindrical")

    # revolute pendulum: the seed's bar about the horizontal y axis, released horizontal
    h["rev_bar"] = b.add_box("rev_bar", **BAR, position=(0.2, 4, 0))
    b.add_revolute(b.ground, h["rev_bar"], (0, 4, 0), (0, 1, 0), name="rev_bar_revolute")

    # distance constraint: the CG of a small cube held at DIST_L from a ground point
    anchor = np.array([6.0, 0, 0])
    cg = anchor + DIST_L * np.array([math.sin(DIST_THETA0), 0, -math.cos(DIST_THETA0)])
    h["dist"] = b.add_box(
        "dist", size=(0.03, 0.03, 0.03), density=1000.0, position=cg, orientation=tilted
    )
    b.add_distance(b.ground, h["dist"], anchor, cg, name="dist_distance")

    # universal-joint double pendulum (3-D motion)
    o = np.array([8.0, 0, 0])
    d1, d2 = UJ_D1, UJ_D2
    e1 = o + 0.3 * d1
    A1 = rot(np.cross((0, 0, -1), d1), math.acos(-d1[2]))  # body −z along the bar, d1
    A2 = rot(np.cross((0, 0, -1), d2), math.acos(-d2[2]))
    h["uj1"] = b.add_box(
        "uj1",
        size=(0.03, 0.03, 0.3),
        density=2000.0,
        position=o + 0.15 * d1,
        orientation=A1,
        angular_velocity=(2.0, 0.0, 0.0),
    )
    h["uj2"] = b.add_box(
        "uj2",
        size=(0.03, 0.03, 0.3),
        density=2000.0,
        position=e1 + 0.15 * d2,
        orientation=A2,
        angular_velocity=(0.0, -3.0, 1.0),
    )
    b.add_universal(
        b.ground, h["uj1"], o, (1, 0, 0), unit(np.cross(d1, (1, 0, 0))), name="uj1_universal"
    )
    ax_i2 = unit(np.cross(d1, (0, 1, 0)))
    b.add_universal(h["uj1"], h["uj2"], e1, ax_i2, unit(np.cross(ax_i2, d2)), name="uj2_universal")

    # Cardan shaft (0 dof): input shaft along x on a revolute, driven at θ1 = rate·t; output
    # shaft along a2 (angle β) joined by a universal joint at the origin O_c, its far end
    # held by two distance constraints
    oc = np.array([10.0, 0, 0])
    cb, sb = math.cos(CARDAN_BETA), math.sin(CARDAN_BETA)
    a2 = np.array([cb, 0, sb])
    n2 = np.array([-sb, 0, cb])
    h["shaft1"] = b.add_box(
        "shaft1", size=(0.3, 0.03, 0.03), density=1000.0, position=oc - (0.15, 0, 0)
    )
    h["shaft2"] = b.add_box(
        "shaft2",
        size=CARDAN_SHAFT2,
        density=1000.0,
        position=oc + 0.15 * a2,
        orientation=np.c_[a2, (0, 1, 0), n2],
    )
    b.add_revolute(b.ground, h["shaft1"], oc - (0.15, 0, 0), (1, 0, 0), name="shaft1_revolute")
    b.add_universal(h["shaft1"], h["shaft2"], oc, (0, 1, 0), n2, name="cardan_universal")
    far = oc + 0.3 * a2
    b.add_distance(b.ground, h["shaft2"], far + (0, 0.1, 0), far, name="shaft2_distance_a")
    b.add_distance(b.ground, h["shaft2"], far + 0.1 * n2, far, name="shaft2_distance_b")
    b.add_angle_drive(
        b.ground, h["shaft1"], (1, 0, 0), _ramp, params=(CARDAN_RATE,), name="shaft1_angle_drive"
    )

    # welded pair tumbling freely
    r1, r2 = np.array([12.0, 0, 0]), np.array([12.15, 0.1, 0.05])
    w = WELD_OMEGA
    h["weld1"] = b.add_box(
        "weld1",
        size=(0.2, 0.1, 0.05),
        density=800.0,
        position=r1,
        orientation=rot((1, 2, 3), 0.4),
        velocity=WELD_V0,
        angular_velocity=w,
    )
    h["weld2"] = b.add_box(
        "weld2",
        size=(0.1, 0.3, 0.05),
        density=1200.0,
        position=r2,
        orientation=rot((3, -1, 1), 0.9),
        velocity=WELD_V0 + np.cross(w, r2 - r1),
        angular_velocity=w,
    )
    b.add_fixed(h["weld1"], h["weld2"], point=(12.1, 0.05, 0.0), name="weld_fixed")

    # rotational spring(-dampers) about a skew axis through the CG (revolute there)
    for name, zeta in (("torsion", 0.0), ("torsion_damped", TORSION_ZETA)):
        pos = (18, 0, 0) if zeta == 0 else (18, 2, 0)
        h[name] = b.add_box(
            name,
            size=(0.3, 0.15, 0.08),
            density=1000.0,
            position=pos,
            orientation=tilted,
            angular_velocity=3.0 * TORSION_AXIS,
        )
        b.add_revolute(b.ground, h[name], pos, TORSION_AXIS, name=f"{name}_revolute")
        I_n = (
            TORSION_AXIS
            @ tilted
            @ _box_inertia(1000.0, (0.3, 0.15, 0.08))
            @ tilted.T
            @ TORSION_AXIS
        )
        k = I_n * (2 * math.pi / TORSION_PERIOD) ** 2
        c = 2 * zeta * math.sqrt(k * I_n)
        b.add_rotational_spring_damper(
            b.ground, h[name], k, c, axis=TORSION_AXIS, name=f"{name}_spring"
        )

    # free body: a constant force at an offset point
    h["free"] = b.add_box("free", **box, position=(20, 0, 0), velocity=FREE_V0)
    b.add_force(
        h["free"],
        _const_force,
        point=np.array([20, 0, 0]) + FREE_S,
        params=FREE_F,
        name="free_force_offset",
    )

    # applied torque on a body on a revolute through its CG (skew axis, non-principal)
    h["torqued"] = b.add_box(
        "torqued", size=(0.3, 0.15, 0.08), density=1000.0, position=(22, 0, 0), orientation=tilted
    )
    b.add_revolute(b.ground, h["torqued"], (22, 0, 0), TORQUE_AXIS, name="torqued_revolute")
    b.add_torque(h["torqued"], _const_torque, params=TORQUE_VEC, name="torqued_torque")

    return b.build(project=False), h


def _box_inertia(rho, size):
    a, b_, c = size
    m = rho * a * b_ * c
    return m / 12 * np.diag([b_**2 + c**2, a**2 + c**2, a**2 + b_**2])


EXPECTED_3D = {
    "slider_prismatic": 5,
    "spinner_cylindrical": 4,
    "rev_bar_revolute": 5,
    "dist_distance": 1,
    "uj1_universal": 4,
    "uj2_universal": 4,
    "shaft1_revolute": 5,
    "cardan_universal": 4,
    "shaft2_distance_a": 1,
    "shaft2_distance_b": 1,
    "shaft1_angle_drive": 1,
    "weld_fixed": 6,
    "torsion_revolute": 5,
    "torsion_damped_revolute": 5,
    "torqued_revolute": 5,
}


@pytest.fixture(scope="module")
def zoo3_model():
    return build_zoo3()


@pytest.fixture(scope="module")
def zoo3(zoo3_model):
    model, h = zoo3_model
    sol, post = _run(model, solver=tj.TLISMNI(outer=tj.FixedPoint()))  # see the docstring
    return SimpleNamespace(
        model=model,
        h=h,
        sol=sol,
        post=post,
        B=Bodies3D(model, sol),
        ts=np.asarray(sol.ts),
        names=model.constraint_names(),
    )


# ---- the planar zoo ------------------------------------------------------------------------------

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



# The zoo's user functions, defined once: a rebuilt zoo (tests/test_patterns.py builds them
# again) then reuses the compiled programs, where a fresh function would compile anew.
def _constant_torque(t, q, qd, p):
    return p[0]


_FOLLOWERS: dict = {}


def _follower(i_phi):
    """A force of body-fixed components p rotated by the angle q[i_phi] (one function per
    index, the same object on every build)."""
    if i_phi not in _FOLLOWERS:
        def follower(t, q, qd, p):
            c, s = jnp.cos(q[i_phi]), jnp.sin(q[i_phi])
            return jnp.stack([c * p[0] - s * p[1], s * p[0] + c * p[1]])

        _FOLLOWERS[i_phi] = follower
    return _FOLLOWERS[i_phi]


def build_zoo2():
    b = tj.ModelBuilder(dim=2, gravity=(0.0, -G))
    h = {}
    # planar prismatic: a block sliding down an incline
    h["pslider"] = b.add_box("pslider", **PBOX, position=(0, 0), orientation=0.3)
    b.add_prismatic(
        b.ground,
        h["pslider"],
        (0, 0),
        (math.cos(PSLIDE_ANGLE), math.sin(PSLIDE_ANGLE)),
        name="pslider_prismatic",
    )
    # planar pin-joint pendulum: the seed's bar (0.4 × 0.02), pin at one end, horizontal
    h["pbar"] = b.add_box("pbar", size=(BAR_L, BAR_H), density=7800.0, position=(0.2, 2))
    b.add_revolute(b.ground, h["pbar"], (0, 2), name="pbar_revolute")
    # driven bar: pin at the end and φ = ω t
    h["pdrv"] = b.add_box("pdrv", size=(BAR_L, BAR_H), density=7800.0, position=(0.2, 4))
    b.add_revolute(b.ground, h["pdrv"], (0, 4), name="pdrv_revolute")
    b.add_drive(h["pdrv"], "phi", _ramp, params=(PDRIVE_OMEGA,), name="pdrv_drive")
    # springs on horizontal prismatic joints (undamped / damped)
    k = PBOX_M * (2 * math.pi / PSPRING_PERIOD) ** 2
    for name, zeta, y in (("pspring", 0.0, 6.0), ("pspring_damped", PSPRING_ZETA, 7.0)):
        h[name] = b.add_box(name, **PBOX, position=(0, y), velocity=(PSPRING_V0, 0))
        b.add_prismatic(b.ground, h[name], (0, y), (1, 0), name=f"{name}_prismatic")
        b.add_spring_damper(
            b.ground,
            h[name],
            (-0.5, y),
            (0, y),
            k,
            2 * zeta * math.sqrt(k * PBOX_M),
            name=f"{name}_spring",
        )
    # torsional oscillators: pinned at the CG, rotational spring(-damper) to ground
    kt = PBOX_I * (2 * math.pi / PTORSION_PERIOD) ** 2
    for name, zeta, y in (("ptorsion", 0.0, 8.0), ("ptorsion_damped", PTORSION_ZETA, 9.0)):
        h[name] = b.add_box(
            name, **PBOX, position=(0, y), orientation=0.2, angular_velocity=PTORSION_W0
        )
        b.add_revolute(b.ground, h[name], (0, y), name=f"{name}_revolute")
        b.add_rotational_spring_damper(
            b.ground, h[name], kt, 2 * zeta * math.sqrt(kt * PBOX_I), name=f"{name}_spring"
        )
    # constant torque on a body pinned at its CG
    h["ptorque"] = b.add_box("ptorque", **PBOX, position=(0, 10), orientation=-0.4)
    b.add_revolute(b.ground, h["ptorque"], (0, 10), name="ptorque_revolute")
    b.add_torque(h["ptorque"], _constant_torque, params=(PTORQUE,), name="ptorque_torque")
    # follower force (body-fixed direction) at an offset point of a body pinned at its CG
    h["pfollow"] = b.add_box("pfollow", **PBOX, position=(0, 12))
    b.add_revolute(b.ground, h["pfollow"], (0, 12), name="pfollow_revolute")
    b.add_force(
        h["pfollow"],
        _follower(3 * h["pfollow"] + 2),
        point=np.array([0, 12]) + PFOLLOW_S,
        params=PFOLLOW_F,
        name="pfollow_force",
    )
    # planar distance pendulum (point mass)
    anchor = np.array([0.0, 14.0])
    cg = anchor + DIST_L * np.array([math.sin(DIST_THETA0), -math.cos(DIST_THETA0)])
    h["pdist"] = b.add_box("pdist", size=(0.03, 0.03), density=1000.0, position=cg, orientation=0.7)
    b.add_distance(b.ground, h["pdist"], anchor, cg, name="pdist_distance")
    # free body with a constant force at its CG
    h["pfree"] = b.add_box(
        "pfree", **PBOX, position=(0, 16), velocity=(0.3, 1.0), angular_velocity=1.5
    )
    b.add_force(h["pfree"], _const_force, params=(2.0, -0.5), name="pfree_force")
    return b.build(project=False), h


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
def zoo2_model():
    return build_zoo2()


@pytest.fixture(scope="module")
def zoo2(zoo2_model):
    model, h = zoo2_model
    sol, post = _run(model)
    return SimpleNamespace(
        model=model,
        h=h,
        sol=sol,
        post=post,
        ts=np.asarray(sol.ts),
        q=np.asarray(sol.q),
        qd=np.asarray(sol.qd),
        qdd=np.asarray(sol.qdd),
        lam=np.asarray(sol.lam),
        names=model.constraint_names(),
    )


@pytest.fixture(scope="module")
def scene():
    model = tj.scenes.rigid_pendulum()
    sol, post = _run(model, summary=True)
    return SimpleNamespace(
        model=model,
        sol=sol,
        post=post,
        ts=np.asarray(sol.ts),
        q=np.asarray(sol.q),
        names=model.constraint_names(),
    )


# ---- shared checks -------------------------------------------------------------------------------


def hermite_eval(ts, x, xd, t):
    """Cubic Hermite interpolant of (x, ẋ) at the times t."""
    k = np.clip(np.searchsorted(ts, t) - 1, 0, len(ts) - 2)
    h = ts[k + 1] - ts[k]
    s = (t - ts[k]) / h
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * x[k] + h10 * h * xd[k] + h01 * x[k + 1] + h11 * h * xd[k + 1]


def log_decrement_zeta(ts, x, xd, xdd):
    """ζ from the ratio of successive maxima of x (ẋ = 0 downward crossings, one damped
    period T_d apart): x_{k+1}/x_k = exp(−2πζ/√(1−ζ²))."""
    peaks = [t for t in hermite_crossings(ts, xd, xdd) if hermite_eval(ts, xd, xdd, t + 1e-6) < 0]
    assert len(peaks) >= 2, "run too short to see two maxima"
    xp = hermite_eval(ts, x, xd, np.array(peaks))
    delta = np.log(xp[0] / xp[1])
    return delta / math.sqrt(4 * math.pi**2 + delta**2), np.diff(peaks)


def _residuals_by_joint(z):
    """max over the run of |C|, |C_q q̇ + C_t|, |C_q q̈ − Q_d| per joint (constraint group)."""
    out = {}
    for c, name in enumerate(z.names):
        key = joint_of(name)
        prev = out.get(key, (0.0, 0.0, 0.0))
        cur = tuple(float(np.abs(z.post[lvl][:, c]).max()) for lvl in ("pos", "vel", "acc"))
        out[key] = tuple(max(a, b) for a, b in zip(prev, cur))
    return out


def _lam(z, name):
    return np.asarray(z.sol.lam)[:, z.names.index(name)]


def _counts(names):
    out = {}
    for n in names:
        out[joint_of(n)] = out.get(joint_of(n), 0) + 1
    return out


# ---- constraint counts and residuals -------------------------------------------------------------


def test_constraint_counts_3d(zoo3_model):
    """Equations per joint: revolute 5, prismatic 5, cylindrical 4, universal 4, fixed 6,
    distance 1, angle drive 1, plus one Euler-parameter normalization per body (the spherical
    joint's 3 are checked on the scene)."""
    model, h = zoo3_model
    counts = _counts(model.constraint_names())
    nb = len(h)
    expected = dict(EXPECTED_3D, **{f"normalization({n})": 1 for n in h})
    assert counts == expected
    assert model.n_coordinates == 7 * nb
    assert model.n_constraints == sum(expected.values()) == 70
    # dof by hand: slider 1, spinner 2, revolute bar 1, distance 5, universal double
    # pendulum 4, Cardan 0, weld 6, torsion 1+1, free body 6, torqued 1
    assert model.n_dof == 28


def test_constraint_counts_2d(zoo2_model):
    """Planar: pin (revolute) 2, prismatic 2, distance 1, coordinate drive 1, no
    normalizations."""
    model, h = zoo2_model
    assert _counts(model.constraint_names()) == EXPECTED_2D
    assert model.n_coordinates == 3 * len(h)
    assert model.n_constraints == sum(EXPECTED_2D.values()) == 20
    # pslider 1, pbar 1, pdrv 0, springs 1+1, torsion 1+1, ptorque 1, pfollow 1, pdist 2, pfree 3
    assert model.n_dof == 13


@pytest.mark.parametrize("zoo", ["zoo3", "zoo2", "scene"])
def test_residuals_all_levels_per_joint(zoo, request):
    """Every joint's constraints hold at position, velocity and acceleration level at every
    saved step to 1e-10 (the inner tolerance is 1e-12; eqs. 3 and 4 are solved exactly)."""
    z = request.getfixturevalue(zoo)
    per_joint = _residuals_by_joint(z)
    bad = {k: v for k, v in per_joint.items() if max(v) > EXACT}
    print(zoo, "worst (pos, vel, acc):", max(max(v) for v in per_joint.values()))
    assert not bad, bad
    if "summary" in z.post:  # the package's own summary is the ∞-norm of the same residuals
        for level, key in (("position", "pos"), ("velocity", "vel"), ("acceleration", "acc")):
            ours = np.abs(z.post[key]).max(axis=1)
            assert np.allclose(z.post["summary"][level], ours, rtol=1e-6, atol=1e-15), level


# ---- prismatic -----------------------------------------------------------------------------------


def test_prismatic_3d_incline(zoo3):
    """A block on a frictionless inclined prismatic joint: s = ½ g sin30° t² along the axis
    (constant acceleration: Newmark is exact), no motion across it, orientation fixed, and the
    joint's force on the block is m(a − g) (C_qᵀλ read against Newton's law)."""
    z, k = zoo3, zoo3.h["slider"]
    R, A = z.B.R(k), z.B.A[k]
    d = R - R[0]
    s = d @ SLIDE_AXIS
    s_exact = 0.5 * G * math.sin(math.radians(30)) * z.ts**2
    err = np.abs(s - s_exact).max()
    perp = np.abs(d - s[:, None] * SLIDE_AXIS).max()
    print(f"prismatic 3-D: |s - s_exact| {err:.2e}, off-axis {perp:.2e}")
    assert err <= EXACT * max(1.0, s_exact[-1])
    assert perp <= EXACT
    assert np.abs(A - A[0]).max() <= EXACT
    m = z.B.mass[k]
    a_exact = G * math.sin(math.radians(30)) * SLIDE_AXIS
    f_exact = m * (a_exact - np.array([0, 0, -G]))
    f = z.post["fc"][:, 7 * k : 7 * k + 3]
    assert np.abs(f - f_exact).max() <= 1e-9 * m * G
    # the reaction is normal to the axis, of size m g cos30°
    assert np.abs(f @ SLIDE_AXIS).max() <= 1e-9 * m * G
    assert np.allclose(np.linalg.norm(f, axis=1), m * G * math.cos(math.radians(30)), rtol=1e-10)


def test_prismatic_planar_incline(zoo2):
    """The same slide in the plane (35° incline): s = ½ g sin35° t² exact, φ fixed, joint
    force m(a − g) and no couple about the CG."""
    z, k = zoo2, zoo2.h["pslider"]
    axis = np.array([math.cos(PSLIDE_ANGLE), math.sin(PSLIDE_ANGLE)])
    R = z.q[:, 3 * k : 3 * k + 2]
    s = (R - R[0]) @ axis
    s_exact = 0.5 * G * math.sin(-PSLIDE_ANGLE) * z.ts**2
    err = np.abs(s - s_exact).max()
    print(f"prismatic planar: |s - s_exact| {err:.2e}")
    assert err <= EXACT * max(1.0, s_exact[-1])
    assert np.abs((R - R[0]) @ np.array([-axis[1], axis[0]])).max() <= EXACT
    assert np.abs(z.q[:, 3 * k + 2] - 0.3).max() <= EXACT
    f = z.post["fc"][:, 3 * k : 3 * k + 3]
    f_exact = PBOX_M * (G * math.sin(-PSLIDE_ANGLE) * axis - np.array([0, -G]))
    assert np.abs(f[:, :2] - f_exact).max() <= 1e-9 * PBOX_M * G
    assert np.abs(f[:, 2]).max() <= 1e-9 * PBOX_M * G


# ---- cylindrical ---------------------------------------------------------------------------------


def test_cylindrical_fall_and_spin(zoo3):
    """A box on a vertical cylindrical joint through its CG (joint axis not a principal axis),
    spinning at ω about it under gravity along it: z = −½ g t² exactly (constant
    acceleration), x, y fixed, ω ∥ axis (velocity constraint), and no axial torque, so the
    spin rate stays ω. The spin is carried by Euler parameters, e.g. e3 = sin(ψ/2) n_z, a
    harmonic oscillator of frequency ω/2 integrated by the trapezoidal rule: its amplitude (so
    the rate ω = 2|ṗ|) is conserved exactly, its phase lags by (ω/2) t ((ω/2)h)²/12, i.e. the
    spin angle by ω t (ωh)²/48 = 6.75e-4 rad at t = 1.5 s (measured: 6.75e-4; 1.69e-4 at
    h = 5e-3)."""
    z, k = zoo3, zoo3.h["spinner"]
    R = z.B.R(k)
    z_err = np.abs(R[:, 2] - (R[0, 2] - 0.5 * G * z.ts**2)).max()
    assert z_err <= EXACT * 11  # it falls 11 m
    assert np.abs(R[:, :2] - R[0, :2]).max() <= EXACT
    w = z.B.omega(k)
    assert np.abs(w[:, :2]).max() <= EXACT
    rate_err = np.abs(w[:, 2] - SPIN_OMEGA).max()
    ang, _ = z.B.angle_about(k, (0, 0, 1))
    ang_err = np.abs(ang - SPIN_OMEGA * z.ts).max()
    print(f"cylindrical: z {z_err:.2e}, spin rate {rate_err:.2e} rad/s, angle {ang_err:.2e} rad")
    assert rate_err <= 1e-7 * SPIN_OMEGA  # measured 1.2e-8 rad/s: outer-loop tolerance
    estimate = SPIN_OMEGA * T1 * (SPIN_OMEGA * DT) ** 2 / 48
    assert 0.5 * estimate <= ang_err <= 1.5 * estimate


# ---- revolute (3-D and planar) and spherical pendulums -------------------------------------------


def test_pendulums_revolute_3d_planar_and_spherical_scene(zoo3, zoo2, scene):
    """The seed's bar released horizontal from rest on a 3-D revolute joint, a planar pin
    joint and a spherical joint (the `rigid_pendulum` scene): all three are the same
    physical pendulum, θ̈ = (g d/(I_O/m)) cos θ, so each CG height below its pivot must follow
    −d sin θ(t) of the reference ODE (DOP853, 1e-12) to O(h²), and the period
    4√(I_O/(m g d)) K(1/2) to O(h²)."""
    d = BAR_L / 2
    ts = zoo3.ts
    ref = -d * np.sin(cg_pendulum_reference(ts, BAR_IO_OVER_M, d))
    heights = {
        "revolute 3-D": zoo3.B.R(zoo3.h["rev_bar"])[:, 2],
        "scene": scene.q[:, 2],
        "planar pin": zoo2.q[:, 3 * zoo2.h["pbar"] + 1] - 2.0,
    }
    errs = {k: np.abs(v - ref).max() for k, v in heights.items()}
    print("pendulum CG height vs reference ODE:", {k: f"{v:.2e}" for k, v in errs.items()})
    # O(h²), set by the fastest part of the swing (ω ≈ 7 rad/s at the bottom): measured
    # 6.0e-4 m (0.3% of d) for both 3-D models, whose independent coordinate is an Euler
    # parameter, and 2.9e-4 m for the planar pin, which integrates φ itself (at h = 5e-3:
    # 1.40e-4 and 7.3e-5 m, ratios 4.3 and 4.0)
    bounds = {"revolute 3-D": 1.2e-3, "scene": 1.2e-3, "planar pin": 6e-4}
    for k, e in errs.items():
        assert e <= bounds[k], (k, e)
    # the 3-D revolute and spherical formulations reduce to the same independent-coordinate
    # ODE: they agree to round-off (measured 5.6e-10 m)
    assert np.abs(heights["scene"] - heights["revolute 3-D"]).max() <= 1e-9
    # 3-D vs planar differ by the difference of their O(h²) errors (measured 3.1e-4 m)
    assert np.abs(heights["planar pin"] - heights["revolute 3-D"]).max() <= 6e-4
    # a spherical pendulum released in a plane stays in it
    assert np.abs(scene.q[:, 1]).max() <= EXACT
    # the scene's constraints: one normalization and the spherical joint's three equations
    assert scene.model.n_constraints == 4 and scene.model.n_dof == 3
    assert _counts(scene.names) == {"normalization(bar)": 1, "pivot": 3}
    T_exact = tj.scenes.rigid_pendulum_period(length=BAR_L, height=BAR_H, g=G)
    xs = {
        "revolute 3-D": (zoo3.B.R(zoo3.h["rev_bar"])[:, 0], zoo3.B.v(zoo3.h["rev_bar"])[:, 0]),
        "scene": (scene.q[:, 0], np.asarray(scene.sol.qd)[:, 0]),
        "planar pin": (zoo2.q[:, 3 * zoo2.h["pbar"]], zoo2.qd[:, 3 * zoo2.h["pbar"]]),
    }
    for k, (x, xd) in xs.items():
        c = hermite_crossings(ts, x, xd)
        T = 2 * (c[1] - c[0])
        rel = abs(T / T_exact - 1)
        print(f"pendulum period ({k}): {T:.6f} s vs {T_exact:.6f} s, rel {rel:.1e}")
        # O(h²); measured 4.2e-4 (3-D: revolute and scene) and 2.1e-4 (planar); 1.0e-4 and
        # 5.3e-5 at h = 5e-3
        assert rel <= (4e-4 if k == "planar pin" else 8e-4), (k, rel)


# ---- distance ------------------------------------------------------------------------------------


def _distance_period_exact():
    return 4 * math.sqrt(DIST_L / G) * scipy.special.ellipk(math.sin(DIST_THETA0 / 2) ** 2)


def test_distance_pendulum_3d(zoo3):
    """The CG of a cube held at L from a ground point by a distance constraint is a point-mass
    pendulum (the constraint force acts through the CG, so the rotation is decoupled and stays
    zero): period 4√(L/g) K(sin²(θ₀/2)), O(h²)."""
    z, k = zoo3, zoo3.h["dist"]
    x, xd = z.B.R(k)[:, 0] - 6.0, z.B.v(k)[:, 0]
    T = period_from_crossings(hermite_crossings(z.ts, x, xd))
    rel = abs(T / _distance_period_exact() - 1)
    print(
        f"distance pendulum 3-D: T {T:.6f} s, exact {_distance_period_exact():.6f}, rel {rel:.1e}"
    )
    # O(h²); measured 8.7e-4 (2.2e-4 at h = 5e-3); (ωh)²/12 = 3.3e-4 for ω = √(g/L), larger
    # at 60° amplitude where the motion is far from linear
    assert rel <= 1.5e-3
    assert np.abs(z.B.A[k] - z.B.A[k][0]).max() <= EXACT
    assert np.abs(z.B.omega(k)).max() <= EXACT
    assert np.abs(z.B.R(k)[:, 1]).max() <= EXACT  # stays in its plane of release


def test_distance_pendulum_planar(zoo2):
    """The same point-mass pendulum in the plane."""
    z, k = zoo2, zoo2.h["pdist"]
    x, xd = z.q[:, 3 * k], z.qd[:, 3 * k]
    T = period_from_crossings(hermite_crossings(z.ts, x, xd))
    rel = abs(T / _distance_period_exact() - 1)
    print(f"distance pendulum planar: T {T:.6f} s, rel {rel:.1e}")
    assert rel <= 1.5e-3  # O(h²); measured 8.7e-4, the same as in 3-D
    assert np.abs(z.q[:, 3 * k + 2] - 0.7).max() <= EXACT


# ---- universal joint -----------------------------------------------------------------------------


def test_universal_cardan_kinematics(zoo3):
    """A Cardan (Hooke) joint between an input shaft driven at θ₁ = rate·t and an output shaft
    at β = 30° (a 0-dof mechanism, so exact at every step): the cross arms stay perpendicular,
    which gives tan θ₂ = cos β tan θ₁ and ω₂/ω₁ = cos β / (cos²θ₁ + cos²β sin²θ₁), over
    θ₁ ∈ [0, 3] rad (through the extremes ω₂/ω₁ = cos β and 1/cos β).

    The angle drive's multiplier is the driving torque: C = θ₁(q) − f(t) does virtual work
    −λ δθ₁, a torque −λ about x on the input shaft. The CGs lie on the fixed shaft axes, so
    gravity and the ideal joints do no work, and the power balance −λ ω₁ = d/dt(½ I₂ ω₂²)
    (ω₁ constant) gives λ = −I₂ ω₂ ω̇₂/ω₁ = −I₂ ω₁² cos²β sin²β sin 2θ₁ / D³, with
    D = cos²θ₁ + cos²β sin²θ₁ and I₂ the output shaft's axial moment — inertial, exact."""
    z, B = zoo3, zoo3.B
    k1, k2 = z.h["shaft1"], z.h["shaft2"]
    cb, sb = math.cos(CARDAN_BETA), math.sin(CARDAN_BETA)
    a2 = np.array([cb, 0, sb])
    th1, w1 = B.angle_about(k1, (1, 0, 0))
    th2, w2 = B.angle_about(k2, a2)
    t = z.ts
    assert np.abs(th1 - CARDAN_RATE * t).max() <= EXACT
    assert np.abs(w1 - CARDAN_RATE).max() <= EXACT
    th2_exact = np.unwrap(np.arctan2(cb * np.sin(th1), np.cos(th1)))
    w2_exact = CARDAN_RATE * cb / (np.cos(th1) ** 2 + cb**2 * np.sin(th1) ** 2)
    print(
        f"Cardan: θ₂ err {np.abs(th2 - th2_exact).max():.1e}, ω₂ err "
        f"{np.abs(w2 - w2_exact).max():.1e}, ω₂/ω₁ in [{w2.min() / 2:.4f}, {w2.max() / 2:.4f}]"
    )
    assert np.abs(th2 - th2_exact).max() <= EXACT
    assert np.abs(w2 - w2_exact).max() <= EXACT
    assert w2.min() <= CARDAN_RATE * cb * (1 + 1e-3) and w2.max() >= CARDAN_RATE / cb * (1 - 1e-3)
    I2 = B.mass[k2] / 12 * (CARDAN_SHAFT2[1] ** 2 + CARDAN_SHAFT2[2] ** 2)
    D = np.cos(th1) ** 2 + cb**2 * np.sin(th1) ** 2
    lam_exact = -I2 * CARDAN_RATE**2 * cb**2 * sb**2 * np.sin(2 * th1) / D**3
    lam = _lam(z, "shaft1_angle_drive[0]")
    lam_err = np.abs(lam - lam_exact).max()
    lam_max = np.abs(lam_exact).max()
    print(f"Cardan drive torque: |λ − λ_exact| {lam_err:.1e} (max |λ| {lam_max:.3f} N m)")
    assert lam_err <= 1e-9 * lam_max
    # the shafts turn about their own (fixed) axes only
    assert np.abs(np.cross(B.omega(k1), (1, 0, 0))).max() <= EXACT
    assert np.abs(np.cross(B.omega(k2), a2)).max() <= EXACT


def _uj_axes(B, h):
    """Global cross axes of both universal joints of the double pendulum over the run."""
    o_axes = []
    d1, d2 = UJ_D1, UJ_D2
    ax_i2 = unit(np.cross(d1, (0, 1, 0)))
    pairs = [
        (None, np.array([1.0, 0, 0]), h["uj1"], unit(np.cross(d1, (1, 0, 0)))),
        (h["uj1"], ax_i2, h["uj2"], unit(np.cross(ax_i2, d2))),
    ]
    for bi, ai, bj, aj in pairs:
        wi = np.broadcast_to(ai, (len(B.q), 3)) if bi is None else B.A[bi] @ (B.A[bi][0].T @ ai)
        wj = B.A[bj] @ (B.A[bj][0].T @ aj)
        o_axes.append((wi, wj))
    return o_axes


def test_universal_double_pendulum(zoo3):
    """A double pendulum of two bars on universal joints, in genuinely 3-D motion: the cross
    axes stay perpendicular and the total energy is conserved to O(h²)."""
    z, B = zoo3, zoo3.B
    for wi, wj in _uj_axes(B, z.h):
        dots = np.einsum("si,si->s", wi, wj)
        assert np.abs(dots).max() <= EXACT
    ks = (z.h["uj1"], z.h["uj2"])
    E = sum(B.kinetic(k) + B.gravity_potential(k) for k in ks)
    scale = sum(B.mass[k] for k in ks) * G * 0.3  # m g L
    drift = np.abs(E - E[0]).max() / scale
    swing = [np.ptp(B.R(k), axis=0) for k in ks]
    print(f"universal double pendulum: energy error {drift:.1e} m g L, CG excursions {swing}")
    assert all(np.all(s > 0.01) for s in swing)  # it moves in all three directions
    assert drift <= 3e-4  # O(h²); measured 1.3e-4 m g L (3.2e-5 at h = 5e-3)


# ---- fixed joint ---------------------------------------------------------------------------------


def test_fixed_joint_weld_moves_as_one_body(zoo3):
    """Two boxes welded by a fixed joint, tumbling freely under gravity: their relative pose
    is constant; the composite CG falls on the parabola R_c0 + V_c0 t + ½ g t², and the
    angular momentum about the composite CG and the energy are conserved, to O(h²).

    The CG is O(h²), not exact, although the weld's forces are internal (M R̈_c = M g holds
    exactly at every step): TLISMNI integrates only the independent coordinates with the
    Newmark formulas, and the dependent ones (CG components of both boxes among them: weld1.z,
    weld2.x, weld2.y at t0) come from the constraints through the Euler parameters, themselves
    O(h²)."""
    z, B = zoo3, zoo3.B
    k1, k2 = z.h["weld1"], z.h["weld2"]
    A1, A2, R1, R2 = B.A[k1], B.A[k2], B.R(k1), B.R(k2)
    rel_rot = np.einsum("sji,sjk->sik", A1, A2)
    rel_pos = np.einsum("sji,sj->si", A1, R2 - R1)
    assert np.abs(rel_rot - rel_rot[0]).max() <= EXACT
    assert np.abs(rel_pos - rel_pos[0]).max() <= EXACT
    assert np.abs(B.omega(k1) - B.omega(k2)).max() <= EXACT
    m1, m2 = B.mass[k1], B.mass[k2]
    M = m1 + m2
    Rc = (m1 * R1 + m2 * R2) / M
    Vc = (m1 * B.v(k1) + m2 * B.v(k2)) / M
    t = z.ts[:, None]
    Rc_exact = Rc[0] + Vc[0] * t + 0.5 * np.array([0, 0, -G]) * t**2
    cg_err = np.abs(Rc - Rc_exact).max()
    assert np.abs((m1 * B.a(k1) + m2 * B.a(k2)) / M - (0, 0, -G)).max() <= EXACT
    H = sum(
        B.angular_momentum(k) + B.mass[k] * np.cross(B.R(k) - Rc, B.v(k) - Vc) for k in (k1, k2)
    )
    H_err = np.abs(H - H[0]).max() / np.linalg.norm(H[0])
    E = sum(B.kinetic(k) + B.gravity_potential(k) for k in (k1, k2))
    T0 = B.kinetic(k1)[0] + B.kinetic(k2)[0]
    E_err = np.abs(E - E[0]).max() / T0
    print(
        f"weld: CG error {cg_err:.1e} m, angular momentum error {H_err:.1e} (relative), "
        f"energy error {E_err:.1e} T0"
    )
    # O(h²) at |ω| = 3.9 rad/s: measured 4.3e-5 m, 5.6e-5, 8.4e-5 (at h = 5e-3: 6.8e-6 m,
    # 1.4e-5, 6.6e-5)
    assert cg_err <= 1e-4
    assert H_err <= 1.2e-4
    assert E_err <= 2e-4


# ---- drives --------------------------------------------------------------------------------------


def test_planar_drive_follows_and_multiplier_is_the_torque(zoo2):
    """A planar bar pinned at its end, driven at φ = ω t under gravity (0 dof). φ follows
    exactly; the CG moves on the circle with centripetal acceleration −ω² d (cos φ, sin φ).
    The drive C = φ − ω t enters eq. 1 as C_qᵀλ = λ e_φ, i.e. a couple −λ on the bar; with
    φ̈ = 0 the moment balance about the pin, I_O φ̈ = −m g d cos φ − λ, gives
    λ = −m g d cos φ (nothing inertial). The pin force is m a_CG − m g."""
    z, k = zoo2, zoo2.h["pdrv"]
    m = 7800.0 * BAR_L * BAR_H  # mass per unit thickness
    d = BAR_L / 2
    phi = z.q[:, 3 * k + 2]
    assert np.abs(phi - PDRIVE_OMEGA * z.ts).max() <= EXACT
    assert np.abs(z.qd[:, 3 * k + 2] - PDRIVE_OMEGA).max() <= EXACT
    lam = _lam(z, "pdrv_drive[0]")
    lam_exact = -m * G * d * np.cos(phi)
    err = np.abs(lam - lam_exact).max()
    print(f"planar drive: |λ − (−m g d cos φ)| {err:.1e} (m g d = {m * G * d:.3f} N m)")
    assert err <= 1e-9 * m * G * d
    a_cg = -(PDRIVE_OMEGA**2) * d * np.c_[np.cos(phi), np.sin(phi)]
    assert np.abs(z.qdd[:, 3 * k : 3 * k + 2] - a_cg).max() <= 1e-9
    # −C_qᵀλ on (x, y) of the bar: only the pin acts there (the drive is on φ)
    f_pin = z.post["fc"][:, 3 * k : 3 * k + 2]
    assert np.abs(f_pin - m * (a_cg - np.array([0, -G]))).max() <= 1e-9 * m * G


# ---- spring-dampers (translational and rotational) -----------------------------------------------


def check_oscillator(label, ts, x, xd, xdd, omega, zeta, x0, v0, linear):
    """x(t) of a (damped) linear oscillator ẍ + 2ζωẋ + ω²x = 0, x(0) = x0, ẋ(0) = v0.

    - `linear`: the independent coordinate obeys this ODE itself (planar, or translation at
      fixed orientation), so the run must equal the trapezoidal rule's discrete solution
      exactly, and (undamped) conserve ½ẋ² + ½ω²x² exactly.
    - always: the continuous solution to O(h²). The trapezoidal rule's frequency is
      (2/h) arctan(ωh/2) = ω (1 − (ωh)²/12 + …), so the period is long by (ωh)²/12 and the
      phase lags by ω t (ωh)²/12; the bounds are 1.5× these leading terms (the measured errors
      equal them to within a few per cent, and scale by 4.0 from h = 5e-3 to 1e-2).
    - damped: ζ from the log decrement of successive maxima. The trapezoidal rule maps the
      eigenvalue λ = ω(−ζ + i√(1−ζ²)) to λ_h = λ (1 + (hλ)²/12 + …), whose damping ratio is
      ζ (1 − (ωh)²/6 + O(ζ²)): the bound is 1.5 (ωh)²/6 (measured 1.9–2.0 (ωh)²/12).
    """
    wd = omega * math.sqrt(1 - zeta**2)
    env = np.exp(-zeta * omega * ts)
    exact = env * (x0 * np.cos(wd * ts) + (v0 + zeta * omega * x0) / wd * np.sin(wd * ts))
    amp = math.hypot(x0, (v0 + zeta * omega * x0) / wd)
    est_period = (omega * DT) ** 2 / 12
    est_phase = omega * ts[-1] * est_period
    est_zeta = (omega * DT) ** 2 / 6
    out = {"traj": np.abs(x - exact).max() / amp}
    if linear:
        disc = trapezoid_linear(oscillator_A(omega, zeta), (x0, v0), ts)
        out["discrete"] = (
            max(np.abs(x - disc[:, 0]).max(), np.abs(xd - disc[:, 1]).max() / omega) / amp
        )
        if zeta == 0:
            energy = 0.5 * xd**2 + 0.5 * omega**2 * x**2
            out["energy"] = np.abs(energy - energy[0]).max() / energy[0]
    if zeta == 0:
        T = period_from_crossings(hermite_crossings(ts, x, xd))
        out["period"] = abs(T * omega / (2 * math.pi) - 1)
    else:
        z_meas, _ = log_decrement_zeta(ts, x, xd, xdd)
        out["zeta"] = abs(z_meas / zeta - 1)
    print(
        label,
        {k: f"{v:.2e}" for k, v in out.items()},
        f"estimates: phase {est_phase:.2e}, period {est_period:.2e}",
    )
    # "Exact" here means: to the outer-loop tolerance (rtol = atol = 1e-8 on q̈, relative to
    # the zoo's largest acceleration); measured 3e-10 … 1e-8 of the amplitude (energy 5e-10 …
    # 1.5e-9). With rtol = atol = 1e-13 the planar runs match the discrete solution to 1e-16
    # (checked when writing this test), so the method is the trapezoidal rule.
    for k in ("discrete", "energy"):
        if k in out:
            assert out[k] <= 1e-7, (label, k, out[k])
    assert out["traj"] <= 1.5 * est_phase, (label, out["traj"], est_phase)
    if zeta == 0:
        assert out["period"] <= 1.5 * est_period, (label, out["period"], est_period)
    else:
        assert out["zeta"] <= 1.5 * est_zeta, (label, out["zeta"], est_zeta)
    return out


def test_spring_damper_planar_prismatic(zoo2):
    """A block on a horizontal prismatic joint with a linear spring(-damper) to ground, from
    x = 0 with ẋ = v0: undamped period 2π√(m/k), and with damping ζ = c/(2√(km)) = 0.05
    (log decrement). Both are linear in the independent coordinate, so the runs must equal
    the trapezoidal rule's discrete solution (to the outer-loop tolerance), and the continuous
    one to O(h²): ω = 4π rad/s, (ωh)²/12 = 1.32e-3 (measured period error 1.31e-3, phase
    2.47e-2 of the amplitude at t = 1.5 s, ζ 2.6e-3 = 2.0 (ωh)²/12)."""
    z = zoo2
    omega = 2 * math.pi / PSPRING_PERIOD
    for name, zeta in (("pspring", 0.0), ("pspring_damped", PSPRING_ZETA)):
        k = z.h[name]
        x, xd, xdd = z.q[:, 3 * k], z.qd[:, 3 * k], z.qdd[:, 3 * k]
        assert np.abs(z.q[:, 3 * k + 1 : 3 * k + 3] - (z.q[0, 3 * k + 1], 0.0)).max() <= EXACT
        check_oscillator(f"{name}:", z.ts, x, xd, xdd, omega, zeta, 0.0, PSPRING_V0, True)


def test_rotational_spring_damper_planar(zoo2):
    """Torsional oscillators in the plane: a box pinned at its CG with a rotational
    spring(-damper) to ground, from its rest angle with φ̇ = ω0: period 2π√(I/k) and, damped,
    ζ = c/(2√(kI)). Linear in φ: exact against the discrete trapezoidal solution; O(h²)
    against the continuous one: ω = 5π rad/s, (ωh)²/12 = 2.06e-3 (measured period error
    2.05e-3, phase 4.5e-2 of the amplitude at t = 1.5 s, ζ 4.1e-3 = 2.0 (ωh)²/12)."""
    z = zoo2
    omega = 2 * math.pi / PTORSION_PERIOD
    for name, zeta in (("ptorsion", 0.0), ("ptorsion_damped", PTORSION_ZETA)):
        k = z.h[name]
        x = z.q[:, 3 * k + 2] - 0.2
        assert np.abs(z.q[:, 3 * k : 3 * k + 2] - z.q[0, 3 * k : 3 * k + 2]).max() <= EXACT
        check_oscillator(
            f"{name}:",
            z.ts,
            x,
            z.qd[:, 3 * k + 2],
            z.qdd[:, 3 * k + 2],
            omega,
            zeta,
            0.0,
            PTORSION_W0,
            True,
        )


def test_rotational_spring_damper_3d(zoo3):
    """Torsional oscillators in 3-D: a tilted box on a revolute joint through its CG about a
    skew axis n (not principal), with a rotational spring(-damper) about n, from rest angle with
    ω = 3 n: period 2π√(I_n/k), I_n = nᵀ J n, and the damped ζ. The angle is carried by Euler
    parameters, so there is no discrete-exact check, but the O(h²) errors are the planar
    trapezoidal ones: measured period error 9.2e-4 ((ωh)²/12 = 9.1e-4), phase 1.42e-2 of the
    amplitude (estimate 1.44e-2), ζ 1.75e-3 ((ωh)²/6 = 1.8e-3)."""
    z, B = zoo3, zoo3.B
    omega = 2 * math.pi / TORSION_PERIOD
    for name, zeta in (("torsion", 0.0), ("torsion_damped", TORSION_ZETA)):
        k = z.h[name]
        th, w = B.angle_about(k, TORSION_AXIS)
        wd = B.alpha(k) @ TORSION_AXIS
        assert np.abs(np.cross(B.omega(k), TORSION_AXIS)).max() <= EXACT
        check_oscillator(f"{name} 3-D:", z.ts, th, w, wd, omega, zeta, 0.0, 3.0, False)


# ---- applied forces and torques ------------------------------------------------------------------


def test_applied_torque_planar(zoo2):
    """A constant torque τ on a box pinned at its CG: φ = φ0 + ½ (τ/I) t² exactly (constant
    acceleration), the CG does not move and the pin carries no force beyond the weight."""
    z, k = zoo2, zoo2.h["ptorque"]
    phi_exact = -0.4 + 0.5 * PTORQUE / PBOX_I * z.ts**2
    err = np.abs(z.q[:, 3 * k + 2] - phi_exact).max()
    print(f"planar torque: |φ − φ_exact| {err:.1e} rad (φ − φ0 reaches {phi_exact[-1] + 0.4:.1f})")
    assert err <= EXACT * 10
    assert np.abs(z.q[:, 3 * k : 3 * k + 2] - (0, 10)).max() <= EXACT
    assert np.abs(z.post["fc"][:, 3 * k : 3 * k + 2] - (0, PBOX_M * G)).max() <= 1e-9 * PBOX_M * G


def test_applied_follower_force_at_offset_point_planar(zoo2):
    """A force of fixed body-frame components f at the body point s of a box pinned at its CG
    (a follower force, F = A(φ) f from q inside fn): constant torque s × f, so
    φ = ½ (s × f)/I t² exactly; the pin force on the box is −F − m g."""
    z, k = zoo2, zoo2.h["pfollow"]
    torque = PFOLLOW_S[0] * PFOLLOW_F[1] - PFOLLOW_S[1] * PFOLLOW_F[0]
    phi = z.q[:, 3 * k + 2]
    err = np.abs(phi - 0.5 * torque / PBOX_I * z.ts**2).max()
    print(f"planar follower force: |φ − φ_exact| {err:.1e} rad")
    assert err <= EXACT * 10
    c, s = np.cos(phi), np.sin(phi)
    F = np.c_[c * PFOLLOW_F[0] - s * PFOLLOW_F[1], s * PFOLLOW_F[0] + c * PFOLLOW_F[1]]
    f_pin = z.post["fc"][:, 3 * k : 3 * k + 2]
    assert np.abs(f_pin - (-F - PBOX_M * np.array([0, -G]))).max() <= 1e-9 * PBOX_M * G


def test_applied_force_free_body_planar(zoo2):
    """A free planar body with a constant force at its CG: R = R0 + v0 t + ½ (F/m + g) t² and
    φ = φ0 + ω0 t, exactly."""
    z, k = zoo2, zoo2.h["pfree"]
    t = z.ts[:, None]
    R_exact = (
        np.array([0, 16])
        + np.array([0.3, 1.0]) * t
        + 0.5 * (np.array([2.0, -0.5]) / PBOX_M + (0, -G)) * t**2
    )
    assert np.abs(z.q[:, 3 * k : 3 * k + 2] - R_exact).max() <= EXACT * 10
    assert np.abs(z.q[:, 3 * k + 2] - 1.5 * z.ts).max() <= EXACT


def test_applied_forces_free_body_3d(zoo3):
    """A free 3-D box with a constant force F at an offset point s: the CG moves on
    R0 + v0 t + ½ (F/m + g) t² exactly (constant acceleration, whatever the point); the initial
    angular acceleration is J⁻¹ (s × F) (eq. 5 at t0, exact); and the work balance
    E(t) − E(0) = F·Δr_P (constant force) holds to O(h²): the torque s × F changes as the body
    turns."""
    z, B, k = zoo3, zoo3.B, zoo3.h["free"]
    m = B.mass[k]
    t = z.ts[:, None]
    R0 = np.array([20.0, 0, 0])
    R_exact = R0 + FREE_V0 * t + 0.5 * (FREE_F / m + (0, 0, -G)) * t**2
    err = np.abs(B.R(k) - R_exact).max()
    assert err <= EXACT * 10
    alpha0 = np.linalg.solve(B.J[k], np.cross(FREE_S, FREE_F))
    assert np.abs(B.alpha(k)[0] - alpha0).max() <= 1e-9 * np.abs(alpha0).max()
    rP = B.R(k) + np.einsum("sij,j->si", B.A[k], FREE_S)
    work = (rP - rP[0]) @ FREE_F
    E = B.kinetic(k) + B.gravity_potential(k)
    bal = np.abs(E - E[0] - work).max() / np.abs(work).max()
    turned = np.degrees(np.arccos(np.clip((np.trace(B.A[k][-1]) - 1) / 2, -1, 1)))
    print(f"free 3-D body: CG err {err:.1e} m, work balance {bal:.1e} (turned {turned:.0f}°)")
    assert turned > 20
    assert bal <= 3e-5  # O(h²); measured 9.2e-6 of the work done


def test_applied_torque_3d(zoo3):
    """A constant torque T on a tilted box on a revolute joint through its CG about a skew
    axis n: only T·n acts (the rest is reacted), so ψ = ½ (T·n / I_n) t², I_n = nᵀ J n.
    Euler parameters: O(h²)."""
    z, B, k = zoo3, zoo3.B, zoo3.h["torqued"]
    I_n = TORQUE_AXIS @ B.J_global(k)[0] @ TORQUE_AXIS
    psi, w = B.angle_about(k, TORQUE_AXIS)
    acc = TORQUE_VEC @ TORQUE_AXIS / I_n
    err = np.abs(psi - 0.5 * acc * z.ts**2).max()
    rate_err = np.abs(w - acc * z.ts).max()
    print(f"3-D torque: ψ err {err:.1e} rad, rate err {rate_err:.1e} rad/s (ψ(T1) = {psi[-1]:.2f})")
    assert np.abs(np.cross(B.omega(k), TORQUE_AXIS)).max() <= EXACT
    # O(h²); measured 6.8e-6 rad, 7.8e-6 rad/s (1.7e-6, 1.9e-6 at h = 5e-3)
    assert err <= 1.5e-5 and rate_err <= 1.5e-5
    assert np.abs(B.R(k) - (22, 0, 0)).max() <= EXACT


# ---- energies ------------------------------------------------------------------------------------


def test_energies_match_closed_forms(zoo3, zoo2, scene):
    """`tj.energies` against hand-written sums: kinetic ½mv² + ½ωᵀJω, potential m g h plus
    ½k(l − l₀)² of every spring and ½k(θ − θ₀)² of every rotational spring (dampers store
    nothing); and the conservative scene pendulum keeps its total energy to O(h²)."""
    # planar
    z = zoo2
    m = np.asarray(z.model.bodies.mass)
    I = np.asarray(z.model.bodies.inertia)
    nb = len(m)
    v = z.qd.reshape(-1, nb, 3)
    qq = z.q.reshape(-1, nb, 3)
    T = np.sum(0.5 * m * (v[..., 0] ** 2 + v[..., 1] ** 2) + 0.5 * I * v[..., 2] ** 2, axis=1)
    V = np.sum(m * G * qq[..., 1], axis=1)
    k_lin = PBOX_M * (2 * math.pi / PSPRING_PERIOD) ** 2
    k_rot = PBOX_I * (2 * math.pi / PTORSION_PERIOD) ** 2
    for name in ("pspring", "pspring_damped"):
        V = V + 0.5 * k_lin * (qq[:, z.h[name], 0] + 0.5 - 0.5) ** 2
    for name in ("ptorsion", "ptorsion_damped"):
        V = V + 0.5 * k_rot * (qq[:, z.h[name], 2] - 0.2) ** 2
    e = z.post["energies"]
    assert np.allclose(e["kinetic"], T, rtol=1e-12, atol=1e-12 * T.max())
    assert np.allclose(e["potential"], V, rtol=1e-12, atol=1e-12 * np.abs(V).max())
    assert np.all(e["strain"] == 0) and np.allclose(e["total"], T + V, rtol=1e-12)
    # 3-D
    z, B = zoo3, zoo3.B
    T3 = sum(B.kinetic(k) for k in range(len(B.mass)))
    V3 = sum(B.gravity_potential(k) for k in range(len(B.mass)))
    for name in ("torsion", "torsion_damped"):
        k = z.h[name]
        I_n = TORSION_AXIS @ B.J_global(k)[0] @ TORSION_AXIS
        V3 = (
            V3
            + 0.5
            * I_n
            * (2 * math.pi / TORSION_PERIOD) ** 2
            * B.angle_about(k, TORSION_AXIS)[0] ** 2
        )
    e = z.post["energies"]
    assert np.allclose(e["kinetic"], T3, rtol=1e-12, atol=1e-12 * T3.max())
    assert np.allclose(e["potential"], V3, rtol=1e-12, atol=1e-12 * np.abs(V3).max())
    # the conservative scene: total energy to O(h²), relative to m g L/2
    e = scene.post["energies"]["total"]
    mgd = float(scene.model.bodies.mass[0]) * G * BAR_L / 2
    drift = np.abs(e - e[0]).max() / mgd
    print(f"scene pendulum: energy error {drift:.1e} m g d")
    assert drift <= 1e-3  # O(h²); measured 4.4e-4 (1.2e-4 at h = 5e-3)


# ---- 3-D relative angles past ±π (a regression: they once wrapped, an arctan2 of the axes) ------

WRAP_ANGLE = 3.5  # rad, past π


@pytest.fixture(scope="module")
def wrap_model():
    """A crank (bar on a revolute about y, driven θ = t) and a unit disk on a revolute about z
    with a unit torsion spring, and the configuration where both are turned by 3.5 rad."""
    b = tj.ModelBuilder(dim=3, gravity=(0.0, 0.0, -G))
    bar = b.add_box("bar", **BAR, position=(0.2, 0, 0))
    b.add_revolute(b.ground, bar, (0, 0, 0), (0, 1, 0), name="crank")
    b.add_angle_drive(b.ground, bar, (0, 1, 0), _ramp, params=(1.0,), name="crank_drive")
    disk = b.add_body("disk", mass=1.0, inertia=np.eye(3), position=(2, 0, 0))
    b.add_revolute(b.ground, disk, (2, 0, 0), (0, 0, 1), name="disk_axle")
    b.add_rotational_spring_damper(b.ground, disk, 1.0, axis=(0, 0, 1), name="disk_spring")
    model = b.build(project=False)
    c, s_ = math.cos(WRAP_ANGLE / 2), math.sin(WRAP_ANGLE / 2)
    A = rot((0, 1, 0), WRAP_ANGLE)
    q = np.concatenate([A @ (0.2, 0, 0), (c, 0, s_, 0), (2, 0, 0), (c, 0, 0, s_)])
    return model, jnp.asarray(q)


def test_angle_drive_3d_past_pi(wrap_model):
    """Minimal reproduction: the crank turned by θ = 3.5 rad at t = 3.5 s satisfies its drive
    θ = t, so every constraint is zero there; the wrapped angle gives C = 3.5 − 2π − 3.5 = −2π.
    (In a simulation at h = 1e-2, θ = 2.5 t from θ = 0 fails at step 125, from t = 1.25 s:
    the inner Newton loop does not converge as θ reaches π.)"""
    model, q = wrap_model
    C = np.asarray(model.constraints(q, WRAP_ANGLE))
    drive = C[model.constraint_names().index("crank_drive[0]")]
    assert np.abs(C).max() <= 1e-12, f"crank_drive residual {drive:.6f} (−2π = {-2 * math.pi:.6f})"


def test_rotational_spring_3d_past_pi(wrap_model):
    """Minimal reproduction: a unit torsion spring wound by θ = 3.5 rad stores ½ θ² = 6.125 J
    (the planar spring does); the wrapped angle gives ½ (θ − 2π)² = 3.87 J, and a torque that
    drives the disk on instead of back (dynamically: ω0 = 4 rad/s, amplitude 4 rad, the disk
    speeds up again after θ passes π at t = 0.9 s instead of stopping at t = π/2)."""
    model, q = wrap_model
    V = float(model.potential_energy(q)) - float(model.bodies.gravity_potential(q, model.gravity))
    assert V == pytest.approx(0.5 * WRAP_ANGLE**2, rel=1e-12)


# The slow variant of test_angle_drive_3d_past_pi, which holds the drive's wrap-free residual
# at 3.5 rad without a run (this one compiles and runs a model of its own for 400 steps).
@pytest.mark.slow
def test_angle_drive_3d_turns_a_crank_many_times():
    """The angle drive is written as sin(θ − f(t)) = 0, so a crank can be driven through any
    number of turns: θ = 2.5 t to t = 4 s is 1.6 turns; the bar's Euler parameters then equal
    (cos(θ/2), 0, sin(θ/2), 0) for θ = 10 rad about +y to the inner tolerance."""
    b = tj.ModelBuilder(dim=3, gravity=(0.0, 0.0, -G))
    bar = b.add_box("bar", **BAR, position=(0.2, 0, 0))
    b.add_revolute(b.ground, bar, (0, 0, 0), (0, 1, 0))
    b.add_angle_drive(b.ground, bar, (0, 1, 0), _ramp, params=(2.5,))
    model = b.build()
    sol = tj.simulate(model, tj.TLISMNI(), 0.0, 4.0, 1e-2, saveat=tj.SaveAt(steps=False))
    # rotation about +y by θ maps x to (cos θ, 0, −sin θ); Euler parameters (c, 0, s, 0) up to
    # the double cover's sign
    p = np.asarray(sol.q[-1, 3:])
    expected = np.array([math.cos(5.0), 0.0, math.sin(5.0), 0.0])
    assert min(np.abs(p - expected).max(), np.abs(p + expected).max()) < 1e-10
