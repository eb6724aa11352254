"""Vehicles for training: randomised versions of the typical cases' aggressive vehicles and slow leaders.

In the held-green random traffic every vehicle keeps the rules, so a policy
trained there never meets what each typical case is built around: a vehicle
that crosses or merges into the ego's path and does not yield (a red-light
runner from the side, an oncoming turner). With `EnvConfig.conflicts` = p, a
share p of the episodes gets one such vehicle at reset, on one of the
streams that cross or merge into the ego's route (the observation's groups,
the ego's own lane excepted), timed to reach the first point where the two
paths meet at about the time the ego would, give or take `ARRIVAL_SPREAD_S`.
Where the paths meet is found once per pair of routes, from the ego's
reference path and the predictor's path of the other vehicle.

Three of the nine cases put a slow vehicle (2.5-3 m/s) just ahead of the
ego in its own lane, turning as it does. Random traffic at the target speed
almost never does, and a policy that never met one overtakes it and cuts
back in beside it (the cases' fallback stops). With `EnvConfig.slow_leaders`
= p, a share p of the episodes gets one (`draw_slow_leader`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import numpy as np
import torch

from ..core.constraints import VEHICLE_LENGTH
from ..core.geometry import APPROACH_HEADING, JUNCTION_HALF, MOVEMENT_LANE, lane_point
from ..core.observation import RELEVANT_GROUPS
from ..core.paths import TARGET_SPEED, get_path, reference_paths
from ..core.predictor import predict_closed_form, route_descriptor
from ..world.cases import CaseVehicle

MEET_DISTANCE = 3.0  # m between path points: the paths cross or merge there (a car is 2 m wide)
SPEED_RANGE = (6.0, 11.0)  # m/s of the conflicting vehicle (the cases use 8 and 10)
ARRIVAL_SPREAD_S = 1.5  # its arrival at the meeting point, uniform within this of the ego's
START_RANGE = (3.0, 95.0)  # m before its stop line where it may start (the approach lanes are 100 m)
LEADER_SPEED_RANGE = (2.0, 4.0)  # m/s of a slow leader (the cases use 2.5 and 3)
LEADER_EXTRA_GAP = (0.0, 8.0)  # m drawn on top of the gap a braking ego needs (the cases leave about 3 m more)
QUEUE_LENGTH = (2, 4)  # vehicles standing in a stopped queue (drawn from range(*QUEUE_LENGTH))
QUEUE_SPACING = VEHICLE_LENGTH + 2.5  # m between the fronts of queued vehicles (SUMO's minGap of the traffic)
QUEUE_RELEASE_GAP = (8.0, 20.0)  # m between the ego's front and the queue's tail when the queue starts to move


@dataclass(frozen=True)
class Meeting:
    """Where the ego's path first meets another stream: arc length on each, from the ego's path start / the other's stop
    line.
    """

    ego_s: float
    other_s: float


def conflicting_streams(ego_movement: str) -> tuple[tuple[str, str], ...]:
    """(approach, movement) of the streams that cross or merge into the ego's route: the observation's groups but its
    own lane.
    """
    return tuple(stream for group in RELEVANT_GROUPS[ego_movement] for stream in group if stream[0] != "south")


def _other_path(approach: str, movement: str, step: float = 0.25, length: float = 80.0) -> np.ndarray:
    """Points every `step` m along the predictor's path of a vehicle from its stop line."""
    x, y = lane_point(approach, MOVEMENT_LANE[movement], JUNCTION_HALF)
    start = torch.tensor([[x, y, 1.0, APPROACH_HEADING[approach]]], dtype=torch.float64)
    route = torch.tensor([route_descriptor(approach, movement)], dtype=torch.float64)
    taus = torch.arange(0.0, length, step, dtype=torch.float64)
    return predict_closed_form(start, route, taus)[:, 0, :2].numpy()


@cache
def meeting(ego_movement: str, exit_lane: int, approach: str, movement: str, step: float = 0.25) -> Meeting | None:
    """The first point of the ego's path within `MEET_DISTANCE` of the other stream's path, or None."""
    ego = get_path(ego_movement, exit_lane)
    other = _other_path(approach, movement, step)
    d = np.hypot(ego.points[:, None, 0] - other[None, :, 0], ego.points[:, None, 1] - other[None, :, 1])
    close = np.argwhere(d < MEET_DISTANCE)
    if not len(close):
        return None
    i = close[:, 0].min()  # the first ego path point near the other path; there, the nearest of its points
    return Meeting(float(ego.s[i]), float(np.argmin(d[i]) * step))


