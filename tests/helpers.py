"""Test helpers: periods from zero crossings, convergence orders, finite-difference gradients,
Timoshenko cantilever frequencies, fresh Python processes."""

import json
import os
import subprocess
import sys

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


def central_difference_gradient(f, x, step):
    """∇f(x) by central differences, (f(x + h eᵢ) − f(x − h eᵢ)) / 2h, for a JAX scalar
    function f of a vector: the 2n evaluations are one jitted, vmapped call. Error per
    component: truncation h²|∂ᵢ³f|/6 plus round-off ≈ ε|f|/h (ε the evaluation error of f)."""
    import jax
    import jax.numpy as jnp

    x = np.asarray(x, dtype=float)
    n = x.size
    steps = np.broadcast_to(np.asarray(step, dtype=float), (n,))
    X = np.concatenate([x + np.diag(steps), x - np.diag(steps)])
    values = np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(X)))
    return (values[:n] - values[n:]) / (2 * steps)


def timoshenko_cantilever_frequencies(young, poisson, density, length, width, height, kappa,
                                      n_modes=3):  # fmt: skip
    """The first bending frequencies ω (rad/s) of a clamped-free Timoshenko beam (shear
    deformation and rotary inertia) of rectangular section, from the closed-form frequency
    equation of Huang (J. Appl. Mech. 28, 1961), in his variables b² = ρAL⁴ω²/(EI),
    r² = I/(AL²), s² = EI/(κGAL²):

        2 + [b²(r² − s²)² + 2] cosh bα cos bβ − b(r² + s²)/√(1 − b²r²s²) sinh bα sin bβ = 0,
        α, β = {[∓(r² + s²) + √((r² − s²)² + 4/b²)] / 2}^½,

    divided by cosh bα (no overflow), roots bracketed on a fine grid and refined by Brent's
    method. It reduces to cos βL cosh βL = −1 (Euler–Bernoulli) as r, s → 0. Valid below the
    second spectrum (b r s < 1), far above the modes asked for here."""
    import scipy.optimize

    area, inertia = width * height, width * height**3 / 12
    shear = young / (2 * (1 + poisson))
    r2 = inertia / (area * length**2)
    s2 = young * inertia / (kappa * area * shear * length**2)

    def f(b):
        root = np.sqrt((r2 - s2) ** 2 + 4 / b**2)
        alpha = np.sqrt((root - (r2 + s2)) / 2)
        beta = np.sqrt((root + (r2 + s2)) / 2)
        return (2 / np.cosh(b * alpha) + (b**2 * (r2 - s2) ** 2 + 2) * np.cos(b * beta)
                - b * (r2 + s2) / np.sqrt(1 - b**2 * r2 * s2) * np.tanh(b * alpha)
                * np.sin(b * beta))  # fmt: skip

    # Euler–Bernoulli b_n = (β_n L)² bounds the Timoshenko roots from above.
    b_eb = (np.pi * (np.arange(n_modes) + 0.5)) ** 2 * 1.05 + 4
    grid = np.linspace(0.5, b_eb[-1], 20000)
    values = f(grid)
    roots = [scipy.optimize.brentq(f, grid[i], grid[i + 1], xtol=1e-14)
             for i in np.nonzero(np.sign(values[:-1]) != np.sign(values[1:]))[0]]  # fmt: skip
    b = np.array(roots[:n_modes])
    assert len(b) == n_modes
    return b * np.sqrt(young * inertia / (density * area * length**4))


def run_child(code, *args, cache=None, drop=(), timeout=600):
    """Run `code` in a fresh Python process (`python -c code *args`), with
    `TLISMNI_JAX_CACHE=cache` when given and without the environment variables in `drop`
    (and without `JAX_COMPILATION_CACHE_DIR`, so that the cache is the package's); return
    the JSON of its last line that starts with "RESULT "."""
    env = dict(os.environ)
    if cache is not None:
        env["TLISMNI_JAX_CACHE"] = str(cache)
    for name in ("JAX_COMPILATION_CACHE_DIR", *drop):
        env.pop(name, None)
    proc = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])
