"""Case-run speed: simulated seconds per wall second for the nine typical cases (in-process lock-step).

Prints JSON per case (outcome, simulated s, wall s, ratio) and the median
ratio over the cases; --runs repeats the set and reports medians with spread.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from vehicle_ctrl.harness.case_run import run_case
from vehicle_ctrl.policy.format import load_policy
from vehicle_ctrl.world.cases import case_names, load_case

from ._common import emit, median_spread

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", default=str(REPO / "models" / "gcbf_mbpo"), help="default: the shipped policy")
    ap.add_argument("--runs", type=int, default=2)
    args = ap.parse_args()
    policy = load_policy(args.policy)
    per_case: dict[str, list[float]] = {}
    outcome = {}
    for _ in range(args.runs):
        for name in case_names():
            s = run_case(load_case(name), policy, monitor=True, out=None)
            per_case.setdefault(name, []).append(s["duration_s"] / s["wall_s"])
            outcome[name] = (s["outcome"], s["duration_s"])
    cases = {
        n: {"outcome": outcome[n][0], "simulated_s": outcome[n][1], "sim_s_per_wall_s": median_spread(r)}
        for n, r in per_case.items()
    }
    emit(
        {
            "benchmark": "case_runs",
            "policy": policy.metadata.name,
            "monitor": "on",
            "cases": cases,
            "median_sim_s_per_wall_s": statistics.median(c["sim_s_per_wall_s"]["median"] for c in cases.values()),
        }
    )


if __name__ == "__main__":
    main()
