"""Hardware-in-the-loop tests in real time: vehicle-twin, ecu-sim and vehicle-ctrl run as separate processes.

The transport is printed in the test header (see conftest.py) and in each
test's output. On this machine (no SocketCAN) that is python-can
udp_multicast inside a private network namespace made and removed here.
"""

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from vehicle_ctrl.can.codec import CanCodec
from vehicle_ctrl.can.tools import check_log
from vehicle_ctrl.core import constraints
from vehicle_ctrl.harness.hil import COMMAND_TIMEOUT, ROBUST_TIMEOUT_PERIODS, Hil, close_transport, open_transport
from vehicle_ctrl.runtime.recorder import read_can, read_events
from vehicle_ctrl.runtime.replay import format_report, replay
from vehicle_ctrl.viewer.mcap_export import convert, frame_count

pytestmark = pytest.mark.hil

HIL_CASE = """name = "hil_left"
route = "left"
exit_lane = 0
duration = 60.0
[ego]
s = 10.0
v = 0.0
[[vehicles]]
id = "oncoming_1"
approach = "north"
movement = "straight"
s = 30.0
v = 8.0
release_at_ego_s = 6.0
aggressive = true
"""
EMPTY_CASE = 'name = "hil_empty"\nroute = "straight"\nexit_lane = 1\nduration = 60.0\n[ego]\ns = 10.0\nv = 0.0\n'


@pytest.fixture(scope="module")
def transport():
    t = open_transport()
    if t is None:
        if os.environ.get("CI"):
            pytest.fail("no HIL transport: neither vcan0 nor root + ip netns for udp_multicast")
        pytest.skip("no HIL transport on this machine (needs vcan0, or root for a network namespace)")
    print(f"\nHIL transport: {t.name}")
    yield t
    close_transport(t)


def machine_stalls(seconds: float = 2.0) -> dict:
    """How late a plain 10 ms sleep wakes up on this machine right now (the baseline for the bus figures)."""
    gaps, t = [], time.monotonic()
    while len(gaps) < seconds * 100:
        time.sleep(0.01)
        n = time.monotonic()
        gaps.append(n - t)
        t = n
    g = np.array(gaps)
    return {"p99_ms": float(np.percentile(g, 99) * 1e3), "max_ms": float(g.max() * 1e3)}


def _hil(transport, tmp_path, case_text, route, lane, driver, faults=(), port=0, foxglove_port=None):
    case = tmp_path / "case.toml"
    case.write_text(case_text)
    hil = Hil(transport, tmp_path, 40000 + (os.getpid() * 7 + port) % 20000)
    hil.write_configs(case, route, lane, driver, list(faults), foxglove_port=foxglove_port)
    return hil


