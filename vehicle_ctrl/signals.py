"""SIGTERM/SIGINT as a flag the main loop polls, so shutdown runs its own clean-up path."""
from __future__ import annotations

import signal


class StopFlag:
    def __init__(self) -> None:
        self.requested = False
        signal.signal(signal.SIGTERM, self._set)
        signal.signal(signal.SIGINT, self._set)

    def _set(self, *_: object) -> None:
        self.requested = True
