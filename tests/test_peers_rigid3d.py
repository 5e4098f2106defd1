"""The kernels behind the 3-D rigid pendulum's step cost (issue 30), and the peers' model of
it that `benchmarks/peers/rigid3d.py` times ours against.

- `small.lu_diagonal` (the dependent block's conditioning indicator, made at every step) is
  the diagonal of LAPACK's partially pivoted LU, ties included: the same pivot rule, so the
  same numbers to round-off.
- MuJoCo's ball-joint box (benchmarks/peers/mujoco_pendulum.py) is our pendulum: its motion
  is the exact plane swing of our bar, which lets the benchmark measure both codes against
  one reference.
"""

from __future__ import annotations

import importlib.util
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from tlismni_jax._linalg import dense, small


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_lu_diagonal_is_lapacks(n):
    """Random matrices, and integer ones whose columns have tied entries (C_q's unit
    entries): |u_kk| equal LAPACK getrf's to a few ulps of the matrix's scale."""
    rng = np.random.default_rng(n)
    for trial in range(40):
        A = rng.normal(size=(n, n))
        if trial % 2:
            A = np.round(2 * A) / 2  # ties in |a_ik|
        with warnings.catch_warnings():  # singular matrices among the rounded ones
            warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
            ref = np.abs(np.diag(scipy.linalg.lu_factor(A, check_finite=False)[0]))
        got = np.asarray(small.lu_diagonal(jnp.asarray(A)))
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-14 * (1 + np.abs(A).max()))
    B = jnp.asarray(np.diag([1.0, 2.0, 4.0, 8.0])[:n, :n])
    assert float(dense.dependent_block_rcond(B)) == pytest.approx(2.0 ** -(n - 1), rel=1e-15)


def test_mujoco_ball_pendulum_is_ours():
    """MuJoCo's box on a ball joint against the exact plane swing of our bar (moment of
    inertia about the pivot I_O = m(L² + h²)/12 + m(L/2)², the one `rigid_pendulum_period`
    uses; I_O θ̈ = m g (L/2) cos θ, θ below the horizontal, by scipy at 1e-12): the CG
    agrees to 1e-9 m over 2 s. RK4's step error at dt = 2.5e-4 is ~1e-10 m; a different
    model (another inertia, a misplaced joint) would be off by 1e-4 m or more."""
    pytest.importorskip("mujoco")
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "peers" / "mujoco_pendulum.py"
    spec = importlib.util.spec_from_file_location("mujoco_pendulum", path)
    mujoco_pendulum = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mujoco_pendulum)

    L, h, g = 0.4, 0.02, 9.81
    io_over_m = (L**2 + h**2) / 12 + (L / 2) ** 2
    ts = np.round(np.arange(0.0, 2.0 + 1e-12, 0.01), 10)
    swing = scipy.integrate.solve_ivp(
        lambda t, y: [y[1], g * (L / 2) * np.cos(y[0]) / io_over_m], (0.0, 2.0), [0.0, 0.0],
        t_eval=ts, rtol=1e-12, atol=1e-12, method="DOP853")
    exact = (L / 2) * np.stack([np.cos(swing.y[0]), -np.sin(swing.y[0])], axis=1)
    mj = mujoco_pendulum.solve(2.5e-4, "RK4", "ball", repeat=1)["y"]
    np.testing.assert_allclose(mj, exact, rtol=0, atol=1e-9)
