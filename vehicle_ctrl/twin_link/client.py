"""Car-side ZeroMQ endpoints: the traffic subscriber (latest message only) and the ego publisher."""
from __future__ import annotations

import time
from collections import Counter

import zmq

from . import schema
from .schema import EgoPose, SchemaError, Traffic
from .sequence import OUT_OF_ORDER, SequenceGate


class TrafficSubscriber:
    """SUB with CONFLATE: only the newest traffic message is kept; malformed ones are counted.

    `poll()` never blocks; it returns the traffic of a new valid message,
    else None. Ages are measured with the receiver's clock, since the twin's
    monotonic stamp is only meaningful on the twin's host. A restarted twin's
    stream is taken once the old one has been silent for `resync_after`
    (`sequence.SequenceGate`).
    """

    def __init__(self, endpoint: str, ctx: zmq.Context | None = None, resync_after: float = 0.5) -> None:
        self.sock = (ctx or zmq.Context.instance()).socket(zmq.SUB)
        self.sock.setsockopt(zmq.CONFLATE, 1)
        self.sock.setsockopt(zmq.RECONNECT_IVL_MAX, 1000)
        self.sock.setsockopt(zmq.SUBSCRIBE, b"")
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)
        self.counts: Counter[str] = Counter()
        self.gate = SequenceGate(resync_after)
        self.last_raw: bytes = b""  # the bytes of the last accepted message (for the recording)

    def accept(self, data: bytes, now: float | None = None) -> Traffic | None:
        try:
            traffic = schema.decode_traffic(data)
        except SchemaError:
            self.counts["malformed"] += 1
            return None
        verdict = self.gate.check(traffic.seq, time.monotonic() if now is None else now)
        self.counts[verdict] += 1
        if verdict == OUT_OF_ORDER:
            return None
        self.last_raw = data
        return traffic

    def poll(self) -> Traffic | None:
        try:
            data = self.sock.recv(zmq.NOBLOCK)
        except zmq.Again:
            return None
        return self.accept(data)

    def close(self) -> None:
        self.sock.close(0)


class EgoPublisher:
    def __init__(self, endpoint: str, ctx: zmq.Context | None = None) -> None:
        self.sock = (ctx or zmq.Context.instance()).socket(zmq.PUB)
        self.sock.setsockopt(zmq.SNDHWM, 10)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)

    def publish(self, pose: EgoPose) -> None:
        try:
            self.sock.send(schema.encode_ego(pose), zmq.NOBLOCK)
        except zmq.Again:  # the twin is not keeping up; the next pose supersedes this one
            pass

    def close(self) -> None:
        self.sock.close(0)
