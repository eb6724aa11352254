"""The controller's logic, free of I/O and clocks: frames and traffic in, frames and poses out.

The real-time service and the lock-step case runner both drive this class
with explicit timestamps, so a recorded drive replays to the same decisions.
One `tick(t)` per command period (20 ms): validate inputs, decide every
model step (policy -> GCBF monitor -> limiter chain), step the state
machine, and emit the CONTROL_CMD frame (and CONTROLLER_STATUS at 10 Hz).
When to decide is `schedule.DecisionSchedule`'s; the latched controlled
stop, its steering and its release are `stops.ControlledStop`'s.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from ..can import vehicle
from ..can.codec import CanCodec
from ..can.parser import EgoState, EgoStateReader
from ..core.observation import all_vehicles, select_relevant
from ..core.paths import get_path, path_index
from ..policy.format import LoadedPolicy, output_usable
from ..policy.step import build_policy_step
from ..safety.lane_keep import LaneKeepingSteer
from ..safety.limiter import LimiterChain
from ..safety.monitor import FALLBACK, PASSED, REPLACED, YIELDED, GcbfMonitor, MonitorConfig
from ..tomlconfig import ConfigError
from ..twin_link.schema import EgoPose, Traffic
from .config import ControllerConfig
from .schedule import DecisionSchedule
from .state_machine import Health, Reason, State, StateMachine, Transition
from .stops import Command, ControlledStop

# Engaged, the gateway must report actuating (VEHICLE_STATUS.AUTO_ACTIVE) within this: its transport delay and
# one status cycle, with room. Past it the driver, not the controller, has the car: disengage (GATEWAY_INACTIVE).
GATEWAY_GRACE_S = 0.3
MONITOR_CODES = {
    PASSED: 0,
    REPLACED: 1,
    YIELDED: 1,
    FALLBACK: 2,
}  # a yield replaces the action too (the DBC's 2-bit field)


@dataclass(frozen=True)
class Decision:
    command: Command  # the engaged command it plans (limited, enabled)
    record: dict  # what the recording keeps of it


@dataclass
class TickOutput:
    frames: list[tuple[str, dict[str, float]]] = field(default_factory=list)
    ego_pose: EgoPose | None = None
    decision: dict | None = None
    transition: Transition | None = None


def ticks_per_decision(model_step: float, command_rate_hz: float) -> int:
    """Command periods per model step; the policy's step must be a whole number of them."""
    n = round(model_step * command_rate_hz)
    if n < 1 or abs(n - model_step * command_rate_hz) > 1e-6:
        raise ConfigError(
            f"[loop] command_rate_hz = {command_rate_hz:g}: the policy's model step of {model_step:g} s "
            "is not a whole number of command periods"
        )
    return n


def build_monitor(
    config: ControllerConfig, policy: LoadedPolicy, on_build: Callable[[], None] | None = None
) -> GcbfMonitor | None:
    """The GCBF monitor for this config and policy (alpha and m from the policy unless configured); None when
    disabled."""
    mcfg, meta = config.monitor, policy.metadata
    if not mcfg.enabled:
        return None
    monitor_config = MonitorConfig(
        alpha=mcfg.alpha or meta.alpha,
        m=mcfg.m or meta.m,
        dt=meta.model_step,
        n_vehicles=mcfg.n_vehicles,
        backend=mcfg.backend,
    )
    monitor = GcbfMonitor(monitor_config, scaling=meta.scaling, on_build=on_build)
    monitor.drive_route(config.route.movement)
    return monitor


