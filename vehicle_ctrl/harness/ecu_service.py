"""`vehicle-ctrl ecu-sim --config FILE`: the simulated vehicle as its own process on a real bus.

Runs SimulatedVehicle on a 100 Hz absolute schedule against any python-can
bus. On SIGTERM (or after --duration) it prints a JSON summary (frames
received, invalid command frames by kind, gateway timeouts, driver actions,
final state) to stdout and exits 0. When its clock starts (the zero of the
driver actions' and faults' times) it says so on stderr.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from dataclasses import dataclass, field

import can

from ..can.codec import CanCodec
from ..runtime.config import CanSection
from ..runtime.realtime import Ratekeeper
from ..signals import StopFlag
from ..tomlconfig import ConfigError, load
from .ecu import EcuConfig, Fault, SimulatedVehicle


@dataclass(frozen=True)
class EcuServiceConfig:
    can: CanSection = field(default_factory=lambda: CanSection(interface="virtual", channel="vcan0"))
    vehicle: EcuConfig = field(default_factory=EcuConfig)


def run(config_path: str | None, faults: list[str], duration: float) -> int:
    try:
        cfg = load(EcuServiceConfig, config_path)
        extra = tuple(Fault.parse(f) for f in faults)
        vehicle_cfg = dataclasses.replace(cfg.vehicle, faults=cfg.vehicle.faults + extra)
    except (ConfigError, ValueError) as exc:
        print(f"vehicle-ctrl ecu-sim: {exc}", file=sys.stderr)
        return 2
    stop = StopFlag()
    codec = CanCodec()
    try:
        bus = can.Bus(interface=cfg.can.interface, channel=cfg.can.channel)
    except (can.CanError, OSError, ValueError) as exc:
        print(f"vehicle-ctrl ecu-sim: cannot open {cfg.can.interface}:{cfg.can.channel}: {exc}", file=sys.stderr)
        return 1
    start = time.monotonic()
    ecu = SimulatedVehicle(vehicle_cfg, codec, start)
    # Driver actions and faults are timed from here; a test harness waits for this line.
    print(json.dumps({"event": "started", "start_monotonic": start}), file=sys.stderr, flush=True)
    rk = Ratekeeper(1.0 / ecu.PHYSICS_DT)
    try:
        while not stop.requested and (duration <= 0 or time.monotonic() - start < duration):
            rk.keep_time()
            now = time.monotonic()
            while (msg := bus.recv(0.0)) is not None:
                ecu.on_frame(now, msg.arbitration_id, bytes(msg.data), msg.is_error_frame)
            for frame_id, data, is_err in ecu.step(now):
                try:
                    bus.send(
                        can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, is_error_frame=is_err)
                    )
                except can.CanError:
                    ecu.stats.counts["tx_error"] += 1
    finally:
        bus.shutdown()
    v = ecu.state.tolist()
    print(
        json.dumps(
            {
                "ecu": ecu.stats.to_dict(),
                "start_monotonic": start,
                "final": {"v_x": v[0], "x": v[3], "y": v[4], "phi": v[5], "auto_mode": ecu.auto_mode},
                "runtime_s": time.monotonic() - start,
            }
        ),
        flush=True,
    )
    return 0
