"""The controller on a python-can virtual bus with an injected clock, against the simulated ECU and the real twin."""

import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import msgpack
import numpy as np
import pytest
import torch

from twin.session import TwinSession
from vehicle_ctrl.can.codec import CanCodec
from vehicle_ctrl.can.tools import check_log
from vehicle_ctrl.can.tx import GuardedSender, Packer
from vehicle_ctrl.core.paths import PathTracker, path_index
from vehicle_ctrl.harness.closed_loop import ClosedLoop
from vehicle_ctrl.harness.ecu import DriverAction, EcuConfig, Fault
from vehicle_ctrl.policy.format import PolicyError, load_policy, save_policy, weights_digest
from vehicle_ctrl.runtime.config import (
    ControllerConfig,
    FallbackSection,
    LoopSection,
    MonitorSection,
    RouteSection,
    load_config,
)
from vehicle_ctrl.runtime.controller import Controller
from vehicle_ctrl.runtime.host import ControllerHost
from vehicle_ctrl.runtime.recorder import Recorder, read_can, read_events
from vehicle_ctrl.runtime.replay import format_report, replay
from vehicle_ctrl.runtime.sdnotify import Notifier
from vehicle_ctrl.runtime.state_machine import Health, Reason, State, StateMachine
from vehicle_ctrl.tomlconfig import ConfigError
from vehicle_ctrl.world.cases import parse_case

REPO = Path(__file__).resolve().parents[1]
BASELINE = REPO / "models" / "tracker_baseline"


def empty_case(route="straight", lane=1):
    return parse_case(
        {"name": "empty", "route": route, "exit_lane": lane, "duration": 20.0, "ego": {"s": 10.0, "v": 6.0}}, "test"
    )


def make_loop(
    driver=(("mode_on", 0.3),),
    faults=(),
    route="straight",
    lane=1,
    traffic_filter=None,
    policy=BASELINE,
    monitor=True,
    recorder=None,
    loop_class=ClosedLoop,
    twin_phase=0,
    fallback=FallbackSection(),
):
    case = empty_case(route, lane)
    cfg = ControllerConfig(route=RouteSection(route, lane), monitor=MonitorSection(enabled=monitor), fallback=fallback)
    ecu = EcuConfig(
        route=route,
        exit_lane=lane,
        start_s=10.0,
        start_v=6.0,
        driver=tuple(DriverAction(t, a) for a, t in driver),
        faults=tuple(faults),
    )
    return loop_class(
        cfg,
        load_policy(policy),
        ecu,
        TwinSession(case=case),
        recorder=recorder,
        traffic_filter=traffic_filter,
        twin_phase=twin_phase,
    )


def run_until(loop, t_end):
    loop.run(t_end - loop.k * 0.01)
    return loop


def states(loop):
    return [(round(tr["t"], 2), tr["to"], tr["reason"]) for tr in loop.result.transitions]


def test_engage_and_track_the_path():
    loop = run_until(make_loop(), 8.0)
    try:
        assert states(loop)[:2] == [
            (0.1, "STANDBY", "INPUTS_VALID"),
            (0.32, "ENGAGED", "ENGAGE_REQUEST"),
        ]  # the next tick after the switch
        assert loop.controller.sm.state == State.ENGAGED
        tracker = PathTracker(torch.float64)
        v_x, _, _, x, y, phi = loop.ecu.state.tolist()
        lat, head, _ = tracker.track(torch.tensor(x), torch.tensor(y), torch.tensor(phi), path_index("straight", 1))
        assert abs(float(lat)) < 0.3 and abs(float(head)) < 0.05
        assert 7.0 < v_x < 9.0  # speed kept near the 8 m/s target
        assert loop.ecu.stats.counts["cmd_valid"] == 400 and not any(
            k.startswith("cmd_bad") for k in loop.ecu.stats.counts
        )
    finally:
        loop.close()


def test_engaging_needs_the_mode_switched_on_after_start():
    # The car reports autonomous mode from the start: never engage without a fresh explicit act.
    loop = make_loop(driver=())
    loop.ecu.mode_switch = True
    run_until(loop, 2.0)
    try:
        assert loop.controller.sm.state == State.STANDBY
    finally:
        loop.close()


@pytest.mark.parametrize(
    "fault,reason,budget",
    [
        (Fault("silence", 3.0, 9.0), "EGO_INVALID", 0.1),
        (Fault("drop", 3.0, 9.0, "EGO_POSE"), "EGO_INVALID", 0.1),
        (Fault("corrupt_checksum", 3.0, 9.0, "EGO_MOTION"), "EGO_INVALID", 0.1),
        (Fault("freeze_counter", 3.0, 9.0, "VEHICLE_STATUS"), "EGO_INVALID", 0.15),
        (Fault("error_frames", 3.0, 9.0), "EGO_INVALID", 0.05),
    ],
)
def test_fallback_on_stale_or_invalid_ego_input(fault, reason, budget):
    loop = run_until(make_loop(faults=(fault,)), 5.0)
    try:
        fb = [s for s in states(loop) if s[1] == "FALLBACK"]
        assert fb and fb[0][2] == reason
        assert 3.0 - 1e-6 < fb[0][0] <= 3.0 + budget + 1e-6
    finally:
        loop.close()


