"""Cross-driver agreement (issue 27): the scenes, their independent references, the error
metric and the pass rule, shared by `tests/test_agreement.py` and `benchmarks/agreement.py`.

**References** (none of them uses the package's integrators except the cables'):

- Rigid pendulum released from rest (`rigid_pendulum()`): it swings in the x–z plane as a
  physical pendulum, θ from the downward vertical, θ₀ = π/2, ω₀² = m g d / I_O. The exact
  motion is sin(θ/2) = k sn(K − ω₀t | k²), k = sin(θ₀/2), so the centre of mass is at
  x = 2dk sn·dn, z = −d(1 − 2k² sn²) (`pendulum_plane_cg`; K, sn, dn from scipy).
- Spun rigid pendulum (`rigid_pendulum(angular_velocity=...)`): a rigid body about a fixed
  point, integrated by scipy's DOP853 at rtol = atol = 1e-13 in other coordinates: Euler's
  equations I_O ω̇ + ω × I_O ω = r × Rᵀ m g in the body frame, with the unit quaternion
  (`rigid_body_about_pivot`). Without spin it reproduces the closed form (checked in
  `tests/test_agreement.py` to 1e-11 m).
- Four-bar through its toggle (non-Grashof, g = 0, the crank released at 1.5 rad with
  10 rad/s: the crank reaches its toggle, coupler and rocker collinear, at 0.087 s and turns
  back): one degree of freedom, parametrized by the rocker angle ψ, which keeps moving the
  same way through the crank's toggle. The kinetic energy ½M(ψ)ψ̇² is conserved, so
  ψ̇ = √(2E/M(ψ)), with M(ψ) from the loop-closure velocity equations; integrated by
  DOP853 at 1e-13 and the crank angle recovered by closed-form position analysis
  (`four_bar_crank_angle`). Valid until the rocker's own toggle (crank and coupler
  collinear, ψ = 2π − 1.364, reached after 0.3 s): the horizon is 0.2 s.
- Cable pendulums: no closed form; the reference is the Richardson extrapolant of TLISMNI's
  trapezoidal rule at steps h and h/2, (4 q_{h/2} − q_h)/3, whose own error is estimated
  from the same extrapolation at h/2, h/4 (`richardson_reference` returns the estimate; the
  order is checked: differences between h, h/2, h/4 shrink ≈ 4×).

**Error metric**: the maximum over the save times of the Euclidean error of a meaningful
point — the bar's centre of mass (m), the cable's tip (m) — or of the crank angle (rad).

**Pass rule** (`verdict`): a run that returns a failure code or raises
`tj.SimulationError` passes (it failed loudly). An adaptive run (rtol = atol = tol) passes
when err ≤ C·tol with C = `ERROR_MULTIPLE` = 100: the tolerance bounds each step's local
error, the global error over the few periods run here is their propagated sum, measured
6–20× tol for correct drivers on these scenes (5×–50× margin); any success above 100·tol
fails. Fixed-step runs (their "tolerance" is the step h) pass when the errors at h, h/2,
h/4 show the method's order p (`fixed_step_verdicts`: log₂ of consecutive error ratios
within p ± `ORDER_SLACK`) and the error constant err/hᵖ stays below a stated bound per
scene (`Scene.h2_constant` for the trapezoidal rule).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import scipy.integrate
import scipy.special

ERROR_MULTIPLE = 100.0
"""An adaptive success passes when err ≤ ERROR_MULTIPLE · tol (and fails above it)."""
ORDER_SLACK = 0.5
"""Allowed deviation of a fixed-step run's observed order from the method's order."""
REF_TOL = 1e-13
"""rtol = atol of the scipy references."""

# ---- rigid pendulum --------------------------------------------------------------------------

PENDULUM = dict(length=0.4, width=0.02, height=0.02, density=7800.0, g=9.81)


def pendulum_plane_cg(ts, length=0.4, height=0.02, g=9.81):
    """The exact centre of mass (x, y, z) of the bar released from rest at the horizontal:
    sin(θ/2) = k sn(K − ω₀t | k²), k² = ½, ω₀² = g d / (I_O/m), d = L/2."""
    d = length / 2
    w0 = np.sqrt(g * d / ((length**2 + height**2) / 12 + d**2))
    m = 0.5  # k² = sin²(π/4)
    K = scipy.special.ellipk(m)
    sn, _, dn, _ = scipy.special.ellipj(K - w0 * np.asarray(ts, float), m)
    k = np.sqrt(m)
    return np.stack([2 * d * k * sn * dn, 0 * sn, -d * (1 - 2 * m * sn**2)], axis=-1)


def _quat_matrix(p):
    e0, e1, e2, e3 = p
    return np.array([
        [e0**2 + e1**2 - e2**2 - e3**2, 2 * (e1 * e2 - e0 * e3), 2 * (e1 * e3 + e0 * e2)],
        [2 * (e1 * e2 + e0 * e3), e0**2 - e1**2 + e2**2 - e3**2, 2 * (e2 * e3 - e0 * e1)],
        [2 * (e1 * e3 - e0 * e2), 2 * (e2 * e3 + e0 * e1), e0**2 - e1**2 - e2**2 + e3**2],
    ])  # fmt: skip


def rigid_body_about_pivot(ts, angular_velocity=(0.0, 0.0, 0.0), length=0.4, width=0.02,
                           height=0.02, g=9.81):  # fmt: skip
    """Centre of mass (S, 3) of the bar (released horizontal along +x, pivot at the origin,
    with global angular velocity ω₀) from Euler's equations about the pivot, body frame:
    I_O = diag(J_x, J_y + d², J_z + d²) per unit mass, torque r × Rᵀg, r = (d, 0, 0);
    ṗ = ½ p ⊗ (0, ω). DOP853 at rtol = atol = `REF_TOL`."""
    d = length / 2
    I = np.array([(width**2 + height**2) / 12, (length**2 + height**2) / 12 + d**2,
                  (length**2 + width**2) / 12 + d**2])  # fmt: skip
    r = np.array([d, 0.0, 0.0])
    grav = np.array([0.0, 0.0, -g])

    def f(t, y):
        p, w = y[:4], y[4:]
        R = _quat_matrix(p / np.linalg.norm(p))
        tau = np.cross(r, R.T @ grav)
        wd = (tau - np.cross(w, I * w)) / I
        e0, e = p[0], p[1:]
        pd = 0.5 * np.concatenate([[-e @ w], e0 * w + np.cross(e, w)])
        return np.concatenate([pd, wd])

    y0 = np.concatenate([[1.0, 0.0, 0.0, 0.0], np.asarray(angular_velocity, float)])
    ts = np.asarray(ts, float)
    sol = scipy.integrate.solve_ivp(f, (0.0, ts[-1]), y0, method="DOP853", t_eval=ts,
                                    rtol=REF_TOL, atol=REF_TOL)  # fmt: skip
    assert sol.success
    return np.stack([_quat_matrix(p / np.linalg.norm(p)) @ r for p in sol.y[:4].T])


# ---- four-bar --------------------------------------------------------------------------------

TOGGLE = dict(crank=0.2, coupler=0.25, rocker=0.22, ground=0.35, crank_angle=1.5,
              crank_speed=10.0, g=0.0)  # fmt: skip
"""Non-Grashof (0.2 + 0.35 > 0.25 + 0.22): the crank rocks between toggles at ±2.35 rad."""


def _perp(v):
    return np.array([-v[1], v[0]])


def _four_bar_geometry(psi, a, b, c, d, side):
    """Joint points at rocker angle ψ: B on the rocker, A the crank pin on `side` of O → B."""
    O2 = np.array([d, 0.0])
    B = O2 + c * np.array([np.cos(psi), np.sin(psi)])
    D = np.linalg.norm(B)
    along = (a**2 - b**2 + D**2) / (2 * D)
    u = B / D
    A = along * u + side * np.sqrt(max(a**2 - along**2, 0.0)) * _perp(u)
    return A, B, O2


def _four_bar_mass(psi, a, b, c, d, side, masses, inertias):
    """M(ψ): 2T/ψ̇² from the velocities at ψ̇ = 1 (ω_crank perp(A) + ω_coupler perp(B − A) =
    v_B, the loop closure differentiated)."""
    A, B, O2 = _four_bar_geometry(psi, a, b, c, d, side)
    vB = _perp(B - O2)
    wa, wb = np.linalg.solve(np.stack([_perp(A), _perp(B - A)], axis=1), vB)
    vA = wa * _perp(A)
    v = [vA / 2, vA + wb * _perp(B - A) / 2, vB / 2]
    w = [wa, wb, 1.0]
    return sum(m * vi @ vi + J * wi**2 for m, J, vi, wi in zip(masses, inertias, v, w))


def four_bar_crank_angle(ts, masses, inertias, crank, coupler, rocker, ground, crank_angle,
                         crank_speed, g=0.0):  # fmt: skip
    """The crank angle θ(t) (rad) of the four-bar without gravity, from energy conservation
    in the rocker angle: ψ̇ = √(2E / M(ψ)), DOP853 at `REF_TOL`, then θ = atan2(A)."""
    assert g == 0.0, "the reference is for g = 0 (kinetic energy conserved)"
    a, b, c, d = crank, coupler, rocker, ground
    # initial state by the closed-form assembly (branch +1, as the scene builds it)
    A0 = a * np.array([np.cos(crank_angle), np.sin(crank_angle)])
    e = np.array([d, 0.0]) - A0
    D = np.linalg.norm(e)
    along = (b**2 - c**2 + D**2) / (2 * D)
    B0 = A0 + along * e / D + np.sqrt(b**2 - along**2) * _perp(e / D)
    psi0 = np.arctan2(B0[1], B0[0] - d)
    side = np.sign(B0[0] * A0[1] - B0[1] * A0[0])  # A's side of the line O → B
    # ψ̇0 from the crank speed: ω_c perp(B − O2) = θ̇ perp(A) + ω_b perp(B − A)
    wb, wc = np.linalg.solve(np.stack([_perp(B0 - A0), -_perp(B0 - np.array([d, 0.0]))], 1),
                             -crank_speed * _perp(A0))  # fmt: skip
    args = (a, b, c, d, side, masses, inertias)
    energy = 0.5 * _four_bar_mass(psi0, *args) * wc**2
    sgn = np.sign(wc)
    ts = np.asarray(ts, float)
    sol = scipy.integrate.solve_ivp(
        lambda t, y: [sgn * np.sqrt(2 * energy / _four_bar_mass(y[0], *args))],
        (0.0, ts[-1]), [psi0], method="DOP853", t_eval=ts, rtol=REF_TOL, atol=REF_TOL)
    assert sol.success
    theta = np.array([np.arctan2(*_four_bar_geometry(p, a, b, c, d, side)[0][::-1])
                      for p in sol.y[0]])  # fmt: skip
    return theta


# ---- TLISMNI's converged run (cables) -------------------------------------------------------

REFERENCE_STEPS = (1e-4, 5e-5, 2.5e-5)
"""The cables' reference steps h, h/2, h/4 (s)."""


