"""When the controller decides: counted in ticks, phase-locked to the twin's messages, and at once after a stall.

Decisions are counted in ticks, not in clock time, so the jitter of the ticks' wake-up times never moves them and a
replay of the recorded ticks decides on the same ones.
"""

from __future__ import annotations

import math


class DecisionSchedule:
    def __init__(self, model_step: float, tick_period: float, decision_every: int) -> None:
        self.model_step, self.tick_period, self.decision_every = model_step, tick_period, decision_every
        self.next_tick = 0
        self.last_tick: int | None = None
        self.last_t = -math.inf

    def due(self, tick: int, t: float) -> bool:
        """On its tick, or at the first tick more than a model step (and half a tick) after the last decision.

        The second happens only after a stall: the ticks it held back come in a burst (the rate keeper catches up) or
        not at all (it restarts its schedule after 10 periods), and counting them would decide up to a model step
        later still, on a world that has moved on. This tick also carries the stall's lag to the deadline check,
        which a decision on a tick after the schedule restarted would not see.
        """
        return tick >= self.next_tick or self.late(t)

    def late(self, t: float) -> bool:
        return t - self.last_t > self.model_step + 0.5 * self.tick_period

    def since_last(self, tick: int, t: float) -> float:
        """The time the limiter's rates act over for a decision now: the ticks since the last one.

        A tick less while locking the phase; a decision after a stall, which may come a tick after the last one,
        over one model step.
        """
        if self.last_tick is None or self.late(t):
            return self.model_step
        return (tick - self.last_tick) * self.tick_period

    def decided(self, tick: int, t: float, traffic_age: float | None) -> None:
        """Record a decision at this tick; `traffic_age`: of the newest twin message (None: none yet)."""
        self.last_tick, self.last_t = tick, t
        self.next_tick = tick + self._ticks_to_next(traffic_age)

    def _ticks_to_next(self, traffic_age: float | None) -> int:
        """One model step of ticks, or one tick fewer while the twin's messages arrive out of phase.

        The twin publishes once per model step on its own schedule. A decision that sees a message 60-80 ms old
        decides on an old world; one that comes a tick sooner each time until the newest message is at most one tick
        old stays in phase after that (2-4 decisions). Only a live stream counts: an older message is an outage,
        which the traffic timeout handles.
        """
        out_of_phase = traffic_age is not None and 1.5 * self.tick_period < traffic_age < 1.5 * self.model_step
        return self.decision_every - 1 if out_of_phase else self.decision_every
