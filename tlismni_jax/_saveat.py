"""What a run keeps, in the manner of diffrax's `SaveAt`."""

from __future__ import annotations

import equinox as eqx
import numpy as np


class SaveAt(eqx.Module):
    """What to save.

    **Arguments:**

    - `t0`: the (consistent) initial state.
    - `t1`: the final state.
    - `ts`: arbitrary times in [t0, t1], non-decreasing. With constant steps they must lie on
      the step grid t0 + j·dt0 (TLISMNI, Adams); adaptive runs land their steps on them.
    - `steps`: with constant steps, every step (`True`, the default when `ts` is not given),
      every k-th step (an integer k), or none (`False`: only t0 and t1 as asked).
    """

    t0: bool = eqx.field(default=True, static=True)
    t1: bool = eqx.field(default=True, static=True)
    ts: np.ndarray | None = eqx.field(default=None, static=False)
    steps: bool | int | None = eqx.field(default=None, static=True)

    def __check_init__(self):
        s = self.steps
        if not (s is None or isinstance(s, bool) or (isinstance(s, (int, np.integer))
                                                     and s >= 1)):  # fmt: skip
            raise ValueError(f"SaveAt(steps=...) must be True, False or an integer >= 1; got "
                             f"{s!r}.")  # fmt: skip
        if self.ts is not None and s not in (None, False):
            raise ValueError("SaveAt takes ts= or steps=, not both.")
        if self.ts is not None and np.ndim(self.ts) != 1:
            raise ValueError(f"SaveAt(ts=...) must be a 1-D array of times; got shape "
                             f"{np.shape(self.ts)}.")  # fmt: skip

    @property
    def interval(self) -> int:
        """The constant-step grid's save interval in steps (1 when saving every step)."""
        return 1 if self.steps in (None, True, False) else int(self.steps)

    @property
    def ends_only(self) -> bool:
        """No intermediate steps saved: t0 (if asked) and t1 only."""
        return self.steps is False