def test_fallback_on_stale_twin_traffic_and_controlled_stop():
    drop_after_3s = lambda t, raw: None if t >= 3.0 else raw
    loop = run_until(make_loop(traffic_filter=drop_after_3s), 9.0)
    try:
        fb = [s for s in states(loop) if s[1] == "FALLBACK"]
        assert fb[0][2] == "TRAFFIC_STALE" and fb[0][0] <= 3.0 + 0.3 + 0.1
        # Latched controlled stop: the car has stopped and stays stopped.
        assert loop.ecu.state[0] < 0.05
        assert loop.controller.sm.state == State.FALLBACK and loop.controller.sent.enable
        assert loop.controller.sent.accel == pytest.approx(-1.5)
    finally:
        loop.close()


def lateral_error(loop, route, lane):
    v_x, _, _, x, y, phi = loop.ecu.state.tolist()
    lat, _, _ = PathTracker(torch.float64).track(
        torch.tensor(x), torch.tensor(y), torch.tensor(phi), path_index(route, lane)
    )
    return float(lat)


@pytest.mark.parametrize("route,lane", [("right", 2), ("left", 0)])
def test_fallback_stop_that_begins_at_a_turn_keeps_to_the_lane(route, lane):
    # The traffic stops at 4 s, as the car reaches the turn at 8 m/s: the stop brakes through the curve.
    drop_after_4s = lambda t, raw: None if t >= 4.0 else raw
    ends = {}
    for keep_lane in (True, False):
        loop = run_until(
            make_loop(
                route=route, lane=lane, traffic_filter=drop_after_4s, fallback=FallbackSection(keep_lane=keep_lane)
            ),
            9.0,
        )
        try:
            assert [s[2] for s in states(loop) if s[1] == "FALLBACK"] == ["TRAFFIC_STALE"]
            assert loop.ecu.state[0] < 0.05
            ends[keep_lane] = lateral_error(loop, route, lane)
        finally:
            loop.close()
    assert abs(ends[True]) < 0.5  # stopped in its lane (3.5 m wide)
    assert abs(ends[False]) > 2.0  # the held steering would have stopped it across the lane line


def test_fallback_on_traffic_flagged_invalid_by_the_twin():
    def invalidate(t, raw):
        if t < 3.0:
            return raw
        msg = msgpack.unpackb(raw, raw=False)
        msg["valid"], msg["reason"] = False, "sumo_error"
        return msgpack.packb(msg)

    loop = run_until(make_loop(traffic_filter=invalidate), 4.0)
    try:
        fb = [s for s in states(loop) if s[1] == "FALLBACK"]
        assert fb[0][2] == "TRAFFIC_INVALID" and fb[0][0] <= 3.0 + 0.1 + 1e-6
    finally:
        loop.close()


def test_driver_override_goes_inactive_at_once_then_re_engage():
    loop = run_until(make_loop(driver=(("mode_on", 0.3), ("brake_on", 3.0), ("brake_off", 3.5), ("mode_on", 4.0))), 5.0)
    try:
        seq = states(loop)
        assert (3.02, "STANDBY", "DRIVER_BRAKE") in seq or any(
            s[1] == "STANDBY" and s[2] == "DRIVER_BRAKE" and s[0] <= 3.04 for s in seq
        )
        assert seq[-1][1] == "ENGAGED" and seq[-1][0] >= 4.0
        assert not any(s[1] == "FALLBACK" for s in seq)
    finally:
        loop.close()


def test_out_of_drive_the_controller_goes_inactive_and_does_not_engage():
    loop = run_until(
        make_loop(
            driver=(
                ("mode_on", 0.3),
                ("gear_neutral", 2.0),
                ("mode_on", 2.5),
                ("gear_drive", 3.5),
                ("mode_off", 3.6),
                ("mode_on", 3.8),
            )
        ),
        4.5,
    )
    try:
        seq = states(loop)
        out = [s for s in seq if s[2] == "NOT_IN_DRIVE"]
        assert out and out[0][1] == "STANDBY" and 2.0 <= out[0][0] <= 2.06
        assert not any(
            s[1] == "ENGAGED" and 2.0 <= s[0] < 3.5 for s in seq
        )  # switching the mode on in N does not engage
        assert seq[-1][1] == "ENGAGED" and seq[-1][0] >= 3.8
        assert not any(s[1] == "FALLBACK" for s in seq)
    finally:
        loop.close()


def test_re_engage_after_fallback_needs_valid_inputs_and_mode_cycle():
    drop = lambda t, raw: None if 2.0 <= t < 3.0 else raw
    loop = run_until(
        make_loop(driver=(("mode_on", 0.3), ("mode_off", 4.0), ("mode_on", 5.0)), traffic_filter=drop), 6.0
    )
    try:
        seq = [s[1:] for s in states(loop)]
        assert ("FALLBACK", "TRAFFIC_STALE") in seq
        # Inputs came back at 3 s, but FALLBACK stays latched until the driver switches the mode off.
        fb_end = [s for s in states(loop) if s[2] == "ACKNOWLEDGED"]
        assert fb_end and fb_end[0][0] >= 4.0
        assert seq[-1] == ("ENGAGED", "ENGAGE_REQUEST")
    finally:
        loop.close()


