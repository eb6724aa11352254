"""A recording as an MCAP file for Foxglove: the scene in 3D, every CAN frame raw and decoded, each decision.

One converter for every recording the project makes (the service, the HIL
drives, case runs): it reads `events-*.jsonl` and `can.log` and writes

- `/scene` (foxglove.SceneUpdate): the road, the ego's reference path, the
  ego and every virtual vehicle as boxes with their ids, the m-step
  trajectory the monitor checked for the chosen action, and the backup stop
  from its end;
- `/tf` (foxglove.FrameTransform): `map` -> `ego`, for a panel that follows the car;
- `/can/raw` and `/can/<MESSAGE>`: every frame, and its signals decoded with the DBC;
- `/decision`, `/transition`, `/traffic`: the decision records (policy
  action, monitor verdict and margin, limiter flags, command, state,
  compute time), the state machine's transitions, the twin's message status.

Log times are on the wall clock of the drive: the recording's `meta` record
pairs its monotonic time with the wall clock (older recordings without it
are placed by the events file's modification time).
"""

from __future__ import annotations

import math
from pathlib import Path

import can
import foxglove
import torch
from foxglove.channels import FrameTransformChannel, SceneUpdateChannel
from foxglove.messages import (
    Color,
    CubePrimitive,
    FrameTransform,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from ..can.codec import CanCodec, FrameError
from ..core import backup, dynamics, geometry
from ..core.paths import get_path
from ..runtime.recorder import find_recording, read_events, wall_clock_offset

MAP, EGO = "map", "ego"
CAR_HEIGHT = 1.5
ROAD_GREY, PATH_BLUE, EGO_GREEN, TRAFFIC_ORANGE = (
    Color(r=0.3, g=0.3, b=0.3, a=1),
    Color(r=0.2, g=0.4, b=1, a=1),
    Color(r=0.1, g=0.8, b=0.3, a=0.9),
    Color(r=1, g=0.55, b=0.1, a=0.9),
)
PREDICTION_CYAN, BACKUP_RED = Color(r=0, g=0.9, b=0.9, a=1), Color(r=1, g=0.2, b=0.2, a=1)
JSON_SCHEMAS = {
    "/decision": {
        "type": "object",
        "properties": {
            k: {}
            for k in (
                "state",
                "ego",
                "policy_action",
                "proposed",
                "monitor",
                "limiter",
                "command",
                "progress",
                "compute_ms",
            )
        },
    },
    "/transition": {
        "type": "object",
        "properties": {"from": {"type": "string"}, "to": {"type": "string"}, "reason": {"type": "string"}},
    },
    "/traffic": {
        "type": "object",
        "properties": {
            "seq": {"type": "integer"},
            "valid": {"type": "boolean"},
            "reason": {"type": "string"},
            "vehicles": {"type": "integer"},
        },
    },
    "/can/raw": {
        "type": "object",
        "properties": {"id": {"type": "integer"}, "data": {"type": "string"}, "rx": {"type": "boolean"}},
    },
}


def _quat(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_quat(yaw))


def _stamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _line(points, color: Color, thickness: float = 0.2) -> LinePrimitive:
    return LinePrimitive(
        type=LinePrimitiveLineType.LineStrip,
        pose=_pose(0, 0),
        thickness=thickness,
        scale_invariant=False,
        points=[Point3(x=float(x), y=float(y), z=0.05) for x, y in points],
        color=color,
    )


def road_entity(ns: int) -> SceneEntity:
    """Road edges, centre lines and lane lines on the arms, the stop lines."""
    lines = [_line([(x0, y0), (x1, y1)], ROAD_GREY, 0.15) for x0, y0, x1, y1 in geometry.ROAD_EDGE_SEGMENTS.tolist()]
    j, far, w = geometry.JUNCTION_HALF, geometry.JUNCTION_HALF + geometry.ARM_LENGTH, geometry.ROAD_HALF_WIDTH
    for a, b in ((j, far), (-far, -j)):
        lines += [_line([(0, a), (0, b)], ROAD_GREY, 0.1), _line([(a, 0), (b, 0)], ROAD_GREY, 0.1)]
        for off in (-2, -1, 1, 2):
            lane = Color(r=0.6, g=0.6, b=0.6, a=1)
            lines += [
                _line([(off * geometry.LANE_WIDTH, a), (off * geometry.LANE_WIDTH, b)], lane, 0.05),
                _line([(a, off * geometry.LANE_WIDTH), (b, off * geometry.LANE_WIDTH)], lane, 0.05),
            ]
    lines += [
        _line([(0, -j), (w, -j)], ROAD_GREY, 0.3),
        _line([(0, j), (-w, j)], ROAD_GREY, 0.3),
        _line([(j, 0), (j, w)], ROAD_GREY, 0.3),
        _line([(-j, 0), (-j, -w)], ROAD_GREY, 0.3),
    ]
    return SceneEntity(timestamp=_stamp(ns), frame_id=MAP, id="road", lines=lines)


def _car(x: float, y: float, phi: float, length: float, width: float, color: Color) -> CubePrimitive:
    return CubePrimitive(
        pose=_pose(x, y, CAR_HEIGHT / 2, phi), size=Vector3(x=length, y=width, z=CAR_HEIGHT), color=color
    )


def traffic_entity(ns: int, vehicles: dict) -> SceneEntity:
    cubes, texts = [], []
    for i, vid in enumerate(vehicles.get("id", [])):
        x, y, phi = vehicles["x"][i], vehicles["y"][i], vehicles["phi"][i]
        cubes.append(_car(x, y, phi, vehicles["length"][i], vehicles["width"][i], TRAFFIC_ORANGE))
        texts.append(
            TextPrimitive(
                pose=_pose(x, y, CAR_HEIGHT + 0.8),
                billboard=True,
                font_size=14.0,
                scale_invariant=True,
                color=Color(r=1, g=1, b=1, a=1),
                text=str(vid),
            )
        )
    return SceneEntity(timestamp=_stamp(ns), frame_id=MAP, id="traffic", cubes=cubes, texts=texts)


def predicted_paths(
    ego: list[float], action: list[float], m: int, dt: float, stop: backup.BackupStop = backup.BackupStop()
):
    """The m-step trajectory of `action` held from `ego` ([v_x, v_y, r, x, y, phi]), and the straight braking stop from
    its end.
    """
    s = torch.tensor(ego, dtype=torch.float64)
    u = torch.tensor(action, dtype=torch.float64)
    states = [s]
    for _ in range(m):
        s = dynamics.step(s, u, dt=dt)
        states.append(s)
    trajectory = [(float(p[3]), float(p[4])) for p in states]
    taus = backup.instants(stop.horizon, 30)
    delay_time, braking_time = backup.braking_times(taus, stop.delay)
    x, y, _ = backup.braking_poses(s[None], delay_time, braking_time, stop.decel)
    return trajectory, [trajectory[-1]] + list(zip(x[0].tolist(), y[0].tolist()))


def ego_entities(ns: int, decision: dict, m: int, dt: float) -> list[SceneEntity]:
    v_x, v_y, r, x, y, phi = decision["ego"]
    out = [SceneEntity(timestamp=_stamp(ns), frame_id=MAP, id="ego", cubes=[_car(x, y, phi, 4.8, 2.0, EGO_GREEN)])]
    action = (decision.get("monitor") or {}).get("action") or decision.get("proposed")
    if action is not None:
        trajectory, stop = predicted_paths(decision["ego"], action, m, dt)
        out += [
            SceneEntity(
                timestamp=_stamp(ns), frame_id=MAP, id="ego/prediction", lines=[_line(trajectory, PREDICTION_CYAN, 0.3)]
            ),
            SceneEntity(timestamp=_stamp(ns), frame_id=MAP, id="ego/backup_stop", lines=[_line(stop, BACKUP_RED, 0.2)]),
        ]
    return out


def _route(meta: dict) -> tuple[str, int] | None:
    route = meta.get("config", {}).get("route", {})
    return (route["movement"], int(route["exit_lane"])) if "movement" in route else None


def _monitor_m_dt(meta: dict) -> tuple[int, float]:
    policy = meta.get("policy_metadata", {})
    m = meta.get("config", {}).get("monitor", {}).get("m") or policy.get("monitor", {}).get("m", 3)
    return int(m), float(policy.get("model_step", 0.1))


class DriveLogger:
    """Logs a drive's records and frames to the Foxglove channels of one context: an MCAP file or a live server.

    The first record must be the recording's `meta` (it says the route and
    the monitor's m and step). `ns(t)`: the log time in nanoseconds of a
    record time t.
    """

    def __init__(self, ctx: foxglove.Context, codec: CanCodec | None = None) -> None:
        self.ctx, self.codec = ctx, codec or CanCodec()
        self.scene = SceneUpdateChannel("/scene", context=ctx)
        self.tf = FrameTransformChannel("/tf", context=ctx)
        self.json = {
            topic: foxglove.Channel(topic, schema=schema, message_encoding="json", context=ctx)
            for topic, schema in JSON_SCHEMAS.items()
        }
        self.decoded: dict[str, foxglove.Channel] = {}
        self.meta: dict | None = None
        self.m, self.dt = 3, 0.1

    def statics(self, t_ns: int) -> None:
        """The road and the ego's route (once in a file; now and then live, for a client that joins later)."""
        entities = [road_entity(t_ns)]
        route = _route(self.meta or {})
        if route:
            entities.append(
                SceneEntity(
                    timestamp=_stamp(t_ns),
                    frame_id=MAP,
                    id="route",
                    lines=[_line(get_path(*route).points, PATH_BLUE, 0.15)],
                )
            )
        self.scene.log(SceneUpdate(entities=entities), log_time=t_ns)

    def record(self, record: dict, t_ns: int) -> None:
        kind = record["k"]
        if kind == "meta":
            self.meta = record
            self.m, self.dt = _monitor_m_dt(record)
            self.statics(t_ns)
        elif kind == "traffic":
            msg = record["msg"]
            self.json["/traffic"].log(
                {
                    "seq": msg["seq"],
                    "valid": msg["valid"],
                    "reason": msg["reason"],
                    "vehicles": len(msg["vehicles"].get("id", [])),
                },
                log_time=t_ns,
            )
            self.scene.log(SceneUpdate(entities=[traffic_entity(t_ns, msg["vehicles"])]), log_time=t_ns)
        elif kind == "decision":
            self.json["/decision"].log({k: v for k, v in record.items() if k not in ("k", "t", "obs")}, log_time=t_ns)
            v_x, v_y, r, x, y, phi = record["ego"]
            self.tf.log(
                FrameTransform(
                    timestamp=_stamp(t_ns),
                    parent_frame_id=MAP,
                    child_frame_id=EGO,
                    translation=Vector3(x=x, y=y, z=0.0),
                    rotation=_quat(phi),
                ),
                log_time=t_ns,
            )
            self.scene.log(SceneUpdate(entities=ego_entities(t_ns, record, self.m, self.dt)), log_time=t_ns)
        elif kind == "transition":
            self.json["/transition"].log(
                {"from": record["from"], "to": record["to"], "reason": record["reason"]}, log_time=t_ns
            )

    def frame(self, frame_id: int, data: bytes, is_rx: bool, t_ns: int) -> None:
        self.json["/can/raw"].log({"id": frame_id, "data": data.hex(), "rx": is_rx}, log_time=t_ns)
        try:
            spec, values = self.codec.unpack(frame_id, data)
        except FrameError:
            return
        if spec.name not in self.decoded:
            properties = {name: {"type": "number"} for name in values}
            self.decoded[spec.name] = foxglove.Channel(
                f"/can/{spec.name}",
                schema={"type": "object", "properties": properties},
                message_encoding="json",
                context=self.ctx,
            )
        self.decoded[spec.name].log({k: float(v) for k, v in values.items()}, log_time=t_ns)


def convert(recording: str | Path, out: str | Path | None = None, codec: CanCodec | None = None) -> Path:
    """Write RECORDING as MCAP (default: drive.mcap beside the recording folder); returns its path."""
    folder = find_recording(recording)
    events = list(read_events(folder))
    if not events or events[0].get("k") != "meta":
        raise ValueError(f"{folder}: a recording starts with its meta record")
    out = Path(out) if out else folder.parent / "drive.mcap"
    offset, clock = wall_clock_offset(folder)
    ns = lambda t: int(round((t + offset) * 1e9))
    meta = events[0]
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(out, allow_overwrite=True, context=ctx)
    try:
        writer.write_metadata(
            "drive", {"recording": str(folder), "policy": str(meta.get("policy", "")), "wall_clock": clock}
        )
        drive = DriveLogger(ctx, codec)
        for record in events:
            drive.record(record, ns(record["t"]))
        logs = sorted(
            folder.glob("can*.log"), key=lambda p: (p.name == "can.log", p.name)
        )  # rotated files first, the live one last
        for path in logs:
            for msg in can.LogReader(str(path)):
                if not msg.is_error_frame:
                    drive.frame(msg.arbitration_id, bytes(msg.data), bool(msg.is_rx), ns(msg.timestamp))
    finally:
        writer.close()
    return out


def frame_count(path: str | Path) -> dict[str, int]:
    """Messages per topic of an MCAP file (for the CLI's summary and the tests)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    return (
        {topics[cid]: int(n) for cid, n in summary.statistics.channel_message_counts.items()}
        if summary.statistics
        else {}
    )
