"""Test helpers: zero crossings located by cubic Hermite interpolation, and periods."""

import numpy as np
import scipy.optimize


def hermite_crossings(ts, x, xd, direction=0):
    """Times where x(t) crosses zero, from the cubic Hermite interpolant of (x, ẋ) on each step
    (error O(h⁴), well below the integrators' O(h²)). `direction` > 0 keeps upward crossings,
    < 0 downward, 0 both."""
    ts, x, xd = map(np.asarray, (ts, x, xd))
    out = []
    for k in np.nonzero(np.sign(x[:-1]) * np.sign(x[1:]) < 0)[0]:
        if direction and np.sign(x[k + 1] - x[k]) != np.sign(direction):
            continue
        h = ts[k + 1] - ts[k]

        def p(s, k=k, h=h):
            h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
            h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
            return h00 * x[k] + h10 * h * xd[k] + h01 * x[k + 1] + h11 * h * xd[k + 1]

        out.append(ts[k] + h * scipy.optimize.brentq(p, 0.0, 1.0, xtol=1e-15))
    return np.array(out)


def pendulum_period(sol, coordinate=0):
    """Period of a pendulum released from rest with its CG at x > 0: x crosses zero at T/4
    (downward) and 3T/4 (upward), so T = 2 (t₂ − t₁)."""
    c = hermite_crossings(sol.ts, sol.q[:, coordinate], sol.qd[:, coordinate])
    assert len(c) >= 2, "run too short to see two zero crossings"
    return 2 * (c[1] - c[0])


def fit_order(hs, errors):
    """Slope of log(error) against log(h)."""
    return np.polyfit(np.log(hs), np.log(errors), 1)[0]
