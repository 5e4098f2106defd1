"""Flexible bodies (ANCF beams and cables) against closed forms and conservation laws.

Element kinds: `beam` (3-D fully parameterized: r, r_x, r_y, r_z), `cable` (3-D gradient
deficient: r, r_x), `planar_beam`, `planar_cable`.

References, per section below:
1. Mass: the element mass matrix ρ∫SᵀS dV integrated exactly (Gauss) with shape functions that
   contain rigid motion reproduces the rigid-body mass, first moment and moments of inertia of
   the straight bar exactly (round-off, ~1e-15).
2. Elastic forces: Q = −∂(U + V)/∂q (autodiff in the library) against central differences;
   rigid motion gives zero strain.
3. Statics: the cantilever tip deflection PL³/(3EI) (Euler–Bernoulli) and
   PL³/(3EI) + PL/(κGA) (Timoshenko, κ = 5/6 for a rectangle).
4. Modes: the cantilever frequencies (β_n L)² √(EI/(ρAL⁴)) (Euler–Bernoulli, for the cables),
   and Huang's Timoshenko frequency equation (for the fully parameterized elements, which carry
   shear deformation and rotary inertia).
5.–6. Dynamics: energy conservation of the trapezoidal rule, dissipation by Kelvin–Voigt
   damping, and the invariance of the trajectory under the (linear) Cholesky coordinates.
7. Outputs: homogeneous deformations (F = F0, Nanson's formula), the sagitta of a circular arc.
8. Bad input. 9. Mesh convergence. 10. float32.

Cost: JAX compilation dominates (3–10 s per simulated model structure on 2 cores); every
model and simulation is built once in a module-scoped fixture, meshes and runs are tiny, and
library quantities are evaluated through jitted wrappers (eager autodiff of the element
integrals dispatches thousands of small ops).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import central_difference_gradient, timoshenko_cantilever_frequencies

import tlismni_jax as tj
from tlismni_jax._linalg import banded
from tlismni_jax._model.ancf import POINT_MAP_MAX

jax.config.update("jax_enable_x64", True)

KINDS = ["beam", "cable", "planar_beam", "planar_cable"]
G = 9.81

# ---- jitted wrappers (one compilation per model structure) ---------------------------------------


@eqx.filter_jit
def _mass_matrix(model):
    return model.mass_matrix(model.q0)


@eqx.filter_jit
def _kinetic(model, q, qd):
    return model.kinetic_energy(q, qd)


@eqx.filter_jit
def _potential(model, q):
    return model.potential_energy(q)


@eqx.filter_jit
def _strain_and_elastic_force(model, q):
    U, g = jax.value_and_grad(model.strain_energy)(q)
    return U, -g


@eqx.filter_jit
def _forces(model, q):
    return model.generalized_forces(jnp.zeros((), q.dtype), q, jnp.zeros_like(q))


def _dim(kind):
    return tj.ELEMENTS[kind].dim


def _nodal(model, q):
    """(n_nodes, slots, d) physical nodal coordinates of the model's only mesh."""
    mesh = model.meshes[0]
    return np.asarray(model.physical(jnp.asarray(q)))[mesh.index.array].reshape(
        mesh.n_nodes, mesh.element.slots, mesh.element.dim
    )


def _q_of(model, nodal):
    """q of a model whose only content is one mesh, from its physical nodal coordinates."""
    mesh = model.meshes[0]
    assert model.n_coordinates == mesh.n_coordinates and mesh.index.array.flat[0] == 0
    return model.from_physical(jnp.asarray(np.asarray(nodal).reshape(-1), model.dtype))


def _affine(nodal, F, t=None):
    """Apply x ↦ F x + t to the material: positions r ↦ F r + t, gradients g ↦ F g."""
    out = np.einsum("ij,nsj->nsi", F, nodal)
    if t is not None:
        out[:, 0] += t
    return out


def _random_rotation(rng, dim):
    Q, R = np.linalg.qr(rng.standard_normal((dim, dim)))
    Q = Q @ np.diag(np.sign(np.diag(R)))
    if np.linalg.det(Q) < 0:
        Q[:, 0] = -Q[:, 0]
    return Q


def _cross_matrix(omega):
    """ω×· as a matrix (3-D), or the in-plane rotation rate ω ẑ×· (2-D, ω a scalar)."""
    if np.ndim(omega) == 0:
        return omega * np.array([[0.0, -1.0], [1.0, 0.0]])
    w = np.asarray(omega, float)
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


# ---- 1. mass matrix ------------------------------------------------------------------------------

# A free, oblique, non-square beam of 3 elements (square for the 3-D cable, which requires it).
FREE = dict(n_elements=3, length=0.4, width=0.02, height=0.03, density=7800.0, young=2e11)
FREE_START = np.array([0.1, 0.2, 0.3])
FREE_DIRECTION = np.array([1.0, 2.0, 2.0])


def _free_section(kind):
    return (FREE["width"], FREE["width"] if kind == "cable" else FREE["height"])


@functools.cache
def free_beam_of(kind):
    """(kind, model, mass): an unconstrained oblique beam under gravity (built without the
    projection, which has nothing to project: saves its compilation)."""
    d = _dim(kind)
    b = tj.ModelBuilder(dim=d, gravity=(0.0, 0.0, -G) if d == 3 else (0.0, -G))
    w, h = _free_section(kind)
    b.add_beam("bar", element=kind, start=FREE_START[:d], direction=FREE_DIRECTION[:d],
               **{**FREE, "width": w, "height": h})  # fmt: skip
    model = b.build(project=False)
    mass = FREE["density"] * FREE["length"] * w * h
    return kind, model, mass


@pytest.fixture(scope="module", params=KINDS)
def free_beam(request):
    return free_beam_of(request.param)


@pytest.fixture(scope="module", params=["beam", "planar_beam"])
def free_continuum_beam(request):
    """The fully parameterized elements only (they have a deformation gradient)."""
    return free_beam_of(request.param)


def test_mass_matrix_rigid_translation(free_beam):
    """A rigid translation (every node position moving at v, gradients fixed):
    q̇ᵀMq̇ = 2T = m|v|², both through the assembled M and through `kinetic_energy`. Exact
    quadrature of ρ∫ssᵀ and a partition of unity h₁ + h₃ = 1: round-off only (1e-13)."""
    kind, model, m = free_beam
    d = _dim(kind)
    v = np.array([0.3, -0.7, 1.1])[:d]
    nodal_v = np.zeros_like(_nodal(model, model.q0))
    nodal_v[:, 0] = v
    qd = np.asarray(_q_of(model, nodal_v))
    M = np.asarray(_mass_matrix(model))
    np.testing.assert_allclose(qd @ M @ qd, m * v @ v, rtol=1e-13)
    np.testing.assert_allclose(2 * float(_kinetic(model, model.q0, qd)), m * v @ v, rtol=1e-13)
    np.testing.assert_allclose(M, M.T, rtol=0, atol=1e-15 * np.abs(M).max())


