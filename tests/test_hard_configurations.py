"""Hard configurations (issue 7): redundant constraints, singular positions, a 3-D pendulum
whose independent coordinates go singular, initial conditions far from the constraint
manifold, HHT at the ends of its range.

Compile time dominates: every run goes through `run`, which calls the compiled time loop
with a traced step size, so one program per (model structure, solver, number of steps)
serves every dt. The planar four-bar runs (crank-rocker, non-Grashof, parallelogram) share
one structure and the number of steps `N_PLANAR`."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import tlismni_jax as tj
from tlismni_jax._linalg.dense import independent_rows
from tlismni_jax._model.redundancy import _evaluate
from tlismni_jax._simulate import check_init_result, initial_state, integrate

N_PLANAR = 400  # steps of every planar four-bar run (0.4 s at dt = 1e-3)
CRANK_ROCKER = dict(crank=0.1, coupler=0.3, rocker=0.25, ground=0.3)
NON_GRASHOF = dict(crank=0.2, coupler=0.25, rocker=0.22, ground=0.35)  # 0.55 > 0.47
PARALLELOGRAM = dict(crank=0.1, coupler=0.3, rocker=0.1, ground=0.3)
#: How a step's loops report failure (the outer loop's divergence code where it exists).
LOOP_FAILURES = tuple(getattr(tj.RESULTS, c) for c in (
    "outer_max_iterations", "inner_max_iterations", "outer_diverged") if hasattr(tj.RESULTS, c))


def run(model, solver, dt, n, every=10):
    """`simulate` with a traced dt: the same compiled program for every dt (n steps)."""
    state, result = initial_state(model, solver, 0.0, None, None)
    state = check_init_result(result, state)
    h = jnp.asarray(dt, model.dtype)
    return integrate(model, solver, state, h, h, n, tj.SaveAt(steps=every))


def crank_angle(model, q):
    """The crank's rotation about z: φ in the plane, 2 atan2(e3, e0) for Euler parameters
    of a rotation about z (the crank body is listed first)."""
    q = np.asarray(q)
    if model.frame.dim == 2:
        return q[..., 2]
    return 2 * np.arctan2(q[..., 6], q[..., 3])


def energy(model, sol):
    return np.asarray(tj.energies(model, sol)["total"])


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def jacobian(model, q):
    """C_q at q (t = 0), compiled (`_evaluate`: one program per model structure)."""
    return _evaluate(model, q, 0.0)[1]


def residuals(model, sol):
    """max ‖C‖∞ and max ‖C_q q̇‖∞ over the saved states (scleronomic models: C_t = 0)."""
    pos = vel = 0.0
    for q, qd in zip(np.asarray(sol.q), np.asarray(sol.qd)):
        C, Cq = _evaluate(model, q, 0.0)
        pos, vel = max(pos, np.max(np.abs(C))), max(vel, np.max(np.abs(Cq @ qd)))
    return pos, vel


@pytest.fixture(scope="module")
def planar():
    """The crank-rocker, planar, with the masses of the 3-D one (bars of square section
    `width` = 0.02 m: mass per unit thickness ρ·width), so that both are one mechanism."""
    return tj.scenes.four_bar(**CRANK_ROCKER, crank_angle=1.0, crank_speed=5.0,
                              density=7800.0 * 0.02)  # fmt: skip


@pytest.fixture(scope="module")
def spatial():
    with pytest.warns(tj.RedundantConstraintsWarning, match="3 redundant") as record:
        model = tj.scenes.four_bar_3d(**CRANK_ROCKER, crank_angle=1.0, crank_speed=5.0)
    return model, str(record[0].message)


@pytest.fixture(scope="module")
def pendulum():
    return tj.scenes.rigid_pendulum(angular_velocity=(0.0, 0.0, 4.0))


N_PENDULUM = 300  # steps of every pendulum run
#: HHT at α = −1/3 on a fixed partition: the order test (t ≤ 0.3 s, before the partition
#: goes singular) and the failure of `repartition=tj.Fixed()` share its program.
HHT_NEVER = tj.TLISMNI(integrator=tj.HHT(alpha=-1 / 3), repartition=tj.Fixed(), rtol=1e-12,
                       atol=1e-12)  # fmt: skip


@pytest.fixture(scope="module")
def pendulum_default(pendulum):
    """The spinning pendulum, default solver, 300 steps of 2 ms."""
    return run(pendulum, tj.TLISMNI(), 2e-3, N_PENDULUM)


# ---- 1-2. redundant constraints: the planar four-bar built in 3-D -----------------------------


def test_independent_rows_ignore_rounding_in_ties():
    """Full pivoting takes, among entries tied with the largest to 1e-10, the one of the
    row listed first, so rounding in the last bits of C_q (another compiler's, as in the
    four-bar below under `jax_disable_most_optimizations`) keeps the same rows: rows 0 and 1
    equal, perturbed by ±4 ulp at random, keep rows 0 and 2 in every draw (a plain argmax
    keeps rows 1 and 2 in 17 of these 20 draws)."""
    A = np.array([[1.0, 2.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 3.0]])
    rng = np.random.default_rng(0)
    for _ in range(20):
        noisy = A * (1 + 4 * np.finfo(float).eps * rng.choice([-1.0, 1.0], A.shape))
        rows, pivots = independent_rows(noisy, 1e-9)
        assert rows.tolist() == [0, 2] and len(pivots) == 2


def test_four_bar_3d_redundancy_is_found_and_named(spatial):
    """4 revolutes × 5 + 3 normalizations = 23 equations on 21 coordinates; in the plane the
    12 out-of-plane equations (z and two axis tilts per joint) act on 9 out-of-plane
    freedoms, so rank C_q = 20 and 3 equations are redundant. Which 3 is the pivoting's
    choice; they must be out-of-plane ones, and each row of C_q must be the reported
    combination of kept rows (to round-off: the coefficients are a least-squares solve)."""
    model, message = spatial
    assert (model.n_coordinates, model.n_all_constraints, model.n_constraints) == (21, 23, 20)
    assert model.n_dof == 1
    dropped = model.redundant_constraint_names()
    assert len(dropped) == 3 and all(n.endswith(("[2]", "[3]", "[4]")) for n in dropped)
    assert all(n in message for n in dropped)
    report = tj.redundant_constraints(model)
    assert report.rank == 20 and report.consistent and report.structural
    assert set(report.redundant) == set(dropped)
    Cq = jacobian(dataclasses.replace(model, constraint_rows=None), model.q0)
    names = model.all_constraint_names()
    for name, combo in report.combinations.items():
        row = sum(c * Cq[names.index(k)] for k, c in combo.items())
        np.testing.assert_allclose(row, Cq[names.index(name)], atol=1e-12)
    lam = model.full_multipliers(jnp.ones(20))
    assert lam.shape == (23,) and float(jnp.sum(lam[model.redundant_rows])) == 0.0


def _body_wrenches(model, state):
    """The generalized reaction forces C_qᵀλ of each body as (F, n): the force and, from the
    rotational coordinates, the torque about the centre of mass — n_z = f_φ in the plane,
    n = ½ E(p) f_p for Euler parameters (f_p = 2Eᵀn; E p = 0 drops the normalization's
    share). Also the accelerations (R̈, ω̇), ω̇ = 2 E(p) p̈ (Ė ṗ = 0)."""
    full = dataclasses.replace(model, constraint_rows=None)  # C_qᵀλ with the dropped λ = 0
    f = jacobian(full, state.q).T @ np.asarray(model.full_multipliers(state.lam))
    q, a = np.asarray(state.q), np.asarray(state.qdd)
    out = []
    for k in range(3):
        if model.frame.dim == 2:
            fk, ak = f[3 * k:3 * k + 3], a[3 * k:3 * k + 3]
            out.append((np.r_[fk[:2], 0.0, 0.0, 0.0, fk[2]], np.r_[ak[:2], 0.0, 0.0, 0.0, ak[2]]))
        else:
            fk, ak, p = f[7 * k:7 * k + 7], a[7 * k:7 * k + 7], q[7 * k + 3:7 * k + 7]
            E = np.c_[-p[1:], _skew(p[1:]) + p[0] * np.eye(3)]  # E(p) = [−e, ẽ + e0 I]
            out.append((np.r_[fk[:3], 0.5 * E @ fk[3:]], np.r_[ak[:3], 2 * E @ ak[3:]]))
    return np.array([w for w, _ in out]), np.array([acc for _, acc in out])


def test_reduced_model_has_the_reactions_of_the_planar_model(planar, spatial):
    """The generalized reaction forces C_qᵀλ = Q − M q̈ are unique, unlike their split among
    redundant equations: at the same moving state (crank at 5 rad/s), the reduced 3-D model
    gives every body the force and torque of the non-redundant planar model (to the eq.-5
    round-off, 1e-9 relative), and no out-of-plane force or torque; the same accelerations
    too. The dropped equations carry λ = 0."""
    model, _ = spatial
    w, acc = {}, {}
    for key, m in (("planar", planar), ("spatial", model)):
        state, result = initial_state(m, tj.TLISMNI(), 0.0, None, None)
        assert result == tj.RESULTS.successful
        w[key], acc[key] = _body_wrenches(m, state)
    scale = np.max(np.abs(w["planar"]))
    assert scale > 1.0  # gravity and centripetal loads
    np.testing.assert_allclose(w["spatial"], w["planar"], atol=1e-9 * scale)
    np.testing.assert_allclose(acc["spatial"], acc["planar"],
                               atol=1e-9 * np.max(np.abs(acc["planar"])))  # fmt: skip


@pytest.fixture(scope="module")
def four_bar_runs(planar, spatial):
    """Planar and 3-D crank-rocker at h = 1e-3 and h/2 (N_PLANAR steps each: 0.4 s, 0.2 s)."""
    model3, _ = spatial
    return {(key, dt): run(m, tj.TLISMNI(), dt, N_PLANAR)
            for key, m in (("planar", planar), ("spatial", model3))
            for dt in (1e-3, 5e-4)}  # fmt: skip


def test_planar_and_3d_four_bar_agree(planar, spatial, four_bar_runs):
    """The two models integrate different coordinates (x, y, φ against positions and Euler
    parameters), so their trapezoidal solutions differ at O(h²) — measured 1.2e-5 rad at
    h = 1e-3 and a quarter of that at h/2. Both converge to the same motion: the Richardson
    extrapolants (4 θ(h/2) − θ(h))/3 agree to O(h³) (a partition switch breaks the even
    expansion of the 3-D run), measured ~1e-9 rad; 1e-8 is asserted, 100× below the raw
    difference. The 3-D model's dropped equations hold along the motion to the kept ones'
    tolerance (they are implied, not imposed)."""
    model3, _ = spatial
    theta = {}
    for (key, dt), sol in four_bar_runs.items():
        assert sol.result == tj.RESULTS.successful
        m = planar if key == "planar" else model3
        every = 1 if dt == 1e-3 else 2  # the saved times common to both: t = 0.01 k ≤ 0.2 s
        theta[key, dt] = crank_angle(m, sol.q)[: 20 * every + 1 : every][1:]
    raw = {dt: np.max(np.abs(theta["planar", dt] - theta["spatial", dt])) for dt in (1e-3, 5e-4)}
    assert 2.5 < raw[1e-3] / raw[5e-4] < 6  # second order
    rich = {k: (4 * theta[k, 5e-4] - theta[k, 1e-3]) / 3 for k in ("planar", "spatial")}
    assert np.max(np.abs(rich["planar"] - rich["spatial"])) < 1e-8 < raw[5e-4] / 10
    sol = four_bar_runs["spatial", 1e-3]
    C_all = jax.vmap(lambda q: model3.all_constraints(q, 0.0))(sol.q)
    assert float(jnp.max(jnp.abs(C_all))) < 1e-11
    for (key, dt), s in four_bar_runs.items():  # bounded energy error, O(h²)
        E = energy(planar if key == "planar" else model3, s)
        assert np.max(np.abs(E - E[0])) < 2e-3 * abs(E[0]), (key, dt)


# ---- conflicting, redundant-as-error, singular initial configuration ---------------------------


def _double_pin(offset):
    """A planar bar pinned twice at its left end (x = 0), to ground points `offset` apart:
    built with coincident pins, then pin_b's ground point moved."""
    b = tj.ModelBuilder(dim=2)
    bar = b.add_box("bar", size=(0.4, 0.02), density=7800, position=(0.2, 0))
    b.add_revolute(b.ground, bar, point=(0, 0), name="pin_a")
    b.add_revolute(b.ground, bar, point=(0, 0), name="pin_b")
    model = b.build(project=False)
    return eqx.tree_at(lambda m: m.joints[0].s_i, model,
                       model.joints[0].s_i.at[1, 0].set(offset))  # fmt: skip


