"""Recording of every drive: CAN traffic as candump .log, everything else as JSON lines.

A drive folder holds `can.log` (python-can's SizedRotatingLogger: candump -L
format with R/T direction, read by can.LogReader and can-utils; rotated
files are `can_<time>_#NNN.log`) and `events-NNNN.jsonl` (one strict JSON
record per line, a number that is not finite as null: meta, tick, traffic,
decision, transition, stop). Every timestamp is the controller's monotonic
clock; the meta record keeps the wall-clock time of the start. A received
frame is stamped with its receive time where the bus gives one (a real
bus); each tick record counts the frames the controller took for it.
Writing happens on a separate thread fed by a queue, so the control loop
never waits on the disk; the writer flushes every `flush_interval`, so a
crash loses at most that much.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import queue
import re
import shutil
import threading
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol

import can

from ..can.tools import log_writer

_STOP = object()


def _finite(obj):
    """The record with every NaN or infinity made null: JSON has no such numbers, and every reader must take the
    file."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def to_json(record: dict) -> str:
    """One strict JSON line (non-finite numbers as null)."""
    try:
        return json.dumps(record, separators=(",", ":"), allow_nan=False)
    except ValueError:
        return json.dumps(_finite(record), separators=(",", ":"), allow_nan=False)


class _JsonlRotator:
    def __init__(self, folder: Path, max_bytes: int) -> None:
        self.folder, self.max_bytes, self.index = folder, max_bytes, 0
        self.file = self._open()

    def _open(self):
        return open(self.folder / f"events-{self.index:04d}.jsonl", "w", encoding="utf-8")

    def write(self, record: dict) -> None:
        self.file.write(to_json(record) + "\n")
        if self.file.tell() >= self.max_bytes:
            self.file.close()
            self.index += 1
            self.file = self._open()

    def flush(self) -> None:
        self.file.flush()
        os.fsync(self.file.fileno())

    def close(self) -> None:
        self.file.close()


class RecordSink(Protocol):
    """What the controller's host writes a drive to: the recorder, the live view, or both (`viewer.live.Fanout`)."""

    def frame(self, t: float, frame_id: int, data: bytes, is_rx: bool, is_error_frame: bool = False) -> None: ...

    def event(self, kind: str, t: float, **body) -> None: ...


class Fanout:
    """Several sinks behind the two calls: the recording and the live view get the same items."""

    def __init__(self, *sinks: RecordSink | None) -> None:
        self.sinks = [s for s in sinks if s is not None]

    def frame(self, *args, **kwargs) -> None:
        for s in self.sinks:
            s.frame(*args, **kwargs)

    def event(self, *args, **kwargs) -> None:
        for s in self.sinks:
            s.event(*args, **kwargs)


class Recorder:
    """Non-blocking drive recorder; call `close()` to drain and flush."""

    def __init__(
        self,
        folder: str | Path,
        max_bytes: int = 50_000_000,
        flush_interval: float = 0.2,
        channel: str = "can0",
        new_drive_folder: bool = True,
    ) -> None:
        """Record into `folder/<date-time>-<pid>/` (one folder per drive), or into `folder` itself."""
        base = Path(folder)
        self.path = base / f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}" if new_drive_folder else base
        self.path.mkdir(parents=True, exist_ok=True)
        self.channel = channel
        self.flush_interval = flush_interval
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._can = can.SizedRotatingLogger(str(self.path / "can.log"), max_bytes=max_bytes)
        self._events = _JsonlRotator(self.path, max_bytes)
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    # -- hot path: only queue puts --------------------------------------------
    def frame(self, t: float, frame_id: int, data: bytes, is_rx: bool, is_error_frame: bool = False) -> None:
        self._queue.put(
            (
                "can",
                can.Message(
                    timestamp=t,
                    arbitration_id=frame_id,
                    data=data,
                    is_extended_id=False,
                    is_rx=is_rx,
                    is_error_frame=is_error_frame,
                    channel=self.channel,
                ),
            )
        )

    def event(self, kind: str, t: float, **body) -> None:
        self._queue.put(("event", {"k": kind, "t": t, **body}))

    # -- writer thread --------------------------------------------------------
    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=self.flush_interval)
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            if item is not None:
                kind, payload = item
                if kind == "can":
                    self._can.on_message_received(payload)
                else:
                    self._events.write(payload)
            if time.monotonic() - last_flush >= self.flush_interval:
                self._flush()
                last_flush = time.monotonic()
        self._flush()

    def _flush(self) -> None:
        writer = getattr(self._can, "writer", None)
        if writer is not None and hasattr(writer, "file"):
            writer.file.flush()
        self._events.flush()

    def close(self) -> None:
        self._queue.put(_STOP)
        self._thread.join(timeout=10)
        self._can.stop()
        self._events.close()


