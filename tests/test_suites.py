"""The fixed evaluation suites, the stopped-queue scenario, `evaluate --suite` and snapshot selection on validation."""

import dataclasses
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

from vehicle_ctrl.cli import main
from vehicle_ctrl.learn import evaluate as evaluation
from vehicle_ctrl.learn import reachability, select, suites
from vehicle_ctrl.learn.env import ROUTES, SCENARIOS, EnvConfig, IntersectionEnv
from vehicle_ctrl.learn.export import export, suite_summaries
from vehicle_ctrl.learn.gcbf_mbpo import ModelBasedConfig, ModelBasedLearner
from vehicle_ctrl.learn.train import TrainConfig, save_snapshot
from vehicle_ctrl.learn.update import TrustRegionConfig
from vehicle_ctrl.runtime.config import MonitorSection


def test_the_suites_are_fixed_disjoint_and_hold_every_scenario_on_every_route():
    val, test = suites.suite_episodes("validation"), suites.suite_episodes("test")
    assert val == suites.suite_episodes("validation")  # the same list every time
    assert not {e.seed for e in val} & {e.seed for e in test}
    for episodes in (val, test):
        assert Counter((e.scenario, e.route, e.flow_vph) for e in episodes) == {
            (s, r, f): suites.REPEATS if f == suites.DENSE_FLOW else 1
            for s in SCENARIOS
            for r in ROUTES
            for f in (suites.DENSE_FLOW, *suites.LIGHT_FLOWS)
        }
        dense = len(SCENARIOS) * len(ROUTES) * suites.REPEATS
        assert all(e.flow_vph == suites.DENSE_FLOW for e in episodes[:dense])  # the dense block first, as before
        assert [e.index for e in episodes] == list(range(len(episodes)))
        assert episodes[-1].options == {"route": ROUTES[-1], "scenario": SCENARIOS[-1], "flow_vph": 200.0}
    assert suites.SUITE_ENV.flow_vph == 800.0 and suites.SUITE_ENV.start_v == (0.0, 8.0)
    assert suites.LIGHT_FLOWS == (0.0, 200.0)
    with pytest.raises(ValueError, match="suite must be one of"):
        suites.suite_episodes("train")


@pytest.mark.parametrize(
    "index, followed, blocked",
    [
        (0, "car_ahead", True),
        (55, "slow_leader", True),
        (9, "car_ahead", False),
        (54, "car_ahead", True),
        (108, None, False),
        (144, "slow_leader", True),
    ],
)
def test_the_blocked_episodes_are_those_no_follower_can_finish(index, followed, blocked):
    # A left-turn queue whose head waits for a gap, a slow leader, a straight lane that flows, a slow-leader
    # episode that got no leader (the ego starts too near the junction) but stands behind the left-turn queue;
    # on an empty road a left turn with nobody ahead, and a slow leader.
    ep = suites.suite_episodes("validation")[index]
    env = IntersectionEnv(dataclasses.replace(suites.SUITE_ENV, kernels="trace"))
    try:
        record = reachability.episode_reach(env, ep)
    finally:
        env.close()
    assert (record["followed"], record["blocked"]) == (followed, blocked) and ep.blocked == blocked


def test_a_suite_episode_starts_the_same_every_time_and_gets_its_scenario():
    env = IntersectionEnv(EnvConfig(flow_vph=400.0, warmup_s=20.0, kernels="trace"))
    try:
        first, info = env.reset(seed=7, options={"route": ("left", 1), "scenario": "slow_leader"})
        again, info2 = env.reset(seed=7, options={"route": ("left", 1), "scenario": "slow_leader"})
        assert np.array_equal(first, again) and info["slow_leader"] is not None and info["conflict"] is None
        _, info = env.reset(seed=7, options={"route": ("straight", 0), "scenario": "random"})
        assert info["slow_leader"] is None and info["conflict"] is None and info["queue"] == 0
        with pytest.raises(ValueError, match="scenario must be one of"):
            env.reset(seed=7, options={"scenario": "fog"})
    finally:
        env.close()


