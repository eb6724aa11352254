"""Training cost per algorithm: environment steps/s while sampling and seconds per policy update.

Runs each algorithm for --iters iterations of 1,000 interactions (2 worker
processes) and reports medians over the iterations with their spread.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from vehicle_ctrl.learn.train import ALGORITHMS, TrainConfig, train

from ._common import emit, median_spread


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--iters", type=int, default=4)
    args = ap.parse_args()
    out = {"benchmark": "training", "steps_per_iter": 1000, "workers": 2, "algorithms": {}}
    for algo in ALGORITHMS:
        with tempfile.TemporaryDirectory() as tmp:
            train(TrainConfig(algo=algo, steps=1000 * args.iters, steps_per_iter=1000), Path(tmp), progress=False)
            rows = [json.loads(l) for l in (Path(tmp) / "metrics.jsonl").read_text().splitlines()][1:] or []
        out["algorithms"][algo] = {
            "sampling_steps_per_s": median_spread([1000 / r["sample_s"] for r in rows])["median"],
            "update_s": median_spread([r["update_s"] for r in rows]),
        }
    emit(out)


if __name__ == "__main__":
    main()
