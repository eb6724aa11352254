"""`vehicle-ctrl demo`: the nine typical cases with the default policy and the monitor (the paper's Table III and
more)."""

from __future__ import annotations

import json
from pathlib import Path

from tqdm import tqdm

from ..policy.format import LoadedPolicy
from ..world.cases import case_names, load_case
from .case_run import run_case

COLUMNS = ("case", "outcome", "min_distance_m", "violation", "monitor_interventions", "fallbacks", "behaviors")


def table(rows: list[dict]) -> str:
    head = f"{'case':<11} {'outcome':<14} {'min dist m':>10} {'violation':>10} {'interv.':>8} {'fallb.':>6}  behaviours"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['case']:<11} {r['outcome']:<14} {r['min_distance_m']:>10.2f} {r['violation']:>10.3f} "
            f"{r['monitor_interventions']:>8} {r['fallbacks']:>6}  {', '.join(r['behaviors']) or '-'}"
        )
    return "\n".join(lines)


def run_demo(policy: LoadedPolicy, out: Path, monitor: bool = True) -> int:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in tqdm(case_names(), desc="typical cases", unit="case"):
        rows.append(run_case(load_case(name), policy, monitor=monitor, out=out / name))
    text = table(rows)
    print(f"policy: {policy.metadata.name} ({policy.metadata.algorithm}), GCBF monitor {'on' if monitor else 'OFF'}")
    print(text)
    (out / "table.txt").write_text(text + "\n")
    (out / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    collided = [r["case"] for r in rows if r["outcome"] == "collision"]
    print(f"figures and recordings in {out}/<case>/; {len(rows) - len(collided)}/{len(rows)} cases without collision")
    return 1 if collided else 0