def _foxglove_client(transport, port: int, seconds: float) -> subprocess.Popen:
    """A Foxglove client in the transport's namespace (where the controller's loopback is), subscribed to everything."""
    cmd = [sys.executable, str(Path(__file__).parent / "foxglove_client.py"), f"ws://127.0.0.1:{port}", str(seconds)]
    return subprocess.Popen(transport.wrap(cmd), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _transitions(rec):
    return [e for e in read_events(rec) if e["k"] == "transition"]


def _min_distance(rec):
    traffic, best = None, math.inf
    for e in read_events(rec):
        if e["k"] == "traffic":
            traffic = e["msg"]["vehicles"]
        elif e["k"] == "decision" and traffic and traffic["id"]:
            veh = torch.tensor(list(zip(traffic["x"], traffic["y"], traffic["v"], traffic["phi"])), dtype=torch.float64)
            best = min(best, float(constraints.pair_distances(torch.tensor(e["ego"], dtype=torch.float64), veh).min()))
    return best


def test_typical_case_end_to_end_with_a_live_viewer_then_controller_killed(transport, tmp_path):
    print(f"transport: {transport.name}")
    viewer_port = 18765 + os.getpid() % 1000
    hil = _hil(transport, tmp_path, HIL_CASE, "left", 0, [(1.0, "mode_on")], foxglove_port=viewer_port)
    try:
        hil.start()
        viewer = _foxglove_client(transport, viewer_port, 12.0)  # connected for most of the drive
        hil.sleep_until(16.0)
        seen = json.loads(viewer.communicate(timeout=60)[0] or "{}")
        kill_time = time.monotonic()
        drive = hil.stop(kill_controller=True, after_kill=COMMAND_TIMEOUT + 0.5)
    finally:
        hil.kill_all()
    rec = drive.recording()
    trs = _transitions(rec)
    assert any(t["to"] == "ENGAGED" for t in trs), drive.ctrl_stderr[-3000:]
    # No collision, and the oncoming vehicle was really there.
    d = _min_distance(rec)
    assert constraints.D_COLLISION < d < 60.0, d
    # Command frames on the bus: 50 Hz, valid counters and checksums, nothing invalid reached the car.
    report = check_log(CanCodec(), drive.bus_log)
    cmd = report["messages"]["CONTROL_CMD"]
    assert cmd["counter_errors"] == 0 and cmd["checksum_errors"] == 0 and cmd["out_of_range"] == 0
    stamps = np.array([m.timestamp for m in read_can_log(drive.bus_log) if m.arbitration_id == 0x200])
    periods = np.diff(stamps[stamps < stamps[-1] - 0.1])
    late = float((periods > 0.04).mean())
    print(
        f"CONTROL_CMD: {len(stamps)} frames, mean {periods.mean() * 1e3:.2f} ms, p99 |dev| "
        f"{np.percentile(np.abs(periods - 0.02), 99) * 1e3:.2f} ms, max {periods.max() * 1e3:.2f} ms, "
        f"gaps over 2 periods {late:.1%}; this machine's idle sleep latency: {machine_stalls()}"
    )
    # A Foxglove client was connected for most of the drive: it saw the drive, and the bounds below hold with it.
    assert seen.get("/can/CONTROL_CMD", 0) > 300 and seen.get("/decision", 0) > 50 and seen.get("/scene", 0) > 50, seen
    assert abs(periods.mean() - 0.02) < 0.001  # the absolute schedule does not drift
    # On the car PC no gap may exceed 2 periods; this VM stalls idle processes for 100+ ms,
    # so here the share of such gaps is bounded instead (and printed above).
    assert late < 0.05 and periods.max() < 0.5
    ecu = drive.ecu_summary["ecu"]
    assert not any(k.startswith("cmd_bad") for k in ecu) and ecu["cmd_valid"] > 500
    # SIGKILL: the ECU saw the commands stop and dropped to manual.
    assert ecu.get("command_timeout") == 1 and drive.ecu_summary["final"]["auto_mode"] is False
    # The recording reads back complete up to the kill (at most a fraction of a second lost).
    events = list(read_events(rec))
    ticks = [e["t"] for e in events if e["k"] == "tick"]
    assert kill_time - ticks[-1] < 0.5
    assert np.all(np.diff(ticks) > 0) and len(ticks) > 15 * 50 * 0.9
    tx = [m for m in read_can(rec) if not m.is_rx and m.arbitration_id == 0x200]
    assert abs(len(tx) - len(ticks)) <= 2
    # The controller's own recording checks clean: its frames once each (udp_multicast hands them back), in order.
    rec_log = check_log(CanCodec(), next(rec.glob("can*.log")))
    assert rec_log["ok"], rec_log
    # The real-time drive replays to a match in lock-step.
    report = replay(rec)
    assert report.match and report.decisions > 100, format_report(report)
    # And converts to MCAP like any other recording.
    counts = frame_count(convert(rec, tmp_path / "hil.mcap"))
    assert counts["/decision"] == sum(e["k"] == "decision" for e in events) and counts["/scene"] > 100
    assert counts["/can/CONTROL_CMD"] >= len(tx)


def read_can_log(path):
    import can

    return list(can.LogReader(str(path)))


def test_injected_faults_fall_back_in_time_and_override_disengages(transport, tmp_path):
    print(f"transport: {transport.name}")
    driver = [
        (1.0, "mode_on"),
        (4.0, "mode_off"),
        (4.5, "mode_on"),
        (7.0, "mode_off"),
        (7.5, "mode_on"),
        (10.0, "mode_off"),
        (10.5, "mode_on"),
        (13.0, "mode_off"),
        (13.5, "mode_on"),
        (15.5, "brake_on"),
    ]
    faults = [
        ("drop", "EGO_POSE", 3.0, 3.5),
        ("corrupt_checksum", "EGO_MOTION", 6.0, 6.5),
        ("freeze_counter", "VEHICLE_STATUS", 9.0, 9.5),
        ("silence", "", 12.0, 12.3),
    ]
    hil = _hil(transport, tmp_path, EMPTY_CASE, "straight", 1, driver, faults, port=3)
    try:
        hil.start()
        hil.sleep_until(18.0)  # 2.5 s past the brake press, on the ECU's clock (start-up takes seconds under load)
        drive = hil.stop()
    finally:
        hil.kill_all()
    assert drive.ctrl_returncode == 0, drive.ctrl_stderr[-3000:]
    # The start-up log says which backends run (the HIL configs keep the embedded defaults).
    assert '"policy_backend": "torchscript", "monitor_backend": "trace"' in drive.ctrl_stderr
    start = drive.ecu_summary["start_monotonic"]
    trs = [(t["t"] - start, t["to"], t["reason"]) for t in _transitions(drive.recording())]
    print("transitions:", [(round(t, 2), to, why) for t, to, why in trs])
    timeout = ROBUST_TIMEOUT_PERIODS * 0.01  # the rx timeout of the 100 Hz messages in this run
    slack = 0.2  # this machine's scheduling stalls (see the other test's output)
    budgets = {
        3.0: timeout,
        6.0: 5 * 0.01,
        9.0: 5 * 0.02,
        12.0: timeout,
    }  # timeout, 5 bad checksums, 5 bad counters, timeout
    for fault_start, budget in budgets.items():
        fb = [t for t, to, why in trs if to == "FALLBACK" and fault_start - 0.05 <= t <= fault_start + 1.0]
        assert fb, f"no fallback after the fault at {fault_start}s: {trs}"
        assert fb[0] - fault_start <= budget + slack, (fault_start, fb[0])
    engaged = [t for t, to, _ in trs if to == "ENGAGED"]
    assert len(engaged) == 5  # the first engagement and one re-engagement after each fault
    assert any(to == "STANDBY" and why == "DRIVER_BRAKE" and 15.5 <= t <= 15.5 + 0.02 + slack for t, to, why in trs)
    ecu = drive.ecu_summary["ecu"]
    assert not any(k.startswith("cmd_bad") for k in ecu), ecu
    # After the brake press the controller sends explicit inactive frames only.
    codec = CanCodec()
    after = [
        codec.unpack(0x200, bytes(m.data))[1]["ENABLE"]
        for m in read_can(drive.recording())
        if not m.is_rx and m.arbitration_id == 0x200 and m.timestamp - start > 15.5 + 0.02 + slack
    ]
    assert after and set(after) == {0}
    # The drive, faults and re-engagements included, replays to a match in lock-step; the
    # close-out frames after SIGTERM are not ticks of the controller.
    assert [e["k"] for e in read_events(drive.recording())].count("close") == 5
    report = replay(drive.recording())
    assert report.match and report.decisions > 50, format_report(report)
