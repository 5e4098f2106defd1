"""The builder's argument checks: the handles it hands out, numbers made arrays of the model's
dtype, bodies' poses and the two forms of joint points, and user functions traced on stand-ins."""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._misc import array_namespace, is_concrete
from . import forces as F

#: The ground's body index (`ModelBuilder.ground`): the fixed global frame.
GROUND = -1


class BodyHandle(int):
    """What `add_body` and `add_box` return: the body's index (an int, usable wherever one
    is), which also remembers the body's name and the builder that made it, so that a
    handle passed to another builder is refused instead of naming that builder's body of the
    same index."""

    def __new__(cls, index: int, name: str, owner: object):
        handle = super().__new__(cls, index)
        handle.name, handle._owner = name, owner
        return handle

    def __reduce__(self):
        return BodyHandle, (int(self), self.name, self._owner)

    def __repr__(self):
        return f"BodyHandle({int(self)}, {self.name!r})"

    __str__ = int.__repr__  # str() and f-strings give the index, as for a plain int


class MeshHandle(NamedTuple):
    """What `add_beam` returns: refers to a flexible mesh in node joints and loads."""

    index: int
    name: str
    n_nodes: int


class BuilderChecks:
    """The argument checks of `ModelBuilder`, a mixin: they read its `dim`, `dtype`, bodies,
    meshes, joints and forces, and the owner of its body handles."""

    def _array(self, x, what, finite=True):
        """`x` as an array of the model's dtype: numbers only (a string such as "0.4" is
        refused, not parsed), and (`finite`) finite when concrete."""
        numeric = lambda d: jnp.issubdtype(d, jnp.integer) or jnp.issubdtype(d, jnp.floating)  # noqa: E731
        parts = list(x) if isinstance(x, (list, tuple)) else [x]
        if isinstance(x, (jax.Array, jax.core.Tracer)):
            ok = numeric(x.dtype)
        elif any(isinstance(p, (jax.Array, jax.core.Tracer)) for p in parts):
            # a sequence holding traced values (a scene built under jax.vmap): each entry a
            # number or a numeric array
            ok = all(numeric(p.dtype) if isinstance(p, (jax.Array, jax.core.Tracer)) else
                     isinstance(p, (int, float, np.number)) and not isinstance(p, bool)
                     for p in parts)  # fmt: skip
        else:
            try:
                a = np.asarray(x)
            except (TypeError, ValueError) as e:  # ragged nested lists
                raise ValueError(f"{what} must be a number or an array of numbers; got {x!r} "
                                 f"({e}).") from None  # fmt: skip
            ok = a.dtype.kind in "iuf"
        if not ok:
            raise ValueError(f"{what} must be a number or an array of numbers (not a string, "
                             f"a bool or None); got {x!r}.")  # fmt: skip
        x = array_namespace(x).asarray(x, dtype=self.dtype)
        if finite and is_concrete(x) and not np.all(np.isfinite(np.asarray(x))):
            raise ValueError(f"{what} must be finite; got {np.asarray(x)}.")
        return x

    def _vec(self, x, what, n=None):
        x = self._array(x, what)
        n = self.dim if n is None else n
        if x.shape != (n,):
            raise ValueError(f"{what} must have shape ({n},) (a {n}-vector in a {self.dim}-D "
                             f"builder); got {x.shape}.")  # fmt: skip
        return x

    def _axis(self, x, what="axis"):
        """A direction: a nonzero vector (its length is irrelevant)."""
        x = self._vec(x, what)
        if is_concrete(x) and not float(np.linalg.norm(np.asarray(x))) > 0:
            raise ValueError(f"{what} must be a nonzero vector (it gives a direction, e.g. "
                             f"{what}=(0, 0, 1)[:dim]); got {np.asarray(x).tolist()}.")  # fmt: skip
        return x

    def _check_body(self, body, what="body") -> int:
        if isinstance(body, MeshHandle):
            raise ValueError(f"{what} is the mesh handle of {body.name!r}, not a rigid body: "
                             "join a mesh node with add_node_spherical, add_node_rigid or "
                             "add_node_clamp.")  # fmt: skip
        if not isinstance(body, (int, np.integer)) or isinstance(body, bool):
            raise ValueError(f"{what} must be a body handle returned by add_body (an int), or "
                             f"builder.ground; got {body!r}.")  # fmt: skip
        if isinstance(body, BodyHandle) and body._owner is not self._token:
            raise ValueError(f"{what}: body {body.name!r} belongs to another ModelBuilder; use "
                             "the handle this builder's add_body/add_box returned (body handles "
                             "are per builder).")  # fmt: skip
        if body != GROUND and not (0 <= body < len(self._bodies)):
            raise ValueError(
                f"{what}={body} refers to a body that is not in the model (it has "
                f"{len(self._bodies)} bodies; use builder.ground for the ground)."
            )
        return int(body)

    def _pose(self, body):
        body = self._check_body(body)
        if body == GROUND:  # NumPy constants: nothing to compile
            return np.zeros(self.dim, self.dtype), np.eye(self.dim, dtype=self.dtype)
        b = self._bodies[body]
        return b["position"], b["rotation"]

    def _local_point(self, body, point):
        R, A = self._pose(body)
        return _point_to_body(A, R, self._vec(point, "point"))

    def _local_frame(self, body, Fglobal):
        return _to_body(self._pose(body)[1], Fglobal)

    def _global_point(self, body, s, what):
        """The global position, at the initial configuration, of `body`'s point `s`."""
        R, A = self._pose(body)
        return _point_to_global(A, R, self._vec(s, what))

    def _angle(self, body):
        body = self._check_body(body)
        return np.zeros((), self.dtype) if body == GROUND else self._bodies[body]["q"][2]

    def _require_3d(self, kind):
        if self.dim != 3:
            raise ValueError(f"A {kind} joint is not defined for dim={self.dim} (3-D only).")

    def _point_pair(self, i, j, point_i, point_j, local):
        """A point of body i and a point of body j, both global or (`local`) each in its
        body's frame: (s_i, s_j) in body axes and (p_i, p_j) global, as built."""
        if local:
            s_i, s_j = self._vec(point_i, "point_i"), self._vec(point_j, "point_j")
            pi, pj = self._global_point(i, s_i, "point_i"), self._global_point(j, s_j, "point_j")
        else:
            pi, pj = self._vec(point_i, "point_i"), self._vec(point_j, "point_j")
            s_i, s_j = self._local_point(i, pi), self._local_point(j, pj)
        return s_i, s_j, pi, pj

    def _form(self, kind, what, shared, at_i, at_j, required=True):
        """Which form the caller gave `what` (a point or an axis) in: "global" (`what=`) or
        "local" (`what_i=` and `what_j=`, in the frames of body i and body j); None for
        neither when not `required`. Both forms, or half the local one, is an error."""
        local = at_i is not None or at_j is not None
        if shared is not None and local:
            raise ValueError(f"{_a(kind)}: give its {what} in one form, either {what}= "
                             f"(global) or {what}_i= and {what}_j= (in the frames of body_i "
                             "and body_j), not both.")  # fmt: skip
        if local and (at_i is None or at_j is None):
            missing = f"{what}_j" if at_j is None else f"{what}_i"
            raise ValueError(f"{_a(kind)}: {what}_i= and {what}_j= go together (the {what} in "
                             f"body i's frame and in body j's); {missing} is missing.")  # fmt: skip
        if shared is None and not local:
            if not required:
                return None
            raise ValueError(f"{_a(kind)} needs {_a(what).lower()}: {what}= (global, at the "
                             f"initial configuration) or {what}_i= and {what}_j= (in the "
                             "frames of body_i and body_j).")  # fmt: skip
        return "local" if local else "global"

    def _joint_points(self, kind, body_i, body_j, point, point_i, point_j):
        """s_i, s_j: the joint point in the frames of body i and body j, from the global
        `point` or the body-local `point_i`, `point_j`."""
        self._check_body(body_i, "body_i")
        self._check_body(body_j, "body_j")
        if self._form(kind, "point", point, point_i, point_j) == "local":
            return self._vec(point_i, "point_i"), self._vec(point_j, "point_j")
        return self._local_point(body_i, point), self._local_point(body_j, point)

    def _name(self, kind, name, joint=True):
        """The element's name (default: its kind and a serial number); a name already taken
        by another joint (or force) is refused: constraint and force names label results."""
        if name is not None and not isinstance(name, str):
            raise ValueError(f"name must be a string; got {name!r}.")
        if name:
            items = self._joints if joint else self._forces
            if any(other == name for _, other, _ in items):
                raise ValueError(f"A {'joint' if joint else 'force'} named {name!r} already "
                                 "exists; give each one its own name.")  # fmt: skip
        return name or f"{kind}{len(self._joints) + len(self._forces)}"

    def _mass_properties(self, name, mass, inertia):
        """A new body's name checked, and its `mass` and `inertia` as arrays of the right
        shapes (and physical values, when concrete: `check_mass_properties`)."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"A body's name must be a non-empty string; got {name!r}.")
        if any(b["name"] == name for b in self._bodies) or any(
            m["name"] == name for m in self._meshes
        ):
            raise ValueError(f"A body or mesh named {name!r} already exists; give each body "
                             "its own name.")  # fmt: skip
        d = self.dim
        mass = self._array(mass, f"body {name!r}: mass", finite=False)
        if mass.shape != ():
            raise ValueError(f"body {name!r}: mass must be a scalar; got shape {mass.shape}.")
        inertia = self._array(inertia, f"body {name!r}: inertia", finite=False)
        if d == 3 and inertia.shape != (3, 3):
            raise ValueError(f"inertia of a 3-D body must be 3×3; got shape {inertia.shape}.")
        if d == 2 and inertia.shape != ():
            raise ValueError(f"inertia of a planar body is a scalar; got shape {inertia.shape}.")
        if is_concrete(mass, inertia):
            check_mass_properties(name, np.asarray(mass), np.asarray(inertia))
        return mass, inertia

    def _box_arguments(self, name, size, density, thickness):
        """`add_box`'s `size`, `density` and `thickness` (1 when None) as checked arrays."""
        if thickness is not None and self.dim == 3:
            raise ValueError(f"box {name!r}: thickness is for planar boxes (dim=2); a 3-D "
                             "box takes its third edge in size=(a, b, c).")  # fmt: skip
        thickness = self._array(1.0 if thickness is None else thickness,
                                f"box {name!r}: thickness", finite=False)  # fmt: skip
        if thickness.shape != ():
            raise ValueError(f"box {name!r}: thickness must be a scalar; got shape "
                             f"{thickness.shape}.")  # fmt: skip
        if is_concrete(thickness) and not (np.isfinite(thickness) and thickness > 0):
            raise ValueError(f"box {name!r}: thickness must be positive and finite; got "
                             f"{thickness}.")  # fmt: skip
        size = self._array(size, f"box {name!r}: size", finite=False)
        if size.shape != (self.dim,):
            raise ValueError(f"size must have shape ({self.dim},); got {size.shape}.")
        density = self._array(density, f"box {name!r}: density", finite=False)
        if is_concrete(size, density):
            if np.any(np.asarray(size) <= 0) or not np.all(np.isfinite(np.asarray(size))):
                raise ValueError(f"box {name!r}: size must be positive and finite; got {size}.")
            if not (np.all(np.isfinite(density)) and np.all(np.asarray(density) > 0)):
                raise ValueError(f"box {name!r}: density must be positive; got {density}.")
        if density.shape != ():
            raise ValueError(f"box {name!r}: density must be a scalar; got shape "
                             f"{density.shape}.")  # fmt: skip
        return size, density, thickness

    def _spec(self, like):
        """A stand-in for an argument of a user function, for `jax.eval_shape`: of shape
        `like` (a tuple), or of `like`'s shape (an array)."""
        shape = like if isinstance(like, tuple) else tuple(jnp.shape(like))
        return jax.ShapeDtypeStruct(shape, self.dtype)

    def _check_force_functions(self):
        """The applied loads' `fn(t, q, q̇, params)`, traced once on stand-ins (q has every
        coordinate, known only now): a wrong signature or output shape is a ValueError here,
        not an error from inside JAX at the first step."""
        n = self._n_total()
        torque = "a 3-vector" if self.dim == 3 else "a scalar"
        for cls, name, p in self._forces:
            if cls is F.AppliedTorque:
                what, shape = f"{torque} (the torque, global components)", \
                    ((3,) if self.dim == 3 else ())  # fmt: skip
            elif cls in (F.AppliedForce, F.NodeForce):
                what, shape = f"a {self.dim}-vector (the force, global components)", (self.dim,)
            else:
                continue
            args = (self._spec(()), self._spec((n,)), self._spec((n,)), self._spec(p["params"]))
            check_fn(p["fn"], f"force {name!r}", f"fn(t, q, qd, params) -> {what}, with q and "
                      f"qd of shape ({n},)", args, shape)  # fmt: skip


