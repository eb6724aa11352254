"""The backup stop: braking to a standstill in a straight line, and who braking cannot be blamed for.

One model for the runtime monitor's backup-braking check and for the
training constraint that asks the same of the policy (`--backup-check`), so
that what the policy learns to keep possible is what the monitor demands.
Batched over any leading dimensions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class BackupStop:
    """The backup stop's parameters: the monitor's defaults and the training constraint's."""

    horizon: float = 3.0  # s; 0 disables the monitor's backup-braking check
    points: int = 6
    decel: float = 4.0  # m/s^2
    delay: float = 0.3  # s before the braking acts (actuator lag and transport delay of the car)
    others_decel: float = 4.5  # m/s^2: how hard another vehicle may brake meanwhile (their SUMO vType's decel)


def instants(horizon: float, points: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The `points` instants [T] up to `horizon` at which the stop is checked."""
    n = max(points, 1)
    return torch.linspace(horizon / n, horizon, n, dtype=dtype)


def braking_times(taus: torch.Tensor, delay: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Each instant of `taus` [T] split into (time before the brakes act, time braking), each [1, T]."""
    return taus.clamp(max=delay)[None, :], (taus - delay).clamp(min=0.0)[None, :]


def braking_poses(
    s_m: torch.Tensor, delay_time: torch.Tensor, braking_time: torch.Tensor, decel: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Poses (x, y, phi), each [B, T], of ego states s_m [B, 6] braking at `decel` in a straight line, up to the
    stop."""
    v0 = s_m[:, 0:1].clamp(min=0.0)
    tt = torch.minimum(braking_time, v0 / decel)
    travel = v0 * delay_time + v0 * tt - 0.5 * decel * tt * tt
    phi = s_m[:, 5:6]
    return s_m[:, 3:4] + torch.cos(phi) * travel, s_m[:, 4:5] + torch.sin(phi) * travel, phi.expand_as(travel)


def followers(
    ego: torch.Tensor,
    vehicles: torch.Tensor,
    routes: torch.Tensor | None = None,
    ego_route: torch.Tensor | None = None,
) -> torch.Tensor:
    """[..., N]: vehicles [..., N, 4] behind the ego [..., 6] heading within 60 degrees of it, or, given their routes
    [..., N, 2] and the ego's [2], on the ego's own movement (a car turning after it is not yet aligned with it)."""
    return (_ahead_by(ego, vehicles) < 0) & _along(ego, vehicles, routes, ego_route)


def leaders(
    ego: torch.Tensor, vehicles: torch.Tensor, routes: torch.Tensor | None = None, ego_route: torch.Tensor | None = None
) -> torch.Tensor:
    """[..., N]: the mirror of `followers`, vehicles ahead of the ego that head its way or drive its movement."""
    return (_ahead_by(ego, vehicles) > 0) & _along(ego, vehicles, routes, ego_route)


def _ahead_by(ego: torch.Tensor, vehicles: torch.Tensor) -> torch.Tensor:
    """[..., N]: how far each vehicle is ahead of the ego along its heading (m; < 0 behind)."""
    rel_x, rel_y = vehicles[..., 0] - ego[..., 3, None], vehicles[..., 1] - ego[..., 4, None]
    phi = ego[..., 5, None]
    return rel_x * torch.cos(phi) + rel_y * torch.sin(phi)


def _along(
    ego: torch.Tensor, vehicles: torch.Tensor, routes: torch.Tensor | None, ego_route: torch.Tensor | None
) -> torch.Tensor:
    along = torch.cos(vehicles[..., 3] - ego[..., 5, None]) > 0.5
    if routes is not None and ego_route is not None:
        along = along | same_movement(routes, ego_route)
    return along


def same_movement(routes: torch.Tensor, ego_route: torch.Tensor) -> torch.Tensor:
    """[..., N]: route descriptors [..., N, 2] equal to the ego's [2] (one per approach and movement); none for NaN."""
    return ((routes[..., 0] - ego_route[0]).abs() < 1e-9) & (torch.cos(routes[..., 1] - ego_route[1]) > 0.999)