def test_conflicting_constraints_are_named():
    """Two pins at the same point of the bar, to ground points 1 mm apart: C_q has rank 2 of
    4 everywhere, and the x equations conflict. The least-squares configuration splits the
    conflict, ±0.5 mm; the error names the two conflicting equations and only them."""
    report = tj.redundant_constraints(_double_pin(1e-3))
    assert set(report.conflicting) == {"pin_a[0]", "pin_b[0]"} and report.rank == 2
    np.testing.assert_allclose(np.abs(list(report.conflicting.values())), 5e-4, rtol=1e-9)
    with pytest.raises(ValueError, match="could not be projected") as e:
        tj.make_consistent(_double_pin(1e-3))
    msg = str(e.value)
    assert "pin_a[0] =" in msg and "pin_b[0] =" in msg
    assert "pin_a[1] =" not in msg and "pin_b[1] =" not in msg


def test_consistent_redundancy_removed_or_refused():
    """The same bar with coincident pins: consistent, removed with a warning naming the
    dropped equations by default; an error naming them with `redundant="error"`. A dropped
    equation that stops holding (its pin moved after the decision) is caught by `init`."""
    with pytest.raises(ValueError, match=r"redundant or conflicting(.|\n)*pin_b\[0\], pin_b\[1\]"):
        tj.make_consistent(_double_pin(0.0), redundant="error")
    with pytest.warns(tj.RedundantConstraintsWarning, match=r"pin_b\[0\], pin_b\[1\]"):
        model = tj.remove_redundant_constraints(_double_pin(0.0))
    assert model.constraint_names() == ["pin_a[0]", "pin_a[1]"]
    assert model.redundant_constraint_names() == ["pin_b[0]", "pin_b[1]"]
    assert model.n_constraints == 2 and model.n_dof == 1
    _, result = initial_state(model, tj.TLISMNI(), 0.0, None, None)
    assert result == tj.RESULTS.successful
    # pin_b's ground point moved after the decision: `init` checks the dropped equations
    moved = eqx.tree_at(lambda m: m.joints[0].s_i, model, model.joints[0].s_i.at[1, 0].set(1e-3))
    _, result = initial_state(moved, tj.TLISMNI(), 0.0, None, None)
    assert result == tj.RESULTS.redundant_constraints_violated


