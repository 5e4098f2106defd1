"""Cross-driver agreement: `tj.simulate` with TLISMNI, Adams and ODE(Tsit5), at constant
steps and with a PIDController, on the ready-made scenes against independent references,
with one pass rule. Scenes, references, metric and rule: `agreement_cases`
(shared with `benchmarks/agreement.py`, which prints the whole table).

The rule: a run that fails loudly (a failure code, or `tj.SimulationError`) passes; an
adaptive success at rtol = atol = tol passes when its max error over the save times is at
most 100·tol (the global error of a few periods is the propagated sum of local errors each
bounded by the tolerance: measured 1–60× tol for the drivers that meet it); a fixed-step
success passes when its error is below the scene's constant·hᵖ and halving h shows the
method's order p ± 0.5.

CI runs the rule's own tests, the references' cross-checks and the case the issue must
show: the 3-D rigid pendulum through the first bottom of its swing (t1 = 0.4 s > 0.31 s,
where the Euler-parameter partition chosen at t0 turns singular) for adaptive Adams and
Tsit5 at rtol = atol = 1e-8, whose error must be ≤ 1e-6 m. The full matrix is `-m slow`.
Compile time dominates: each driver × scene compiles once (tolerances are traced), the
models and references are built once per module (`cases`)."""

import dataclasses

import agreement_cases as ac
import numpy as np
import pytest

SCENES = ac.scenes()


@pytest.fixture(scope="module")
def cases():
    """Lazily built (scene, model, reference values, reference error) per scene."""
    cache = {}

    def get(scene):
        if scene not in cache:
            model = scene.build()
            cache[scene] = (scene, model, *ac.reference(scene, model))
        return cache[scene]

    return get


# ---- the rule and the references -------------------------------------------------------------


def test_pass_rule():
    """A failure code passes whatever its error; a success passes up to 100·tol and fails
    beyond it, or with a NaN error. A fixed-step series fails on a run above constant·h²,
    and on an observed order outside 2 ± 0.5 (first order: errors halving with h)."""
    assert ac.verdict(False, np.nan, 1e-8) == "pass"
    assert ac.verdict(True, 1e-6, 1e-8) == "pass"
    assert ac.verdict(True, 1.01e-6, 1e-8) == "FAIL"
    assert ac.verdict(True, np.nan, 1e-8) == "FAIL"
    hs = [2e-3, 1e-3, 5e-4]
    good = [10 * h**2 for h in hs]
    assert ac.fixed_step_verdicts(hs, good, [True] * 3, 2, 30.0)[0] == ["pass"] * 3
    assert ac.fixed_step_verdicts(hs, good, [True] * 3, 2, 5.0)[0] == ["FAIL"] * 3
    first_order = [1e-2 * h for h in hs]  # below 30 h², but order 1
    verdicts, orders = ac.fixed_step_verdicts(hs, first_order, [True] * 3, 2, 1e6)
    assert verdicts == ["FAIL"] * 3 and np.allclose(orders[:2], 1.0)
    verdicts, _ = ac.fixed_step_verdicts(hs, [np.nan] + good[1:], [False, True, True], 2, 30.0)
    assert verdicts == ["pass"] * 3


def test_rigid_body_reference_reproduces_the_closed_form():
    """Euler's equations about the pivot (scipy DOP853 at 1e-13), released from rest, give
    the exact plane motion sin(θ/2) = k sn(K − ω₀t | ½) to 1e-11 m over 2 s (measured
    1.9e-13), so the same code is the spun pendulum's reference."""
    ts = np.linspace(0.0, 2.0, 101)[1:]
    exact = ac.pendulum_plane_cg(ts)
    assert ac.max_error(ac.rigid_body_about_pivot(ts), exact) < 1e-11
    # The exact motion: the bottom (z = −d) at T/4, the far horizontal (z = 0, x = −d) at T/2.
    import tlismni_jax as tj

    T = tj.scenes.rigid_pendulum_period()
    np.testing.assert_allclose(ac.pendulum_plane_cg([T / 4, T / 2]),
                               [[0.0, 0.0, -0.2], [-0.2, 0.0, 0.0]], atol=1e-14)  # fmt: skip


