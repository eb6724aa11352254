"""The Foxglove live view: a real WebSocket server, a real client, a case run and the real-time service."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

from foxglove_client import collect

from vehicle_ctrl.harness.case_run import run_case
from vehicle_ctrl.policy.format import load_policy
from vehicle_ctrl.viewer import mcap_export
from vehicle_ctrl.viewer.live import LiveView
from vehicle_ctrl.world.cases import load_case

REPO = Path(__file__).resolve().parents[1]


def test_a_case_run_is_served_live_and_converted_only_on_the_views_thread(tmp_path, monkeypatch):
    threads: Counter[str] = Counter()
    for name in ("record", "frame"):
        original = getattr(mcap_export.DriveLogger, name)

        def spy(self, *args, _original=original, **kwargs):
            threads[threading.current_thread().name] += 1
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(mcap_export.DriveLogger, name, spy)
    case = dataclasses.replace(load_case("left_0"), duration=4.0)
    live = LiveView(port=0)
    got: Counter[str] = Counter()
    client = threading.Thread(target=lambda: got.update(collect(f"ws://127.0.0.1:{live.port}", 5.0)))
    client.start()
    try:
        time.sleep(0.5)  # connected and subscribed before the drive starts
        summary = run_case(case, load_policy(REPO / "models" / "tracker_baseline"), live=live)
        client.join()
    finally:
        live.close()
    assert summary["duration_s"] >= 3.9 and summary["wall_s"] >= 3.5  # paced at real time
    assert got["/scene"] > 20 and got["/decision"] >= 30 and got["/tf"] >= 30, got
    assert got["/can/CONTROL_CMD"] >= 150 and got["/can/EGO_MOTION"] >= 300, got
    assert set(threads) == {"foxglove-live"}, threads  # never on the loop's thread


def test_the_service_serves_its_drive_on_loopback_with_foxglove(tmp_path):
    cfg = tmp_path / "ctrl.toml"
    cfg.write_text(
        '[can]\ninterface = "virtual"\nchannel = "live"\n[policy]\npath = "models/tracker_baseline"\n'
        '[twin]\ntraffic_endpoint = "tcp://127.0.0.1:1"\nego_endpoint = "tcp://127.0.0.1:2"\n'
        f'[recording]\nfolder = "{tmp_path / "rec"}"\n'
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "vehicle_ctrl.cli", "run", "--config", str(cfg), "--foxglove", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=os.environ,
    )
    try:
        url, deadline = None, time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if '"foxglove live view"' in line:
                url = json.loads(line)["url"]
        assert url and url.startswith("ws://127.0.0.1:"), url
        got = collect(url, 3.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    assert proc.returncode == 0
    assert 100 <= got["/can/CONTROL_CMD"] <= 200, got  # 50 Hz for about 3 s
    assert got["/can/CONTROLLER_STATUS"] >= 20, got
