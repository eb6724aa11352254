"""Real-time set-up: CPU affinity reaches every thread, not only the calling one."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

PROBE = """
import os, threading
from vehicle_ctrl.runtime.realtime import configure_process
ready, done = threading.Event(), threading.Event()
worker = threading.Thread(target=lambda: (ready.set(), done.wait()))
worker.start(); ready.wait()
problems = configure_process(0, ({cpu},), False)
print(sorted(os.sched_getaffinity(0)), sorted(os.sched_getaffinity(worker.native_id)), problems)
done.set(); worker.join()
"""


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to see a thread left on the other")
def test_cpu_affinity_pins_threads_started_before_it():
    # The controller's recorder, logging and ZeroMQ threads exist before the loop pins the
    # process; a thread left on every CPU would still hold the GIL from another one.
    cpu = min(os.sched_getaffinity(0))
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(cpu=cpu)], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == f"[{cpu}] [{cpu}] []"
