"""The latched controlled stop: its deceleration, its steering by cause, and when a monitor stop may end."""

from __future__ import annotations

from dataclasses import dataclass

from ..can.parser import EgoState
from ..safety.lane_keep import LaneKeepingSteer
from ..safety.limiter import LimiterChain
from ..safety.monitor_stop import STOPPED_SPEED, StopRelease
from .config import FallbackSection


@dataclass
class Command:
    steer: float = 0.0
    accel: float = 0.0
    enable: bool = False


class ControlledStop(StopRelease):
    def __init__(
        self,
        config: FallbackSection,
        release_after: int,
        limiter: LimiterChain,
        lane_keep: LaneKeepingSteer | None,
        tick_period: float,
    ) -> None:
        super().__init__(release_after)
        self.config, self.limiter = config, limiter
        self.lane_keep, self.tick_period = lane_keep, tick_period
        self.brake_steer = 0.0  # rad: the steering of the monitor's braking choice, for a stop its fallback latched

    def may_end(self, ego: EgoState, verdict: str) -> bool:
        return self.release_due(ego.v_x, verdict)

    def command(self, ego: EgoState, monitor_stop: bool, sent: Command) -> Command:
        """This tick's stop command: deceleration built up through the jerk limit, steering by cause.

        A monitor stop steers by the monitor: at each decision of the stop it chooses again among its braking
        candidates (`GcbfMonitor.brake`: of those that stay clear, the one nearest the steering now, else the least
        violating that keeps the road), starting from the candidate of the decision that latched it: a held steering
        or a held candidate goes stale as the scene changes, and steering back into the lane undoes the choice
        (docs/decisions/stops-and-links.md). Every other stop (stale or invalid traffic, missed deadline, an unusable
        policy output, route complete, a refused command) comes without a checked scene, and there the stop follows the
        route (`LaneKeepingSteer`) while the pose is valid and the car moves, through the same limiter chain as any
        command. Without a pose, or once stopped, the steering is held.
        """
        decel = self.config.emergency_decel if monitor_stop else self.config.decel
        stopped = ego.valid and ego.v_x < STOPPED_SPEED
        target = self.config.stop_hold if stopped else decel
        prev = sent if sent.enable else Command(ego.steer_meas, ego.a_x, True)
        steer = prev.steer
        if monitor_stop and ego.valid and not stopped:
            steer = self.brake_steer
        elif self.lane_keep is not None and ego.valid and not stopped:
            steer = self.lane_keep.steer(ego.x, ego.y, ego.phi, ego.v_x)
        lim = self.limiter.apply(steer, target, prev.steer, prev.accel, ego.v_x, self.tick_period)
        return Command(lim.steer, lim.accel, True)
