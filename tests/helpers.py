"""Test helpers: periods from zero crossings, convergence orders."""

import numpy as np

from tlismni_jax import zero_crossings


def pendulum_period(sol, coordinate=0):
    """Period of a pendulum released from rest with its CG at x > 0: x crosses zero at T/4
    (downward) and 3T/4 (upward), so T = 2 (t₂ − t₁)."""
    c = zero_crossings(sol.ts, sol.q[:, coordinate], sol.qd[:, coordinate])
    assert len(c) >= 2, "run too short to see two zero crossings"
    return 2 * (c[1] - c[0])


def fit_order(hs, errors):
    """Slope of log(error) against log(h)."""
    return np.polyfit(np.log(hs), np.log(errors), 1)[0]