@pytest.mark.parametrize("on_timeout", ["coast", "brake"])
def test_ecu_drops_to_manual_when_commands_stop_and_coasts_or_brakes_as_configured(on_timeout):
    loop = run_until(make_loop(), 2.0)
    loop.ecu.config = dataclasses.replace(loop.ecu.config, on_command_timeout=on_timeout)
    try:
        assert loop.ecu.auto_mode
        v_before = float(loop.ecu.state[0])
        for _ in range(150):  # controller silent for 1.5 s: only the ECU runs
            loop.k += 1
            loop._ecu_io(loop.t)
        assert not loop.ecu.auto_mode and loop.ecu.stats.counts["command_timeout"] == 1
        slowed = v_before - float(loop.ecu.state[0])
        assert (slowed < 0.5) if on_timeout == "coast" else (slowed > 2.5), (v_before, slowed)
    finally:
        loop.close()


def test_a_gateway_that_stops_actuating_while_engaged_disengages_the_controller():
    loop = run_until(make_loop(faults=(Fault("no_actuation", 2.0, 9.0),)), 4.0)
    try:
        engaged = [s for s in states(loop) if s[1] == "ENGAGED"]
        lost = [s for s in states(loop) if s[2] == "GATEWAY_INACTIVE"]
        assert engaged and engaged[0][0] < 1.0  # the gateway's reply within the grace time is no loss
        assert lost and lost[0][1] == "STANDBY" and 2.0 <= lost[0][0] <= 2.05, states(loop)  # one status frame
        assert loop.controller.sm.state == State.STANDBY
    finally:
        loop.close()


def test_a_command_the_tx_guard_refuses_never_leaves_and_ends_in_a_stop_or_fault():
    from vehicle_ctrl.can.tx import TxBounds

    loop = run_until(make_loop(), 1.0)
    try:
        assert loop.controller.sm.state == State.ENGAGED
        loop.sender.guard.bounds = TxBounds(accel_max=0.1)  # the tracker asks for more on its way to 8 m/s
        loop.run(1.0)
        # Engaged: a controlled stop. Its first command ramps down from the measured acceleration, over the
        # bound too: refused again, and a refused stop is a FAULT, with nothing but inactive frames after it.
        assert [s[1:] for s in states(loop)][-2:] == [("FALLBACK", "TX_REFUSED"), ("FAULT", "TX_REFUSED")], states(loop)
        assert loop.sender.stats["refused"] == 2
        assert not any(k.startswith("cmd_bad") for k in loop.ecu.stats.counts)
        assert loop.ecu.cmd_applied[2] == 0  # the last command the car took: ENABLE=0
    finally:
        loop.close()


def _broken_policy(tmp_path, bad: float):
    """Drives straight at +0.8 m/s^2, then outputs `bad` once y > -30 m."""

    class Broken(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.bad = bad

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            out = torch.cat([torch.zeros(obs.shape[0], 1), torch.full((obs.shape[0], 1), 0.6)], dim=1)
            y = obs[:, 4:5]
            return torch.where((y > -1.0) & (y < -0.01), torch.full_like(out, self.bad), out)

    from vehicle_ctrl.core.action import SIM_ACTION_SCALING

    return save_policy(
        Broken(),
        tmp_path / "broken_policy",
        name="broken",
        algorithm="test",
        alpha=0.3,
        m=3,
        scaling=SIM_ACTION_SCALING,
    )


@pytest.mark.parametrize("monitor", [True, False])
@pytest.mark.parametrize(
    "bad, reason, count",
    [(float("nan"), "POLICY_NAN", "policy_nan"), (1e6, "POLICY_OUT_OF_RANGE", "policy_out_of_range")],
)
def test_unusable_policy_output_leads_to_fallback(tmp_path, monitor, bad, reason, count):
    loop = run_until(make_loop(policy=_broken_policy(tmp_path, bad), monitor=monitor), 6.0)
    try:
        fb = [s for s in states(loop) if s[1] == "FALLBACK"]
        assert fb and fb[0][2] == reason
        assert loop.controller.counts[count] >= 1
        assert not any(k.startswith("cmd_bad") for k in loop.ecu.stats.counts)
    finally:
        loop.close()


def test_missed_deadline_leads_to_fallback():
    loop = run_until(make_loop(), 2.0)
    try:
        c = loop.controller
        t = loop.t
        while c.ticks < c.schedule.next_tick:  # up to the next deciding tick
            c.tick(t)
            t += 0.02
        out = c.tick(t, lag=0.2)
        assert (
            out.transition and out.transition.new == State.FALLBACK and out.transition.reason == Reason.DEADLINE_MISSED
        )
    finally:
        loop.close()


@pytest.mark.parametrize("tolerance", [0.05, 0.3])
def test_after_a_stall_the_first_tick_decides_and_its_lag_is_checked(tolerance):
    # A 0.15 s stall right after a decision: the first tick after it decides (not the tick count's
    # next one, up to a model step later), and the stall's lag meets the deadline check there.
    loop = make_loop()
    loop.controller.config = dataclasses.replace(loop.controller.config, loop=LoopSection(deadline_tolerance=tolerance))
    loop.ecu.config = dataclasses.replace(
        loop.ecu.config, command_timeout=0.5
    )  # the car stays in auto mode over the stall
    run_until(loop, 2.0)
    try:
        c = loop.controller
        loop.step()
        while c.schedule.last_t != pytest.approx(loop.t - 0.01, abs=1e-6):  # just after a deciding tick
            loop.step()
        decided_at, tick = c.schedule.last_t, c.ticks
        decisions = c.counts["decisions"]
        loop.stall_controller(0.15)
        loop.step()
        assert c.ticks == tick + 1 and c.schedule.last_t == pytest.approx(decided_at + 0.16, abs=1e-6)
        assert c.counts["decisions"] == decisions + 1  # decided, on fresh inputs
        assert c.schedule.next_tick - tick in (
            c.schedule.decision_every - 1,
            c.schedule.decision_every,
        )  # on the tick count again
        missed = tolerance < 0.15
        assert c.counts["deadline_misses"] == int(missed)
        assert c.sm.state == (State.FALLBACK if missed else State.ENGAGED)
        if missed:
            assert c.sm.reason == Reason.DEADLINE_MISSED
    finally:
        loop.close()


def test_frames_leave_at_their_send_slot_and_late_ticks_count():
    loop = run_until(make_loop(), 0.5)
    try:
        host = loop.host
        t0 = time.monotonic()
        host.step(loop.t + 0.02, 0.0, send_slot=t0 + 0.03)
        assert time.monotonic() - t0 >= 0.03 and host.slot_misses == 0
        t1 = time.monotonic()
        host.step(loop.t + 0.04, 0.0, send_slot=t1 - 0.001)  # already past: sent at once, counted
        assert time.monotonic() - t1 < 0.03 and host.slot_misses == 1
    finally:
        loop.close()


def test_host_tracks_the_receive_stamp_of_the_newest_ego_frame():
    loop = run_until(make_loop(), 0.2)
    rx = can.Bus(interface="virtual", channel="stamp-test")
    tx = can.Bus(interface="virtual", channel="stamp-test")
    try:
        host = ControllerHost(loop.controller, rx, loop.sender, None, wall_clock=True)
        packer = Packer(CanCodec())
        before = time.time()
        frame_id, data = packer.pack("EGO_MOTION", {"VX": 5.0})
        tx.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        host.drain_can(loop.t)
        assert host.newest_ego_stamp is not None and before <= host.newest_ego_stamp <= time.time()
        stamp = host.newest_ego_stamp
        frame_id, data = packer.pack("CONTROL_CMD", {"STEER_ANGLE_CMD": 0.0, "ACCEL_CMD": 0.0, "ENABLE": 0})
        tx.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))  # not an ego input
        host.drain_can(loop.t)
        assert host.newest_ego_stamp == stamp
    finally:
        rx.shutdown()
        tx.shutdown()
        loop.close()


