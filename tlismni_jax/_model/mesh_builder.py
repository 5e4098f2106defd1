"""Flexible bodies in `ModelBuilder`: `add_beam` (straight meshes of ANCF elements), the joints
and loads on their nodes, and the layout of the extended coordinates q that holds them."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .._misc import Index, array_namespace, is_concrete
from . import forces as F
from . import joints as J
from .ancf import ELEMENTS, ANCFMesh
from .builder_checks import GROUND, MeshHandle, check_callable, check_nonnegative

#: Default strategy against Poisson locking of the fully parameterized elements.
DEFAULT_POISSON_REMEDY = "centerline"


class MeshBuilder:
    """The flexible-body methods of `ModelBuilder`, a mixin: meshes are collected in its
    `_meshes`, node joints and loads with its rigid elements; q holds the rigid bodies'
    coordinates, then each mesh's nodal coordinates."""

    def add_beam(self, name: str, *, n_elements: int, length, width, height, density, young,
                 poisson=0.3, element: str | None = None, start=None, direction=None,
                 section_axis=None, damping=None, quadrature=None, poisson_remedy=None,
                 cholesky: bool = False) -> MeshHandle:  # fmt: skip
        """Add a straight flexible beam of `n_elements` equal ANCF elements sharing nodes.

        **Arguments:**

        - `length`, `width`, `height`: beam length and section sizes along the local y and z
          axes (planar elements: `width` in the plane, `height` the thickness).
        - `density`, `young`, `poisson`: ρ, E and ν of the Saint Venant–Kirchhoff material.
        - `element`: `"beam"` (3-D fully parameterized, default in 3-D), `"cable"` (3-D
          gradient deficient; square sections only), `"planar_beam"` (default in 2-D) or
          `"planar_cable"`.
        - `start`, `direction`: position of node 0 and the axis direction (default: origin,
          +x). `section_axis`: the local y axis in 3-D (default: perpendicular to the axis,
          in the horizontal plane z × x when possible).
        - `damping`: Kelvin–Voigt time constant c in seconds (default None: no damping).
        - `quadrature`: Gauss points (along, across y[, across z]) for the elastic energy;
          default the element's (exact for Saint Venant–Kirchhoff on straight elements).
        - `poisson_remedy`: `"centerline"` (default) or `"full"` (plain continuum mechanics,
          which locks for ν ≠ 0); see `tlismni_jax._model.ancf`.
        - `cholesky`: store the mesh in Cholesky coordinates (identity mass matrix).

        **Returns:** a `MeshHandle` for `add_node_*`.
        """
        if any(m["name"] == name for m in self._meshes) or any(
            b["name"] == name for b in self._bodies
        ):
            raise ValueError(f"A body or mesh named {name!r} already exists.")
        element = element or ("beam" if self.dim == 3 else "planar_beam")
        if element not in ELEMENTS:
            raise ValueError(f"element must be one of {sorted(ELEMENTS)}; got {element!r}.")
        kind = ELEMENTS[element]
        if kind.dim != self.dim:
            same = [k for k, v in ELEMENTS.items() if v.dim == self.dim]
            raise ValueError(f"The {element!r} element is {kind.dim}-D but the builder is "
                             f"{self.dim}-D; use one of {same}.")  # fmt: skip
        if isinstance(n_elements, bool) or not isinstance(n_elements, (int, np.integer)) \
                or n_elements < 1:  # fmt: skip
            raise ValueError(f"n_elements must be an integer >= 1; got {n_elements!r}.")
        vals = {k: array_namespace(v).asarray(v, self.dtype) for k, v in dict(
            length=length, width=width, height=height, density=density, young=young,
            poisson=poisson).items()}  # fmt: skip
        for k, v in vals.items():
            if v.shape != ():
                raise ValueError(f"beam {name!r}: {k} must be a scalar; got shape {v.shape}.")
        if is_concrete(*vals.values()):
            c = {k: float(v) for k, v in vals.items()}
            for k in ("length", "width", "height", "density", "young"):
                if not (np.isfinite(c[k]) and c[k] > 0):
                    label = {"young": "Young's modulus E"}.get(k, k)
                    raise ValueError(f"beam {name!r}: {label} must be positive and finite; "
                                     f"got {c[k]}.")  # fmt: skip
            if not -1.0 < c["poisson"] < 0.5:
                raise ValueError(f"beam {name!r}: Poisson's ratio must be in (-1, 0.5); got "
                                 f"{c['poisson']}.")  # fmt: skip
            if element == "cable" and not np.isclose(c["width"], c["height"], rtol=1e-12):
                raise ValueError(f"beam {name!r}: the 3-D cable element has no section "
                                 "orientation, so it needs a square section (width == height);"
                                 " use element='beam' for other sections.")  # fmt: skip
        if damping is not None:
            check_nonnegative(damping=damping)
            damping = array_namespace(damping).asarray(damping, self.dtype)
        if quadrature is None:
            quadrature = kind.default_quadrature
        quadrature = tuple(int(n) for n in quadrature)
        if len(quadrature) != kind.n_local or min(quadrature) < 1:
            raise ValueError(f"quadrature for the {element!r} element is {kind.n_local} "
                             "point counts >= 1 (along the axis, then across); got "
                             f"{quadrature}.")  # fmt: skip
        poisson_remedy = DEFAULT_POISSON_REMEDY if poisson_remedy is None else poisson_remedy
        if poisson_remedy not in ("full", "centerline"):
            raise ValueError(f"poisson_remedy must be 'full' or 'centerline'; got "
                             f"{poisson_remedy!r}.")  # fmt: skip
        frame = self._beam_frame(direction, section_axis)  # columns: local x, y[, z]
        start = self._vec(start if start is not None else [0.0] * self.dim, "start")
        n_nodes = int(n_elements) + 1
        e0 = _straight_beam_nodes(start, frame, vals["length"], n_nodes, kind.slots)
        self._meshes.append(dict(
            name=name, kind=kind, e0=e0, n_elements=int(n_elements), damping=damping,
            quadrature=quadrature, poisson_remedy=poisson_remedy, cholesky=bool(cholesky),
            **{k: v for k, v in vals.items() if k != "length"},
        ))  # fmt: skip
        return MeshHandle(len(self._meshes) - 1, name, n_nodes)

    def _beam_frame(self, direction, section_axis):
        if self.dim == 2:
            x = self._axis(direction if direction is not None else [1.0, 0.0], "direction")
            return _planar_beam_frame(x)
        x = self._axis(direction if direction is not None else [1.0, 0.0, 0.0], "direction")
        y = None if section_axis is None else self._axis(section_axis, "section_axis")
        if y is not None and is_concrete(x, y):
            a, b = np.asarray(x), np.asarray(y)
            if np.linalg.norm(np.cross(a, b)) <= 1e-9 * np.linalg.norm(a) * np.linalg.norm(b):
                raise ValueError(f"section_axis {b.tolist()} is parallel to the beam's "
                                 f"direction {a.tolist()}; give one across the beam.")  # fmt: skip
        return _spatial_beam_frame(x, y)

    def _check_node(self, mesh, node) -> tuple[int, int]:
        if not isinstance(mesh, MeshHandle) or not 0 <= mesh.index < len(self._meshes) \
                or self._meshes[mesh.index]["name"] != mesh.name:  # fmt: skip
            raise ValueError("mesh must be a handle returned by this builder's add_beam.")
        n = mesh.n_nodes
        if isinstance(node, bool) or not isinstance(node, (int, np.integer)) \
                or not -n <= node < n:  # fmt: skip
            raise ValueError(f"node {node!r} does not exist: mesh {mesh.name!r} has nodes "
                             f"0..{n - 1} (negative indices count from the end).")  # fmt: skip
        return mesh.index, int(node) % n

    def _node_q0(self, mesh, node):
        m = self._meshes[mesh]
        return m["e0"][node]  # (slots, d)

    def add_node_spherical(self, mesh, node, body=GROUND, point=None, name=None, *,
                           local=False):  # fmt: skip
        """Hold an ANCF node's position at a point of `body` (default: the ground): a
        spherical joint in 3-D, a pin in the plane. `point` is global (default: the node's
        initial position); with `local=True`, in the body's frame."""
        k, node = self._check_node(mesh, node)
        b = self._check_body(body)
        if point is not None and local:
            s_j = self._vec(point, "point")
        else:
            s_j = self._local_point(b, self._node_q0(k, node)[0] if point is None else point)
        self._joints.append((J.NodeSpherical, self._name("node_spherical", name),
                             dict(i=("node", k, node), j=b, s_j=s_j)))  # fmt: skip

    def add_node_rigid(self, mesh, node, body=GROUND, name=None):
        """Connect an ANCF node rigidly to `body` (its position and gradients follow the
        body); with the default `body=ground` this clamps the node."""
        k, node = self._check_node(mesh, node)
        b = self._check_body(body)
        e = self._node_q0(k, node)
        A = self._pose(b)[1]
        kind = self._meshes[k]["kind"]
        self._joints.append((J.NodeRigid, self._name("node_rigid", name), dict(
            i=("node", k, node), j=b, node_size=kind.node_size,
            s_j=self._local_point(b, e[0]), G_j=e[1:] @ A,
        )))  # fmt: skip

    def add_node_clamp(self, mesh, node, name=None):
        """Clamp an ANCF node: position and gradients fixed at their initial values."""
        self.add_node_rigid(mesh, node, GROUND, name=name or self._name("clamp", None))

    def add_node_force(self, mesh, node, fn: Callable, params=(), name=None):
        """Applied force fn(t, q, q̇, params) (global components) on an ANCF node's
        position; q and q̇ are the physical coordinates."""
        k, node = self._check_node(mesh, node)
        check_callable(fn, "fn")
        self._add_force(F.NodeForce, "node_force", name, node=("node", k, node), fn=fn,
                        params=self._array(params, "params"))  # fmt: skip

    def _mesh_offsets(self):
        off = len(self._bodies) * self.frame.n_coordinates
        out = []
        for m in self._meshes:
            out.append(off)
            off += m["e0"].size
        return out, off

    def _n_total(self):
        return self._mesh_offsets()[1]

    def _coord_index(self, ref):
        """Indices in the extended q of a rigid body, the ground, or a mesh node
        (`("node", mesh, node)`; `slots` restricts to the node's first vectors)."""
        if isinstance(ref, tuple):
            _, k, node = ref
            m = self._meshes[k]
            size = m["kind"].node_size
            start = self._mesh_offsets()[0][k] + node * size
            return np.arange(start, start + size)
        nc = self.frame.n_coordinates
        start = self._n_total() if ref == GROUND else ref * nc
        return np.arange(start, start + nc)

    def _build_meshes(self):
        offsets, _ = self._mesh_offsets()
        out = []
        for m, off in zip(self._meshes, offsets, strict=True):
            kind, n_el = m["kind"], m["n_elements"]
            n_nodes = n_el + 1
            out.append(ANCFMesh(
                e0=m["e0"].astype(self.dtype), width=m["width"], height=m["height"],
                density=m["density"], young=m["young"], poisson=m["poisson"],
                damping=m["damping"], element=kind, name=m["name"],
                connectivity=Index(np.stack([np.arange(n_el), np.arange(1, n_el + 1)], 1)),
                index=Index(off + np.arange(n_nodes * kind.node_size).reshape(n_nodes, -1)),
                quadrature=m["quadrature"], poisson_remedy=m["poisson_remedy"],
                cholesky=m["cholesky"],
            ))  # fmt: skip
        return tuple(out)


