"""Car-side ZeroMQ endpoints: the traffic subscriber (latest message only), its receiver thread, the ego publisher."""

from __future__ import annotations

import threading
import time
from collections import Counter

import zmq

from . import schema
from .curve import ClientKeys
from .schema import EgoPose, SchemaError, Traffic
from .sequence import OUT_OF_ORDER, SequenceGate


class TrafficSubscriber:
    """SUB with CONFLATE: only the newest traffic message is kept; malformed ones are counted.

    `poll()` never blocks; it returns the traffic of a new valid message,
    else None. Ages are measured with the receiver's clock, since the twin's
    monotonic stamp is only meaningful on the twin's host. A restarted twin's
    stream is taken once the old one has been silent for `resync_after`
    (`sequence.SequenceGate`). A message over `schema.MAX_TRAFFIC_BYTES` is
    dropped by ZeroMQ before it is read; with `curve`, only the twin holding
    the matching secret key is listened to.
    """

    def __init__(
        self, endpoint: str, ctx: zmq.Context | None = None, resync_after: float = 0.5, curve: ClientKeys | None = None
    ) -> None:
        self.endpoint, self.ctx, self.curve = endpoint, ctx or zmq.Context.instance(), curve
        self.sock = self._open()
        self.counts: Counter[str] = Counter()
        self.gate = SequenceGate(resync_after)
        self.last_body: dict = {}  # the last accepted message as unpacked (for the recording)

    def _open(self) -> zmq.Socket:
        sock = self.ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.CONFLATE, 1)
        sock.setsockopt(zmq.RECONNECT_IVL_MAX, 1000)
        sock.setsockopt(zmq.MAXMSGSIZE, schema.MAX_TRAFFIC_BYTES)
        sock.setsockopt(zmq.SUBSCRIBE, b"")
        sock.setsockopt(zmq.LINGER, 0)
        if self.curve is not None:
            self.curve.apply(sock)
        sock.connect(self.endpoint)
        return sock

    def reopen(self) -> None:
        """A new socket: a CURVE client that once met a server without CURVE on its port stays silent for good."""
        self.sock.close(0)
        self.sock = self._open()
        self.counts["reopened"] += 1

    def accept(self, data: bytes, now: float | None = None) -> Traffic | None:
        try:
            traffic, body = schema.decode_traffic_message(data)
        except SchemaError:
            self.counts["malformed"] += 1
            return None
        verdict = self.gate.check(traffic.seq, time.monotonic() if now is None else now)
        self.counts[verdict] += 1
        if verdict == OUT_OF_ORDER:
            return None
        self.last_body = body
        return traffic

    def poll(self) -> Traffic | None:
        try:
            data = self.sock.recv(zmq.NOBLOCK)
        except zmq.Again:
            return None
        return self.accept(data)

    def close(self) -> None:
        self.sock.close(0)


class TrafficReceiver:
    """A `TrafficSubscriber` on its own thread: receiving, decoding and checking never run on the control thread.

    `take()` hands over the newest accepted message once (traffic, its
    record for the recording), else None; older unread ones are superseded.
    After `REOPEN_AFTER_S` without a message the socket is made anew, so
    that no state a hostile or broken peer left in it outlasts an outage.
    """

    POLL_MS = 50
    REOPEN_AFTER_S = 2.0  # of silence: the socket is made anew

    def __init__(self, subscriber: TrafficSubscriber) -> None:
        self.subscriber = subscriber
        self._lock = threading.Lock()
        self._newest: tuple[Traffic, dict] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="twin-rx", daemon=True)
        self._thread.start()

    @property
    def counts(self) -> Counter[str]:
        return self.subscriber.counts

    def _run(self) -> None:
        last_heard = time.monotonic()
        while not self._stop.is_set():
            if not self.subscriber.sock.poll(self.POLL_MS):
                if time.monotonic() - last_heard > self.REOPEN_AFTER_S:
                    self.subscriber.reopen()
                    last_heard = time.monotonic()
                continue
            last_heard = time.monotonic()
            traffic = self.subscriber.poll()
            if traffic is not None:
                with self._lock:
                    self._newest = (traffic, self.subscriber.last_body)

    def take(self) -> tuple[Traffic, dict] | None:
        with self._lock:
            newest, self._newest = self._newest, None
        return newest

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2 * self.POLL_MS / 1000 + 1.0)
        self.subscriber.close()


class EgoPublisher:
    def __init__(self, endpoint: str, ctx: zmq.Context | None = None, curve: ClientKeys | None = None) -> None:
        self.sock = (ctx or zmq.Context.instance()).socket(zmq.PUB)
        self.sock.setsockopt(zmq.SNDHWM, 10)
        self.sock.setsockopt(zmq.LINGER, 0)
        if curve is not None:
            curve.apply(self.sock)
        self.sock.connect(endpoint)

    def publish(self, pose: EgoPose) -> None:
        try:
            self.sock.send(schema.encode_ego(pose), zmq.NOBLOCK)
        except zmq.Again:  # the twin is not keeping up; the next pose supersedes this one
            pass

    def close(self) -> None:
        self.sock.close(0)