class LateWakingLoop(ClosedLoop):
    """The closed loop with every 10 ms step woken 0-8 ms late (seeded), as a real-time loop wakes."""

    lags = np.random.default_rng(0).uniform(0.0, 0.008, 2000)

    @property
    def t(self) -> float:
        return super().t + float(self.lags[self.k])


def test_decisions_land_on_every_fifth_tick_whatever_the_tick_times_and_replay(tmp_path):
    rec = Recorder(tmp_path / "rec", flush_interval=0.05, new_drive_folder=False)
    loop = run_until(make_loop(recorder=rec, loop_class=LateWakingLoop), 6.0)
    loop.close()
    rec.close()
    events = list(read_events(tmp_path / "rec"))
    ticks = [e["t"] for e in events if e["k"] == "tick"]
    decided = [ticks.index(e["t"]) for e in events if e["k"] == "decision"]
    assert len(decided) > 40 and set(np.diff(decided)) == {5}  # every fifth tick, however late each one woke
    assert np.ptp(np.diff(ticks)) > 0.01  # the tick times did jitter
    report = replay(tmp_path / "rec")
    assert report.match and report.decisions == len(decided), format_report(report)


def test_decisions_lock_onto_the_phase_of_the_twin_messages(tmp_path):
    # The twin publishes 40 ms after the controller's deciding ticks, so without the lock every
    # decision would see a 60 ms old world. A tick sooner per decision, then in phase for good.
    rec = Recorder(tmp_path / "rec", flush_interval=0.05, new_drive_folder=False)
    loop = run_until(make_loop(recorder=rec, twin_phase=4), 6.0)
    loop.close()
    rec.close()
    events = list(read_events(tmp_path / "rec"))
    ticks = [e["t"] for e in events if e["k"] == "tick"]
    decisions = [e for e in events if e["k"] == "decision"]
    ages = [d["traffic_age_ms"] for d in decisions]
    assert ages[0] == pytest.approx(60.0) and ages[1] == pytest.approx(40.0) and ages[2] == pytest.approx(20.0)
    assert max(ages[2:]) < 20.0 + 1e-6 and len(ages) > 40
    decided = [ticks.index(d["t"]) for d in decisions]
    assert list(np.diff(decided[:3])) == [4, 4] and set(np.diff(decided[2:])) == {5}
    assert loop.controller.sm.state == State.ENGAGED
    report = replay(tmp_path / "rec")
    assert report.match and report.decisions == len(decisions), format_report(report)


def test_a_policy_step_that_is_no_whole_number_of_command_periods_is_refused(tmp_path, capsys):
    from vehicle_ctrl.runtime.service import prepare

    meta = json.loads(BASELINE.with_suffix(".json").read_text()) | {"model_step": 0.05}  # 2.5 periods at 50 Hz
    (tmp_path / "odd.json").write_text(json.dumps(meta))
    (tmp_path / "odd.pt").write_bytes(BASELINE.with_suffix(".pt").read_bytes())
    with pytest.raises(ConfigError, match="model step of 0.05 s is not a whole number of command periods"):
        Controller(ControllerConfig(), load_policy(tmp_path / "odd"), CanCodec())
    config = tmp_path / "odd.toml"
    config.write_text(f'[policy]\npath = "{tmp_path / "odd"}"\n')
    assert prepare(str(config)) == 2
    assert "command_rate_hz = 50: the policy's model step of 0.05 s" in capsys.readouterr().out


