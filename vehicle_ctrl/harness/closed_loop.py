"""In-process closed loop with an injected clock: controller + CAN on a virtual bus + simulated ECU + twin.

Every component is the real one (the Controller and its host with the tx
guard and recorder, the CAN codec on python-can `virtual` buses, the
SimulatedVehicle, the TwinSession on libsumo); only the clock is injected,
so a run goes faster than real time and the same inputs give the same
result, bit for bit. Order within one 10 ms step: ECU physics and frames,
ECU reads commands, twin step (10 Hz), controller tick (50 Hz).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np
import torch

from ..can.codec import CanCodec
from ..can.tx import GuardedSender
from ..core import constraints
from ..policy.format import LoadedPolicy
from ..runtime.config import ControllerConfig
from ..runtime.controller import Controller
from ..runtime.host import ControllerHost
from ..runtime.recorder import RecordSink, drive_meta
from ..twin_link import schema
from .ecu import EcuConfig, SimulatedVehicle

T0 = 1000.0  # injected clock start (any value; tests use relative times)
STEP = 0.01
_channels = itertools.count()


@dataclass
class Snapshot:
    """One 0.1 s sample of the run: the true ego state (ECU) and the twin's vehicles."""

    t: float
    ego: list[float]  # v_x, v_y, r, x, y, phi
    vehicles: list[tuple[str, float, float, float, float]]  # id, x, y, v, phi
    state: str
    verdict: str
    min_distance: float


@dataclass
class LoopResult:
    snapshots: list[Snapshot] = field(default_factory=list)
    transitions: list[dict] = field(default_factory=list)


TrafficFilter = Callable[[float, bytes], "bytes | None"]


class ClosedLoop:
    def __init__(
        self,
        ctrl_config: ControllerConfig,
        policy: LoadedPolicy,
        ecu_config: EcuConfig,
        session,
        recorder: RecordSink | None = None,
        traffic_filter: TrafficFilter | None = None,
        twin_phase: int = 0,
    ) -> None:
        """`twin_phase`: the 10 ms step (0-9) within each 0.1 s at which the twin steps and publishes;
        on the car the twin's phase against the controller's ticks is arbitrary."""
        self.codec = CanCodec()
        channel = f"closed_loop_{next(_channels)}"
        self.ctrl_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.ecu_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.controller = Controller(ctrl_config, policy, self.codec)
        self.sender = GuardedSender(self.ctrl_bus, self.codec)
        self.host = ControllerHost(self.controller, self.ctrl_bus, self.sender, recorder)
        self.ecu = SimulatedVehicle(ecu_config, self.codec, T0)
        self.session = session
        self.recorder = recorder
        self.traffic_filter = traffic_filter
        self.twin_phase = twin_phase
        self.pose = None
        self.k = 0
        self._stall_lag = 0.0
        self.result = LoopResult()
        if recorder:
            recorder.event("meta", T0, **drive_meta(ctrl_config, policy, self.codec), clock="injected")

    @property
    def t(self) -> float:
        return T0 + self.k * STEP

    def close(self) -> None:
        self.host.stop_record(self.t, ecu=self.ecu.stats.to_dict())
        self.ctrl_bus.shutdown()
        self.ecu_bus.shutdown()

    def _ecu_io(self, t: float) -> None:
        for frame_id, data, is_err in self.ecu.step(t):
            self.ecu_bus.send(
                can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, is_error_frame=is_err)
            )
        while (msg := self.ecu_bus.recv(0.0)) is not None:
            self.ecu.on_frame(t, msg.arbitration_id, bytes(msg.data), msg.is_error_frame)

    def _twin_step(self, t: float) -> None:
        if self.pose is not None:
            self.session.on_ego_pose(self.pose, t)
        raw = self.session.advance(t, t)
        if self.traffic_filter is not None:
            raw = self.traffic_filter(t - T0, raw)
            if raw is None:
                return
        try:
            traffic, body = schema.decode_traffic_message(raw)
        except schema.SchemaError:
            return
        self.host.take_traffic(traffic, body, t)
        self._snapshot(t)

    def _snapshot(self, t: float) -> None:
        ego = self.ecu.state.tolist()
        vehicles = [(v.id, v.x, v.y, v.v, v.phi) for v in self.session.world.vehicles()]
        d = math.inf
        if vehicles:
            veh = torch.tensor([[v[1], v[2], v[3], v[4]] for v in vehicles], dtype=torch.float64)
            d = float(constraints.pair_distances(torch.tensor(ego, dtype=torch.float64), veh).min())
        self.result.snapshots.append(
            Snapshot(t - T0, ego, vehicles, self.controller.sm.state.name, self.controller.last_verdict, d)
        )

    def _world_step(self, t: float) -> None:
        """The car every 10 ms, the twin once per 0.1 s at its phase: what goes on whether the controller runs or
        not."""
        self._ecu_io(t)
        if self.k % 10 == self.twin_phase:
            self._twin_step(t)

    def step(self) -> None:
        t = self.t
        self._world_step(t)
        if self.k % 2 == 0:
            self.host.drain_can(t)
            out = self.host.step(t, self._stall_lag)
            self._stall_lag = 0.0
            if out.ego_pose is not None:
                self.pose = out.ego_pose
            if out.transition is not None:
                self.result.transitions.append(out.transition.to_record() | {"t": t - T0})
        self.k += 1

    def stall_controller(self, seconds: float) -> None:
        """The controller misses its ticks for `seconds` while the car and the twin go on, as in a process stall.

        Its next tick starts that late (the lag the rate keeper reports after a
        stall that restarted its schedule); the ticks in between never happen.
        """
        for _ in range(int(round(seconds / STEP))):
            self._world_step(self.t)
            self.k += 1
        self._stall_lag = seconds

    def run(
        self, duration: float, until: Callable[[ClosedLoop], bool] | None = None, paced: bool = False
    ) -> LoopResult:
        """Step for `duration` s of simulated time (until `until` says done); `paced`: no faster than real time (a live
        view).
        """
        start = time.monotonic()
        for n in range(int(round(duration / STEP))):
            if paced and (ahead := start + n * STEP - time.monotonic()) > 0:
                time.sleep(ahead)
            self.step()
            if until is not None and self.k % 10 == 0 and until(self):
                break
        return self.result


def min_distances(result: LoopResult) -> np.ndarray:
    return np.array([s.min_distance for s in result.snapshots])
