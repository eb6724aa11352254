"""The policy's 41-number observation: one declared layout, relevant-vehicle selection, padding.

Layout (raw units, then multiplied by `scale` before the policy sees it):
ego (v_x, v_y, r, x, y, phi), tracking (lateral error, heading error,
v_x - v_target), then 8 vehicles x (x - x_ego, y - y_ego, v, phi). Scales
follow the authors' environment with headings in radians. The layout, its
version and its digest travel in the policy metadata so the runtime can
refuse a policy trained on another layout.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .geometry import APPROACH_HEADING, APPROACHES, MOVEMENTS, MOVEMENT_LANE, lane_point
from .paths import TARGET_SPEED
from .predictor import route_descriptor

N_RELEVANT = 8
OBS_VERSION = "intersection-obs-v1"
PAD_DISTANCE = 80.0  # padding vehicles stand 55 m beyond the junction border, still


@dataclass(frozen=True)
class ObsField:
    name: str
    unit: str
    scale: float


def _layout() -> tuple[ObsField, ...]:
    fields = [
        ObsField("ego_v_x", "m/s", 0.2),
        ObsField("ego_v_y", "m/s", 1.0),
        ObsField("ego_r", "rad/s", 2.0),
        ObsField("ego_x", "m", 1 / 30),
        ObsField("ego_y", "m", 1 / 30),
        ObsField("ego_phi", "rad", 1 / math.pi),
        ObsField("track_lateral_error", "m", 1.0),
        ObsField("track_heading_error", "rad", 180 / math.pi / 15),
        ObsField("track_speed_error", "m/s", 0.2),
    ]
    for i in range(N_RELEVANT):
        fields += [
            ObsField(f"veh{i}_dx", "m", 1 / 30),
            ObsField(f"veh{i}_dy", "m", 1 / 30),
            ObsField(f"veh{i}_v", "m/s", 0.2),
            ObsField(f"veh{i}_phi", "rad", 1 / math.pi),
        ]
    return tuple(fields)


OBS_LAYOUT = _layout()
OBS_DIM = len(OBS_LAYOUT)
assert OBS_DIM == 41
OBS_SCALE = torch.tensor([f.scale for f in OBS_LAYOUT], dtype=torch.float64)


def layout_description() -> dict:
    """What the policy metadata carries: version, fields, and a digest of both."""
    fields = [asdict(f) for f in OBS_LAYOUT]
    digest = hashlib.sha256(json.dumps([OBS_VERSION, fields], sort_keys=True).encode()).hexdigest()[:16]
    return {"version": OBS_VERSION, "dim": OBS_DIM, "digest": digest, "fields": fields}


def build_observation(ego: torch.Tensor, tracking: torch.Tensor, vehicles: torch.Tensor) -> torch.Tensor:
    """Scaled observation [..., 41] from ego [..., 6], tracking [..., 3] and vehicles [..., 8, 4]."""
    rel = torch.cat([vehicles[..., :2] - ego[..., None, 3:5], vehicles[..., 2:]], dim=-1)
    raw = torch.cat([ego, tracking, rel.flatten(-2)], dim=-1)
    return raw * OBS_SCALE.to(raw.dtype)


def speed_error(v_x: torch.Tensor) -> torch.Tensor:
    return v_x - TARGET_SPEED


# Relevant-vehicle groups per ego movement: 4 groups of 2 slots, each a set of
# (approach, movement) that conflicts with the ego's route. The left-turn
# groups are the authors'; straight and right follow the same reasoning:
# the ego's own lane ahead, then the streams that cross or merge into its path.
RELEVANT_GROUPS: dict[str, tuple[tuple[tuple[str, str], ...], ...]] = {
    "left": (
        (("south", "left"),),
        (("south", "straight"),),
        (("north", "straight"),),
        (("north", "right"),),
    ),
    "straight": (
        (("south", "straight"),),
        (("north", "left"),),
        (("west", "straight"), ("west", "left")),
        (("east", "straight"), ("east", "right")),
    ),
    "right": (
        (("south", "right"),),
        (("south", "straight"),),
        (("west", "straight"),),
        (("north", "left"),),
    ),
}
SLOTS_PER_GROUP = N_RELEVANT // 4


@dataclass
class TrafficArrays:
    """Surrounding vehicles as arrays (one row per vehicle), as the twin reports them."""

    x: np.ndarray
    y: np.ndarray
    v: np.ndarray
    phi: np.ndarray
    approach: np.ndarray  # int codes into APPROACHES
    movement: np.ndarray  # int codes into MOVEMENTS

    @classmethod
    def empty(cls) -> "TrafficArrays":
        z = np.zeros(0)
        return cls(z, z, z, z, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.x)


def _pad_vehicle(group: tuple[tuple[str, str], ...]) -> tuple[list[float], list[float]]:
    approach, movement = group[0]
    x, y = lane_point(approach, MOVEMENT_LANE[movement], PAD_DISTANCE)
    return [x, y, 0.0, APPROACH_HEADING[approach]], list(route_descriptor(approach, movement))


def select_relevant(ego_x: float, ego_y: float, ego_movement: str, traffic: TrafficArrays):
    """The 8 relevant vehicles for the ego's route.

    Returns (vehicles [8, 4], route descriptors [8, 2], real mask [8]) as numpy
    float64. In each group the nearest vehicles fill the slots, nearest first;
    empty slots hold a stationary padding vehicle far down that group's lane.
    """
    vehicles = np.zeros((N_RELEVANT, 4))
    routes = np.zeros((N_RELEVANT, 2))
    real = np.zeros(N_RELEVANT, dtype=bool)
    dist = np.hypot(traffic.x - ego_x, traffic.y - ego_y)
    for g, group in enumerate(RELEVANT_GROUPS[ego_movement]):
        member = np.zeros(len(traffic), dtype=bool)
        for approach, movement in group:
            member |= (traffic.approach == APPROACHES.index(approach)) & (traffic.movement == MOVEMENTS.index(movement))
        idx = np.flatnonzero(member)
        idx = idx[np.argsort(dist[idx], kind="stable")][:SLOTS_PER_GROUP]
        for k in range(SLOTS_PER_GROUP):
            slot = g * SLOTS_PER_GROUP + k
            if k < len(idx):
                i = idx[k]
                vehicles[slot] = (traffic.x[i], traffic.y[i], traffic.v[i], traffic.phi[i])
                routes[slot] = route_descriptor(APPROACHES[traffic.approach[i]], MOVEMENTS[traffic.movement[i]])
                real[slot] = True
            else:
                vehicles[slot], routes[slot] = _pad_vehicle(group)
    return vehicles, routes, real