def test_first_moment_is_mass_times_centroid(free_beam):
    """Gravity potential of the reference = −m g·c with the centroid c at mid-length on the
    axis (∫ρ r dV = m c); and the element first moments ρ∫s dV contracted with the nodal
    coordinates give each element's m_e c_e. Exact (1e-13)."""
    kind, model, m = free_beam
    d = _dim(kind)
    axis = FREE_DIRECTION[:d] / np.linalg.norm(FREE_DIRECTION[:d])
    centroid = FREE_START[:d] + 0.5 * FREE["length"] * axis
    g = np.asarray(model.gravity)
    V = float(_potential(model, model.q0))
    np.testing.assert_allclose(V, -m * centroid @ g, rtol=1e-13)
    # per element: moments (n_el, 2·slots) against the element's nodal vectors
    mesh = model.meshes[0]
    moments = np.asarray(eqx.filter_jit(lambda me: me.element_first_moments())(mesh))
    e0 = np.asarray(mesh.e0)
    n_el, l = mesh.n_elements, FREE["length"] / mesh.n_elements
    for k in range(n_el):
        el = e0[k : k + 2].reshape(-1, d)
        c_k = FREE_START[:d] + (k + 0.5) * l * axis
        np.testing.assert_allclose(moments[k] @ el, m / n_el * c_k, rtol=1e-13, atol=1e-16)


def test_rigid_rotation_about_a_transverse_axis(free_beam):
    """Rigid rotation at rate ω about the transverse axis a through node 0 (ṙ = ω×(r − r₀),
    ġ = ω×g): T = ½ I ω² with I = m(L²/3 + t²/12), t the section size in the plane of
    rotation (the fully parameterized elements carry the section's rotary inertia), and
    I = mL²/3 for the cables (a line of mass). Exact (1e-12)."""
    kind, model, m = free_beam
    el = tj.ELEMENTS[kind]
    nodal = _nodal(model, model.q0)
    r0 = nodal[0, 0]
    L, omega = FREE["length"], 2.5
    if el.dim == 3:
        # a = any unit vector ⟂ axis; for the beam take its section z axis, so that the
        # rotation plane contains the axis and the section y axis (of size width).
        axis = nodal[0, 1] / np.linalg.norm(nodal[0, 1])
        a = nodal[0, 3] if kind == "beam" else np.cross(axis, [0.0, 0.0, 1.0])
        W = _cross_matrix(omega * a / np.linalg.norm(a))
    else:
        W = _cross_matrix(omega)  # about the out-of-plane axis: the plane holds the width
    t = FREE["width"]
    inertia = m * (L**2 / 3 + (t**2 / 12 if el.fully_parameterized else 0.0))
    rates = np.einsum("ij,nsj->nsi", W, nodal)
    rates[:, 0] = (nodal[:, 0] - r0) @ W.T
    qd = _q_of(model, rates)
    T = float(_kinetic(model, model.q0, qd))
    np.testing.assert_allclose(T, 0.5 * inertia * omega**2, rtol=1e-12)


def test_rotary_inertia_about_the_beam_axis():
    """Spin at rate ω about the beam axis (3-D fully parameterized element): the nodes lie on
    the axis and r_x ∥ ω do not move, ṙ_y = ω×r_y, ṙ_z = ω×r_z, and T = ½ I ω² with the polar
    moment I = ρL(wh³ + hw³)/12 of the w × h section. Exact (1e-12)."""
    kind, model, _ = free_beam_of("beam")
    nodal = _nodal(model, model.q0)
    axis = nodal[0, 1] / np.linalg.norm(nodal[0, 1])
    omega = 3.0
    W = _cross_matrix(omega * axis)
    rates = np.einsum("ij,nsj->nsi", W, nodal)
    rates[:, 0] = (nodal[:, 0] - nodal[0, 0]) @ W.T
    np.testing.assert_allclose(rates[:, :2], 0, atol=1e-15)  # positions on the axis, r_x along
    w, h = _free_section(kind)
    inertia = FREE["density"] * FREE["length"] * (w * h**3 + h * w**3) / 12
    T = float(_kinetic(model, model.q0, _q_of(model, rates)))
    np.testing.assert_allclose(T, 0.5 * inertia * omega**2, rtol=1e-12)


# ---- 2. elastic forces ---------------------------------------------------------------------------

FD_STEP = 1e-6  # coordinates are O(0.1–1) (positions in m, gradients dimensionless)


def test_elastic_forces_match_finite_differences(free_beam):
    """Q(q, q̇ = 0) (autodiff of the element energies, as the integrator sees it) equals
    −∂(U + V)/∂q by central differences at a random deformed configuration (reference + 1e-2
    random: strains ~1e-2, where the energy's terms beyond quadratic in q are exercised).
    Error relative to ‖Q‖∞, measured over the kinds: 2–8e-8 at h = 1e-5 and 2–8e-10 at
    h = 1e-6 (the truncation h²|U'''|/6, ∝ h²), 1–5e-10 at 1e-7 (the round-off ε|U|/h takes
    over). At h = 1e-6 the bound 1e-8 leaves a factor 12."""
    kind, model, _ = free_beam
    rng = np.random.default_rng(1)
    q = np.asarray(model.q0) + 1e-2 * rng.standard_normal(model.n_coordinates)
    Q = np.asarray(_forces(model, jnp.asarray(q)))
    fd = -central_difference_gradient(
        lambda x: model.strain_energy(x) + model.potential_energy(x), q, FD_STEP
    )
    err = np.max(np.abs(Q - fd)) / np.max(np.abs(Q))
    assert err < 1e-8, (kind, err)


def test_rigid_motion_is_strain_free(free_beam):
    """A random rotation R and translation of the reference (r ↦ Rr + t, g ↦ Rg) leaves
    the strain zero: U and the elastic force vanish to round-off. Scales: U of the 1e-2
    random deformation of the previous test, and its elastic force. Round-off in the strain
    ~1e-16 gives U/U_def ~ (1e-16/1e-2)² and |Q|/|Q_def| ~ 1e-16/1e-2; bounds 1e-20, 1e-11."""
    kind, model, _ = free_beam
    rng = np.random.default_rng(2)
    d = _dim(kind)
    q_def = np.asarray(model.q0) + 1e-2 * rng.standard_normal(model.n_coordinates)
    U_def, Q_def = _strain_and_elastic_force(model, jnp.asarray(q_def))
    R = _random_rotation(rng, d)
    q_rig = _q_of(model, _affine(_nodal(model, model.q0), R, rng.standard_normal(d)))
    U, Q = _strain_and_elastic_force(model, q_rig)
    assert abs(float(U)) < 1e-20 * float(U_def), (kind, float(U), float(U_def))
    assert np.max(np.abs(Q)) < 1e-11 * np.max(np.abs(Q_def)), kind


def _element_hessians_and_autodiff(mesh, e, e0_el, l):
    """`ANCFMesh._element_hessians` and `jax.hessian` of the element energy and of the
    element dissipation function in the rates (the formulation it replaced)."""
    size = e.size

    def energy(x):
        return mesh._element_energy(lambda r: mesh._strains(x.reshape(e.shape), e0_el, l, r),
                                    e0_el, l)  # fmt: skip

    def dissipation(xd):
        def rate(r):
            return jax.jvp(lambda x: mesh._strains(x, e0_el, l, r), (e,),
                           (xd.reshape(e.shape),))[1]  # fmt: skip

        return mesh.damping * mesh._element_energy(rate, e0_el, l)

    K, D = mesh._element_hessians(e, e0_el, l)
    x = e.reshape(size)
    return K, D, jax.hessian(energy)(x), jax.hessian(dissipation)(jnp.zeros(size, e.dtype))