def richardson_reference(scene, model, hs=REFERENCE_STEPS):
    """The metric's values at the scene's save times from TLISMNI (trapezoidal, loop
    tolerances 1e-12) extrapolated from h/2 and h/4: (4 v_{h/4} − v_{h/2})/3. Its error is
    estimated by the difference from the extrapolant of (h, h/2), an O(h⁴) quantity
    larger than the reference's own error. Returns (values, error estimate, observed order
    of the raw runs: log₂ of the ratio of the differences (h, h/2) and (h/2, h/4))."""
    import tlismni_jax as tj

    ts = scene.ts
    solver = tj.TLISMNI(rtol=1e-12, atol=1e-12)
    v = []
    for h in hs:
        every = int(round((ts[1] - ts[0]) / h))
        sol = tj.simulate(model, solver, 0.0, scene.t1, h, saveat=tj.SaveAt(steps=every))
        assert np.allclose(np.asarray(sol.ts)[1:], ts, atol=1e-9)
        v.append(scene.metric(model, np.asarray(sol.q)[1:]))
    coarse, fine = (4 * v[1] - v[0]) / 3, (4 * v[2] - v[1]) / 3
    order = np.log2(max_error(v[0], v[1]) / max_error(v[1], v[2]))
    return fine, max_error(fine, coarse), float(order)