def test_state_machine_table():
    sm = StateMachine()
    ok = dict(ego_valid=True, traffic_valid=True, traffic_stale=False, brake=False, steer_override=False)
    assert sm.update(0, Health(auto_mode=False, **ok)).new == State.STANDBY
    assert sm.update(0, Health(auto_mode=True, **ok)).new == State.ENGAGED
    assert sm.update(0, Health(auto_mode=True, **(ok | {"steer_override": True}))).reason == Reason.DRIVER_STEER
    sm.update(0, Health(auto_mode=False, **ok))
    assert sm.update(0, Health(auto_mode=True, in_drive=False, **ok)) is None  # not in D: no engaging
    assert sm.update(0, Health(auto_mode=True, **ok)).new == State.ENGAGED
    assert sm.update(0, Health(auto_mode=True, in_drive=False, **ok)).reason == Reason.NOT_IN_DRIVE
    assert sm.update(0, Health(auto_mode=True, **ok)) is None  # needs the mode switched off first
    sm.update(0, Health(auto_mode=False, **ok))
    assert sm.update(0, Health(auto_mode=True, **ok)).new == State.ENGAGED
    assert sm.update(0, Health(auto_mode=True, monitor_fallback=True, **ok)).reason == Reason.MONITOR_FALLBACK
    assert sm.update(0, Health(auto_mode=True, **ok)) is None  # latched
    assert (
        sm.update(0, Health(auto_mode=False, **(ok | {"ego_valid": False}))).reason == Reason.EGO_INVALID
    )  # now latched by it
    assert sm.update(0, Health(auto_mode=False, **(ok | {"ego_valid": False}))) is None  # inputs still invalid
    assert sm.update(0, Health(auto_mode=False, **ok)).reason == Reason.ACKNOWLEDGED
    assert sm.fault(0, Reason.BUS_GONE).new == State.FAULT


def test_only_a_monitor_stop_ends_by_itself_when_the_monitor_clears_it():
    ok = dict(
        ego_valid=True, traffic_valid=True, traffic_stale=False, brake=False, steer_override=False, auto_mode=True
    )

    def stopped_by(**cause):
        sm = StateMachine()
        sm.update(0, Health(**(ok | {"auto_mode": False})))
        sm.update(0, Health(**ok))
        assert sm.update(0, Health(**(ok | cause))).new == State.FALLBACK
        return sm

    sm = stopped_by(monitor_fallback=True)
    assert sm.update(0, Health(**(ok | {"monitor_clear": True, "brake": True}))) is None  # the driver's brake wins
    tr = sm.update(0, Health(**(ok | {"monitor_clear": True})))
    assert (tr.new, tr.reason) == (State.ENGAGED, Reason.MONITOR_CLEAR)
    sm = stopped_by(monitor_fallback=True)
    tr = sm.update(0, Health(**(ok | {"traffic_stale": True})))  # an input fault during a monitor stop latches it
    assert (tr.new, tr.reason) == (State.FALLBACK, Reason.TRAFFIC_STALE)
    assert sm.update(0, Health(**(ok | {"monitor_clear": True}))) is None
    for cause in ({"policy_nan": True}, {"deadline_missed": True}, {"traffic_valid": False}, {"route_complete": True}):
        sm = stopped_by(**cause)
        assert sm.update(0, Health(**(ok | {"monitor_clear": True}))) is None, cause  # latched: only the driver ends it