# The 3-D beam (continuum, two energy terms) and the planar cable (axial and bending) run in CI;
# the other elements' strains enter the same generic form (slow variants).
@pytest.mark.parametrize("kind,remedy", [
    ("beam", None), ("planar_cable", None),
    *(pytest.param(k, r, marks=pytest.mark.slow)
      for k, r in (("cable", None), ("planar_beam", None), ("planar_beam", "full")))])  # fmt: skip
def test_element_hessians_equal_the_autodiff_hessian_of_the_energy(kind, remedy):
    """The Newton matrix's element stiffness Σ_g c_g B_gᵀ(∂²W/∂u²)B_g (point coordinates
    u = B_g e, `_element_hessians`) and damping matrix equal `jax.hessian` of the element
    energy and dissipation function, at a random deformed configuration (reference + 1e-2
    random). The two differ only in the order of the same sums: agreement to round-off,
    measured 1e-16–4e-16 of the largest entry; bound 1e-13."""
    d = _dim(kind)
    b = tj.ModelBuilder(dim=d, gravity=(0.0,) * d)
    w, h = _free_section(kind)
    b.add_beam("bar", element=kind, start=FREE_START[:d], direction=FREE_DIRECTION[:d],
               damping=1e-3, poisson_remedy=remedy,
               **{**FREE, "width": w, "height": h})  # fmt: skip
    model = b.build(project=False)
    mesh = model.meshes[0]
    rng = np.random.default_rng(4)
    q = jnp.asarray(np.asarray(model.q0) + 1e-2 * rng.standard_normal(model.n_coordinates))
    el = mesh._elements(mesh.nodal(q[mesh.index.array.reshape(-1)]))
    e0 = mesh._elements(mesh.e0)
    both = eqx.filter_jit(jax.vmap(functools.partial(_element_hessians_and_autodiff, mesh)))
    K, D, K_ref, D_ref = both(el, e0, mesh._element_lengths())
    for ours, ref in ((K, K_ref), (D, D_ref)):
        scale = np.max(np.abs(ref))
        assert scale > 0
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-13 * scale)


@pytest.mark.parametrize("kind,remedy,cholesky", [
    ("beam", None, False),  # 3-D continuum, two energy terms (the centreline remedy)
    # the 3-D cable's point maps are the planar cable's in one more direction (slow variant)
    pytest.param("cable", None, False, marks=pytest.mark.slow),
    ("planar_cable", None, False)])  # fmt: skip
def test_point_maps_give_the_element_by_element_forces_and_matrix(kind, remedy, cholesky):
    """`Model.precompute` changes how a small mesh's strains are evaluated (every point's
    coordinates at once, u = u₀ + G (q − q_ref): `ANCFMesh.precompute`), not what. At a random
    deformed state (reference + 1e-2 random, random rates) the elastic, damping and gravity
    forces, the Newton matrix block c_K K + c_D D and the gradient of a force with respect to
    Young's modulus and the section width (G is a function of the geometry; planar cable) equal
    the element-by-element forms. The same sums in another order: measured ≤ 1.1e-14 of the
    largest entry; bound 1e-12. (Cholesky coordinates: `test_cholesky_run_matches_physical_run`
    and `test_float32_pendulum` run through the point maps too.) A precomputed model edited and
    precomputed again has the edited model's maps."""
    d = _dim(kind)
    b = tj.ModelBuilder(dim=d)
    w, h = _free_section(kind)
    b.add_beam("bar", element=kind, start=FREE_START[:d], direction=FREE_DIRECTION[:d],
               damping=1e-3, poisson_remedy=remedy, cholesky=cholesky,
               **{**FREE, "width": w, "height": h})  # fmt: skip
    model = b.build(project=False)
    pre = model.precompute()
    assert pre.meshes[0].point_maps is not None and model.meshes[0].point_maps is None
    rng = np.random.default_rng(5)
    n = model.n_coordinates
    q = jnp.asarray(np.asarray(model.q0) + 1e-2 * rng.standard_normal(n))
    qd = jnp.asarray(rng.standard_normal(n))
    v = jnp.asarray(rng.standard_normal(n))

    def close(ours, ref):
        scale = np.max(np.abs(ref))
        assert scale > 0
        np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12 * scale)

    @eqx.filter_jit
    def forces_and_matrix(m):
        return (m.generalized_forces(jnp.zeros(()), q, qd),
                m.meshes[0].newton_dense(q, 1e-6, 1e-3))  # fmt: skip

    for ours, ref in zip(forces_and_matrix(pre), forces_and_matrix(model), strict=True):
        close(ours, ref)
    if kind != "planar_cable" or cholesky:
        return  # (the gradient once: it compiles for ~10 s)

    # A precomputed model edited and precomputed again has the edited model's maps, not stale
    # ones (the drivers precompute whatever model they are given).
    def widened(m):
        return eqx.tree_at(lambda m: m.meshes[0].width, m, 2 * w).precompute()

    weights = lambda m: np.asarray(m.meshes[0].point_maps[0][2])  # noqa: E731
    np.testing.assert_allclose(weights(widened(pre)), weights(widened(model)), rtol=1e-15)
    assert not np.allclose(weights(widened(pre)), weights(pre))

    @eqx.filter_jit
    def grad_of_force(params, precompute):
        def f(p):
            m = eqx.tree_at(lambda m: (m.meshes[0].young, m.meshes[0].width), model,
                            (p[0], p[1]))  # fmt: skip
            m = m.precompute() if precompute else m
            return m.generalized_forces(jnp.zeros(()), q, qd) @ v

        return jax.grad(f)(params)

    params = jnp.array([FREE["young"], w])
    g_pre, g_ref = grad_of_force(params, True), grad_of_force(params, False)
    assert np.all(np.abs(np.asarray(g_ref)) > 0)
    np.testing.assert_allclose(g_pre, g_ref, rtol=1e-12)


def test_large_meshes_keep_the_element_by_element_forms():
    """A mesh of more than `POINT_MAP_MAX` coordinates gets no dense point map (it would
    grow as n²)."""
    b = tj.ModelBuilder(dim=2)
    b.add_beam("bar", element="planar_cable", start=(0.0, 0.0), direction=(1.0, 0.0),
               **{**FREE, "n_elements": 16})  # 17 nodes × 4 = 68 coordinates
    model = b.build(project=False)
    assert model.n_coordinates > POINT_MAP_MAX
    assert model.precompute().meshes[0].point_maps is None


# ---- 3. cantilever statics -----------------------------------------------------------------------

BEAM_L, BEAM_W, BEAM_H = 0.4, 0.02, 0.02
STEEL = dict(density=7800.0, young=2e11)
TIP_LOAD = 1.0  # N, transverse (−z in 3-D, −y in the plane): tip deflection 8 μm, δ/L = 2e-5
AREA, INERTIA = BEAM_W * BEAM_H, BEAM_W * BEAM_H**3 / 12
EULER_BERNOULLI = TIP_LOAD * BEAM_L**3 / (3 * STEEL["young"] * INERTIA)