def draw_conflict(
    rng: np.random.Generator, route: tuple[str, int], ego_s: float, ego_v: float, vid: str
) -> CaseVehicle | None:
    """A conflicting vehicle for an episode starting at `ego_s` m along the ego's path at `ego_v` m/s, or None.

    The ego is assumed to drive on at the mean of its start speed and the
    target speed; the other vehicle keeps its speed and ignores every rule.
    """
    streams = [s for s in conflicting_streams(route[0]) if meeting(*route, *s) is not None]
    if not streams:
        return None  # right turn into the outer lane: no stream crosses it
    approach, movement = streams[int(rng.integers(len(streams)))]
    meet = meeting(*route, approach, movement)
    v = float(rng.uniform(*SPEED_RANGE))
    ego_time = max(meet.ego_s - ego_s, 0.0) / max(0.5 * (ego_v + TARGET_SPEED), 2.0)
    arrival = ego_time + float(rng.uniform(-ARRIVAL_SPREAD_S, ARRIVAL_SPREAD_S))
    start = v * arrival - meet.other_s
    if not START_RANGE[0] <= start <= START_RANGE[1]:
        return None  # it would have to start inside the junction or beyond its approach: no conflict this episode
    return CaseVehicle(id=vid, approach=approach, movement=movement, s=round(start, 2), v=round(v, 2), aggressive=True)


def draw_slow_leader(
    rng: np.random.Generator, movement: str, ego_y: float, ego_v: float, vid: str
) -> CaseVehicle | None:
    """A slow vehicle ahead of an ego at `ego_y` (its approach, the south arm) in its own lane, or None.

    It keeps the rules (SUMO drives it, capped at its speed) and takes the
    ego's movement. The centre gap leaves the ego room to brake down to the
    leader's speed at 3 m/s^2 after 0.5 s, plus two metres, plus a random
    extra: each episode can be driven without a collision, by following.
    """
    v = float(rng.uniform(*LEADER_SPEED_RANGE))
    closing = max(ego_v - v, 0.0)
    gap = VEHICLE_LENGTH + 2.0 + 0.5 * closing + closing * closing / 6.0 + float(rng.uniform(*LEADER_EXTRA_GAP))
    front = -ego_y - JUNCTION_HALF - gap - 0.5 * VEHICLE_LENGTH  # its front bumper, metres before the stop line
    if front < START_RANGE[0]:
        return None  # the ego starts too near the junction for a vehicle ahead of it on the approach
    return CaseVehicle(id=vid, approach="south", movement=movement, s=round(front, 2), v=round(v, 2), aggressive=False)


def draw_stopped_queue(
    rng: np.random.Generator, movement: str, ego_y: float, ego_v: float, vid: str
) -> list[CaseVehicle]:
    """A queue of standing vehicles ahead of the ego in its own lane, or none (an ego too near the junction).

    Its tail is where a slow leader at 0 m/s would be (`draw_slow_leader`);
    the queue stands until the ego has come within `QUEUE_RELEASE_GAP` of
    it, then moves off under SUMO's car following, as a queue at a light
    that turns green: the ego must brake to a stop or crawl behind it. The
    queue is as long as there is room for before the stop line, up to its
    drawn length.
    """
    closing = max(ego_v, 0.0)
    gap = VEHICLE_LENGTH + 2.0 + 0.5 * closing + closing * closing / 6.0 + float(rng.uniform(*LEADER_EXTRA_GAP))
    # The last vehicle's front bumper, metres before the stop line
    tail = -ego_y - JUNCTION_HALF - gap - 0.5 * VEHICLE_LENGTH
    release = max(gap - VEHICLE_LENGTH - float(rng.uniform(*QUEUE_RELEASE_GAP)), 0.01)
    n = int(rng.integers(*QUEUE_LENGTH))
    fronts = [
        front for front in (tail - k * QUEUE_SPACING for k in range(n)) if front >= START_RANGE[0]
    ]  # those with room
    return [
        CaseVehicle(
            id=f"{vid}.{k}",
            approach="south",
            movement=movement,
            s=round(front, 2),
            v=TARGET_SPEED,
            release_at_ego_s=round(release, 2),
        )
        for k, front in enumerate(fronts)
    ]


def streams_table() -> dict[str, list[dict]]:
    """Every (ego route, stream) meeting, for the docs and tests."""
    out: dict[str, list[dict]] = {}
    for p in reference_paths():
        rows = []
        for approach, movement in conflicting_streams(p.movement):
            m = meeting(p.movement, p.exit_lane, approach, movement)
            rows.append(
                {
                    "stream": f"{approach}_{movement}",
                    "ego_s": None if m is None else round(m.ego_s, 1),
                    "other_s": None if m is None else round(m.other_s, 1),
                }
            )
        out[f"{p.movement}_{p.exit_lane}"] = rows
    return out


if __name__ == "__main__":  # pragma: no cover - a look at the table
    import json

    print(json.dumps(streams_table(), indent=1))
