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
    Color, CubePrimitive, FrameTransform, LinePrimitive, LinePrimitiveLineType, Point3, Pose, Quaternion, SceneEntity,
    SceneUpdate, TextPrimitive, Timestamp, Vector3,
)

from ..can.codec import CanCodec, FrameError
from ..core import backup, dynamics, geometry
from ..core.paths import get_path
from ..runtime.recorder import find_recording, read_events

MAP, EGO = "map", "ego"
CAR_HEIGHT = 1.5
ROAD_GREY, PATH_BLUE, EGO_GREEN, TRAFFIC_ORANGE = Color(r=0.3, g=0.3, b=0.3, a=1), Color(r=0.2, g=0.4, b=1, a=1), \
    Color(r=0.1, g=0.8, b=0.3, a=0.9), Color(r=1, g=0.55, b=0.1, a=0.9)
PREDICTION_CYAN, BACKUP_RED = Color(r=0, g=0.9, b=0.9, a=1), Color(r=1, g=0.2, b=0.2, a=1)
JSON_SCHEMAS = {
    "/decision": {"type": "object", "properties": {k: {} for k in ("state", "ego", "policy_action", "proposed", "monitor", "limiter",
                                                                  "command", "progress", "compute_ms")}},
    "/transition": {"type": "object", "properties": {"from": {"type": "string"}, "to": {"type": "string"}, "reason": {"type": "string"}}},
    "/traffic": {"type": "object", "properties": {"seq": {"type": "integer"}, "valid": {"type": "boolean"}, "reason": {"type": "string"},
                                                   "vehicles": {"type": "integer"}}},
    "/can/raw": {"type": "object", "properties": {"id": {"type": "integer"}, "data": {"type": "string"}, "rx": {"type": "boolean"}}},
}


def _quat(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_quat(yaw))


def _stamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _line(points, color: Color, thickness: float = 0.2) -> LinePrimitive:
    return LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(0, 0), thickness=thickness, scale_invariant=False,
                         points=[Point3(x=float(x), y=float(y), z=0.05) for x, y in points], color=color)


def road_entity(ns: int) -> SceneEntity:
    """Road edges, centre lines and lane lines on the arms, the stop lines."""
    lines = [_line([(x0, y0), (x1, y1)], ROAD_GREY, 0.15) for x0, y0, x1, y1 in geometry.ROAD_EDGE_SEGMENTS.tolist()]
    j, far, w = geometry.JUNCTION_HALF, geometry.JUNCTION_HALF + geometry.ARM_LENGTH, geometry.ROAD_HALF_WIDTH
    for a, b in ((j, far), (-far, -j)):
        lines += [_line([(0, a), (0, b)], ROAD_GREY, 0.1), _line([(a, 0), (b, 0)], ROAD_GREY, 0.1)]
        for off in (-2, -1, 1, 2):
            lane = Color(r=0.6, g=0.6, b=0.6, a=1)
            lines += [_line([(off * geometry.LANE_WIDTH, a), (off * geometry.LANE_WIDTH, b)], lane, 0.05),
                      _line([(a, off * geometry.LANE_WIDTH), (b, off * geometry.LANE_WIDTH)], lane, 0.05)]
    lines += [_line([(0, -j), (w, -j)], ROAD_GREY, 0.3), _line([(0, j), (-w, j)], ROAD_GREY, 0.3),
              _line([(j, 0), (j, w)], ROAD_GREY, 0.3), _line([(-j, 0), (-j, -w)], ROAD_GREY, 0.3)]
    return SceneEntity(timestamp=_stamp(ns), frame_id=MAP, id="road", lines=lines)


def _car(x: float, y: float, phi: float, length: float, width: float, color: Color) -> CubePrimitive:
    return CubePrimitive(pose=_pose(x, y, CAR_HEIGHT / 2, phi), size=Vector3(x=length, y=width, z=CAR_HEIGHT), color=color)


def traffic_entity(ns: int, vehicles: dict) -> SceneEntity:
    cubes, texts = [], []
    for i, vid in enumerate(vehicles.get("id", [])):
        x, y, phi = vehicles["x"][i], vehicles["y"][i], vehicles["phi"][i]
        cubes.append(_car(x, y, phi, vehicles["length"][i], vehicles["width"][i], TRAFFIC_ORANGE))
        texts.append(TextPrimitive(pose=_pose(x, y, CAR_HEIGHT + 0.8), billboard=True, font_size=14.0, scale_invariant=True,
                                   color=Color(r=1, g=1, b=1, a=1), text=str(vid)))
    return SceneEntity(timestamp=_stamp(ns), frame_id=MAP, id="traffic", cubes=cubes, texts=texts)


def predicted_paths(ego: list[float], action: list[float], m: int, dt: float, stop: backup.BackupStop = backup.BackupStop()):
    """The m-step trajectory of `action` held from `ego` ([v_x, v_y, r, x, y, phi]), and the straight braking stop from its end."""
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
        out += [SceneEntity(timestamp=_stamp(ns), frame_id=MAP, id="ego/prediction", lines=[_line(trajectory, PREDICTION_CYAN, 0.3)]),
                SceneEntity(timestamp=_stamp(ns), frame_id=MAP, id="ego/backup_stop", lines=[_line(stop, BACKUP_RED, 0.2)])]
    return out