def timoshenko_deflection(nu, kappa=5 / 6):
    shear = STEEL["young"] / (2 * (1 + nu))
    return EULER_BERNOULLI + TIP_LOAD * BEAM_L / (kappa * shear * AREA)


def _constant(t, q, qd, p):
    return p


@functools.cache
def cantilever(kind, n_elements, poisson=0.3, remedy=None):
    """A cantilever clamped at node 0 (position and gradients), along +x from the origin,
    with the tip load on its last node; no gravity."""
    d = _dim(kind)
    b = tj.ModelBuilder(dim=d, gravity=(0.0,) * d)
    beam = b.add_beam("beam", element=kind, n_elements=n_elements, length=BEAM_L, width=BEAM_W,
                      height=BEAM_H, poisson=poisson, poisson_remedy=remedy, **STEEL)  # fmt: skip
    b.add_node_clamp(beam, 0)
    load = np.zeros(d)
    load[-1] = -TIP_LOAD
    b.add_node_force(beam, -1, _constant, params=load)
    return b.build(project=False)  # the clamp holds at the reference: consistent


@functools.cache
def tip_deflection(kind, n_elements, poisson=0.3, remedy=None):
    model = cantilever(kind, n_elements, poisson, remedy)
    q, _ = tj.static_equilibrium(model)
    return -float(_nodal(model, q)[-1, 0, -1])


# (kind, ν, remedy, reference, bound on |ratio − 1|), 8 elements. The tip deflection is tiny
# (δ/L = 2e-5), so geometric nonlinearity enters at (δ/L)² ~ 4e-10.
STATIC_CASES = {
    # The cable is Euler–Bernoulli and its cubic Hermite field contains the exact cubic
    # deflection: exact up to the geometric nonlinearity (measured 1 − 4.1e-10).
    # (The planar cable gives the same ratio to 1e-15; left out to save its compilation.)
    "cable": ("cable", 0.3, None, "EB", 1e-8),
    # The fully parameterized elements carry shear (Timoshenko, shear PL/(κGA) = 0.2% of the
    # bending part here) and converge from below (measured 0.99575 at 8 elements, ν = 0.3
    # and 0.99583 at ν = 0; 0.9987 at 16). Bound 1%.
    "planar_beam": ("planar_beam", 0.3, None, "Timoshenko", 1e-2),
    "beam_nu0": ("beam", 0.0, None, "Timoshenko", 1e-2),
    "beam_centerline": ("beam", 0.3, "centerline", "Timoshenko", 1e-2),
}


# CI runs the cable (Euler–Bernoulli, exact) and the paper's configuration (3-D beam, ν = 0.3,
# centreline remedy, against Timoshenko); the planar beam and ν = 0 are the slow variants.
@pytest.mark.parametrize("case", [
    pytest.param(c, marks=pytest.mark.slow) if c in ("planar_beam", "beam_nu0") else c
    for c in STATIC_CASES])  # fmt: skip
def test_cantilever_tip_deflection(case):
    """Static tip deflection of the cantilever (L = 0.4, 0.02 × 0.02, E = 2e11, P = 1 N) by
    `static_equilibrium` against Euler–Bernoulli PL³/(3EI) and Timoshenko PL³/(3EI) +
    PL/(κGA), κ = 5/6 (rectangle), G = E/(2(1 + ν))."""
    kind, nu, remedy, ref, bound = STATIC_CASES[case]
    delta = tip_deflection(kind, 8, nu, remedy)
    reference = EULER_BERNOULLI if ref == "EB" else timoshenko_deflection(nu)
    assert abs(delta / reference - 1) < bound, (case, delta / reference)


def test_full_continuum_beam_shows_poisson_locking():
    """ν = 0.3 with poisson_remedy='full' (plain continuum mechanics): the linear
    cross-section field cannot contract trapezoidally in bending, the lateral strain stiffens
    it — the known Poisson locking of the fully parameterized element. Measured ratio to
    Euler–Bernoulli 0.742 at 8 elements (the default 'centerline' remedy: 0.998)."""
    ratio = tip_deflection("beam", 8, 0.3, "full") / EULER_BERNOULLI
    assert ratio < 0.8, ratio


# ---- 4. natural frequencies ----------------------------------------------------------------------

BETA_L = np.array([1.8751040687, 4.6940911330, 7.8547574382])  # cos βL cosh βL = −1
OMEGA_EB = BETA_L**2 * np.sqrt(STEEL["young"] * INERTIA / (STEEL["density"] * AREA * BEAM_L**4))


def bending_frequencies(model, n=3):
    """The first n distinct bending frequencies of a cantilever along x, from
    `natural_frequencies`: a mode is a bending mode when ≥ 90% of its (unit) modal kinetic
    energy is transverse motion of the centre line (the transverse components of r and r_x
    alone: the kinetic energy of r(x, 0, 0), since ∫y dA = 0 decouples r from r_y, r_z);
    torsion, axial and cross-section modes have ~0 there. In 3-D the square section's bending
    modes come in degenerate pairs (y, z) — an arbitrary basis of each pair's eigenspace, so
    each pair counts once, checked to be degenerate to 1e-7 and to span both directions."""
    omega, modes = tj.natural_frequencies(model)
    mesh = model.meshes[0]
    d = mesh.element.dim
    M = np.asarray(_mass_matrix(model))
    idx = mesh.index.array  # (nodes, slots·d)

    def fraction(components):
        keep = np.zeros(model.n_coordinates, bool)
        for c in components:
            keep[idx[:, c]] = keep[idx[:, d + c]] = True
        P = modes * keep[:, None]
        return np.einsum("im,ij,jm->m", P, M, P)

    transverse = list(range(1, d))
    bending = np.nonzero(fraction(transverse) > 0.9)[0]
    out, k = [], 0
    while len(out) < n:
        group = [bending[k]]
        while k + len(group) < len(bending) and \
                omega[bending[k + len(group)]] < omega[group[0]] * (1 + 1e-7):  # fmt: skip
            group.append(bending[k + len(group)])
        assert len(group) == d - 1, (omega[bending[: k + 3]], group)
        if d == 3:  # the pair spans y and z: each direction's fractions sum to ~1 over it
            for c in (1, 2):
                assert fraction([c])[group].sum() > 0.9
        out.append(omega[group[0]])
        k += len(group)
    return np.array(out)


def test_timoshenko_reference_reduces_to_euler_bernoulli():
    """Check of the helper: at slenderness L/h = 2000 the Timoshenko frequencies equal the
    Euler–Bernoulli ones to the size of the correction (r²-terms ~ (β_n h)²/12 ~ 1e-6)."""
    h = BEAM_L / 2000
    om = timoshenko_cantilever_frequencies(STEEL["young"], 0.3, STEEL["density"], BEAM_L, BEAM_W,
                                           h, 5 / 6)  # fmt: skip
    eb = BETA_L**2 * np.sqrt(STEEL["young"] * h**2 / 12 / (STEEL["density"] * BEAM_L**4))
    np.testing.assert_allclose(om, eb, rtol=1e-5)