def test_a_stopped_queue_stands_ahead_in_the_ego_lane_until_the_ego_comes_near():
    env = IntersectionEnv(
        EnvConfig(flow_vph=100.0, warmup_s=10.0, kernels="trace", start_v=(6.0, 6.0), start_s=(0.0, 0.0))
    )
    try:
        _, info = env.reset(seed=1, options={"route": ("straight", 1), "scenario": "stopped_queue"})
        assert info["queue"] >= 2
        queue = lambda: [v for v in env.world.vehicles() if v.id.startswith("queue.")]
        ego_x, ego_y = float(env.state[3]), float(env.state[4])
        assert all(abs(v.x - ego_x) < 1.0 and v.y > ego_y and v.v < 0.1 for v in queue())
        speeds, gaps = [], []
        for _ in range(80):  # creep towards it at 2 m/s
            a = np.array([0.0, (2.0 - float(env.state[0])) / 3.0 + 1.0 / 3.0], dtype=np.float32)
            _, _, term, _, info = env.step(a)
            assert not term, info["outcome"]
            tail = min(queue(), key=lambda v: v.y)
            gaps.append(tail.y - float(env.state[4]))
            speeds.append(tail.v)
        moving = next(i for i, s in enumerate(speeds) if s > 0.5)
        assert speeds[0] < 0.1 and 5.0 < gaps[moving] < 35.0  # it stood, then moved off as the ego came near
    finally:
        env.close()


MOVES = ("left", "straight")


def _small_suite(monkeypatch, n=2):
    full = suites.suite_episodes

    def picked(name: str) -> tuple:  # per scenario a left turn (blocked) and a straight one
        per = [[x for x in full(name) if x.scenario == s and x.route[0] == m][0] for s in SCENARIOS for m in MOVES]
        return tuple(dataclasses.replace(per[k], flow_vph=400.0) for k in range(len(per)) if k % len(MOVES) < n)

    monkeypatch.setattr(evaluation, "suite_episodes", picked)
    monkeypatch.setattr(evaluation, "SUITE_ENV", EnvConfig(warmup_s=20.0, kernels="trace", start_v=(0.0, 8.0)))


