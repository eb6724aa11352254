"""The controller's I/O around `Controller`: CAN rx/tx through the guard, recording, bus health.

Shared by the real-time service (wall clock) and the closed-loop case
runner (injected clock), so a case run records exactly what the car would.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import deque

import can

from ..can import vehicle
from ..can.tx import GuardedSender
from ..logs import event
from ..twin_link.schema import Traffic
from .controller import Controller, TickOutput
from .realtime import sleep_until
from .recorder import RecordSink
from .state_machine import Reason, Transition

log = logging.getLogger("vehicle_ctrl.run")
BUS_GONE_AFTER = 0.5  # s of continuous bus errors before FAULT
MAX_RX_PER_TICK = 500
ECHO_WINDOW = 16  # sent frames remembered to recognise their echo (a bus that loops our frames back: udp_multicast)


class ControllerHost:
    def __init__(
        self,
        controller: Controller,
        bus: can.BusABC,
        sender: GuardedSender,
        recorder: RecordSink | None,
        wall_clock: bool = False,
    ) -> None:
        """`wall_clock`: the bus stamps frames on the wall clock (a real bus), so the age of the newest
        ego frame (its receive stamp to the decision) can be measured and recorded with each tick, and
        a received frame is recorded at its receive time (on the recording's monotonic clock)."""
        self.controller = controller
        self.bus = bus
        self.sender = sender
        self.recorder = recorder
        self.wall_clock = wall_clock
        self.error_since: dict[str, float | None] = {"rx": None, "tx": None}  # first of a run of bus errors
        self.slot_misses = 0  # ticks whose frames were ready only after their send slot
        self.newest_ego_stamp: float | None = None  # the bus's receive stamp of the newest ego frame
        self._ego_ids = controller.reader.frame_ids
        self._sent: deque[tuple[int, bytes]] = deque(maxlen=ECHO_WINDOW)
        self.rx_in_tick = 0  # frames handed to the controller since the last tick record (a replay feeds the same)
        self.counts = {"own_echo": 0, "foreign_on_tx_id": 0}

    def _is_echo(self, msg: can.Message, data: bytes) -> bool:
        """Our own frame coming back; a frame on one of our ids that we did not send is another node's, and counted."""
        if msg.arbitration_id not in self.sender.guard.allowed_ids or msg.is_extended_id:
            return False
        if (msg.arbitration_id, data) in self._sent:
            self.counts["own_echo"] += 1
            return True
        self.counts["foreign_on_tx_id"] += 1
        return False

    def drain_can(self, now: float) -> None:
        wall_offset = time.time() - time.monotonic()
        for _ in range(MAX_RX_PER_TICK):
            try:
                msg = self.bus.recv(0.0)
            except can.CanError as exc:
                self.error_since["rx"] = self.error_since["rx"] or now
                event(log, "can receive error", logging.WARNING, error=str(exc))
                return
            if msg is None:
                break
            data = bytes(msg.data)
            if self._is_echo(msg, data):
                continue
            classic = not (msg.is_error_frame or msg.is_extended_id or msg.is_fd)
            if classic:
                self.sender.guard.observe(msg.arbitration_id, data)
            if msg.arbitration_id in self._ego_ids and classic:
                self.newest_ego_stamp = max(self.newest_ego_stamp or msg.timestamp, msg.timestamp)
            self.controller.on_can(now, msg.arbitration_id, data, msg.is_error_frame, msg.is_extended_id, msg.is_fd)
            self.rx_in_tick += 1
            if self.recorder:
                stamp = msg.timestamp - wall_offset if self.wall_clock else now
                self.recorder.frame(min(stamp, now), msg.arbitration_id, data, True, msg.is_error_frame)
        else:
            event(log, "rx backlog: more frames than one tick drains", logging.WARNING)
        self.error_since["rx"] = None

    def take_traffic(self, traffic: Traffic, raw: dict, now: float) -> None:
        self.controller.on_traffic(traffic, now)
        if self.recorder:
            self.recorder.event("traffic", now, msg=raw)

    def step(self, now: float, lag: float = 0.0, send_slot: float | None = None) -> TickOutput:
        """One controller tick: decide, send the frames through the guard, record, check bus health.

        `send_slot` (monotonic time): the frames leave at that instant, not
        as soon as the tick is computed, so the frame period does not carry
        the decision's compute time (which only every fifth tick has). A tick
        computed past its slot sends at once and counts a slot miss. None:
        send at once (the lock-step case runner, whose clock is simulated).
        """
        ego_age = time.time() - self.newest_ego_stamp if self.wall_clock and self.newest_ego_stamp is not None else None
        out = self.controller.tick(now, lag)
        frames, refusal = self._prepare(now, out)  # packed and checked before the slot: only the send itself is at it
        if send_slot is not None:
            if send_slot > time.monotonic():
                sleep_until(send_slot)
            else:
                self.slot_misses += 1
        self.emit(now, lag, out, ego_age, frames=frames)
        if refusal is not None:
            self.emit(now, lag, TickOutput(transition=refusal))
            out = dataclasses.replace(out, transition=refusal)  # the newest transition is what the caller acts on
        if any(since is not None and now - since > BUS_GONE_AFTER for since in self.error_since.values()):
            self.emit(now, lag, TickOutput(transition=self.controller.fault(now, Reason.BUS_GONE)))
        return out

    def _prepare(self, now: float, out: TickOutput) -> tuple[list[can.Message], Transition | None]:
        """The tick's frames as the guard lets them out, and the stop a refusal caused. An enabled command
        it refuses is replaced by an inactive frame, and the controller stops (`Controller.command_refused`)."""
        frames, refusal = [], None
        for frame in out.frames:
            msg = self.sender.prepare(*frame, now)
            if msg is None and vehicle.is_enabled_command(frame):
                event(log, "command refused by the tx guard", logging.ERROR, error=self.sender.last_error)
                refusal = self.controller.command_refused(now)
                msg = self.sender.prepare(*self.controller.inactive_frame(), now)
            if msg is not None:
                frames.append(msg)
        return frames, refusal

    def emit(
        self,
        now: float,
        lag: float,
        out: TickOutput,
        ego_age: float | None = None,
        kind: str = "tick",
        frames: list[can.Message] | None = None,
    ) -> None:
        """Send and record one tick's output (`frames`: already prepared). `kind`: the event that records the
        frames; "tick" only for `Controller.tick` outputs (a replay ticks a fresh controller on exactly those)."""
        errors_before = self.sender.stats["send_error"]
        for msg in self._prepare(now, out)[0] if frames is None else frames:
            if self.sender.transmit(msg):
                self._sent.append((msg.arbitration_id, bytes(msg.data)))
                if self.recorder:
                    self.recorder.frame(now, msg.arbitration_id, bytes(msg.data), False)
        failed = self.sender.stats["send_error"] > errors_before
        self.error_since["tx"] = (self.error_since["tx"] or now) if failed else None
        if self.recorder:
            if out.frames:
                extra = {"ego_frame_age_ms": round(ego_age * 1000.0, 3)} if ego_age is not None else {}
                self.recorder.event(kind, now, lag=lag, rx=self.rx_in_tick, **extra)
                self.rx_in_tick = 0
            if out.decision is not None:
                self.recorder.event("decision", now, **out.decision)
        if out.transition is not None:
            tr = out.transition.to_record()
            event(log, "state transition", **tr)
            if self.recorder:
                self.recorder.event("transition", now, **{k: v for k, v in tr.items() if k != "t"})

    def stop_record(self, now: float, **extra) -> None:
        if self.recorder:
            self.recorder.event(
                "stop",
                now,
                counts=self.controller.counts,
                slot_misses=self.slot_misses,
                tx=dict(self.sender.stats),
                rx=dict(self.counts),
                rx_errors=dict(self.controller.reader.parser.errors),
                **extra,
            )
