"""`vehicle-ctrl run --config FILE`: the real-time controller service on the car PC.

One thread runs the loop on an absolute 50 Hz schedule: drain CAN rx, take
the newest twin message, `Controller.tick`, send frames through the tx
guard, publish the ego pose, ping the watchdog only when healthy. Twin
messages are received and decoded on their own thread (`TrafficReceiver`);
logging and recording go through queues to their own threads.

Exit codes: 0 after SIGTERM, SIGINT or SIGABRT (inactive frames sent,
recording flushed); 1 on FAULT or an OS error at start-up (bus gone, policy
unusable, recording folder not writable: inactive frames first when the bus
is up) so systemd restarts the service; 2 on a bad configuration. Every
exit logs its reason.
"""

from __future__ import annotations

import dataclasses
import gc
import logging
import os
import time
from pathlib import Path

import can
import torch
import zmq

from ..cache import cache_dir
from ..can import vehicle
from ..can.codec import DEFAULT_DBC, CanCodec, DbcError
from ..can.tx import GuardedSender
from ..logs import event
from ..policy.format import LoadedPolicy, PolicyError, load_policy
from ..resources import resolve
from ..signals import StopFlag
from ..tomlconfig import ConfigError
from ..twin_link.client import EgoPublisher, TrafficReceiver, TrafficSubscriber
from ..twin_link.curve import ClientKeys, CurveKeyError
from .config import ControllerConfig, load_config
from .controller import Controller, TickOutput
from .host import ControllerHost
from .realtime import Ratekeeper, configure_process
from .recorder import Fanout, Recorder, drive_meta, prune_drives
from .sdnotify import Notifier
from .state_machine import Reason, State

log = logging.getLogger("vehicle_ctrl.run")


def recording_folder(folder: str) -> Path:
    """A relative folder under systemd's StateDirectory= when it is set (the unit makes the rest read-only), else the
    working directory.
    """
    p = Path(folder)
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return p if p.is_absolute() or not state else Path(state) / p


def open_bus(cfg: ControllerConfig) -> can.BusABC:
    kwargs = {"receive_own_messages": False} if cfg.can.interface == "virtual" else {}
    return can.Bus(interface=cfg.can.interface, channel=cfg.can.channel, **kwargs)


FULL_GC_INTERVAL = 10.0  # s between full collections of what was made after start-up
# Start-up time asked of systemd per compiled graph built (monitor 30-50 s, policy step 15 s on 2 cores)
BUILD_TIMEOUT_S = 300.0


def send_inactive(send, frame=vehicle.inactive, periods: int = 5, period: float = 0.02) -> None:
    """A few explicit inactive frames (ENABLE=0, no acceleration) at the command rate before going away."""
    for _ in range(periods):
        send(frame(), time.monotonic())
        time.sleep(period)


def _live_view(cfg: ControllerConfig, codec: CanCodec):
    """The Foxglove live view when `[foxglove] enabled` (imported only then: the car need not load it)."""
    if not cfg.foxglove.enabled:
        return None
    from ..viewer.live import LiveView

    view = LiveView(cfg.foxglove.port, cfg.foxglove.host, codec)
    event(log, "foxglove live view", url=f"ws://{cfg.foxglove.host}:{view.port}")
    return view


