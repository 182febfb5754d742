"""An assistance pattern that knows the cake's arc: what the headroom search (``rehab.headroom``)
varies to find how much of the work a patient could be left at most (issue 14).

Not a law. It is handed what no law in the assist service has — the task's own arc, and (through
the search) the outcome of the very trial it is tried on — so that the share it reaches bounds,
from above within its family, what any law could leave that patient. The pattern rewrites the
fixed-gain PID's command, every command, in the arc's frame at the knife's angle θ about the
arc's centre:

* along the arc (tangent t̂ = (−sin θ, cos θ, 0)): the fixed law's tangential force times a
  scale s_t(time), piecewise linear between knots — the search decides when and how much of
  the help that moves the knife round is given;
* across the arc (r̂ = (cos θ, sin θ, 0)): none of the fixed law's, only a *wall*: a spring
  ``wall_stiffness_n_m`` on the knife's distance from the arc beyond ``wall_m``, toward the arc —
  the least help that keeps the knife within a chosen distance, however hard the arm pulls;
* vertically: the fixed law's force times s_z(time), knots likewise.

Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["ArcPattern", "arc_frame"]


def arc_frame(center_m, radius_m: float, position_m) -> tuple[np.ndarray, np.ndarray, float]:
    """(tangent t̂ (3,), outward normal r̂ (3,), signed distance from the arc in m: > 0 outside)
    at the knife's angle about ``center_m`` (x, y)."""
    dx, dy = float(position_m[0]) - center_m[0], float(position_m[1]) - center_m[1]
    theta = math.atan2(dy, dx)
    tangent = np.array([-math.sin(theta), math.cos(theta), 0.0])
    normal = np.array([math.cos(theta), math.sin(theta), 0.0])
    return tangent, normal, math.hypot(dx, dy) - radius_m


@dataclass(frozen=True)
class ArcPattern:
    """The fixed law's command reshaped in the arc's frame (module doc).

    ``tangential_knots_s`` / ``tangential_scale``: s_t at those times (held beyond the ends);
    likewise ``vertical_*``; ``wall_m`` the distance from the arc the wall lets the knife go
    before it pushes back, at ``wall_stiffness_n_m`` N/m."""

    center_m: tuple[float, float]
    radius_m: float
    tangential_knots_s: tuple[float, ...]
    tangential_scale: tuple[float, ...]
    vertical_knots_s: tuple[float, ...]
    vertical_scale: tuple[float, ...]
    wall_m: float
    wall_stiffness_n_m: float

    def __post_init__(self) -> None:
        for knots, scale in (("tangential_knots_s", "tangential_scale"), ("vertical_knots_s", "vertical_scale")):
            k, s = getattr(self, knots), getattr(self, scale)
            if len(k) == 0 or len(k) != len(s):
                raise ValueError(f"{knots} and {scale} must be non-empty and of one length; got {len(k)}, {len(s)}")
            if any(b <= a for a, b in zip(k, k[1:])):
                raise ValueError(f"{knots} must increase; got {k}")
            if not all(math.isfinite(v) and v >= 0.0 for v in s):
                raise ValueError(f"{scale} must be finite and >= 0; got {s}")
        if not (self.radius_m > 0 and self.wall_m >= 0 and self.wall_stiffness_n_m >= 0):
            raise ValueError(f"radius > 0, wall >= 0 and its stiffness >= 0 needed; got "
                             f"{self.radius_m}, {self.wall_m}, {self.wall_stiffness_n_m}")  # fmt: skip

    def wall_force_n(self, distance_m: float) -> float:
        """Force along the outward normal for a knife ``distance_m`` off the arc (> 0 outside):
        zero within the wall, a spring toward the arc beyond it."""
        excess = abs(distance_m) - self.wall_m
        if excess <= 0.0:
            return 0.0
        return -math.copysign(self.wall_stiffness_n_m * excess, distance_m)

    def __call__(self, time_s: float, fixed_force_n, position_m) -> tuple[float, float, float]:
        """The command in place of the fixed law's ``fixed_force_n`` (3,) at ``time_s``, N."""
        f = np.asarray(fixed_force_n, dtype=float)
        tangent, normal, distance = arc_frame(self.center_m, self.radius_m, position_m)
        s_t = float(np.interp(time_s, self.tangential_knots_s, self.tangential_scale))
        s_z = float(np.interp(time_s, self.vertical_knots_s, self.vertical_scale))
        out = tangent * (s_t * float(f @ tangent)) + normal * self.wall_force_n(distance)
        return (float(out[0]), float(out[1]), float(s_z * f[2]))
