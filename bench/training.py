"""Training speed per algorithm: interactions per second end to end, with and without `--overlap` (JSON).

Runs each algorithm for --iters iterations of as many interactions as its run
takes per update (`train.STEPS_PER_ITER`: 1,000, CPO 4,000; 2 worker
processes) as a run does them, once sampling then updating and once with the
next batch sampled during the update, side by side, and reports medians over
the iterations (the first left out: start-up): `interactions_per_s` from the
wall time between iterations, the wait for a batch (`sample_s`) and the
update (`update_s`). `sequential_one_core` holds the sequential run's update
to one thread: the baseline for what taking every core gains.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from vehicle_ctrl.learn import train as training
from vehicle_ctrl.learn.train import ALGORITHMS, STEPS_PER_ITER, TrainConfig, train

from ._common import emit, median_spread


def _measure(algo: str, iters: int, overlap: bool, one_core: bool = False) -> dict:
    per_update = STEPS_PER_ITER[algo]
    every_core = training.DEFAULT_THREADS
    with tempfile.TemporaryDirectory() as tmp:
        training.DEFAULT_THREADS = 1 if one_core else every_core
        try:
            train(TrainConfig(algo=algo, steps=per_update * iters, overlap=overlap), Path(tmp), progress=False)
        finally:
            training.DEFAULT_THREADS = every_core
        rows = [json.loads(line) for line in (Path(tmp) / "metrics.jsonl").read_text().splitlines()]
    walls = np.diff([r["wall_s"] for r in rows])
    return {
        "interactions_per_s": median_spread([per_update / w for w in walls]),
        "sample_s": median_spread([r["sample_s"] for r in rows[1:]]),
        "update_s": median_spread([r["update_s"] for r in rows[1:]]),
    }


def _speed(measured: dict) -> float:
    return measured["interactions_per_s"]["median"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--iters", type=int, default=6)
    ap.add_argument("--algos", nargs="+", default=list(ALGORITHMS), choices=ALGORITHMS)
    args = ap.parse_args()
    out = {"benchmark": "training", "steps_per_iter": {a: STEPS_PER_ITER[a] for a in args.algos}, "workers": 2}
    out["algorithms"] = {}
    for algo in args.algos:
        one_core = _measure(algo, args.iters, False, one_core=True)
        plain, overlapped = _measure(algo, args.iters, False), _measure(algo, args.iters, True)
        out["algorithms"][algo] = {
            "sequential_one_core": one_core,
            "sequential": plain,
            "overlap": overlapped,
            "every_core_speedup": _speed(plain) / _speed(one_core),
            "overlap_speedup": _speed(overlapped) / _speed(plain),
        }
    emit(out)


if __name__ == "__main__":
    main()
