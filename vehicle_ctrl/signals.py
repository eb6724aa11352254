"""Stop signals as a flag the main loop polls, so shutdown runs its own clean-up path (inactive frames first)."""

from __future__ import annotations

import signal

# SIGABRT: systemd's default WatchdogSignal; SIGXCPU: the unit's LimitRTTIME soft limit (a real-time thread that ran
# 200 ms without blocking), before the hard limit's SIGKILL.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGABRT, signal.SIGXCPU)


class StopFlag:
    def __init__(self) -> None:
        self.requested = False
        self.signal_name = ""  # the signal that asked, for the log
        for signum in STOP_SIGNALS:
            signal.signal(signum, self._set)

    def _set(self, signum: int, _frame: object) -> None:
        self.requested = True
        self.signal_name = signal.Signals(signum).name
