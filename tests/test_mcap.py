"""MCAP drives: a case run's drive.mcap read back with the mcap reader, against its recording and CAN log."""

import json
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from vehicle_ctrl.can.codec import CanCodec
from vehicle_ctrl.can.tools import check_log
from vehicle_ctrl.harness.case_run import run_case
from vehicle_ctrl.policy.format import load_policy
from vehicle_ctrl.runtime.recorder import read_can, read_events
from vehicle_ctrl.world.cases import load_case

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    out = tmp_path_factory.mktemp("case")
    started = time.time()
    run_case(load_case("straight_1"), load_policy(REPO / "models" / "tracker_baseline"), out=out, figure=False)
    return out, started


def _messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        return [
            (channel.topic, schema.name if schema else "", channel.message_encoding, message.log_time, message.data)
            for schema, channel, message in reader.iter_messages()
        ]


def test_a_case_run_writes_an_mcap_with_the_scene_can_and_decisions_on_the_wall_clock(drive):
    out, started = drive
    messages = _messages(out / "drive.mcap")
    topics = {}
    for topic, schema, encoding, _, _ in messages:
        topics.setdefault(topic, (schema, encoding))
    assert topics["/scene"][0] == "foxglove.SceneUpdate" and topics["/tf"][0] == "foxglove.FrameTransform"
    assert {"/decision", "/traffic", "/transition", "/can/raw", "/can/CONTROL_CMD", "/can/EGO_POSE"} <= set(topics)
    assert all(enc == "json" for t, (_, enc) in topics.items() if t.startswith(("/can", "/decision", "/traffic")))
    events = list(read_events(out))
    count = lambda topic: sum(1 for m in messages if m[0] == topic)
    decisions = [e for e in events if e["k"] == "decision"]
    assert count("/decision") == count("/tf") == len(decisions) > 100
    assert count("/traffic") == sum(e["k"] == "traffic" for e in events)
    # Log times: the wall clock of the drive, in the order of the recording's own clock.
    times = sorted(m[3] for m in messages)
    span = events[-1]["t"] - events[0]["t"]
    assert started - 1.0 <= times[0] / 1e9 <= time.time() and (times[-1] - times[0]) / 1e9 == pytest.approx(
        span, abs=0.2
    )
    scene = b"".join(m[4] for m in messages if m[0] == "/scene")
    for entity in (b"road", b"route", b"traffic", b"ego/prediction", b"ego/backup_stop"):
        assert entity in scene


def test_the_mcap_can_signals_are_the_logs_frames_decoded_with_the_dbc(drive):
    out, _ = drive
    codec = CanCodec()
    messages = _messages(out / "drive.mcap")
    log = out / "recording" / "can.log"
    report = check_log(codec, log)
    for name, stats in report["messages"].items():
        assert sum(1 for m in messages if m[0] == f"/can/{name}") == stats["frames"], name
    expected = [
        codec.unpack(m.arbitration_id, bytes(m.data))[1]
        for m in can.LogReader(str(log))
        if m.arbitration_id == codec.spec("CONTROL_CMD").frame_id
    ]
    got = [json.loads(m[4]) for m in messages if m[0] == "/can/CONTROL_CMD"]
    assert [g["STEER_ANGLE_CMD"] for g in got] == pytest.approx([e["STEER_ANGLE_CMD"] for e in expected])
    assert [g["ACCEL_CMD"] for g in got] == pytest.approx([e["ACCEL_CMD"] for e in expected])


def test_mcap_cli_converts_a_recording_and_refuses_a_folder_without_one(drive, tmp_path):
    out, _ = drive
    target = tmp_path / "again.mcap"
    res = subprocess.run(
        [sys.executable, "-m", "vehicle_ctrl.cli", "mcap", str(out), "--out", str(target)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["mcap"] == str(target) and summary["messages"]["/decision"] > 100
    res = subprocess.run(
        [sys.executable, "-m", "vehicle_ctrl.cli", "mcap", str(tmp_path / "nothing")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and "no such recording" in res.stderr


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_can_export_stamps_the_frames_on_the_drives_wall_clock(drive, tmp_path, suffix):
    drive, _ = drive
    out = tmp_path / f"drive{suffix}"
    res = subprocess.run(
        [sys.executable, "-m", "vehicle_ctrl.cli", "can", "export", str(drive / "recording"), str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    meta = next(read_events(drive / "recording"))
    frames = list(can.LogReader(str(out), **({"relative_timestamp": False} if suffix == ".asc" else {})))
    recorded = list(read_can(drive / "recording"))
    assert len(frames) == len(recorded) > 1000
    start = frames[0].timestamp
    assert abs(start - (meta["wall_clock"] + recorded[0].timestamp - meta["t"])) < 1e-3
    assert time.gmtime(start).tm_year == time.gmtime(meta["wall_clock"]).tm_year >= 2026  # not 1970
    assert check_log(CanCodec(), out)["ok"]
