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
import warnings
from dataclasses import asdict, dataclass
from functools import cache

import numpy as np
import torch

from .example import example_ego, example_vehicles
from .geometry import APPROACH_HEADING, APPROACHES, MOVEMENT_LANE, MOVEMENTS, lane_point
from .paths import TARGET_SPEED, PathTracker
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


class Observer(torch.nn.Module):
    """Ego state [6], path index (0-d long tensor), vehicles [8, 4] -> (observation [41], [lateral error, heading error,
    arc length]).

    What the controller and the training env both compute every step, as one
    module so it can be traced into one graph (`traced_observer`).
    """

    def __init__(self) -> None:
        super().__init__()
        self.tracker = PathTracker(torch.float64)

    def forward(
        self, state: torch.Tensor, path: torch.Tensor, vehicles: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        lat, head, s = self.tracker.track(state[3], state[4], state[5], path)
        obs = build_observation(state, torch.stack([lat, head, speed_error(state[0])]), vehicles)
        return obs, torch.stack([lat, head, s])


def traced_observer() -> torch.jit.ScriptModule:
    """`Observer` traced once: the same functions with a fraction of eager mode's per-op overhead (float64)."""
    example = (example_ego(), torch.tensor(0), example_vehicles(N_RELEVANT))
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch 2.13 flags TorchScript as deprecated
        return torch.jit.trace(Observer(), example, check_trace=False)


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
    def empty(cls) -> TrafficArrays:
        z = np.zeros(0)
        return cls(z, z, z, z, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.x)


@dataclass(frozen=True)
class _Selection:
    """Per ego movement, what selection needs precomputed: group of each (approach, movement), padding, routes."""

    group_of: np.ndarray  # [approach, movement] -> group index, -1 when not relevant
    pad_vehicles: np.ndarray  # [8, 4]
    pad_routes: np.ndarray  # [8, 2]


# Predictor route descriptors for every (approach, movement) code pair: [4, 3, 2].
ROUTE_TABLE = np.array([[route_descriptor(a, m) for m in MOVEMENTS] for a in APPROACHES])


@cache
def _selection(ego_movement: str) -> _Selection:
    group_of = np.full((len(APPROACHES), len(MOVEMENTS)), -1, dtype=np.int64)
    pad_vehicles = np.zeros((N_RELEVANT, 4))
    pad_routes = np.zeros((N_RELEVANT, 2))
    for g, group in enumerate(RELEVANT_GROUPS[ego_movement]):
        for approach, movement in group:
            group_of[APPROACHES.index(approach), MOVEMENTS.index(movement)] = g
        approach, movement = group[0]
        x, y = lane_point(approach, MOVEMENT_LANE[movement], PAD_DISTANCE)
        rows = slice(g * SLOTS_PER_GROUP, (g + 1) * SLOTS_PER_GROUP)
        pad_vehicles[rows] = [x, y, 0.0, APPROACH_HEADING[approach]]
        pad_routes[rows] = route_descriptor(approach, movement)
    return _Selection(group_of, pad_vehicles, pad_routes)


def padding(ego_movement: str) -> tuple[np.ndarray, np.ndarray]:
    """What the 8 slots hold with no vehicle observed: padding vehicles [8, 4] and their routes [8, 2]."""
    sel = _selection(ego_movement)
    return sel.pad_vehicles.copy(), sel.pad_routes.copy()


def all_vehicles(traffic: TrafficArrays) -> tuple[np.ndarray, np.ndarray]:
    """Every vehicle [N, 4] (x, y, v, phi) and its predictor route descriptor [N, 2]: the monitor's input.

    The controller (per traffic message) and the training shield (per step) both build it here.
    """
    if not len(traffic):
        return np.zeros((0, 4)), np.zeros((0, 2))
    return np.stack([traffic.x, traffic.y, traffic.v, traffic.phi], axis=-1), ROUTE_TABLE[
        traffic.approach, traffic.movement
    ]


def select_relevant(ego_x: float, ego_y: float, ego_movement: str, traffic: TrafficArrays):
    """The 8 relevant vehicles for the ego's route.

    Returns (vehicles [8, 4], route descriptors [8, 2], real mask [8]) as numpy
    float64. In each group the nearest vehicles fill the slots, nearest first;
    empty slots hold a stationary padding vehicle far down that group's lane.
    Runs on the controller's and the training env's hot paths: one sort, no
    per-vehicle Python.
    """
    sel = _selection(ego_movement)
    vehicles = sel.pad_vehicles.copy()
    routes = sel.pad_routes.copy()
    real = np.zeros(N_RELEVANT, dtype=bool)
    group = sel.group_of[traffic.approach, traffic.movement]
    dist = np.hypot(traffic.x - ego_x, traffic.y - ego_y)
    order = np.lexsort((dist, group))  # by group, nearest first within a group
    order = order[group[order] >= 0]
    g = group[order]
    rank = np.arange(len(order)) - np.searchsorted(g, g)  # position within its group
    keep = rank < SLOTS_PER_GROUP
    idx, slots = order[keep], g[keep] * SLOTS_PER_GROUP + rank[keep]
    vehicles[slots] = np.stack([traffic.x[idx], traffic.y[idx], traffic.v[idx], traffic.phi[idx]], axis=-1)
    routes[slots] = ROUTE_TABLE[traffic.approach[idx], traffic.movement[idx]]
    real[slots] = True
    return vehicles, routes, real
