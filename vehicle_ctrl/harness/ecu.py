"""Simulated vehicle ECU: the car behind the CAN matrix, for HIL tests and closed-loop case runs.

It speaks dbc/vehicle.dbc: takes CONTROL_CMD frames (checking counters and
checksums like the car's gateway would; invalid frames are counted and
ignored), integrates the ego with the bicycle model using the REAL-CAR
parameter set (the policy was trained on the simulation set, so it sees
model mismatch), with actuator dynamics (steering rate limit and
first-order lag, acceleration lag, a transport delay) and optional sensor
noise, and sends EGO_MOTION / EGO_POSE (100 Hz) and VEHICLE_STATUS (50 Hz).

The gateway drops to manual when valid command frames stop for more than
`command_timeout`, and on a brake press or steering override; scripted
driver actions and fault injection come from the configuration.
In manual the car coasts (or brakes at `manual_brake` while the pedal is
pressed) and the wheel returns to straight. What a gateway does when the
commands stop differs between cars: `on_command_timeout = "coast"` hands
the car to the driver rolling, `"brake"` also brakes at `timeout_brake`
to a standstill (until the driver switches autonomy on again or brakes).
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np
import torch

from ..can import vehicle
from ..can.codec import CanCodec, FrameError
from ..can.parser import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, GEAR_DRIVE, MessageState
from ..core import dynamics
from ..core.paths import get_path

COMMAND_TIMEOUT_ACTIONS = ("coast", "brake")
DRIVER_ACTIONS = ("mode_on", "mode_off", "brake_on", "brake_off", "steer_on", "steer_off", "gear_neutral", "gear_drive")
FAULT_KINDS = (
    "drop",
    "freeze_counter",
    "corrupt_checksum",
    "silence",
    "error_frames",
    "no_actuation",
)  # no_actuation: the gateway ignores commands
ECU_MESSAGES = vehicle.CAR_MESSAGES
GEAR_NEUTRAL = 2


@dataclass(frozen=True)
class DriverAction:
    t: float  # s after the ECU started
    action: str

    def __post_init__(self) -> None:
        if self.action not in DRIVER_ACTIONS:
            raise ValueError(f"driver action must be one of {', '.join(DRIVER_ACTIONS)}, got {self.action!r}")


@dataclass(frozen=True)
class Fault:
    kind: str
    start: float  # s after the ECU started
    end: float
    message: str = ""  # for drop / freeze_counter / corrupt_checksum: which message ("" = all)

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {', '.join(FAULT_KINDS)}, got {self.kind!r}")
        if self.message and self.message not in ECU_MESSAGES:
            raise ValueError(f"fault message must be one of {', '.join(ECU_MESSAGES)}, got {self.message!r}")
        if self.end < self.start:
            raise ValueError("fault end before start")

    def active(self, t: float, message: str | None = None) -> bool:
        return self.start <= t < self.end and (message is None or not self.message or self.message == message)

    @classmethod
    def parse(cls, spec: str) -> Fault:
        """KIND:MESSAGE:START:END, e.g. `drop:EGO_POSE:5:6` or `silence::8:9`."""
        parts = spec.split(":")
        if len(parts) != 4:
            raise ValueError(f"fault {spec!r}: expected KIND:MESSAGE:START:END")
        return cls(parts[0], float(parts[2]), float(parts[3]), parts[1])


@dataclass(frozen=True)
class EcuConfig:
    route: str = "left"  # the start pose is on this route's path
    exit_lane: int = 0
    start_s: float = 10.0  # m along the path
    start_v: float = 6.0
    params: str = "real"  # "real" (default: model mismatch) or "sim"
    steer_rate_max: float = 0.8  # rad/s front wheel
    steer_tau: float = 0.1  # s first-order lag
    accel_tau: float = 0.3  # s
    transport_delay: float = 0.04  # s
    command_timeout: float = 0.1  # s without a valid command frame -> manual
    manual_brake: float = -3.0  # m/s^2 while the brake pedal is pressed in manual
    on_command_timeout: str = "coast"  # coast | brake: what the gateway does when valid commands stop
    timeout_brake: float = -3.0  # m/s^2 with on_command_timeout = "brake"
    noise_position: float = 0.0  # m, std
    noise_speed: float = 0.0  # m/s
    noise_heading: float = 0.0  # rad
    seed: int = 0
    auto_mode_at_start: bool = False
    driver: tuple[DriverAction, ...] = ()
    faults: tuple[Fault, ...] = ()

    def __post_init__(self) -> None:
        if self.params not in dynamics.PARAMETER_SETS:
            raise ValueError(f"params must be one of {', '.join(dynamics.PARAMETER_SETS)}")
        if (
            min(self.steer_rate_max, self.steer_tau, self.accel_tau, self.command_timeout) <= 0
            or self.transport_delay < 0
        ):
            raise ValueError("actuator constants and command_timeout must be positive")
        if self.on_command_timeout not in COMMAND_TIMEOUT_ACTIONS:
            raise ValueError(f"on_command_timeout must be coast or brake, got {self.on_command_timeout!r}")
        if not -6.0 <= self.timeout_brake < 0.0:
            raise ValueError(f"timeout_brake must be in [-6, 0) m/s^2, got {self.timeout_brake}")


@dataclass
class _Actuators:
    steer: float = 0.0
    accel: float = 0.0


@dataclass
class EcuStats:
    counts: Counter = field(default_factory=Counter)

    def to_dict(self) -> dict:
        return dict(self.counts)


class SimulatedVehicle:
    """The car: call `on_frame` for every received frame and `step(t)` every 10 ms; send what step returns."""

    PHYSICS_DT = 0.01

    def __init__(self, config: EcuConfig, codec: CanCodec, t0: float) -> None:
        self.config = config
        self.codec = codec
        self.t0 = t0
        self.params = dynamics.PARAMETER_SETS[config.params]
        x, y, phi = get_path(config.route, config.exit_lane).point_at(config.start_s)
        self.state = torch.tensor([config.start_v, 0.0, 0.0, x, y, phi], dtype=torch.float64)
        self.act = _Actuators()
        self.rng = np.random.default_rng(config.seed)
        cmd_spec = codec.spec(vehicle.CONTROL_CMD)
        self.cmd_state = MessageState(cmd_spec.cycle_time_s, cmd_spec.counter_modulo)
        self.cmd_queue: deque[tuple[float, float, float, bool]] = deque()  # (apply time, steer, accel, enable)
        self.cmd_applied = (0.0, 0.0, False)
        self.last_valid_cmd_t: float | None = None
        self.mode_switch = config.auto_mode_at_start
        self.timeout_braking = False  # braking after a command timeout (on_command_timeout = "brake")
        self.brake = False
        self.steer_override = False
        self.gear = GEAR_DRIVE
        self.auto_mode = False
        self.counters: Counter[str] = Counter()
        self.stats = EcuStats()
        self.next_send = {name: t0 for name in ECU_MESSAGES}
        self.periods = {name: codec.spec(name).cycle_time_s for name in ECU_MESSAGES}
        self.driver = sorted(config.driver, key=lambda d: d.t)
        self.driver_index = 0
        self.last_physics_t = t0
        self._bus_off = False
        self.trace: list[tuple[float, ...]] = []  # (t, x, y, phi, v, steer, accel, auto_active)

    # -- rx -------------------------------------------------------------------
    def on_frame(self, t: float, frame_id: int, data: bytes, is_error_frame: bool = False) -> None:
        if is_error_frame:
            return
        spec = self.codec.by_id.get(frame_id)
        if spec is None or spec.name not in vehicle.TX_MESSAGES:
            if spec is None:
                self.stats.counts["rx_unknown"] += 1
            return
        try:
            _, values = self.codec.unpack(frame_id, data)
        except FrameError as exc:
            self.stats.counts[f"cmd_{exc.kind}"] += 1
            return
        if spec.name == vehicle.CONTROLLER_STATUS:
            self.stats.counts["status_frames"] += 1
            return
        if self.cmd_state.accept(t, values) == "bad_counter":
            self.stats.counts["cmd_bad_counter"] += 1
            return
        self.stats.counts["cmd_valid"] += 1
        lo, hi = vehicle.accel_command_range(self.codec)
        steer, accel, enable = vehicle.command_values(values)
        self.last_valid_cmd_t = t
        self.cmd_queue.append((t + self.config.transport_delay, steer, min(max(accel, lo), hi), enable))

    # -- physics and gateway -------------------------------------------------
    def _driver_actions(self, rel: float) -> None:
        while self.driver_index < len(self.driver) and self.driver[self.driver_index].t <= rel:
            a = self.driver[self.driver_index].action
            self.driver_index += 1
            if a == "mode_on":
                self.mode_switch = True
            elif a == "mode_off":
                self.mode_switch = False
            elif a in ("gear_neutral", "gear_drive"):
                self.gear = GEAR_DRIVE if a == "gear_drive" else GEAR_NEUTRAL
            elif a in ("brake_on", "steer_on"):
                setattr(self, "brake" if a == "brake_on" else "steer_override", True)
                self.mode_switch = False  # the gateway disengages on driver action
            else:
                setattr(self, "brake" if a == "brake_off" else "steer_override", False)
            self.stats.counts[f"driver_{a}"] += 1

    def _gateway(self, t: float) -> bool:
        fresh = self.last_valid_cmd_t is not None and t - self.last_valid_cmd_t <= self.config.command_timeout
        if self.mode_switch and not fresh and self.auto_mode:
            self.stats.counts["command_timeout"] += 1
            self.mode_switch = False  # drops to manual; the driver must switch on again
            self.timeout_braking = self.config.on_command_timeout == "brake"
        if self.mode_switch or self.brake:
            self.timeout_braking = False  # the driver has taken over
        self.auto_mode = self.mode_switch and fresh and not self.brake and not self.steer_override
        while self.cmd_queue and self.cmd_queue[0][0] <= t:
            _, s, a, e = self.cmd_queue.popleft()
            self.cmd_applied = (s, a, e)
        blocked = any(f.kind == "no_actuation" and f.active(t - self.t0) for f in self.config.faults)
        return self.auto_mode and self.cmd_applied[2] and not blocked

    def _physics(self, t: float, active: bool) -> None:
        c, dt = self.config, self.PHYSICS_DT
        if active:
            steer_target, accel_target = self.cmd_applied[0], self.cmd_applied[1]
        else:
            steer_target, accel_target = (
                0.0,
                (c.manual_brake if self.brake else c.timeout_brake if self.timeout_braking else 0.0),
            )
        lagged = self.act.steer + (steer_target - self.act.steer) * min(dt / c.steer_tau, 1.0)
        max_step = c.steer_rate_max * dt
        self.act.steer = min(max(lagged, self.act.steer - max_step), self.act.steer + max_step)
        self.act.accel += (accel_target - self.act.accel) * min(dt / c.accel_tau, 1.0)
        u = torch.tensor([self.act.steer, self.act.accel], dtype=torch.float64)
        self.state = dynamics.step(self.state, u, self.params, dt)
        v = self.state.tolist()
        self.trace.append((t, v[3], v[4], v[5], v[0], self.act.steer, self.act.accel, float(active)))

    def step(self, t: float) -> list[tuple[int, bytes, bool]]:
        """Advance to time t; returns the frames due (frame id, data, is_error_frame)."""
        rel = t - self.t0
        self._driver_actions(rel)
        active = self._gateway(t)
        while self.last_physics_t + self.PHYSICS_DT <= t + 1e-9:
            self.last_physics_t += self.PHYSICS_DT
            self._physics(self.last_physics_t, active)
        return self._frames(t, rel, active)

    # -- tx -------------------------------------------------------------------
    def _values(self, name: str, active: bool) -> dict[str, float]:
        c = self.config
        v_x, v_y, r, x, y, phi = self.state.tolist()
        n = self.rng.standard_normal(4) if (c.noise_position or c.noise_speed or c.noise_heading) else np.zeros(4)
        if name == vehicle.EGO_MOTION:
            return vehicle.ego_motion(v_x + c.noise_speed * n[0], v_y, r, self.act.accel)[1]
        if name == vehicle.EGO_POSE:
            heading = math.atan2(math.sin(phi + c.noise_heading * n[3]), math.cos(phi + c.noise_heading * n[3]))
            return vehicle.ego_pose(x + c.noise_position * n[1], y + c.noise_position * n[2], heading)[1]
        auto_mode = self.mode_switch and not self.brake and not self.steer_override
        return vehicle.vehicle_status(self.act.steer, auto_mode, self.brake, self.steer_override, active, self.gear)[1]

    def _frames(self, t: float, rel: float, active: bool) -> list[tuple[int, bytes, bool]]:
        faults = self.config.faults
        if any(f.kind == "silence" and f.active(rel) for f in faults):
            return []
        frames = []
        if any(f.kind == "error_frames" and f.active(rel) for f in faults):
            frames.append((CAN_ERR_BUSOFF, bytes(8), True))
            self._bus_off = True
        elif self._bus_off:  # the controller chip recovered (restart-ms): report it once
            frames.append((CAN_ERR_RESTARTED, bytes(8), True))
            self._bus_off = False
        for name in ECU_MESSAGES:
            if t + 1e-9 < self.next_send[name]:
                continue
            self.next_send[name] += self.periods[name]
            if self.next_send[name] < t:
                self.next_send[name] = t + self.periods[name]
            counter = self.counters[name]
            if not any(f.kind == "freeze_counter" and f.active(rel, name) for f in faults):
                self.counters[name] += 1
            if any(f.kind == "drop" and f.active(rel, name) for f in faults):
                continue
            frame_id, data = self.codec.pack(name, self._values(name, active), counter)
            if any(f.kind == "corrupt_checksum" and f.active(rel, name) for f in faults):
                data = data[:7] + bytes([data[7] ^ 0xA5])
            frames.append((frame_id, data, False))
        return frames
