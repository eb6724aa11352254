"""SIGTERM/SIGINT (and a watchdog's SIGABRT) as a flag the main loop polls, so shutdown runs its own clean-up path."""
from __future__ import annotations

import signal

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGABRT)  # SIGABRT: systemd's default WatchdogSignal


class StopFlag:
    def __init__(self) -> None:
        self.requested = False
        self.signal_name = ""  # the signal that asked, for the log
        for signum in STOP_SIGNALS:
            signal.signal(signum, self._set)

    def _set(self, signum: int, _frame: object) -> None:
        self.requested = True
        self.signal_name = signal.Signals(signum).name
