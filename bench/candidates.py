"""Every candidate policy of the run records against the shipping criterion, as a table and a figure.

The records under docs/runs hold each snapshot's validation results alone and behind the car's monitor. This judges
every snapshot that has both (the monitor's stops driven as the controller drives them) by the criterion of
docs/evaluation.md against the default's stored results, prints the parts as JSON and draws failures alone against
reach behind the monitor: where the candidates sit, and how far from the corner the criterion asks for.

    .venv/bin/python -m bench.candidates [--runs docs/runs] [--figure docs/figures/candidates.png]
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from vehicle_ctrl.learn.evaluate import suite_failures  # noqa: E402
from vehicle_ctrl.learn.shipping import check_result, judge  # noqa: E402

from ._common import emit  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_RESULTS = (
    REPO / "docs/bench/suite_shipped_validation.json",
    REPO / "docs/bench/suite_shipped_validation_monitor_released.json",
)
MONITOR_FILE = re.compile(r"validation_monitor(?:_released)?(?:_ckpt)?_?(\d*)\.json")


RECORD_DATE = re.compile(r"^\d{4}-\d{2}-\d{2}-")  # a run record's folder starts with the day it ran


def _checked(result: dict, monitor: bool, where: Path) -> dict | None:
    """The result if it is of today's suite (behind the monitor: stops released as the controller's), else None."""
    try:
        check_result(result, monitor=monitor, where=str(where))
    except ValueError:
        return None
    return result


def _alone_of(folder: Path, snapshot: str) -> dict | None:
    """The alone result of one snapshot (a run record) or of the folder's policy (a distilled student)."""
    path = folder / "validation.json"
    if not path.exists():
        return None
    stored = json.loads(path.read_text())
    result = stored.get("snapshots", {}).get(f"ckpt_{snapshot}") if snapshot else stored
    return None if result is None else _checked(result, False, path)


def candidate_pairs(runs: Path) -> list[tuple[str, dict, dict]]:
    """(name, alone, behind the monitor) for every snapshot with both results in the run records."""
    pairs = []
    for path in sorted(runs.glob("**/validation_monitor*.json")):
        match = MONITOR_FILE.fullmatch(path.name)
        monitor = _checked(json.loads(path.read_text()), True, path) if match else None
        alone = _alone_of(path.parent, match.group(1)) if monitor else None
        if alone is None:
            continue
        run = RECORD_DATE.sub("", path.parent.name)
        snapshot = int(match.group(1) or 0)
        pairs.append((run, snapshot, f"{run} at {snapshot:,}" if snapshot else run, alone, monitor))
    return [(name, alone, monitor) for _, _, name, alone, monitor in sorted(pairs, key=lambda p: p[:2])]


def _family(name: str) -> str:
    """Which side of the trade a candidate's lineage starts from, by its record's name."""
    return "student" if name.startswith("dg") else "update"


def plot(rows: list[dict], default: dict, out: Path) -> None:
    """Failures alone against reach behind the monitor; the criterion's corner shaded."""
    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    top = max([r["reached_behind_monitor"] for r in rows] + [default["reached_behind_monitor"]]) + 5
    ax.fill_between(
        [0, default["failures_alone"] - 0.5], default["reached_behind_monitor"], top, color="tab:green", alpha=0.12
    )
    for family, marker in (("student", "s"), ("update", "o")):
        for clean in (True, False):
            pick = [r for r in rows if _family(r["name"]) == family and (r["failures_behind_monitor"] <= 1) == clean]
            ax.scatter(
                [r["failures_alone"] for r in pick],
                [r["reached_behind_monitor"] for r in pick],
                marker=marker,
                facecolors="tab:blue" if clean else "none",
                edgecolors="tab:blue" if clean else "tab:red",
                label=f"{'students' if family == 'student' else 'updates'}, "
                f"{'<= 1' if clean else '>= 2'} failures behind the monitor",
            )
    ax.scatter([default["failures_alone"]], [default["reached_behind_monitor"]], marker="*", s=220, c="black")
    ax.annotate(
        "the default",
        (default["failures_alone"], default["reached_behind_monitor"]),
        xytext=(8, -4),
        textcoords="offset points",
    )
    for r in rows:
        if r["ships_on_validation"]:
            ax.annotate(
                r["name"],
                (r["failures_alone"], r["reached_behind_monitor"]),
                xytext=(-70, 8),
                textcoords="offset points",
                fontsize=8,
            )
    ax.set_ylim(min(r["reached_behind_monitor"] for r in rows) - 3, top)
    ax.set_xlabel("failures alone, validation (of 180)")
    ax.set_ylabel("reached of the reachable behind the monitor, validation (%)")
    ax.set_title("Candidates against the shipping criterion (shaded: parts 1 and 3)")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def verdict_row(name: str, verdict: dict) -> dict:
    """One candidate's figures and the parts of the criterion it meets."""
    parts = verdict["parts"]
    return {
        "name": name,
        "failures_alone": parts["fewer_failures_alone"]["candidate"],
        "light_reached_alone": parts["light_traffic_reached_alone"]["candidate"],
        "reached_behind_monitor": round(100 * parts["reached_rate_reachable_behind_monitor"]["candidate"], 1),
        "failures_behind_monitor": parts["failures_behind_monitor"]["candidate"],
        "parts_passed": [k for k, v in parts.items() if v["passed"]],
        "ships_on_validation": verdict["ships_on_validation"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=Path, default=REPO / "docs/runs")
    parser.add_argument("--figure", type=Path, default=REPO / "docs/figures/candidates.png")
    args = parser.parse_args()
    default = tuple(json.loads(p.read_text()) for p in DEFAULT_RESULTS)
    rows = [verdict_row(name, judge((alone, monitor), default)) for name, alone, monitor in candidate_pairs(args.runs)]
    summary = {
        "failures_alone": suite_failures(default[0]),
        "reached_behind_monitor": round(100 * default[1]["reached_rate_reachable"], 1),
        "failures_behind_monitor": suite_failures(default[1]),
    }
    plot(rows, summary, args.figure)
    emit({"benchmark": "candidates", "default": summary, "candidates": rows, "figure": str(args.figure)})


if __name__ == "__main__":
    main()
