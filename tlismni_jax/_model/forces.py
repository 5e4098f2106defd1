"""Force elements, as pure JAX functions that return generalized forces Q (work-conjugate to q).

Generalized forces are formed by the principle of virtual work with autodiff, never by hand:

- a force F at a body point P:          Q = (∂r_P/∂q)ᵀ F        (a vjp of the point map)
- a torque T on a body:                 Q = (∂ω/∂q̇)ᵀ T          (a vjp of the angular velocity)
- a spring-damper on a scalar measure l(q) (a distance, a relative angle):
                                        Q = −(k (l − l₀) + c l̇) ∂l/∂q,  l̇ = (∂l/∂q) q̇

Gravity belongs to the bodies (see `Model`), since it needs only their masses.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._misc import Index, add_rows, take_rows
from .frames import AbstractFrame
from .joints import relative_angle


class AbstractForce(eqx.Module):
    """A group of force elements. `q_ext` is q with the ground coordinates appended."""

    names: eqx.AbstractVar[tuple[str, ...]]

    def generalized_force(self, t, q_ext, qd_ext) -> Float[Array, " n_ext"]:
        raise NotImplementedError

    def potential_energy(self, t, q_ext) -> Array:
        """Potential of the conservative part (zero for forces that have none)."""
        return jnp.zeros((), dtype=q_ext.dtype)


class _ScalarSpringDamper(AbstractForce):
    """Spring-dampers acting on a scalar measure `l(q)` of each element (vmapped)."""

    stiffness: eqx.AbstractVar[Array]
    damping: eqx.AbstractVar[Array]
    rest: eqx.AbstractVar[Array]

    def _measure(self, q_ext) -> Float[Array, " k"]:
        raise NotImplementedError

    def generalized_force(self, t, q_ext, qd_ext):
        l, l_dot = jax.jvp(self._measure, (q_ext,), (qd_ext,))
        f = self.stiffness * (l - self.rest) + self.damping * l_dot
        _, pullback = jax.vjp(self._measure, q_ext)
        return pullback(-f)[0]

    def potential_energy(self, t, q_ext):
        l = self._measure(q_ext)
        return 0.5 * jnp.sum(self.stiffness * (l - self.rest) ** 2)


class SpringDamper(_ScalarSpringDamper):
    """Linear point-to-point spring-dampers (3-D or planar): f = k (l − l₀) + c l̇ along the
    line of the two points, l = |r_i(s_i) − r_j(s_j)| (keep l > 0)."""

    index_i: Index = eqx.field(static=True)
    index_j: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    s_i: Float[Array, "k d"]
    s_j: Float[Array, "k d"]
    stiffness: Float[Array, " k"]
    damping: Float[Array, " k"]
    rest: Float[Array, " k"]

    def _measure(self, q_ext):
        def length(qi, qj, s_i, s_j):
            d = self.frame.point(qi, s_i) - self.frame.point(qj, s_j)
            return jnp.sqrt(d @ d)

        qi, qj = take_rows(q_ext, self.index_i.array), take_rows(q_ext, self.index_j.array)
        return jax.vmap(length)(qi, qj, self.s_i, self.s_j)


class RotationalSpringDamper(_ScalarSpringDamper):
    """Rotational spring-dampers: torque −(k (θ − θ₀) + c θ̇) about the joint axis, θ the
    rotation of body j relative to body i (3-D: about w of the joint frames, measured from the
    initial configuration, valid for one full turn either way, |θ| < 2π; planar: φ_j − φ_i,
    unbounded). See `joints.relative_angle`."""

    index_i: Index = eqx.field(static=True)
    index_j: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    F_i: Float[Array, "k 3 3"]
    F_j: Float[Array, "k 3 3"]
    stiffness: Float[Array, " k"]
    damping: Float[Array, " k"]
    rest: Float[Array, " k"]

    def _measure(self, q_ext):
        qi, qj = take_rows(q_ext, self.index_i.array), take_rows(q_ext, self.index_j.array)
        angle = lambda a, b, Fi, Fj: relative_angle(self.frame, a, b, Fi, Fj)  # noqa: E731
        return jax.vmap(angle)(qi, qj, self.F_i, self.F_j)


class AppliedForce(AbstractForce):
    """A user force F = fn(t, q, q̇, params) (global components) at a body-fixed point s."""

    index: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    fn: Callable = eqx.field(static=True)
    n: int = eqx.field(static=True)
    s: Float[Array, " d"]
    params: Array

    def generalized_force(self, t, q_ext, qd_ext):
        F = self.fn(t, q_ext[: self.n], qd_ext[: self.n], self.params)
        point = lambda x: self.frame.point(x[self.index.array], self.s)  # noqa: E731
        _, pullback = jax.vjp(point, q_ext)
        return pullback(jnp.asarray(F, dtype=q_ext.dtype))[0]


class AppliedTorque(AbstractForce):
    """A user torque T = fn(t, q, q̇, params) on a body (global components; a scalar in the
    plane)."""

    index: Index = eqx.field(static=True)
    frame: AbstractFrame = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)
    fn: Callable = eqx.field(static=True)
    n: int = eqx.field(static=True)
    params: Array

    def generalized_force(self, t, q_ext, qd_ext):
        T = self.fn(t, q_ext[: self.n], qd_ext[: self.n], self.params)
        idx = self.index.array
        omega = lambda v: self.frame.angular_velocity(q_ext[idx], v[idx])  # noqa: E731
        _, pullback = jax.vjp(omega, qd_ext)
        return pullback(jnp.asarray(T, dtype=q_ext.dtype))[0]


class NodeForce(AbstractForce):
    """A user force F = fn(t, q, q̇, params) (global components) on an ANCF node's position:
    Q = (∂r_node/∂q)ᵀ F, i.e. F added to the node's position coordinates."""

    index: Index = eqx.field(static=True)  # the node's position coordinates
    names: tuple[str, ...] = eqx.field(static=True)
    fn: Callable = eqx.field(static=True)
    n: int = eqx.field(static=True)
    params: Array

    def generalized_force(self, t, q_ext, qd_ext):
        F = self.fn(t, q_ext[: self.n], qd_ext[: self.n], self.params)
        return add_rows(jnp.zeros_like(q_ext), self.index.array, jnp.asarray(F, q_ext.dtype))
