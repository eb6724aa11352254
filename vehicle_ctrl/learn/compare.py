"""The comparison's report, from a study's files alone: the same files give the same report, byte for byte.

Reads STUDY/<algo>/seed<N>/{config.json, metrics.jsonl, test.json} (`study.py`) and writes the report (markdown)
with two figures: violation and return against environment interactions, mean and range over seeds.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .export import ALGORITHM_NAMES  # noqa: E402

ORDER = ("ada-gcbf", "gcbf", "mbpo", "cpo")  # the paper's table order
# The paper's Table II (2 M interactions) and its headline figures.
PAPER = {
    "ada-gcbf": {"violation": 0.169, "return": -1.052},
    "gcbf": {"violation": 0.374, "return": -0.769},
    "mbpo": {"violation": 0.493, "return": -0.785},
    "cpo": {"violation": 0.646, "return": -0.735},
}
PAPER_TARGETS = {"ada_vs_cpo": 73.8, "gcbf_vs_mbpo": 24.1, "mbpo_over_gcbf_interactions": 3.36}
# Return thresholds, fixed before any study run. Our reward is -0.01 x the tracking cost per step; a car that stands
# still for a whole 200-step episode pays 0.05 (8 m/s)^2 per step, -6.4 in all. The thresholds are a half, a quarter
# and a sixth of that: waiting half the episode, a quarter of it, and a drive that reaches the exit with little
# waiting. (The paper's -20, -10, -5 are on its own scale.)
STAND_STILL_RETURN = -6.4
THRESHOLDS = (STAND_STILL_RETURN / 2, STAND_STILL_RETURN / 4, STAND_STILL_RETURN / 6)
WHY_NOTE = "decisions/comparison.md"  # the argument for each difference, relative to the report
FINAL_SHARE = 0.1  # "final" training figures: the mean over the last tenth of the updates


def _flat(config: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in config.items():
        out.update(_flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {prefix + key: value})
    return out


def differing_settings(configs: list[dict]) -> list[str]:
    """The settings in which one algorithm's runs differ, the seed aside. A setting only some config.json files
    hold is an option added after the others ran (at its default then), not a difference."""
    flat = [_flat(c) for c in configs]
    shared = set.intersection(*(set(f) for f in flat)) - {"seed", "deviations_from_paper"}
    return sorted(k for k in shared if len({json.dumps(f[k]) for f in flat}) > 1)


def read_study(study: Path) -> dict[str, list[dict]]:
    """{algo: [run, ...]} in seed order; a run is {seed, config, metrics, test}. Only finished runs (test.json).
    An algorithm's seeds must share their set-up: the report averages them update by update."""
    out: dict[str, list[dict]] = {}
    for algo in ORDER:
        runs = []
        for folder in sorted((study / algo).glob("seed*"), key=lambda p: int(p.name[4:])):
            if not (folder / "test.json").exists():
                continue
            metrics = [json.loads(x) for x in (folder / "metrics.jsonl").read_text().splitlines() if x.strip()]
            runs.append(
                {
                    "seed": int(folder.name[4:]),
                    "config": json.loads((folder / "config.json").read_text()),
                    "metrics": metrics,
                    "test": json.loads((folder / "test.json").read_text()),
                }
            )
        if not runs:
            continue
        differ = differing_settings([run["config"] for run in runs])
        if differ:
            raise ValueError(f"{study / algo}: its seeds' config.json differ in {', '.join(differ)}")
        out[algo] = runs
    return out