# ---- the beams' arithmetic: in NumPy for concrete values (`array_namespace`, as in `builder`) --


def _planar_beam_frame(x):
    xp = array_namespace(x)
    x = x / xp.linalg.norm(x)
    return xp.stack([x, xp.stack([-x[1], x[0]])], axis=1)


def _spatial_beam_frame(x, y=None):
    """Columns x, y, z: the axis, the section axis y (made normal to x; default a
    horizontal one), z = x × y."""
    xp = array_namespace(x, y)
    x = x / xp.linalg.norm(x)
    if y is None:
        helper = xp.where(xp.abs(x[2]) < 0.9, xp.array([0.0, 0, 1]), xp.array([1.0, 0, 0]))
        y = xp.cross(helper, x)
    else:
        y = y - (y @ x) * x
    y = y / xp.linalg.norm(y)
    return xp.stack([x, y, xp.cross(x, y)], axis=1)


def _straight_beam_nodes(start, frame, length, n_nodes, slots):
    """Nodal coordinates (n_nodes, slots, d) of a straight, undeformed beam from `start`
    along frame[:, 0]: positions, then the gradients (the frame's columns)."""
    xp = array_namespace(start, frame, length)
    s = xp.linspace(0.0, 1.0, n_nodes, dtype=start.dtype)[:, None] * length
    positions = start[None, :] + s * frame[:, 0][None, :]
    grads = xp.broadcast_to(frame.T[: slots - 1], (n_nodes, slots - 1, start.shape[0]))
    return xp.concatenate([positions[:, None, :], grads], axis=1)
