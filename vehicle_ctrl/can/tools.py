"""Test-engineer tools: encode one frame in candump form, check a CAN log against the matrix."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import can

from .codec import COUNTER, CanCodec, FrameError


class _AscWriter(can.ASCWriter):
    """python-can 4.6 writes 28 ms as ".28" in the .asc start time, which reads back as 280 ms: zero-padded here."""

    def _format_header_datetime(self, dt: datetime) -> str:
        return dt.strftime(self.FORMAT_DATE.format(f"{dt.microsecond // 1000:03d}"))


def log_writer(out: str | Path) -> can.Listener:
    """A writer of the log format `out`'s suffix names (as `can.Logger`), .asc stamped to the millisecond."""
    if Path(out).suffix.lower() == ".asc":
        return _AscWriter(str(out))
    return can.Logger(str(out))


def encode_frame(codec: CanCodec, message: str, assignments: list[str], counter: int = 0) -> str:
    """`1A0#0011223344556677` for MESSAGE with SIGNAL=VALUE assignments (unset signals are 0)."""
    values = {}
    for item in assignments:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"expected SIGNAL=VALUE, got {item!r}")
        try:
            values[name] = float(value)
        except ValueError:
            raise ValueError(f"{name}: {value!r} is not a number") from None
    frame_id, data = codec.pack(message, values, counter)
    return f"{frame_id:03X}#{data.hex().upper()}"


@dataclass
class MessageReport:
    frames: int = 0
    counter_errors: int = 0
    checksum_errors: int = 0
    length_errors: int = 0
    out_of_range: int = 0
    stamps: list[float] = field(default_factory=list)
    last_counter: int | None = None

    def summary(self, nominal_s: float) -> dict:
        gaps = [b - a for a, b in zip(self.stamps, self.stamps[1:])]
        return {
            "frames": self.frames,
            "cycle_nominal_ms": nominal_s * 1000.0,
            "cycle_mean_ms": (sum(gaps) / len(gaps) * 1000.0) if gaps else None,
            "cycle_max_ms": (max(gaps) * 1000.0) if gaps else None,
            "counter_errors": self.counter_errors,
            "checksum_errors": self.checksum_errors,
            "length_errors": self.length_errors,
            "out_of_range": self.out_of_range,
        }


def check_log(codec: CanCodec, path: str | Path) -> dict:
    """Per-message statistics and error counts of any log python-can reads (.log, .asc, .blf, ...)."""
    reports: dict[str, MessageReport] = defaultdict(MessageReport)
    unknown: dict[str, int] = defaultdict(int)
    error_frames = 0
    for msg in can.LogReader(str(path)):
        if msg.is_error_frame:
            error_frames += 1
            continue
        spec = codec.by_id.get(msg.arbitration_id)
        if spec is None:
            unknown[f"0x{msg.arbitration_id:X}"] += 1
            continue
        rep = reports[spec.name]
        rep.frames += 1
        rep.stamps.append(msg.timestamp)
        try:
            _, values = codec.unpack(msg.arbitration_id, bytes(msg.data))
        except FrameError as exc:
            if exc.kind == "bad_checksum":
                rep.checksum_errors += 1
            else:
                rep.length_errors += 1
            continue
        counter = int(values[COUNTER])
        if rep.last_counter is not None and counter != (rep.last_counter + 1) % spec.counter_modulo:
            rep.counter_errors += 1
        rep.last_counter = counter
        for name, value in values.items():
            lo, hi = spec.limits[name]
            if not lo <= value <= hi:
                rep.out_of_range += 1
    messages = {name: rep.summary(codec.spec(name).cycle_time_s) for name, rep in sorted(reports.items())}
    errors = sum(
        r["counter_errors"] + r["checksum_errors"] + r["length_errors"] + r["out_of_range"] for r in messages.values()
    )
    errors += sum(unknown.values())
    return {
        "file": str(path),
        "messages": messages,
        "unknown_ids": dict(unknown),
        "error_frames": error_frames,
        "errors": errors,
        "ok": errors == 0,
    }


def format_report(report: dict) -> str:
    lines = [
        f"{report['file']}: {'OK' if report['ok'] else 'ERRORS'} ({report['errors']} errors, "
        f"{report['error_frames']} error frames)"
    ]
    lines.append(f"{'message':<20}{'frames':>8}{'mean ms':>10}{'max ms':>10}{'counter':>9}{'checksum':>10}{'range':>7}")
    for name, r in report["messages"].items():
        mean = f"{r['cycle_mean_ms']:.2f}" if r["cycle_mean_ms"] is not None else "-"
        mx = f"{r['cycle_max_ms']:.2f}" if r["cycle_max_ms"] is not None else "-"
        lines.append(
            f"{name:<20}{r['frames']:>8}{mean:>10}{mx:>10}{r['counter_errors']:>9}{r['checksum_errors']:>10}{r['out_of_range']:>7}"
        )
    for fid, n in report["unknown_ids"].items():
        lines.append(f"unknown id {fid}: {n} frames")
    return "\n".join(lines)
