"""How many episodes of a suite a car that never overtakes can reach within the time limit (JSON).

Slow leaders: the leader's start ahead of the ego on the same lane and its
speed give the farthest a follower's centre can be at the time limit (2 m
behind the leader's rear, the leader at its capped speed throughout: an upper
bound, since the leader also yields and brakes), against the arc length the
ego needs to reach its exit. Left-turn queues (every other scenario of the
left turns): the nearest car ahead in the ego's lane at the start is followed
through SUMO for the episode's length while the ego stands (a car behind does
not hold up the ones ahead); where it is at the end, less a car length and
2 m, bounds where a follower can be. Reads the suite's episodes through the
environment (SUMO), no policy.

    .venv/bin/python -m bench.suite_reachability [--suite validation]
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

from vehicle_ctrl.core.constraints import VEHICLE_LENGTH
from vehicle_ctrl.core.paths import get_path
from vehicle_ctrl.learn.env import IntersectionEnv
from vehicle_ctrl.learn.suites import SUITE_ENV, SUITE_VERSION, suite_episodes

from ._common import emit

FOLLOW_GAP = 2.0  # m between the follower's front and the leader's rear


def _arc(path, x: float, y: float) -> float:
    return float(path.s[np.argmin(np.hypot(path.points[:, 0] - x, path.points[:, 1] - y))])


def queue_reach(env: IntersectionEnv, ep) -> dict:
    """A left turn: does the car ahead in the ego's lane get far enough in the episode for a follower to reach the
    exit?"""
    _, info = env.reset(seed=ep.seed, options={"route": ep.route, "scenario": ep.scenario})
    path, (x, y, phi) = get_path(*ep.route), (float(env.state[3]), float(env.state[4]), float(env.state[5]))
    ego_s = _arc(path, x, y)
    ahead = [
        (along, v)
        for v in env.world.vehicles()
        if (along := (v.x - x) * np.cos(phi) + (v.y - y) * np.sin(phi)) > 0
        and abs(-(v.x - x) * np.sin(phi) + (v.y - y) * np.cos(phi)) < 1.5
    ]
    record = {"index": ep.index, "scenario": ep.scenario, "route": "_".join(map(str, ep.route))}
    if not ahead:
        return record | {"queue": False}
    leader_id = min(ahead, key=lambda a: a[0])[1].id
    leader_s, left_world = ego_s + min(a[0] for a in ahead), False
    for _ in range(env.config.max_steps):
        _, _, term, trunc, _ = env.step(np.array([0.0, -1.0]))  # the ego stands
        leader = next((v for v in env.world.vehicles() if v.id == leader_id), None)
        if leader is None:
            left_world = True  # arrived past the exit
            break
        leader_s = _arc(path, leader.x, leader.y)
        if term or trunc:
            break
    best = math.inf if left_world else leader_s - VEHICLE_LENGTH - FOLLOW_GAP
    return record | {
        "queue": True,
        "leader_start_m": round(min(a[0] for a in ahead), 1),
        "needs_m": round(env.reached_s - ego_s, 1),
        "follower_can_m": None if left_world else round(best - ego_s, 1),
        "reachable": bool(best >= env.reached_s),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="validation")
    ap.add_argument(
        "--queues", action="store_true", help="also the left turns' queues (every scenario but slow leaders)"
    )
    args = ap.parse_args()
    env = IntersectionEnv(dataclasses.replace(SUITE_ENV, kernels="trace"))
    episodes, queues = [], []
    try:
        for ep in suite_episodes(args.suite):
            if ep.scenario != "slow_leader":
                continue
            _, info = env.reset(seed=ep.seed, options={"route": ep.route, "scenario": "slow_leader"})
            leaders = [v for v in env.world.vehicles() if v.id.startswith("leader")]
            if info["slow_leader"] is None or not leaders:
                episodes.append({"index": ep.index, "leader": False})
                continue
            path, (x, y) = get_path(*ep.route), (float(env.state[3]), float(env.state[4]))
            ego_s = float(path.s[np.argmin(np.hypot(path.points[:, 0] - x, path.points[:, 1] - y))])
            leader_s = ego_s + (leaders[0].y - y)  # same lane of the south approach, heading north
            horizon = env.config.max_steps * 0.1
            best = leader_s + info["slow_leader"] * horizon - VEHICLE_LENGTH - FOLLOW_GAP
            episodes.append(
                {
                    "index": ep.index,
                    "leader": True,
                    "leader_v": info["slow_leader"],
                    "needs_m": round(env.reached_s - ego_s, 1),
                    "follower_can_m": round(best - ego_s, 1),
                    "reachable": bool(best >= env.reached_s),
                }
            )
        if args.queues:  # after the slow leaders: an env's episodes depend on what it ran before (suites run in order)
            left = [e for e in suite_episodes(args.suite) if e.route[0] == "left" and e.scenario != "slow_leader"]
            queues = [queue_reach(env, ep) for ep in left]
    finally:
        env.close()
    with_leader = [e for e in episodes if e["leader"]]
    emit(
        {
            "benchmark": "suite_reachability",
            "suite": args.suite,
            "suite_version": SUITE_VERSION,
            "slow_leader_episodes": len(episodes),
            "with_a_leader": len(with_leader),
            "reachable_by_following": sum(e["reachable"] for e in with_leader),
            "suite_episodes": len(suite_episodes(args.suite)),
            "episodes": episodes,
        }
        | (
            {
                "left_turn_episodes": len(queues),
                "with_a_car_ahead": sum(q["queue"] for q in queues),
                "queue_reachable_by_following": sum(q.get("reachable", True) for q in queues),
                "queues": queues,
            }
            if args.queues
            else {}
        )
    )


if __name__ == "__main__":
    main()