def test_singular_initial_configuration_is_not_redundancy():
    """A parallelogram assembled at its change point (all links collinear, θ = 0): C_q has
    rank 7 of 8 there, but only there — the dependent equation stops holding (at O(δ²))
    once the linkage moves. Dropping it would add a spurious degree of freedom, so it is an
    error that says what the configuration is."""
    with pytest.raises(ValueError, match="singular configuration"):
        tj.scenes.four_bar(**PARALLELOGRAM, crank_angle=0.0)


# ---- 3. planar four-bars through singular positions -----------------------------------------


def test_toggle_position_needs_repartitioning():
    """A non-Grashof four-bar (no link turns fully) without gravity, sent towards the
    crank's limit θ* (coupler and rocker collinear, cos θ* = (a² + d² − (b + c)²)/2ad): the
    initial independent coordinate is the crank angle, stationary along the mechanism's
    path at θ*, so the dependent block C_qd is singular there. With `repartition=tj.Fixed()`
    the step that reaches it fails (a RESULTS code, the state finite and frozen); the
    default carries the linkage around its whole loop (every link reverses), with the
    constraints at tolerance and the energy error bounded: transient spikes at the toggles
    that recover (max 3.9e-4 of E over every 10th step at h = 1e-3, 5.4e-4 over every 5th;
    a quarter at h/2: O(h²), not drift)."""
    a, b, c, d = (NON_GRASHOF[k] for k in ("crank", "coupler", "rocker", "ground"))
    limit = np.arccos((a**2 + d**2 - (b + c) ** 2) / (2 * a * d))
    model = tj.scenes.four_bar(**NON_GRASHOF, crank_angle=1.5, crank_speed=10.0, g=0.0)
    never = run(model, tj.TLISMNI(repartition=tj.Fixed()), 1e-3, N_PLANAR)
    assert any(never.result == c for c in LOOP_FAILURES)
    assert model.coordinate_names()[int(never.final_state.ind[0])] == "crank.phi"
    assert abs(float(never.final_state.q[2]) - limit) < 0.01
    assert np.all(np.isfinite(np.asarray(never.q)))
    sol = run(model, tj.TLISMNI(), 1e-3, N_PLANAR)
    assert sol.result == tj.RESULTS.successful
    assert int(np.sum(sol.repartitioned)) >= 2
    theta = np.asarray(sol.q[:, 2])
    assert theta.max() > limit - 0.01 and theta.min() < -1.5  # both limits approached
    pos, vel = residuals(model, sol)
    assert pos < 1e-11 and vel < 1e-10
    E = energy(model, sol)
    assert np.max(np.abs(E - E[0])) < 1e-3 * E[0]