def test_cable_frequencies_euler_bernoulli():
    """The 3-D cable (Euler–Bernoulli energy, no rotary inertia) at 8 elements: the first
    three bending frequencies (each a degenerate y/z pair) against (β_n L)²√(EI/(ρAL⁴)).
    Cubic Hermite FE: error O(h⁴), measured 2.1e-6, 8.0e-5, 6.1e-4; bound 1e-3."""
    om = bending_frequencies(cantilever("cable", 8))
    err = om / OMEGA_EB - 1
    assert np.all(np.abs(err) < 1e-3), err


# The planar element is the slow variant (the 3-D beam, the paper's element, runs in CI).
@pytest.mark.parametrize("kind", [pytest.param("planar_beam", marks=pytest.mark.slow), "beam"])
def test_fully_parameterized_frequencies_timoshenko(kind):
    """Fully parameterized elements (shear deformation and rotary inertia): the first three
    bending frequencies against the Timoshenko cantilever with κ = 1 — the elements' linear
    section field has a uniform shear strain, i.e. no shear correction factor, which the
    convergence confirms (8/16/32 elements, planar: errors 0.31/0.08/0.02%, 2.2/0.54/0.14%,
    5.2/1.3/0.33% for modes 1–3 against κ = 1, O(h²); against κ = 5/6 the third mode stalls
    at 0.7%). Euler–Bernoulli is no reference here: at L/h = 20 the Timoshenko correction of
    mode 3 is −2.8%. Mesh: 24 elements (8 is not enough: mode 3 is 5% stiff there, shear
    locking: the element's slow O(h²) convergence in bending); measured 0.035%, 0.24%, 0.57%
    (against κ = 5/6: 0.06%, 0.41%, 0.96%), bound 1%. The 3-D beam with its square section
    gives the planar beam's frequencies to 1e-9, each as a y/z pair."""
    om = bending_frequencies(cantilever(kind, 24))
    ref = timoshenko_cantilever_frequencies(STEEL["young"], 0.3, STEEL["density"], BEAM_L,
                                            BEAM_W, BEAM_H, kappa=1.0)  # fmt: skip
    err = om / ref - 1
    assert np.all(np.abs(err) < 1e-2), err


# ---- 5. flexible pendulum ------------------------------------------------------------------------

PEND_N, PEND_DT, PEND_T1 = 4, 1e-4, 0.05
# The damped, damping = 0.0 and Cholesky runs are compared with the first 200 steps of the
# undamped run (saved every 10 steps: its first 21 saved states).
SHORT_T1, SHORT_SAVED = 0.02, 21
# Tight outer-loop tolerance: the Cholesky comparison needs the two runs to agree beyond the
# default 1e-8 on q̈ (1e-12 does not converge: the round-off floor of the elastic forces).
PEND_SOLVER = tj.TLISMNI(integrator=tj.Newmark(), rtol=1e-10, atol=1e-10)
# Kelvin–Voigt c = 2e-5 s, not 1e-3: the damping force c K q̇ enters the fixed-point outer loop
# with gain ≈ γ h c ω_max² (ω_max = 1.24e4 rad/s, the section modes): 7.7 at c = 1e-3 (the
# outer loop diverges to NaN in step 0), 0.15 at 2e-5.
PEND_DAMPING = 2e-5


def _pendulum_run(t1=PEND_T1, **kw):
    model = tj.scenes.flexible_pendulum(n_elements=PEND_N, **kw)
    sol = tj.simulate(model, PEND_SOLVER, 0.0, t1, PEND_DT, saveat=tj.SaveAt(steps=10))
    return model, sol, jax.tree.map(np.asarray, tj.energies(model, sol))


@pytest.fixture(scope="module")
def pendulum():
    return _pendulum_run()


@pytest.fixture(scope="module")
def pendulum_zero_damping():
    return _pendulum_run(SHORT_T1, damping=0.0)


@pytest.fixture(scope="module")
def pendulum_damped(pendulum_zero_damping):
    # after the damping = 0.0 run: the same model structure, one compilation
    return _pendulum_run(SHORT_T1, damping=PEND_DAMPING)


def test_pendulum_energy_conserved(pendulum):
    """Total energy (kinetic + gravity + strain) of the 4-element 3-D beam pendulum (60
    coordinates, E = 2e7, ν = 0.3, released horizontal) over
    0.05 s (500 steps of 1e-4, trapezoidal Newmark) against the energy exchanged (max
    kinetic energy, 0.122 J). The trapezoidal rule's energy error is O((ωh)²) per mode: the
    first flexible mode (28 rad/s, (ωh)²/12 = 6.5e-7) holding 6% of the exchanged energy in
    strain gives ~4e-8; measured 3.0e-8 (3.6e-9 J); bound 1e-7."""
    _, sol, en = pendulum
    E = en["total"]
    exchanged = en["kinetic"].max()
    assert exchanged > 0.1  # the bar falls through ~40 mm
    assert np.max(np.abs(E - E[0])) < 1e-7 * exchanged, np.max(np.abs(E - E[0])) / exchanged


def test_pendulum_constraints_hold(pendulum):
    """The pivot (node 0 held at the origin) at position, velocity and acceleration level, at
    every saved step, to the inner tolerance 1e-12 (measured exactly 0: the constraint is
    linear and its dependent coordinates are the pivot node's position)."""
    model, sol, _ = pendulum
    for level, r in tj.constraint_residuals(model, sol).items():
        assert float(np.max(r)) <= 1e-12, level


@eqx.filter_jit
def _joint_midpoint_tip(model, q):
    """The area ratio at the joint (ξ = 0), the signed mid-point deflection (normal +y) and
    the tip position at each saved q (one program)."""
    return (tj.area_ratio(model, q, xi=0.0),
            tj.midpoint_deflection(model, q, normal=(0.0, 1.0, 0.0)),
            tj.beam_position(model, q, 1.0))  # fmt: skip


def test_pendulum_early_free_fall(pendulum):
    """The flexible example of `tlismni paper` (whose 6- and 8-element runs are slow tests
    of tests/test_cli.py) on the 4-element beam, over the first 20 ms (saved every 1 ms):
    - Mid-point deflection: just after release the beam away from the joint is in free fall,
      end B at g and the chord's mid-point at g/2, so the material mid-point leaves the chord
      at g/2: δ ≈ g t²/4 = 0.98 mm at 20 ms (a quarter of the first bending period is 56 ms).
      Measured 1.11 mm (ratio 1.13; 1.10 with 8 elements); the band ±50 % catches a wrong
      sign, a wrong unit or a wrong material point.
    - Area ratio at the joint (Nanson): exactly 1 at release. The joint section carries a
      reaction of the order of the bar's weight m g = 12 N over A = 4e-4 m², σ ≲ 3e4 Pa, strains
      ≲ σ/E = 1.5e-3, so with ν = 0.3 the area changes by ≲ 1e-3; measured 1 − 6.6e-6 at
      20 ms (the section modes swing it to 1 + 8e-6 in between). It must move (≥ 1e-6).
    - The tip stays at the bar's length from the joint: the chord shortens by ~(8/3)δ²/L ≈
      8e-6 m from bending (measured |r_tip| − L = −2.9e-6 m); it falls (−z) in the x–z plane."""
    model, sol, _ = pendulum
    ts = np.asarray(sol.ts)
    k = int(np.argmin(np.abs(ts - 0.02)))
    ar, delta, tip = (np.asarray(x)[: k + 1] for x in _joint_midpoint_tip(model, sol.q))
    ratio = delta[-1] / (G * ts[k] ** 2 / 4)
    assert 0.5 < ratio < 1.5, ratio
    assert abs(ar[0] - 1) < 1e-12
    assert 1 - 1e-3 < ar.min() < 1 - 1e-6 and ar.max() < 1 + 1e-3, (ar.min(), ar.max())
    assert abs(np.linalg.norm(tip[-1]) - 0.4) < 4e-5
    assert tip[-1, 2] < 0 and np.max(np.abs(tip[:, 1])) < 1e-12