# ---- the metric and the pass rule ------------------------------------------------------------


def max_error(values, reference):
    """max over the save times of the Euclidean error (a scalar series: the absolute one)."""
    diff = np.asarray(values, float) - np.asarray(reference, float)
    if diff.ndim == 1:
        return float(np.max(np.abs(diff)))
    return float(np.max(np.linalg.norm(diff, axis=-1)))


def verdict(success, err, tol, multiple=ERROR_MULTIPLE):
    """'pass' / 'FAIL' for an adaptive run at rtol = atol = tol: a failure code passes, a
    success passes when err ≤ multiple·tol (a NaN error of a success fails)."""
    if not success:
        return "pass"
    return "pass" if err <= multiple * tol else "FAIL"


def fixed_step_verdicts(hs, errors, successes, order, constant, floor=0.0):
    """Verdicts of fixed-step runs at decreasing steps `hs`: a failure code passes; a success
    fails when err > constant·hᵖ (p = `order`), or when, for consecutive successful runs
    with errors above `floor` (the reference's own error × 10), log₂(e_h / e_{h/2})
    /log₂(h / h') leaves p ± `ORDER_SLACK`. Returns (verdicts, observed orders)."""
    hs, errors = np.asarray(hs, float), np.asarray(errors, float)
    out = ["pass" if not s else ("pass" if e <= constant * h**order else "FAIL")
           for h, e, s in zip(hs, errors, successes)]  # fmt: skip
    orders = []
    for i in range(len(hs) - 1):
        if not (successes[i] and successes[i + 1]) or errors[i + 1] <= floor:
            orders.append(float("nan"))
            continue
        p = np.log(errors[i] / errors[i + 1]) / np.log(hs[i] / hs[i + 1])
        orders.append(float(p))
        if not abs(p - order) <= ORDER_SLACK:
            out[i] = out[i + 1] = "FAIL"
    return out, orders


