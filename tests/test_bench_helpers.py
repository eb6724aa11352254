"""The HIL harness and the soak's helpers (bench/soak.py): gaps attributed to machine stalls on
constructed stamps; the pinned set-up; the drive timed from the ECU's clock."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from bench import soak
from bench.report import part_ceilings
from vehicle_ctrl.harness.hil import Hil, Transport
from vehicle_ctrl.runtime.config import load_config


def test_gaps_are_attributed_to_the_probe_stalls_they_overlap():
    stamps = np.arange(500) * 0.02
    stamps[300:] += 0.025  # a 45 ms gap from 5.98 s
    stamps = np.delete(stamps, [100, 101])  # a 60 ms gap from 1.98 s
    stamps[400:] += 0.019  # 39 ms from 8.0 s: under two periods, no gap
    probe = [(t, 0.01) for t in np.arange(0.0, 10.0, 0.01)]
    probe[199] = (1.99, 0.05)  # the machine stalled for 40 ms inside the first gap
    probe[700] = (7.00, 0.05)  # and once more where the bus had no gap
    assert soak.gaps_in_stalls(stamps, probe) == (2, 1)
    probe[199] = (1.99, 0.015)  # a 15 ms sleep is no stall: the first gap is then the loop's own
    assert soak.gaps_in_stalls(stamps, probe) == (2, 0)
    probe[190] = (1.90, 0.05)  # a stall that ended at 1.95 s, 30 ms before the first gap began
    assert soak.gaps_in_stalls(stamps, probe) == (2, 0)
    assert soak.gaps_in_stalls(stamps, probe, aftermath_s=soak.AFTERMATH_S) == (2, 1)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to split the loop from the rest")
def test_pinned_hil_gives_the_loop_its_cpu_and_the_other_processes_the_rest(tmp_path):
    # `soak.py --loop-cpu N`: the controller pins itself from its config, every other
    # process starts on the remaining CPUs (a real child process reports its own mask).
    cpus = sorted(os.sched_getaffinity(0))
    loop = cpus[-1]
    hil = Hil(Transport("in-process", "virtual", "soak-test"), tmp_path, 45000, loop_cpus=(loop,))
    hil.write_configs(None, "straight", 1, [(1.0, "mode_on")])
    assert load_config(str(tmp_path / "ctrl.toml")).loop.cpu_affinity == (loop,)
    hil._spawn("twin", [sys.executable, "-c", "import os; print(sorted(os.sched_getaffinity(0)))"])
    out, _ = hil.procs["twin"].communicate(timeout=30)
    assert out.strip() == str([c for c in cpus if c != loop])


def test_hil_times_the_drive_from_the_ecu_clock_the_ecu_process_reports(tmp_path):
    # Driver actions and faults are timed from the ECU's clock; the harness waits for the
    # ECU's own "started" line, so a slow start-up does not cut the end of a drive short.
    hil = Hil(Transport("in-process", "virtual", "ecu-clock-test"), tmp_path, 45100)
    hil.write_configs(None, "straight", 1, [(1.0, "mode_on")])
    spawned = time.monotonic()
    hil._spawn("ecu", [sys.executable, "-m", "vehicle_ctrl.cli", "ecu-sim", "--config", str(tmp_path / "ecu.toml")])
    try:
        hil.ecu_start = hil._wait_for_ecu_clock()
        assert hil.ecu_start > spawned  # the clock starts after the process is up, not at spawn
        hil.sleep_until(0.3)
        assert time.monotonic() >= hil.ecu_start + 0.3
        hil.procs["ecu"].send_signal(signal.SIGTERM)
        out, _ = hil.procs["ecu"].communicate(timeout=30)
    finally:
        hil.kill_all()
    assert json.loads(out.strip().splitlines()[-1])["start_monotonic"] == hil.ecu_start


def test_hil_says_why_when_the_ecu_exits_before_its_clock_starts(tmp_path):
    hil = Hil(Transport("in-process", "virtual", "ecu-clock-test"), tmp_path, 45100)
    (tmp_path / "ecu.toml").write_text("[vehicle]\nroute = 3\n")  # a bad config: the ECU exits with 2
    hil._spawn("ecu", [sys.executable, "-m", "vehicle_ctrl.cli", "ecu-sim", "--config", str(tmp_path / "ecu.toml")])
    with pytest.raises(RuntimeError, match="ecu exited early.*route"):
        hil._wait_for_ecu_clock()


BENCHMARKS = sorted(
    p.stem for p in (Path(__file__).resolve().parents[1] / "bench").glob("*.py") if not p.stem.startswith("_")
)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_every_benchmark_runs_as_a_module_of_the_bench_package(name):
    res = subprocess.run(
        [sys.executable, "-m", f"bench.{name}", "--help"],
        cwd=Path(__file__).resolve().parents[1],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0 and "usage:" in res.stdout, res.stderr[-2000:]


def test_the_empty_road_diagnosis_moves_the_padding_only_while_it_drives():
    from bench.empty_road import drive_empty_road
    from vehicle_ctrl.core import observation

    built = observation._selection("straight").pad_vehicles.copy()
    drives = drive_empty_road(str(Path(__file__).resolve().parents[1] / "models" / "tracker_baseline"), 300.0)
    assert len(drives) == 9 and {d["outcome"] for d in drives} <= {"reached", "time_limit", "left_road"}
    assert observation.PAD_DISTANCE == 80.0
    assert np.array_equal(observation._selection("straight").pad_vehicles, built)


def test_rare_states_reads_a_run_back_and_steps_from_one_learner_twice(tmp_path):
    # A one-update run (SUMO workers, real checkpoint), then one step on its traffic alone and one with a batch of
    # slow leaders on an empty road beside it: both arms start from the same measure, and the config read back from
    # config.json is the one the run was written from.
    from bench import rare_states
    from vehicle_ctrl.learn.env import EnvConfig
    from vehicle_ctrl.learn.train import TrainConfig, train, train_config

    cfg = TrainConfig(steps=200, steps_per_iter=200, env=EnvConfig(kernels="trace"))
    train(cfg, tmp_path, progress=False)
    assert train_config(json.loads((tmp_path / "config.json").read_text())) == cfg
    scenario = EnvConfig(kernels="trace", flow_vph=0.0, slow_leaders=1.0)
    out = rare_states.compare_steps(tmp_path, 1, scenario, steps=200)
    own, beside = out["after_each_step"]["own_batches"], out["after_each_step"]["with_scenario"]
    assert len(own) == len(beside) == 2 and own[0] == beside[0]
    assert all(0.0 <= r["violating_share"] <= 1.0 and r["excess"] >= 0.0 for r in own + beside)
    assert -4.0 <= beside[-1]["accel"] <= 2.0 and out["scenario_episodes"]["episodes"] >= 0


def test_objective_slope_reads_a_run_back_and_sweeps_the_accelerations_at_a_drive_state(tmp_path):
    # A one-update run (SUMO workers, real checkpoint), then one validation episode driven by its learner: every
    # acceleration of the grid gets the update's objective and each group's worst J, from the same state.
    import dataclasses

    from bench import objective_slope
    from vehicle_ctrl.learn.env import EnvConfig
    from vehicle_ctrl.learn.suites import SUITE_ENV
    from vehicle_ctrl.learn.train import TrainConfig, train

    train(TrainConfig(steps=200, steps_per_iter=200, env=EnvConfig(kernels="trace")), tmp_path, progress=False)
    _, learner, _ = objective_slope.load_learner(tmp_path)
    states = objective_slope.drive_states(learner, 90, [0, 3], dataclasses.replace(SUITE_ENV, kernels="trace"))
    assert sorted(states) == [0, 3]
    out = objective_slope.sweep(learner, states[3])
    assert [r["accel"] for r in out["per_accel"]] == pytest.approx(list(objective_slope.ACCELS))
    assert all(set(r["worst_j"]) == set(learner.constraint_groups) for r in out["per_accel"])
    assert all(np.isfinite(r["objective"]) for r in out["per_accel"]) and -4.0 <= out["policy_accel"] <= 2.0
    held = {r["accel"]: r["objective"] for r in out["per_accel"]}
    assert held[-4.0] != held[2.0]  # the held acceleration reaches the objective


def test_the_decision_benchmark_scenes_get_the_verdicts_their_variants_name():
    # bench.decision's replacing variants measure the grid pass only if every decision there is replaced: the tracker
    # behind a car standing 15 m ahead is, and passes on the open scene (the trained policy brakes by itself there).
    from collections import Counter

    from bench import decision
    from vehicle_ctrl.policy.format import load_policy

    tracker = load_policy(decision.REPO / "models" / "tracker_baseline")
    for blocker, expected in ((False, "passed"), (True, "replaced")):
        controller, t = decision.make_controller(tracker, True, "trace", "torchscript", blocker)
        verdicts: Counter = Counter()
        decision.run(controller, t, 3, verdicts)
        assert dict(verdicts) == {expected: 3}


def test_the_gap_response_slope_has_the_sign_of_a_follower_that_brakes_nearer_and_none_without_the_gap():
    import torch

    from bench import gap_response
    from vehicle_ctrl.core.observation import OBS_LAYOUT
    from vehicle_ctrl.safety.monitor import GcbfMonitor

    dy = [f.name for f in OBS_LAYOUT].index("veh0_dy")
    ms = gap_response.scene()
    monitor = GcbfMonitor()

    def follower(obs: torch.Tensor) -> torch.Tensor:  # brakes harder the nearer the leader: 0 at 30 m, -1 at 0 m
        return torch.stack([torch.zeros(len(obs)), obs[:, dy].clamp(0, 1) - 1.0], dim=-1)

    def blind(obs: torch.Tensor) -> torch.Tensor:
        return torch.zeros(len(obs), 2)

    near_brakes = gap_response.response(follower, ms, monitor, speeds=(5.0,))["5"]
    assert near_brakes["slope_per_m"] > 0.05
    accels = [s["policy_accel"] for s in near_brakes["scenes"]]
    assert accels == sorted(accels)  # the gaps rise, so does the acceleration
    assert near_brakes["scenes"][0]["monitor"] != "passed"  # 4 m behind a 2.2 m/s leader at 5 m/s with -1.4 m/s^2
    assert abs(gap_response.response(blind, ms, monitor, speeds=(5.0,))["5"]["slope_per_m"]) < 1e-9


def test_monitor_stops_finds_the_stop_a_start_leaves_no_way_out_of_and_names_each_kind():
    import torch

    from bench import monitor_stops

    def full_throttle(obs: torch.Tensor) -> torch.Tensor:
        return torch.tensor([[0.0, 1.0]]).expand(len(obs), 2)

    # Validation 64 starts 8.8 m behind a leader at 3.5 m/s at 5.6 m/s: no braking candidate stays clear, whatever
    # the policy asks, so the monitor stops at the first decision.
    (stop,) = monitor_stops.stops(full_throttle, [64])
    assert (stop["index"], stop["step"], stop["kind"]) == (64, 1, "start")
    assert stop["best_clearance_m"] > 0.0 and stop["other_ahead_m"] > 0.0 and abs(stop["other_left_m"]) < 0.5

    def kind(**scene) -> str:
        base = {"step": 40, "worst": "veh0/pair2", "other_left_m": -3.3, "other_ahead_m": -2.0, "other_heading_deg": 4}
        return monitor_stops.stop_kind(base | scene)

    assert kind() == "next lane"
    assert kind(other_ahead_m=6.0) == kind(other_left_m=0.5) == kind(other_heading_deg=-150) == "turning or crossing"
    assert kind(worst="road/front") == "road" and kind(step=1) == "start"


def test_turn_entry_reads_the_speed_a_policy_enters_with_and_its_hardest_braking_after():
    import torch

    from bench import turn_entry
    from vehicle_ctrl.core.observation import OBS_LAYOUT
    from vehicle_ctrl.learn.suites import suite_episodes

    y = [f.name for f in OBS_LAYOUT].index("ego_y")
    empty_right = [
        e for e in suite_episodes("validation") if e.route[0] == "right" and e.flow_vph == 0 and e.scenario == "random"
    ][:1]

    def gentle(obs: torch.Tensor) -> torch.Tensor:  # +0.5 m/s^2 all the way (the scaling maps [-1, 1] to [-4, 2])
        return torch.tensor([[0.0, 0.5]]).expand(len(obs), 2)

    def throttle_then_brake_inside(obs: torch.Tensor) -> torch.Tensor:
        inside = obs[:, y] / OBS_LAYOUT[y].scale >= -25.0
        return torch.stack([torch.zeros(len(obs)), 1.0 - 2.0 * inside.float()], dim=-1)

    (steady,) = turn_entry.entries(gentle, empty_right)
    (braking,) = turn_entry.entries(throttle_then_brake_inside, empty_right)
    assert steady["hardest_accel"] == 0.0 and braking["hardest_accel"] < -3.0
    assert braking["entry_v"] > steady["entry_v"] + 1.0
    assert turn_entry.summary([steady, braking])["braked_harder_than_2"] == 1


def test_candidates_pairs_released_monitor_results_with_their_snapshot_and_skips_the_rest(tmp_path):
    from bench import candidates
    from vehicle_ctrl.learn.shipping import judge

    alone, monitor = (json.loads(p.read_text()) for p in candidates.DEFAULT_RESULTS)
    ended = dict(monitor, monitor_release_after=0)  # a stop ended the episode: not today's part 3
    run = tmp_path / "ftX"
    run.mkdir()
    (run / "validation.json").write_text(json.dumps({"snapshots": {"ckpt_50000": alone, "ckpt_25000": alone}}))
    (run / "validation_monitor_50000.json").write_text(json.dumps(monitor))
    (run / "validation_monitor_25000.json").write_text(json.dumps(ended))
    (run / "validation_monitor_75000.json").write_text(json.dumps(monitor))  # no alone result of 75,000
    student = tmp_path / "distill" / "dgX"
    student.mkdir(parents=True)
    (student / "validation.json").write_text(json.dumps(dict(alone, suite_version=3)))  # another suite version
    (student / "validation_monitor_released.json").write_text(json.dumps(monitor))
    pairs = candidates.candidate_pairs(tmp_path)
    assert [name for name, _, _ in pairs] == ["ftX at 50,000"]
    row = candidates.verdict_row("ftX at 50,000", judge(pairs[0][1:], (alone, monitor)))
    # the default against itself: not fewer failures alone, every other part met
    assert row["parts_passed"] == [
        "light_traffic_reached_alone",
        "reached_rate_reachable_behind_monitor",
        "failures_behind_monitor",
    ]
    assert not row["ships_on_validation"]


def test_cruise_speed_finds_where_a_speed_keeper_turns_to_braking_and_none_for_one_that_never_brakes():
    import torch

    from bench import cruise_speed
    from vehicle_ctrl.core.action import SIM_ACTION_SCALING

    scale = cruise_speed.OBS_LAYOUT[cruise_speed.SPEED].scale

    def keeper(obs: torch.Tensor) -> torch.Tensor:  # asks 0.5 m/s^2 per m/s below 5.3 m/s, brakes above it
        accel = 0.5 * (5.3 - obs[:, cruise_speed.SPEED].double() / scale)
        physical = torch.stack([torch.zeros_like(accel), accel.clamp(-4.0, 2.0)], dim=-1)
        return SIM_ACTION_SCALING.to_normalised(physical).float()

    def racer(obs: torch.Tensor) -> torch.Tensor:
        return (
            SIM_ACTION_SCALING.to_normalised(torch.tensor([[0.0, 2.0]], dtype=torch.float64))
            .float()
            .expand(len(obs), 2)
        )

    obs = np.zeros(len(cruise_speed.OBS_LAYOUT), dtype=np.float32)
    speeds = np.arange(2.0, 10.01, 0.5)
    assert cruise_speed.sweep(keeper, obs, 0.0, speeds)["cruise_speed"] == pytest.approx(5.3, abs=1e-3)
    assert cruise_speed.sweep(racer, obs, 0.0, speeds)["cruise_speed"] is None


def test_the_training_report_names_the_part_that_holds_an_algorithm_under_its_target():
    def timed(sample_s: float, update_s: float) -> dict:
        return {"sample_s": {"median": sample_s}, "update_s": {"median": update_s}}

    d = {
        "steps_per_iter": {"gcbf": 1000, "cpo": 4000},
        "algorithms": {"gcbf": {"sequential": timed(0.5, 0.25)}, "cpo": {"sequential": timed(2.0, 5.0)}},
    }
    assert "gcbf 2000 / 4000, cpo 2000 / 800." in part_ceilings(d)


def test_every_run_records_monitor_result_of_todays_suite_has_the_alone_result_it_is_judged_with():
    # A record whose alone results sit where candidate_pairs does not look drops out of the candidates figure
    # silently; alone results of a run's snapshots go in validation.json under "snapshots".
    from bench import candidates

    runs = candidates.REPO / "docs/runs"
    unpaired = []
    for path in sorted(runs.glob("**/validation_monitor*.json")):
        match = candidates.MONITOR_FILE.fullmatch(path.name)
        if match and candidates._checked(json.loads(path.read_text()), True, path):
            if candidates._alone_of(path.parent, match.group(1)) is None:
                unpaired.append(str(path.relative_to(runs)))
    assert unpaired == []


def test_criterion_noise_changes_every_network_weight_by_its_relative_scale_and_nothing_else():
    from bench.criterion_noise import perturbed, policy_weights

    weights = policy_weights("models/gcbf_mbpo")
    assert all(torch.equal(weights[k], v) for k, v in perturbed(weights, 0.0, 100).items())
    copy, again, other = perturbed(weights, 1e-3, 100), perturbed(weights, 1e-3, 100), perturbed(weights, 1e-3, 101)
    assert torch.equal(copy["log_std"], weights["log_std"])
    for name in (k for k in weights if k.startswith("net.")):
        relative = (copy[name] / weights[name] - 1.0)[weights[name] != 0]
        assert 0.0 < relative.abs().max() < 6e-3
        if relative.numel() >= 100:  # the output bias has two
            assert abs(float(relative.std()) - 1e-3) < 2e-4
        assert torch.equal(copy[name], again[name]) and not torch.equal(copy[name], other[name])
