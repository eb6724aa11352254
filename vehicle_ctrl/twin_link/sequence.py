"""Which twin-link messages are new: rising sequence numbers, with a resync after a silence.

Sequence numbers only rise within one process's lifetime. A restarted
publisher starts again at 1, and one message with a huge number (a bug, a
stray process) would make every later message look old. So a message that
is not newer is still taken once nothing has been accepted for
`resync_after` seconds: the link is stale by then anyway (its own timeouts
are shorter), and the new stream becomes the baseline. Bounding how long a
jump can block the link is all this does; who may publish is the transport's
business (authentication).
"""

from __future__ import annotations

from dataclasses import dataclass

ACCEPTED, OUT_OF_ORDER, RESYNC = "accepted", "out_of_order", "resync"


@dataclass
class SequenceGate:
    resync_after: float = 0.5  # s without an accepted message before an older number starts a new stream
    last_seq: int | None = None
    last_accept: float | None = None

    def check(self, seq: int, now: float, newer: bool = True) -> str:
        """ACCEPTED, RESYNC (also accepted) or OUT_OF_ORDER for message `seq` received at `now`.

        `newer` lets the caller add its own test (a rising stamp) to the rising number.
        """
        if self.last_seq is None or (seq > self.last_seq and newer):
            verdict = ACCEPTED
        elif self.last_accept is not None and now - self.last_accept > self.resync_after:
            verdict = RESYNC
        else:
            return OUT_OF_ORDER
        self.last_seq, self.last_accept = seq, now
        return verdict