# ---- scenes ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Scene:
    """A scene of the matrix: `build()` the model, run to `t1`, save at `ts` (`n_save`
    equal intervals, t0 excluded), measure with `metric(model, q)` (q of shape (S, n))
    against `reference(model, ts)` (None: `richardson_reference`). `dts`: the steps of
    fixed-step TLISMNI (its default 1e-3 among them), `adams_dts` those of fixed-step Adams
    (order 4). `h2_constant`, `h4_constant`: the bounds on err/h² (trapezoidal) and err/h⁴
    (Adams, k = 4) over the horizon."""

    name: str
    build: Callable
    t1: float
    n_save: int
    metric: Callable
    reference: Callable | None
    dts: tuple
    adams_dts: tuple
    h2_constant: float
    h4_constant: float
    unit: str = "m"

    @property
    def ts(self):
        return np.linspace(0.0, self.t1, self.n_save + 1)[1:]


def _cg(model, q):
    return q[:, :3]


def _crank_angle(model, q):
    """φ in the plane; 2 atan2(e3, e0) for the Euler parameters of a rotation about z."""
    return q[:, 2] if model.frame.dim == 2 else 2 * np.arctan2(q[:, 6], q[:, 3])


def _tip(model, q):
    """The last node's position (the cables' nodal coordinates: position, then slopes)."""
    dim = model.frame.dim
    return q[:, -2 * dim:-dim]


def _rigid_reference(spin):
    if spin is None:
        return lambda model, ts: pendulum_plane_cg(ts)
    return lambda model, ts: rigid_body_about_pivot(ts, spin)


def _four_bar_reference(model, ts):
    return four_bar_crank_angle(ts, np.asarray(model.bodies.mass)[:3],
                                _axial_inertia(model), **TOGGLE)  # fmt: skip


def _axial_inertia(model):
    """Each link's moment of inertia about its CG for rotation in the plane (about z)."""
    J = np.asarray(model.bodies.inertia)
    return J if J.ndim == 1 else J[:, 2, 2]


SPIN = (0.0, 0.0, 4.0)
"""The spun pendulum's initial angular velocity (rad/s, about the vertical): a conical,
genuinely 3-D motion."""


def scenes():
    """The six scenes by name (models built lazily: `Scene.build()`)."""
    import warnings

    import tlismni_jax as tj

    def four_bar_3d():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", tj.RedundantConstraintsWarning)
            return tj.scenes.four_bar_3d(**TOGGLE)

    cable = lambda element: lambda: tj.scenes.flexible_pendulum(n_elements=2, element=element)  # noqa: E731
    # h2_constant: about 3× the measured err/h² (rigid 10.9, four-bar 83, planar cable 47),
    # h4_constant the same for Adams k = 4 (rigid 270-380; four-bar 1.7e6-2.0e6 from h = 5e-4
    # on, where the order is 3.87 (at 2e-3 and 1e-3 it is pre-asymptotic: 2.96, 3.70); planar
    # cable 2.1e6-3.7e6, the smallest step near the reference's own error);
    # for the plane pendulum the trapezoidal rule's phase error predicts
    # d ω₀³ t h² / 12 = 7.4 h² (ω₀ = 6.06 rad/s, d = 0.2 m, t = 2 s), below the bound.
    rigid = dict(t1=2.0, n_save=100, metric=_cg, dts=(2e-3, 1e-3, 5e-4),
                 adams_dts=(4e-3, 2e-3, 1e-3), h2_constant=30.0, h4_constant=1e3)
    bar = dict(t1=0.2, n_save=100, metric=_crank_angle, reference=_four_bar_reference,
               dts=(1e-3, 5e-4, 2.5e-4), adams_dts=(5e-4, 2.5e-4, 1.25e-4), h2_constant=250.0,
               h4_constant=5e6, unit="rad")
    rope = dict(t1=0.3, n_save=60, metric=_tip, reference=None, dts=(1e-3, 5e-4, 2.5e-4),
                adams_dts=(2.5e-4, 1.25e-4, 6.25e-5), h2_constant=150.0, h4_constant=1e7)
    return {s.name: s for s in (
        Scene("rigid_pendulum", tj.scenes.rigid_pendulum, reference=_rigid_reference(None),
              **rigid),
        Scene("rigid_pendulum_spun", lambda: tj.scenes.rigid_pendulum(angular_velocity=SPIN),
              reference=_rigid_reference(SPIN), **rigid),
        Scene("four_bar_toggle", lambda: tj.scenes.four_bar(**TOGGLE), **bar),
        Scene("four_bar_3d_toggle", four_bar_3d, **bar),
        Scene("planar_cable", cable("planar_cable"), **rope),
        Scene("cable_3d", cable("cable"), **rope),
    )}  # fmt: skip


