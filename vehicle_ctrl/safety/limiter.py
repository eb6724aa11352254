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

`reach` gives the same limits as numbers, for the monitor: it checks each
action as this chain will apply it over the next decisions, not as asked
(the monitor once passed a steering of 0.4 rad of which the chain let 0.05
through, and the car it thought steered away drove on into the fallback;
right_2 of the typical cases, docs/design-notes.md).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..core.action import STEER_ENVELOPE

LIMITER_ORDER = ("steer_angle", "steer_rate", "accel_range", "jerk", "lateral_accel")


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
        for name in ("max_steer", "max_steer_rate", "max_lat_accel"):
            values = getattr(self, name)
            if len(values) != n:
                raise ValueError(f"{name} needs {n} values, one per speed point")
            if min(values) <= 0:
                raise ValueError(f"{name} values must be positive")
        if not self.accel_min < 0 < self.accel_max:
            raise ValueError("need accel_min < 0 < accel_max")
        if self.max_jerk_up <= 0 or self.max_jerk_down <= 0 or self.wheelbase <= 0:
            raise ValueError("jerk limits and wheelbase must be positive")


@dataclass(frozen=True)
class Reach:
    """The limits of one decision as numbers: what the chain lets through from the last sent command.

    Applied to a target held for k decisions (`ramp`), the steering goes
    through the angle cap, then moves at most k steering steps from the last
    sent one, then the lateral-acceleration cap; the acceleration through its
    range, then at most k jerk steps: the chain's own order, so the first
    decision's value is exactly what `LimiterChain.apply` sends.
    """

    steer: float  # rad, the last sent command
    accel: float  # m/s^2
    steer_cap: float  # rad, the angle cap at the measured speed
    steer_step: float  # rad per decision
    lateral_cap: float  # rad, the lateral-acceleration cap at the measured speed
    accel_min: float  # m/s^2
    accel_max: float
    accel_step_down: float  # m/s^2 per decision
    accel_step_up: float

    def as_tensor(self) -> torch.Tensor:
        """[9] float64, in field order: the monitor's graph input."""
        return torch.tensor([self.steer, self.accel, self.steer_cap, self.steer_step, self.lateral_cap,
                             self.accel_min, self.accel_max, self.accel_step_down, self.accel_step_up], dtype=torch.float64)


UNLIMITED = Reach(0.0, 0.0, 1e3, 1e3, 1e3, -1e3, 1e3, 1e3, 1e3)  # every target applied as asked, from the first decision


def ramp(targets: torch.Tensor, reach: torch.Tensor, k: int) -> torch.Tensor:
    """The command of the k-th decision (k >= 1) for targets [K, 2] held from now; `reach` as `Reach.as_tensor`."""
    steer = torch.minimum(torch.maximum(targets[:, 0], -reach[2]), reach[2])
    steer = torch.minimum(torch.maximum(steer, reach[0] - k * reach[3]), reach[0] + k * reach[3])
    steer = torch.minimum(torch.maximum(steer, -reach[4]), reach[4])
    accel = torch.minimum(torch.maximum(targets[:, 1], reach[5]), reach[6])
    accel = torch.minimum(torch.maximum(accel, reach[1] - k * reach[7]), reach[1] + k * reach[8])
    return torch.stack([steer, accel], dim=-1)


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

    def reach(self, prev_steer: float, prev_accel: float, speed: float, dt: float) -> Reach:
        """The limits of a decision dt after the last sent command (prev_steer, prev_accel), at the measured speed."""
        c = self.config
        v2 = speed * speed
        lateral_cap = math.atan(self._at(c.max_lat_accel, speed) * c.wheelbase / v2) if v2 > 1e-6 else math.inf
        return Reach(prev_steer, prev_accel, self._at(c.max_steer, speed), self._at(c.max_steer_rate, speed) * dt, lateral_cap,
                     c.accel_min, c.accel_max, c.max_jerk_down * dt, c.max_jerk_up * dt)

    def apply(self, steer: float, accel: float, prev_steer: float, prev_accel: float, speed: float, dt: float) -> LimitResult:
        """Limit (steer, accel) against the last sent command and the measured speed."""
        if not (math.isfinite(steer) and math.isfinite(accel)):
            raise ValueError("limiter input must be finite (non-finite actions are the monitor's to reject)")
        r = self.reach(prev_steer, prev_accel, speed, dt)
        acted = dict.fromkeys(LIMITER_ORDER, False)

        s = min(max(steer, -r.steer_cap), r.steer_cap)
        acted["steer_angle"] = s != steer

        s2 = min(max(s, prev_steer - r.steer_step), prev_steer + r.steer_step)
        acted["steer_rate"] = s2 != s

        a = min(max(accel, r.accel_min), r.accel_max)
        acted["accel_range"] = a != accel

        a2 = min(max(a, prev_accel - r.accel_step_down), prev_accel + r.accel_step_up)
        acted["jerk"] = a2 != a

        s3 = min(max(s2, -r.lateral_cap), r.lateral_cap)
        acted["lateral_accel"] = s3 != s2
        return LimitResult(s3, a2, acted)