def test_evaluate_suite_prints_the_counts_by_scenario_and_each_failure(monkeypatch, capsys, tmp_path):
    _small_suite(monkeypatch)
    out = tmp_path / "val.json"
    argv = ["evaluate", "models/tracker_baseline", "--suite", "validation", "--monitor", "--release-after", "0"]
    assert main([*argv, "--out", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result == json.loads(out.read_text())
    assert result["suite"] == "validation" and result["suite_version"] == suites.SUITE_VERSION and result["monitor"]
    assert result["monitor_release_after"] == 0  # a stop ends the episode: it counts among the outcomes
    assert result["episodes"] == 8 and set(result["by_scenario"]) == set(SCENARIOS)
    assert list(result["by_traffic"]) == ["400"] and result["by_traffic"]["400"]["episodes"] == 8
    assert {f["flow_vph"] for f in result["failures"]} <= {400.0}
    assert sum(result[k] for k in ("reached", "collided", "off_road", "red_light", "timeouts", "monitor_stops")) == 8
    assert len(result["failures"]) == 8 - result["reached"] and 0.0 <= result["interventions_per_decision"] <= 1.0
    blocked = {e.index for e in evaluation.suite_episodes("validation") if e.blocked}
    assert result["blocked"] == len(blocked) and 0 < len(blocked) < 8
    assert result["waited"] == sum(f["blocked"] and f["outcome"] == "time_limit" for f in result["failures"])
    assert all(f["blocked"] == (f["index"] in blocked) for f in result["failures"])
    free_reached = 8 - len(blocked) - sum(not f["blocked"] for f in result["failures"])
    assert result["reached_rate_reachable"] == free_reached / (8 - len(blocked))
    assert main(["evaluate", "models/tracker_baseline", "--suite", "test", "--shield"]) == 2


def test_behind_the_monitor_a_stop_is_released_as_the_controller_releases_it(monkeypatch, capsys):
    _small_suite(monkeypatch)
    argv = ["evaluate", "models/tracker_baseline", "--suite", "validation", "--monitor"]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["monitor_release_after"] == MonitorSection().release_after > 0 and result["episodes"] == 8
    assert sum(result[k] for k in ("reached", "collided", "off_road", "red_light", "timeouts")) == 8
    assert all(f["outcome"] != "monitor_fallback" for f in result["failures"])
    assert main(["evaluate", "models/tracker_baseline", "--suite", "validation", "--release-after", "5"]) == 2
    assert main([*argv, "--release-after", "-1"]) == 2


def test_select_ranks_snapshots_on_validation_only_and_reuses_their_results(monkeypatch, tmp_path):
    _small_suite(monkeypatch, n=1)
    run = tmp_path / "run"
    for steps, accel in ((1000, -1.0), (2000, 1.0)):  # a car that stands still, one that drives on at full throttle
        learner = ModelBasedLearner(ModelBasedConfig(), TrustRegionConfig(), seed=0)
        with torch.no_grad():
            learner.policy.net[-1].weight.zero_()
            learner.policy.net[-1].bias.copy_(torch.tensor([0.0, 3.0 * accel]))
        save_snapshot(run / "snapshots" / f"ckpt_{steps}.pt", learner, TrainConfig(), steps // 1000, steps, {})
    calls = []
    real = evaluation.evaluate_suite
    monkeypatch.setattr(select, "evaluate_suite", lambda *a, **k: calls.append(a) or real(*a, **k))
    chosen = select.select_snapshot(run, jobs=1)
    assert {a[1] for a in calls} == {"validation"} and len(calls) == 2
    assert json.loads((run / "selection.json").read_text()) == chosen
    ranked = [select.rank_key(row) for row in chosen["table"]]
    assert ranked == sorted(ranked) and chosen["chosen"].endswith(chosen["table"][0]["snapshot"])
    select.select_snapshot(run, jobs=1)
    assert len(calls) == 2  # the cached results are used
    chosen_suites = suite_summaries(
        [json.loads((run / "validation" / f"{Path(chosen['chosen']).stem}.json").read_text())]
    )
    assert set(chosen_suites) == {"validation"} and "failures" not in chosen_suites["validation"]
    pt = export(chosen["chosen"], tmp_path / "models" / "chosen", suites=chosen_suites, made_from="run r1 to 1,000")
    meta = json.loads(pt.with_suffix(".json").read_text())
    assert meta["config"]["made_from"] == "run r1 to 1,000"
    assert meta["metrics"]["suites"] == chosen_suites and meta["metrics"]["env_steps"] == chosen["table"][0]["steps"]
    deviations = meta["config"]["deviations_from_paper"]
    assert any(d.startswith("alpha 0.1") for d in deviations) and any("0.5 of a recovery step" in d for d in deviations)
    assert not any("veh/h" in d for d in deviations)  # the paper's traffic


def test_ship_check_evaluates_the_candidate_alone_and_behind_the_car_monitor(monkeypatch, capsys, tmp_path):
    _small_suite(monkeypatch)
    given = []
    for monitor in (False, True):  # a default that any policy beats on every part
        result = {"policy": "worst", "suite": "validation", "suite_version": suites.SUITE_VERSION, "monitor": monitor}
        result |= {"collided": 100, "off_road": 0, "red_light": 0, "reached_rate_reachable": 0.0, "by_traffic": {}}
        given.append(tmp_path / f"{monitor}.json")
        given[-1].write_text(
            json.dumps(result | ({"monitor_release_after": MonitorSection().release_after} if monitor else {}))
        )
    argv = ["ship-check", "models/tracker_baseline", "--default-results", *map(str, given)]
    assert main(argv) == 0
    parts = json.loads(capsys.readouterr().out)["parts"]
    assert 0 <= parts["fewer_failures_alone"]["candidate"] <= 8 and 0 <= parts["failures_behind_monitor"]["candidate"]
    assert parts["light_traffic_reached_alone"]["candidate"] == [0, 0]  # the cut-down suite has no light traffic
    assert 0.0 <= parts["reached_rate_reachable_behind_monitor"]["candidate"] <= 1.0
