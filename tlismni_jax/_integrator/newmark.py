"""Newmark and HHT-α formulas (eqs. 6, 7 and 11).

    q̇_{n+1} = q̇_n + h ((1 − γ) q̈_n + γ q̈_{n+1})                       (eq. 6)
    q_{n+1}  = q_n + h q̇_n + h²/2 ((1 − 2β) q̈_n + 2β q̈_{n+1})          (eq. 7)

HHT-α replaces eq. 1 by eq. 11,

    (M q̈)_{n+1} + (1 + α)(C_qᵀλ − Q)_{n+1} − α (C_qᵀλ − Q)_n = 0,

with α ∈ [−1/3, 0], γ = (1 − 2α)/2, β = (1 − α)²/4; α = 0 is the trapezoidal rule.
"""

from __future__ import annotations

import equinox as eqx


class AbstractNewmarkFamily(eqx.Module):
    """An integration formula of the Newmark family, with HHT weighting α of the forces."""

    form = "state_space"  # how HHT's α weighting enters; see `HHT`

    # Concrete classes provide `gamma`, `beta` and `alpha` (static fields or properties).

    def __call__(self, h, q_n, qd_n, qdd_n, qdd):
        """Eqs. 6–7: (q, q̇) at t_n + h from the state at t_n and the accelerations q̈ there."""
        qd = qd_n + h * ((1 - self.gamma) * qdd_n + self.gamma * qdd)
        q = q_n + h * qd_n + 0.5 * h**2 * ((1 - 2 * self.beta) * qdd_n + 2 * self.beta * qdd)
        return q, qd

    def newton_coefficients(self, h):
        """(c_K, c_D) = ((1+α)βh², (1+α)γh): how much of the stiffness K and the damping D
        the step's Newton matrix M + c_K K + c_D D holds (`_integrator/newton.py`), the
        derivatives of (1+α) times the forces at t_{n+1} with respect to q̈ through eqs. 6–7."""
        s = 1 + self.alpha
        return s * self.beta * h**2, s * self.gamma * h

    def position_coefficient(self, h):
        """βh²: how far an acceleration increment moves the positions (eq. 7)."""
        return self.beta * h**2


class Newmark(AbstractNewmarkFamily):
    """Newmark's method. Defaults to the trapezoidal rule (γ = 1/2, β = 1/4): second order,
    unconditionally stable, no numerical damping, energy conserved for linear systems.

    **Arguments:**

    - `gamma`: γ ≥ 1/2 (γ > 1/2 damps numerically but drops to first order).
    - `beta`: 0 ≤ β ≤ 1/2; unconditional stability needs β ≥ (γ + 1/2)²/4.
    """

    gamma: float = eqx.field(default=0.5, static=True)
    beta: float = eqx.field(default=0.25, static=True)

    @property
    def alpha(self) -> float:  # type: ignore[override]
        return 0.0

    def __check_init__(self):
        if not (self.gamma >= 0.5):
            raise ValueError(f"Newmark needs gamma >= 1/2 for stability; got gamma={self.gamma}.")
        if not (0.0 <= self.beta <= 0.5):
            raise ValueError(f"Newmark needs 0 <= beta <= 1/2; got beta={self.beta}.")


class HHT(AbstractNewmarkFamily):
    """The Hilber–Hughes–Taylor α method: second order, numerical damping of the high
    frequencies that grows as α decreases from 0 to −1/3.

    **Arguments:**

    - `alpha`: α ∈ [−1/3, 0]; γ = (1 − 2α)/2 and β = (1 − α)²/4 follow.
    - `form`: `"state_space"` (default) or `"eq11"`.

    **Why two forms.** TLISMNI integrates only the independent coordinates; the dependent ones
    come from the constraints. The paper's eq. 11 weights the constraint forces with the
    history term α (C_qᵀλ)_n. When the constraint normals rotate (any pendulum), that old
    constraint force has a component along the motion of size |α| λ ω h. In full-coordinate
    HHT it is cancelled by the Newmark damping of the dependent (e.g. centripetal)
    accelerations, but TLISMNI applies no Newmark formula to those — so `"eq11"` gains
    energy at O(h) and is first order (measured on the seed's pendulum: total energy +0.17%
    of m g L/2 per period at α = −0.1, h = 1e-3, +0.085% at h = 5e-4). `"state_space"`
    applies the HHT weighting to the accelerations the independent coordinates obey (their
    ODE, eq. 5 projected),
    q̈_i,n+1 = (1+α) q̄̈_i(t_n+1) − α q̄̈_i(t_n), which is HHT-α proper: second order and
    dissipative.
    """

    alpha: float = eqx.field(default=-0.05, static=True)
    form: str = eqx.field(default="state_space", static=True)

    @property
    def gamma(self) -> float:  # type: ignore[override]
        return (1 - 2 * self.alpha) / 2

    @property
    def beta(self) -> float:  # type: ignore[override]
        return (1 - self.alpha) ** 2 / 4

    def __check_init__(self):
        if not (-1 / 3 - 1e-12 <= self.alpha <= 0.0):
            raise ValueError(f"HHT needs alpha in [-1/3, 0]; got alpha={self.alpha}.")
        if self.form not in ("state_space", "eq11"):
            raise ValueError(f"HHT form must be 'state_space' or 'eq11'; got {self.form!r}.")
