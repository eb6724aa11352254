"""Which suite episodes a car that never overtakes cannot finish in time: the suites' `blocked` episodes.

Two things hold a follower back in a suite episode, and neither depends on
the policy:
- a slow leader (the `slow_leader` scenario): the farthest a follower's
  centre can be at the time limit is `FOLLOW_GAP` behind the leader's rear,
  the leader driving at its capped speed throughout (an upper bound: it also
  yields and brakes);
- a queue, as on the left turns, whose head waits in the junction for a gap
  in the oncoming traffic: the nearest car of SUMO's own traffic ahead in the
  ego's lane is followed through SUMO for the episode's length while the ego
  stands (a car behind does not hold up the ones ahead); where it is at the
  end, less a car length and `FOLLOW_GAP`, bounds where a follower can be.
  The scenario's scripted queue is passed over: it moves off as the ego
  comes near, and then stands behind the same car.
An episode is blocked when either bound falls short of the exit (a slow-leader
episode is checked for both: its leader, and the queue it may stand behind).
Each episode is read from its own seeded reset (a seed fixes the episode), no
policy drives.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..core.constraints import VEHICLE_LENGTH
from ..core.paths import get_path
from ..world.sumo_world import is_flow_vehicle
from .env import IntersectionEnv
from .suites import SuiteEpisode

FOLLOW_GAP = 2.0  # m between the follower's front and the leader's rear
STAND = np.array([0.0, -1.0])  # full braking: the ego stands where it starts


def _arc(path, x: float, y: float) -> float:
    return float(path.s[np.argmin(np.hypot(path.points[:, 0] - x, path.points[:, 1] - y))])


def _ahead_in_lane(env: IntersectionEnv, keep: Callable[[str], bool]) -> list[tuple[float, str]]:
    """(distance ahead along the ego's heading, id) of the vehicles `keep` takes within 1.5 m of the ego's lane
    centre."""
    x, y, phi = (float(env.state[k]) for k in (3, 4, 5))
    out = []
    for v in env.world.vehicles():
        along = (v.x - x) * np.cos(phi) + (v.y - y) * np.sin(phi)
        across = -(v.x - x) * np.sin(phi) + (v.y - y) * np.cos(phi)
        if keep(v.id) and along > 0 and abs(across) < 1.5:
            out.append((float(along), v.id))
    return sorted(out)


def _record(ep: SuiteEpisode) -> dict:
    return {"index": ep.index, "scenario": ep.scenario, "route": "_".join(map(str, ep.route)), "flow_vph": ep.flow_vph}


def slow_leader_reach(env: IntersectionEnv, ep: SuiteEpisode) -> dict:
    """The follower's bound behind the episode's slow leader (none where the ego starts too near for one)."""
    _, info = env.reset(seed=ep.seed, options=ep.options)
    leaders = _ahead_in_lane(env, lambda vid: vid.startswith("leader."))
    record = _record(ep)
    if info["slow_leader"] is None or not leaders:
        return record | {"followed": None, "blocked": False}
    path = get_path(*ep.route)
    ego_s = _arc(path, float(env.state[3]), float(env.state[4]))
    horizon = env.config.max_steps * 0.1
    best = ego_s + leaders[0][0] + info["slow_leader"] * horizon - VEHICLE_LENGTH - FOLLOW_GAP
    return record | {
        "followed": "slow_leader",
        "leader_v": info["slow_leader"],
        "needs_m": round(env.reached_s - ego_s, 1),
        "follower_can_m": round(best - ego_s, 1),
        "blocked": bool(best < env.reached_s),
    }


def queue_reach(env: IntersectionEnv, ep: SuiteEpisode) -> dict:
    """The follower's bound behind the nearest car of SUMO's traffic ahead, followed while the ego stands."""
    env.reset(seed=ep.seed, options=ep.options)
    record = _record(ep)
    ahead = _ahead_in_lane(env, is_flow_vehicle)
    if not ahead:
        return record | {"followed": None, "blocked": False}
    path = get_path(*ep.route)
    ego_s = _arc(path, float(env.state[3]), float(env.state[4]))
    start_m, leader_id = ahead[0]
    leader_s = ego_s + start_m
    for _ in range(env.config.max_steps):
        _, _, term, trunc, _ = env.step(STAND)
        leader = next((v for v in env.world.vehicles() if v.id == leader_id), None)
        if leader is None:  # it left the network past the exit
            return record | {"followed": "car_ahead", "leader_start_m": round(start_m, 1), "blocked": False}
        leader_s = _arc(path, leader.x, leader.y)
        if term or trunc:
            break
    best = leader_s - VEHICLE_LENGTH - FOLLOW_GAP
    return record | {
        "followed": "car_ahead",
        "leader_start_m": round(start_m, 1),
        "needs_m": round(env.reached_s - ego_s, 1),
        "follower_can_m": round(best - ego_s, 1),
        "blocked": bool(best < env.reached_s),
    }


def episode_reach(env: IntersectionEnv, ep: SuiteEpisode) -> dict:
    """Blocked if any bound falls short: a slow leader's, and in every episode the car of SUMO's traffic ahead."""
    if ep.scenario == "slow_leader":
        record = slow_leader_reach(env, ep)
        if record["blocked"]:
            return record
    return queue_reach(env, ep)  # a slow-leader episode may have none (the ego starts too near) or a queue beyond it