def test_pendulum_damping_dissipates(pendulum, pendulum_damped):
    """Kelvin–Voigt damping (c = 2e-5 s, 200 steps): the total energy never increases between
    saved steps (beyond round-off, 1e-15 J; measured: it falls at every one), and the loss
    (measured 2.9e-6 J) is far above the undamped run's energy error over the same
    steps (measured 2.7e-10 J)."""
    _, _, en0 = pendulum
    _, _, en = pendulum_damped
    E = en["total"]
    assert np.all(np.diff(E) <= 1e-15), np.diff(E).max()
    E0 = en0["total"][:SHORT_SAVED]
    drift0 = np.max(np.abs(E0 - E0[0]))
    assert E[0] - E[-1] > 100 * drift0, (E[0] - E[-1], drift0)


def test_zero_damping_is_no_damping(pendulum, pendulum_zero_damping):
    """damping=0.0 (the dissipation function multiplied by zero) and damping=None (no damping
    terms at all) give the same trajectory (200 steps, two differently compiled programs):
    measured 3e-18 relative in q (2e-15 in q̇); bound 1e-14 relative."""
    _, sol0, _ = pendulum
    _, sol1, _ = pendulum_zero_damping
    q0 = np.asarray(sol0.q)[:SHORT_SAVED]
    np.testing.assert_allclose(sol1.q, q0, rtol=0, atol=1e-14 * np.max(np.abs(q0)))


# ---- 6. Cholesky coordinates ---------------------------------------------------------------------

# The 4-element pendulum in Cholesky coordinates against its untransformed run of the same solver,
# step and save interval, over the first 0.02 s (200 steps): the planar cable against the
# mesh-convergence run (default solver, saved every 50 steps), and, as the slow variant, the 3-D
# beam (the paper's element, whose Cholesky program costs ~3x the cable's to compile) against the
# `pendulum` run (PEND_SOLVER, saved every 10 steps).
CHOLESKY_KINDS = ["planar_cable", pytest.param("beam", marks=pytest.mark.slow)]


@pytest.fixture(scope="module", params=CHOLESKY_KINDS)
def cholesky_pair(request):
    """(kind, (model, sol, energies) untransformed, the same in Cholesky coordinates, saved
    states compared)."""
    kind = request.param
    if kind == "beam":
        return kind, request.getfixturevalue("pendulum"), \
            _pendulum_run(SHORT_T1, cholesky=True), SHORT_SAVED  # fmt: skip
    model, sol = request.getfixturevalue("planar_cable_convergence")[PEND_N]
    model_c, sol_c = _cable_run(kind, PEND_N, CONV_DT, SHORT_T1, CONV_EVERY, cholesky=True)
    energies = lambda m, s: jax.tree.map(np.asarray, tj.energies(m, s))  # noqa: E731
    return kind, (model, sol, energies(model, sol)), (model_c, sol_c, energies(model_c, sol_c)), \
        sol_c.q.shape[0]  # fmt: skip


def test_cholesky_run_matches_physical_run(cholesky_pair):
    """The same pendulum in Cholesky coordinates p = (Lᵀ⊗I)e (a linear change of variables:
    the same DAE), mapped back by `model.physical`: q agrees with the untransformed run to
    1e-8 of max|q| over 200 steps (the outer-loop tolerance on q̈ sets the floor; measured
    1.1e-10 for the planar cable at the default 1e-8, 4.3e-10 for the 3-D beam at 1e-10, whose
    q̇ differs by 1.3e-6, the difference carried by the section modes at ω ≈ 1.2e4 rad/s). The
    total energy agrees to 1e-8 J (measured 5.6e-13 J and 1.5e-12 J); the constraint residuals
    stay within the inner tolerance 1e-12 (measured 9.8e-13 and 9.0e-13 at position level, now
    met by Newton iterations: the pivot is a combination of all Cholesky coordinates)."""
    _, (_, sol, en), (model_c, sol_c, en_c), saved = cholesky_pair
    q_phys = np.asarray(jax.vmap(model_c.physical)(sol_c.q))
    q = np.asarray(sol.q)[:saved]
    assert np.max(np.abs(q_phys - q)) < 1e-8 * np.max(np.abs(q))
    np.testing.assert_allclose(en_c["total"], en["total"][:saved], rtol=0, atol=1e-8)
    for level, r in tj.constraint_residuals(model_c, sol_c).items():
        assert float(np.max(r)) <= 1e-12, level


def test_cholesky_mass_matrix_and_storage(cholesky_pair):
    """In Cholesky coordinates M = I exactly, L Lᵀ is the scalar mass matrix, and the eq.-5
    matrix [[M, C_qᵀ], [C_q, 0]] of the pendulum has fewer nonzeros: measured 104 (M 100,
    C_q 2) physical against 60 (M 20, C_q 20) for the planar cable's 20 coordinates, and 240
    (M 234, C_q 3) against 120 (M 60, C_q 30) for the 3-D beam's 60: the pivot's position now
    depends on the Cholesky coordinates of the nodes through L⁻ᵀ."""
    _, (model, _, _), (model_c, _, _), _ = cholesky_pair
    n = model_c.n_coordinates
    np.testing.assert_array_equal(np.asarray(_mass_matrix(model_c)), np.eye(n))
    mesh = model_c.meshes[0]
    L, m = (np.asarray(a) for a in eqx.filter_jit(
        lambda me: (banded.from_band(me.cholesky_factor()), me.mass_scalar()))(mesh))
    np.testing.assert_allclose(L @ L.T, m, rtol=0, atol=1e-14 * np.abs(m).max())
    plain, chol = tj.system_nonzeros(model), tj.system_nonzeros(model_c)
    assert chol["mass_matrix"] == n
    assert chol["eq5"] < plain["eq5"], (plain, chol)


# ---- 7. outputs against closed forms -------------------------------------------------------------


def test_reference_area_ratio_is_one(free_continuum_beam):
    """In the reference configuration F = I and da/dA = 1 at every section (exact)."""
    kind, model, _ = free_continuum_beam
    for xi in (0.0, 0.5, 1.0):
        assert abs(float(tj.area_ratio(model, model.q0, xi)) - 1) < 1e-14


