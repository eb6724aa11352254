"""Replay of recorded drives in lock-step, openpilot process-replay style.

The recorded inputs (rx CAN frames, twin messages) are fed to a fresh
Controller at their recorded times, ticks happen at the recorded tick times,
and every decision and transition is compared with the recorded one, field
by field with tolerances; timing fields are ignored. Same policy: the run
must match. Another policy: the same inputs show what it would have done.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

from ..can.codec import CanCodec
from ..policy.format import LoadedPolicy, load_policy
from ..runtime.config import ControllerConfig
from ..tomlconfig import from_dict
from ..twin_link import schema
from .controller import Controller
from .recorder import find_recording, read_can, read_events, to_json

IGNORED = {
    "compute_ms",
    "elapsed_ms",
    "ego_age_ms",
    "traffic_age_ms",
}  # timing (the CAN log keeps microseconds): not compared
TOLERANCE = 1e-7  # relative, with the same absolute floor (openpilot's NUMPY_TOLERANCE)


class RecordingError(ValueError):
    """A recording is missing or malformed; the message says what and where."""


@dataclass
class ReplayReport:
    decisions: int = 0
    transitions: int = 0
    mismatched_decisions: int = 0
    field_mismatches: dict[str, int] = field(default_factory=dict)
    first_divergence: dict | None = None
    transition_mismatch: list = field(default_factory=list)
    policy: str = ""
    recorded_policy: str = ""

    @property
    def match(self) -> bool:
        return self.mismatched_decisions == 0 and not self.transition_mismatch

    def to_dict(self) -> dict:
        return {
            "match": self.match,
            "decisions": self.decisions,
            "transitions": self.transitions,
            "mismatched_decisions": self.mismatched_decisions,
            "field_mismatches": self.field_mismatches,
            "first_divergence": self.first_divergence,
            "transition_mismatch": self.transition_mismatch[:5],
            "policy": self.policy,
            "recorded_policy": self.recorded_policy,
        }


def _diff(a, b, path: str, out: list[tuple[str, object, object]]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k in IGNORED:
                continue
            if k not in a or k not in b:
                out.append((f"{path}.{k}", a.get(k), b.get(k)))
            else:
                _diff(a[k], b[k], f"{path}.{k}", out)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append((path, a, b))
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, f"{path}[{i}]", out)
    elif isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        fa, fb = float(a), float(b)
        if math.isnan(fa) and math.isnan(fb):
            return
        if abs(fa - fb) > max(TOLERANCE, TOLERANCE * max(abs(fa), abs(fb))):
            out.append((path, a, b))
    elif a != b:
        out.append((path, a, b))


def _load(folder: Path):
    try:
        path = find_recording(folder)
        events = list(read_events(path))
        frames = [m for m in read_can(path) if m.is_rx]
    except (FileNotFoundError, ValueError, OSError) as exc:
        raise RecordingError(str(exc)) from None
    if not events or events[0].get("k") != "meta":
        raise RecordingError(f"{path}: the recording does not start with a meta record")
    return path, events, frames


def _input_stream(events: list[dict], frames: list) -> list[tuple[float, int, float, tuple[str, object]]]:
    """(time, order, index, (kind, item)) of every input and tick, in the order the controller took them.

    A tick record says how many received frames the controller took since
    the one before (`rx`): those frames go to it at that tick's time, as they
    did on the car, whatever their receive stamps. A recording without the
    counts (older ones) is ordered by stamps, which were the tick's time then:
    a frame is put 2 us early so that it lands before the tick that took it
    (the CAN log keeps rounded microseconds, the events full precision).
    Traffic comes before the tick at an equal time. A "can" item is
    (the time the controller took it, the frame).
    """
    ticks = [(i, e) for i, e in enumerate(events) if e["k"] == "tick"]
    stream = [
        (e["t"], 0 if e["k"] == "traffic" else 1, float(i), (e["k"], e))
        for i, e in enumerate(events)
        if e["k"] in ("traffic", "tick")
    ]
    if ticks and all("rx" in e for _, e in ticks):
        taken = iter(frames)
        for i, e in ticks:
            batch = [m for m in (next(taken, None) for _ in range(e["rx"])) if m is not None]
            stream += [
                (e["t"], 0, i - 1 + (k + 1) / (len(batch) + 1), ("can", (e["t"], m))) for k, m in enumerate(batch)
            ]
    else:
        stream += [
            (m.timestamp - 2e-6, 0, float(i - len(frames)), ("can", (m.timestamp, m))) for i, m in enumerate(frames)
        ]
    stream.sort(key=lambda x: (x[0], x[1], x[2]))
    return stream


def replay(recording: str | Path, policy_path: str | Path | None = None) -> ReplayReport:
    path, events, frames = _load(Path(recording))
    meta = events[0]
    try:
        config = from_dict(ControllerConfig, meta["config"], f"{path} meta.config")
    except (KeyError, ValueError) as exc:
        raise RecordingError(f"{path}: meta record has no usable config: {exc}") from None
    policy: LoadedPolicy = load_policy(policy_path or meta["policy"])
    controller = Controller(config, policy, CanCodec())
    report = ReplayReport(policy=policy.metadata.name, recorded_policy=meta.get("policy_metadata", {}).get("name", "?"))
    stream = _input_stream(events, frames)
    recorded_decisions = [e for e in events if e["k"] == "decision"]
    truncated = events[-1]["k"] != "stop"  # a crash (SIGKILL) may cut the recording between a tick and its decision
    recorded_transitions = [(round(e["t"], 6), e["to"], e["reason"]) for e in events if e["k"] == "transition"]
    replayed_transitions = []
    di = 0
    for t, _, _, (kind, item) in stream:
        if kind == "can":
            at, m = item
            controller.on_can(at, m.arbitration_id, bytes(m.data), m.is_error_frame, m.is_extended_id, m.is_fd)
        elif kind == "traffic":
            try:
                controller.on_traffic(schema.decode_traffic(msgpack.packb(item["msg"])), t)
            except schema.SchemaError as exc:
                raise RecordingError(f"{path}: recorded traffic at t={t} does not decode: {exc}") from None
        else:
            out = controller.tick(t, item.get("lag", 0.0))
            if out.transition:
                replayed_transitions.append((round(t, 6), out.transition.new.name, out.transition.reason.name))
            if out.decision is not None:
                report.decisions += 1
                rec = recorded_decisions[di] if di < len(recorded_decisions) else None
                di += 1
                if rec is None and truncated:
                    continue
                rec_body = {k: v for k, v in rec.items() if k not in ("k", "t")} if rec else None
                diffs: list = []
                if rec_body is None:
                    diffs.append(("decision", None, "extra"))
                else:
                    _diff(rec_body, json.loads(to_json(out.decision)), "decision", diffs)
                if diffs:
                    report.mismatched_decisions += 1
                    for p, _, _ in diffs:
                        key = p.split("[")[0]
                        report.field_mismatches[key] = report.field_mismatches.get(key, 0) + 1
                    if report.first_divergence is None:
                        report.first_divergence = {
                            "t": t - meta["t"],
                            "fields": [{"field": p, "recorded": a, "replayed": b} for p, a, b in diffs[:6]],
                        }
    if di < len(recorded_decisions):
        report.mismatched_decisions += len(recorded_decisions) - di
    report.transitions = len(recorded_transitions)
    if truncated:
        replayed_transitions = replayed_transitions[: len(recorded_transitions)]
    if replayed_transitions != recorded_transitions:
        report.transition_mismatch = [
            {"recorded": r, "replayed": p}
            for r, p in zip(recorded_transitions + [None] * 99, replayed_transitions + [None] * 99)
            if r != p
        ][:5]
    return report


def format_report(r: ReplayReport) -> str:
    lines = [
        f"replay: {'MATCH' if r.match else 'DIVERGED'}: {r.decisions} decisions, {r.mismatched_decisions} differ; "
        f"{r.transitions} recorded transitions (policy {r.policy}, recorded with {r.recorded_policy})"
    ]
    for k, n in sorted(r.field_mismatches.items(), key=lambda kv: -kv[1]):
        lines.append(f"  {k}: {n} decisions differ")
    if r.first_divergence:
        lines.append(f"  first divergence at t={r.first_divergence['t']:.2f}s:")
        for f in r.first_divergence["fields"]:
            lines.append(f"    {f['field']}: recorded {f['recorded']!r}, replayed {f['replayed']!r}")
    for m in r.transition_mismatch:
        lines.append(f"  transition: recorded {m['recorded']}, replayed {m['replayed']}")
    return "\n".join(lines)