TOLERANCES = {
    "tlismni_pid": (1e-4, 1e-6, 1e-8),
    "adams_pid": (1e-6, 1e-8, 1e-10),
    "tsit5_pid": (1e-6, 1e-8, 1e-10),  # the ODE solver's default PIDController(1e-8, 1e-8)
}
"""rtol = atol of the error-controlled runs; the constant-step ones run at `Scene.dts` /
`adams_dts`."""


def tolerances(driver, scene):
    if driver == "tlismni":
        return scene.dts
    if driver == "adams":
        return scene.adams_dts
    return TOLERANCES[driver]


def reference(scene, model):
    """(values at scene.ts, estimated error of the reference)."""
    if scene.reference is not None:
        return scene.reference(model, scene.ts), 1e-11
    values, est, order = richardson_reference(scene, model)
    assert abs(order - 2) < 0.2, f"TLISMNI's reference runs converge at order {order:.2f}"
    return values, est


# ---- the drivers -----------------------------------------------------------------------------

FIXED_DRIVERS = ("tlismni", "adams")
ADAPTIVE_DRIVERS = ("tlismni_pid", "adams_pid", "tsit5_pid")
DRIVERS = ("tlismni", "tlismni_pid", "adams_pid", "adams", "tsit5_pid")
"""`tj.simulate` with `TLISMNI()`, `Adams()` or `ODE(diffrax.Tsit5())`, each solver at its
defaults, at constant steps (`tlismni`, `adams`) or with `diffrax.PIDController` (`_pid`)."""
ORDER = {"tlismni": 2, "adams": 4}
"""Global order of the constant-step runs: trapezoidal Newmark, Adams PECE k = 4 (default)."""


@dataclasses.dataclass
class Run:
    """One run: the metric's values at the scene's save times, the step count, whether it
    succeeded, and the result code's name."""

    values: np.ndarray
    steps: int
    success: bool
    result: str


def _name(code):
    """The result code's name, its item in `tj.RESULTS`."""
    import tlismni_jax as tj

    return next(name for name, item in tj.RESULTS._name_to_item.items() if bool(code == item))


SOLVERS = {"tlismni": "TLISMNI", "tlismni_pid": "TLISMNI", "adams": "Adams",
           "adams_pid": "Adams", "tsit5_pid": "ODE"}


def run(driver, scene, model, tol):
    """Run `driver` on `scene` through `tj.simulate` at tolerance `tol` (rtol = atol of a
    `diffrax.PIDController`, as JAX arrays so one compiled program serves every tolerance)
    or, at constant steps, step `tol`, with throw=False. A `tj.SimulationError` raised all
    the same is returned as a failed run."""
    import diffrax
    import jax.numpy as jnp

    import tlismni_jax as tj

    ts, t1 = scene.ts, scene.t1
    solver = {"TLISMNI": tj.TLISMNI(), "Adams": tj.Adams(),
              "ODE": tj.ODE(diffrax.Tsit5())}[SOLVERS[driver]]  # fmt: skip
    if driver in FIXED_DRIVERS:
        kw = dict(dt0=tol, stepsize_controller=diffrax.ConstantStepSize())
    else:
        kw = dict(stepsize_controller=diffrax.PIDController(rtol=jnp.asarray(tol),
                                                            atol=jnp.asarray(tol)))
    try:
        sol = tj.simulate(model, solver, 0.0, t1, saveat=tj.SaveAt(t0=False, ts=ts),
                          throw=False, **kw)  # fmt: skip
    except tj.SimulationError as e:
        return Run(np.full(len(ts), np.nan), 0, False, f"SimulationError: {e}"[:80])
    assert not bool(sol.succeeded) or np.allclose(np.asarray(sol.ts), ts, atol=1e-9)
    return Run(scene.metric(model, np.asarray(sol.q)), int(sol.stats["num_steps"]),
               bool(sol.succeeded), _name(sol.result))