def _parallelogram():
    theta0, omega = np.pi / 2, 10.0
    model = tj.scenes.four_bar(**PARALLELOGRAM, crank_angle=theta0, crank_speed=omega, g=0.0)
    return model, theta0, omega


POLICIES = {"every_step": tj.EveryStep(), "never": tj.Fixed(),
            "on_ill_conditioning": tj.OnIllConditioning()}  # fmt: skip


@pytest.mark.parametrize("policy", [
    "every_step", "never", pytest.param("on_ill_conditioning", marks=pytest.mark.slow)])
def test_parallelogram_passes_its_change_point(policy):
    """A parallelogram (a = c, b = d) without gravity turns uniformly, θ = θ0 + ωt exactly,
    and reaches its change point at θ = π (all links collinear), where C_q loses rank for
    every partition and the parallelogram and anti-parallelogram branches cross. There λ is
    ill-determined along the vanishing singular direction (amplified by 1/σ_min), while the
    constraint force C_qᵀλ the outer loop tests stays well defined, and the accelerations'
    round-off floor (κ(C_qd)-amplified) is accepted as such (`_position_resolution`). With
    the default tolerances, in every repartition mode, the linkage carries through and
    stays on the parallelogram branch: against the exact motion, crank angle θ0 + ωt, rocker
    ∥ crank, coupler level to 1e-6 rad (measured 2e-7, 1.5e-8 and 4e-7 rad for every_step,
    never, on_ill_conditioning: round-off at the crossing step; 1e-9 before it), and the
    energy (all kinetic) conserved to 1e-6 E (measured ≤ 3.2e-7)."""
    model, theta0, omega = _parallelogram()
    sol = run(model, tj.TLISMNI(repartition=POLICIES[policy]), 1e-3, N_PLANAR)
    assert sol.result == tj.RESULTS.successful
    ts, q = np.asarray(sol.ts), np.asarray(sol.q)
    assert theta0 + omega * ts[-1] > np.pi + 1.0  # well past the change point
    before = ts < (np.pi - theta0) / omega - 2e-3
    np.testing.assert_allclose(q[before, 2], theta0 + omega * ts[before], atol=1e-9)
    np.testing.assert_allclose(q[:, 2], theta0 + omega * ts, atol=1e-6)
    np.testing.assert_allclose(q[:, 8], q[:, 2], atol=1e-6)  # rocker ∥ crank
    np.testing.assert_allclose(q[:, 5], 0.0, atol=1e-6)  # coupler level
    E = energy(model, sol)
    assert np.max(np.abs(E - E[0])) < 1e-6 * E[0]


