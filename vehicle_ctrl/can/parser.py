"""Rx validation in the style of opendbc's CANParser, and the validated ego state.

A message is valid only while its last good frame is younger than
`TIMEOUT_PERIODS` cycle times and its error budget is not spent: every bad
frame (checksum, length, counter) costs one, every good frame pays one back,
and the message is invalid while `BAD_FRAME_BUDGET` are owed (opendbc's
leaky counter, with room for a burst). A real loss does not hide behind the
budget: without good frames the timeout fails the message within 5 periods.
A frame whose counter does not follow is taken as a restart of the sender's
sequence only if the next frame follows it; a frame from another node on
the same id is counted without throwing the real stream out of step. A bad
frame never updates values. Time is always passed in, never read from a
clock here, so replay is deterministic.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from .codec import COUNTER, CanCodec, FrameError

TIMEOUT_PERIODS = 5
BAD_FRAME_BUDGET = 10
GEAR_DRIVE = 3  # VEHICLE_STATUS.GEAR: VAL_ 272 GEAR 0 "P" 1 "R" 2 "N" 3 "D"

# linux/can/error.h: the error class lives in the id of an error frame.
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100


@dataclass
class MessageState:
    """Validity bookkeeping for one rx message."""

    period_s: float
    counter_modulo: int
    values: dict[str, float] = field(default_factory=dict)
    last_good_t: float | None = None
    last_counter: int | None = None  # of the last good frame
    unconfirmed_counter: int | None = None  # of a frame out of step, until the next one says which sequence is real
    owed: int = 0  # bad frames not yet paid back by good ones

    def _follows(self, previous: int | None, counter: int) -> bool:
        return previous is not None and counter == (previous + 1) % self.counter_modulo

    def accept(self, t: float, values: dict[str, float]) -> str | None:
        """Take a frame whose checksum held; returns an error kind or None."""
        counter = int(values[COUNTER])
        in_step = (
            self.last_counter is None
            or self._follows(self.last_counter, counter)
            or self._follows(self.unconfirmed_counter, counter)
        )
        if not in_step:
            self.unconfirmed_counter = counter
            self.reject()
            return "bad_counter"
        self.last_counter, self.unconfirmed_counter = counter, None
        self.owed = max(self.owed - 1, 0)
        self.values = values
        self.last_good_t = t
        return None

    def reject(self) -> None:
        self.owed = min(self.owed + 1, BAD_FRAME_BUDGET)

    def invalid_reason(self, now: float, timeout_periods: int = TIMEOUT_PERIODS) -> str | None:
        if self.last_good_t is None:
            return "never_received"
        if now - self.last_good_t > timeout_periods * self.period_s:
            return "timeout"
        if self.owed >= BAD_FRAME_BUDGET:
            return "bad_frames"
        return None


@dataclass
class BusHealth:
    """Error frames and bus-off as reported by the bus (python-can does not track them)."""

    error_frames: int = 0
    bus_off: bool = False

    def on_error_frame(self, arbitration_id: int) -> None:
        self.error_frames += 1
        if arbitration_id & CAN_ERR_BUSOFF:
            self.bus_off = True
        if arbitration_id & CAN_ERR_RESTARTED:
            self.bus_off = False


class CanParser:
    """Validates the frames of the listed rx messages."""

    def __init__(self, codec: CanCodec, messages: list[str], timeout_periods: int = TIMEOUT_PERIODS) -> None:
        self.codec = codec
        self.timeout_periods = timeout_periods
        self.states = {}
        for name in messages:
            spec = codec.spec(name)
            self.states[spec.frame_id] = (name, MessageState(spec.cycle_time_s, spec.counter_modulo))
        self.errors: Counter[str] = Counter()
        self.health = BusHealth()

    def update(
        self,
        t: float,
        frame_id: int,
        data: bytes,
        is_error_frame: bool = False,
        is_extended_id: bool = False,
        is_fd: bool = False,
    ) -> None:
        """Feed one received frame; never raises on bad input, counts it instead.

        The matrix holds standard-id classic frames only: a 29-bit or CAN-FD frame
        is another message whatever its number, so it is counted and changes no state.
        """
        if is_error_frame:
            self.health.on_error_frame(frame_id)
            self.errors["error_frame"] += 1
            return
        if is_extended_id or is_fd:
            self.errors["extended_id" if is_extended_id else "can_fd"] += 1
            return
        entry = self.states.get(frame_id)
        if entry is None:
            # Known ids we do not receive (our own tx echoed back by the bus) are not errors.
            self.errors["not_rx" if frame_id in self.codec.by_id else "unknown_id"] += 1
            return
        name, state = entry
        try:
            _, values = self.codec.unpack(frame_id, data)
        except FrameError as exc:
            self.errors[exc.kind] += 1
            state.reject()
            return
        except Exception:  # cantools may raise on bit patterns it cannot map; count, never crash
            self.errors["decode_error"] += 1
            state.reject()
            return
        kind = state.accept(t, values)
        if kind:
            self.errors[kind] += 1

    def values(self, name: str) -> dict[str, float]:
        return self.states[self.codec.spec(name).frame_id][1].values

    def invalid_reason(self, name: str, now: float) -> str | None:
        return self.states[self.codec.spec(name).frame_id][1].invalid_reason(now, self.timeout_periods)

    def last_good_t(self, name: str) -> float | None:
        return self.states[self.codec.spec(name).frame_id][1].last_good_t


@dataclass(frozen=True)
class EgoState:
    """The validated ego state the controller uses; `reason` says why when not valid."""

    valid: bool
    reason: str
    stamp: float  # newest good frame among the three messages
    v_x: float = 0.0
    v_y: float = 0.0
    yaw_rate: float = 0.0
    a_x: float = 0.0
    x: float = 0.0
    y: float = 0.0
    phi: float = 0.0
    steer_meas: float = 0.0
    auto_mode: bool = False
    auto_active: bool = False
    brake_pressed: bool = False
    steer_override: bool = False
    gear: int = 0

    @property
    def in_drive(self) -> bool:
        return self.gear == GEAR_DRIVE

    def state_vector(self) -> list[float]:
        return [self.v_x, self.v_y, self.yaw_rate, self.x, self.y, self.phi]


EGO_MESSAGES = ("EGO_MOTION", "EGO_POSE", "VEHICLE_STATUS")


class EgoStateReader:
    """CanParser for the three vehicle messages, combined into one EgoState."""

    def __init__(self, codec: CanCodec, timeout_periods: int = TIMEOUT_PERIODS) -> None:
        self.parser = CanParser(codec, list(EGO_MESSAGES), timeout_periods)

    @property
    def frame_ids(self) -> frozenset[int]:
        """The ids of the ego messages."""
        return frozenset(self.parser.states)

    def update(
        self,
        t: float,
        frame_id: int,
        data: bytes,
        is_error_frame: bool = False,
        is_extended_id: bool = False,
        is_fd: bool = False,
    ) -> None:
        self.parser.update(t, frame_id, data, is_error_frame, is_extended_id, is_fd)

    def ego_state(self, now: float) -> EgoState:
        p = self.parser
        reason = ""
        if p.health.bus_off:
            reason = "bus_off"
        for name in EGO_MESSAGES:
            why = p.invalid_reason(name, now)
            if why and not reason:
                reason = f"{name}:{why}"
        stamps = [p.last_good_t(n) for n in EGO_MESSAGES]
        stamp = max((s for s in stamps if s is not None), default=float("-inf"))
        if reason and any(s is None for s in stamps):
            return EgoState(False, reason, stamp)
        m, q, st = p.values("EGO_MOTION"), p.values("EGO_POSE"), p.values("VEHICLE_STATUS")
        return EgoState(
            valid=not reason,
            reason=reason,
            stamp=stamp,
            v_x=m["VX"],
            v_y=m["VY"],
            yaw_rate=m["YAW_RATE"],
            a_x=m["AX"],
            x=q["POS_X"],
            y=q["POS_Y"],
            phi=q["HEADING"],
            steer_meas=st["STEER_ANGLE_MEAS"],
            auto_mode=bool(st["AUTO_MODE"]),
            auto_active=bool(st["AUTO_ACTIVE"]),
            brake_pressed=bool(st["BRAKE_PRESSED"]),
            steer_override=bool(st["STEER_OVERRIDE"]),
            gear=int(st["GEAR"]),
        )
