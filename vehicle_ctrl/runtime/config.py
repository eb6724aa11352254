"""The controller's TOML configuration (systemd/vehicle-ctrl.toml documents every key)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..core.geometry import MOVEMENTS
from ..safety import MONITOR_BACKENDS
from ..safety.limiter import LimiterConfig
from ..safety.monitor_stop import CONTROLLER_RELEASE_AFTER
from ..tomlconfig import load
from ..twin_link.endpoint import check_endpoint, is_loopback

INTERFACES = ("socketcan", "virtual", "udp_multicast")
POLICY_BACKENDS = ("torchscript", "compile")


@dataclass(frozen=True)
class CanSection:
    interface: str = "socketcan"
    channel: str = "can0"
    dbc: str = ""  # empty: the project's dbc/vehicle.dbc
    timeout_periods: int = 5  # an rx message is stale after this many cycle times without a good frame

    def __post_init__(self) -> None:
        if self.interface not in INTERFACES:
            raise ValueError(f"interface must be one of {', '.join(INTERFACES)}, got {self.interface!r}")
        if not 2 <= self.timeout_periods <= 100:
            raise ValueError(f"timeout_periods must be in 2..100, got {self.timeout_periods}")


@dataclass(frozen=True)
class TwinSection:
    traffic_endpoint: str = "tcp://127.0.0.1:5555"
    ego_endpoint: str = "tcp://127.0.0.1:5556"
    traffic_timeout: float = 0.3  # s: 3 twin steps without a message -> stale
    curve_keys: str = ""  # folder from `vehicle-ctrl keys`: CURVE on the link (required off loopback); empty: off

    def __post_init__(self) -> None:
        if not 0.05 <= self.traffic_timeout <= 5.0:
            raise ValueError(f"traffic_timeout must be in [0.05, 5] s, got {self.traffic_timeout}")
        for key in ("traffic_endpoint", "ego_endpoint"):
            check_endpoint(getattr(self, key), key)
        if not self.curve_keys and not all(is_loopback(e) for e in (self.traffic_endpoint, self.ego_endpoint)):
            raise ValueError("an endpoint off this host needs curve_keys (a folder made by `vehicle-ctrl keys`)")


@dataclass(frozen=True)
class PolicySection:
    path: str = "models/gcbf_mbpo"  # NAME or NAME.pt, with NAME.json beside it (the shipped GCBF-MBPO policy)
    backend: str = "torchscript"  # torchscript | compile (observation and network in one AOTInductor graph, needs g++)

    def __post_init__(self) -> None:
        if self.backend not in POLICY_BACKENDS:
            raise ValueError(f"backend must be {' or '.join(POLICY_BACKENDS)}, got {self.backend!r}")


@dataclass(frozen=True)
class RouteSection:
    movement: str = "left"
    exit_lane: int = 0

    def __post_init__(self) -> None:
        if self.movement not in MOVEMENTS or self.exit_lane not in (0, 1, 2):
            raise ValueError(
                f"route must be left/straight/right with exit_lane 0..2, got {self.movement!r}/{self.exit_lane!r}"
            )


@dataclass(frozen=True)
class MonitorSection:
    enabled: bool = True
    alpha: float = 0.0  # 0: take alpha from the policy metadata
    m: int = 0  # 0: take m from the policy metadata
    n_vehicles: int = 16
    # trace | compile (AOTInductor: about 5x faster checks, needs g++, builds once in 30-50 s) | eager
    backend: str = "trace"
    # Decisions at standstill in a row the policy's own action must pass to end a monitor stop; 0: latched
    release_after: int = CONTROLLER_RELEASE_AFTER

    def __post_init__(self) -> None:
        if not (
            0.0 <= self.alpha <= 1.0
            and 0 <= self.m <= 20
            and 1 <= self.n_vehicles <= 64
            and 0 <= self.release_after <= 100
        ):
            raise ValueError("alpha in [0, 1], m in 0..20, n_vehicles in 1..64, release_after in 0..100")
        if self.backend not in MONITOR_BACKENDS:
            raise ValueError(f"backend must be trace, compile or eager, got {self.backend!r}")


@dataclass(frozen=True)
class FallbackSection:
    decel: float = -3.0  # m/s^2 controlled stop (stale input, deadline, route complete)
    emergency_decel: float = -4.0  # m/s^2 when the monitor found no safe action: the braking it assumed
    stop_hold: float = -1.5  # m/s^2 once stopped (Autoware's stop_hold_acceleration)
    # Steer along the route while stopping (pose valid; a monitor stop the monitor steers); False: hold
    keep_lane: bool = True

    def __post_init__(self) -> None:
        if not all(-4.0 <= a < 0.0 for a in (self.decel, self.emergency_decel, self.stop_hold)):
            raise ValueError("fallback decel, emergency_decel and stop_hold must be in [-4, 0) m/s^2")


@dataclass(frozen=True)
class LoopSection:
    command_rate_hz: float = 50.0
    status_rate_hz: float = 10.0
    deadline_tolerance: float = 0.05  # s a decision may start late before it counts as missed
    sched_fifo_priority: int = 0  # 0: no real-time priority; 1..99 SCHED_FIFO when permitted
    cpu_affinity: tuple[int, ...] = ()
    gc_freeze: bool = True
    route_complete_margin: float = 10.0  # m before the path end where the drive is complete
    send_offset: float = 0.010  # s after each tick when its frames leave (a fixed send slot); 0: as soon as computed

    def __post_init__(self) -> None:
        if self.command_rate_hz not in (50.0, 100.0) or self.status_rate_hz != 10.0:
            raise ValueError("command_rate_hz must be 50 or 100 and status_rate_hz 10 (the DBC cycle times)")
        if not 0 <= self.sched_fifo_priority <= 99:
            raise ValueError("sched_fifo_priority must be in 0..99")
        if not 0.0 <= self.send_offset < 1.0 / self.command_rate_hz:
            raise ValueError(
                f"send_offset must be in [0, {1.0 / self.command_rate_hz:g}) s (within one command period)"
            )


@dataclass(frozen=True)
class RecordingSection:
    enabled: bool = True
    # relative: under $STATE_DIRECTORY when systemd sets it (StateDirectory=), else the working directory
    folder: str = "recordings"
    max_bytes: int = 50_000_000  # per file before rotation
    flush_interval: float = 0.2  # s: a crash loses at most this much
    keep_bytes: int = 20_000_000_000  # older drives are removed at start-up until the folder holds at most this

    def __post_init__(self) -> None:
        if self.max_bytes < 10_000 or not 0.01 <= self.flush_interval <= 1.0:
            raise ValueError("max_bytes >= 10000 and flush_interval in [0.01, 1] s")
        if self.keep_bytes < 10 * self.max_bytes:
            raise ValueError(
                f"keep_bytes must be at least 10 x max_bytes ({10 * self.max_bytes}), got {self.keep_bytes}"
            )


@dataclass(frozen=True)
class FoxgloveSection:
    # A Foxglove WebSocket live view of the drive (off on the car unless a test engineer wants it)
    enabled: bool = False
    host: str = "127.0.0.1"  # loopback unless the viewer is on another machine
    port: int = 8765

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in 0..65535 (0: any free port), got {self.port}")


@dataclass(frozen=True)
class ControllerConfig:
    can: CanSection = field(default_factory=CanSection)
    twin: TwinSection = field(default_factory=TwinSection)
    policy: PolicySection = field(default_factory=PolicySection)
    route: RouteSection = field(default_factory=RouteSection)
    monitor: MonitorSection = field(default_factory=MonitorSection)
    limits: LimiterConfig = field(default_factory=LimiterConfig)
    fallback: FallbackSection = field(default_factory=FallbackSection)
    loop: LoopSection = field(default_factory=LoopSection)
    recording: RecordingSection = field(default_factory=RecordingSection)
    foxglove: FoxgloveSection = field(default_factory=FoxgloveSection)


def load_config(path: str | None) -> ControllerConfig:
    return load(ControllerConfig, path)