@pytest.mark.slow
def test_parallelogram_passes_with_looser_tolerance():
    """The same parallelogram with rtol = atol = 1e-6: the same motion through the change
    point (θ = θ0 + ωt, rocker = crank angle, coupler level), energy error 1.7e-7 of E,
    as at the default tolerances: the crossing step's round-off, not the tolerance."""
    model, theta0, omega = _parallelogram()
    sol = run(model, tj.TLISMNI(rtol=1e-6, atol=1e-6), 1e-3, N_PLANAR)
    assert sol.result == tj.RESULTS.successful
    ts, q = np.asarray(sol.ts), np.asarray(sol.q)
    assert theta0 + omega * ts[-1] > np.pi + 1.0
    np.testing.assert_allclose(q[:, 2], theta0 + omega * ts, atol=1e-5)
    np.testing.assert_allclose(q[:, 8], q[:, 2], atol=1e-5)  # rocker ∥ crank
    np.testing.assert_allclose(q[:, 5], 0.0, atol=1e-5)  # coupler level
    E = energy(model, sol)
    assert np.max(np.abs(E - E[0])) < 1e-6 * E[0]


# ---- 4. the 3-D pendulum whose independent coordinates go singular --------------------------


def test_spinning_pendulum_needs_repartitioning(pendulum, pendulum_default):
    """The seed's bar released from the horizontal with a spin of 4 rad/s about the
    vertical: a conical, 3-D swing. At init full pivoting makes e0 dependent; e0 → 0 as the
    bar turns over (at t ≈ 0.48 s), where the dependent block is singular: with
    `repartition=tj.Fixed()` that step fails with a loop's RESULTS code (here under HHT,
    whose program the order test shares; Newmark fails at the same step). The default
    re-partitions and carries it through: constraints at the inner tolerance, energy error
    ~1e-4 J at h = 2e-3 (4e-5 of m g L/2), bounded."""
    never = run(pendulum, HHT_NEVER, 2e-3, N_PENDULUM, every=1)
    assert any(never.result == c for c in LOOP_FAILURES)
    assert 0.4 < float(never.t_final) < 0.55
    assert 3 not in np.asarray(never.final_state.ind)  # e0 (coordinate 3) was dependent
    assert abs(float(never.final_state.q[3])) < 0.05
    assert np.all(np.isfinite(np.asarray(never.q)))
    sol = pendulum_default
    assert sol.result == tj.RESULTS.successful
    assert int(np.sum(sol.repartitioned)) >= 1
    pos, vel = residuals(pendulum, sol)
    assert pos < 1e-12 and vel < 1e-11
    E = energy(pendulum, sol)
    mgd = 7800 * 0.4 * 0.02 * 0.02 * 9.81 * 0.2
    assert np.max(np.abs(E - E[0])) < 1e-4 * mgd


# ---- 5. initial conditions far from the constraint manifold ---------------------------------


