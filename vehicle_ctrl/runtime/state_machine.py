"""The controller's state machine: what it may command, and why it changed.

STARTUP  -> STANDBY   inputs valid and the policy loaded
STANDBY  -> ENGAGED   the vehicle reports autonomous mode, inputs valid, no
                      driver action, and the mode switch was seen off since
                      the last disengagement (engaging is always an explicit act)
ENGAGED  -> STANDBY   driver override: brake, steering override, gear out of D, mode off
                      (inactive frames at once)
ENGAGED  -> FALLBACK  stale/invalid input, policy NaN, missed deadline,
                      route complete: latched controlled stop; monitor
                      fallback: a stop that may end by itself (below)
FALLBACK -> STANDBY   only when inputs are valid again AND the driver has
                      switched the mode off (the explicit acknowledgement);
                      a new engagement then needs the mode switched on again
FALLBACK -> ENGAGED   a monitor stop only: the car stands still and the
                      policy's own action passed the monitor at
                      `monitor.release_after` decisions in a row, inputs valid,
                      no driver action (0: latched like the rest). A latching
                      cause during a monitor stop makes it a latched stop.
                      The monitor is a filter on every decision; its stop is
                      its answer while it finds no safe action, not a fault.
any      -> FAULT     what cannot be recovered (policy unusable, bus gone):
                      inactive frames, then the service exits non-zero
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class State(IntEnum):
    STARTUP = 0
    STANDBY = 1
    ENGAGED = 2
    FALLBACK = 3
    FAULT = 4


class Reason(IntEnum):
    """Transition reasons; the value goes out as CONTROLLER_STATUS.FAULT_CODE."""

    NONE = 0
    EGO_INVALID = 1
    TRAFFIC_STALE = 2
    TRAFFIC_INVALID = 3
    MONITOR_FALLBACK = 4
    POLICY_NAN = 5
    DEADLINE_MISSED = 6
    DRIVER_BRAKE = 7
    DRIVER_STEER = 8
    MODE_OFF = 9
    POLICY_UNUSABLE = 10
    BUS_GONE = 11
    ROUTE_COMPLETE = 12
    INPUTS_VALID = 13
    ENGAGE_REQUEST = 14
    ACKNOWLEDGED = 15
    SHUTDOWN = 16
    MONITOR_CLEAR = 17
    NOT_IN_DRIVE = 18
    POLICY_OUT_OF_RANGE = 19
    TX_REFUSED = 20
    GATEWAY_INACTIVE = 21


@dataclass(frozen=True)
class Health:
    """Everything the state machine looks at on one tick."""

    ego_valid: bool
    traffic_valid: bool
    traffic_stale: bool
    auto_mode: bool
    brake: bool
    steer_override: bool
    policy_nan: bool = False
    policy_out_of_range: bool = False  # a finite action outside [-1, 1]: a broken module
    monitor_fallback: bool = False
    deadline_missed: bool = False
    route_complete: bool = False
    # A monitor stop may end (stopped, the policy's own action passing again; stops.ControlledStop.may_end)
    monitor_clear: bool = False
    in_drive: bool = True  # the gear is D: the controller engages and stays engaged only in drive
    # Engaged, but the gateway has not been actuating the commands (AUTO_ACTIVE) for a grace time
    gateway_lost: bool = False

    @property
    def inputs_valid(self) -> bool:
        return self.ego_valid and self.traffic_valid

    def input_fault(self) -> Reason | None:
        if not self.ego_valid:
            return Reason.EGO_INVALID
        if self.traffic_stale:
            return Reason.TRAFFIC_STALE
        if not self.traffic_valid:
            return Reason.TRAFFIC_INVALID
        return None

    def override(self) -> Reason | None:
        if self.brake:
            return Reason.DRIVER_BRAKE
        if self.steer_override:
            return Reason.DRIVER_STEER
        if not self.in_drive:
            return Reason.NOT_IN_DRIVE
        if self.gateway_lost:
            return Reason.GATEWAY_INACTIVE
        if not self.auto_mode:
            return Reason.MODE_OFF
        return None


@dataclass(frozen=True)
class Transition:
    t: float
    old: State
    new: State
    reason: Reason

    def to_record(self) -> dict:
        return {"t": self.t, "from": self.old.name, "to": self.new.name, "reason": self.reason.name}


def _stop_cause(h: Health, monitor: bool) -> Reason | None:
    """Why the car must stop, the first that applies; the monitor's cause only where `monitor`."""
    why = h.input_fault()
    for flag, reason in (
        (h.policy_nan, Reason.POLICY_NAN),
        (h.policy_out_of_range, Reason.POLICY_OUT_OF_RANGE),
        (monitor and h.monitor_fallback, Reason.MONITOR_FALLBACK),
        (h.deadline_missed, Reason.DEADLINE_MISSED),
        (h.route_complete, Reason.ROUTE_COMPLETE),
    ):
        if why is None and flag:
            why = reason
    return why


class StateMachine:
    def __init__(self) -> None:
        self.state = State.STARTUP
        self.reason = Reason.NONE
        self.armed = False  # mode switch seen off since the last disengagement

    def _go(self, t: float, new: State, reason: Reason) -> Transition:
        tr = Transition(t, self.state, new, reason)
        self.state, self.reason = new, reason
        return tr

    def fault(self, t: float, reason: Reason) -> Transition | None:
        return None if self.state == State.FAULT else self._go(t, State.FAULT, reason)

    def stop(self, t: float, reason: Reason) -> Transition | None:
        """A latched controlled stop from ENGAGED for a cause found outside `update` (the tx guard's)."""
        return self._go(t, State.FALLBACK, reason) if self.state == State.ENGAGED else None

    def update(self, t: float, h: Health) -> Transition | None:
        """Advance one tick; returns the transition if the state changed."""
        if ego_mode_seen_off := (h.ego_valid and not h.auto_mode):
            self.armed = True
        s = self.state
        if s == State.STARTUP:
            return self._go(t, State.STANDBY, Reason.INPUTS_VALID) if h.inputs_valid else None
        if s == State.STANDBY:
            if h.inputs_valid and h.override() is None and self.armed:
                self.armed = False
                return self._go(t, State.ENGAGED, Reason.ENGAGE_REQUEST)
            return None
        if s == State.ENGAGED:
            if h.ego_valid and (why := h.override()) is not None:
                return self._go(t, State.STANDBY, why)
            why = _stop_cause(h, monitor=True)
            return self._go(t, State.FALLBACK, why) if why is not None else None
        if s == State.FALLBACK:
            if ego_mode_seen_off and h.inputs_valid:  # engaging again needs the mode switched on
                return self._go(t, State.STANDBY, Reason.ACKNOWLEDGED)
            if (
                self.reason == Reason.MONITOR_FALLBACK
            ):  # the one stop that may end by itself, unless a latching cause comes
                if (why := _stop_cause(h, monitor=False)) is not None:
                    return self._go(t, State.FALLBACK, why)
                if h.monitor_clear and h.override() is None:
                    return self._go(t, State.ENGAGED, Reason.MONITOR_CLEAR)
            return None
        return None
