"""Where the runtime monitor stops a policy on the validation suite, and what it stopped for.

Behind the monitor a latched stop ends a validation episode (docs/evaluation.md). This drives each chosen validation
episode behind the training shield (real SUMO), and at the decision that latched a stop reads the scene: the ego, the
constraint that kept the grid's best candidate from staying clear, the vehicle behind it (where it is in the ego's
frame, its heading and speed), and whether the paper's 0.3 s check alone (no braking tail) would have passed the
policy's action. Each stop gets a kind (`stop_kind`); docs/decisions/monitor.md has the table for two policies.

    .venv/bin/python -m bench.monitor_stops --policy models/gcbf_mbpo               # every episode, 4-8 min
    .venv/bin/python -m bench.monitor_stops --policy P --episodes 13 64 138
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections import Counter
from collections.abc import Callable, Iterable

import torch

from vehicle_ctrl.core.action import SIM_ACTION_SCALING
from vehicle_ctrl.core.geometry import rotate_xy
from vehicle_ctrl.core.observation import all_vehicles
from vehicle_ctrl.learn.env import IntersectionEnv
from vehicle_ctrl.learn.evaluate import policy_from
from vehicle_ctrl.learn.suites import SUITE_ENV, suite_episodes
from vehicle_ctrl.safety.monitor import PASSED, GcbfMonitor, MonitorConfig

from ._common import emit

NEXT_LANE_LATERAL = (1.5, 4.5)  # m to the side: a car in the lane beside the ego's (lanes are 3.75 m wide)
NEXT_LANE_AHEAD = 2.0  # m: level with the ego at most
NEXT_LANE_HEADING = 30.0  # degrees from the ego's heading at most


def stop_kind(stop: dict) -> str:
    """start | road | next lane (a car level or behind in the lane beside, heading the ego's way) | turning or
    crossing (any other vehicle)."""
    if stop["step"] == 1:
        return "start"
    if not stop["worst"].startswith("veh"):
        return "road"
    beside = NEXT_LANE_LATERAL[0] <= abs(stop["other_left_m"]) <= NEXT_LANE_LATERAL[1]
    if beside and stop["other_ahead_m"] <= NEXT_LANE_AHEAD and abs(stop["other_heading_deg"]) <= NEXT_LANE_HEADING:
        return "next lane"
    return "turning or crossing"


def scene_at_stop(monitor: GcbfMonitor, short: GcbfMonitor, ego: list[float], action, traffic) -> dict:
    """The scene of a latched stop: the grid's best clearance, what bounds it, and that vehicle in the ego's frame."""
    vehicles, routes = all_vehicles(traffic)
    ego_t, veh, rts = monitor.scene_inputs(ego, vehicles, routes)
    with torch.inference_mode():
        _, clear = monitor.margins(ego_t, monitor.grid, veh, rts, monitor.ego_route)
    hard = clear[:, : clear.shape[1] - monitor.soft_columns]
    best = int(hard.amax(dim=-1).argmin())
    worst = monitor.names[int(hard[best].argmax())]
    out = {
        "ego_v": round(ego[0], 2),
        "ego_xy": [round(ego[3], 1), round(ego[4], 1)],
        "best_clearance_m": round(float(hard[best].max()), 3),
        "worst": worst,
        "short_check": short.check(ego, action, vehicles, routes).verdict,
    }
    if worst.startswith("veh"):
        j = int(worst[3:].split("/")[0])
        other = veh[j]
        ahead, left = rotate_xy(float(other[0]) - ego[3], float(other[1]) - ego[4], -ego[5])
        heading = math.degrees(math.remainder(float(other[3]) - ego[5], 2 * math.pi))
        out.update(
            other_v=round(float(other[2]), 2),
            other_ahead_m=round(ahead, 1),
            other_left_m=round(left, 1),
            other_heading_deg=round(heading),
        )
    return out


@torch.no_grad()
def stops(act: Callable[[torch.Tensor], torch.Tensor], indices: Iterable[int]) -> list[dict]:
    """Drive each validation episode behind the shield; a record per episode that ends in a monitor stop."""
    episodes = suite_episodes("validation")
    env = IntersectionEnv(dataclasses.replace(SUITE_ENV, shield=True))
    short = GcbfMonitor(MonitorConfig(backup_horizon=0.0), scaling=SIM_ACTION_SCALING)
    out = []
    try:
        for index in indices:
            episode = episodes[index]
            obs, _ = env.reset(seed=episode.seed, options=episode.options)
            for step in range(1, env.config.max_steps + 1):
                state, traffic = env.state.tolist(), env.traffic
                action = act(torch.from_numpy(obs).unsqueeze(0))[0]
                obs, _, term, trunc, info = env.step(action.numpy())
                if info["outcome"] == "monitor_fallback":
                    physical = SIM_ACTION_SCALING.to_physical(action.double()).tolist()
                    record = {"index": index, "route": "_".join(map(str, episode.options["route"])), "step": step}
                    record |= {"scenario": episode.options["scenario"], "flow_vph": episode.options["flow_vph"]}
                    record |= scene_at_stop(env.shield.monitor, short, state, physical, traffic)
                    out.append(record | {"kind": stop_kind(record)})
                if term or trunc:
                    break
    finally:
        env.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", default="models/gcbf_mbpo", help="an exported policy or a checkpoint")
    ap.add_argument("--episodes", type=int, nargs="+", help="validation episode indices (default: all)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    act, name = policy_from(args.policy)
    indices = args.episodes if args.episodes else range(len(suite_episodes("validation")))
    found = stops(act, indices)
    kinds = Counter(s["kind"] for s in found)
    tail_only = Counter(s["kind"] for s in found if s["short_check"] == PASSED)
    emit(
        {
            "benchmark": "monitor_stops",
            "policy": name,
            "suite": "validation",
            "episodes": len(indices),
            "stops": len(found),
            "by_kind": dict(kinds),
            "passing_the_short_check_by_kind": dict(tail_only),
            "stops_found": found,
        }
    )


if __name__ == "__main__":
    main()
