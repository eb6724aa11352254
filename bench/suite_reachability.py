"""How many slow-leader episodes of a suite a car that never overtakes can reach within the time limit (JSON).

For each episode with a slow leader: the leader's start ahead of the ego on
the same lane and its speed give the farthest a follower's centre can be at
the time limit (2 m behind the leader's rear, the leader at its capped speed
throughout: an upper bound, since the leader also yields and brakes), against
the arc length the ego needs to reach its exit. Reads the suite's episodes
through the environment (SUMO), no policy.

    .venv/bin/python -m bench.suite_reachability [--suite validation]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from vehicle_ctrl.core.constraints import VEHICLE_LENGTH
from vehicle_ctrl.core.paths import get_path
from vehicle_ctrl.learn.env import IntersectionEnv
from vehicle_ctrl.learn.suites import SUITE_ENV, SUITE_VERSION, suite_episodes

from ._common import emit

FOLLOW_GAP = 2.0  # m between the follower's front and the leader's rear


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="validation")
    args = ap.parse_args()
    env = IntersectionEnv(dataclasses.replace(SUITE_ENV, kernels="trace"))
    episodes = []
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
    )


if __name__ == "__main__":
    main()