class Service:
    def __init__(self, cfg: ControllerConfig, policy: LoadedPolicy, codec: CanCodec, bus: can.BusABC) -> None:
        self.cfg = cfg
        self.bus = bus
        self.notifier = Notifier()
        # What can fail fast is tried before the graphs are built (up to minutes on a first start).
        curve = ClientKeys.load(resolve(cfg.twin.curve_keys)) if cfg.twin.curve_keys else None
        folder = recording_folder(cfg.recording.folder)
        if cfg.recording.enabled:
            folder.mkdir(parents=True, exist_ok=True)
        build_status = "building a compiled graph: GCBF monitor or policy step (once per code and configuration)"
        self.controller = Controller(
            cfg, policy, codec, on_build=lambda: self.notifier.extend_timeout(BUILD_TIMEOUT_S, build_status)
        )
        self.sender = GuardedSender(bus, codec)
        self.ctx = zmq.Context()
        self.rx = TrafficReceiver(TrafficSubscriber(cfg.twin.traffic_endpoint, self.ctx, curve=curve))
        self.pub = EgoPublisher(cfg.twin.ego_endpoint, self.ctx, curve=curve)
        now = time.monotonic()
        self.recorder = None
        if cfg.recording.enabled:
            for old in prune_drives(folder, cfg.recording.keep_bytes):
                event(log, "removed an old recording to keep the folder within keep_bytes", path=str(old))
            self.recorder = Recorder(folder, cfg.recording.max_bytes, cfg.recording.flush_interval, cfg.can.channel)
        self.live = _live_view(cfg, codec)
        sinks = Fanout(self.recorder, self.live) if self.live else self.recorder
        self.host = ControllerHost(self.controller, bus, self.sender, sinks, wall_clock=True)
        self.ready = False
        self.last_watchdog = 0.0
        if sinks:
            sinks.event("meta", now, **drive_meta(cfg, policy, codec))

    def _healthy(self, now: float) -> bool:
        """Fresh ego input and deadlines met. Twin outages are handled states, not reasons to restart."""
        return self.controller.reader.ego_state(now).valid and not self.controller.deadline_missed

    def loop(self, stop: StopFlag) -> int:
        rk = Ratekeeper(self.cfg.loop.command_rate_hz)
        last_gc = last_full_gc = time.monotonic()
        while not stop.requested:
            lag = rk.keep_time()
            now = time.monotonic()
            self.host.drain_can(now)
            taken = self.rx.take()
            if taken is not None:
                self.host.take_traffic(*taken, now)
            slot = now + self.cfg.loop.send_offset if self.cfg.loop.send_offset > 0 else None
            out = self.host.step(now, lag, slot)
            if out.ego_pose is not None:
                self.pub.publish(out.ego_pose)
            if out.transition is not None:
                self.notifier.status(f"{out.transition.new.name} ({out.transition.reason.name})")
            if self.controller.sm.state == State.FAULT:
                return 1
            if not self.ready and self.controller.reader.ego_state(now).valid:
                self.ready = self.notifier.ready("CAN and policy up, ego state valid") or True
                event(log, "ready", policy=self.controller.policy.metadata.name)
            interval = self.notifier.watchdog_interval
            if interval and now - self.last_watchdog >= interval and self._healthy(now):
                self.notifier.watchdog()
                self.last_watchdog = now
            spare = rk.next_deadline - time.monotonic()
            if now - last_full_gc > FULL_GC_INTERVAL and spare > 0.010:
                # Everything made since start-up (start-up objects are frozen): without this,
                # cycles that survive a young collection would pile up in the older generations.
                gc.collect()
                last_gc = last_full_gc = now
            elif now - last_gc > 1.0 and spare > 0.005:
                gc.collect(0)  # young generation only, and only with time to spare before the deadline
                last_gc = now
        return 0

    def close(self) -> None:
        self.notifier.stopping()
        send_inactive(
            lambda f, now: self.host.emit(now, 0.0, TickOutput(frames=[f]), kind="close"),
            self.controller.inactive_frame,
        )
        self.host.stop_record(time.monotonic(), twin=dict(self.rx.counts))
        if self.recorder:
            self.recorder.close()
        if self.live:
            self.live.close()
        self.rx.close()
        self.pub.close()
        self.ctx.term()