def drive_meta(config, policy, codec) -> dict:
    """The meta record's fields every drive starts with: what a replay needs to rebuild its controller."""
    return {
        "config": dataclasses.asdict(config),
        "policy": str(policy.path),
        "policy_metadata": policy.metadata.raw,
        "dbc": str(codec.path),
        "wall_clock": time.time(),
    }


def prune_drives(base: str | Path, keep_bytes: int) -> list[Path]:
    """Remove the oldest drive folders under `base` until the rest take at most `keep_bytes`; returns those removed.

    Drive folders are named by their start time, so their names sort oldest first.
    """
    root = Path(base)
    if not root.is_dir():
        return []
    drives = sorted(p for p in root.iterdir() if p.is_dir() and (p / "events-0000.jsonl").exists())
    sizes = {d: sum(f.stat().st_size for f in d.rglob("*") if f.is_file()) for d in drives}
    total, removed = sum(sizes.values()), []
    for d in drives:
        if total <= keep_bytes:
            break
        shutil.rmtree(d)
        total -= sizes[d]
        removed.append(d)
    return removed


# -- reading back -------------------------------------------------------------


def _rollover_index(p: Path) -> int:
    m = re.search(r"#(\d+)", p.name)
    return int(m.group(1)) if m else 1 << 30  # the live can.log is the newest


def find_recording(folder: str | Path) -> Path:
    """The recording folder itself, or the one recording folder inside `folder` (e.g. a case run's --out)."""
    base = Path(folder)
    if not base.is_dir():
        raise FileNotFoundError(f"{base}: no such recording folder")
    if (base / "events-0000.jsonl").exists():
        return base
    found = sorted(p.parent for p in base.rglob("events-0000.jsonl"))
    if len(found) != 1:
        raise FileNotFoundError(f"{base}: expected one recording (events-0000.jsonl) inside, found {len(found)}")
    return found[0]


def read_events(folder: str | Path) -> Iterator[dict]:
    """Every record in order. A last line cut short by a crash is dropped; a bad line elsewhere is an error."""
    path = find_recording(folder)
    files = sorted(path.glob("events-*.jsonl"))
    for i, f in enumerate(files):
        lines = f.read_text(encoding="utf-8").split("\n")
        for n, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                yield json.loads(line)
            except json.JSONDecodeError as exc:
                if i == len(files) - 1 and n == len(lines):  # unterminated tail of the newest file
                    return
                raise ValueError(f"{f}:{n}: not a JSON record: {exc}") from None


def read_can(folder: str | Path) -> Iterator[can.Message]:
    path = find_recording(folder)
    for f in sorted(path.glob("can*.log"), key=_rollover_index):
        yield from can.LogReader(str(f))


def wall_clock_offset(folder: str | Path) -> tuple[float, str]:
    """Seconds to add to a record's monotonic time for the wall clock, and how it was found.

    The meta record pairs the two clocks; an older recording without them is
    placed by its events file's modification time (the end of the drive).
    """
    path = find_recording(folder)
    events = read_events(path)
    meta = next(events)
    if "wall_clock" in meta:
        return meta["wall_clock"] - meta["t"], "recorded"
    (last,) = deque(itertools.chain([meta], events), maxlen=1)
    newest = max(p.stat().st_mtime for p in path.glob("events-*.jsonl"))
    return newest - last["t"], "estimated from the events file's modification time"


def export_can(folder: str | Path, out: str | Path) -> int:
    """The recording's CAN frames on the wall clock, in the format `out`'s suffix names (.asc, .blf, .log, .csv...)."""
    offset, _ = wall_clock_offset(folder)
    n = 0
    with log_writer(out) as writer:
        for msg in read_can(folder):
            msg.timestamp += offset
            writer.on_message_received(msg)
            n += 1
    return n
