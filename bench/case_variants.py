"""The nine typical cases, each from a grid of ego starts: how robust a policy and monitor are, beyond nine drives.

The nine cases are deterministic: one drive each, and a change to the
monitor or the policy that moves a decision by 0.1 s can turn an exit into a
fallback stop or back (docs/decisions/stops-and-links.md). This drives every case from
each ego start speed in --speeds and each shift of the start position in
--shifts (metres along the route; the scripted vehicles unchanged), with the
monitor on, and counts the outcomes. Prints JSON: counts over all drives,
per case, the drives that collided or left the road, and the closest
approaches. Some starts (8 m/s, 3 m nearer a slow leader) leave little
room to brake; they are in the grid as they are, not filtered.
`--release-after 0` latches the monitor's stop (the controller's default
ends it at standstill once the policy passes again); `--duration` overrides
each case's own.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
from pathlib import Path

from tqdm import tqdm

from vehicle_ctrl.harness.case_run import run_case
from vehicle_ctrl.policy.format import load_policy
from vehicle_ctrl.runtime.config import MonitorSection
from vehicle_ctrl.world.cases import case_names, load_case

from ._common import emit

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--policy", default=str(REPO / "models" / "gcbf_mbpo"), help="default: the shipped policy")
    ap.add_argument("--speeds", type=float, nargs="+", default=[4.0, 6.0, 8.0], help="ego start speeds, m/s")
    ap.add_argument(
        "--shifts", type=float, nargs="+", default=[-3.0, 0.0, 3.0], help="ego start shifts, m (+: nearer the junction)"
    )
    ap.add_argument("--cases", nargs="+", default=None, help="default: all nine")
    ap.add_argument("--no-monitor", action="store_true")
    ap.add_argument(
        "--release-after",
        type=int,
        default=MonitorSection.release_after,
        help="decisions of passing policy actions that end a monitor stop; 0: the stop is latched",
    )
    ap.add_argument("--duration", type=float, default=None, help="s per drive; default: each case's own")
    args = ap.parse_args()
    policy = load_policy(args.policy)
    drives = [(name, v, ds) for name in args.cases or case_names() for v in args.speeds for ds in args.shifts]
    total: collections.Counter[str] = collections.Counter()
    per_case: dict[str, collections.Counter[str]] = {}
    closest, failures = {}, {}
    for name, v, ds in tqdm(drives, unit="drive", desc="case variants"):
        case = load_case(name)
        case = dataclasses.replace(
            case,
            ego_v=v,
            ego_s=max(case.ego_s + ds, 0.0),  # ego_s: metres along the route
            duration=args.duration or case.duration,
        )
        s = run_case(
            case,
            policy,
            monitor=MonitorSection(enabled=not args.no_monitor, release_after=args.release_after),
            out=None,
        )
        total[s["outcome"]] += 1
        per_case.setdefault(name, collections.Counter())[s["outcome"]] += 1
        drive = f"{name}@{v:g}m/s{ds:+g}m"
        closest[drive] = s["min_distance_m"]
        if s["outcome"] in ("collision", "left_road"):
            failures[drive] = s["outcome"]
    worst = sorted(closest.items(), key=lambda kv: kv[1])[:5]
    emit(
        {
            "benchmark": "case_variants",
            "policy": policy.metadata.name,
            "monitor": "off" if args.no_monitor else "on",
            "release_after": args.release_after,
            "duration_s": args.duration or "per case",
            "drives": len(drives),
            "outcomes": dict(total),
            "per_case": {k: dict(c) for k, c in per_case.items()},
            "failures": failures,
            "closest_m": dict(worst),
        }
    )


if __name__ == "__main__":
    main()
