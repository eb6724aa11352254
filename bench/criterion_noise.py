"""How far the shipping criterion's validation figures move under a change too small to make another policy.

Copies of one policy, every network weight scaled by (1 + SCALE * N(0, 1)) with its own seed, each driven through the
validation suite alone and behind the monitor (stops released, as `evaluate --monitor`), beside the unchanged policy
through the same path. The spread of the copies is the resolution of the criterion (docs/evaluation.md, "Shipping a
new default"): two candidates whose figures differ by less are not told apart by it. Validation only: it measures
the suite, it chooses nothing.

    .venv/bin/python -m bench.criterion_noise --policy models/gcbf_mbpo --copies 4
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
from tqdm import tqdm

from vehicle_ctrl.learn.evaluate import evaluate_suite, suite_failures
from vehicle_ctrl.learn.export import import_policy
from vehicle_ctrl.learn.networks import GaussianPolicy
from vehicle_ctrl.learn.train import write_snapshot

from ._common import emit, median_spread


def policy_weights(path: str) -> dict[str, torch.Tensor]:
    """The policy's weights, from an exported policy (models/NAME) or a run's snapshot."""
    p = Path(path)
    if p.suffix == ".pt" and not p.with_suffix(".json").exists():
        return torch.load(p, weights_only=False)["learner"]["policy"]
    policy = GaussianPolicy()
    import_policy(path, policy)
    return policy.state_dict()


def perturbed(weights: dict[str, torch.Tensor], scale: float, seed: int) -> dict[str, torch.Tensor]:
    """The network's weights each scaled by (1 + scale * N(0, 1)); log_std (unused by the mean policy) kept."""
    gen = torch.Generator().manual_seed(seed)
    out = {}
    for name, w in weights.items():
        noise = torch.randn(w.shape, generator=gen, dtype=w.dtype) if name.startswith("net.") else None
        out[name] = w.clone() if noise is None else w * (1.0 + scale * noise)
    return out


def figures(alone: dict, monitor: dict) -> dict:
    """Parts 1 and 3 of the criterion (docs/evaluation.md), reach alone and stops, from two validation results."""
    return {
        "failures_alone": suite_failures(alone),
        "reached_rate_reachable_alone": alone["reached_rate_reachable"],
        "reached_rate_reachable_behind_monitor": monitor["reached_rate_reachable"],
        "failures_behind_monitor": suite_failures(monitor),
        "monitor_stops": monitor["monitor_stops"],
    }


def measure(weights: dict[str, torch.Tensor], folder: Path, name: str, limit: int | None) -> dict:
    path = folder / f"{name}.pt"
    write_snapshot(path, weights, {}, 0, 0, {})
    results = [evaluate_suite(path, "validation", monitor=m, progress=False, limit=limit) for m in (False, True)]
    return figures(*results)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", default="models/gcbf_mbpo", help="an exported policy or a run's snapshot")
    parser.add_argument("--copies", type=int, default=4)
    parser.add_argument("--scale", type=float, default=1e-3, help="relative size of the weight change")
    parser.add_argument("--seed", type=int, default=100, help="copy i draws its change with seed + i")
    parser.add_argument("--limit", type=int, help="the first N validation episodes only (a smoke run)")
    args = parser.parse_args()
    weights = policy_weights(args.policy)
    with tempfile.TemporaryDirectory() as tmp:
        base = measure(weights, Path(tmp), "base", args.limit)
        copies = [
            measure(perturbed(weights, args.scale, args.seed + i), Path(tmp), f"copy{i}", args.limit)
            for i in tqdm(range(args.copies), desc="copies", unit="copy")
        ]
    emit(
        {
            "benchmark": "criterion_noise",
            "policy": args.policy,
            "scale": args.scale,
            "seeds": [args.seed + i for i in range(args.copies)],
            "episodes": args.limit or "all",
            "unchanged": base,
            "copies": copies,
            "spread": {k: median_spread(v) for k in base if (v := [c[k] for c in copies if c[k] is not None])},
        }
    )


if __name__ == "__main__":
    main()
