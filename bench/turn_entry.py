"""How fast a policy enters the junction before a turn, and how hard it then brakes in it.

Behind the monitor the distilled policies lose their reach in right turns (docs/decisions/distillation.md): they
come into the junction faster than the shipped policy and brake hard in the turn with the steering at its limit,
where the monitor's predicted stop runs into the road edge or beside a car in the next lane. This drives the
validation suite's reachable episodes of one movement alone (no monitor; real SUMO) and reports per episode the ego's
speed at its first step inside the junction square and its hardest commanded deceleration from there until it is
within 2 m of the junction's centre line across its approach (y > -2 m; the ego comes from the south).

    .venv/bin/python -m bench.turn_entry --policy models/gcbf_mbpo [--movement right]
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np
import torch

from vehicle_ctrl.core.action import SIM_ACTION_SCALING
from vehicle_ctrl.core.geometry import JUNCTION_HALF, MOVEMENTS
from vehicle_ctrl.core.paths import TARGET_SPEED
from vehicle_ctrl.learn.env import IntersectionEnv
from vehicle_ctrl.learn.evaluate import policy_from
from vehicle_ctrl.learn.suites import SUITE_ENV, SuiteEpisode, suite_episodes

from ._common import emit

TURN_DONE_Y = -2.0  # m: past the middle of the junction the turn's braking is over
MAX_STEPS = 450


@torch.no_grad()
def entries(act: Callable[[torch.Tensor], torch.Tensor], episodes: list[SuiteEpisode]) -> list[dict]:
    """Per episode: the speed at the first step inside the junction and the hardest acceleration after it."""
    env = IntersectionEnv(SUITE_ENV)
    rows = []
    try:
        for episode in episodes:
            obs, _ = env.reset(seed=episode.seed, options=episode.options)
            entry_v, hardest = None, 0.0
            for _ in range(MAX_STEPS):
                action = act(torch.from_numpy(obs).unsqueeze(0))[0]
                accel = SIM_ACTION_SCALING.to_physical(action.double()).tolist()[1]
                if entry_v is None and env.state[4] >= -JUNCTION_HALF:
                    entry_v = float(env.state[0])
                if entry_v is not None:
                    hardest = min(hardest, accel)
                obs, _, terminated, truncated, _ = env.step(action.numpy())
                if terminated or truncated or env.state[4] > TURN_DONE_Y:
                    break
            if entry_v is not None:
                rows.append(
                    {
                        "index": episode.index,
                        "route": f"{episode.route[0]}_{episode.route[1]}",
                        "entry_v": round(entry_v, 2),
                        "hardest_accel": round(hardest, 2),
                    }
                )
    finally:
        env.close()
    return rows


def summary(rows: list[dict]) -> dict:
    entry = np.array([r["entry_v"] for r in rows])
    hardest = np.array([r["hardest_accel"] for r in rows])
    return {
        "episodes": len(rows),
        "entry_v_median": round(float(np.median(entry)), 2),
        "entered_above_target": int(np.sum(entry > TARGET_SPEED)),
        "hardest_accel_median": round(float(np.median(hardest)), 2),
        "braked_harder_than_2": int(np.sum(hardest < -2.0)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", default="models/gcbf_mbpo", help="an exported policy or a checkpoint")
    ap.add_argument("--movement", default="right", choices=MOVEMENTS)
    args = ap.parse_args()
    torch.set_num_threads(1)
    act, name = policy_from(args.policy)
    episodes = [e for e in suite_episodes("validation") if not e.blocked and e.route[0] == args.movement]
    rows = entries(act, episodes)
    emit(
        {
            "benchmark": "turn_entry",
            "policy": name,
            "suite": "validation",
            "movement": args.movement,
            **summary(rows),
            "per_episode": rows,
        }
    )


if __name__ == "__main__":
    main()
