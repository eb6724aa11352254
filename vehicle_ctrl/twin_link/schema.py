"""Versioned messages between the car and the SUMO twin (msgpack, one frame per message).

traffic (twin -> car), schema "twin.traffic" version 1:
    seq        int    publisher sequence number, +1 per simulation step
    sim_time   float  simulation time, s
    stamp      float  publisher's monotonic clock, s (only comparable on its own host)
    valid      bool   the twin is simulating with a fresh ego pose
    reason     str    why not valid ("" when valid), e.g. "no_ego_pose"
    light      map    approach -> "green" | "yellow" | "red" (its straight movement)
    vehicles   map    columns of equal length: id [str], x, y [m], v [m/s], phi [rad],
                      length, width [m], approach, movement [int codes, see core.geometry]

ego (car -> twin), schema "twin.ego" version 1:
    seq, stamp, x, y [m], phi [rad], v [m/s], route ("left"|"straight"|"right"), exit_lane (0..2)

step (lock-step request, car -> twin), schema "twin.step" version 1:
    seq, ego (an ego message body or nil)

Single-frame messages keep ZMQ_CONFLATE usable (it does not support multipart).
Decoding validates everything and raises SchemaError; nothing half-valid gets through.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import msgpack
import numpy as np

from vehicle_ctrl.core.geometry import APPROACHES, MOVEMENTS
from vehicle_ctrl.core.observation import TrafficArrays

VERSION = 1
TRAFFIC = "twin.traffic"
EGO = "twin.ego"
STEP = "twin.step"
VEHICLE_FLOAT_COLUMNS = ("x", "y", "v", "phi", "length", "width")
VEHICLE_INT_COLUMNS = ("approach", "movement")
MAX_VEHICLES = 512
MAX_TEXT = 64  # characters of a vehicle id or a reason
# The largest traffic message a twin sends (512 vehicles, 64-character ids: about 110 kB), with room to spare;
# a longer one is dropped by ZeroMQ (MAXMSGSIZE) before any code of ours reads it.
MAX_TRAFFIC_BYTES = 256 * 1024
MAX_EGO_BYTES = 1024
# Physically plausible ranges of a vehicle's columns (closed intervals; lengths and widths must be > 0).
PLAUSIBLE = {
    "x": (-2000.0, 2000.0),
    "y": (-2000.0, 2000.0),
    "v": (0.0, 60.0),
    "phi": (-4 * math.pi, 4 * math.pi),
    "length": (0.5, 30.0),
    "width": (0.5, 5.0),
}


class SchemaError(ValueError):
    """A message does not follow the schema; the message says which field."""


@dataclass(frozen=True)
class Traffic:
    seq: int
    sim_time: float
    stamp: float
    valid: bool
    reason: str
    light: dict[str, str]
    ids: tuple[str, ...]
    arrays: TrafficArrays
    length: np.ndarray = field(default_factory=lambda: np.zeros(0))
    width: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class EgoPose:
    seq: int
    stamp: float
    x: float
    y: float
    phi: float
    v: float
    route: str
    exit_lane: int


def _finite(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SchemaError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SchemaError(f"{name} must be an integer, got {value!r}")
    return value


def _unpack(data: bytes, schema: str) -> dict:
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types for garbage
        raise SchemaError(f"not a msgpack message: {exc}") from exc
    if not isinstance(msg, dict):
        raise SchemaError("message must be a map")
    if msg.get("schema") != schema:
        raise SchemaError(f"expected schema {schema!r}, got {msg.get('schema')!r}")
    if type(msg.get("version")) is not int or msg.get("version") != VERSION:  # True == 1 in Python
        raise SchemaError(f"{schema}: unsupported version {msg.get('version')!r} (this build speaks {VERSION})")
    return msg


def encode_traffic(
    seq: int, sim_time: float, stamp: float, valid: bool, reason: str, light: dict[str, str], vehicles: list
) -> bytes:
    """`vehicles`: objects with id, x, y, v, phi, length, width, approach, movement (names)."""
    cols: dict[str, list] = {"id": [v.id for v in vehicles]}
    for c in VEHICLE_FLOAT_COLUMNS:
        cols[c] = [float(getattr(v, c)) for v in vehicles]
    cols["approach"] = [APPROACHES.index(v.approach) for v in vehicles]
    cols["movement"] = [MOVEMENTS.index(v.movement) for v in vehicles]
    return msgpack.packb(
        {
            "schema": TRAFFIC,
            "version": VERSION,
            "seq": seq,
            "sim_time": sim_time,
            "stamp": stamp,
            "valid": valid,
            "reason": reason,
            "light": light,
            "vehicles": cols,
        },
        use_bin_type=True,
    )


def decode_traffic(data: bytes) -> Traffic:
    return decode_traffic_message(data)[0]


def decode_traffic_message(data: bytes) -> tuple[Traffic, dict]:
    """The checked traffic and the message body it came from (what a recording keeps), from one unpacking."""
    msg = _unpack(data, TRAFFIC)
    try:
        seq = _int(msg["seq"], "seq")
        sim_time = _finite(msg["sim_time"], "sim_time")
        stamp = _finite(msg["stamp"], "stamp")
        valid, reason, light, cols = msg["valid"], msg["reason"], msg["light"], msg["vehicles"]
    except KeyError as exc:
        raise SchemaError(f"{TRAFFIC}: missing field {exc}") from None
    if not isinstance(valid, bool) or not isinstance(reason, str) or len(reason) > MAX_TEXT:
        raise SchemaError(f"valid must be bool and reason a string of at most {MAX_TEXT} characters")
    if not isinstance(light, dict) or any(
        k not in APPROACHES or v not in ("green", "yellow", "red") for k, v in light.items()
    ):
        raise SchemaError(f"light must map approaches to green/yellow/red, got {light!r}")
    if not isinstance(cols, dict):
        raise SchemaError("vehicles must be a map of columns")
    ids = cols.get("id")
    if (
        not isinstance(ids, list)
        or len(ids) > MAX_VEHICLES
        or not all(isinstance(i, str) and len(i) <= MAX_TEXT for i in ids)
    ):
        raise SchemaError(
            f"vehicles.id must be a list of at most {MAX_VEHICLES} strings of at most {MAX_TEXT} characters"
        )
    n = len(ids)
    arrays = {}
    for c in VEHICLE_FLOAT_COLUMNS + VEHICLE_INT_COLUMNS:
        col = cols.get(c)
        if not isinstance(col, list) or len(col) != n:
            raise SchemaError(f"vehicles.{c} must be a list of {n} values")
        try:
            arr = np.asarray(col, dtype=np.float64 if c in VEHICLE_FLOAT_COLUMNS else np.int64)
        except (TypeError, ValueError, OverflowError):
            raise SchemaError(f"vehicles.{c} holds non-numeric values") from None
        if arr.shape != (n,) or not np.isfinite(arr).all():
            raise SchemaError(f"vehicles.{c} must hold finite numbers")
        if c in PLAUSIBLE and n and (arr.min() < PLAUSIBLE[c][0] or arr.max() > PLAUSIBLE[c][1]):
            raise SchemaError(f"vehicles.{c} outside its plausible range {PLAUSIBLE[c]}")
        arrays[c] = arr
    if len(set(ids)) != n:
        raise SchemaError("vehicles.id holds duplicates")
    if n and (
        arrays["approach"].min() < 0
        or arrays["approach"].max() >= len(APPROACHES)
        or arrays["movement"].min() < 0
        or arrays["movement"].max() >= len(MOVEMENTS)
    ):
        raise SchemaError("vehicles.approach/movement code out of range")
    traffic = TrafficArrays(
        arrays["x"], arrays["y"], arrays["v"], arrays["phi"], arrays["approach"], arrays["movement"]
    )
    return Traffic(
        seq, sim_time, stamp, valid, reason, dict(light), tuple(ids), traffic, arrays["length"], arrays["width"]
    ), msg


def _ego_body(pose: EgoPose) -> dict:
    return {
        "seq": pose.seq,
        "stamp": pose.stamp,
        "x": pose.x,
        "y": pose.y,
        "phi": pose.phi,
        "v": pose.v,
        "route": pose.route,
        "exit_lane": pose.exit_lane,
    }


def encode_ego(pose: EgoPose) -> bytes:
    return msgpack.packb({"schema": EGO, "version": VERSION, **_ego_body(pose)}, use_bin_type=True)


def _parse_ego(msg: dict) -> EgoPose:
    try:
        pose = EgoPose(
            seq=_int(msg["seq"], "seq"),
            stamp=_finite(msg["stamp"], "stamp"),
            x=_finite(msg["x"], "x"),
            y=_finite(msg["y"], "y"),
            phi=_finite(msg["phi"], "phi"),
            v=_finite(msg["v"], "v"),
            route=msg["route"],
            exit_lane=_int(msg["exit_lane"], "exit_lane"),
        )
    except KeyError as exc:
        raise SchemaError(f"{EGO}: missing field {exc}") from None
    if pose.route not in MOVEMENTS or pose.exit_lane not in (0, 1, 2):
        raise SchemaError(f"ego route/exit_lane invalid: {pose.route!r}/{pose.exit_lane!r}")
    if abs(pose.x) > 2000 or abs(pose.y) > 2000 or not 0.0 <= pose.v <= 60.0:
        raise SchemaError("ego pose out of the plausible range")
    return pose


def decode_ego(data: bytes) -> EgoPose:
    return _parse_ego(_unpack(data, EGO))


def encode_step(seq: int, ego: EgoPose | None) -> bytes:
    return msgpack.packb(
        {"schema": STEP, "version": VERSION, "seq": seq, "ego": None if ego is None else _ego_body(ego)},
        use_bin_type=True,
    )


def decode_step(data: bytes) -> tuple[int, EgoPose | None]:
    msg = _unpack(data, STEP)
    seq = _int(msg.get("seq"), "seq")
    ego = msg.get("ego")
    if ego is None:
        return seq, None
    if not isinstance(ego, dict):
        raise SchemaError("step.ego must be a map or nil")
    return seq, _parse_ego(ego)
