"""The soak's attribution of bus gaps to machine stalls (bench/soak.py), on constructed stamps."""
import importlib.util
import sys
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _soak():
    sys.path.insert(0, str(BENCH))
    spec = importlib.util.spec_from_file_location("soak_bench", BENCH / "soak.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gaps_are_attributed_to_the_probe_stalls_they_overlap():
    soak = _soak()
    stamps = np.arange(500) * 0.02
    stamps[300:] += 0.025  # a 45 ms gap from 5.98 s
    stamps = np.delete(stamps, [100, 101])  # a 60 ms gap from 1.98 s
    stamps[400:] += 0.019  # 39 ms from 8.0 s: under two periods, no gap
    probe = [(t, 0.01) for t in np.arange(0.0, 10.0, 0.01)]
    probe[199] = (1.99, 0.05)  # the machine stalled for 40 ms inside the first gap
    probe[700] = (7.00, 0.05)  # and once more where the bus had no gap
    assert soak.gaps_in_stalls(stamps, probe) == (2, 1)
    probe[199] = (1.99, 0.015)  # a 15 ms sleep is no stall: the first gap is then the loop's own
    assert soak.gaps_in_stalls(stamps, probe) == (2, 0)
    probe[190] = (1.90, 0.05)  # a stall that ended at 1.95 s, 30 ms before the first gap began
    assert soak.gaps_in_stalls(stamps, probe) == (2, 0)
    assert soak.gaps_in_stalls(stamps, probe, aftermath_s=soak.AFTERMATH_S) == (2, 1)
