"""The drive live in Foxglove: the MCAP file's topics on a Foxglove WebSocket server, fed off the control thread.

`LiveView` takes the same two calls as the `Recorder` (`frame`, `event`),
which only put items on a queue; its own thread turns them into Foxglove
messages (`DriveLogger`, as in a drive's MCAP file) on a server bound to
loopback unless told otherwise. Log times are the wall clock. The road and
route are sent again every `STATICS_EVERY_S`, so a client that connects
late sees the scene. A queue that grows past `MAX_QUEUED` (no thread to
drain it) drops items, counted, rather than the loop's memory.
"""

from __future__ import annotations

import queue
import threading
import time

import foxglove

from ..can.codec import CanCodec
from .mcap_export import DriveLogger

_STOP = object()
STATICS_EVERY_S = 2.0
MAX_QUEUED = 10_000


class LiveView:
    def __init__(self, port: int = 8765, host: str = "127.0.0.1", codec: CanCodec | None = None) -> None:
        self.ctx = foxglove.Context()
        self.server = foxglove.start_server(name="vehicle-ctrl", host=host, port=port, context=self.ctx)
        self.port = self.server.port
        self.drive = DriveLogger(self.ctx, codec)
        self.dropped = 0
        self._offset = time.time() - time.monotonic()  # record times are monotonic; Foxglove shows the wall clock
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()

    def align(self, record_time: float) -> None:
        """Record times are on another clock (a case run's injected one): this one is now."""
        self._offset = time.time() - record_time

    # -- hot path: only queue puts, as the recorder's --------------------------
    def frame(self, t: float, frame_id: int, data: bytes, is_rx: bool, is_error_frame: bool = False) -> None:
        if not is_error_frame:
            self._put(("can", t, (frame_id, data, is_rx)))

    def event(self, kind: str, t: float, **body) -> None:
        self._put(("event", t, {"k": kind, "t": t, **body}))

    def _put(self, item) -> None:
        if self._queue.qsize() >= MAX_QUEUED:
            self.dropped += 1
            return
        self._queue.put(item)

    # -- its own thread ------------------------------------------------------
    def _ns(self, t: float) -> int:
        return int(round((t + self._offset) * 1e9))

    def _run(self) -> None:
        last_statics = 0.0
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            kind, t, body = item
            if kind == "can":
                self.drive.frame(*body, self._ns(t))
            else:
                self.drive.record(body, self._ns(t))
            if self.drive.meta is not None and t - last_statics > STATICS_EVERY_S:
                self.drive.statics(self._ns(t))
                last_statics = t

    def close(self) -> None:
        self._queue.put(_STOP)
        self._thread.join(timeout=5)
        self.server.stop()