def _rotation(p):
    """A(p) = (e0² − e·e) I + 2 e eᵀ + 2 e0 ẽ (NumPy, for the optimizer below)."""
    e0, e = p[0], p[1:]
    return (e0**2 - e @ e) * np.eye(3) + 2 * np.outer(e, e) + 2 * e0 * _skew(e)


def _pendulum_nearest(q0, s):
    """min |q − q0| over the pendulum's manifold {(−A(p)s, p): |p| = 1} by BFGS from 20
    random quaternions: the global nearest point, independently of `init`."""

    def dist2(x):
        p = x / np.linalg.norm(x)
        return np.sum((-_rotation(p) @ s - q0[:3]) ** 2) + np.sum((p - q0[3:]) ** 2)

    rng = np.random.default_rng(1)
    best = min((scipy.optimize.minimize(dist2, rng.standard_normal(4), method="BFGS",
                                        options=dict(gtol=1e-12)) for _ in range(20)),
               key=lambda r: r.fun)  # fmt: skip
    return np.sqrt(best.fun)


def _init_at(model, q0):
    """`init` from q0, with the program compiled for `model` (q0 is a leaf of the model)."""
    return initial_state(eqx.tree_at(lambda m: m.q0, model, jnp.asarray(q0)), tj.TLISMNI(),
                         0.0, None, None)  # fmt: skip


@pytest.mark.parametrize("offset, scale", [((0.3, -0.1, 0.2), 1.5), ((0.6, 0.3, 0.0), 0.5)])
def test_far_initial_state_projects_to_the_nearest_point(pendulum, offset, scale):
    """q0 0.3–0.7 m off for a 0.4 m bar, its Euler parameters scaled by 1.5 or 0.5: `init`
    lands on the manifold (C = 0 to 1e-12) at a KKT point — q − q0 normal to it, its
    tangential part 1e-12 of |q − q0| — that is the global nearest point (20-start BFGS
    over the unit quaternions, to 1e-8). The fixed-point projection this replaced (kept on
    the sparse path) stopped off the manifold beyond ~0.5 m."""
    q0 = np.asarray(pendulum.q0).copy()
    q0[:3] += offset
    q0[3:] *= scale
    state, result = _init_at(pendulum, q0)
    assert result == tj.RESULTS.successful
    q = np.asarray(state.q)
    assert float(jnp.max(jnp.abs(pendulum.constraints(state.q, 0.0)))) < 1e-12
    Cq = jacobian(pendulum, state.q)
    null = np.linalg.svd(Cq)[2][Cq.shape[0]:]
    assert np.linalg.norm(null @ (q - q0)) < 1e-12 * np.linalg.norm(q - q0)
    s = np.array([-0.2, 0.0, 0.0])  # the pivot in body axes
    assert np.linalg.norm(q - q0) < _pendulum_nearest(q0, s) + 1e-8


def test_far_initial_state_of_a_four_bar(planar):
    """The planar four-bar from q0 moved 5 cm and 0.3 rad per coordinate (links of 0.1–0.3
    m): projected onto the manifold at a KKT point that is a local minimum of the distance
    (the Hessian of the Lagrangian, I + Σ w_k ∇²C_k, positive definite on the tangent
    space)."""
    rng = np.random.default_rng(2)
    q0 = np.asarray(planar.q0) + np.tile([0.05, 0.05, 0.3], 3) * rng.choice([-1, 1], 9)
    state, result = _init_at(planar, q0)
    assert result == tj.RESULTS.successful
    q = state.q
    assert float(jnp.max(jnp.abs(planar.constraints(q, 0.0)))) < 1e-12
    Cq = jacobian(planar, q)
    null = np.linalg.svd(Cq)[2][8:]
    dq = np.asarray(q) - q0
    assert np.linalg.norm(null @ dq) < 1e-12 * np.linalg.norm(dq)
    w = np.linalg.lstsq(Cq.T, -dq, rcond=None)[0]  # q − q0 + C_qᵀw = 0
    # ∇²(wᵀC) by central differences of C_qᵀw (error ~1e-10, against eigenvalues O(1))
    eps, x = 1e-5, np.asarray(q)
    H = np.eye(9) + np.array([(jacobian(planar, x + eps * e).T @ w
                               - jacobian(planar, x - eps * e).T @ w) / (2 * eps)
                              for e in np.eye(9)])  # fmt: skip
    assert np.min(np.linalg.eigvalsh(null @ (H + H.T) / 2 @ null.T)) > 0.1


