"""Flexible bodies: absolute nodal coordinate formulation (ANCF) beam meshes.

An ANCF element interpolates the global position of its material points from global nodal
vectors: r(x, y, z) = Σ_k s_k(x, y, z) e_k, where e_k are the node positions and position
gradients and s_k scalar shape functions. The shape matrix is S = s ⊗ I_d, so

    mass matrix       M = ∫ ρ SᵀS dV = (∫ ρ s sᵀ dV) ⊗ I_d      constant (no Coriolis terms)
    elastic forces    Q_k = −∂U/∂e,   U = ∫ W(E) dV_0             (autodiff of U, never by hand)

Three elements (local coordinates: x along the reference axis, ξ = x/l ∈ [0, 1]; y, z across
the section, centred on the axis):

- `Beam3D`: the fully parameterized spatial beam — nodes carry r, r_x, r_y, r_z (12
  coordinates), s = [h₁, h₂, y(1−ξ), z(1−ξ), h₃, h₄, yξ, zξ]; 24 per element.
- `Beam2D`: the fully parameterized planar beam — r, r_x, r_y in the plane (6 per node),
  s = [h₁, h₂, y(1−ξ), h₃, h₄, yξ].
- `Cable3D`, `Cable2D`: the gradient-deficient cable — r, r_x (2·dim per node),
  s = [h₁, h₂, h₃, h₄], in space or in the plane.

with the cubic Hermite polynomials h₁ = 1 − 3ξ² + 2ξ³, h₂ = l(ξ − 2ξ² + ξ³), h₃ = 3ξ² − 2ξ³,
h₄ = l(ξ³ − ξ²). All three describe rigid motion exactly (zero strain).

Elastic energy (the "general continuum mechanics approach" for the fully parameterized
elements): deformation gradient F = J J₀⁻¹ with J = ∂r/∂(x, y, z) and J₀ its value in the
reference configuration, Green–Lagrange strain E = ½(FᵀF − I), Saint Venant–Kirchhoff
W = λ/2 (tr E)² + μ E:E (plane stress λ* = Eν/(1 − ν²) for `Beam2D`), Gauss quadrature over
the element volume. Its known defect is Poisson locking: the linear cross-section field cannot
contract trapezoidally in bending, so for ν ≠ 0 the lateral strain stiffens bending. The
remedy `poisson_remedy="centerline"` splits W = W(ν=0) + [W(ν) − W(ν=0)] and integrates the first
part over the volume and the Poisson correction at the centreline only (one point across the
section): bending sees E alone, axial and shear deformation see the full 3-D material (in the
spirit of the enhanced continuum mechanics approach of Gerstmayr, Matikainen and Mikkola).
The cable uses Euler–Bernoulli energy: U = ½ ∫ (EA ε² + EI |k − k₀|²) dx₀ with the Green
axial strain ε = (|r_x|² − |r₀ₓ|²)/(2|r₀ₓ|²) and curvature vector k = r_x × r_xx / |r_x|³.

Optional Kelvin–Voigt damping with time constant c: the dissipation function R = c ∫ W(Ė) dV
(the same material law applied to the strain rate) gives the damping forces −∂R/∂ė.

Cholesky coordinates (section 5, item 2): with the mesh's scalar mass matrix m = L Lᵀ, the
coordinates p = (Lᵀ ⊗ I_d) e have the identity mass matrix. A mesh with `cholesky=True` stores
p in q; `physical` maps back (a triangular solve).

Everything per element is written for one element and `jax.vmap`ped over the mesh. A small
mesh (at most `POINT_MAP_MAX` coordinates) run by a driver evaluates the same energy from all
its quadrature points at once: the point coordinates are linear in q, u = u₀ + G (q − q_ref),
with G computed once per run (`ANCFMesh.precompute`); the forces are still the autodiff
gradient of the energy, now through one matrix product instead of gathers element by element.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._linalg import banded, small
from .._misc import Index, take_rows
from .._thresholds import POINT_MAP_MAX

# ---- shape functions ---------------------------------------------------------------------------


def _hermite(xi, l):
    return (
        1 - 3 * xi**2 + 2 * xi**3,
        l * (xi - 2 * xi**2 + xi**3),
        3 * xi**2 - 2 * xi**3,
        l * (xi**3 - xi**2),
    )


def gauss_rule(counts, lows, highs):
    """Tensor-product Gauss–Legendre points (n, len(counts)) on the box [lows, highs] and
    weights summing to 1 (NumPy, for static quadrature data)."""
    axes = []
    for n, a, b in zip(counts, lows, highs, strict=True):
        x, w = np.polynomial.legendre.leggauss(int(n))
        axes.append((0.5 * (b - a) * x + 0.5 * (a + b), 0.5 * w))
    grids = np.meshgrid(*[x for x, _ in axes], indexing="ij")
    wgrid = np.meshgrid(*[w for _, w in axes], indexing="ij")
    points = np.stack([g.reshape(-1) for g in grids], axis=1)
    weights = np.prod(np.stack([g.reshape(-1) for g in wgrid], axis=1), axis=1)
    return points, weights


@functools.cache
def _rule_bases(element, quadrature, which):
    """Weights and shape-function derivatives of an energy rule for one element kind, in
    the unit coordinates p = (ξ, η, ζ) (see `ANCFMesh._rule`): (w (G,), D (n_local, G, K),
    D_ξξ (G, K)), NumPy. Evaluated once per element kind and rule, as one compiled program
    (also when first needed inside a trace): op by op, the derivatives cost ~40 compilations
    of single operations, ~1.5 s per element kind in a fresh process."""
    sec = element.section_dims
    lows, highs = [0.0] + [-0.5] * sec, [1.0] + [0.5] * sec
    if which == "volume":
        points, weights = gauss_rule(quadrature, lows, highs)
    else:  # "centre": along the axis, η = ζ = 0
        points, weights = gauss_rule(quadrature[:1], [0.0], [1.0])
        points = np.concatenate([points, np.zeros((len(weights), sec))], axis=1)
    # float64 whatever the default dtype (the shape functions are cubic polynomials)
    N = lambda p: element.shape(p, 1.0)  # noqa: E731

    def bases(p):
        D = jax.vmap(jax.jacfwd(N))(p)  # (G, K, n_local)
        Dxx = jax.vmap(jax.jacfwd(lambda p: jax.jacfwd(N)(p)[:, 0]))(p)  # (G, K, n_local)
        return D, Dxx

    with jax.enable_x64(True):
        # A compiled executable runs on its concrete input even inside an enclosing trace
        # (where a jitted call would be inlined into it, and `ensure_compile_time_eval`
        # would run it op by op).
        p = np.asarray(points, np.float64)
        D, Dxx = jax.jit(bases).lower(p).compile()(p)
        D, Dxx = np.asarray(D).transpose(2, 0, 1), np.asarray(Dxx)[:, :, 0]
    return weights, D, Dxx


class AbstractElement(eqx.Module):
    """An ANCF beam element kind: its shape functions and strain energy density. Stateless
    (used as a static field)."""

    dim: ClassVar[int]  # spatial dimension
    slots: ClassVar[int]  # vectors per node
    section_dims: ClassVar[int]  # local coordinates across the section the shape uses
    name: ClassVar[str]
    fully_parameterized: ClassVar[bool]
    slot_names: ClassVar[tuple[str, ...]]
    #: default quadrature points (along x, across y, across z) for the elastic energy
    default_quadrature: ClassVar[tuple[int, ...]]

    def shape(self, X, l):
        """Scalar shape functions (2·slots,) at the local point X = (ξ l, y[, z])."""
        raise NotImplementedError

    @property
    def n_local(self) -> int:
        return 1 + self.section_dims

    @property
    def node_size(self) -> int:
        return self.slots * self.dim

    def mass_quadrature(self) -> tuple[int, ...]:
        """Points integrating ρ s sᵀ exactly: degree 6 along x, 2 across."""
        return (4,) + (2,) * self.section_dims


class Beam3D(AbstractElement):
    dim: ClassVar[int] = 3
    slots: ClassVar[int] = 4
    section_dims: ClassVar[int] = 2
    name: ClassVar[str] = "beam"
    fully_parameterized: ClassVar[bool] = True
    slot_names: ClassVar[tuple[str, ...]] = ("r", "r_x", "r_y", "r_z")
    default_quadrature: ClassVar[tuple[int, ...]] = (5, 3, 3)

    def shape(self, X, l):
        xi, y, z = X[0] / l, X[1], X[2]
        h1, h2, h3, h4 = _hermite(xi, l)
        return jnp.stack([h1, h2, y * (1 - xi), z * (1 - xi), h3, h4, y * xi, z * xi])


class Beam2D(AbstractElement):
    dim: ClassVar[int] = 2
    slots: ClassVar[int] = 3
    section_dims: ClassVar[int] = 1
    name: ClassVar[str] = "planar_beam"
    fully_parameterized: ClassVar[bool] = True
    slot_names: ClassVar[tuple[str, ...]] = ("r", "r_x", "r_y")
    default_quadrature: ClassVar[tuple[int, ...]] = (5, 3)

    def shape(self, X, l):
        xi, y = X[0] / l, X[1]
        h1, h2, h3, h4 = _hermite(xi, l)
        return jnp.stack([h1, h2, y * (1 - xi), h3, h4, y * xi])


class _Cable(AbstractElement):
    slots: ClassVar[int] = 2
    section_dims: ClassVar[int] = 0
    fully_parameterized: ClassVar[bool] = False
    slot_names: ClassVar[tuple[str, ...]] = ("r", "r_x")
    default_quadrature: ClassVar[tuple[int, ...]] = (5,)

    def shape(self, X, l):
        return jnp.stack(_hermite(X[0] / l, l))


class Cable3D(_Cable):
    dim: ClassVar[int] = 3
    name: ClassVar[str] = "cable"


class Cable2D(_Cable):
    dim: ClassVar[int] = 2
    name: ClassVar[str] = "planar_cable"


#: Element kinds by name (the `element=` argument of the builder and scenes).
ELEMENTS: dict[str, AbstractElement] = {
    "beam": Beam3D(),
    "cable": Cable3D(),
    "planar_beam": Beam2D(),
    "planar_cable": Cable2D(),
}


def _sandwich(B, H):
    """Σ_g B_gᵀ H_g B_g for B (G, n_u, size), H (G, n_u, n_u): H_g B_g written out over the
    short axis n_u (it fuses), then one product over the stacked points."""
    T = H[:, :, 0, None] * B[:, None, 0, :]
    for a in range(1, B.shape[1]):
        T = T + H[:, :, a, None] * B[:, None, a, :]
    return B.reshape(-1, B.shape[2]).T @ T.reshape(-1, B.shape[2])


def _mapped(G, u0, q_ref, q):
    """u = u0 + G (q − q_ref): the point coordinates from the displacement, so that u = u0
    exactly in the reference configuration, as element by element (where u and u0 come from
    the same arithmetic). From G q directly, the two differ by round-off there, and the axial
    strain's cancellation |r_x|² − |r₀ₓ|² turns that into a force noise of E A ε_mach: q̈
    off by 1e-2 relative in float32 on the 4-element cable, against 2e-6 this way."""
    return u0 + G @ (q - q_ref)


def _hess(f):
    return jax.vmap(jax.jacfwd(jax.jacfwd(f)))


def _point_hessians(strain, W, u, u0):
    """∂²W(s(u))/∂u² at each point (G, n_u, n_u), by forward-over-forward mode."""
    return _hess(lambda v, v0: W(strain(v, v0)))(u, u0)


def _rate_hessians(strain, W, u, u0):
    """∂²W(ṡ)/∂u̇² at each point, ṡ = (∂s/∂u) u̇ (W is a quadratic form in ṡ, so this does not
    depend on u̇)."""
    def rate_density(vd, v, v0):
        return W(jax.jvp(lambda x: strain(x, v0), (v,), (vd,))[1])

    return _hess(rate_density)(jnp.zeros_like(u), u, u0)


def lame(young, nu, plane_stress):
    """Lamé constants (λ, μ); plane stress λ* = Eν/(1 − ν²) for planar continua."""
    mu = young / (2 * (1 + nu))
    lam = young * nu / (1 - nu**2) if plane_stress else young * nu / ((1 + nu) * (1 - 2 * nu))
    return lam, mu


def _svk(Ee, lam, mu):
    tr = jnp.trace(Ee)
    return 0.5 * lam * tr**2 + mu * jnp.sum(Ee * Ee)


# ---- the mesh --------------------------------------------------------------------------------


class ANCFMesh(eqx.Module):
    """A flexible body: a mesh of ANCF beam elements of one kind sharing nodes.

    **Fields** (array leaves are scalars unless stated; `jax.grad` and `jax.vmap` reach them):

    - `e0`: reference nodal coordinates, shape `(n_nodes, slots, dim)` (straight elements).
    - `width`, `height`: section sizes along the local y and z axes (`height` is the
      out-of-plane thickness of a planar element; the cable's section is width × height).
    - `density`, `young`, `poisson`: ρ, E, ν.
    - `damping`: Kelvin–Voigt time constant c in seconds, or None (no damping terms at all).
    - static: `element`, `name`, `connectivity` `(n_el, 2)`, `index` `(n_nodes, slots·dim)`
      (the coordinates of each node in q), `quadrature` (Gauss points along x and across the
      section for the elastic energy), `poisson_remedy` (`"full"` or `"centerline"`),
      `cholesky` (q holds Cholesky coordinates).
    """

    e0: Float[Array, "nodes slots d"]
    width: Float[Array, ""]
    height: Float[Array, ""]
    density: Float[Array, ""]
    young: Float[Array, ""]
    poisson: Float[Array, ""]
    damping: Float[Array, ""] | None
    element: AbstractElement = eqx.field(static=True)
    name: str = eqx.field(static=True)
    connectivity: Index = eqx.field(static=True)
    index: Index = eqx.field(static=True)
    quadrature: tuple[int, ...] = eqx.field(static=True)
    poisson_remedy: str = eqx.field(static=True)
    cholesky: bool = eqx.field(static=True)
    point_maps: tuple | None = None
    """Per energy term, (G, u0, c, B, q_ref): the point coordinates' affine map
    u = u0 + G (q_mesh − q_ref) at every quadrature point of the mesh (G: `(points, n_u, n)`),
    their reference values `(points, n_u)`, the point weights `(points,)`, each element's
    block of G (`(elements, points per element, n_u, 2·slots·d)`) and the reference q_mesh;
    set by `precompute` (small meshes, inside a compiled run), else None."""

    # ---- sizes ---------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return self.index.array.shape[0]

    @property
    def n_elements(self) -> int:
        return self.connectivity.array.shape[0]

    @property
    def n_coordinates(self) -> int:
        return self.index.array.size

    @property
    def n_scalar(self) -> int:
        """Scalar nodal unknowns (nodes × slots): the size of the scalar mass matrix."""
        return self.n_nodes * self.element.slots

    def coordinate_names(self) -> list[str]:
        comps = "xyz"[: self.element.dim]
        return [f"{self.name}.n{k}.{s}[{c}]" for k in range(self.n_nodes)
                for s in self.element.slot_names for c in comps]  # fmt: skip

    # ---- gathering -------------------------------------------------------------------------
    def _element_lengths(self):
        r0 = self.e0[:, 0]
        conn = self.connectivity.array
        return jnp.linalg.norm(take_rows(r0, conn[:, 1]) - take_rows(r0, conn[:, 0]), axis=-1)

    def _elements(self, nodal):
        """(n_nodes, slots, d) → (n_el, 2·slots, d)."""
        el = take_rows(nodal, self.connectivity.array)  # (n_el, 2, slots, d)
        return el.reshape(el.shape[0], 2 * self.element.slots, el.shape[-1])

    def nodal(self, q_mesh) -> Float[Array, "nodes slots d"]:
        """Physical nodal coordinates from this mesh's block of q (undoing Cholesky)."""
        el = self.element
        P = q_mesh.reshape(self.n_scalar, el.dim)
        if self.cholesky:  # e = L⁻ᵀ p, by banded back substitution
            P = banded.solve_upper(self.cholesky_factor(), P)
        return P.reshape(self.n_nodes, el.slots, el.dim)

    def from_nodal(self, nodal) -> Float[Array, " n"]:
        """This mesh's block of q from physical nodal coordinates."""
        P = nodal.reshape(self.n_scalar, self.element.dim)
        if self.cholesky:  # p = Lᵀ e
            P = banded.matmul_upper(self.cholesky_factor(), P)
        return P.reshape(-1)

    # ---- geometry of one element -------------------------------------------------------------
    def _section(self):
        return (self.width, self.height)[: self.element.section_dims]

    def _local_point(self, p, l):
        """Parametric (ξ ∈ [0,1], η, ζ ∈ [−½, ½]) → local (ξ l, η w, ζ h)."""
        sec = self._section()
        return jnp.stack([p[0] * l] + [p[1 + i] * sec[i] for i in range(len(sec))])

    def _measure(self, l):
        """Local volume (3-D beam), area × thickness (planar), or length × A (cable)."""
        return l * self.width * self.height

    def _J(self, e, X, l):
        """∂r/∂X_local (d × n_local) at the local point X."""
        dS = jax.jacfwd(self.element.shape)(X, l)  # (2·slots, n_local)
        return small.matmul(e.T, dS)

    # ---- mass ------------------------------------------------------------------------------------
    def _mass_rule(self):
        el = self.element
        counts = el.mass_quadrature()
        pts, wts = gauss_rule(counts, [0.0] + [-0.5] * el.section_dims,
                              [1.0] + [0.5] * el.section_dims)  # fmt: skip
        return jnp.asarray(pts, self.e0.dtype), jnp.asarray(wts, self.e0.dtype)

    def _reference_integral(self, integrand):
        """ρ ∫ integrand(s) dV₀ per element, s the shape-function vector, by the mass rule."""
        pts, wts = self._mass_rule()

        def one(e0_el, l):
            def at(p, w):
                X = self._local_point(p, l)
                return w * integrand(self.element.shape(X, l)) * self._dV_factor(e0_el, X, l)

            return self.density * self._measure(l) * jnp.sum(jax.vmap(at)(pts, wts), axis=0)

        return jax.vmap(one)(self._elements(self.e0), self._element_lengths())

    def element_mass_scalar(self) -> Float[Array, "el k k"]:
        """ρ ∫ s sᵀ dV₀ per element (exact by Gauss quadrature for straight elements):
        the element mass matrix is this ⊗ I_d."""
        return self._reference_integral(lambda s: jnp.outer(s, s))

    def element_first_moments(self) -> Float[Array, "el k"]:
        """ρ ∫ s dV₀ per element (gravity and the centre of mass)."""
        return self._reference_integral(lambda s: s)

    def _dV_factor(self, e0_el, X, l):
        """dV₀ / dV_local: det J₀ (continuum elements) or |r₀ₓ| (cable)."""
        J0 = self._J(e0_el, X, l)
        if self.element.fully_parameterized:
            return small.det(J0)
        return jnp.linalg.norm(J0[:, 0])

    def mass_scalar(self) -> Float[Array, "k k"]:
        """The mesh's assembled scalar mass matrix m (n_scalar × n_scalar, banded); the mass
        matrix of the physical coordinates is m ⊗ I_d."""
        k = self.element.slots
        conn = self.connectivity.array
        sidx = (conn[:, :, None] * k + np.arange(k)[None, None, :]).reshape(conn.shape[0], 2 * k)
        m = jnp.zeros((self.n_scalar, self.n_scalar), self.e0.dtype)
        return m.at[sidx[:, :, None], sidx[:, None, :]].add(self.element_mass_scalar())

    def mass_band(self) -> Float[Array, "k b"]:
        """The scalar mass matrix m in lower band storage (`_linalg/banded.py`), half-bandwidth
        2·slots − 1, assembled from the element matrices without forming m."""
        k = self.element.slots
        conn = self.connectivity.array
        sidx = (conn[:, :, None] * k + np.arange(k)[None, None, :]).reshape(conn.shape[0], 2 * k)
        rows = np.broadcast_to(sidx[:, :, None], (conn.shape[0], 2 * k, 2 * k))
        offsets = rows - sidx[:, None, :]
        lower = offsets >= 0  # static: the entries on and below the diagonal
        if offsets.max() > 2 * k - 1:
            raise ValueError("mass_band needs elements whose two nodes are numbered "
                             "consecutively (as add_beam builds them).")  # fmt: skip
        band = jnp.zeros((self.n_scalar, 2 * k), self.e0.dtype)
        return band.at[rows[lower], offsets[lower]].add(self.element_mass_scalar()[lower])

    def cholesky_factor(self) -> Float[Array, "k b"]:
        """The lower Cholesky factor L of the scalar mass matrix, m = L Lᵀ, in band storage
        (`_linalg/banded.py`; L has m's half-bandwidth). The mass matrix is constant, so
        this depends on the model only."""
        return banded.cholesky(self.mass_band())

    def mass_matrix(self) -> Float[Array, "n n"]:
        """This mesh's (constant) block of the mass matrix: m ⊗ I_d, or I in Cholesky
        coordinates."""
        n = self.n_coordinates
        if self.cholesky:
            return jnp.eye(n, dtype=self.e0.dtype)
        return jnp.kron(self.mass_scalar(), jnp.eye(self.element.dim, dtype=self.e0.dtype))

    def kinetic_energy(self, q_mesh, qd_mesh):
        if self.cholesky:
            return 0.5 * jnp.sum(qd_mesh * qd_mesh)
        Ed = self.nodal(qd_mesh)
        el = self._elements(Ed)  # (n_el, 2k, d)
        m = self.element_mass_scalar()
        return 0.5 * jnp.sum(el * jnp.einsum("eab,ebd->ead", m, el))

    def gravity_potential(self, q_mesh, gravity):
        el = self._elements(self.nodal(q_mesh))
        return -jnp.sum(jnp.einsum("ea,ead->ed", self.element_first_moments(), el) @ gravity)

    # ---- elasticity ----------------------------------------------------------------------------
    # The strains are evaluated at all quadrature points of an element at once, from the
    # shape functions' values and derivatives at those points — constants of the element
    # kind and the rule, computed once with NumPy (`_rule_bases`). In unit coordinates
    # p = (ξ, η, ζ) ∈ [0, 1] × [−½, ½]², S(X(p), l) = N(p) ⊙ σ with N = S at l = w = h = 1
    # and σ the slot scales (1 for r, l for r_x, w for r_y, h for r_z: `_scaled`), so
    # ∂r/∂X_i = (D_i ē) / L_i with D_i = ∂N/∂p_i, ē = σ ⊙ e and L = (l, w, h). Each product
    # is one contraction of a constant matrix with the element coordinates, which under
    # vmap (elements, members of a sweep) is one matrix product — not a tiny product per
    # point, element and member.
    def _rule(self, which):
        """(weights (G,), D (n_local, G, K), D_ξξ (G, K)) of the energy rule: `"volume"` (the
        tensor Gauss rule `quadrature`) or `"centre"` (its points along the axis at η = ζ
        = 0, for the Poisson remedy), NumPy, cached per element kind and rule."""
        w, D, Dxx = _rule_bases(self.element, tuple(self.quadrature), which)
        dtype = self.e0.dtype  # float64 bases, cast to the model's dtype
        return w.astype(dtype), D.astype(dtype), Dxx.astype(dtype)

    def _scaled(self, e, l):
        """ē = σ ⊙ e: element coordinates (2·slots, d) scaled by their slots' lengths."""
        factors = {"r": 1.0, "r_x": l, "r_y": self.width, "r_z": self.height}
        sigma = jnp.stack([jnp.asarray(factors[n], e.dtype) for n in self.element.slot_names])
        return e * jnp.tile(sigma, 2)[:, None]

    def _jacobians(self, e, l, D):
        """∂r/∂X_local at the rule's points: (G, d, n_local)."""
        L = jnp.stack([jnp.asarray(l, e.dtype), *self._section()]).astype(e.dtype)
        return jnp.einsum("igk,kd->gdi", D, self._scaled(e, l)) / L

    def _point_coordinates(self, e, l, which):
        """u(e) at the rule's points, (G, n_u): what the strain at a point depends on, linear
        in the element coordinates e — ∂r/∂X_local flattened (continuum elements, n_u = d²)
        or (r_x, r_xx) (cables, n_u = 2d)."""
        _, D, Dxx = self._rule(which)
        if self.element.fully_parameterized:
            J = self._jacobians(e, l, D)
            return J.reshape(J.shape[0], -1)
        ebar = self._scaled(e, l)
        rx = jnp.einsum("gk,kd->gd", D[0], ebar) / l
        rxx = jnp.einsum("gk,kd->gd", Dxx, ebar) / l**2
        return jnp.concatenate([rx, rxx], axis=1)

    def _point_strain(self, u, u0):
        """The strain measures at one point from its `_point_coordinates` u and those of the
        reference configuration u0: Green–Lagrange E = ½(FᵀF − I), F = J J₀⁻¹ (continuum
        elements), or (ε, k − k₀) with the Green axial strain ε = (|r_x|² − |r₀ₓ|²)/(2|r₀ₓ|²)
        and the curvature vector k = r_x × r_xx / |r_x|³ (cable; a scalar in the plane)."""
        d = self.element.dim
        if self.element.fully_parameterized:
            J, J0 = u.reshape(d, -1), u0.reshape(d, -1)
            F = small.matmul(J, small.inv(J0))
            return 0.5 * (small.matmul(F.T, F) - jnp.eye(F.shape[0], dtype=F.dtype))

        def kinematics(v):
            rx, rxx = v[:d], v[d:]
            if d == 2:
                k = (rx[0] * rxx[1] - rx[1] * rxx[0])[None]
            else:
                k = jnp.cross(rx, rxx)
            n2 = small.inner(rx, rx)
            return n2, k / (n2 * jnp.sqrt(n2))  # |r_x|³ (sqrt, not pow: cheaper)

        (n2, k), (n2_0, k0) = kinematics(u), kinematics(u0)
        return jnp.concatenate([((n2 - n2_0) / (2 * n2_0))[None], k - k0])

    def _strains(self, e, e0_el, l, which):
        """Strain measures at the rule's points (G, ...) (`_point_strain`)."""
        u, u0 = self._point_coordinates(e, l, which), self._point_coordinates(e0_el, l, which)
        return jax.vmap(self._point_strain)(u, u0)

    def _dV_factors(self, e0_el, l, which):
        """dV₀ / dV_local at the rule's points: det J₀ (continuum elements) or |r₀ₓ| (cable)."""
        _, D, _ = self._rule(which)
        J0 = self._jacobians(e0_el, l, D)
        if self.element.fully_parameterized:
            return jax.vmap(small.det)(J0)
        return jnp.sqrt(small.inner(J0[:, :, 0], J0[:, :, 0]))

    def _cable_section(self):
        """Area and bending moment of the section: bending is about the local z axis (in the
        plane) or isotropic (in space, where the builder requires a square section)."""
        return self.width * self.height, self.height * self.width**3 / 12

    def _energy_terms(self):
        """The element energy as Σ over terms (rule, W) of ∫ W(s) dV₀ over the rule, W the
        energy density as a function of the strain measures s at a point."""
        el = self.element
        if not el.fully_parameterized:
            A, inertia = self._cable_section()
            # ½ (EA ε² + EI |k − k₀|²) per unit length, per unit volume (the measure has A)
            return (("volume", lambda s: 0.5 * self.young * (
                s[0] ** 2 + inertia / A * jnp.sum(s[1:] ** 2))),)  # fmt: skip
        lam, mu = lame(self.young, self.poisson, plane_stress=el.dim == 2)
        if self.poisson_remedy == "full":
            return (("volume", lambda E: _svk(E, lam, mu)),)
        mu0 = 0.5 * self.young
        return (("volume", lambda E: _svk(E, 0.0, mu0)),
                ("centre", lambda E: _svk(E, lam, mu) - _svk(E, 0.0, mu0)))  # fmt: skip

    def _point_weights(self, e0_el, l, which):
        """The rule's weights times dV₀ at its points (G,): ∫ f dV₀ = Σ_g c_g f(X_g)."""
        return self._measure(l) * self._rule(which)[0] * self._dV_factors(e0_el, l, which)

    def _element_energy(self, strains_of, e0_el, l):
        """∫ W(s(X)) dV₀ over one element, with `strains_of(rule)` the strain measures at a
        rule's points — or their rates, for the dissipation function (W is a quadratic form
        in either)."""
        return sum(jnp.sum(self._point_weights(e0_el, l, which) * jax.vmap(W)(strains_of(which)))
                   for which, W in self._energy_terms())  # fmt: skip

    def _element_hessians(self, e, e0_el, l, consts=None):
        """(K_e, D_e): ∂²U_e/∂e² and, with damping, ∂²R_e/∂ė² (else None) of one element.

        The strain at a point depends on e only through the point coordinates u = B_g e
        (`_point_coordinates`, linear: B_g is constant), so with c_g the point weights,

            ∂²U_e/∂e² = Σ_g c_g B_gᵀ (∂²W(s(u))/∂u²) B_g,

        and likewise for the dissipation, whose density W(ṡ), ṡ = (∂s/∂u) u̇, is a quadratic
        form in u̇. The n_u × n_u Hessians (n_u = 4 for the planar cable, against its 8
        element coordinates) come by forward-over-forward mode at every point; B_g by forward
        mode through the linear map. Equal to `jax.hessian` of the element energy (tested to
        round-off), at a fraction of its XLA:CPU kernels, whose overhead dominates a small
        mesh's cost."""
        K, D = 0.0, None if self.damping is None else 0.0
        if consts is None:
            consts = self._hessian_constants(e0_el, l)
        for (which, W), (B, u0, c) in zip(self._energy_terms(), consts, strict=True):
            u = self._point_coordinates(e, l, which)
            c = c[:, None, None]
            K = K + _sandwich(B, c * _point_hessians(self._point_strain, W, u, u0))
            if D is not None:
                D = D + _sandwich(B, c * _rate_hessians(self._point_strain, W, u, u0))
        return K, (None if D is None else self.damping * D)

    def _hessian_constants(self, e0_el, l):
        """What `_element_hessians` takes from the reference configuration alone, per energy
        term: B_g (G, n_u, size), u0 (G, n_u) and the point weights c_g (G,)."""
        out = []
        for which, _ in self._energy_terms():
            coords = lambda x, which=which: self._point_coordinates(x.reshape(e0_el.shape), l,  # noqa: E731
                                                                    which)  # fmt: skip
            B = jax.jacfwd(coords)(jnp.zeros(e0_el.size, e0_el.dtype))
            out.append((B, self._point_coordinates(e0_el, l, which),
                        self._point_weights(e0_el, l, which)))  # fmt: skip
        return tuple(out)

    def newton_constants(self):
        """What `newton_band` takes from the model alone (the reference configuration, the
        element masses), per element: computed outside a loop or a conditional branch that
        refreshes the matrix, so that it is not recomputed there (XLA moves loop invariants
        out of loops, not out of conditionals)."""
        e0 = self._elements(self.e0)
        lengths = self._element_lengths()
        terms = jax.vmap(self._hessian_constants)(e0, lengths)
        eye = jnp.eye(self.element.dim, dtype=e0.dtype)
        mass = jax.vmap(lambda me: jnp.kron(me, eye))(self.element_mass_scalar())
        return dict(e0=e0, lengths=lengths, terms=terms, mass=mass)

    # ---- the dense point map of a small mesh ----------------------------------------------------
    def _all_point_coordinates(self, q_mesh, which):
        """u at every point of the rule over the mesh, (elements · points, n_u)."""
        el = self._elements(self.nodal(q_mesh))
        u = jax.vmap(lambda e, l: self._point_coordinates(e, l, which))(el,
                                                                        self._element_lengths())
        return u.reshape(-1, u.shape[-1])

    def precompute(self) -> ANCFMesh:
        """This mesh with `point_maps` computed, if it has at most `POINT_MAP_MAX` coordinates
        (else itself). The strain at a point depends on q only through the point coordinates
        u, linear in q (`_point_coordinates`), so for a small mesh u at all its points is
        one product, u = u₀ + G (q − q_ref) (`_mapped`), and the elastic and damping forces
        (by autodiff of the energy, as ever) are then a product, the point densities'
        gradients, and the transposed product: about half the XLA:CPU kernels of the
        element-by-element evaluation, whose per-kernel overhead dominates a small mesh. G
        depends on the reference geometry, so it is computed from the model's parameters
        (differentiably) once per compiled run, outside the time loop:
        `tlismni_jax.simulate` and the other drivers call `Model.precompute` on the model
        they are given, so maps made before an edit are made again (the cost of one force
        evaluation's Jacobian, once per run)."""
        if self.n_coordinates > POINT_MAP_MAX:
            return self
        zero = jnp.zeros(self.n_coordinates, self.e0.dtype)
        q_ref = self.from_nodal(self.e0)
        e0, lengths = self._elements(self.e0), self._element_lengths()
        maps = []
        for which, _ in self._energy_terms():
            G = jax.jacfwd(lambda x, which=which: self._all_point_coordinates(x, which))(zero)
            c = jax.vmap(lambda e, l, which=which: self._point_weights(e, l, which))(e0, lengths)
            # each element's block of G: its points' rows, its coordinates' columns
            B = jax.vmap(lambda Ge, idx: Ge[:, :, idx])(
                G.reshape(lengths.shape[0], -1, *G.shape[1:]), self._element_dofs())
            maps.append((G, self._all_point_coordinates(q_ref, which), c.reshape(-1), B,
                         q_ref))
        return dataclasses.replace(self, point_maps=tuple(maps))

    def _dense_energy(self, q_mesh, qd_mesh=None):
        """Σ over the terms of Σ_p c_p W(s_p) with u = G q (`point_maps`), or with
        qd_mesh the dissipation's Σ_p c_p W(ṡ_p), ṡ = (∂s/∂u) G q̇ (the damping factor
        apart)."""
        total = 0.0
        for (_, W), (G, u0, c, _, q_ref) in zip(self._energy_terms(), self.point_maps,
                                                strict=True):  # fmt: skip
            u = _mapped(G, u0, q_ref, q_mesh)
            if qd_mesh is None:
                dens = jax.vmap(lambda v, v0, W=W: W(self._point_strain(v, v0)))(u, u0)
            else:
                def rate(v, vd, v0, W=W):
                    return W(jax.jvp(lambda x: self._point_strain(x, v0), (v,), (vd,))[1])

                dens = jax.vmap(rate)(u, G @ qd_mesh, u0)
            total = total + jnp.sum(c * dens)
        return total

    def newton_dense(self, q_mesh, c_k, c_d, constants=None) -> Float[Array, "n n"]:
        """c_K K + c_D D of this mesh as a dense n × n matrix (no mass): with `point_maps`,
        K = Σ_p c_p G_pᵀ (∂²W/∂u²) G_p, the point Hessians from the mapped u of all the
        mesh's points at once, each element's sum formed from its block of G and scattered
        into the matrix; likewise D; else (or in Cholesky coordinates, whose maps are of p, while
        this matrix is of the physical e) the band of `newton_band`, expanded."""
        if self.point_maps is None or self.cholesky:
            return banded.to_dense(self.newton_band(q_mesh, None, c_k, c_d, mass=False,
                                                    constants=constants))  # fmt: skip
        Ke, dofs = 0.0, self._element_dofs()
        for (_, W), (G, u0, c, B, q_ref) in zip(self._energy_terms(), self.point_maps,
                                                strict=True):  # fmt: skip
            u = _mapped(G, u0, q_ref, q_mesh)
            H = c_k * _point_hessians(self._point_strain, W, u, u0)
            if self.damping is not None:
                H = H + (c_d * self.damping) * _rate_hessians(self._point_strain, W, u, u0)
            # Element by element: a point's row of G is nonzero on its element's coordinates
            # only, and the dense product Gᵀ H G would cost (n / element size)² as many flops
            # as the scatter below.
            Ke = Ke + jax.vmap(_sandwich)(B, (c[:, None, None] * H).reshape(B.shape[0], -1,
                                                                           *H.shape[1:]))
        n = self.n_coordinates
        return jnp.zeros((n, n), Ke.dtype).at[dofs[:, :, None], dofs[:, None, :]].add(Ke)

    def _element_dofs(self) -> np.ndarray:
        """The mesh coordinates of each element's coordinates (static): (elements, 2·slots·d),
        node-major, slot, direction."""
        k, d = self.element.slots, self.element.dim
        conn = self.connectivity.array
        return (conn[:, :, None] * (k * d) + np.arange(k * d)[None, None, :]).reshape(
            conn.shape[0], -1)

    def strain_energy(self, q_mesh):
        """U = Σ_elements ∫ W dV₀ (vmapped over the elements; by the point map where
        `point_maps` is set)."""
        if self.point_maps is not None:
            return self._dense_energy(q_mesh)
        el = self._elements(self.nodal(q_mesh))
        e0 = self._elements(self.e0)

        def one(e, e0_el, l):
            return self._element_energy(lambda r: self._strains(e, e0_el, l, r), e0_el, l)

        return jnp.sum(jax.vmap(one)(el, e0, self._element_lengths()))

    def dissipation(self, q_mesh, qd_mesh):
        """Kelvin–Voigt dissipation function R = c ∫ W(Ė) dV₀; damping forces are −∂R/∂q̇."""
        if self.point_maps is not None:
            return self.damping * self._dense_energy(q_mesh, qd_mesh)
        el = self._elements(self.nodal(q_mesh))
        eld = self._elements(self.nodal(qd_mesh))
        e0 = self._elements(self.e0)

        def one(e, ed, e0_el, l):
            def rate(r):
                return jax.jvp(lambda x: self._strains(x, e0_el, l, r), (e,), (ed,))[1]

            return self._element_energy(rate, e0_el, l)

        return self.damping * jnp.sum(jax.vmap(one)(el, eld, e0, self._element_lengths()))

    # ---- the outer loop's Newton matrix (`_integrator/newton.py`) ------------------------------
    def newton_band(self, q_mesh, qd_mesh, c_k, c_d, mass=True,
                    constants=None) -> Float[Array, "n b"]:
        """M + c_K K + c_D D of this mesh in its physical nodal coordinates, in lower band
        storage (half-bandwidth 2·slots·d − 1): element by element, the mass m_e ⊗ I_d, the
        tangent stiffness K_e = ∂²U_e/∂e² and the damping matrix D_e = ∂²R_e/∂ė² (the
        dissipation is quadratic in the rates), by autodiff at the quadrature points
        (`_element_hessians`) vmapped over the elements, scattered into the band. The
        damping force's dependence on the positions is left out (it is O(c ė) against K);
        D_e does not depend on the rates, so `qd_mesh` is not read. With `mass=False`, the
        band of c_K K + c_D D alone. `constants`: `newton_constants()`, computed here if not
        given."""
        k, d = self.element.slots, self.element.dim
        el = self._elements(self.nodal(q_mesh))
        if constants is None:
            constants = self.newton_constants()
        size = 2 * k * d

        K, D = jax.vmap(self._element_hessians)(el, constants["e0"], constants["lengths"],
                                                constants["terms"])  # fmt: skip
        A = c_k * K.reshape(-1, size, size)
        if D is not None:
            A = A + c_d * D.reshape(-1, size, size)
        if mass:
            A = A + constants["mass"]
        # Element coordinates → mesh coordinates: node-major, slot, direction.
        conn = self.connectivity.array
        if np.array_equal(conn, np.arange(conn.shape[0])[:, None] + np.arange(2)):
            return banded.chain_band(A, k * d)  # a chain: no scatter
        gidx = self._element_dofs()
        rows = np.broadcast_to(gidx[:, :, None], (conn.shape[0], size, size))
        offsets = rows - gidx[:, None, :]
        lower = offsets >= 0
        if offsets.max() > size - 1:
            raise ValueError("newton_band needs elements whose two nodes are numbered "
                             "consecutively (as add_beam builds them).")  # fmt: skip
        band = jnp.zeros((self.n_coordinates, size), A.dtype)
        return band.at[rows[lower], offsets[lower]].add(A[lower])

    # ---- material points -------------------------------------------------------------------------
    def _locate(self, xi):
        """Element and local ξ of the mesh's parametric coordinate xi ∈ [0, 1] (static)."""
        xi = float(xi)
        if not 0.0 <= xi <= 1.0:
            raise ValueError(f"xi is the position along the beam as a fraction of its length, "
                             f"in [0, 1]; got {xi}.")  # fmt: skip
        n = self.n_elements
        k = min(int(np.floor(xi * n)), n - 1)
        return k, xi * n - k

    def _point_args(self, q_mesh, xi, y, z):
        k, local = self._locate(xi)
        e = self._elements(self.nodal(q_mesh))[k]
        e0_el = self._elements(self.e0)[k]
        l = self._element_lengths()[k]
        sec = [y, z][: self.element.section_dims]
        X = jnp.stack([jnp.asarray(local, e.dtype) * l] + [jnp.asarray(s, e.dtype) for s in sec])
        return e, e0_el, X, l

    def position(self, q_mesh, xi, y=0.0, z=0.0):
        """Global position of the material point at fraction `xi` of the length and section
        offsets (y, z) in metres."""
        e, _, X, l = self._point_args(q_mesh, xi, y, z)
        return small.matmul(e.T, self.element.shape(X, l))

    def deformation_gradient(self, q_mesh, xi, y=0.0, z=0.0):
        """F = ∂r/∂r₀ at a material point (fully parameterized elements)."""
        if not self.element.fully_parameterized:
            raise ValueError(f"The {self.element.name!r} element has no cross-section "
                             "gradients, so F is not defined; use a fully parameterized "
                             "element ('beam' or 'planar_beam').")  # fmt: skip
        e, e0_el, X, l = self._point_args(q_mesh, xi, y, z)
        return small.matmul(self._J(e, X, l), small.inv(self._J(e0_el, X, l)))

    def area_ratio(self, q_mesh, xi, y=0.0, z=0.0):
        """da/dA of the cross-section through a material point by Nanson's formula,
        n da = J F⁻ᵀ N dA: da/dA = J |F⁻ᵀ N|, N the reference normal (the beam axis). In the
        plane it is the ratio of section lengths (plane stress: the thickness is not
        tracked)."""
        F = self.deformation_gradient(q_mesh, xi, y, z)
        e, e0_el, X, l = self._point_args(q_mesh, xi, y, z)
        N = self._J(e0_el, X, l)[:, 0]
        N = N / jnp.linalg.norm(N)
        return jnp.linalg.det(F) * jnp.linalg.norm(jnp.linalg.solve(F.T, N))

    def midpoint_deflection(self, q_mesh, normal=None):
        """Transverse deformation at the material mid-point (Fig. 6): its distance from the
        chord through the beam's two ends. In the plane it is signed (positive to the left of
        the chord from end A to end B); in space it is signed along `normal` when given
        (the deflection component along normal × chord), else the unsigned distance."""
        a, b = self.position(q_mesh, 0.0), self.position(q_mesh, 1.0)
        m = self.position(q_mesh, 0.5)
        c = b - a
        c = c / jnp.linalg.norm(c)
        d = m - a
        if self.element.dim == 2:
            return c[0] * d[1] - c[1] * d[0]
        if normal is None:
            return jnp.linalg.norm(d - (d @ c) * c)
        n = jnp.asarray(normal, d.dtype)
        return jnp.cross(n / jnp.linalg.norm(n), c) @ d
