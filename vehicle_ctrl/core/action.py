"""Policy action scaling: a in [-1, 1]^2 to (front wheel angle, acceleration)."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch


@dataclass(frozen=True)
class ActionScaling:
    """delta = steer_scale * a0 (rad); a_x = accel_scale * a1 + accel_offset (m/s^2)."""

    steer_scale: float = 0.4
    accel_scale: float = 3.0
    accel_offset: float = -1.0

    def to_physical(self, a: torch.Tensor) -> torch.Tensor:
        a = a.clamp(-1.0, 1.0)
        return torch.stack([self.steer_scale * a[..., 0], self.accel_scale * a[..., 1] + self.accel_offset], dim=-1)

    def to_normalised(self, u: torch.Tensor) -> torch.Tensor:
        return torch.stack([u[..., 0] / self.steer_scale, (u[..., 1] - self.accel_offset) / self.accel_scale], dim=-1)

    @property
    def accel_range(self) -> tuple[float, float]:
        return (self.accel_offset - self.accel_scale, self.accel_offset + self.accel_scale)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


SIM_ACTION_SCALING = ActionScaling()  # [-0.4, 0.4] rad, [-4, 2] m/s^2
REAL_CAR_ACTION_SCALING = ActionScaling(0.4, 2.25, -0.75)  # [-3, 1.5] m/s^2
