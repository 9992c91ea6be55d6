"""The synthetic world's road: a constant-curvature centre line with lanes, parking and kerbs,
and the 1-D motion helpers agents and the ego move along it with."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


# --------------------------------------------------------------------------------------- road

@dataclass(frozen=True)
class Road:
    """A constant-curvature road: centre line from the origin heading +x."""

    curvature: float = 0.0  # 1/m, > 0 turns left
    lane_width: float = 3.5
    lanes_per_direction: int = 2
    parking: tuple[bool, bool] = (True, True)  # a parking strip on the (right, left) side
    parking_width: float = 2.3
    sidewalk_width: float = 3.0
    dashed_period: float = 9.0  # lane-divider dash + gap, metres
    dash_length: float = 3.0

    def edge(self, side: int) -> float:
        """|d| of the kerb on ``side`` (-1 right, +1 left)."""
        park = self.parking[0 if side < 0 else 1]
        return self.lanes_per_direction * self.lane_width + (self.parking_width if park else 0.0)

    def lane_centre(self, lane: int, direction: int) -> float:
        """d of lane ``lane`` (0 = next to the centre line) of ``direction`` (+1 own, -1 oncoming)."""
        return -direction * (lane + 0.5) * self.lane_width

    def to_world(self, s, d):
        """Road (s, d) -> world (x, y, heading of the centre line at s)."""
        s = np.asarray(s, dtype=np.float64)
        d = np.asarray(d, dtype=np.float64)
        k = self.curvature
        if abs(k) < 1e-9:
            return s.copy(), d.copy(), np.zeros_like(s)
        r = 1.0 / k
        heading = s * k
        x = (r - d) * np.sin(heading)
        y = r - (r - d) * np.cos(heading)
        return x, y, heading

    def to_road(self, x, y):
        """World (x, y) -> road (s, d), exact inverse of :meth:`to_world` (|s| < pi / |k|)."""
        k = self.curvature
        if abs(k) < 1e-9:
            return x, y
        r = 1.0 / k
        qx, qy = x, y - r
        sgn = 1.0 if r > 0 else -1.0
        s = r * np.arctan2(qx * sgn, -qy * sgn)
        d = r - sgn * np.sqrt(qx * qx + qy * qy)
        return s, d


def integrate_speed(v0: float, accel: float, times: np.ndarray, vmax: float = 14.0,
                     sub: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Distance and speed at ``times`` for v' = accel, v clipped to [0, vmax]."""
    fine = np.linspace(0.0, times[-1], (len(times) - 1) * sub + 1)
    v = np.clip(v0 + accel * fine, 0.0, vmax)
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(fine))])
    return dist[::sub], v[::sub]


def smoothstep(x: np.ndarray) -> np.ndarray:
    """0 -> 1 with zero slope at both ends, for x in [0, 1] (clipped outside)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)
