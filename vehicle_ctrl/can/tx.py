"""Tx: packer with per-message counters, an independent guard, and the guarded sender.

The guard is the panda-style double check: it decodes the packed bytes again
and re-checks them against bounds slightly looser than the limiter chain's,
so it never trips on a correct command but stops anything the layers before
it got wrong. Only whitelisted ids are ever sent.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import can

from . import vehicle
from .codec import CanCodec, FrameError

TX_WHITELIST = vehicle.TX_MESSAGES


class TxRefused(Exception):
    """The guard refused a frame; it was not sent."""


@dataclass(frozen=True)
class TxBounds:
    """Looser than the limiter chain on purpose (the guard re-checks, it does not shape)."""

    max_steer: float = 0.45  # rad, front wheel
    accel_min: float = -4.5  # m/s^2
    accel_max: float = 2.5
    max_lat_accel: float = 4.0  # m/s^2 at the measured speed (the limiter chain: 3.0)
    wheelbase: float = 2.91  # m


class Packer:
    """Packs messages by name with an automatic rolling counter per message (opendbc style).

    `pack` advances the counter; `pack_next` does not, and `advance` does it
    once the frame is really on the bus, so that a refused or unsent frame
    leaves no gap in the sequence the receiver checks.
    """

    def __init__(self, codec: CanCodec) -> None:
        self.codec = codec
        self.counters: Counter[str] = Counter()

    def pack_next(self, name: str, values: dict[str, float]) -> tuple[int, bytes]:
        return self.codec.pack(name, values, self.counters[name])

    def advance(self, name: str) -> None:
        self.counters[name] += 1

    def pack(self, name: str, values: dict[str, float]) -> tuple[int, bytes]:
        frame = self.pack_next(name, values)
        self.advance(name)
        return frame


class TxGuard:
    """Checks every frame before it leaves; knows the car's speed from its own reading of the bus (panda style)."""

    def __init__(
        self, codec: CanCodec, bounds: TxBounds = TxBounds(), whitelist: tuple[str, ...] = TX_WHITELIST
    ) -> None:
        self.codec = codec
        self.bounds = bounds
        self.allowed_ids = {codec.spec(n).frame_id for n in whitelist}
        self._motion_id = codec.spec("EGO_MOTION").frame_id
        self.speed: float | None = None  # m/s, from the newest good EGO_MOTION frame seen

    def observe(self, frame_id: int, data: bytes) -> None:
        """Take the measured speed from a received frame, independently of the controller's parser."""
        if frame_id != self._motion_id:
            return
        try:
            _, values = self.codec.unpack(frame_id, data)
        except FrameError:
            return
        self.speed = abs(values["VX"])

    def check(self, frame_id: int, data: bytes) -> None:
        """Raise TxRefused unless the frame may go on the bus."""
        if frame_id not in self.allowed_ids:
            raise TxRefused(f"id 0x{frame_id:X} is not on the tx whitelist")
        try:
            spec, v = self.codec.unpack(frame_id, data)
        except FrameError as exc:
            raise TxRefused(f"frame does not decode: {exc}") from exc
        if spec.name != vehicle.CONTROL_CMD:
            return
        b = self.bounds
        steer, accel, enable = vehicle.command_values(v)
        if abs(steer) > b.max_steer:
            raise TxRefused(f"steer {steer:.4f} rad outside +-{b.max_steer}")
        if not b.accel_min <= accel <= b.accel_max:
            raise TxRefused(f"accel {accel:.3f} m/s^2 outside [{b.accel_min}, {b.accel_max}]")
        if not enable and accel != 0.0:
            raise TxRefused("inactive frame (ENABLE=0) must request zero acceleration")
        if enable and self.speed is not None:
            lateral = self.speed**2 * math.tan(abs(steer)) / b.wheelbase
            if lateral > b.max_lat_accel:
                raise TxRefused(
                    f"steer {steer:.4f} rad at {self.speed:.2f} m/s: {lateral:.2f} m/s^2 lateral, over "
                    f"{b.max_lat_accel}"
                )


class GuardedSender:
    """The only way the controller puts frames on the bus: pack, guard, send, count."""

    def __init__(self, bus: can.BusABC, codec: CanCodec, guard: TxGuard | None = None) -> None:
        self.bus = bus
        self.packer = Packer(codec)
        self.guard = guard or TxGuard(codec)
        self.stats: Counter[str] = Counter()
        self.last_error: str = ""

    def prepare(self, name: str, values: dict[str, float], timestamp: float = 0.0) -> can.Message | None:
        """The packed frame, if the guard lets it out; None (counted, `last_error` says why) if not."""
        try:
            frame_id, data = self.packer.pack_next(name, values)
            self.guard.check(frame_id, data)
        except (TxRefused, FrameError) as exc:
            self.stats["refused"] += 1
            self.last_error = str(exc)
            return None
        return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, timestamp=timestamp)

    def transmit(self, msg: can.Message) -> bool:
        """Put a prepared frame on the bus now; False (counted) when the bus refuses it."""
        try:
            self.bus.send(msg, timeout=0.005)
        except can.CanError as exc:  # ENOBUFS, bus-off: surfaced as state, never queued for later
            self.stats["send_error"] += 1
            self.last_error = f"send failed: {exc}"
            return False
        self.packer.advance(self.packer.codec.by_id[msg.arbitration_id].name)
        self.stats["sent"] += 1
        return True

    def send(self, name: str, values: dict[str, float], timestamp: float = 0.0) -> can.Message | None:
        msg = self.prepare(name, values, timestamp)
        return msg if msg is not None and self.transmit(msg) else None