def test_four_bar_scene_passes_its_toggle(cases):
    """The reference crank angle of the non-Grashof four-bar rises to the toggle (coupler and
    rocker collinear: |A − O'| = b + c, cos θ = (a² + d² − (b + c)²)/(2ad), θ = 2.0009 rad)
    within 1e-6 rad and comes back below 0.7 rad by t1: the run goes through the dead
    centre. Planar and 3-D links have different masses but the same mass ratios, so the
    same motion."""
    a, b, c, d = (ac.TOGGLE[k] for k in ("crank", "coupler", "rocker", "ground"))
    toggle = np.arccos((a**2 + d**2 - (b + c) ** 2) / (2 * a * d))
    fine = dataclasses.replace(SCENES["four_bar_toggle"], n_save=2000)
    theta = {n: cases(dataclasses.replace(fine, build=SCENES[n].build, name=n))[2]
             for n in ("four_bar_toggle", "four_bar_3d_toggle")}  # fmt: skip
    for th in theta.values():
        assert toggle - 1e-6 < np.max(th) <= toggle + 1e-12 and th[-1] < 0.7
    assert ac.max_error(theta["four_bar_3d_toggle"], theta["four_bar_toggle"]) < 1e-9


# ---- the case the issue must show (CI) -------------------------------------------------------

PENDULUM_BOTTOM = dataclasses.replace(SCENES["rigid_pendulum"], t1=0.4, n_save=20)


@pytest.mark.parametrize("driver", ["adams_pid", "tsit5_pid"])
def test_pendulum_through_the_bottom_at_1e_8(cases, driver):
    """The 3-D rigid pendulum for 0.4 s, through the bottom of the swing at 0.31 s where its
    t0 partition turns singular: at rtol = atol = 1e-8 the CG's error against the exact
    plane motion is ≤ 1e-6 m (100·tol), or the run fails loudly."""
    scene, model, ref, _ = cases(PENDULUM_BOTTOM)
    r = ac.run(driver, scene, model, 1e-8)
    err = ac.max_error(r.values, ref)
    assert ac.verdict(r.success, err, 1e-8) == "pass", (driver, err, r.steps, r.result)


# ---- the whole matrix (slow) -----------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("scene", list(SCENES))
@pytest.mark.parametrize("driver", ac.ADAPTIVE_DRIVERS)
def test_adaptive_driver_agrees(cases, driver, scene):
    """Each of the driver's three tolerances (one compiled program) on the scene passes the
    rule: err ≤ 100·tol or a failure code."""
    scene, model, ref, ref_err = cases(SCENES[scene])
    rows = []
    for tol in ac.tolerances(driver, scene):
        r = ac.run(driver, scene, model, tol)
        err = ac.max_error(r.values, ref)
        rows.append((tol, err, r.steps, r.result, ac.verdict(r.success, err, tol)))
    assert all(row[-1] == "pass" for row in rows), rows


@pytest.mark.slow
@pytest.mark.parametrize("scene", list(SCENES))
@pytest.mark.parametrize("driver", ac.FIXED_DRIVERS)
def test_fixed_step_driver_converges(cases, driver, scene):
    """The driver at h, h/2, h/4 (TLISMNI's default 1e-3 among its steps; Adams at order 4)
    passes the fixed-step rule: err ≤ constant·hᵖ and the observed order p ± 0.5 (where
    the errors stand 10× above the reference's), or a failure code."""
    scene, model, ref, ref_err = cases(SCENES[scene])
    hs = ac.tolerances(driver, scene)
    runs = [ac.run(driver, scene, model, h) for h in hs]
    errors = [ac.max_error(r.values, ref) for r in runs]
    const = scene.h2_constant if driver == "tlismni" else scene.h4_constant
    verdicts, orders = ac.fixed_step_verdicts(hs, errors, [r.success for r in runs],
                                              ac.ORDER[driver], const, floor=10 * ref_err)
    assert verdicts == ["pass"] * len(hs), (errors, orders, [r.result for r in runs])