# ---- the points' arithmetic -------------------------------------------------------------------
# On NumPy arrays for concrete values (`_array`), on traced ones under a transformation.


def _to_body(A, x):
    """Aᵀx: global vectors or frames into body axes."""
    return A.T @ x


def _point_to_body(A, R, x):
    """Aᵀ(x − R): a global point in the axes of a body at R with rotation A."""
    return A.T @ (x - R)


def _point_to_global(A, R, s):
    """R + As: a body point's global position."""
    return R + A @ s


def _a(words):
    """'A spherical joint', 'An angle drive', 'An axis': the phrase with its article."""
    return ("An " if words[0] in "aeiou" else "A ") + words


class RecompileWarning(UserWarning):
    """A model's force or drive function is a new function object with the code of one given
    to an earlier model (a lambda or closure defined anew, e.g. in a re-run notebook cell).

    Functions are static structure, compared by identity: a model holding a fresh one is a
    new structure, and its first `simulate` compiles again. Define the function once (at
    module level) and pass what changes through `params=`, which is traced."""


#: code object → the last function given with that code (one per code object, held so that a
#: rebuild after the first model is gone is still seen; `_note_function`).
_SEEN_CODE: dict = {}
_WARNED_CODE: set = set()


def _note_function(fn, what):
    """Warn once per code object when `fn` is a fresh function with known code."""
    code = getattr(fn, "__code__", None)
    if code is None:
        return
    previous = _SEEN_CODE.get(code)
    _SEEN_CODE[code] = fn
    if previous is not None and previous is not fn and code not in _WARNED_CODE:
        _WARNED_CODE.add(code)
        warnings.warn(
            f"{what} is a new function object with the code of one given to an earlier model "
            f"({code.co_name}, {code.co_filename}:{code.co_firstlineno}): functions are "
            "compared by identity, so this model's first simulate compiles again. Define "
            "the function once and pass the values that change through params= (traced).",
            RecompileWarning, stacklevel=4)  # fmt: skip


