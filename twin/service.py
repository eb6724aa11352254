"""`vehicle-twin`: the SUMO digital twin as a ZeroMQ service.

Real-time mode: steps SUMO on an absolute schedule (0.1 s), publishes traffic
on a PUB socket and takes ego poses from a SUB socket (latest only).
Lock-step mode: a REP socket; each request (optionally carrying an ego pose)
advances one step and is answered with the traffic after it, so closed-loop
runs go faster than real time and deterministically. Endpoints and settings
come from a TOML config (see twin/twin.toml); defaults are loopback.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass, field, replace

import zmq

from vehicle_ctrl.signals import StopFlag
from vehicle_ctrl.tomlconfig import ConfigError, load
from vehicle_ctrl.twin_link import schema
from vehicle_ctrl.twin_link.curve import CurveKeyError, ServerKeys
from vehicle_ctrl.twin_link.endpoint import check_endpoint, is_loopback
from vehicle_ctrl.world.cases import CaseError, load_case
from vehicle_ctrl.world.sumo_world import SumoError, WorldConfig

from .session import SessionConfig, TwinSession

log = logging.getLogger("vehicle_twin")


@dataclass(frozen=True)
class TwinSection:
    mode: str = "realtime"  # realtime | lockstep
    step: float = 0.1  # s of simulated time per step (the SUMO step)
    traffic_endpoint: str = "tcp://127.0.0.1:5555"  # PUB, real-time mode
    ego_endpoint: str = "tcp://127.0.0.1:5556"  # SUB for ego poses, real-time mode
    lockstep_endpoint: str = "tcp://127.0.0.1:5557"  # REP, lock-step mode
    ego_timeout: float = 0.5
    case: str = ""  # a shipped case name or a case file; empty: random traffic
    seed: int = 0
    flow_vph: float = 800.0
    non_yielding: float = 0.0  # share of random traffic that ignores right of way
    warmup_s: float = 100.0
    light: str = "green"
    queue_keep_m: float = 50.0  # held green: stopped vehicles on the red approaches beyond this are removed (0: never)
    max_steps: int = 0  # 0: run until stopped
    curve_keys: str = ""  # folder from `vehicle-ctrl keys`: CURVE on the link (required off loopback); empty: off

    def __post_init__(self) -> None:
        if self.mode not in ("realtime", "lockstep"):
            raise ValueError(f"mode must be 'realtime' or 'lockstep', got {self.mode!r}")
        if abs(self.step - 0.1) > 1e-9:
            raise ValueError("step must be 0.1 s (the SUMO step the networks and policies use)")
        if self.light not in ("green", "cycle"):
            raise ValueError(f"light must be 'green' or 'cycle', got {self.light!r}")
        for key in ("traffic_endpoint", "ego_endpoint", "lockstep_endpoint"):
            check_endpoint(getattr(self, key), key)
        endpoints = (self.lockstep_endpoint,) if self.mode == "lockstep" else (self.traffic_endpoint, self.ego_endpoint)
        if not self.curve_keys and not all(is_loopback(e) for e in endpoints):
            raise ValueError("an endpoint bound off loopback needs curve_keys (a folder made by `vehicle-ctrl keys`)")
        self.world_config()  # the world's own checks (queue_keep_m) at load time, with the file named

    def world_config(self) -> WorldConfig:
        return WorldConfig(
            flow_vph=self.flow_vph,
            warmup_s=self.warmup_s,
            light=self.light,
            non_yielding=self.non_yielding,
            queue_keep_m=self.queue_keep_m,
        )


@dataclass(frozen=True)
class TwinConfig:
    twin: TwinSection = field(default_factory=TwinSection)


def make_session(cfg: TwinSection) -> TwinSession:
    case = load_case(cfg.case) if cfg.case else None
    return TwinSession(SessionConfig(ego_timeout=cfg.ego_timeout, seed=cfg.seed, world=cfg.world_config()), case)


def _socket(ctx: zmq.Context, kind: int, keys: ServerKeys | None) -> zmq.Socket:
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    if keys is not None:
        keys.apply(sock)
    return sock


def run_realtime(cfg: TwinSection, session: TwinSession, stop: StopFlag, keys: ServerKeys | None = None) -> None:
    ctx = zmq.Context.instance()
    pub = _socket(ctx, zmq.PUB, keys)
    pub.setsockopt(zmq.SNDHWM, 10)
    pub.bind(cfg.traffic_endpoint)
    sub = _socket(ctx, zmq.SUB, keys)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RCVHWM, 100)
    sub.setsockopt(zmq.MAXMSGSIZE, schema.MAX_EGO_BYTES)
    sub.bind(cfg.ego_endpoint)
    poller = zmq.Poller()
    poller.register(sub, zmq.POLLIN)
    log.info("realtime: publishing on %s, ego poses on %s", cfg.traffic_endpoint, cfg.ego_endpoint)
    next_step = time.monotonic()
    steps = 0
    while not stop.requested and (cfg.max_steps == 0 or steps < cfg.max_steps):
        # Take ego poses until the step deadline (absolute schedule: no drift).
        while True:
            timeout_ms = max(0.0, (next_step - time.monotonic()) * 1000.0)
            if not poller.poll(timeout_ms):
                break
            while True:
                try:
                    session.on_ego_message(sub.recv(zmq.NOBLOCK), time.monotonic())
                except zmq.Again:
                    break
        now = time.monotonic()
        pub.send(session.advance(now, now), zmq.NOBLOCK)
        steps += 1
        next_step += cfg.step
        if now - next_step > 1.0:  # far behind (suspended?): restart the schedule
            next_step = now + cfg.step
    pub.close(0)
    sub.close(0)


def run_lockstep(cfg: TwinSection, session: TwinSession, stop: StopFlag, keys: ServerKeys | None = None) -> None:
    ctx = zmq.Context.instance()
    rep = _socket(ctx, zmq.REP, keys)
    rep.setsockopt(zmq.MAXMSGSIZE, schema.MAX_EGO_BYTES)
    rep.bind(cfg.lockstep_endpoint)
    log.info("lockstep: serving steps on %s", cfg.lockstep_endpoint)
    steps = 0
    while not stop.requested and (cfg.max_steps == 0 or steps < cfg.max_steps):
        if not rep.poll(100):
            continue
        data = rep.recv()
        now = time.monotonic()
        try:
            _, ego = schema.decode_step(data)
            if ego is not None:
                session.on_ego_pose(ego, now)
        except schema.SchemaError:
            session.counts["step_malformed"] += 1
        rep.send(session.advance(now, now))
        steps += 1
    rep.close(0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="vehicle-twin", description="SUMO digital twin publishing virtual vehicles over ZeroMQ"
    )
    parser.add_argument("--config", help="TOML config (see twin/twin.toml); defaults are embedded")
    parser.add_argument("--case", help="start with a scripted case (name or file) instead of random traffic")
    parser.add_argument("--mode", choices=("realtime", "lockstep"))
    parser.add_argument("--seed", type=int)
    parser.add_argument("--max-steps", type=int)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s vehicle-twin %(levelname)s %(message)s")
    try:
        cfg = load(TwinConfig, args.config).twin
        overrides = {
            k: v
            for k, v in (("case", args.case), ("mode", args.mode), ("seed", args.seed), ("max_steps", args.max_steps))
            if v is not None
        }
        cfg = replace(cfg, **overrides)
        keys = ServerKeys.load(cfg.curve_keys) if cfg.curve_keys else None
        session = make_session(cfg)
    except (ConfigError, CaseError, CurveKeyError, ValueError) as exc:
        print(f"vehicle-twin: {exc}", file=sys.stderr)
        return 2
    except SumoError as exc:
        print(f"vehicle-twin: {exc}", file=sys.stderr)
        return 3
    stop = StopFlag()
    auth = keys.start_authenticator(zmq.Context.instance()) if keys else None
    try:
        (run_lockstep if cfg.mode == "lockstep" else run_realtime)(cfg, session, stop, keys)
    except SumoError as exc:
        print(f"vehicle-twin: {exc}", file=sys.stderr)
        return 3
    except zmq.ZMQError as exc:
        print(f"vehicle-twin: ZeroMQ error: {exc}", file=sys.stderr)
        return 4
    finally:
        log.info("stopping: %s", dict(session.counts))
        session.close()
        if auth is not None:
            auth.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
