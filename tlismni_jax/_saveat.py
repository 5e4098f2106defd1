"""Which steps `simulate` keeps."""

from __future__ import annotations

import equinox as eqx


class SaveAt(eqx.Module):
    """What to save, in the spirit of diffrax's `SaveAt`.

    **Arguments:**

    - `t0`: save the (consistent) initial state.
    - `every`: save every `every`-th step (1: every step). The final time t1 is always saved.
    - `t1_only`: save only the final state (and t0 if `t0=True`); overrides `every`.
    """

    t0: bool = eqx.field(default=True, static=True)
    every: int = eqx.field(default=1, static=True)
    t1_only: bool = eqx.field(default=False, static=True)

    def __check_init__(self):
        if not (isinstance(self.every, int) and self.every >= 1):
            raise ValueError(f"SaveAt(every=...) must be an integer >= 1; got {self.every!r}.")
