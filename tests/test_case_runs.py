"""Case runs, replay and the demo, as a test engineer uses them (through the CLI where it matters)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from vehicle_ctrl.core.action import SIM_ACTION_SCALING
from vehicle_ctrl.harness.case_run import OUTCOMES, deterministic_part, run_case
from vehicle_ctrl.policy.format import load_policy, save_policy
from vehicle_ctrl.runtime.config import MonitorSection
from vehicle_ctrl.runtime.recorder import read_events
from vehicle_ctrl.runtime.replay import RecordingError, replay
from vehicle_ctrl.world.cases import load_case

REPO = Path(__file__).resolve().parents[1]
# A policy that pulls out beside right_2's slow leader: the scene the monitor-stop tests below need (the default
# policy need not drive into it).
STOP_SCENE_POLICY = REPO / "tests" / "fixtures" / "policy_1910k" / "gcbf_mbpo"
CLI = [sys.executable, "-m", "vehicle_ctrl.cli"]
SUMMARY_KEYS = {
    "case",
    "policy",
    "monitor",
    "outcome",
    "min_distance_m",
    "violation",
    "monitor_interventions",
    "fallbacks",
    "duration_s",
    "behaviors",
}


@pytest.fixture(scope="module")
def baseline():
    return load_policy(REPO / "models" / "tracker_baseline")


def test_case_run_cli_writes_summary_figure_and_recording(tmp_path):
    out = tmp_path / "run"
    res = subprocess.run(
        [*CLI, "case", "run", "straight_0", "--out", str(out), "--json"], capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert SUMMARY_KEYS <= set(summary) and summary["outcome"] in OUTCOMES and summary["monitor"] == "on"
    assert (out / "birdseye.png").stat().st_size > 10_000
    assert json.loads((out / "summary.json").read_text()) == summary
    assert {e["k"] for e in read_events(out)} >= {"meta", "tick", "decision", "traffic", "stop"}


def test_same_case_same_result_bit_for_bit(tmp_path, baseline):
    a = run_case(load_case("right_1"), baseline, out=tmp_path / "a", figure=False)
    b = run_case(load_case("right_1"), baseline, out=tmp_path / "b", figure=False)
    assert deterministic_part(a) == deterministic_part(b)
    strip = lambda evs: [
        {k: v for k, v in e.items() if k not in ("compute_ms", "monitor")} for e in evs if e["k"] == "decision"
    ]
    da, db = strip(read_events(tmp_path / "a")), strip(read_events(tmp_path / "b"))
    assert da == db and len(da) > 20


def test_monitor_prevents_the_collision_the_policy_alone_makes(tmp_path, baseline):
    off = run_case(load_case("left_0"), baseline, monitor=False)
    on = run_case(load_case("left_0"), baseline, monitor=True)
    assert off["outcome"] == "collision" and off["monitor_interventions"] == 0
    assert on["outcome"] != "collision" and on["min_distance_m"] > 2.5 and on["monitor_interventions"] > 0
    assert "decelerating" in on["behaviors"]


def test_a_latched_stop_steers_where_the_monitor_finds_braking_clear_not_into_a_slow_leader(tmp_path):
    # right_2 started at 4 m/s, 3 m further on, the fixture policy: it pulls out beside the slow leader and
    # asks to cut back; the monitor's fallback latches level with it. Holding the steering of that last
    # decision turned the car into the slow leader (a collision at 1.89 m); the stop now steers, decision
    # by decision, by the monitor's choice among the braking candidates, and stops clear.
    import dataclasses

    case = dataclasses.replace(load_case("right_2"), ego_v=4.0, ego_s=load_case("right_2").ego_s + 3.0)
    latched = MonitorSection(release_after=0)  # the stop kept to its end, to see where it steers
    summary = run_case(case, load_policy(STOP_SCENE_POLICY), monitor=latched, out=tmp_path, figure=False)
    assert summary["outcome"] == "fallback_stop" and summary["min_distance_m"] > 2.5, summary
    stops = [e["monitor"]["stop"] for e in read_events(tmp_path) if e["k"] == "decision" and "stop" in e["monitor"]]
    assert stops and {s["verdict"] for s in stops} <= {"yielded", "fallback"}
    assert all(s["action"][1] == SIM_ACTION_SCALING.accel_range[0] for s in stops)  # braking candidates only


def test_a_monitor_stop_ends_at_standstill_once_the_policy_passes_again(tmp_path):
    # right_2, the fixture policy: it pulls out beside the slow leader, the monitor finds no safe action and
    # stops the car. Latched, that stop ends the drive; with the release the car stops, goes on once the
    # policy's own action has passed the monitor 5 decisions in a row at standstill, and reaches the exit.
    policy = load_policy(STOP_SCENE_POLICY)
    latched = run_case(load_case("right_2"), policy, monitor=MonitorSection(release_after=0))
    assert latched["outcome"] == "fallback_stop"
    released = run_case(load_case("right_2"), policy, out=tmp_path, figure=False)
    assert released["outcome"] == "reached" and released["min_distance_m"] > 2.5, released
    events = list(read_events(tmp_path))
    ends = [e for e in events if e["k"] == "transition" and e["reason"] == "MONITOR_CLEAR"]
    assert ends and all(e["from"] == "FALLBACK" and e["to"] == "ENGAGED" for e in ends)
    decisions = [e for e in events if e["k"] == "decision"]
    for end in ends:  # released at standstill, after 5 decisions in the stop at which the policy's own action passed
        before = [d for d in decisions if d["t"] <= end["t"]][-5:]
        assert len(before) == 5 and all(
            d["ego"][0] < 0.1 and d["state"] == "FALLBACK" and d["monitor"]["verdict"] == "passed" for d in before
        ), before


def test_a_monitor_stop_released_only_at_standstill_keeps_the_tracker_out_of_the_oncoming_lanes():
    # The tracker in left_2 from 8 m/s, 3 m on: the monitor stops it at the junction. Released while still
    # braking (3.8 m/s), it accelerated on into the oncoming lanes, was stopped there again and was hit
    # (1.93 m). Released only from a standstill it waits where it stopped, clear.
    import dataclasses

    case = dataclasses.replace(load_case("left_2"), ego_v=8.0, ego_s=load_case("left_2").ego_s + 3.0, duration=20.0)
    summary = run_case(case, load_policy(REPO / "models" / "tracker_baseline"))
    assert summary["outcome"] != "collision" and summary["min_distance_m"] > 2.5 and summary["fallbacks"] >= 1, summary


def test_any_case_file_runs(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text(
        (REPO / "vehicle_ctrl" / "world" / "cases" / "straight_1.toml")
        .read_text()
        .replace('name = "straight_1"', 'name = "mine"')
        .replace("duration = 45.0", "duration = 3.0")
    )
    res = subprocess.run([*CLI, "case", "run", str(f), "--json"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and json.loads(res.stdout)["case"] == "mine"
    assert json.loads(res.stdout)["duration_s"] <= 3.0


def test_malformed_case_file_refused(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('name = "bad"\nroute = "sideways"\nexit_lane = 0\nduration = 5.0\n[ego]\ns = 1.0\nv = 1.0\n')
    res = subprocess.run([*CLI, "case", "run", str(f)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "bad.toml: route: 'sideways' is not one of" in res.stderr


def test_replay_matches_then_detects_a_forced_mismatch(tmp_path, baseline):
    run_case(load_case("left_2"), baseline, out=tmp_path / "run", figure=False)
    res = subprocess.run([*CLI, "replay", str(tmp_path / "run")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "MATCH" in res.stdout, res.stdout + res.stderr
    # Tamper with one recorded command: replay must say where it diverged.
    events = tmp_path / "run" / "recording" / "events-0000.jsonl"
    lines = events.read_text().splitlines()
    k = [i for i, l in enumerate(lines) if '"k":"decision"' in l][10]
    rec = json.loads(lines[k])
    rec["command"][1] += 0.5
    lines[k] = json.dumps(rec)
    events.write_text("\n".join(lines) + "\n")
    report = replay(tmp_path / "run")
    assert not report.match and report.mismatched_decisions == 1
    assert report.first_divergence["fields"][0]["field"] == "decision.command[1]"
    res = subprocess.run([*CLI, "replay", str(tmp_path / "run")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 1 and "DIVERGED" in res.stdout and "decision.command" in res.stdout


def test_replay_with_another_policy_shows_what_it_would_have_done(tmp_path, baseline):
    class Brake(torch.nn.Module):
        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            return torch.cat([torch.zeros(obs.shape[0], 1), torch.full((obs.shape[0], 1), -1.0)], dim=1)

    other = save_policy(
        Brake(), tmp_path / "brake", name="always_brake", algorithm="test", alpha=0.3, m=3, scaling=SIM_ACTION_SCALING
    )
    run_case(load_case("straight_1"), baseline, out=tmp_path / "run", figure=False)
    report = replay(tmp_path / "run", other)
    assert not report.match and report.policy == "always_brake" and report.recorded_policy == "tracker_baseline"
    assert report.field_mismatches.get("decision.policy_action", 0) > 0


def test_malformed_recordings_refused(tmp_path):
    with pytest.raises(RecordingError, match="no such recording"):
        replay(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match="expected one recording"):
        replay(tmp_path / "empty")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "events-0000.jsonl").write_text('{"k":"meta","t":0}\n{broken\n{"k":"stop","t":1}\n')
    (bad / "can.log").write_text("")
    with pytest.raises(RecordingError, match=r"events-0000.jsonl:2: not a JSON record"):
        replay(bad)
    res = subprocess.run([*CLI, "replay", str(bad)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "not a JSON record" in res.stderr


def test_demo_runs_the_nine_cases_and_writes_figures(tmp_path):
    res = subprocess.run([*CLI, "demo", "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert [r["case"] for r in rows] == sorted(f"{r}_{i}" for r in ("left", "right", "straight") for i in range(3))
    assert res.returncode == 0 and not [r for r in rows if r["outcome"] == "collision"], res.stdout + res.stderr
    assert "min dist m" in res.stdout and all((tmp_path / r["case"] / "birdseye.png").exists() for r in rows)
    # Without the monitor the rule-based baseline collides, and the demo says so with its exit code.
    off = subprocess.run(
        [*CLI, "demo", "--no-monitor", "--policy", "models/tracker_baseline", "--out", str(tmp_path / "off")],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
    )
    assert off.returncode == 1 and "collision" in off.stdout
