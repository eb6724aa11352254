"""Which episodes of a suite a car that never overtakes can finish within the time limit (JSON).

The checks are `vehicle_ctrl.learn.reachability`'s; the blocked episodes they
find are the suite's `BLOCKED` list (`suites.py`), and `--check` says whether
the two agree. Reads the suite's episodes through the environment (SUMO), no
policy.

    .venv/bin/python -m bench.suite_reachability [--suite validation] [--check]
"""

from __future__ import annotations

import argparse
import dataclasses
from collections import Counter

from tqdm import tqdm

from vehicle_ctrl.learn.env import IntersectionEnv
from vehicle_ctrl.learn.reachability import episode_reach
from vehicle_ctrl.learn.suites import BLOCKED, SUITE_ENV, SUITE_VERSION, suite_episodes

from ._common import emit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", default="validation")
    ap.add_argument("--check", action="store_true", help="exit 1 unless the blocked episodes are the suite's list")
    args = ap.parse_args()
    env = IntersectionEnv(dataclasses.replace(SUITE_ENV, kernels="trace"))
    try:
        records = [episode_reach(env, ep) for ep in tqdm(suite_episodes(args.suite), unit="episode")]
    finally:
        env.close()
    blocked = [r["index"] for r in records if r["blocked"]]
    agrees = tuple(blocked) == BLOCKED[args.suite]
    emit(
        {
            "benchmark": "suite_reachability",
            "suite": args.suite,
            "suite_version": SUITE_VERSION,
            "suite_episodes": len(records),
            "blocked": len(blocked),
            "blocked_by": dict(Counter(r["followed"] for r in records if r["blocked"])),
            "blocked_by_scenario": dict(Counter(r["scenario"] for r in records if r["blocked"])),
            "blocked_indices": blocked,
            "agrees_with_suite": agrees,
            "episodes": records,
        }
    )
    if args.check and not agrees:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