def test_recording_reads_back_complete(tmp_path):
    rec = Recorder(tmp_path / "rec", flush_interval=0.05, new_drive_folder=False)
    loop = run_until(make_loop(recorder=rec), 3.0)
    loop.close()
    rec.close()
    events = list(read_events(tmp_path / "rec"))
    kinds = {e["k"] for e in events}
    assert {"meta", "tick", "traffic", "decision", "transition", "stop"} <= kinds
    assert sum(e["k"] == "tick" for e in events) == 150
    assert sum(e["k"] == "decision" for e in events) == loop.controller.counts["decisions"]
    frames = list(read_can(tmp_path / "rec"))
    tx = [f for f in frames if not f.is_rx and f.arbitration_id == 0x200]
    rx = [f for f in frames if f.is_rx]
    assert len(tx) == 150 and len(rx) > 500
    ts = [e["t"] for e in events]
    assert ts == sorted(ts)
    res = subprocess.run(
        [sys.executable, "-m", "vehicle_ctrl.cli", "can", "check", str(next((tmp_path / "rec").glob("can*.log")))],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stdout


class EchoingLoop(ClosedLoop):
    """The closed loop on a bus that hands the controller its own frames back, as udp_multicast does."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.ctrl_bus.shutdown()
        self.ctrl_bus = can.Bus(interface="virtual", channel=self.ecu_bus.channel_id, receive_own_messages=True)
        self.sender = GuardedSender(self.ctrl_bus, self.codec)
        self.host = ControllerHost(self.controller, self.ctrl_bus, self.sender, self.recorder)


def test_an_echoing_bus_records_each_sent_frame_once_and_the_recording_checks(tmp_path):
    rec = Recorder(tmp_path / "rec", flush_interval=0.05, new_drive_folder=False)
    loop = run_until(make_loop(recorder=rec, loop_class=EchoingLoop), 3.0)
    loop.close()
    rec.close()
    assert loop.host.counts["own_echo"] >= 150 and loop.host.counts["foreign_on_tx_id"] == 0
    frames = list(read_can(tmp_path / "rec"))
    assert not [f for f in frames if f.is_rx and f.arbitration_id in (0x200, 0x210)]
    assert check_log(CanCodec(), next((tmp_path / "rec").glob("can*.log")))["ok"]
    events = list(read_events(tmp_path / "rec"))
    assert sum(e["rx"] for e in events if e["k"] == "tick") == sum(f.is_rx for f in frames)
    report = replay(tmp_path / "rec")
    assert report.match and report.decisions > 20, format_report(report)


def test_a_frame_on_our_id_that_we_did_not_send_is_counted_and_recorded():
    loop = run_until(make_loop(), 0.2)
    rx = can.Bus(interface="virtual", channel="foreign-test")
    other = can.Bus(interface="virtual", channel="foreign-test")
    try:
        host = ControllerHost(loop.controller, rx, loop.sender, None)
        frame_id, data = Packer(CanCodec()).pack("CONTROL_CMD", {"STEER_ANGLE_CMD": 0.3, "ACCEL_CMD": 1.0, "ENABLE": 1})
        other.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        host.drain_can(loop.t)
        assert host.counts == {"own_echo": 0, "foreign_on_tx_id": 1} and host.rx_in_tick == 1
    finally:
        rx.shutdown()
        other.shutdown()
        loop.close()


def test_received_frames_are_recorded_at_their_receive_time_on_a_real_bus(tmp_path):
    loop = run_until(make_loop(), 0.2)
    rx = can.Bus(interface="virtual", channel="rx-stamp-test")
    tx = can.Bus(interface="virtual", channel="rx-stamp-test")
    rec = Recorder(tmp_path / "rec", flush_interval=0.05, new_drive_folder=False)
    try:
        host = ControllerHost(loop.controller, rx, loop.sender, rec, wall_clock=True)
        frame_id, data = Packer(CanCodec()).pack("EGO_MOTION", {"VX": 5.0})
        sent = time.monotonic()
        tx.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        time.sleep(0.05)
        host.drain_can(time.monotonic())  # the tick comes 50 ms after the frame
    finally:
        rx.shutdown()
        tx.shutdown()
        loop.close()
        rec.close()
    (frame,) = [f for f in read_can(tmp_path / "rec") if f.is_rx]
    assert abs(frame.timestamp - sent) < 0.02


def test_non_finite_numbers_are_recorded_as_null_in_strict_json(tmp_path):
    rec = Recorder(tmp_path / "rec", flush_interval=0.05, new_drive_folder=False)
    rec.event("decision", 1.0, traffic_age_ms=math.inf, policy_action=[math.nan, 0.5], nested={"x": -math.inf})
    rec.close()
    (line,) = (tmp_path / "rec" / "events-0000.jsonl").read_text().splitlines()
    record = json.loads(line, parse_constant=lambda c: pytest.fail(f"{c} is not JSON"))
    assert record == {
        "k": "decision",
        "t": 1.0,
        "traffic_age_ms": None,
        "policy_action": [None, 0.5],
        "nested": {"x": None},
    }


def test_old_drives_are_removed_oldest_first_to_keep_the_folder_within_its_budget(tmp_path):
    from vehicle_ctrl.runtime.recorder import prune_drives

    for k, size in enumerate((300, 200, 100)):  # names sort by start time, as the recorder names them
        drive = tmp_path / f"20261218-0{k}0000-1"
        drive.mkdir()
        (drive / "events-0000.jsonl").write_bytes(b"x" * size)
    (tmp_path / "notes").mkdir()  # not a drive: never touched
    removed = prune_drives(tmp_path, 250)
    assert [p.name for p in removed] == ["20261218-000000-1", "20261218-010000-1"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["20261218-020000-1", "notes"]
    assert prune_drives(tmp_path, 250) == []


def test_sd_notify_over_a_real_unix_datagram_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(path)
    server.settimeout(2.0)
    try:
        n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
        assert n.watchdog_interval == pytest.approx(1.0)
        assert n.ready("up") and server.recv(100) == b"READY=1\nSTATUS=up"
        assert n.watchdog() and server.recv(100) == b"WATCHDOG=1"
        assert (
            n.extend_timeout(300, "building") and server.recv(100) == b"EXTEND_TIMEOUT_USEC=300000000\nSTATUS=building"
        )
        n.close()
    finally:
        server.close()
    assert Notifier({}).ready() is False  # not under systemd: a no-op
    assert Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "5", "WATCHDOG_PID": "1"}).watchdog_interval is None


def test_prepare_builds_the_monitor_without_a_bus_and_refuses_bad_configs(tmp_path, capsys):
    from vehicle_ctrl.runtime.service import prepare

    good = tmp_path / "good.toml"
    good.write_text('[monitor]\nbackend = "trace"\n[can]\ninterface = "socketcan"\nchannel = "no-such-can"\n')
    assert prepare(str(good)) == 0  # the bus named there does not exist: prepare never opens it
    bad = tmp_path / "bad.toml"
    bad.write_text('[monitor]\nbakend = "trace"\n')
    assert prepare(str(bad)) == 2
    assert "bad.toml.monitor.bakend: unknown key" in capsys.readouterr().out


def test_config_errors_name_the_key(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[monitor]\nenabld = true\n")
    with pytest.raises(ConfigError, match=r"c.toml.monitor.enabld: unknown key"):
        load_config(str(f))
    f.write_text("[limits]\nmax_steer = [0.4]\n")
    with pytest.raises(ConfigError, match="max_steer needs 4 values"):
        load_config(str(f))
    f.write_text('[route]\nmovement = "up"\n')
    with pytest.raises(ConfigError, match="route"):
        load_config(str(f))
    f.write_text('[monitor]\nbackend = "jit"\n')
    with pytest.raises(ConfigError, match="backend must be trace, compile or eager"):
        load_config(str(f))
    f.write_text('[policy]\nbackend = "aot"\n')
    with pytest.raises(ConfigError, match="policy: backend must be torchscript or compile"):
        load_config(str(f))
    f.write_text("[loop]\nsend_offset = 0.02\n")
    with pytest.raises(ConfigError, match="send_offset must be in"):
        load_config(str(f))
    f.write_text('[loop]\ncommand_rate_hz = "fast"\n')
    with pytest.raises(ConfigError, match="loop.command_rate_hz: must be a number"):
        load_config(str(f))
    car = load_config(str(REPO / "systemd" / "vehicle-ctrl.toml"))
    assert car.can.channel == "can0" and car.policy.backend == car.monitor.backend == "compile"
    res = _run_service(f)
    assert res.returncode == 2 and "command_rate_hz" in res.stdout


def test_metadata_mismatch_refused(tmp_path):
    for name in ("tracker_baseline.pt", "tracker_baseline.json"):
        (tmp_path / name).write_bytes((BASELINE.parent / name).read_bytes())
    meta = json.loads((tmp_path / "tracker_baseline.json").read_text())
    meta["observation"]["digest"] = "0000000000000000"
    (tmp_path / "tracker_baseline.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="observation digest .* another observation layout"):
        load_policy(tmp_path / "tracker_baseline.pt")
    (tmp_path / "tracker_baseline.json").write_text("{not json")
    with pytest.raises(PolicyError, match="not valid JSON"):
        load_policy(tmp_path / "tracker_baseline")
    (tmp_path / "tracker_baseline.json").unlink()
    with pytest.raises(PolicyError, match="metadata file not found"):
        load_policy(tmp_path / "tracker_baseline")
    (tmp_path / "junk.pt").write_bytes(b"not torchscript")
    junk = json.loads(BASELINE.with_suffix(".json").read_text()) | {
        "weights_sha256": weights_digest(tmp_path / "junk.pt")
    }
    (tmp_path / "junk.json").write_text(json.dumps(junk))
    with pytest.raises(PolicyError, match="not a loadable TorchScript"):
        load_policy(tmp_path / "junk")


def test_swapped_weights_and_a_missing_hash_are_refused(tmp_path):
    shipped = REPO / "models" / "gcbf_mbpo"
    (tmp_path / "p.json").write_bytes(shipped.with_suffix(".json").read_bytes())
    (tmp_path / "p.pt").write_bytes(BASELINE.with_suffix(".pt").read_bytes())  # other weights, same layout
    with pytest.raises(PolicyError, match=r"p.json: weights_sha256 is .* but p.pt hashes to"):
        load_policy(tmp_path / "p")
    meta = json.loads(shipped.with_suffix(".json").read_text())
    del meta["weights_sha256"]
    (tmp_path / "p.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="metadata lacks weights_sha256"):
        load_policy(tmp_path / "p")


@pytest.mark.parametrize(
    "scaling, key",
    [
        ({"steer_scale": 5.0}, "action_scaling.steer_scale"),
        ({"accel_scale": 50.0}, "action_scaling.accel_scale/accel_offset"),
        ({"accel_scale": -3.0}, "action_scaling.accel_scale"),
    ],
)
def test_an_action_scaling_beyond_a_car_is_refused_naming_the_key(tmp_path, scaling, key):
    for suffix in (".pt", ".json"):
        (tmp_path / f"p{suffix}").write_bytes(BASELINE.with_suffix(suffix).read_bytes())
    meta = json.loads(BASELINE.with_suffix(".json").read_text())
    meta["action_scaling"] |= scaling
    (tmp_path / "p.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match=key):
        load_policy(tmp_path / "p")


class _Outputs(torch.nn.Module):
    def __init__(self, width: int, value: float) -> None:
        super().__init__()
        self.width, self.value = width, value

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.full((obs.shape[0], self.width), self.value)


@pytest.mark.parametrize(
    "width, value, message",
    [(3, 0.0, r"returns \(1, 3\) .* an action is \[1, 2\]"), (2, 1e6, r"finite and in \[-1, 1\]")],
)
def test_a_module_with_another_output_is_refused(tmp_path, width, value, message):
    from vehicle_ctrl.core.action import SIM_ACTION_SCALING

    save_policy(
        _Outputs(width, value), tmp_path / "p", name="p", algorithm="test", alpha=0.1, m=3, scaling=SIM_ACTION_SCALING
    )
    with pytest.raises(PolicyError, match=message):
        load_policy(tmp_path / "p")


def _run_service(config) -> subprocess.CompletedProcess:
    """`vehicle-ctrl run --config CONFIG` to its end (a start-up that must stop), output captured."""
    return subprocess.run(
        [sys.executable, "-m", "vehicle_ctrl.cli", "run", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )


def _service_config(tmp_path, policy="models/tracker_baseline"):
    cfg = tmp_path / "ctrl.toml"
    cfg.write_text(
        f'[can]\ninterface = "virtual"\nchannel = "svc"\n[policy]\npath = "{policy}"\n'
        f'[twin]\ntraffic_endpoint = "tcp://127.0.0.1:1"\nego_endpoint = "tcp://127.0.0.1:2"\n'
        f'[recording]\nfolder = "{tmp_path / "rec"}"\nflush_interval = 0.05\n'
    )
    return cfg


def test_sigterm_sends_inactive_frames_flushes_and_exits_zero(tmp_path):
    notify = str(tmp_path / "n.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(notify)
    server.settimeout(10)
    proc = subprocess.Popen(
        [sys.executable, "-m", "vehicle_ctrl.cli", "run", "--config", str(_service_config(tmp_path))],
        env=os.environ | {"NOTIFY_SOCKET": notify},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list((tmp_path / "rec").glob("*/events-0000.jsonl")):
            time.sleep(0.2)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        assert server.recv(100) == b"STOPPING=1"
    finally:
        server.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    logs = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    assert any(l["msg"] == "stopped" for l in logs)
    events = list(read_events(next((tmp_path / "rec").iterdir())))
    assert events[-1]["k"] == "stop"
    tx = [f for f in read_can(next((tmp_path / "rec").iterdir())) if not f.is_rx and f.arbitration_id == 0x200]
    _, last = CanCodec().unpack(0x200, bytes(tx[-1].data))
    assert len(tx) > 20 and last["ENABLE"] == 0 and last["ACCEL_CMD"] == 0.0


def test_unusable_policy_is_a_fault_exit(tmp_path):
    res = _run_service(_service_config(tmp_path, "models/missing"))
    assert res.returncode == 1
    assert "policy unusable" in res.stderr and "missing.pt" in res.stderr


def test_a_recording_folder_that_cannot_be_made_is_a_message_not_a_traceback(tmp_path):
    (tmp_path / "a_file").write_text("")
    cfg = _service_config(tmp_path)
    cfg.write_text(cfg.read_text().replace(str(tmp_path / "rec"), str(tmp_path / "a_file" / "rec")))
    res = _run_service(cfg)
    assert res.returncode == 1
    assert "cannot start" in res.stdout and "a_file" in res.stdout and "Traceback" not in res.stderr


def test_a_malformed_endpoint_stops_start_up_naming_the_key(tmp_path):
    cfg = _service_config(tmp_path)
    cfg.write_text(
        cfg.read_text().replace('traffic_endpoint = "tcp://127.0.0.1:1"', 'traffic_endpoint = "tcp//127.0.0.1:99999"')
    )
    res = _run_service(cfg)
    assert (
        res.returncode == 2 and "twin: traffic_endpoint: 'tcp//127.0.0.1:99999' is not a ZeroMQ endpoint" in res.stdout
    )
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize("signame", ["SIGABRT", "SIGXCPU"])
def test_the_watchdogs_and_the_rt_limits_signals_end_in_inactive_frames_in_the_state_directory(tmp_path, signame):
    cfg = _service_config(tmp_path)
    cfg.write_text(cfg.read_text().replace(f'folder = "{tmp_path / "rec"}"', 'folder = "recordings"'))
    state = tmp_path / "state"
    proc = subprocess.Popen(
        [sys.executable, "-m", "vehicle_ctrl.cli", "run", "--config", str(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env=os.environ | {"STATE_DIRECTORY": str(state)},
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not list(state.glob("recordings/*/events-0000.jsonl")):
            time.sleep(0.2)
        time.sleep(1.0)
        proc.send_signal(getattr(signal, signame))
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    stopped = [json.loads(line) for line in err.splitlines() if line.startswith("{") and '"stopped"' in line]
    assert stopped and stopped[0]["reason"] == signame
    (drive,) = state.glob("recordings/*")
    tx = [f for f in read_can(drive) if not f.is_rx and f.arbitration_id == 0x200]
    assert CanCodec().unpack(0x200, bytes(tx[-1].data))[1]["ENABLE"] == 0


def test_systemd_units_verify(tmp_path):
    units = tmp_path / "units"
    units.mkdir()
    venv_root = Path(sys.executable).parent.parent
    for name in ("vehicle-ctrl.service", "vehicle-twin.service", "can0-setup.service"):
        text = (
            (REPO / "systemd" / name)
            .read_text()
            .replace("/opt/vehicle-ctrl/.venv", str(venv_root))
            .replace("/opt/vehicle-ctrl", str(REPO))
        )
        (units / name).write_text(text)
    res = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", *map(str, sorted(units.iterdir()))],
        capture_output=True,
        text=True,
        env=os.environ | {"SYSTEMD_LOG_LEVEL": "warning"},
    )
    assert res.returncode == 0, res.stderr
    assert res.stderr.strip() == "", res.stderr
    network = (REPO / "systemd" / "80-can0.network").read_text()
    assert "[CAN]" in network and "BitRate=500000" in network and "RestartSec=" in network
