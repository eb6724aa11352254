"""Shared helpers for the benchmarks: percentiles and JSON output."""

from __future__ import annotations

import json
import platform
import statistics
import sys
import time

import numpy as np


def percentiles_ms(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1000.0
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "n": int(a.size),
    }


def median_spread(values: list[float]) -> dict[str, float]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "runs": len(values)}


def emit(result: dict) -> None:
    result.setdefault(
        "machine",
        {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": __import__("os").cpu_count()},
    )
    result.setdefault("date", time.strftime("%Y-%m-%d"))
    json.dump(result, sys.stdout, indent=2)
    print()
