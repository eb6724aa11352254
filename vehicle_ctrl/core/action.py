"""Policy action scaling: a in [-1, 1]^2 to (front wheel angle, acceleration); the steering envelope."""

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


def _interp(v: torch.Tensor, xs: tuple[float, ...], ys: tuple[float, ...]) -> torch.Tensor:
    """Piecewise-linear ys(v), held constant beyond the end points, as fixed tensor ops (traceable, batched)."""
    out = torch.full_like(v, ys[0])
    for x0, x1, y0, y1 in zip(xs, xs[1:], ys, ys[1:]):
        out = out + (y1 - y0) / (x1 - x0) * (v - x0).clamp(0.0, x1 - x0)
    return out


@dataclass(frozen=True)
class SteerEnvelope:
    """The front wheel angle a car is given at speed v: the limit by speed and the lateral-acceleration limit.

    The controller's limiter chain (`vehicle_ctrl/safety/limiter.py`) applies
    these limits on the car, and its defaults are these numbers. The training
    env and the model rollouts apply them too: a policy trained without them
    asked for 0.4 rad at 9 m/s (12 m/s^2 lateral), got 0.1 rad from the
    limiter and overshot its turn; with them, slowing down is what buys
    steering, and the model-based gradient says so.
    """

    speed_points: tuple[float, ...] = (0.0, 5.0, 10.0, 20.0)  # m/s
    max_steer: tuple[float, ...] = (0.4, 0.4, 0.3, 0.15)  # rad, front wheel
    max_lat_accel: tuple[float, ...] = (3.0, 3.0, 3.0, 2.5)  # m/s^2
    wheelbase: float = 2.91  # m

    def limit(self, v_x: torch.Tensor) -> torch.Tensor:
        """The largest |front wheel angle| at speed v_x (rad)."""
        v = v_x.abs()
        lateral = torch.atan(
            _interp(v, self.speed_points, self.max_lat_accel) * self.wheelbase / (v * v).clamp(min=1e-6)
        )
        return torch.minimum(_interp(v, self.speed_points, self.max_steer), lateral)

    def apply(self, u: torch.Tensor, v_x: torch.Tensor) -> torch.Tensor:
        """Physical actions [..., 2] with the steering clamped to the envelope at v_x [...]."""
        lim = self.limit(v_x)
        return torch.stack([torch.maximum(torch.minimum(u[..., 0], lim), -lim), u[..., 1]], dim=-1)


STEER_ENVELOPE = SteerEnvelope()
