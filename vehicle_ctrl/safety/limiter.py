"""Command limiter chain applied after the monitor, modelled on Autoware's vehicle command gate.

Fixed order (each stage sees the previous stage's output):
  1. steering angle        |delta| <= max_steer(v)
  2. steering rate         |delta - delta_prev| <= max_steer_rate(v) dt
  3. acceleration range    accel_min <= a <= accel_max
  4. longitudinal jerk     (a - a_prev)/dt within [-max_jerk_down, max_jerk_up]
  5. lateral acceleration  v^2 tan(delta) / wheelbase <= max_lat_accel(v), v measured
Limits given at speed points are interpolated linearly and held constant
beyond the end points. The previous values are those of the last sent
command, so a limit holds on the wire, not only on paper. Braking is allowed
a larger jerk than accelerating so the monitor's braking is not blunted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.action import STEER_ENVELOPE

LIMITER_ORDER = ("steer_angle", "steer_rate", "accel_range", "jerk", "lateral_accel")
# The widest limits a config may set: what a passenger car's actuators and its occupants take. A limit is a
# promise about the wire; one beyond these is a typo, and widening past them needs a code change and a review.
SPEED_POINT_MAX = 50.0  # m/s
MAX_STEER = 0.6  # rad, front wheel
MAX_STEER_RATE = 1.0  # rad/s, front wheel
MAX_LAT_ACCEL = 5.0  # m/s^2
ACCEL_MIN_FLOOR = -6.0  # m/s^2
ACCEL_MAX_CEILING = 3.0  # m/s^2
MAX_JERK_UP = 10.0  # m/s^3
MAX_JERK_DOWN = 50.0  # m/s^3
WHEELBASE_RANGE = (1.5, 5.0)  # m


@dataclass(frozen=True)
class LimiterConfig:
    # The steering-angle and lateral-acceleration defaults are the envelope the policy is trained in.
    speed_points: tuple[float, ...] = STEER_ENVELOPE.speed_points  # m/s
    max_steer: tuple[float, ...] = STEER_ENVELOPE.max_steer  # rad, front wheel
    max_steer_rate: tuple[float, ...] = (0.6, 0.5, 0.35, 0.2)  # rad/s
    accel_min: float = -4.0  # m/s^2
    accel_max: float = 2.0
    max_jerk_up: float = 5.0  # m/s^3
    max_jerk_down: float = 20.0  # m/s^3, braking may build up fast
    max_lat_accel: tuple[float, ...] = STEER_ENVELOPE.max_lat_accel  # m/s^2 (ISO 11270 about 3)
    wheelbase: float = STEER_ENVELOPE.wheelbase  # m, the simulation parameter set (a + b)

    def __post_init__(self) -> None:
        n = len(self.speed_points)
        if n == 0 or list(self.speed_points) != sorted(self.speed_points):
            raise ValueError("speed_points must be a non-empty increasing list")
        if not (0.0 <= self.speed_points[0] and self.speed_points[-1] <= SPEED_POINT_MAX):
            raise ValueError(f"speed_points must lie in [0, {SPEED_POINT_MAX:g}] m/s")
        for name, top in (
            ("max_steer", MAX_STEER),
            ("max_steer_rate", MAX_STEER_RATE),
            ("max_lat_accel", MAX_LAT_ACCEL),
        ):
            values = getattr(self, name)
            if len(values) != n:
                raise ValueError(f"{name} needs {n} values, one per speed point")
            if not all(0.0 < v <= top for v in values):
                raise ValueError(f"{name} values must be in (0, {top:g}], got {list(values)}")
        if not ACCEL_MIN_FLOOR <= self.accel_min < 0.0:
            raise ValueError(f"accel_min must be in [{ACCEL_MIN_FLOOR:g}, 0) m/s^2, got {self.accel_min:g}")
        if not 0.0 < self.accel_max <= ACCEL_MAX_CEILING:
            raise ValueError(f"accel_max must be in (0, {ACCEL_MAX_CEILING:g}] m/s^2, got {self.accel_max:g}")
        for name, top in (("max_jerk_up", MAX_JERK_UP), ("max_jerk_down", MAX_JERK_DOWN)):
            if not 0.0 < getattr(self, name) <= top:
                raise ValueError(f"{name} must be in (0, {top:g}] m/s^3, got {getattr(self, name):g}")
        if not WHEELBASE_RANGE[0] <= self.wheelbase <= WHEELBASE_RANGE[1]:
            raise ValueError(
                f"wheelbase must be in [{WHEELBASE_RANGE[0]:g}, {WHEELBASE_RANGE[1]:g}] m, got {self.wheelbase:g}"
            )


@dataclass(frozen=True)
class LimitResult:
    steer: float
    accel: float
    acted: dict[str, bool]  # per limiter, in LIMITER_ORDER

    @property
    def any_acted(self) -> bool:
        return any(self.acted.values())


class LimiterChain:
    def __init__(self, config: LimiterConfig = LimiterConfig()) -> None:
        self.config = config

    def _at(self, values: tuple[float, ...], speed: float) -> float:
        return float(np.interp(abs(speed), self.config.speed_points, values))

    def apply(
        self, steer: float, accel: float, prev_steer: float, prev_accel: float, speed: float, dt: float
    ) -> LimitResult:
        """Limit (steer, accel) against the last sent command and the measured speed."""
        c = self.config
        if not (math.isfinite(steer) and math.isfinite(accel)):
            raise ValueError("limiter input must be finite (non-finite actions are the monitor's to reject)")
        acted = dict.fromkeys(LIMITER_ORDER, False)

        lim = self._at(c.max_steer, speed)
        s = min(max(steer, -lim), lim)
        acted["steer_angle"] = s != steer

        step = self._at(c.max_steer_rate, speed) * dt
        s2 = min(max(s, prev_steer - step), prev_steer + step)
        acted["steer_rate"] = s2 != s

        a = min(max(accel, c.accel_min), c.accel_max)
        acted["accel_range"] = a != accel

        a2 = min(max(a, prev_accel - c.max_jerk_down * dt), prev_accel + c.max_jerk_up * dt)
        acted["jerk"] = a2 != a

        v2 = speed * speed
        s3 = s2
        if v2 > 1e-6:
            max_delta = math.atan(self._at(c.max_lat_accel, speed) * c.wheelbase / v2)
            s3 = min(max(s2, -max_delta), max_delta)
        acted["lateral_accel"] = s3 != s2
        return LimitResult(s3, a2, acted)