class Controller:
    def __init__(
        self,
        config: ControllerConfig,
        policy: LoadedPolicy,
        codec: CanCodec,
        on_build: Callable[[], None] | None = None,
    ) -> None:
        """`on_build` is called before a compiled graph (monitor, policy step) must be built, not loaded."""
        self.config = config
        self.policy = policy
        meta = policy.metadata
        self.scaling = meta.scaling
        self.model_step = meta.model_step
        self.monitor = build_monitor(config, policy, on_build)
        self.policy_step, self.policy_backend = build_policy_step(policy, config.policy.backend, on_build)
        self.limiter = LimiterChain(config.limits)
        self.reader = EgoStateReader(codec, config.can.timeout_periods)
        self.sm = StateMachine()
        self.route = (config.route.movement, config.route.exit_lane)
        self.path_index = path_index(*self.route)
        path = get_path(*self.route)
        self.path_length = path.length
        self._path_tensor = torch.tensor(self.path_index)
        self.traffic: Traffic | None = None
        self._monitor_vehicles = (np.zeros((0, 4)), np.zeros((0, 2)))  # of the newest traffic message
        self.traffic_rx_t = -math.inf
        self.tick_period = 1.0 / config.loop.command_rate_hz
        self.status_every = int(round(config.loop.command_rate_hz / config.loop.status_rate_hz))
        self.ticks = 0
        self.schedule = DecisionSchedule(
            meta.model_step, self.tick_period, ticks_per_decision(meta.model_step, config.loop.command_rate_hz)
        )
        lane_keep = LaneKeepingSteer(path, config.limits.wheelbase) if config.fallback.keep_lane else None
        self.stop = ControlledStop(
            config.fallback, config.monitor.release_after, self.limiter, lane_keep, self.tick_period
        )
        self.pose_seq = 0
        self.sent = Command()  # the last command put in a frame
        self.planned = Command()  # the engaged command from the last decision
        self.last_verdict = "none"
        self.last_lag = 0.0
        self.counts = {
            "decisions": 0,
            "interventions": 0,
            "monitor_fallbacks": 0,
            "fallbacks": 0,
            "deadline_misses": 0,
            "policy_nan": 0,
            "policy_out_of_range": 0,
        }
        self._flags = {
            "policy_nan": False,
            "policy_out_of_range": False,
            "monitor_fallback": False,
            "deadline_missed": False,
            "route_complete": False,
            "monitor_clear": False,
        }
        self.engaged_since = math.inf  # when the controller last became ENGAGED

    # -- inputs ---------------------------------------------------------------
    def on_can(
        self,
        t: float,
        frame_id: int,
        data: bytes,
        is_error_frame: bool = False,
        is_extended_id: bool = False,
        is_fd: bool = False,
    ) -> None:
        self.reader.update(t, frame_id, data, is_error_frame, is_extended_id, is_fd)

    def on_traffic(self, traffic: Traffic, t: float) -> None:
        self.traffic, self.traffic_rx_t = traffic, t
        if self.monitor is not None:
            self._monitor_vehicles = all_vehicles(self.traffic.arrays)  # once per message, not on the decision's path

    def traffic_state(self, t: float) -> tuple[bool, bool]:
        """(valid, stale) of the newest traffic message at time t."""
        stale = t - self.traffic_rx_t > self.config.twin.traffic_timeout
        return (not stale and self.traffic is not None and self.traffic.valid), stale

    # -- one tick -------------------------------------------------------------
    def tick(self, t: float, lag: float = 0.0) -> TickOutput:
        """Everything for one command period at time t; `lag` is how late this tick started."""
        out = TickOutput()
        ego = self.reader.ego_state(t)
        traffic_ok, traffic_stale = self.traffic_state(t)
        if self.schedule.due(self.ticks, t):
            late = lag > self.config.loop.deadline_tolerance
            self._flags["deadline_missed"] = late
            self.counts["deadline_misses"] += int(late)
            self.last_lag = lag
            decision = self.decide(t, ego, traffic_ok)
            if decision is not None:
                self.planned, out.decision = decision.command, decision.record
            self.schedule.decided(self.ticks, t, t - self.traffic_rx_t if self.traffic is not None else None)
            if ego.valid:
                self.pose_seq += 1
                out.ego_pose = EgoPose(self.pose_seq, t, ego.x, ego.y, ego.phi, max(ego.v_x, 0.0), *self.route)
        gateway_lost = (
            self.sm.state == State.ENGAGED and t - self.engaged_since > GATEWAY_GRACE_S and not ego.auto_active
        )
        health = Health(
            ego_valid=ego.valid,
            traffic_valid=traffic_ok,
            traffic_stale=traffic_stale,
            auto_mode=ego.auto_mode,
            brake=ego.brake_pressed,
            steer_override=ego.steer_override,
            in_drive=ego.in_drive,
            gateway_lost=gateway_lost,
            **self._flags,
        )
        out.transition = self.sm.update(t, health)
        if out.transition and out.transition.new == State.ENGAGED:
            self.engaged_since = t
        if out.transition and out.transition.new == State.FALLBACK:
            self.counts["fallbacks"] += 1
        cmd = self._command(ego)
        out.frames.append(vehicle.control_cmd(cmd.steer, cmd.accel, cmd.enable))
        if self.ticks % self.status_every == 0:
            out.frames.append(
                vehicle.controller_status(
                    int(self.sm.state),
                    self.monitor is not None,
                    MONITOR_CODES.get(self.last_verdict, 3),
                    int(self.sm.reason),
                    self.last_lag * 1000.0,
                )
            )
        self.ticks += 1
        self.sent = cmd
        return out

    @property
    def deadline_missed(self) -> bool:
        """Whether the last decision started too late (the service pings the watchdog only while it did not)."""
        return self._flags["deadline_missed"]

    def fault(self, t: float, reason: Reason) -> Transition | None:
        return self.sm.fault(t, reason)

    def command_refused(self, t: float) -> Transition | None:
        """The tx guard refused this tick's enabled command: none of it left (an inactive frame went instead).

        Engaged, the car stops under control (FALLBACK, from its measured
        state: the refused values are forgotten); a refused stop is a FAULT.
        """
        self.sent = Command()
        return (
            self.sm.stop(t, Reason.TX_REFUSED)
            if self.sm.state == State.ENGAGED
            else self.sm.fault(t, Reason.TX_REFUSED)
        )

    def inactive_frame(self) -> vehicle.Frame:
        return vehicle.inactive(vehicle.measured_steer(self.reader.parser.values(vehicle.VEHICLE_STATUS)))

    # -- decision -------------------------------------------------------------
    def decide(self, t: float, ego: EgoState, traffic_ok: bool) -> Decision | None:
        """One pass of the pipeline (observation -> policy -> output check -> monitor -> limiters); None without valid
        inputs."""
        for flag in ("policy_nan", "policy_out_of_range", "monitor_fallback", "monitor_clear"):
            self._flags[flag] = False
        if not (ego.valid and traffic_ok):
            return None
        t0 = time.perf_counter()
        ego_vector = ego.state_vector()
        state = torch.tensor(ego_vector, dtype=torch.float64)
        veh8, _, _ = select_relevant(ego.x, ego.y, self.route[0], self.traffic.arrays)
        obs, self._progress, a0, a1 = self.policy_step(state, self._path_tensor, torch.from_numpy(veh8))
        proposed = (self.scaling.steer_scale * a0, self.scaling.accel_scale * a1 + self.scaling.accel_offset)
        nan = not (math.isfinite(a0) and math.isfinite(a1))
        out_of_range = not nan and not output_usable(a0, a1)
        for flag, value in (("policy_nan", nan), ("policy_out_of_range", out_of_range)):
            self._flags[flag] = value
            self.counts[flag] += int(value)
        self._flags["route_complete"] = self._progress >= self.path_length - self.config.loop.route_complete_margin
        if self.monitor is not None:
            in_stop = self.sm.state == State.FALLBACK and self.sm.reason == Reason.MONITOR_FALLBACK
            stop = self.monitor.brake(ego_vector, self.sent.steer, *self._monitor_vehicles) if in_stop else None
            verdict = self.monitor.check(ego_vector, proposed, *self._monitor_vehicles, otherwise=stop)
            action, vrec = verdict.action, verdict.to_record()
            self.last_verdict = verdict.verdict
            if stop is not None:
                self.stop.brake_steer = stop.action[0]
                vrec["stop"] = stop.to_record()
                self._flags["monitor_clear"] = self.stop.may_end(ego, verdict.verdict)
            else:
                self.stop.passes = 0
                if verdict.verdict == FALLBACK:
                    self.stop.brake_steer = verdict.action[0]  # the stop this latches starts on the candidate it chose
        else:
            action = proposed if not (nan or out_of_range) else (self.sent.steer, self.config.fallback.decel)
            vrec = {"verdict": "off"}
            self.last_verdict = "none"
        self._flags["monitor_fallback"] = self.last_verdict == FALLBACK
        self.counts["decisions"] += 1
        self.counts["interventions"] += int(self.last_verdict not in (PASSED, "none"))
        self.counts["monitor_fallbacks"] += int(self.last_verdict == FALLBACK)
        prev = self._previous_for_limiter(ego)
        since = self.schedule.since_last(self.ticks, t)
        limited = self.limiter.apply(action[0], action[1], prev.steer, prev.accel, ego.v_x, since)
        record = {
            "state": self.sm.state.name,
            "ego": ego_vector,
            "obs": np.round(obs.astype(np.float64), 6).tolist(),
            "policy_action": [a0, a1],
            "proposed": list(proposed),
            "monitor": vrec,
            "limiter": limited.acted,
            "command": [limited.steer, limited.accel],
            "progress": self._progress,
            "traffic_seq": self.traffic.seq,
            "ego_age_ms": (t - ego.stamp) * 1000.0,
            "traffic_age_ms": (t - self.traffic_rx_t) * 1000.0,
            "compute_ms": (time.perf_counter() - t0) * 1000.0,
        }
        return Decision(Command(limited.steer, limited.accel, True), record)

    def _previous_for_limiter(self, ego: EgoState) -> Command:
        """The last sent command while active; the vehicle's own state while inactive (no jump on engagement)."""
        if self.sent.enable:
            return self.sent
        return Command(ego.steer_meas, ego.a_x, False)

    # -- command per state --------------------------------------------------
    def _command(self, ego: EgoState) -> Command:
        state = self.sm.state
        override = ego.brake_pressed or ego.steer_override or not ego.auto_mode
        if state == State.ENGAGED:
            return self.planned
        if state == State.FALLBACK and not override:
            return self.stop.command(ego, self.sm.reason == Reason.MONITOR_FALLBACK, self.sent)
        return Command(ego.steer_meas if ego.valid else 0.0, 0.0, False)
