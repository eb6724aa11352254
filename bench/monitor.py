"""GCBF monitor decision time: pass case and replace case, per backend.

The policy's action is checked alone first (pass case: that graph only);
when it fails, the whole candidate grid in one batched pass (replace case:
both graphs).
Backends: trace (the embedded default), eager (the same functions
uninterpreted: the baseline), compile (AOTInductor, what the car config uses;
its first run builds the package, 30-50 s; --no-compile skips it).

Prints JSON with p50_ms / p99_ms per case; each figure is the median over
`--runs` runs of `--n` decisions, with the spread across runs.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import torch

from vehicle_ctrl.core import predictor
from vehicle_ctrl.safety.monitor import GcbfMonitor, MonitorConfig

from ._common import emit, median_spread, percentiles_ms

NORTH = math.pi / 2


def scenario(name: str):
    ego = [8.0, 0.0, 0.0, 5.625, -40.0, NORTH]
    route = predictor.route_descriptor("south", "straight")
    if name == "pass":
        vehicles = np.array([[5.625, 10.0, 8.0, NORTH], [-5.625, 40.0, 8.0, -NORTH]])
    else:  # a stopped vehicle 18 m ahead: the policy's acceleration must be replaced (by braking)
        vehicles = np.array([[5.625, -22.0, 0.0, NORTH], [-5.625, 40.0, 8.0, -NORTH]])
    return ego, (0.0, 2.0), vehicles, np.array([route, predictor.route_descriptor("north", "straight")])


def run(monitor: GcbfMonitor, case: str, n: int) -> tuple[dict, str]:
    ego, action, vehicles, routes = scenario(case)
    samples = []
    for _ in range(n):
        t0 = time.perf_counter()
        verdict = monitor.check(ego, action, vehicles, routes)
        samples.append(time.perf_counter() - t0)
    return percentiles_ms(samples), verdict.verdict


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument(
        "--no-compile",
        action="store_true",
        help="skip backend='compile' (the car config's AOTInductor package; its first run builds it, 30-50 s)",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)
    traced = GcbfMonitor()
    eager = GcbfMonitor(MonitorConfig(backend="eager"))  # the baseline: the same functions without the trace
    variants = [("traced", traced), ("eager", eager)]
    out = {
        "benchmark": "monitor",
        "grid_candidates": int(traced.grid.shape[0]),
        "vehicles_checked": traced.config.n_vehicles,
    }
    if not args.no_compile:
        t0, built = time.perf_counter(), []
        compiled = GcbfMonitor(MonitorConfig(backend="compile"), on_build=lambda: built.append(True))
        out["compile_start_up_s"], out["compile_package_built"] = time.perf_counter() - t0, bool(built)
        if compiled.backend != "compile":
            sys.exit("backend 'compile' fell back to trace (see the warning above): nothing to measure")
        variants.append(("compile", compiled))
    for case in ("pass", "replace"):
        for label, mon in variants:
            p50, p99, verdicts = [], [], set()
            run(mon, case, 200)  # warm-up
            for _ in range(args.runs):
                stats, verdict = run(mon, case, args.n)
                p50.append(stats["p50_ms"])
                p99.append(stats["p99_ms"])
                verdicts.add(verdict)
            key = case if label == "traced" else f"{case}_{label}"
            out[key] = {
                "p50_ms": median_spread(p50)["median"],
                "p99_ms": median_spread(p99)["median"],
                "p50_runs": median_spread(p50),
                "verdict": sorted(verdicts),
            }
        out[f"{case}_speedup_traced_vs_eager"] = out[f"{case}_eager"]["p50_ms"] / out[case]["p50_ms"]
        if not args.no_compile:
            out[f"{case}_speedup_compile_vs_traced"] = out[case]["p50_ms"] / out[f"{case}_compile"]["p50_ms"]
    emit(out)


if __name__ == "__main__":
    main()
