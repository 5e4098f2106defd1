"""The outer loop's strategies (`TLISMNI(outer=...)`): one per file, on `base.py`."""

from .anderson import Anderson as Anderson
from .auto import FixedPointOrNewton as FixedPointOrNewton
from .base import AbstractOuterLoop as AbstractOuterLoop
from .fixed_point import FixedPoint as FixedPoint
from .modified_newton import ModifiedNewton as ModifiedNewton
from .newton import Newton as Newton
