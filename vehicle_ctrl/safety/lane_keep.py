"""Steering for the fallback stop: pure pursuit on the route's reference path.

A latched stop that holds the steering angle it inherited brakes along the
arc that angle draws: where the stop begins at a turn, that arc leaves the
lane (a stale-traffic stop at 8 m/s ended 2.7-4.5 m off the path). Where
the ego pose is known, the stop follows the lane instead, as Autoware's
minimum-risk manoeuvre stops on its planned path. Without a valid pose (the
CAN input is what failed) there is no path to follow and the controller
holds the steering, as Autoware's emergency stop does.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.paths import ReferencePath


class LaneKeepingSteer:
    """Front-wheel angle toward the point `lookahead` metres ahead on the path (pure pursuit)."""

    def __init__(
        self, path: ReferencePath, wheelbase: float, min_lookahead: float = 4.0, lookahead_time: float = 0.8
    ) -> None:
        if wheelbase <= 0 or min_lookahead <= 0 or lookahead_time < 0:
            raise ValueError("wheelbase and min_lookahead must be positive, lookahead_time non-negative")
        self.path = path
        self.wheelbase = wheelbase
        self.min_lookahead = min_lookahead
        self.lookahead_time = lookahead_time

    def target(self, x: float, y: float, v: float) -> tuple[float, float]:
        """The pursuit point (x, y); past the path's end, on its last tangent."""
        p = self.path
        lookahead = max(self.min_lookahead, abs(v) * self.lookahead_time)
        nearest = int(np.argmin((p.points[:, 0] - x) ** 2 + (p.points[:, 1] - y) ** 2))
        s = p.s[nearest] + lookahead
        if s <= p.length:
            i = min(int(np.searchsorted(p.s, s)), len(p.s) - 1)
            return float(p.points[i, 0]), float(p.points[i, 1])
        beyond = s - p.length
        return (
            float(p.points[-1, 0] + beyond * math.cos(p.heading[-1])),
            float(p.points[-1, 1] + beyond * math.sin(p.heading[-1])),
        )

    def steer(self, x: float, y: float, phi: float, v: float) -> float:
        tx, ty = self.target(x, y, v)
        chord = max(math.hypot(tx - x, ty - y), 1e-6)
        alpha = math.atan2(ty - y, tx - x) - phi
        return math.atan(2.0 * self.wheelbase * math.sin(alpha) / chord)
