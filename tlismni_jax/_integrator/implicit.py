"""Implicit differentiation of the converged loops.

`lax.while_loop` is not reverse-differentiable, and differentiating the iterations of a
solver would be wasteful anyway: a converged loop satisfies a nonlinear system F(z, p) = 0,
and by the implicit function theorem its solution's tangent is

    dz = −F_z⁻¹ F_p dp,

which needs only the converged point. Each loop of TLISMNI is therefore wrapped in an
`equinox.filter_custom_jvp` whose primal runs the loop and whose tangent rule solves that
linear system. The rule is linear in the input tangents and built from transposable pieces
(`jax.jvp` of pure functions, `jnp.linalg.solve` with a matrix that depends on primals only),
so JAX transposes it for reverse mode: `jax.grad` and `jax.jacfwd` both work, and both give
the derivative of the *discrete* solution (the one the loops converge to), not of the
iterations. This is the pattern of `lax.custom_root`; it is written out here because each
loop has its own structure to exploit (see `tlismni.py`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp


def materialise(primals, tangents):
    """Replace `None` (symbolic zero) tangents of inexact arrays by zeros; keep `None` for
    the rest (integers, booleans), as `eqx.filter_jvp` wants."""

    def one(t, x):
        if t is None and eqx.is_inexact_array(x):
            return jnp.zeros_like(x)
        return t

    return jax.tree.map(one, tangents, primals, is_leaf=lambda t: t is None)


def jvp(fn, primals, tangents):
    """`eqx.filter_jvp` with symbolic-zero input tangents allowed and output tangents of
    inexact arrays materialised (never `None`), so they can be added and multiplied."""
    out, t_out = eqx.filter_jvp(fn, primals, tangents)
    return out, materialise(out, t_out)


def all_none(tangents) -> bool:
    """True when every tangent is a symbolic zero (nothing is being differentiated)."""
    return all(t is None for t in jax.tree.leaves(tangents, is_leaf=lambda t: t is None))
