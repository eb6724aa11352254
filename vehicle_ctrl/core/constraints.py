"""Safety constraints h(s) <= 0 (safe), the GCBF condition and the paper's violation metric.

Every vehicle (the ego included) is covered by two circles whose centres sit
+-(L - W)/2 = 1.4 m along its heading. Vehicle constraints: the 4
centre-pair distances per surrounding vehicle must stay above d_safe (32 for
8 vehicles, pair-major: every vehicle's first pair, then every vehicle's
second pair, ...). Road constraints: both ego centres keep `ROAD_MARGIN`
from the road edges. Centre-line constraints (the runtime monitor's; in
training only with `--centre-line`): outside the junction both ego centres
keep `CENTRE_LINE_MARGIN` on the ego's side of the centre line.

Distances used (centre to centre):
- `D_SAFE_TRAIN` 3.5 m: the training and monitor constraint (the authors'
  training term);
- `D_SAFE_COUNT` 2.5 m: what counts as a violation (cost and the paper's
  violation distance);
- `D_COLLISION` 2.0 m: two circles of the vehicle's half width overlap,
  the episode ends as a collision.
"""

from __future__ import annotations

import torch

from .geometry import centre_line_distance, road_edge_distance

VEHICLE_LENGTH = 4.8
VEHICLE_WIDTH = 2.0
CIRCLE_OFFSET = (VEHICLE_LENGTH - VEHICLE_WIDTH) / 2.0
D_SAFE_TRAIN = 3.5
D_SAFE_COUNT = 2.5
D_COLLISION = 2.0
ROAD_MARGIN = 1.0
CENTRE_LINE_MARGIN = 1.0  # m from a circle centre to the centre line: half the car's width, the body stays on its side


def circle_centres(x: torch.Tensor, y: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """[..., 2 circles, 2 (x, y)]: front and rear circle centres."""
    dx, dy = CIRCLE_OFFSET * torch.cos(phi), CIRCLE_OFFSET * torch.sin(phi)
    front = torch.stack([x + dx, y + dy], dim=-1)
    rear = torch.stack([x - dx, y - dy], dim=-1)
    return torch.stack([front, rear], dim=-2)


def pair_distances(ego: torch.Tensor, vehicles: torch.Tensor) -> torch.Tensor:
    """Centre-pair distances [..., 4 * N] between the ego state [..., 6] and vehicles [..., N, 4].

    Pair-major order: index p * N + n is pair p of vehicle n, with pairs
    (ego front, veh front), (ego front, veh rear), (ego rear, veh front),
    (ego rear, veh rear).
    """
    return pair_distances_xy(ego[..., 3], ego[..., 4], ego[..., 5], vehicles)


def pair_distances_xy(x: torch.Tensor, y: torch.Tensor, phi: torch.Tensor, vehicles: torch.Tensor) -> torch.Tensor:
    """`pair_distances` for an ego given by its pose alone (the monitor's braking tail has no velocities).

    The vehicle index is the innermost dimension: the broadcast over ego
    circles then runs over contiguous rows of 2 * N, which is several times
    faster on CPU than an innermost dimension of 2 (this runs in the
    monitor's hot path, over every candidate and instant).
    """
    ox, oy = CIRCLE_OFFSET * torch.cos(phi), CIRCLE_OFFSET * torch.sin(phi)
    ex = torch.stack([x + ox, x - ox], dim=-1)[..., :, None, None]  # [..., 2 ego, 1, 1]
    ey = torch.stack([y + oy, y - oy], dim=-1)[..., :, None, None]
    vx, vy, vphi = vehicles[..., 0], vehicles[..., 1], vehicles[..., 3]
    wx, wy = CIRCLE_OFFSET * torch.cos(vphi), CIRCLE_OFFSET * torch.sin(vphi)
    cx = torch.stack([vx + wx, vx - wx], dim=-2)[..., None, :, :]  # [..., 1, 2 veh, N]
    cy = torch.stack([vy + wy, vy - wy], dim=-2)[..., None, :, :]
    dx, dy = ex - cx, ey - cy  # [..., 2 ego, 2 veh, N]
    # A tiny floor keeps the gradient of the norm finite at coincident centres.
    return (dx * dx + dy * dy + 1e-9).sqrt().flatten(-3)


def vehicle_constraints(ego: torch.Tensor, vehicles: torch.Tensor, d_safe: float = D_SAFE_TRAIN) -> torch.Tensor:
    """h = d_safe - distance for every centre pair: [..., N * 4]."""
    return d_safe - pair_distances(ego, vehicles)


def road_constraints(ego: torch.Tensor, margin: float = ROAD_MARGIN) -> torch.Tensor:
    """h = margin - signed distance of each ego circle centre to the road edge: [..., 2]."""
    return road_constraints_xy(ego[..., 3], ego[..., 4], ego[..., 5], margin)


def road_constraints_xy(
    x: torch.Tensor, y: torch.Tensor, phi: torch.Tensor, margin: float = ROAD_MARGIN
) -> torch.Tensor:
    """`road_constraints` for an ego given by its pose alone (the monitor's braking tail)."""
    c = circle_centres(x, y, phi)
    return margin - road_edge_distance(c[..., 0], c[..., 1])


def centre_line_constraints(ego: torch.Tensor, margin: float = CENTRE_LINE_MARGIN) -> torch.Tensor:
    """h = margin - signed distance of each ego circle centre to the centre line (outside the junction): [..., 2]."""
    c = circle_centres(ego[..., 3], ego[..., 4], ego[..., 5])
    return margin - centre_line_distance(c[..., 0], c[..., 1])


def all_constraints(ego: torch.Tensor, vehicles: torch.Tensor, d_safe: float = D_SAFE_TRAIN) -> torch.Tensor:
    """Vehicle then road constraints: [..., N * 4 + 2]."""
    return torch.cat([vehicle_constraints(ego, vehicles, d_safe), road_constraints(ego)], dim=-1)


def path_term(h_now: torch.Tensor, h_after: torch.Tensor) -> torch.Tensor:
    """max over later instants of h, less max(h now, 0): <= 0 where each is safe, or no deeper than now.

    h_now [..., C], h_after [..., K, C] -> [..., C]. The monitor's path and
    braking-tail condition, and the centre-line term of training.
    """
    return h_after.amax(dim=-2) - h_now.clamp(min=0.0)


def gcbf_value(h_now: torch.Tensor, h_future: torch.Tensor, alpha: float | torch.Tensor, m: int) -> torch.Tensor:
    """J = h(s_{t+m}) - (1 - alpha)^m h(s_t); the GCBF condition holds where J <= 0."""
    return h_future - (1.0 - alpha) ** m * h_now


def violation_distance(distances: torch.Tensor, d_safe: float = D_SAFE_COUNT) -> torch.Tensor:
    """The paper's metric for one step: sum over pairs of [d_safe^2 - dist^2]^+."""
    return torch.relu(d_safe**2 - distances.pow(2)).sum(-1)
