"""Surrounding-vehicle predictor: constant speed, turning on an arc inside the junction.

Paper (Sec. IV): x' = x + v cos(phi) T, y' = y + v sin(phi) T; the heading is
constant when going straight and changes by +-v/R T when turning inside the
junction. Radii follow the geometry of this intersection (the authors' code):
a left turn from the innermost lane is a quarter circle of 26.875 m, a right
turn from the outer lane one of 15.625 m. The heading stops turning at the
exit heading, so a prediction never spins a vehicle past its exit.
"""

from __future__ import annotations

import torch

from .geometry import JUNCTION_HALF, exit_heading, wrap_angle

R_LEFT = 26.875
R_RIGHT = 15.625
VEHICLE_STATE_DIM = 4  # x, y, v, phi


def turn_curvature(movement: str) -> float:
    """Signed curvature of the movement's arc: + left (counter-clockwise), - right."""
    return {"left": 1.0 / R_LEFT, "straight": 0.0, "right": -1.0 / R_RIGHT}[movement]


def route_descriptor(approach: str, movement: str) -> tuple[float, float]:
    """(curvature, exit heading) for a vehicle's movement, the predictor's per-vehicle input."""
    return turn_curvature(movement), exit_heading(approach, movement)


def predict_step(vehicles: torch.Tensor, route: torch.Tensor, dt: float = 0.1) -> torch.Tensor:
    """One step for vehicles [..., N, 4] with route [..., N, 2] = (curvature, exit heading)."""
    x, y, v, phi = vehicles.unbind(-1)
    kappa, phi_exit = route.unbind(-1)
    inside = (x.abs() <= JUNCTION_HALF) & (y.abs() <= JUNCTION_HALF)
    remaining = wrap_angle(phi_exit - phi)
    turn = v * kappa * dt
    # Never turn past the exit heading (remaining has the sign of the turn while turning).
    turn = torch.where(
        kappa >= 0, torch.minimum(turn, remaining.clamp(min=0.0)), torch.maximum(turn, remaining.clamp(max=0.0))
    )
    phi_next = torch.where(inside, phi + turn, phi)
    return torch.stack([x + v * torch.cos(phi) * dt, y + v * torch.sin(phi) * dt, v, phi_next], dim=-1)


def predict(vehicles: torch.Tensor, route: torch.Tensor, steps: int, dt: float = 0.1) -> torch.Tensor:
    """Predicted vehicles after 1..steps steps: [..., steps, N, 4]."""
    out = []
    s = vehicles
    for _ in range(steps):
        s = predict_step(s, route, dt)
        out.append(s)
    return torch.stack(out, dim=-3)


def predict_closed_form(vehicles: torch.Tensor, route: torch.Tensor, taus: torch.Tensor) -> torch.Tensor:
    """Positions at times `taus` [T] in one pass: [T, N, 4].

    The same model as `predict`, in closed form for long horizons (the
    monitor's braking check): vehicles inside the junction on a turning
    route follow their arc until the exit heading, then go straight; all
    others go straight at constant speed. (Vehicles that enter the junction
    later are extrapolated straight, a simplification over a few seconds.)
    """
    x, y, v, phi = vehicles.unbind(-1)
    kappa, phi_exit = route.unbind(-1)
    inside = (x.abs() <= JUNCTION_HALF) & (y.abs() <= JUNCTION_HALF) & (kappa != 0)
    k = torch.where(inside, kappa, torch.ones_like(kappa))  # the arc's curvature; 1 where there is no arc (masked)
    remaining = wrap_angle(phi_exit - phi).abs()
    rate = (v * k).abs().clamp(min=1e-9)
    tau = taus[:, None]
    # Time on the arc, then straight on: no arc at all outside the junction or on a straight route.
    # (Not a near-zero curvature: (sin(phi + theta) - sin(phi)) / k cancels to nothing in float32.)
    t_arc = torch.where(inside, torch.minimum(tau, remaining / rate), torch.zeros_like(tau))
    theta = v * k * t_arc
    heading = phi + theta
    ax = torch.where(inside, x + (torch.sin(heading) - torch.sin(phi)) / k, x)
    ay = torch.where(inside, y - (torch.cos(heading) - torch.cos(phi)) / k, y)
    rest = v * (tau - t_arc)
    return torch.stack(
        [ax + rest * torch.cos(heading), ay + rest * torch.sin(heading), v.expand_as(ax), heading], dim=-1
    )


def predict_braking(vehicles: torch.Tensor, route: torch.Tensor, taus: torch.Tensor, decel: float) -> torch.Tensor:
    """`predict_closed_form` for vehicles braking at `decel` to a stop along the same paths: [..., T, N, 4].

    The paths depend on the distance travelled alone, so a braking vehicle at tau is where one at the constant speed
    s(tau) / tau would be; the returned speed is that mean speed.
    """
    v = vehicles[..., 2].clamp(min=0.0).unsqueeze(-2)  # [..., 1, N]
    tau = taus[:, None]  # [T, 1]
    braking = torch.minimum(tau, v / decel)
    travelled = v * braking - 0.5 * decel * braking * braking
    mean_speed = torch.where(tau > 0, travelled / tau.clamp(min=1e-9), v)  # [..., T, N]
    moving = vehicles.unsqueeze(-3).expand(*vehicles.shape[:-2], taus.shape[0], *vehicles.shape[-2:])
    moving = torch.cat([moving[..., :2], mean_speed.unsqueeze(-1), moving[..., 3:]], dim=-1)
    return predict_closed_form(moving, route.unsqueeze(-3), taus)
