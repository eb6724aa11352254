"""DBC loading and the frame codec: clamp, rolling counter, CRC-8 checksum, encode/decode.

cantools does the bit packing; it has no rolling counters or vendor
checksums and refuses out-of-range values, so this layer clamps to the DBC
ranges first (opendbc's packer does the same split), fills `COUNTER`, then
writes `CHECKSUM` = CRC-8/SAE-J1850 over every payload byte except its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cantools
from cantools.database.can import Message
from crccheck.crc import Crc8SaeJ1850

from ..resources import shipped

DEFAULT_DBC = shipped("dbc/vehicle.dbc")
COUNTER = "COUNTER"
CHECKSUM = "CHECKSUM"


class DbcError(ValueError):
    """The DBC file is unusable for this controller; the message says where."""


class FrameError(ValueError):
    """A received frame failed a check; `kind` names which (for counting)."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def crc8(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, final xor 0xFF (check value 0x4B)."""
    return Crc8SaeJ1850.calc(data)


@dataclass(frozen=True)
class MessageSpec:
    message: Message
    checksum_byte: int
    counter_modulo: int
    cycle_time_s: float
    limits: dict[str, tuple[float, float]]

    @property
    def name(self) -> str:
        return self.message.name

    @property
    def frame_id(self) -> int:
        return self.message.frame_id


def _spec(message: Message, path: Path) -> MessageSpec:
    signals = {s.name: s for s in message.signals}
    where = f"{path}: message {message.name} (0x{message.frame_id:X})"
    if COUNTER not in signals or CHECKSUM not in signals:
        raise DbcError(f"{where} lacks a {COUNTER} or {CHECKSUM} signal")
    chk = signals[CHECKSUM]
    if chk.length != 8 or chk.start % 8 != 0 or chk.byte_order != "little_endian":
        raise DbcError(f"{where}: {CHECKSUM} must be one whole byte")
    if not message.cycle_time:
        raise DbcError(f"{where} has no GenMsgCycleTime")
    limits = {}
    for s in message.signals:
        if s.minimum is None or s.maximum is None:
            raise DbcError(f"{where}: signal {s.name} has no [min|max] range")
        limits[s.name] = (float(s.minimum), float(s.maximum))
    return MessageSpec(message, chk.start // 8, 2 ** signals[COUNTER].length, message.cycle_time / 1000.0, limits)


class CanCodec:
    """Encodes and decodes the controller's CAN matrix."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC) -> None:
        path = Path(dbc_path)
        try:
            db = cantools.database.load_file(str(path))
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
            raise DbcError(f"{path}: cannot load DBC: {exc}") from exc
        self.path = path
        self.by_name = {m.name: _spec(m, path) for m in db.messages}
        self.by_id = {s.frame_id: s for s in self.by_name.values()}

    def spec(self, name: str) -> MessageSpec:
        try:
            return self.by_name[name]
        except KeyError:
            raise KeyError(f"no message {name!r} in {self.path}; known: {sorted(self.by_name)}") from None

    def clamp(self, name: str, values: dict[str, float]) -> dict[str, float]:
        """Each value clamped to its DBC range; unknown signal names raise KeyError, NaN or infinity FrameError."""
        limits = self.spec(name).limits
        out = {}
        for key, value in values.items():
            if key not in limits:
                raise KeyError(f"message {name} has no signal {key!r}")
            if not math.isfinite(float(value)):
                raise FrameError("non_finite", f"{name}.{key} = {value}: not a number a frame can carry")
            lo, hi = limits[key]
            out[key] = min(max(float(value), lo), hi)
        return out

    def pack(self, name: str, values: dict[str, float], counter: int) -> tuple[int, bytes]:
        """(arbitration id, 8 bytes) with values clamped, counter and checksum filled."""
        spec = self.spec(name)
        full = {s.name: 0.0 for s in spec.message.signals}
        full.update(self.clamp(name, values))
        full[COUNTER] = counter % spec.counter_modulo
        full[CHECKSUM] = 0
        data = bytearray(spec.message.encode(full, scaling=True, strict=True))
        data[spec.checksum_byte] = crc8(bytes(data[: spec.checksum_byte] + data[spec.checksum_byte + 1 :]))
        return spec.frame_id, bytes(data)

    def unpack(self, frame_id: int, data: bytes) -> tuple[MessageSpec, dict[str, float]]:
        """Decode a known frame after checking length and checksum; raises FrameError."""
        spec = self.by_id.get(frame_id)
        if spec is None:
            raise FrameError("unknown_id", f"unknown id 0x{frame_id:X}")
        if len(data) != spec.message.length:
            raise FrameError("bad_length", f"{spec.name}: {len(data)} bytes, expected {spec.message.length}")
        i = spec.checksum_byte
        if crc8(bytes(data[:i]) + bytes(data[i + 1 :])) != data[i]:
            raise FrameError("bad_checksum", f"{spec.name}: checksum mismatch")
        values = spec.message.decode(bytes(data), decode_choices=False, scaling=True)
        return spec, values