def check_callable(fn, what):
    if not callable(fn):
        raise ValueError(f"{what} must be a callable pure JAX function; got {type(fn).__name__}.")
    _note_function(fn, what)


def check_fn(fn, where, signature, args, shape):
    """Trace a user function once on stand-ins for its arguments (`jax.eval_shape`: no
    compilation) and check that it returns one real array of `shape`."""
    check_callable(fn, f"{where}: fn")
    try:
        out = jax.eval_shape(fn, *args)
    except Exception as e:  # any failure of the user's code, on arguments of the right kind
        raise ValueError(f"{where}: fn must be {signature}; calling it so failed with "
                         f"{type(e).__name__}: {e}") from e  # fmt: skip
    real = lambda d: jnp.issubdtype(d, jnp.floating) or jnp.issubdtype(d, jnp.integer)  # noqa: E731
    ok = isinstance(out, jax.ShapeDtypeStruct) and out.shape == shape and real(out.dtype)
    if not ok:
        got = (f"shape {out.shape} and dtype {out.dtype}" if isinstance(out, jax.ShapeDtypeStruct)
               else f"a {type(out).__name__}")  # fmt: skip
        raise ValueError(f"{where}: fn must be {signature}; it returned {got}, not shape "
                         f"{shape}.")  # fmt: skip


