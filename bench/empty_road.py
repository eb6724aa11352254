"""A policy on an empty road: each of the nine routes from 6 m/s, with the observation's padding where it is and moved.

Every empty observation slot holds a padding vehicle that stands still on
its group's approach, `core.observation.PAD_DISTANCE` from the centre. On an
empty road all eight slots are padding, so a policy that reads a standing
car there as a queue waits. This drives the nine routes with no traffic
(seeds 100-108) for each padding distance in --padding; a distance other
than the built one is a diagnosis only (every policy was trained with the
built one). Prints JSON: the outcomes per distance.

    .venv/bin/python -m bench.empty_road --policy models/gcbf_mbpo --padding 80 300
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

from vehicle_ctrl.core import observation
from vehicle_ctrl.learn.env import ROUTES, EnvConfig, IntersectionEnv
from vehicle_ctrl.learn.evaluate import policy_from, run_episode

from ._common import emit

REPO = Path(__file__).resolve().parents[1]


def drive_empty_road(policy: str, padding_m: float) -> list[dict]:
    """The nine routes on an empty road with the padding at `padding_m`, restored afterwards."""
    act, _ = policy_from(policy)
    built = observation.PAD_DISTANCE
    observation.PAD_DISTANCE = padding_m
    observation._selection.cache_clear()
    env = IntersectionEnv(EnvConfig(flow_vph=0.0, start_v=(6.0, 6.0), kernels="trace"))
    try:
        return [
            {"route": "_".join(map(str, route)), **run_episode(env, act, 100 + k, {"route": route})}
            for k, route in enumerate(ROUTES)
        ]
    finally:
        env.close()
        observation.PAD_DISTANCE = built
        observation._selection.cache_clear()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default=str(REPO / "models" / "gcbf_mbpo"), help="exported policy or checkpoint")
    ap.add_argument("--padding", type=float, nargs="+", default=[observation.PAD_DISTANCE], help="metres from centre")
    args = ap.parse_args()
    results = {}
    for pad in args.padding:
        drives = drive_empty_road(args.policy, pad)
        results[f"{pad:g}"] = {
            "outcomes": dict(collections.Counter(d["outcome"] for d in drives)),
            "per_route": {d["route"]: d["outcome"] for d in drives},
        }
    emit({"benchmark": "empty_road", "policy": args.policy, "built_padding_m": observation.PAD_DISTANCE, **results})


if __name__ == "__main__":
    main()
