"""The speed a policy holds on an empty approach: where its acceleration changes sign as the ego's speed is swept.

The suites give a reachable episode 20 s, about 6 m/s on average from a standing start (docs/evaluation.md), so a
policy that holds a lower speed where nothing is there loses episodes to the time limit. From validation episode 118
(straight_2, no traffic; real SUMO) the default policy drives STEPS steps; at that state the ego's speed in the
observation (and its speed error to the target, consistently) is swept, and for each policy the benchmark reports the
acceleration per speed and the cruise speed: the first speed of the sweep where it asks to brake, interpolated
(none: it accelerates at every speed of the sweep).

    .venv/bin/python -m bench.cruise_speed --policies models/gcbf_mbpo runs/dg/snapshots/ckpt_60000.pt
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np
import torch

from vehicle_ctrl.core.action import SIM_ACTION_SCALING
from vehicle_ctrl.core.observation import OBS_LAYOUT
from vehicle_ctrl.learn.env import IntersectionEnv
from vehicle_ctrl.learn.evaluate import policy_from
from vehicle_ctrl.learn.suites import SUITE_ENV, suite_episodes

from ._common import emit

EPISODE = 118  # validation: straight_2, an empty road, a standing start 115 m before the exit
FIELDS = [f.name for f in OBS_LAYOUT]
SPEED, SPEED_ERROR = FIELDS.index("ego_v_x"), FIELDS.index("track_speed_error")


def empty_approach(drive: Callable, steps: int, index: int = EPISODE) -> tuple[np.ndarray, float]:
    """The observation after `drive` has driven `steps` steps of the episode, and the ego's speed there."""
    ep = suite_episodes("validation")[index]
    env = IntersectionEnv(SUITE_ENV)
    try:
        obs, _ = env.reset(seed=ep.seed, options=ep.options)
        with torch.no_grad():
            for _ in range(steps):
                obs, *_ = env.step(drive(torch.from_numpy(obs).unsqueeze(0))[0].numpy())
        return obs, float(env.state[0])
    finally:
        env.close()


def sweep(policy: Callable, obs: np.ndarray, speed: float, speeds: np.ndarray) -> dict:
    """The policy's acceleration (m/s^2) at each swept speed, and where it first turns to braking."""
    rows = np.repeat(obs[None, :], len(speeds), axis=0)
    scale = OBS_LAYOUT[SPEED].scale
    rows[:, SPEED] = speeds * scale
    rows[:, SPEED_ERROR] = obs[SPEED_ERROR] + (speeds - speed) * OBS_LAYOUT[SPEED_ERROR].scale
    with torch.no_grad():
        accel = SIM_ACTION_SCALING.to_physical(policy(torch.from_numpy(rows)).double())[:, 1].numpy()
    braking = np.flatnonzero(accel < 0.0)
    cruise = None
    if len(braking) and braking[0] > 0:
        i = braking[0]
        cruise = float(speeds[i - 1] + (speeds[i] - speeds[i - 1]) * accel[i - 1] / (accel[i - 1] - accel[i]))
    elif len(braking):
        cruise = float(speeds[0])
    return {"accel": [round(float(a), 3) for a in accel], "cruise_speed": cruise}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policies", nargs="+", default=["models/gcbf_mbpo"], help="exported policies or checkpoints")
    ap.add_argument("--drive", default="models/gcbf_mbpo", help="the policy that drives to the measured state")
    ap.add_argument(
        "--steps", type=int, default=60, help="steps driven before the sweep (60: 40 m before the junction)"
    )
    args = ap.parse_args()
    obs, speed = empty_approach(policy_from(args.drive)[0], args.steps)
    speeds = np.arange(2.0, 10.01, 0.5)
    results = {name: sweep(policy_from(name)[0], obs, speed, speeds) for name in args.policies}
    emit(
        {
            "benchmark": "cruise_speed",
            "episode": EPISODE,
            "drive": args.drive,
            "steps": args.steps,
            "speed_at_state": round(speed, 3),
            "speeds": speeds.tolist(),
            "policies": results,
        }
    )


if __name__ == "__main__":
    main()