def _wall_offset(events: list[dict], folder: Path) -> tuple[float, str]:
    """Seconds to add to a monotonic record time to get the wall clock, and how it was found."""
    meta = events[0]
    if "wall_clock" in meta:
        return meta["wall_clock"] - meta["t"], "recorded"
    newest = max(p.stat().st_mtime for p in folder.glob("events-*.jsonl"))
    return newest - events[-1]["t"], "estimated from the events file's modification time"


def _route(meta: dict) -> tuple[str, int] | None:
    route = meta.get("config", {}).get("route", {})
    return (route["movement"], int(route["exit_lane"])) if "movement" in route else None


def _monitor_m_dt(meta: dict) -> tuple[int, float]:
    policy = meta.get("policy_metadata", {})
    m = meta.get("config", {}).get("monitor", {}).get("m") or policy.get("monitor", {}).get("m", 3)
    return int(m), float(policy.get("model_step", 0.1))


def convert(recording: str | Path, out: str | Path | None = None, codec: CanCodec | None = None) -> Path:
    """Write RECORDING as MCAP (default: drive.mcap beside the recording folder); returns its path."""
    folder = find_recording(recording)
    events = list(read_events(folder))
    if not events or events[0].get("k") != "meta":
        raise ValueError(f"{folder}: a recording starts with its meta record")
    out = Path(out) if out else folder.parent / "drive.mcap"
    codec = codec or CanCodec()
    offset, clock = _wall_offset(events, folder)
    ns = lambda t: int(round((t + offset) * 1e9))
    meta = events[0]
    m, dt = _monitor_m_dt(meta)
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(out, allow_overwrite=True, context=ctx)
    try:
        writer.write_metadata("drive", {"recording": str(folder), "policy": str(meta.get("policy", "")), "wall_clock": clock})
        scene = SceneUpdateChannel("/scene", context=ctx)
        tf = FrameTransformChannel("/tf", context=ctx)
        json_channels = {topic: foxglove.Channel(topic, schema=schema, message_encoding="json", context=ctx)
                         for topic, schema in JSON_SCHEMAS.items()}
        t0 = ns(meta["t"])
        statics = [road_entity(t0)]
        route = _route(meta)
        if route:
            statics.append(SceneEntity(timestamp=_stamp(t0), frame_id=MAP, id="route", lines=[_line(get_path(*route).points, PATH_BLUE, 0.15)]))
        scene.log(SceneUpdate(entities=statics), log_time=t0)
        for record in events:
            kind, t = record["k"], ns(record["t"])
            if kind == "traffic":
                msg = record["msg"]
                json_channels["/traffic"].log({"seq": msg["seq"], "valid": msg["valid"], "reason": msg["reason"],
                                               "vehicles": len(msg["vehicles"].get("id", []))}, log_time=t)
                scene.log(SceneUpdate(entities=[traffic_entity(t, msg["vehicles"])]), log_time=t)
            elif kind == "decision":
                json_channels["/decision"].log({k: v for k, v in record.items() if k not in ("k", "t", "obs")}, log_time=t)
                v_x, v_y, r, x, y, phi = record["ego"]
                tf.log(FrameTransform(timestamp=_stamp(t), parent_frame_id=MAP, child_frame_id=EGO,
                                      translation=Vector3(x=x, y=y, z=0.0), rotation=_quat(phi)), log_time=t)
                scene.log(SceneUpdate(entities=ego_entities(t, record, m, dt)), log_time=t)
            elif kind == "transition":
                json_channels["/transition"].log({"from": record["from"], "to": record["to"], "reason": record["reason"]}, log_time=t)
        _write_can(folder, codec, ctx, json_channels["/can/raw"], ns)
    finally:
        writer.close()
    return out


def _write_can(folder: Path, codec: CanCodec, ctx: foxglove.Context, raw: foxglove.Channel, ns) -> None:
    decoded: dict[str, foxglove.Channel] = {}
    logs = sorted(folder.glob("can*.log"), key=lambda p: (p.name == "can.log", p.name))  # rotated files first, the live one last
    for path in logs:
        for msg in can.LogReader(str(path)):
            if msg.is_error_frame:
                continue
            t, data = ns(msg.timestamp), bytes(msg.data)
            raw.log({"id": msg.arbitration_id, "data": data.hex(), "rx": bool(msg.is_rx)}, log_time=t)
            try:
                spec, values = codec.unpack(msg.arbitration_id, data)
            except FrameError:
                continue
            if spec.name not in decoded:
                properties = {name: {"type": "number"} for name in values}
                decoded[spec.name] = foxglove.Channel(f"/can/{spec.name}", schema={"type": "object", "properties": properties},
                                                      message_encoding="json", context=ctx)
            decoded[spec.name].log({k: float(v) for k, v in values.items()}, log_time=t)


def frame_count(path: str | Path) -> dict[str, int]:
    """Messages per topic of an MCAP file (for the CLI's summary and the tests)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    return {topics[cid]: int(n) for cid, n in summary.statistics.channel_message_counts.items()} if summary.statistics else {}