def test_unreachable_configuration_is_reported(planar):
    """The rocker's ground pivot moved to 1 m (a + b + c = 0.65 m: the loop cannot close):
    `init` returns `inconsistent_initial_state`, `simulate` raises it as a ValueError, and
    `make_consistent` (what `build` does) names the conflicting equations — every pin's, the
    loop pulls on all of them. The scene refuses such a geometry up front."""
    pivots = planar.joints[0].s_i.at[3].set(jnp.array([1.0, 0.0]))  # rocker_pivot's ground point
    model = eqx.tree_at(lambda m: m.joints[0].s_i, planar, pivots)
    _, result = initial_state(model, tj.TLISMNI(), 0.0, None, None)
    assert result == tj.RESULTS.inconsistent_initial_state
    with pytest.raises(ValueError, match="could not be projected"):
        tj.simulate(model, tj.TLISMNI(), 0.0, 0.01, 1e-3)
    with pytest.raises(ValueError, match=r"could not be projected(.|\n)*Conflicting equations"
                                         r"(.|\n)*rocker_pivot\[0\]"):  # fmt: skip
        tj.make_consistent(model)
    with pytest.raises(ValueError, match="cannot be assembled"):
        tj.scenes.four_bar(crank=0.1, coupler=0.3, rocker=0.25, ground=1.0)


# ---- 6. HHT at α = 0 and α = −1/3 -----------------------------------------------------------


def hht_recurrence(alpha, h_omega, n, x0=0.1):
    """x_k of HHT-α on x'' = −ω²x from rest at x0, h = 1 (closed form: the amplification
    matrix A of (x, v, a) from eqs. 6–7 and a_{k+1} = −ω²[(1 + α)x_{k+1} − αx_k], ω = hω),
    and A's spectral radius ρ."""
    g, b, w2 = 0.5 - alpha, (1 - alpha) ** 2 / 4, h_omega**2
    L = np.array([[1, 0, -b], [0, 1, -g], [w2 * (1 + alpha), 0, 1]])
    R = np.array([[1, 1, 0.5 - b], [0, 1, 1 - g], [w2 * alpha, 0, 0]])
    A = np.linalg.solve(L, R)
    s, xs = np.array([x0, 0.0, -w2 * x0]), [x0]
    for _ in range(n):
        s = A @ s
        xs.append(s[0])
    return np.array(xs), max(abs(np.linalg.eigvals(A)))


def test_hht_damps_as_its_amplification_matrix(pendulum):
    """The bar hanging down, swung by θ0 = 1e-4 rad: a linear oscillator, ω² = m g d / I_O
    (to O(θ0) in relative terms), stepped at hω = 1 with HHT at α = −1/3. TLISMNI reproduces
    the closed-form HHT recurrence for θ over 300 steps to 1e-4 θ0 (measured 1.4e-5 θ0: the
    pendulum's nonlinearity), hence HHT's numerical damping: the spectral radius per step
    is ρ = 0.9893, the amplitude after 300 steps ρ^300 = 4% of θ0. At α = −0.1 the same
    closed form gives ρ = 0.9939 and at α = 0 ρ = 1 (no damping); the flexible pendulum
    compares the runs (`test_hht_third_damps_the_flexible_pendulum_faster`)."""
    theta0 = 1e-4
    hanging = tj.scenes.rigid_pendulum(initial_angle=np.pi / 2 - theta0)
    model = eqx.tree_at(lambda m: (m.q0, m.qd0), pendulum, (hanging.q0, 0 * hanging.qd0))
    L, H, g = 0.4, 0.02, 9.81
    omega = np.sqrt(g * L / 2 / ((L**2 + H**2) / 12 + (L / 2) ** 2))
    sol = run(model, HHT_NEVER, 1 / omega, N_PENDULUM, every=1)
    assert sol.result == tj.RESULTS.successful
    q = np.asarray(sol.q)
    theta = np.arctan2(q[:, 0], -q[:, 2])
    xs, rho = hht_recurrence(-1 / 3, 1.0, N_PENDULUM, x0=theta[0])
    np.testing.assert_allclose(theta, xs, atol=1e-4 * theta0)
    assert np.max(np.abs(theta[-10:])) < 0.06 * theta0  # ρ^300 = 0.040, to the phase
    rhos = [hht_recurrence(alpha, 1.0, 1)[1] for alpha in (-1 / 3, -0.1, 0.0)]
    assert rhos[0] < 0.99 < rhos[1] < 0.995 and abs(rhos[2] - 1) < 1e-12


def test_hht_alpha_zero_is_the_trapezoidal_rule(pendulum):
    """HHT(α = 0) is Newmark's trapezoidal rule (γ = 1/2, β = 1/4, no weighting): a step
    traces to the very same program (jaxpr), so the numbers are bitwise the same
    (`test_hht_alpha_zero_runs_bitwise_as_newmark` runs both)."""
    state, _ = initial_state(pendulum, tj.TLISMNI(), 0.0, None, None)

    def program(integrator):
        solver = tj.TLISMNI(integrator=integrator)
        return str(jax.make_jaxpr(lambda s: solver.step(pendulum, s, 2e-3))(state))

    assert program(tj.HHT(alpha=0.0)) == program(tj.Newmark())
    assert program(tj.HHT(alpha=-0.1)) != program(tj.Newmark())  # the comparison can fail


