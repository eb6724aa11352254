"""Distillation behind the monitor (learn/distill.py): labels, the weighted fit, and a run on real SUMO."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil

import numpy as np
import pytest
import torch

from vehicle_ctrl.cli import main
from vehicle_ctrl.core import predictor
from vehicle_ctrl.core.action import SIM_ACTION_SCALING
from vehicle_ctrl.learn.distill import (
    DistillConfig,
    Labelled,
    collect,
    env_config_of,
    fit,
    monitor_label,
    state_label,
    teacher_training_config,
)
from vehicle_ctrl.learn.env import IntersectionEnv
from vehicle_ctrl.learn.networks import GaussianPolicy
from vehicle_ctrl.learn.shield import TrainingShield
from vehicle_ctrl.policy.format import load_policy
from vehicle_ctrl.safety.monitor import PASSED, GcbfMonitor, MonitorConfig

NORTH = math.pi / 2
STRAIGHT_N = np.array([predictor.route_descriptor("south", "straight")])
EGO_AT_8 = torch.tensor([8.0, 0.0, 0.0, 5.625, -40.0, NORTH], dtype=torch.float64)
FULL_THROTTLE = SIM_ACTION_SCALING.to_normalised(torch.tensor([0.0, 2.0], dtype=torch.float64))


@pytest.fixture(scope="module")
def monitor() -> GcbfMonitor:
    return GcbfMonitor(MonitorConfig(backend="trace"), scaling=SIM_ACTION_SCALING)


def test_the_label_is_the_monitors_brake_before_a_standing_car_and_the_teachers_action_on_an_open_road(monitor):
    standing = np.array([[5.625, -28.0, 0.0, NORTH]])  # 12 m ahead in the ego's lane
    label, verdict = monitor_label(monitor, EGO_AT_8, FULL_THROTTLE, standing, STRAIGHT_N)
    assert verdict != PASSED and SIM_ACTION_SCALING.to_physical(label)[1] < 0.0
    far_ahead = np.array([[5.625, 30.0, 8.0, NORTH]])
    label, verdict = monitor_label(monitor, EGO_AT_8, FULL_THROTTLE, far_ahead, STRAIGHT_N)
    assert verdict == PASSED and torch.allclose(label, FULL_THROTTLE.clamp(-1, 1), atol=1e-6)


def test_junction_labels_teacher_keeps_the_teachers_action_in_the_junction_and_the_monitors_on_the_approach(monitor):
    # The same standing car 12 m ahead, once on the approach and once inside the junction square.
    for ego_y, junction in ((-40.0, False), (-10.0, True)):
        ego = EGO_AT_8.clone()
        ego[4] = ego_y
        standing = np.array([[5.625, ego_y + 12.0, 0.0, NORTH]])
        braked, verdict = state_label(monitor, ego, FULL_THROTTLE, standing, STRAIGHT_N, "monitor")
        assert verdict != PASSED and SIM_ACTION_SCALING.to_physical(braked)[1] < 0.0
        label, verdict = state_label(monitor, ego, FULL_THROTTLE, standing, STRAIGHT_N, "teacher")
        if junction:
            assert verdict == PASSED and torch.allclose(label, FULL_THROTTLE.clamp(-1, 1))
        else:
            assert verdict != PASSED and torch.equal(label, braked)


def test_junction_labels_teacher_but_leaders_keep_the_monitors_braking_for_a_car_ahead_only(monitor):
    # In the junction, 3.6 m/s behind a car at 2.2 m/s 5 m ahead on the ego's movement (how the students rear-end
    # slow leaders on validation), and the same ego with a car crossing from the west instead.
    monitor.drive_route("straight")
    ego = torch.tensor([3.6, 0.0, 0.0, 5.625, -15.0, NORTH], dtype=torch.float64)
    leader = np.array([[5.625, -10.0, 2.2, NORTH]])
    label, verdict = state_label(monitor, ego, FULL_THROTTLE, leader, STRAIGHT_N, "teacher-but-leaders")
    assert verdict != PASSED and SIM_ACTION_SCALING.to_physical(label)[1] < 0.0
    crossing, west = np.array([[-8.0, -9.0, 8.0, 0.0]]), np.array([predictor.route_descriptor("west", "straight")])
    assert state_label(monitor, ego, FULL_THROTTLE, crossing, west, "monitor")[1] != PASSED
    label, verdict = state_label(monitor, ego, FULL_THROTTLE, crossing, west, "teacher-but-leaders")
    assert verdict == PASSED and torch.allclose(label, FULL_THROTTLE.clamp(-1, 1))


def test_the_fit_weighs_a_changed_label_by_the_intervention_weight():
    # One observation, labelled 0.5 where the monitor changed it and -0.5 where it passed: the weighted mean of the
    # squared error is least at (w * 0.5 - 0.5) / (w + 1).
    torch.manual_seed(0)
    obs = np.zeros((64, 41), dtype=np.float32)
    labels = np.where(np.arange(64)[:, None] % 2 == 0, 0.5, -0.5).astype(np.float32).repeat(2, axis=1)
    data = Labelled(obs, labels, np.arange(64) % 2 == 0)
    for weight in (1.0, 3.0):
        student = GaussianPolicy()
        fit(student, data, epochs=300, weight=weight, lr=1e-3, batch=64, gen=torch.Generator().manual_seed(0))
        with torch.no_grad():
            mean = student.mean(torch.zeros(1, 41))[0]
        assert torch.allclose(mean, torch.full((2,), (weight * 0.5 - 0.5) / (weight + 1)), atol=0.02)


def test_the_decayed_fit_settles_on_the_label_means_where_a_constant_lr_keeps_jittering():
    # Two observations with noisy labels, a large lr and small batches: the best fit is each one's label mean.
    rng = np.random.default_rng(0)
    obs = np.zeros((512, 41), dtype=np.float32)
    obs[:, 0] = rng.choice([-1.0, 1.0], 512)
    labels = (np.where(obs[:, :1] > 0, 0.5, -0.5).repeat(2, 1) + rng.normal(0, 0.3, (512, 2))).astype(np.float32)
    data = Labelled(obs, labels, np.zeros(512, dtype=bool))
    probe = torch.zeros(2, 41)
    probe[:, 0] = torch.tensor([1.0, -1.0])
    best = torch.from_numpy(np.stack([labels[obs[:, 0] > 0].mean(0), labels[obs[:, 0] < 0].mean(0)]))
    errors = {}
    for decay in (False, True):
        torch.manual_seed(0)
        student = GaussianPolicy()
        fit(student, data, 40, 1.0, 1e-2, 16, torch.Generator().manual_seed(0), lr_decay=decay)
        with torch.no_grad():
            errors[decay] = float((student.mean(probe) - best).abs().max())
    assert errors[True] < 0.01 < 0.02 < errors[False]


def test_a_distillation_run_writes_snapshots_that_export_names_as_distilled(tmp_path):
    out = tmp_path / "run"
    code = main(
        ["distill", "models/gcbf_mbpo", "--out", str(out), "--rounds", "2", "--steps-per-round", "60", "--epochs", "1"]
        + ["--empty-share", "0.5"]
    )
    assert code == 0
    rounds = [json.loads(line) for line in (out / "rounds.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in rounds] == [60, 120]
    assert all(0.0 <= r["changed_share"] <= 1.0 and math.isfinite(r["loss"]) for r in rounds)
    assert sorted(p.name for p in (out / "snapshots").iterdir()) == ["ckpt_120.pt", "ckpt_60.pt"]
    saved = json.loads((out / "config.json").read_text())["distill"]
    assert saved["teacher"] == "models/gcbf_mbpo" and saved["env"]["empty_share"] == 0.5
    assert main(["export", str(out / "snapshots" / "ckpt_120.pt"), "--out", str(tmp_path / "student")]) == 0
    meta = load_policy(tmp_path / "student").metadata
    assert meta.algorithm == "GCBF-MBPO, distilled behind the monitor"
    assert any("distilled from models/gcbf_mbpo" in line for line in meta.raw["config"]["deviations_from_paper"])


def test_a_teacher_without_a_training_configuration_stops_with_a_message(tmp_path, capsys):
    shutil.copy("models/gcbf_mbpo.pt", tmp_path / "bare.pt")
    meta = json.loads(open("models/gcbf_mbpo.json").read())
    del meta["config"]
    (tmp_path / "bare.json").write_text(json.dumps(meta))
    assert main(["distill", str(tmp_path / "bare"), "--out", str(tmp_path / "run")]) == 2
    assert "no training configuration" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_bad_setting_stops_with_a_message_naming_it(tmp_path, capsys):
    assert main(["distill", "models/gcbf_mbpo", "--out", str(tmp_path / "run"), "--rounds", "0"]) == 2
    assert "rounds" in capsys.readouterr().err
    assert main(["distill", "models/gcbf_mbpo", "--out", str(tmp_path / "run"), "--empty-share", "2"]) == 2
    assert "empty_share" in capsys.readouterr().err
    assert main(["distill", "models/gcbf_mbpo", "--out", str(tmp_path / "run"), "--guarded-release-after", "-1"]) == 2
    assert "guarded_release_after" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


class _FullThrottle:
    """A student that asks full throttle straight ahead everywhere (collect calls `mean` alone)."""

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        return FULL_THROTTLE.float().expand(len(obs), 2)


def test_guarded_episodes_drive_behind_the_monitor_and_keep_the_teachers_labels(monitor):
    # The same seeded episodes, a full-throttle student alone and behind the monitor: the labels (the teacher's
    # action through the monitor) are the same at the shared first state; behind the monitor no episode collides.
    env = IntersectionEnv(env_config_of(teacher_training_config("models/gcbf_mbpo")))
    teacher = GaussianPolicy()
    try:
        runs = {
            share: collect(_FullThrottle(), teacher, env, monitor, 400, np.random.default_rng(3), share)
            for share in (0.0, 1.0)
        }
    finally:
        env.close()
    (alone, alone_outcomes), (guarded, guarded_outcomes) = runs[0.0], runs[1.0]
    assert "collision" in alone_outcomes and not any(k.startswith("guarded") for k in alone_outcomes)
    assert guarded_outcomes and all(k.startswith("guarded ") for k in guarded_outcomes)
    assert "guarded collision" not in guarded_outcomes and "guarded left_road" not in guarded_outcomes
    assert np.array_equal(alone.obs[0], guarded.obs[0]) and np.array_equal(alone.labels[0], guarded.labels[0])


def test_guarded_episodes_behind_the_shield_drive_a_monitor_stop_on_instead_of_ending_there(monitor):
    # A full-throttle student behind the monitor in conflict episodes: with the stop ending the episode it ends at
    # the monitor's fallback; behind the training shield (stops released after 5 passing decisions, as evaluate
    # --monitor drives them) the same episodes go on past the stop, so the student meets the states after it.
    config = env_config_of(teacher_training_config("models/gcbf_mbpo"))
    env = IntersectionEnv(dataclasses.replace(config, conflicts=1.0, empty_share=0.0))
    try:
        ends, released = (
            collect(_FullThrottle(), GaussianPolicy(), env, monitor, 300, np.random.default_rng(2), 1.0, shield=shield)[
                1
            ]
            for shield in (None, TrainingShield("trace", 5))
        )
    finally:
        env.close()
    assert "guarded monitor_fallback" in ends
    assert "guarded monitor_fallback" not in released and "guarded collision" not in released
    assert released.get("guarded reached", 0) >= 1


def test_a_teacher_trained_behind_the_shield_is_distilled_in_its_traffic_without_the_shield():
    config = teacher_training_config("models/gcbf_mbpo")
    shielded = {**config, "env": {**config["env"], "shield": True, "intervention_penalty": 0.02}}
    shielded["env"]["shield_release_after"] = 5
    env = env_config_of(shielded)
    assert (env.shield, env.intervention_penalty, env.shield_release_after) == (False, 0.0, 0)
    assert dataclasses.replace(env, kernels="compile") == dataclasses.replace(
        env_config_of(config), kernels="compile"
    )  # the same traffic and scenarios as the teacher's
    DistillConfig(teacher="models/gcbf_mbpo", env=env)  # accepted: guarded_share puts the student behind the monitor


def test_a_teacher_trained_half_behind_the_shield_is_distilled_without_it():
    # ft29's recipe: half the episodes behind the shield (shield_share 0.5); the student's env has no shield at all.
    config = teacher_training_config("models/gcbf_mbpo")
    env = {**config["env"], "shield": True, "shield_share": 0.5, "shield_release_after": 5}
    student_env = env_config_of({**config, "env": env})
    assert (student_env.shield, student_env.shield_share) == (False, 1.0)
