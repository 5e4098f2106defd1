"""The seed's flexible pendulum (section 6, Figs. 4–7)."""

from __future__ import annotations

from .._misc import array_namespace
from .._model.ancf import ELEMENTS
from .._model.builder import ModelBuilder


def flexible_pendulum(
    n_elements: int = 8,
    element: str = "beam",
    length=0.4,
    width=0.02,
    height=0.02,
    density=7800.0,
    young=2e7,
    poisson=0.3,
    damping=None,
    g=9.81,
    initial_angle=0.0,
    cholesky: bool = False,
    poisson_remedy: str | None = None,
    quadrature=None,
    dtype=None,
):
    """The rigid pendulum's bar made flexible: an ANCF beam of `n_elements` elements
    (E = 2×10⁷ N/m², ν = 0.3 by default), hanging from ground by a spherical joint at node 0
    (a pin for the planar elements), released from rest.

    The pivot is the origin and the bar starts at `initial_angle` below the horizontal +x
    axis (0: horizontal, the paper's case). 3-D elements (`"beam"`, `"cable"`): gravity −z,
    the bar in the x–z plane. Planar elements (`"planar_beam"`, `"planar_cable"`): gravity −y
    in the x–y plane. Parameters may be JAX arrays (for `jax.vmap` and `jax.grad`).
    """
    if element not in ELEMENTS:
        raise ValueError(f"element must be one of {sorted(ELEMENTS)}; got {element!r}.")
    dim = ELEMENTS[element].dim
    gravity = (0.0, 0.0, -g) if dim == 3 else (0.0, -g)
    b = ModelBuilder(dim=dim, gravity=gravity, dtype=dtype)
    direction = _direction(initial_angle, dim)
    beam = b.add_beam(
        "beam", n_elements=n_elements, length=length, width=width, height=height,
        density=density, young=young, poisson=poisson, element=element, direction=direction,
        section_axis=(0.0, 1.0, 0.0) if dim == 3 else None, damping=damping,
        quadrature=quadrature, poisson_remedy=poisson_remedy, cholesky=cholesky,
    )  # fmt: skip
    b.add_node_spherical(beam, 0, b.ground, point=[0.0] * dim, name="pivot")
    return b.build()


def _direction(angle, dim):
    """The bar's axis at `angle` below the horizontal +x axis (in NumPy for a concrete
    angle: `array_namespace`)."""
    xp = array_namespace(angle)
    c, s = xp.cos(angle), xp.sin(angle)
    return xp.stack([c, 0.0 * c, -s]) if dim == 3 else xp.stack([c, -s])
