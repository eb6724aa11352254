"""The paper's comparison: the four algorithms, same environment budget and seeds, one report.

Writes runs to OUT/<algo>/seed<k>/ and the report (markdown) with PNG plots
of violation and return against environment interactions.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .evaluate import evaluate  # noqa: E402
from .export import ALGORITHM_NAMES  # noqa: E402
from .train import ALGORITHMS, TrainConfig, train  # noqa: E402

ORDER = ("ada-gcbf", "gcbf", "mbpo", "cpo")  # the paper's table order


def _metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def _smooth(y: np.ndarray, k: int = 5) -> np.ndarray:
    if len(y) < k:
        return y
    return np.convolve(np.pad(y, (k // 2, k - 1 - k // 2), mode="edge"), np.ones(k) / k, mode="valid")


def _curves(runs: dict[str, list[Path]], key: str):
    out = {}
    for algo, paths in runs.items():
        series = []
        for p in paths:
            m = [r for r in _metrics(p) if key in r]
            series.append((np.array([r["env_steps"] for r in m]), np.array([r[key] for r in m])))
        n = min(len(s[0]) for s in series)
        x = series[0][0][:n]
        ys = np.stack([s[1][:n] for s in series])
        out[algo] = (x, ys)
    return out


def _plot(curves: dict, ylabel: str, path: Path, title: str) -> None:
    fig, ax = plt.subplots(figsize=(7, 4))
    for algo in ORDER:
        if algo not in curves:
            continue
        x, ys = curves[algo]
        mean = _smooth(ys.mean(0))
        ax.plot(x, mean, label=ALGORITHM_NAMES[algo])
        if ys.shape[0] > 1:
            ax.fill_between(x, _smooth(ys.min(0)), _smooth(ys.max(0)), alpha=0.2)
    ax.set_xlabel("environment interactions")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _steps_to(x: np.ndarray, y: np.ndarray, threshold: float) -> float | None:
    """First interaction count where the smoothed curve reaches the threshold (returns are negative)."""
    hit = np.flatnonzero(_smooth(y) >= threshold)
    return float(x[hit[0]]) if len(hit) else None


def write_report(out: Path, report: Path, steps: int, seeds: list[int]) -> None:
    runs = {
        a: [out / a / f"seed{s}" for s in seeds if (out / a / f"seed{s}" / "metrics.jsonl").exists()]
        for a in ALGORITHMS
    }
    runs = {a: p for a, p in runs.items() if p}
    figdir = report.parent / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    viol, ret = _curves(runs, "ep_violation"), _curves(runs, "ep_return")
    _plot(
        viol,
        "avg episode violation (sum of [2.5^2 - d^2]^+)",
        figdir / "training_violation.png",
        "Constraint violation during training",
    )
    _plot(ret, "avg episode return", figdir / "training_return.png", "Episode return during training")
    final = {
        a: json.loads((out / a / "evaluation.json").read_text()) for a in runs if (out / a / "evaluation.json").exists()
    }
    wall = {a: sum(_metrics(p)[-1]["wall_s"] for p in paths) for a, paths in runs.items()}
    lines = [
        "# Training comparison: GCBF-MBPO, adaptive-alpha GCBF-MBPO, MBPO, CPO",
        "",
        f"Regenerate: `vehicle-ctrl compare --steps {steps} --seeds {' '.join(map(str, seeds))}` "
        f"(report only, from existing runs: add `--report-only`). Machine: {platform.platform()}, "
        f"{__import__('os').cpu_count()} CPUs, "
        f"date {time.strftime('%Y-%m-%d')}.",
        "",
        f"Budget: **{steps:,} environment interactions per run** (the paper uses 2,000,000), seeds {seeds}, "
        "2 environment worker processes, 1,000 interactions per policy update. The budget is what fits this 2-core "
        "machine next to "
        "the rest of the work; the numbers below are an early-training comparison, not a reproduction of the "
        "paper's converged table.",
        "",
        "## Table (the paper's Table II columns)",
        "",
        f"Training columns: mean over the last 20 % of iterations and over seeds. Evaluation columns: the final "
        f"deterministic policy "
        f"of seed {seeds[0]}, 18 episodes (two per route, random traffic, seed 1000).",
        "",
        "| algorithm | avg episode violation (training) | avg episode return (training) | violation during all "
        "training | eval violation | eval return | eval collision rate | eval success rate | wall time |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for algo in ORDER:
        if algo not in runs:
            continue
        x, yv = viol[algo]
        _, yr = ret[algo]
        tail = max(1, len(x) // 5)
        ev = final.get(algo, {})
        lines.append(
            f"| {ALGORITHM_NAMES[algo]} | {yv[:, -tail:].mean():.3f} | {yr[:, -tail:].mean():.3f} | {yv.mean():.3f} | "
            f"{ev.get('ep_violation', float('nan')):.3f} | {ev.get('ep_return', float('nan')):.3f} | "
            f"{ev.get('collision_rate', float('nan')):.2f} | {ev.get('success_rate', float('nan')):.2f} | "
            f"{wall[algo] / 60:.1f} min |"
        )
    lines += ["", "## Violation during training, relative to the baselines", ""]
    for algo in ("gcbf", "ada-gcbf"):
        if algo not in viol:
            continue
        for base in ("mbpo", "cpo"):
            if base in viol:
                a, b = viol[algo][1].mean(), viol[base][1].mean()
                change = 100 * (1 - a / b) if b > 0 else 0.0
                word = "lower" if change >= 0 else "higher"
                lines.append(
                    f"- {ALGORITHM_NAMES[algo]} vs {ALGORITHM_NAMES[base]}: {abs(change):.1f} % {word} mean "
                    f"episode violation over training"
                )
    thresholds = _thresholds(ret)
    lines += [
        "",
        "## Sample efficiency: interactions to reach return thresholds",
        "",
        "Thresholds: the paper's -20/-10/-5 are on its reward scale; ours (-0.01 x tracking cost per step, "
        "200-step episodes) "
        "start near the thresholds below, so we take three levels spread over the return range the runs actually cover "
        f"(the 25th, 50th and 75th percentile of all returns seen): {', '.join(f'{t:.2f}' for t in thresholds)}. "
        "Caveat: an episode that ends early in a collision collects less negative return, so return alone rewards "
        "short "
        "episodes; read it together with the violation columns.",
        "",
        "| algorithm | " + " | ".join(f"return >= {t:.2f}" for t in thresholds) + " |",
        "|---|" + "---|" * len(thresholds),
    ]
    for algo in ORDER:
        if algo in ret:
            x, y = ret[algo]
            cells = [_steps_to(x, y.mean(0), t) for t in thresholds]
            lines.append(
                f"| {ALGORITHM_NAMES[algo]} | "
                + " | ".join(f"{c:,.0f}" if c is not None else "not reached" for c in cells)
                + " |"
            )
    lines += [
        "",
        "## Curves",
        "",
        "![violation](figures/training_violation.png)",
        "",
        "![return](figures/training_return.png)",
        "",
        "The policy exported from these runs and shipped as the controller's default, with its nine-case results "
        "with and "
        "without the monitor: [shipped-policy.md](shipped-policy.md).",
        "",
    ]
    report.write_text("\n".join(lines) + "\n")


def _thresholds(ret: dict) -> list[float]:
    allv = np.concatenate([ys.ravel() for _, ys in ret.values()])
    return [float(np.percentile(allv, q)) for q in (25, 50, 75)]


def run_comparison(steps: int, seeds: list[int], out: Path, report: Path, report_only: bool = False) -> int:
    if not report_only:
        for algo in ORDER:
            for seed in seeds:
                run = out / algo / f"seed{seed}"
                done = (run / "metrics.jsonl").exists() and _metrics(run) and _metrics(run)[-1]["env_steps"] >= steps
                if not done:
                    train(TrainConfig(algo=algo, steps=steps, seed=seed), run, resume=(run / "checkpoint.pt").exists())
            (out / algo / "evaluation.json").write_text(
                json.dumps(evaluate(out / algo / f"seed{seeds[0]}" / "checkpoint.pt"), indent=2)
            )
    write_report(out, report, steps, seeds)
    print(f"report: {report}")
    return 0
