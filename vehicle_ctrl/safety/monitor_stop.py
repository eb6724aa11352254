"""When a latched monitor stop may end: the controller's rule (`runtime.stops`), driven by the training shield too."""

from __future__ import annotations

from .monitor import PASSED

STOPPED_SPEED = 0.1  # m/s: below this the car counts as stopped (hold braking; a monitor stop may end)
CONTROLLER_RELEASE_AFTER = 5  # the controller's default [monitor] release_after: passing decisions that end a stop


class StopRelease:
    def __init__(self, release_after: int) -> None:
        self.release_after = release_after  # 0: a monitor stop never ends by itself
        self.passes = 0  # decisions in a row, during a monitor stop, at which the policy's own action passed

    def release_due(self, v_x: float, verdict: str) -> bool:
        """Whether a monitor stop may end: stopped, and the policy's own action passed at `release_after` decisions
        in a row.

        The stop completes first: a car released while still braking can roll on into the junction and stop again in
        an oncoming lane (the evidence: docs/decisions/stops-and-links.md). A driver sees stop, then go, never a brake
        pulse.
        """
        ok = self.release_after > 0 and v_x < STOPPED_SPEED and verdict == PASSED
        self.passes = self.passes + 1 if ok else 0
        return ok and self.passes >= self.release_after
