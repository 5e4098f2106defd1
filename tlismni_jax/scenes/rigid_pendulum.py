"""The seed's rigid pendulum (section 6, Figs. 1–3)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._misc import array_namespace
from .._model.builder import ModelBuilder


def rigid_pendulum(
    length=0.4,
    width=0.02,
    height=0.02,
    density=7800.0,
    g=9.81,
    initial_angle=0.0,
    dtype=None,
    angular_velocity=None,
):
    """A homogeneous bar (length × width × height, body axes x, y, z) hanging from ground by a
    spherical joint at the centre of one end face, released from rest.

    The pivot is the origin, gravity is −z, the bar starts in the x–z plane at
    `initial_angle` below the horizontal +x axis (0: horizontal, the paper's case). The
    arguments may be JAX arrays (e.g. to `jax.vmap` over the initial angle).
    `angular_velocity`: an initial global angular velocity ω (default zero: released from
    rest); the centre of mass then moves with ω × r about the pivot, so that a spin about
    the vertical gives a conical, genuinely 3-D motion.
    """
    b = ModelBuilder(dim=3, gravity=(0.0, 0.0, -g), dtype=dtype)
    size, position, rot = _bar_pose(length, width, height, initial_angle)
    bar = b.add_box("bar", size=size, density=density, position=position, orientation=rot,
                    **_spin(angular_velocity, position))  # fmt: skip
    b.add_spherical(b.ground, bar, point=(0.0, 0.0, 0.0), name="pivot")
    return b.build()


def _bar_pose(length, width, height, initial_angle):
    """The bar's size, centre of mass and rotation (about y: +x → (c, 0, −s)), in NumPy for
    concrete values (`array_namespace`)."""
    xp = array_namespace(length, width, height, initial_angle)
    c, s = xp.cos(initial_angle), xp.sin(initial_angle)
    one, zero = xp.ones_like(c), xp.zeros_like(c)
    rot = xp.stack([xp.stack([c, zero, s]), xp.stack([zero, one, zero]),
                    xp.stack([-s, zero, c])])  # fmt: skip
    half = 0.5 * xp.asarray(length)
    size = xp.stack([xp.asarray(length), xp.asarray(width), xp.asarray(height)])
    return size, xp.stack([half * c, 0.0 * c, 0.0 - half * s]) + 0.0, rot  # no −0.0


def _spin(omega, r):
    """Initial velocities of a body turning with global angular velocity ω about the pivot
    at the origin (none: at rest, the builder's default)."""
    if omega is None:
        return {}
    xp = array_namespace(omega, r)
    omega = xp.asarray(omega, jnp.result_type(float))
    return dict(velocity=xp.cross(omega, r), angular_velocity=omega)


def rigid_pendulum_period(length=0.4, height=0.02, g=9.81, amplitude=np.pi / 2):
    """Exact period of the bar's plane swing: a physical pendulum with moment of inertia about
    the pivot I_O = m (L² + h²)/12 + m (L/2)² and CG distance d = L/2,

        T = 4 √(I_O / (m g d)) K(sin²(θ₀/2))

    with K the complete elliptic integral of the first kind (parameter m = k²) and θ₀ the
    amplitude from the vertical (π/2 for a release from the horizontal)."""
    d = length / 2
    io_over_m = (length**2 + height**2) / 12 + d**2
    import scipy.special  # here: importing SciPy's special functions takes ~0.2 s

    return 4 * np.sqrt(io_over_m / (g * d)) * scipy.special.ellipk(np.sin(amplitude / 2) ** 2)