def prepare(config_path: str | None) -> int:
    """Build what a start of this config needs and can cache (the compiled graphs), without the bus: for installs.

    Returns 0 when every configured backend is in use, 1 when a compiled one fell back, 2 on a bad config."""
    try:
        cfg = load_config(config_path)
        codec = CanCodec(resolve(cfg.can.dbc) if cfg.can.dbc else DEFAULT_DBC)
        policy = load_policy(resolve(cfg.policy.path))
        controller = Controller(cfg, policy, codec)  # what a start builds, without the bus
    except (ConfigError, DbcError, PolicyError) as exc:
        print(f"vehicle-ctrl run --prepare: {exc}", flush=True)
        return 2
    monitor = controller.monitor
    monitor_backend = monitor.backend if monitor else "off"
    event(
        log,
        "prepared",
        policy=str(policy.path),
        policy_backend=controller.policy_backend,
        monitor_backend=monitor_backend,
        cache=str(cache_dir()),
    )
    fell_back = (
        monitor is not None and monitor_backend != cfg.monitor.backend
    ) or controller.policy_backend != cfg.policy.backend
    return 1 if fell_back else 0


def run(config_path: str | None, foxglove_port: int | None = None) -> int:
    """`foxglove_port`: serve the live view on it whatever the config says (`vehicle-ctrl run --foxglove`)."""
    try:
        cfg = load_config(config_path)
        if foxglove_port is not None:
            cfg = dataclasses.replace(cfg, foxglove=dataclasses.replace(cfg.foxglove, enabled=True, port=foxglove_port))
        codec = CanCodec(resolve(cfg.can.dbc) if cfg.can.dbc else DEFAULT_DBC)
    except (ConfigError, DbcError) as exc:
        event(log, f"configuration error: {exc}", logging.ERROR)
        print(f"vehicle-ctrl run: {exc}", flush=True)
        return 2
    torch.set_num_threads(1)
    try:
        bus = open_bus(cfg)
    except (can.CanError, OSError, ValueError) as exc:
        event(
            log,
            f"cannot open CAN bus {cfg.can.interface}:{cfg.can.channel}: {exc}",
            logging.ERROR,
            reason=Reason.BUS_GONE.name,
        )
        return 1
    try:
        try:
            policy = load_policy(resolve(cfg.policy.path))
        except PolicyError as exc:
            event(log, f"policy unusable: {exc}", logging.ERROR, reason=Reason.POLICY_UNUSABLE.name)
            sender = GuardedSender(bus, codec)
            send_inactive(lambda f, now: sender.send(*f, now))
            return 1
        try:
            service = Service(cfg, policy, codec, bus)
        except (
            ConfigError,
            CurveKeyError,
            OSError,
            zmq.ZMQError,
        ) as exc:  # config or keys unfit; a folder or port refused
            config_error = isinstance(exc, (ConfigError, CurveKeyError))
            what = "configuration error" if config_error else "cannot start"
            event(log, f"{what}: {exc}", logging.ERROR)
            print(f"vehicle-ctrl run: {what}: {exc}", flush=True)
            sender = GuardedSender(bus, codec)
            send_inactive(lambda f, now: sender.send(*f, now))
            return 2 if config_error else 1
        problems = configure_process(cfg.loop.sched_fifo_priority, cfg.loop.cpu_affinity, cfg.loop.gc_freeze)
        for p in problems:
            event(log, f"real-time set-up not applied: {p}", logging.WARNING)
        monitor = service.controller.monitor
        event(
            log,
            "started",
            policy=str(policy.path),
            interface=cfg.can.interface,
            channel=cfg.can.channel,
            recording=str(service.recorder.path) if service.recorder else None,
            policy_backend=service.controller.policy_backend,
            monitor_backend=monitor.backend if monitor else "off",
        )
        stop = StopFlag()
        code, why = 1, "exception"
        try:
            code = service.loop(stop)
            why = stop.signal_name or f"FAULT ({service.controller.sm.reason.name})"
        finally:
            service.close()
            event(log, "stopped", code=code, reason=why, counts=service.controller.counts)
        return code
    finally:
        bus.shutdown()
