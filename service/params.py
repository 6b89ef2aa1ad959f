"""The numeric parameters of the service (/v1 query, /v2 `parameters`, `mrm-predict` flags): one range each.

HTTP-free: /v1 turns each `Range` into its Query bounds, /v2 and the point-cloud check call `Range.check`.

Every float a client gives is finite and inside its `Range`, chosen so that the arithmetic it feeds stays finite
in float32: with fx, fy >= 1e-2 px, |cx|, |cy| <= 1e9 px and z <= max_depth <= 1e9 m, a point's
x = (u - cx) * z / fx is at most about 2e20 m (float32 holds 3.4e38), and depth = focal_px * baseline / d only
overflows for a disparity of about 1e-29 px, which the maps treat as invalid. Why the bounds are this wide: they
exclude nothing a real camera has (focal lengths of 1 to 1e5 px, principal points in the image), only what
breaks the numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Range:
    """A closed interval [low, high] of finite floats, with the parameter's unit for messages."""

    low: float
    high: float
    unit: str

    def contains(self, value: float) -> bool:
        return math.isfinite(value) and self.low <= value <= self.high

    def describe(self) -> str:
        """`a number in [0.01, 1e+09] px`, the phrase error messages use."""
        return f"a number in [{self.low:g}, {self.high:g}] {self.unit}"

    def check(self, name: str, value: float) -> float:
        """`value` when inside the range, else ValueError naming `name` and the range (one line)."""
        if not self.contains(value):
            raise ValueError(f"{name}={value!r} must be {self.describe()}")
        return value


#: Focal lengths (focal_px, fx, fy), pixels of the input image.
FOCAL_PX = Range(1e-2, 1e9, "px")
#: Principal points (cx, cy), pixels from the image's top-left pixel centre.
PRINCIPAL_POINT_PX = Range(-1e9, 1e9, "px")
#: The farthest point of a point cloud, metres.
MAX_DEPTH_M = Range(1e-3, 1e9, "m")
