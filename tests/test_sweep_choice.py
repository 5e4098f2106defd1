"""`sweep`'s outer loop: `FixedPointOrNewton` resolved on the concrete batch before the batch is
traced: the contraction estimate ρ on every member (one vmapped program), the rule applied
to the largest, the choice reported in the stats as `simulate` reports it.

The reference is the single run's estimate (`contraction_estimate` on each member's model
and consistent initial state); the cable is the 2-element planar one of
`tests/test_sweep.py`, whose ρ is 0.109 at E = 2e7 and 0.219 at E = 4e7 for h = 2.5e-4
(ρ ∝ E h²: the highest frequency is elastic).
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

import tlismni_jax as tj  # noqa: E402
from tlismni_jax._integrator.outer.auto import contraction_estimate  # noqa: E402
from tlismni_jax._sweep import _choose_outer  # noqa: E402

FIXED = {"n_elements": 2, "element": "planar_cable"}
YOUNG = np.array([2e7, 4e7])


def _single_estimate(young, dt):
    model = tj.scenes.flexible_pendulum(young=young, **FIXED)
    solver = tj.TLISMNI()
    return contraction_estimate(solver, model, solver.init(model, 0.0)[0], dt)


@pytest.mark.parametrize("dt, chosen", [(2.5e-4, tj.FixedPoint()),  # ρ = 0.11, 0.22
                                        (3.2e-4, tj.Newton()),  # ρ = 0.18, 0.36
                                        (1e-3, tj.Newton())])  # ρ = 1.7, 3.5  # fmt: skip
def test_the_batch_takes_the_rule_at_its_largest_estimate(dt, chosen):
    """At h = 3.2e-4 member 0 alone would take the fixed point (ρ = 0.18 ≤ 0.25) and member 1
    Newton (0.36): the batch takes Newton, which suits both. Each member's estimate equals
    the single run's to round-off (the same power iteration, vmapped: 1e-12 relative)."""
    solver, choice, rhos = _choose_outer(tj.scenes.flexible_pendulum, FIXED, tj.TLISMNI(), 0.0,
                                         dt, {"young": YOUNG}, None, None, 2)  # fmt: skip
    assert choice.strategy == chosen and choice.basis == "estimate"
    assert solver == tj.TLISMNI(outer=chosen)
    single = [_single_estimate(E, dt) for E in YOUNG]
    np.testing.assert_allclose(rhos, single, rtol=1e-12)
    assert choice.contraction == max(rhos)
    assert (single[0] <= tj.FixedPointOrNewton().threshold) == (dt < 1e-3)  # member 0 alone


def test_explicit_and_rigid_choices_estimate_nothing():
    """Another strategy is kept as given; a model without meshes and force elements takes the
    fixed point (its structure, found by tracing the scene, decides): ρ NaN per member."""
    explicit = tj.TLISMNI(outer=tj.Newton())
    solver, choice, rhos = _choose_outer(tj.scenes.flexible_pendulum, FIXED, explicit, 0.0,
                                         1e-4, {"young": YOUNG}, None, None, 2)  # fmt: skip
    assert solver is explicit and choice.basis == "explicit" and np.all(np.isnan(rhos))
    solver, choice, rhos = _choose_outer(tj.scenes.rigid_pendulum, {}, tj.TLISMNI(), 0.0, 1e-3,
                                         {"g": np.array([9.81, 1.0])}, None, None, 2)  # fmt: skip
    assert choice.strategy == tj.FixedPoint() and choice.basis == "rigid"
    assert solver == tj.TLISMNI(outer=tj.FixedPoint()) and np.all(np.isnan(rhos))


@pytest.mark.slow
def test_a_newton_sweep_equals_single_newton_runs():
    """h = 3.2e-4, where the batch takes Newton: every member equals the single run with
    `outer=Newton()` (the strategy the default takes for the stiffer member) to round-off,
    and the stats name it, with each member's ρ."""
    dt, t1 = 3.2e-4, 8 * 3.2e-4
    sol = tj.sweep(tj.scenes.flexible_pendulum, {"young": YOUNG}, None, 0.0, t1, dt,
                   fixed=FIXED).raise_if_failed()  # fmt: skip
    assert sol.stats["outer_strategy"] == "Newton"
    np.testing.assert_allclose(sol.stats["outer_contraction"],
                               [_single_estimate(E, dt) for E in YOUNG], rtol=1e-12)
    for i in range(2):
        single = tj.simulate(sol.member_model(i), tj.TLISMNI(outer=tj.Newton()), 0.0, t1, dt)
        np.testing.assert_allclose(sol.member(i).q, single.q, rtol=0, atol=1e-12)