def test_hht_third_is_second_order(pendulum):
    """HHT at α = −1/3 on the spinning pendulum: the differences of q at t = 0.3 s between
    runs at h, h/2, h/4 (h = 4 ms, one partition throughout) fall by 2^p per halving;
    p = 2 ± 0.2 is asserted (ratio 3.4–4.6; the h³ term is ~hω ≈ 5% of the h² one)."""
    hs = [4e-3, 2e-3, 1e-3]
    t = N_PENDULUM * hs[-1]
    q = {}
    for h in hs:
        sol = run(pendulum, HHT_NEVER, h, N_PENDULUM, every=1)
        k = int(round(t / h))
        assert sol.failed_step < 0 or sol.failed_step >= k  # no failure before t
        q[h] = np.asarray(sol.q[k])
    diffs = [np.max(np.abs(q[a] - q[b])) for a, b in zip(hs, hs[1:])]
    assert 3.4 < diffs[0] / diffs[1] < 4.6, diffs


def test_hht_alpha_outside_its_range_is_refused():
    for alpha in (-1 / 3 - 1e-6, 1e-6, -0.5):
        with pytest.raises(ValueError, match=r"alpha in \[-1/3, 0\]"):
            tj.HHT(alpha=alpha)
    assert tj.HHT(alpha=-1 / 3).beta == pytest.approx(4 / 9)
    assert tj.HHT(alpha=0.0).gamma == 0.5


# ---- slow variants ---------------------------------------------------------------------------


@pytest.mark.slow
def test_redundant_model_moves_as_the_non_redundant_one(spatial):
    """The reduced 3-D four-bar and the revolute–spherical–universal–revolute one (20
    independent equations, no redundancy) have the same coordinates and the same manifold,
    and TLISMNI picks the same partition: the trajectories agree to round-off over 0.4 s,
    and the generalized reaction forces C_qᵀλ at every saved step to 1e-9 relative."""
    model, _ = spatial
    rsur = tj.scenes.four_bar_3d(**CRANK_ROCKER, crank_angle=1.0, crank_speed=5.0,
                                 joints="rsur")  # fmt: skip
    assert rsur.n_constraints == rsur.n_all_constraints == 20
    a, b = (run(m, tj.TLISMNI(), 1e-3, N_PLANAR) for m in (model, rsur))
    assert a.result == b.result == tj.RESULTS.successful
    np.testing.assert_allclose(a.q, b.q, atol=1e-12)
    for k in range(0, a.q.shape[0], 8):
        fa = jacobian(model, a.q[k]).T @ np.asarray(a.lam[k])
        fb = jacobian(rsur, b.q[k]).T @ np.asarray(b.lam[k])
        np.testing.assert_allclose(fa, fb, atol=1e-9 * np.max(np.abs(fb)))


@pytest.mark.slow
def test_hht_third_damps_the_flexible_pendulum_faster():
    """The seed's flexible pendulum (3 planar ANCF cable elements) at h = 2.5e-4 (the fixed
    point's limit, hω_max ≈ 2: the highest modes are where HHT damps): HHT at α = −1/3
    removes more energy over 0.2 s than α = −0.1; neither gains any."""
    model = tj.scenes.flexible_pendulum(n_elements=3, element="planar_cable")
    loss = {}
    for alpha in (-1 / 3, -0.1):
        sol = tj.simulate(model, tj.TLISMNI(integrator=tj.HHT(alpha=alpha)), 0.0, 0.2, 2.5e-4,
                          saveat=tj.SaveAt(steps=20))  # fmt: skip
        E = energy(model, sol)
        loss[alpha] = E[0] - E[-1]
        assert np.all(E[1:] <= E[0] + 1e-9 * np.max(np.abs(E))), alpha
    assert loss[-1 / 3] > loss[-0.1] > 0, loss


@pytest.mark.slow
def test_hht_alpha_zero_runs_bitwise_as_newmark(pendulum, pendulum_default):
    """HHT(α = 0) and Newmark's trapezoidal rule, 300 steps of the spinning pendulum:
    bitwise the same."""
    a = run(pendulum, tj.TLISMNI(integrator=tj.HHT(alpha=0.0)), 2e-3, N_PENDULUM)
    for x, y in ((a.q, pendulum_default.q), (a.qd, pendulum_default.qd),
                 (a.qdd, pendulum_default.qdd), (a.lam, pendulum_default.lam)):  # fmt: skip
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