def _smooth(y: np.ndarray, k: int = 5) -> np.ndarray:
    if len(y) < k:
        return y
    return np.convolve(np.pad(y, (k // 2, k - 1 - k // 2), mode="edge"), np.ones(k) / k, mode="valid")


def curves(runs: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """(interactions [n], values [seeds, n]) over the updates every seed has, updates without the key dropped."""
    series = [[(m["env_steps"], m[key]) for m in run["metrics"] if m.get(key) is not None] for run in runs]
    n = min(len(s) for s in series)
    return np.array([x for x, _ in series[0][:n]], dtype=float), np.array([[y for _, y in s[:n]] for s in series])


def steps_to(x: np.ndarray, y: np.ndarray, threshold: float) -> float | None:
    """The first interaction count where the smoothed curve reaches the threshold (returns are negative)."""
    hit = np.flatnonzero(_smooth(y) >= threshold)
    return float(x[hit[0]]) if len(hit) else None


def _mean_std(values: list[float], fmt: str = "{:.3f}") -> str:
    return fmt.format(np.mean(values)) + (" ± " + fmt.format(np.std(values)) if len(values) > 1 else "")


def plot_window(runs: list[dict]) -> int:
    """Updates an algorithm's plotted curve is averaged over: a 40th of its run, so that a 2 M run's curve is legible
    and spans as many interactions as the others' whatever its interactions per update."""
    return max(5, len(curves(runs, "ep_return")[0]) // 40)


def _plot(study: dict[str, list[dict]], key: str, ylabel: str, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 4))
    for algo, runs in study.items():
        x, ys = curves(runs, key)
        k = plot_window(runs)
        seeds = f"{len(runs)} seed{'s' if len(runs) > 1 else ''}"
        ax.plot(x, _smooth(ys.mean(0), k), label=f"{ALGORITHM_NAMES[algo]} ({seeds})")
        if len(runs) > 1:
            ax.fill_between(x, _smooth(ys.min(0), k), _smooth(ys.max(0), k), alpha=0.2)
    ax.set_xlabel("environment interactions")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": None})  # no version stamp: the same files, the same bytes
    plt.close(fig)


def _change(ours: float, base: float) -> float:
    return 100.0 * (1.0 - ours / base) if base > 0 else 0.0


def _violation_per_step(m: dict) -> float | None:
    return m["ep_violation"] / m["ep_length"] if m.get("ep_length") else None


def _constraint_violated(m: dict) -> float | None:
    """1 where the update began with its batch violating the constraint (the step's case 0 or 1), 0 where not."""
    return float(m["case"] <= 1) if m.get("case", -1) >= 0 else None


def _training_mean(runs: list[dict], figure: Callable[[dict], float | None], fmt: str) -> str:
    """Mean over seeds (± std) of a per-update figure's mean over the run's updates that have it (an update in which
    no episode ended has none); "-" where a run's metrics do not hold it."""
    values = [[y for m in run["metrics"] if (y := figure(m)) is not None] for run in runs]
    return _mean_std([float(np.mean(v)) for v in values], fmt) if all(values) else "-"


def episode_end_lines(study: dict[str, list[dict]]) -> list[str]:
    """How episodes end in training and on the test suite: the violation is a sum over an episode, so a policy whose
    episodes end early, off the road, collects less of it than one that drives on through the traffic."""
    lines = [
        "",
        "## How the episodes end",
        "",
        "Training: mean over seeds (± std) of the mean over all updates. An update with the constraint violated began"
        " with its batch outside the constraint (the step's case 0 or 1: it must trade return for the constraint)."
        " The violation is summed over an episode, so it depends on how long the episodes last; per step: the"
        " episode violation over the episode length. Test: the shares of the test suite's episodes, mean over seeds.",
        "",
        "| algorithm | updates with the constraint violated | episode length (steps) | violation per step | collided |"
        " left the road | reached | test collided | test off road | test timeouts | test reached |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for algo, runs in study.items():
        tests = [run["test"] for run in runs]
        shares = " | ".join(
            f"{np.mean([t[k] / t['episodes'] for t in tests]):.1%}"
            for k in ("collided", "off_road", "timeouts", "reached")
        )
        training = " | ".join(
            _training_mean(runs, figure, fmt)
            for figure, fmt in (
                (_constraint_violated, "{:.1%}"),
                (lambda m: m.get("ep_length"), "{:.0f}"),
                (_violation_per_step, "{:.4f}"),
                (lambda m: m.get("collision_rate"), "{:.1%}"),
                (lambda m: m.get("left_road_rate"), "{:.1%}"),
                (lambda m: m.get("success_rate"), "{:.1%}"),
            )
        )
        lines.append(f"| {ALGORITHM_NAMES[algo]} | {training} | {shares} |")
    return lines


def against_baseline_lines(during: dict[str, float]) -> list[str]:
    """Each GCBF variant's violation during training against its baseline's, beside the paper's figure."""
    lines = ["", "## Violation during training against the baselines", ""]
    for ours, base, target in (("ada-gcbf", "cpo", "ada_vs_cpo"), ("gcbf", "mbpo", "gcbf_vs_mbpo")):
        if ours in during and base in during:
            change = _change(during[ours], during[base])
            lines.append(
                f"- {ALGORITHM_NAMES[ours]} against {ALGORITHM_NAMES[base]}: {abs(change):.1f} % "
                f"{'lower' if change >= 0 else 'higher'} (the paper: {PAPER_TARGETS[target]} % lower; "
                f"{'met' if change >= PAPER_TARGETS[target] else 'not met'})"
            )
    return lines


def report_lines(study: dict[str, list[dict]], figures: str) -> list[str]:
    steps = sorted({run["config"]["steps"] for runs in study.values() for run in runs})
    seeds = sorted({run["seed"] for runs in study.values() for run in runs})
    lines = [
        "# The comparison: GCBF-MBPO, adaptive-alpha GCBF-MBPO, MBPO, CPO",
        "",
        "Generated from the study's files by `vehicle-ctrl compare --report-only --runs STUDY`; `vehicle-ctrl compare"
        " --steps N --seeds ...` runs what is missing first (`--ray [ADDRESS]` on a Ray cluster).",
        "",
        f"Interactions per run: {', '.join(f'{s:,}' for s in steps)} (the paper: 2,000,000); seeds: "
        f"{', '.join(map(str, seeds))}. Each run's departures from the paper are listed in its config.json.",
        "",
        "## Table II columns",
        "",
        "Training: mean over seeds (± std) of the mean over all updates (violation during training) and of the last "
        f"{FINAL_SHARE:.0%} of updates (final). Test: the final policy of each seed on the test suite, alone.",
        "",
        "| algorithm | seeds | violation during training | final violation | final return | test collided | "
        "test reached | test violation | paper violation | paper return |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    during: dict[str, float] = {}
    for algo, runs in study.items():
        _, viol = curves(runs, "ep_violation")
        _, ret = curves(runs, "ep_return")
        tail = max(1, int(round(viol.shape[1] * FINAL_SHARE)))
        during[algo] = float(viol.mean())
        tests = [run["test"] for run in runs]
        lines.append(
            f"| {ALGORITHM_NAMES[algo]} | {len(runs)} | {_mean_std(list(viol.mean(1)))} | "
            f"{_mean_std(list(viol[:, -tail:].mean(1)))} | {_mean_std(list(ret[:, -tail:].mean(1)))} | "
            f"{_mean_std([t['collided'] / t['episodes'] for t in tests], '{:.1%}')} | "
            f"{_mean_std([t['reached'] / t['episodes'] for t in tests], '{:.1%}')} | "
            f"{_mean_std([t['ep_violation'] for t in tests])} | {PAPER[algo]['violation']} | {PAPER[algo]['return']} |"
        )
    lines += episode_end_lines(study)
    lines += against_baseline_lines(during)
    lines += [
        "",
        "## Sample efficiency: interactions to reach a return",
        "",
        f"Thresholds fixed before the runs: {', '.join(f'{t:.2f}' for t in THRESHOLDS)}, a half, a quarter and a sixth"
        f" of what standing still for a whole episode costs ({STAND_STILL_RETURN}). The curve is the mean over seeds,"
        " smoothed over 5 updates.",
        "",
        "| algorithm | " + " | ".join(f"return >= {t:.2f}" for t in THRESHOLDS) + " |",
        "|---|" + "---|" * len(THRESHOLDS),
    ]
    reach: dict[str, list[float | None]] = {}
    for algo, runs in study.items():
        x, ret = curves(runs, "ep_return")
        reach[algo] = [steps_to(x, ret.mean(0), t) for t in THRESHOLDS]
        cells = " | ".join(f"{c:,.0f}" if c is not None else "not reached" for c in reach[algo])
        lines.append(f"| {ALGORITHM_NAMES[algo]} | {cells} |")
    if "gcbf" in reach and "mbpo" in reach:
        ratios = [m / g for m, g in zip(reach["mbpo"], reach["gcbf"]) if m is not None and g]
        mean_ratio = f"{np.mean(ratios):.2f}" if ratios else "not defined (a threshold neither reached)"
        lines += [
            "",
            f"MBPO's interactions over GCBF-MBPO's, over the thresholds both reach: {mean_ratio} "
            f"(the paper: {PAPER_TARGETS['mbpo_over_gcbf_interactions']}; "
            f"{'met' if ratios and np.mean(ratios) >= PAPER_TARGETS['mbpo_over_gcbf_interactions'] else 'not met'}).",
        ]
    lines += ["", f"Why ours differ from the paper, with the evidence: [{WHY_NOTE}]({WHY_NOTE})."]
    lines += [
        "",
        "## Curves",
        "",
        "The mean over seeds, smoothed over a fortieth of each algorithm's updates ("
        + ", ".join(f"{ALGORITHM_NAMES[algo]} {plot_window(runs)}" for algo, runs in study.items())
        + "); the band: the lowest to the highest seed.",
        "",
        f"![violation]({figures}/study_violation.png)",
        "",
        f"![return]({figures}/study_return.png)",
        "",
    ]
    return lines


def write_report(study_dir: Path, report: Path) -> None:
    study = read_study(study_dir)
    if not study:
        raise ValueError(f"{study_dir}: no finished run (STUDY/<algo>/seed<N>/test.json)")
    figures = report.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    _plot(study, "ep_violation", "episode violation (sum of [2.5^2 - d^2]^+)", figures / "study_violation.png")
    _plot(study, "ep_return", "episode return", figures / "study_return.png")
    report.write_text("\n".join(report_lines(study, "figures")) + "\n")