def test_homogeneous_deformation(free_continuum_beam):
    """A homogeneous deformation x ↦ F0 x of the reference (r ↦ F0 r, gradients ↦ F0 g) is
    represented exactly by the element: F = F0 at any material point, and the section's area
    ratio is Nanson's da/dA = det(F0)|F0⁻ᵀN|, N the reference axis. Round-off (1e-13)."""
    kind, model, _ = free_continuum_beam
    el = tj.ELEMENTS[kind]
    rng = np.random.default_rng(3)
    d = el.dim
    F0 = np.eye(d) + 0.2 * rng.standard_normal((d, d))
    assert np.linalg.det(F0) > 0
    q = _q_of(model, _affine(_nodal(model, model.q0), F0))
    for xi, y, z in [(0.0, 0.0, 0.0), (0.45, 0.004, -0.006), (1.0, -0.01, 0.01)]:
        F = np.asarray(tj.deformation_gradient(model, q, xi, y, z))
        np.testing.assert_allclose(F, F0, rtol=0, atol=1e-13)
    N = FREE_DIRECTION[:d] / np.linalg.norm(FREE_DIRECTION[:d])
    expected = np.linalg.det(F0) * np.linalg.norm(np.linalg.solve(F0.T, N))
    np.testing.assert_allclose(float(tj.area_ratio(model, q, 0.7)), expected, rtol=1e-13)


def _arc(model, kind, radius):
    """Nodal coordinates of the free beam bent into a circular arc of `radius` in the plane of
    its axis a and a unit normal n (the section y axis of the fully parameterized elements):
    r(s) = r₀ + R sin φ a + R(1 − cos φ) n, φ = s/R; r_x the unit tangent, r_y the section
    axis rotated with it, r_z unchanged (an inextensible, unsheared bending)."""
    nodal = _nodal(model, model.q0)
    el = tj.ELEMENTS[kind]
    r0, a = nodal[0, 0], nodal[0, 1] / np.linalg.norm(nodal[0, 1])
    if el.fully_parameterized:
        n = nodal[0, 2]
    elif el.dim == 2:
        n = np.array([-a[1], a[0]])
    else:
        n = np.cross([0.0, 0.0, 1.0], a)
    n = n / np.linalg.norm(n)
    s = np.linalg.norm(nodal[:, 0] - r0, axis=1)
    phi = s / radius
    out = nodal.copy()
    out[:, 0] = r0 + radius * (np.sin(phi)[:, None] * a + (1 - np.cos(phi))[:, None] * n)
    out[:, 1] = np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * n
    if el.fully_parameterized:
        out[:, 2] = -np.sin(phi)[:, None] * a + np.cos(phi)[:, None] * n
    return out, a, n


