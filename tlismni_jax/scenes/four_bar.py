"""Four-bar linkages: planar (`four_bar`) and the same linkage built in 3-D (`four_bar_3d`).

Ground pivots O = (0, 0) (crank) and O' = (d, 0) (rocker); a crank of length a at angle θ from
+x, a coupler of length b, a rocker of length c. Each link is a homogeneous bar (a box
`width` wide, `width` thick in 3-D) with its centre of mass at mid-length; gravity is −y, in
the plane of the mechanism. The defaults are a Grashof crank-rocker (a + b ≤ c + d with the
crank the shortest link): the crank can turn fully while the rocker swings between two
extremes, reached when crank and coupler are collinear.

Built in 3-D with four revolute joints (axes ∥ z), the linkage is the classical redundantly
constrained mechanism: 4 × 5 joint equations + 3 Euler-parameter normalizations = 23 on
21 coordinates, of which 20 are independent (see `_model/redundancy.py`); `ModelBuilder.build`
removes 3 with a `RedundantConstraintsWarning`. `joints="rsur"` builds the same mechanism
without redundancy: revolute, spherical (crank–coupler), universal (coupler–rocker: the
rocker's z axis and the coupler's in-plane normal), revolute — 5 + 3 + 4 + 5 + 3 = 20.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._misc import array_namespace, is_concrete
from .._model.builder import ModelBuilder


def four_bar_configuration(a, b, c, d, theta, crank_speed=0.0, branch=1.0):
    """Positions and velocities of the linkage at crank angle θ and crank speed θ̇, closed
    form: B is the intersection of the circles |B − A| = b and |B − O'| = c on the side
    `branch` (+1: left of the line A → O', the "open" assembly at 0 < θ < π).

    **Returns:** dict with the joint points `A`, `B`, `O2` (= O'), the link angles
    `phi` = (φ_crank, φ_coupler, φ_rocker), their rates `omega` (from the loop-closure
    velocity equations), and the centres of mass `cg` and their velocities `vcg`
    (each of shape (3, 2): crank, coupler, rocker)."""
    xp = array_namespace(a, b, c, d, theta, crank_speed, branch)  # NumPy when concrete
    a, b, c, d, theta = (xp.asarray(x, float) for x in (a, b, c, d, theta))
    A = a * xp.stack([xp.cos(theta), xp.sin(theta)])
    O2 = xp.stack([d, 0.0 * d])
    e = O2 - A
    D = xp.sqrt(e @ e)
    if is_concrete(D, b, c) and not abs(float(b) - float(c)) <= float(D) <= float(b + c):
        raise ValueError(f"The four-bar cannot be assembled at crank angle {float(theta):.4g}: "
                         f"the crank pin is {float(D):.4g} from the rocker pivot, outside "
                         f"[|b − c|, b + c] = [{abs(float(b - c)):.4g}, {float(b + c):.4g}].")
    along = (b**2 - c**2 + D**2) / (2 * D)
    height = xp.sqrt(xp.maximum(b**2 - along**2, 0.0))
    u = e / D
    B = A + along * u + branch * height * xp.stack([-u[1], u[0]])
    perp = lambda v: xp.stack([-v[1], v[0]])  # noqa: E731
    phi = xp.stack([theta, xp.arctan2(*(B - A)[::-1]), xp.arctan2(*(B - O2)[::-1])])
    # a θ̇ ⊥u_a + b φ̇_b ⊥u_b = c φ̇_c ⊥u_c (the loop O → A → B = O' → B, differentiated)
    vA = crank_speed * perp(A)
    M = xp.stack([perp(B - A), -perp(B - O2)], axis=1)
    # (At rest the rates are zero even where M is singular — a change point — so that the
    # builder, not a NaN, reports the singular configuration.)
    if xp is jnp:
        wb, wc = jnp.where(crank_speed == 0, 0.0, jnp.linalg.solve(M, -vA))
    else:  # (NumPy raises where LAPACK's solve gives non-finite rates)
        try:
            wb, wc = np.zeros(2) if crank_speed == 0 else np.linalg.solve(M, -vA)
        except np.linalg.LinAlgError:
            wb, wc = np.full(2, np.nan)
    omega = xp.stack([xp.asarray(crank_speed, float), wb, wc])
    cg = xp.stack([A / 2, (A + B) / 2, (O2 + B) / 2])
    vcg = xp.stack([vA / 2, vA + wb * perp(B - A) / 2, wc * perp(B - O2) / 2])
    return dict(A=A, B=B, O2=O2, phi=phi, omega=omega, cg=cg, vcg=vcg)


def _build(dim, joints, crank, coupler, rocker, ground, crank_angle, crank_speed, branch,
           width, density, g, dtype):  # fmt: skip
    if joints not in ("revolute", "rsur"):
        raise ValueError(f"joints must be 'revolute' or 'rsur'; got {joints!r}.")
    cfg = four_bar_configuration(crank, coupler, rocker, ground, crank_angle, crank_speed, branch)
    lengths = (crank, coupler, rocker)
    b = ModelBuilder(dim=dim, gravity=(0.0, -g) if dim == 2 else (0.0, -g, 0.0), dtype=dtype)
    xp = array_namespace(cfg, width)
    z = xp.zeros(1)
    bodies = []
    for name, L, phi, w, r, v in zip(("crank", "coupler", "rocker"), lengths, cfg["phi"],
                                     cfg["omega"], cfg["cg"], cfg["vcg"]):  # fmt: skip
        if dim == 2:
            size, orientation, position, velocity = (L, width), phi, r, v
            omega = w
        else:
            cs, sn = xp.cos(phi), xp.sin(phi)
            o, i = xp.zeros_like(cs), xp.ones_like(cs)
            orientation = xp.stack([xp.stack([cs, -sn, o]), xp.stack([sn, cs, o]),
                                    xp.stack([o, o, i])])  # fmt: skip
            size = xp.stack([xp.asarray(L, float), xp.asarray(width, float),
                              xp.asarray(width, float)])  # fmt: skip
            position, velocity = xp.concatenate([r, z]), xp.concatenate([v, z])
            omega = xp.stack([xp.zeros_like(w), xp.zeros_like(w), w])
        bodies.append(b.add_box(name, size=xp.asarray(size, float), density=density,
                                position=position, orientation=orientation, velocity=velocity,
                                angular_velocity=omega))  # fmt: skip
    crank_b, coupler_b, rocker_b = bodies
    pt = (lambda p: p) if dim == 2 else (lambda p: xp.concatenate([p, z]))  # noqa: E731
    axis = None if dim == 2 else (0.0, 0.0, 1.0)
    O = xp.zeros(2)
    b.add_revolute(b.ground, crank_b, pt(O), axis, name="crank_pivot")
    if joints == "revolute":
        b.add_revolute(crank_b, coupler_b, pt(cfg["A"]), axis, name="crank_coupler")
        b.add_revolute(coupler_b, rocker_b, pt(cfg["B"]), axis, name="coupler_rocker")
    else:
        if dim != 3:
            raise ValueError("joints='rsur' is a 3-D construction; use four_bar_3d.")
        b.add_spherical(crank_b, coupler_b, pt(cfg["A"]), name="crank_coupler")
        u = (cfg["B"] - cfg["A"]) / xp.linalg.norm(cfg["B"] - cfg["A"])
        normal = xp.stack([-u[1], u[0], xp.zeros_like(u[0])])  # in the plane, ⟂ the coupler
        b.add_universal(coupler_b, rocker_b, pt(cfg["B"]), axis_i=normal, axis_j=axis,
                        name="coupler_rocker")  # fmt: skip
    b.add_revolute(b.ground, rocker_b, pt(cfg["O2"]), axis, name="rocker_pivot")
    return b.build()


def four_bar(crank=0.1, coupler=0.3, rocker=0.25, ground=0.3, crank_angle=1.0, crank_speed=0.0,
             branch=1.0, width=0.02, density=7800.0, g=9.81, dtype=None):  # fmt: skip
    """A planar four-bar linkage (dim = 2: 3 bodies × (x, y, φ), 4 pins × 2 = 8 equations,
    1 degree of freedom), released at crank angle `crank_angle` (rad, from +x) with crank
    speed `crank_speed` (rad/s; the other links' velocities follow by loop closure).

    Link lengths: `crank` a, `coupler` b, `rocker` c, `ground` d (the distance between the
    ground pivots). `branch` picks the assembly (`four_bar_configuration`). A parallelogram
    (a = c, b = d, branch +1 at 0 < θ < π) passes its change point at θ = 0, π: all links
    collinear, where C_q loses rank and the parallelogram and anti-parallelogram branches
    cross."""
    return _build(2, "revolute", crank, coupler, rocker, ground, crank_angle, crank_speed,
                  branch, width, density, g, dtype)  # fmt: skip


def four_bar_3d(crank=0.1, coupler=0.3, rocker=0.25, ground=0.3, crank_angle=1.0,
                crank_speed=0.0, branch=1.0, width=0.02, density=7800.0, g=9.81,
                joints="revolute", dtype=None):  # fmt: skip
    """`four_bar` built in 3-D (Euler-parameter bodies, the mechanism in the plane z = 0,
    gravity −y). `joints="revolute"` (default): four revolute joints with parallel axes, the
    redundant classic — `build` removes 3 redundant equations with a
    `RedundantConstraintsWarning`. `joints="rsur"`: revolute–spherical–universal–revolute,
    the same motion with 20 independent equations."""
    return _build(3, joints, crank, coupler, rocker, ground, crank_angle, crank_speed, branch,
                  width, density, g, dtype)  # fmt: skip
