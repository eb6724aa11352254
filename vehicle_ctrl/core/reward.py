"""The paper's tracking cost and the reward the environment returns (Sec. IV)."""

from __future__ import annotations

import torch

from .paths import TARGET_SPEED

REWARD_SCALE = 0.01  # the authors' environment returns r = -0.01 cost_track per step


def tracking_cost(
    v_x: torch.Tensor,
    lateral_error: torch.Tensor,
    heading_error: torch.Tensor,
    yaw_rate: torch.Tensor,
    delta: torch.Tensor,
    a_x: torch.Tensor,
    v_target: float = TARGET_SPEED,
) -> torch.Tensor:
    """0.05 dv^2 + 0.8 dy^2 + 30 dphi^2 + 0.02 r^2 + 5 delta^2 + 0.05 a_x^2 (rad, m, m/s)."""
    return (
        0.05 * (v_x - v_target) ** 2
        + 0.8 * lateral_error**2
        + 30.0 * heading_error**2
        + 0.02 * yaw_rate**2
        + 5.0 * delta**2
        + 0.05 * a_x**2
    )


def reward(*args: torch.Tensor, **kwargs) -> torch.Tensor:
    """Per-step reward: -0.01 times the tracking cost."""
    return -REWARD_SCALE * tracking_cost(*args, **kwargs)
