"""How a policy's acceleration behind a slow leader depends on the gap: the response a safe follower needs.

A follower must brake harder the nearer a slower leader is. On an empty road the learned policies drive into slow
leaders (docs/decisions/distillation.md); this measures the response behind it. From the start of validation episode
150 (straight_0, a leader at 2.19 m/s in the ego's lane, no other traffic; real SUMO) the leader is placed at each
centre gap of a grid ahead of the ego at each speed of a grid, and for each scene it reports the policy's
acceleration, the runtime monitor's verdict on it (and its replacement), and per speed the least-squares slope of the
acceleration over the gap (m/s^2 per m; > 0: it brakes harder the nearer the leader, as a follower must).

    .venv/bin/python -m bench.gap_response --policy models/gcbf_mbpo
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np
import torch

from vehicle_ctrl.core.action import SIM_ACTION_SCALING
from vehicle_ctrl.learn import model
from vehicle_ctrl.learn.env import IntersectionEnv, split_model_state
from vehicle_ctrl.learn.evaluate import policy_from
from vehicle_ctrl.learn.suites import SUITE_ENV, suite_episodes
from vehicle_ctrl.safety.monitor import GcbfMonitor, MonitorConfig

from ._common import emit

EPISODE = 150  # validation: straight_0, a slow leader on an empty road
GAPS = (4.0, 6.0, 8.0, 10.0, 12.0, 16.0, 20.0)  # m, centre to centre
SPEEDS = (3.0, 5.0, 8.0)  # m/s, the ego's


def scene(index: int = EPISODE) -> torch.Tensor:
    """The model state [55] (float64) at the start of validation episode `index`; its leader is relevant slot 0."""
    episode = suite_episodes("validation")[index]
    env = IntersectionEnv(SUITE_ENV)
    try:
        _, info = env.reset(seed=episode.seed, options=episode.options)
    finally:
        env.close()
    return torch.as_tensor(np.asarray(info["model_state"]), dtype=torch.float64)


def placed(ms: torch.Tensor, speed: float, gap: float) -> torch.Tensor:
    """`ms` with the ego at `speed` and the leader (slot 0) `gap` ahead of it along the ego's heading."""
    out = ms.clone()
    ego, _, veh, _ = split_model_state(out)  # views into out
    ego[0] = speed
    veh[0, 0] = ego[3] + gap * torch.cos(ego[5])
    veh[0, 1] = ego[4] + gap * torch.sin(ego[5])
    return out


@torch.no_grad()
def response(
    act: Callable[[torch.Tensor], torch.Tensor],
    ms: torch.Tensor,
    monitor: GcbfMonitor,
    speeds: tuple[float, ...] = SPEEDS,
    gaps: tuple[float, ...] = GAPS,
) -> dict:
    """Per speed: the policy's acceleration and the monitor's verdict at each gap, and the slope over the gaps."""
    out = {}
    for speed in speeds:
        rows = []
        for gap in gaps:
            s = placed(ms, speed, gap)
            ego, _, veh, routes = split_model_state(s)
            action = act(model.observe(s[None]).float())[0].double()
            steer, accel = SIM_ACTION_SCALING.to_physical(action).tolist()
            verdict = monitor.check(ego.tolist(), (steer, accel), veh[:1].numpy(), routes[:1].numpy())
            rows.append(
                {
                    "gap_m": gap,
                    "policy_accel": round(accel, 3),
                    "monitor": verdict.verdict,
                    "monitor_accel": round(verdict.action[1], 3),
                }
            )
        accels = np.array([r["policy_accel"] for r in rows])
        slope = float(np.polyfit(np.array(gaps), accels, 1)[0])
        out[f"{speed:g}"] = {"slope_per_m": round(slope, 4), "scenes": rows}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", default="models/gcbf_mbpo", help="an exported policy or a checkpoint")
    args = ap.parse_args()
    torch.set_num_threads(1)
    act, name = policy_from(args.policy)
    monitor = GcbfMonitor(MonitorConfig(backend="trace"), scaling=SIM_ACTION_SCALING)
    ms = scene()
    emit(
        {
            "benchmark": "gap_response",
            "policy": name,
            "episode": EPISODE,
            "leader_speed": round(float(split_model_state(ms)[2][0, 2]), 2),
            "by_ego_speed": response(act, ms, monitor),
        }
    )


if __name__ == "__main__":
    main()