def test_midpoint_deflection_of_straight_and_arc(free_beam):
    """Straight reference: mid-point deflection 0. Circular arc of radius R through angle
    θ = L/R = π/2: the sagitta R(1 − cos θ/2), less the cubic Hermite interpolation error at
    the mid-point — which lies mid-element (3 elements), where the interpolant of an arc of
    element angle α with exact nodal tangents is R cos(α/2) + (Rα/4) sin(α/2) from the centre,
    i.e. R[1 − cos(α/2) − (α/4) sin(α/2)] = Rα⁴/384 (1 + O(α²)) = 5.0e-5 m inside the arc
    (on the chord's normal, by symmetry). Checked exactly (1e-12) and against the leading
    estimate (5%). Sign: the arc turns towards n (to the left of the chord from end A to B),
    so its mid-point lies on the right of the chord: negative in the plane, and in 3-D along
    `normal` × chord with normal = a × n (the in-plane left normal of the chord)."""
    kind, model, _ = free_beam
    d = _dim(kind)
    normal = None if d == 2 else np.cross(*_arc(model, kind, 1.0)[1:])
    straight = float(tj.midpoint_deflection(model, model.q0, normal=normal))
    assert abs(straight) < 1e-15
    L = FREE["length"]
    theta = math.pi / 2
    R = L / theta
    alpha = theta / model.meshes[0].n_elements
    nodal, _, _ = _arc(model, kind, R)
    q = _q_of(model, nodal)
    defl = float(tj.midpoint_deflection(model, q, normal=normal))
    sagitta = R * (1 - math.cos(theta / 2))
    inward = R * (1 - math.cos(alpha / 2) - alpha / 4 * math.sin(alpha / 2))
    np.testing.assert_allclose(-defl, sagitta - inward, rtol=1e-12)
    assert abs((sagitta + defl) / (R * alpha**4 / 384) - 1) < 0.05
    # the material end points are the end nodes (h₁, h₃ interpolate), also off the axis
    np.testing.assert_allclose(tj.beam_position(model, q, 1.0), nodal[-1, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(tj.beam_position(model, q, 0.0), nodal[0, 0], rtol=0, atol=1e-15)


def test_beam_position_off_axis_at_the_tip(free_continuum_beam):
    """At ξ = 1 the fully parameterized shape gives r + y r_y + z r_z of the last node
    (exact)."""
    kind, model, _ = free_continuum_beam
    nodal, _, _ = _arc(model, kind, 0.3)
    q = _q_of(model, nodal)
    y, z = 0.007, -0.004
    expected = nodal[-1, 0] + y * nodal[-1, 2] + (z * nodal[-1, 3] if kind == "beam" else 0)
    np.testing.assert_allclose(tj.beam_position(model, q, 1.0, y, z), expected, rtol=0,
                               atol=1e-15)  # fmt: skip


# ---- 8. bad input --------------------------------------------------------------------------------

GOOD = dict(n_elements=2, length=0.4, width=0.02, height=0.02, density=7800.0, young=2e7,
            poisson=0.3)  # fmt: skip


@pytest.mark.parametrize(
    "bad, match",
    [
        (dict(young=0.0), "Young's modulus E must be positive"),
        (dict(young=-2e7), "Young's modulus E must be positive"),
        (dict(poisson=0.5), r"Poisson's ratio must be in \(-1, 0.5\)"),
        (dict(poisson=-1.0), r"Poisson's ratio must be in \(-1, 0.5\)"),
        (dict(density=0.0), "density must be positive"),
        (dict(density=-1.0), "density must be positive"),
        (dict(length=0.0), "length must be positive"),
        (dict(width=-0.02), "width must be positive"),
        (dict(height=0.0), "height must be positive"),
        (dict(n_elements=0), "n_elements must be an integer >= 1"),
        (dict(n_elements=2.5), "n_elements must be an integer >= 1"),
        (dict(element="shell"), "element must be one of"),
        (dict(element="planar_beam"), "is 2-D but the builder is 3-D"),
        (dict(element="cable", height=0.03), "needs a square section"),
    ],
)
def test_bad_beam_parameters(bad, match):
    b = tj.ModelBuilder(dim=3)
    with pytest.raises(ValueError, match=match):
        b.add_beam("beam", **{**GOOD, **bad})


def test_spatial_element_in_planar_builder():
    b = tj.ModelBuilder(dim=2)
    with pytest.raises(ValueError, match="is 3-D but the builder is 2-D"):
        b.add_beam("beam", **GOOD, element="beam")


def test_node_that_does_not_exist():
    b = tj.ModelBuilder(dim=3)
    beam = b.add_beam("beam", **GOOD)  # nodes 0..2
    n = beam.n_nodes
    with pytest.raises(ValueError, match=f"node {n} does not exist"):
        b.add_node_spherical(beam, n)
    with pytest.raises(ValueError, match=f"node {n} does not exist"):
        b.add_node_clamp(beam, n)
    with pytest.raises(ValueError, match=f"node {n} does not exist"):
        b.add_node_force(beam, n, _constant, params=(0.0, 0.0, -1.0))
    with pytest.raises(ValueError, match=f"node {-n - 1} does not exist"):
        b.add_node_clamp(beam, -n - 1)


@pytest.fixture(scope="module")
def cable_model():
    return cantilever("cable", 8)


def test_cable_has_no_deformation_gradient(cable_model):
    for fn in (tj.area_ratio, tj.deformation_gradient):
        with pytest.raises(ValueError, match="no cross-section gradients"):
            fn(cable_model, cable_model.q0, 0.5)


@pytest.mark.parametrize("xi", [-0.1, 1.5])
def test_xi_outside_the_beam(cable_model, xi):
    with pytest.raises(ValueError, match=r"xi is the position along the beam.*in \[0, 1\]"):
        tj.beam_position(cable_model, cable_model.q0, xi)


@pytest.fixture(scope="module")
def tiny_pendulum():
    return tj.scenes.flexible_pendulum(n_elements=1, element="planar_cable")


@pytest.mark.parametrize(
    "leaf, value, match",
    [
        ("young", -2e7, "E, density and the section sizes must be positive"),
        ("density", 0.0, "E, density and the section sizes must be positive"),
        ("poisson", 0.5, r"Poisson's ratio must be in \(-1, 0.5\)"),
    ],
)
def test_invalid_material_set_after_build(tiny_pendulum, leaf, value, match):
    """A material changed after the build (eqx.tree_at) is caught by simulate (concrete)."""
    model = eqx.tree_at(lambda m: getattr(m.meshes[0], leaf), tiny_pendulum,
                        jnp.asarray(value))  # fmt: skip
    with pytest.raises(ValueError, match=match):
        tj.simulate(model, tj.TLISMNI(), 0.0, 2e-4, 1e-4)


def test_invalid_material_traced_under_jit(tiny_pendulum):
    """Traced (under jax.jit) the same check is a runtime error carrying the same message."""

    @jax.jit
    def run(young):
        model = eqx.tree_at(lambda m: m.meshes[0].young, tiny_pendulum, young)
        return tj.simulate(model, tj.TLISMNI(), 0.0, 2e-4, 1e-4).q

    assert np.all(np.isfinite(run(jnp.asarray(2e7))))
    # equinox's error_if raises from a host callback; JAX surfaces it as JaxRuntimeError on a
    # program's first call and as ValueError on later (C++ fast-path) calls: match the message.
    with pytest.raises(Exception, match="E, density and the section sizes must be positive"):
        jax.block_until_ready(run(jnp.asarray(-2e7)))


# ---- 9. mesh convergence -------------------------------------------------------------------------

CONV_T1, CONV_DT, CONV_EVERY = 0.1, 1e-4, 50


def _cable_run(kind, n, dt, t1, every, dtype=None, cholesky=False):
    """(model, sol): the `n`-element pendulum of `kind`, default solver, saved every `every`
    steps."""
    model = tj.scenes.flexible_pendulum(n_elements=n, element=kind, dtype=dtype,
                                        cholesky=cholesky)  # fmt: skip
    return model, tj.simulate(model, tj.TLISMNI(), 0.0, t1, dt, saveat=tj.SaveAt(steps=every))


def _tip(kind, model, sol):
    """(ts, physical tip positions) of a `_cable_run`."""
    idx = model.meshes[0].index.array[-1, : _dim(kind)]
    return np.asarray(sol.ts), np.asarray(jax.vmap(model.physical)(sol.q))[:, idx]


def _tip_history(kind, n, dt, t1, every, dtype=None):
    return _tip(kind, *_cable_run(kind, n, dt, t1, every, dtype))


@pytest.fixture(scope="module")
def planar_cable_convergence():
    """(model, sol) of the planar cable pendulum at 2, 4, 8 elements, dt = 1e-4 (h ω_max
    = 0.97 at 8 elements, ω_max = 9.7e3 rad/s), saved every 5e-3 s."""
    return {n: _cable_run("planar_cable", n, CONV_DT, CONV_T1, CONV_EVERY) for n in (2, 4, 8)}


def test_mesh_convergence_planar_cable(planar_cable_convergence):
    """The tip position's distance to the 8-element solution (max over the saved times of
    0.1 s) falls with the mesh: measured 4.7e-4 m with 2 elements, 5.6e-5 m with 4 (ratio
    0.12, about h³); bound: at least the O(h²) factor 1/4."""
    tips = {n: _tip("planar_cable", *run)[1] for n, run in planar_cable_convergence.items()}
    e2 = np.max(np.linalg.norm(tips[2] - tips[8], axis=1))
    e4 = np.max(np.linalg.norm(tips[4] - tips[8], axis=1))
    assert e4 < 0.25 * e2, (e2, e4)


@pytest.mark.slow
def test_mesh_convergence_beam():
    """3-D beam pendulum, 6 → 8 → 16 elements over 0.1 s, dt = 1e-4·min(1, 8/N) (the outer
    loop needs h ω_max < 2; ω_max = 1.24e4 rad/s at 4–8 elements (section modes), then grows
    ~ linearly with N (bending and axial modes)): the final tip position's distance to the
    16-element one decreases, measured 1.71e-4 m (6) and 1.27e-4 m (8). Runs of 30, 26, 142 s
    on 2 cores; 32 elements (4000 steps of 396 coordinates) did not finish in 20 minutes."""
    ns = (6, 8, 16)
    tips = {n: _tip_history("beam", n, 1e-4 * min(1.0, 8 / n), CONV_T1, 10**9)[1][-1]
            for n in ns}  # fmt: skip
    errors = [np.linalg.norm(tips[n] - tips[ns[-1]]) for n in ns[:-1]]
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors


# ---- 10. float32 ---------------------------------------------------------------------------------


def test_float32_pendulum(planar_cable_convergence):
    """The 4-element planar cable pendulum built in float32 runs 50 steps (to t = 5e-3 s) with
    the default solver and its tip stays close to the float64 run's: measured 6e-9 m, within
    the float32 spacing at 0.4 m (3e-8 m); bound 30 such ulps, 1e-6 m. Only 50 steps: at step
    99 (from t = 9.9e-3 s) the default solver's outer loop stalls, its increments stuck above
    the float32 tolerance floor (10 ulps) because q̈ carries ~1e-4 relative round-off from the
    stiff elastic forces (rtol = atol = 1e-4 runs through)."""
    ts64, tip64 = _tip("planar_cable", *planar_cable_convergence[4])
    ts, tip = _tip_history("planar_cable", 4, CONV_DT, 5e-3, CONV_EVERY, dtype=jnp.float32)
    assert tip.dtype == np.float32
    np.testing.assert_allclose(ts[-1], ts64[1], rtol=1e-6)
    assert np.all(np.isfinite(tip))
    assert np.max(np.abs(tip[-1] - tip64[1])) < 1e-6, tip[-1] - tip64[1]


# ---- unconstrained models ------------------------------------------------------------------------


def test_unconstrained_mesh_builds():
    """A model without constraints (a free beam) builds with the default projection (it
    failed in the partition's Gaussian elimination on an empty C_q before 5e4c3d2)."""
    b = tj.ModelBuilder(dim=2)
    b.add_beam("beam", **GOOD, element="planar_cable")
    model = b.build()
    assert model.n_constraints == 0
