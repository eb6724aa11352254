"""Real-time hygiene: an absolute-deadline rate keeper and the process set-up openpilot uses."""

from __future__ import annotations

import gc
import logging
import os
import time

log = logging.getLogger("vehicle_ctrl")
# The last part of a wait is spent spinning: a sleep wakes 50-100 us late, then Python takes a little more
SPIN_S = 0.0003


def sleep_until(deadline: float, clock=time.monotonic, sleep=time.sleep, spin: float = SPIN_S) -> None:
    """Sleep to just before `deadline` (monotonic), then spin to it: a frame leaves within microseconds of its slot."""
    remaining = deadline - clock()
    if remaining > spin:
        sleep(remaining - spin)
    while clock() < deadline:
        pass


class Ratekeeper:
    """Keeps an absolute schedule (next deadline += period), so the rate never drifts.

    `keep_time()` sleeps until the next deadline and returns how late this
    frame started (its lag, seconds); a frame far behind restarts the
    schedule instead of bursting to catch up.
    """

    def __init__(self, rate_hz: float, clock=time.monotonic, sleep=time.sleep) -> None:
        self.period = 1.0 / rate_hz
        self.clock, self.sleep = clock, sleep
        self.next_deadline = clock() + self.period
        self.frame = 0

    def keep_time(self) -> float:
        sleep_until(self.next_deadline, self.clock, self.sleep)
        lag = self.clock() - self.next_deadline
        self.next_deadline += self.period
        if lag > 10 * self.period:
            self.next_deadline = self.clock() + self.period
        self.frame += 1
        return max(lag, 0.0)


def configure_process(priority: int, cpus: tuple[int, ...], freeze_gc: bool) -> list[str]:
    """SCHED_FIFO, CPU affinity and a frozen GC where permitted; returns what could not be applied."""
    problems = []
    # Every thread of the process, not only the calling one (Linux applies both calls per
    # thread, and the recorder, logging and ZeroMQ threads already run): under the GIL a
    # real-time loop waits for whichever thread holds it, and a normal-priority recorder or
    # logging thread preempted while holding the GIL, or one left running on another CPU,
    # stalls the loop for tens of milliseconds (measured in the HIL tests: 100-180 ms
    # decisions with only the main thread FIFO).
    threads = sorted(int(t) for t in os.listdir("/proc/self/task"))
    if cpus:
        try:
            for tid in threads:
                os.sched_setaffinity(tid, set(cpus))
        except OSError as exc:
            problems.append(f"cpu_affinity {cpus}: {exc.strerror}")
    if priority:
        for tid in threads:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            except OSError as exc:  # EPERM without CAP_SYS_NICE / LimitRTPRIO
                problems.append(f"SCHED_FIFO {priority} (thread {tid}): {exc.strerror}")
                break
    if freeze_gc:
        # Everything allocated during start-up goes to the permanent generation, and automatic
        # collection is off: no GC pause in the loop. The loop allocates little; the recorder
        # thread's garbage is collected explicitly off the hot path.
        gc.collect()
        gc.freeze()
        gc.disable()
    return problems