def check_nonnegative(**values):
    for k, v in values.items():
        if is_concrete(v):
            a = np.asarray(v, dtype=float)
            if not np.all(np.isfinite(a)) or np.any(a < 0):
                raise ValueError(f"{k} must be finite and >= 0; got {v}.")


def check_mass_properties(name, mass, inertia):
    if not (np.isfinite(mass) and mass > 0):
        raise ValueError(f"body {name!r}: mass must be positive and finite; got {mass}.")
    if not np.all(np.isfinite(inertia)):
        raise ValueError(f"body {name!r}: inertia must be finite; got {inertia}.")
    if inertia.ndim == 0:
        if not inertia > 0:
            raise ValueError(f"body {name!r}: polar moment of inertia must be > 0; got {inertia}.")
        return
    if not np.allclose(inertia, inertia.T, rtol=1e-10, atol=1e-14 * np.abs(inertia).max()):
        raise ValueError(f"body {name!r}: inertia tensor must be symmetric; got\n{inertia}.")
    ev = np.linalg.eigvalsh(inertia)
    if not np.all(ev > 0):
        raise ValueError(
            f"body {name!r}: inertia tensor must be positive definite; principal moments {ev}."
        )
    if ev[0] + ev[1] < ev[2] * (1 - 1e-12):
        raise ValueError(
            f"body {name!r}: principal moments {ev} violate the triangle inequality "
            "I1 + I2 >= I3; no physical body has this inertia."
        )
