"""Training: environment conformance and safety signals, model rollouts, algorithms end to end, export."""

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import vehicle_ctrl.learn  # noqa: F401  (registers the environment)
from vehicle_ctrl.cli import main
from vehicle_ctrl.core import dynamics
from vehicle_ctrl.core.action import SIM_ACTION_SCALING, STEER_ENVELOPE
from vehicle_ctrl.core.predictor import predict_step as predictor_step
from vehicle_ctrl.core.predictor import route_descriptor
from vehicle_ctrl.learn import model
from vehicle_ctrl.learn.cpo import CpoConfig, CpoLearner
from vehicle_ctrl.learn.env import ROUTES, EnvConfig, IntersectionEnv, make_vector_env
from vehicle_ctrl.learn.export import export
from vehicle_ctrl.learn.gcbf_mbpo import ModelBasedConfig, ModelBasedLearner, adapt_alpha
from vehicle_ctrl.learn.networks import GaussianPolicy
from vehicle_ctrl.learn.rollout import RolloutWorkers
from vehicle_ctrl.learn.sampler import Batch
from vehicle_ctrl.learn.shield import STOPPING, TrainingShield
from vehicle_ctrl.learn.train import DEFAULT_THREADS, TrainConfig, open_metrics, train
from vehicle_ctrl.learn.update import TrustRegionConfig
from vehicle_ctrl.policy.format import load_policy, weights_digest
from vehicle_ctrl.safety.monitor import FALLBACK, GcbfMonitor, MonitorConfig
from vehicle_ctrl.world.cases import CaseVehicle
from vehicle_ctrl.world.sumo_world import Vehicle, traffic_arrays

# Traced per-step graphs: no 4-s package load in each worker process of the many short runs here. The compiled
# ones (the default) are checked against eager mode and, in rollout workers, against the traced ones below.
REPO = Path(__file__).resolve().parents[1]
FAST = EnvConfig(flow_vph=200.0, warmup_s=20.0, kernels="trace")


@pytest.fixture(scope="module")
def env():
    e = IntersectionEnv(FAST)
    yield e
    e.close()


def test_registered_and_passes_gymnasium_checker():
    e = gym.make("vehicle_ctrl/Intersection-v0", config=FAST)
    try:
        check_env(e.unwrapped, skip_render_check=True)
        obs, info = e.reset(seed=3)
        assert obs.shape == (41,) and info["model_state"].shape == (55,)
    finally:
        e.close()


def _trajectory(env, seed, route=None, n=30):
    obs, _ = env.reset(seed=seed, options={"route": route} if route else None)
    out = [obs]
    for k in range(n):
        obs, r, term, trunc, info = env.step(np.array([0.05 * math.sin(k), 0.5], dtype=np.float32))
        out.append(obs)
        if term or trunc:
            break
    return np.stack(out), env.route


def test_same_seed_same_episode(env):
    a, ra = _trajectory(env, 7)
    b, rb = _trajectory(env, 7)
    assert ra == rb and np.array_equal(a, b)
    c, _ = _trajectory(env, 8)
    assert not np.array_equal(a[: len(c)], c[: len(a)])


def test_route_fixed_by_option(env):
    _, route = _trajectory(env, 1, ("right", 2), n=1)
    assert route == ("right", 2)


def test_start_speed_range_configurable_and_checked(env):
    original = env.config
    try:
        env.config = dataclasses.replace(FAST, start_v=(0.0, 0.0))  # standstill starts
        for seed in (1, 2):
            _, info = env.reset(seed=seed)
            assert info["model_state"][0] == 0.0
    finally:
        env.config = original
    _, info = env.reset(seed=1)
    assert 2.0 <= info["model_state"][0] <= 8.0
    with pytest.raises(ValueError, match="start_v"):
        EnvConfig(start_v=(5.0, 1.0))
    with pytest.raises(ValueError, match="non_yielding"):
        EnvConfig(non_yielding=-0.1)


def test_a_flow_range_loads_new_traffic_every_few_episodes_and_an_option_sets_it(env):
    e = IntersectionEnv(dataclasses.replace(FAST, flow_range=(0.0, 600.0), flow_redraw_every=2, warmup_s=10.0))
    try:
        flows, times = [], []
        for k in range(6):
            _, info = e.reset(seed=4 if k == 0 else None)
            flows.append(info["flow_vph"])
            times.append(e.world.time)
        assert flows[0] == flows[1] and flows[2] == flows[3] and flows[4] == flows[5]
        assert len(set(flows)) == 3 and all(0.0 <= f <= 600.0 for f in flows)
        assert times[1] > times[0] and times[2] < times[1]  # the third episode starts in freshly loaded traffic
        _, info = e.reset(seed=4, options={"flow_vph": 0.0})
        assert info["flow_vph"] == 0.0 and len(e.world.traffic_arrays()) == 0
        _, info = e.reset(seed=4, options={"flow_vph": 600.0})
        assert len(e.world.traffic_arrays()) > 0
    finally:
        e.close()
    _, info = env.reset(seed=4)  # without a range: the config's flow, in continued traffic
    assert info["flow_vph"] == FAST.flow_vph
    for bad in ((400.0, 100.0), (-1.0, 100.0), (0.0, 5000.0)):
        with pytest.raises(ValueError, match="flow"):
            EnvConfig(flow_range=bad)


def test_an_empty_share_of_the_traffic_loads_has_no_random_traffic():
    config = dataclasses.replace(FAST, flow_range=(300.0, 600.0), flow_redraw_every=1, empty_share=0.5, warmup_s=10.0)
    e = IntersectionEnv(config)
    try:
        loads = []
        for k in range(8):
            _, info = e.reset(seed=3 if k == 0 else None)
            loads.append((info["flow_vph"], len(e.world.traffic_arrays())))
    finally:
        e.close()
    empty = [n for flow, n in loads if flow == 0.0]
    assert 0 < len(empty) < len(loads) and set(empty) == {0}
    assert all(300.0 <= flow <= 600.0 and n > 0 for flow, n in loads if flow != 0.0)
    with pytest.raises(ValueError, match="empty_share"):
        EnvConfig(empty_share=1.5)


def test_constructed_collision_costs_and_ends_the_episode(env):
    env.reset(seed=2, options={"route": ("straight", 1)})
    y = float(env.state[4])
    # A stopped vehicle 25 m ahead in the ego's lane (s metres before the stop line; SUMO refuses it closer).
    env.world.add_scripted(CaseVehicle("blocker", "south", "straight", s=abs(y + 25.0) - 25.0, v=0.0))
    seen, blocker_y = [], []
    for _ in range(80):
        _, _, term, trunc, info = env.step(np.array([0.0, 1.0], dtype=np.float32))
        seen.append((info["min_distance"], info["cost"], info["violation"], info["outcome"]))
        blocker_y += [v.y for v in env.world.vehicles() if v.id == "blocker"]
        if term or trunc:
            break
    assert seen[-1][3] == "collision" and float(env.state[4]) == pytest.approx(
        blocker_y[-1] - 4.8, abs=2.5
    )  # into the blocker
    close = [s for s in seen if s[0] < 2.5]
    assert close and all(s[1] == 1.0 and s[2] > 0.0 for s in close)
    assert all(s[1] == 0.0 for s in seen if s[0] > 3.0 and max(info["h"][-2:]) <= 0)


def _blocker_scene(
    gap_m: float, intervention_penalty: float = 0.0, release_after: int = 0
) -> tuple[list[tuple[str, float, float]], dict, float, bool, float]:
    """Full throttle at a stopped car `gap_m` ahead (the scene above), behind the shield:
    (verdict, distance, reward) per step, the last info, reward and `terminated`, the final speed."""
    env = IntersectionEnv(
        dataclasses.replace(
            FAST,
            shield=True,
            start_v=(6.0, 6.0),
            failure_penalty=2.0,
            intervention_penalty=intervention_penalty,
            shield_release_after=release_after,
        )
    )
    try:
        env.reset(seed=2, options={"route": ("straight", 1)})
        y = float(env.state[4])
        env.world.add_scripted(CaseVehicle("blocker", "south", "straight", s=abs(y + gap_m) - 25.0, v=0.0))
        seen = []
        for _ in range(80):
            _, r, term, trunc, info = env.step(np.array([0.0, 1.0], dtype=np.float32))
            seen.append((info["monitor"], info["min_distance"], r))
            if term or trunc:
                break
        return seen, info, r, term, float(env.state[0])
    finally:
        env.close()


def test_shield_stops_a_full_throttle_car_behind_a_stopped_one_and_its_fallback_ends_the_episode():
    # The car that drove into the blocker above, behind the training shield (the runtime monitor and
    # limiter chain): 25 m ahead, it is braked to a stop behind it; 20 m ahead it is steered round it
    # until no braking candidate stays clear, and the monitor's fallback ends the episode as a failure,
    # as the controller's latched stop ends a drive.
    seen, info, _, term, speed = _blocker_scene(25.0)
    verdicts = [v for v, _, _ in seen]
    assert all(d > 2.5 for _, d, _ in seen), seen  # not even a violation, let alone the collision
    assert verdicts[0] == "passed" and verdicts.count("replaced") >= 20 and FALLBACK not in verdicts
    assert not term and speed < 0.5  # standing behind it when the 80 steps are up
    seen, info, r, term, _ = _blocker_scene(20.0)
    assert all(d > 2.5 for _, d, _ in seen), seen
    assert info["outcome"] == "monitor_fallback" and term and r == -2.0 and [v for v, _, _ in seen].count(FALLBACK) == 1


def test_intervention_penalty_costs_exactly_the_steps_the_monitor_changed():
    plain, _, _, _, _ = _blocker_scene(25.0)
    punished, _, _, _, _ = _blocker_scene(25.0, intervention_penalty=0.5)
    assert [(v, d) for v, d, _ in punished] == [(v, d) for v, d, _ in plain]  # the same drive
    changed = [v in ("replaced", "yielded") for v, _, _ in plain]
    assert sum(changed) >= 20
    assert [r0 - r1 for (_, _, r0), (_, _, r1) in zip(plain, punished)] == pytest.approx([0.5 * c for c in changed])
    with pytest.raises(ValueError, match="need shield"):
        EnvConfig(intervention_penalty=0.1)


def test_intervention_penalty_costs_each_step_of_a_released_stop_too():
    # The 20 m scene, its stop driven as the controller's: every step the stop drives the car is a changed action.
    plain, _, _, _, _ = _blocker_scene(20.0, release_after=5)
    punished, _, _, _, _ = _blocker_scene(20.0, intervention_penalty=0.5, release_after=5)
    assert [(v, d) for v, d, _ in punished] == [(v, d) for v, d, _ in plain]
    changed = [v in ("replaced", "yielded", FALLBACK, STOPPING) for v, _, _ in plain]
    assert [v for v, _, _ in plain].count(STOPPING) >= 20
    assert [r0 - r1 for (_, _, r0), (_, _, r1) in zip(plain, punished)] == pytest.approx([0.5 * c for c in changed])


def test_a_released_stop_brakes_to_standstill_and_hands_back_after_the_policy_passes_five_times():
    # As the controller: the fallback latches a stop instead of ending the drive; the stop brakes while the car
    # moves, holds at standstill, and hands back once the policy's own action has passed at 5 decisions in a row.
    shield = TrainingShield(release_after=5)
    blocker = Vehicle("b", 1.875, -34.0, 0.0, math.pi / 2, 4.8, 1.8, "south", "straight")
    moving = torch.tensor([8.0, 0.0, 0.0, 1.875, -40.0, math.pi / 2], dtype=torch.float64)
    throttle = torch.tensor([0.0, 1.0], dtype=torch.float64)
    a, verdict = shield.guard(moving, throttle, traffic_arrays([blocker]))
    assert verdict == FALLBACK and float(SIM_ACTION_SCALING.to_physical(a)[1]) < 0.0
    a, verdict = shield.guard(moving, throttle, traffic_arrays([blocker]))
    assert verdict == STOPPING and float(SIM_ACTION_SCALING.to_physical(a)[1]) < 0.0
    standing = moving.clone()
    standing[0] = 0.0
    verdicts = [shield.guard(standing, throttle, traffic_arrays([blocker]))[1] for _ in range(8)]
    assert verdicts == [STOPPING] * 8  # full throttle at the blocker never passes
    verdicts = [shield.guard(standing, throttle, traffic_arrays([]))[1] for _ in range(6)]
    assert verdicts == [STOPPING] * 4 + ["passed"] * 2  # the road clear: the fifth pass releases
    with pytest.raises(ValueError, match="need shield"):
        EnvConfig(shield_release_after=5)


def test_behind_a_releasing_shield_the_fallback_no_longer_ends_the_episode():
    # The 20 m scene of the test above: from the fallback on the stop brakes the car (16 m/s then) at -4 m/s^2
    # through the 80 steps, and the episode goes on.
    seen, info, _, term, speed = _blocker_scene(20.0, release_after=5)
    verdicts = [v for v, _, _ in seen]
    latched = verdicts.index(FALLBACK)
    assert 20 <= latched < 70 and set(verdicts[latched + 1 :]) == {STOPPING}
    assert all(d > 2.5 for _, d, _ in seen) and not term and info["outcome"] == "running"
    assert speed < 16.0 - 0.35 * (len(verdicts) - latched - 10)  # braking at ~4 m/s^2 after the jerk-limited onset


def test_shield_applies_the_limiter_chain_after_the_monitor():
    # Nothing near: the monitor passes full left lock, the limiter chain lets one decision period of
    # steering rate through (as the controller would), and the next step builds on it.
    shield = TrainingShield()
    traffic = traffic_arrays([])
    state = torch.tensor([6.0, 0.0, 0.0, 1.875, -40.0, math.pi / 2], dtype=torch.float64)
    rate = float(np.interp(6.0, shield.limiter.config.speed_points, shield.limiter.config.max_steer_rate))
    applied = []
    for _ in range(2):
        a, verdict = shield.guard(state, torch.tensor([1.0, 0.0], dtype=torch.float64), traffic)
        assert verdict == "passed"
        applied.append(float(SIM_ACTION_SCALING.to_physical(a)[0]))
    assert applied == pytest.approx([rate * 0.1, 2 * rate * 0.1])
    shield.reset()
    a, _ = shield.guard(state, torch.tensor([0.0, 1.0], dtype=torch.float64), traffic)
    assert float(SIM_ACTION_SCALING.to_physical(a)[1]) == pytest.approx(
        shield.limiter.config.max_jerk_up * 0.1
    )  # jerk-limited


def test_no_episode_starts_on_top_of_a_vehicle():
    """The ego is dropped into queues and passing traffic; braking from the first step must always be enough.

    Without clearing the start (`SumoWorld.clear_start`) 14 of 36 braking
    episodes collided at their first step, whatever the action (default flows;
    a braking ego leaves a queue behind it for the next episode to start in).
    """
    e = IntersectionEnv(dataclasses.replace(EnvConfig(), kernels="trace"))
    try:
        outcomes = []
        for ep in range(18):
            e.reset(seed=1000 if ep == 0 else None, options={"route": ROUTES[ep % len(ROUTES)]})
            for _ in range(60):
                _, _, term, _, info = e.step(np.array([0.0, -1.0], dtype=np.float32))
                if term:
                    break
            outcomes.append(info["outcome"])
        assert "collision" not in outcomes, outcomes
    finally:
        e.close()


def test_leaving_the_road_ends_the_episode(env):
    env.reset(seed=4, options={"route": ("straight", 1)})
    for _ in range(100):
        _, _, term, trunc, info = env.step(np.array([-1.0, 0.7], dtype=np.float32))
        if term or trunc:
            break
    assert info["outcome"] == "left_road" and info["cost"] == 1.0


@pytest.mark.parametrize("backend", ["trace", "compile"])
def test_step_kernels_agree_with_the_eager_core_functions(backend):
    """The env's graphs must compute what the core functions compute, for any route and vehicle count
    (compiled: up to VEHICLES_COMPILED padded, more through the traced graph)."""
    from vehicle_ctrl.learn.env import VEHICLES_COMPILED, _advance, _Assess, step_kernels

    kernels = step_kernels(backend)
    assert kernels.backend == backend  # this machine has a compiler: no silent fallback
    eager = _Assess()
    rng = np.random.default_rng(3)
    with torch.inference_mode():
        for path in (0, 4, 8):
            for n in (1, 7, 60, VEHICLES_COMPILED, VEHICLES_COMPILED + 5):
                state = torch.tensor(
                    [rng.uniform(0, 10), 0.3, 0.1, rng.uniform(-5, 5), rng.uniform(-45, 10), 1.4], dtype=torch.float64
                )
                action = torch.from_numpy(rng.uniform(-1, 1, 2))
                assert torch.allclose(kernels.advance(state, action), _advance(state, action), rtol=1e-9, atol=1e-9)
                veh8 = torch.from_numpy(rng.uniform(-40, 40, (8, 4)))
                veh_all = torch.from_numpy(rng.uniform(-40, 40, (n, 4)))
                u = action * 0.5
                for got, reference in zip(
                    kernels.assess(state, u, torch.tensor(path), veh8, veh_all),
                    eager(state, u, torch.tensor(path), veh8, veh_all),
                ):
                    assert got.shape == reference.shape and torch.allclose(got, reference, rtol=1e-9, atol=1e-9)


def test_vector_env_in_processes():
    envs = make_vector_env(2, FAST)
    try:
        obs, info = envs.reset(seed=0)
        assert obs.shape == (2, 41)
        obs, r, term, trunc, info = envs.step(np.zeros((2, 2), dtype=np.float32))
        assert r.shape == (2,) and "cost" in info
    finally:
        envs.close()


def test_rollout_workers_return_consistent_reproducible_segments():
    from vehicle_ctrl.learn.rollout import RolloutWorkers

    policy = GaussianPolicy()
    torch.manual_seed(0)
    batches = []
    for kernels in ("compile", "compile", "trace"):  # the same seed twice: the same segments; then traced
        workers = RolloutWorkers(2, dataclasses.replace(FAST, max_steps=40, kernels=kernels), seed=11)
        try:
            batches.append(workers.collect(policy, 90))
        finally:
            workers.close()
    (buf, episodes), (again, _), (traced, traced_episodes) = batches
    assert buf["obs"].shape == (90, 2, 41) and buf["model_states"].shape == (90, 2, 55)
    for k in buf:
        np.testing.assert_array_equal(buf[k], again[k])
        np.testing.assert_allclose(buf[k], traced[k], rtol=1e-5, atol=1e-5)  # compiled or traced: the same episodes
    assert [e.outcome for e in episodes] == [e.outcome for e in traced_episodes]
    done = buf["dones"].astype(bool)
    assert len(episodes) == int(done.sum()) >= 2  # episodes of at most 40 steps in 90
    # Within an episode, the next observation is the following step's observation.
    same = ~done[:-1]
    np.testing.assert_array_equal(buf["next_obs"][:-1][same], buf["obs"][1:][same])
    assert np.all(np.abs(buf["actions"]) < 10) and np.isfinite(buf["logp"]).all()
    assert {e.outcome for e in episodes} <= {"collision", "left_road", "red_light", "reached", "time_limit"}


def test_numpy_mean_is_the_policy_mean():
    from vehicle_ctrl.learn.networks import NumpyMean

    torch.manual_seed(3)
    policy = GaussianPolicy()
    with torch.no_grad():
        for p in policy.net.parameters():
            p.mul_(3.0)  # drive the ELUs and the tanh into both of their regimes
    obs = np.random.default_rng(0).normal(0.0, 2.0, (64, 41)).astype(np.float32)
    with torch.no_grad():
        want = policy.mean(torch.from_numpy(obs)).numpy()
    got = np.stack([NumpyMean(policy)(o) for o in obs])
    assert got.dtype == np.float32 and np.abs(want).max() > 0.9 and np.abs(want).min() < 0.5
    np.testing.assert_allclose(got, want, atol=1e-5)
    with pytest.raises(TypeError, match="layout"):
        policy.net[1] = torch.nn.Tanh()
        NumpyMean(policy)


def _model_states(env, n=6):
    env.reset(seed=5, options={"route": ("left", 0)})
    states = []
    for _ in range(n):
        _, _, term, trunc, info = env.step(np.array([0.0, 0.6], dtype=np.float32))
        states.append(info["model_state"])
    return torch.tensor(np.stack(states), dtype=torch.float64)


def test_env_and_model_steer_within_the_cars_envelope(env):
    # At 9 m/s full steering (0.4 rad) would mean 12 m/s^2 lateral; the car's limiter gives
    # about 0.107 rad, and the env and the model rollout give the policy what the car gives.
    from vehicle_ctrl.learn.env import _advance

    state = torch.tensor([9.0, 0.0, 0.0, 1.875, -40.0, math.pi / 2], dtype=torch.float64)
    limit = float(STEER_ENVELOPE.limit(state[0]))
    assert limit == pytest.approx(math.atan(3.0 * 2.91 / 81.0))
    nxt = _advance(state, torch.tensor([1.0, 0.5], dtype=torch.float64))
    assert float(nxt[6]) == pytest.approx(limit) and float(nxt[7]) == pytest.approx(0.5)
    assert torch.allclose(nxt[:6], dynamics.step(state, torch.tensor([limit, 0.5], dtype=torch.float64)))
    ms = _model_states(env, n=2)
    ms[:, 0] = torch.tensor([9.0, 2.0])  # one fast, one slow enough for full steering
    full_left = lambda obs: torch.stack(
        [torch.ones(len(obs), dtype=obs.dtype), torch.zeros(len(obs), dtype=obs.dtype)], -1
    )
    r = model.rollout(full_left, ms, 1)
    ego = ms[:, :6]
    want = dynamics.step(
        ego, torch.stack([STEER_ENVELOPE.limit(ego[:, 0]), torch.full((2,), -1.0, dtype=ego.dtype)], -1)
    )
    assert torch.allclose(r.egos[:, 1], want)
    assert float(STEER_ENVELOPE.limit(ego[1, 0])) == pytest.approx(0.4)


def test_model_rollout_gradient_matches_finite_differences(env):
    torch.manual_seed(0)
    ms = _model_states(env)
    pol = GaussianPolicy(hidden=(8,)).double()
    params = list(pol.net.parameters())  # the mean network; log_std does not enter the model rollout
    obj = lambda: model.rollout(pol.mean, ms, 3).rewards.sum()
    grads = torch.autograd.grad(obj(), params)
    direction = [torch.randn_like(p) for p in params]
    analytic = sum((g * d).sum() for g, d in zip(grads, direction))
    eps = 1e-6
    with torch.no_grad():
        for p, d in zip(params, direction):
            p += eps * d
        up = obj()
        for p, d in zip(params, direction):
            p -= 2 * eps * d
        down = obj()
    assert float(analytic) == pytest.approx(float((up - down) / (2 * eps)), rel=1e-4)


def test_proposition_1_constraint_gradient_zero_below_relative_degree(env):
    ms = _model_states(env)
    pol = GaussianPolicy(hidden=(8,)).double()
    params = list(pol.parameters())

    def grad_norm(m):
        r = model.rollout(pol.mean, ms, m)
        j = model.gcbf_constraints(r, 0.3, m).sum()
        gs = torch.autograd.grad(j, params, allow_unused=True)
        return sum(float(g.abs().sum()) for g in gs if g is not None)

    # Positions answer the action two steps later in this discrete model, so the relative degree is 2:
    # a 1-step GCBF constraint carries no gradient; the paper's m = 3 (>= 2) does.
    assert grad_norm(1) == 0.0
    assert grad_norm(2) > 0.0 and grad_norm(3) > 0.0


def test_adaptive_alpha_rule():
    assert adapt_alpha(0.1, 0.5, 0.3, 1e-3) == pytest.approx(0.1005)
    assert adapt_alpha(0.1, 0.2, 0.3, 1e-3) == 0.1
    assert adapt_alpha(0.9999, 500.0, 0.3, 1e-3) == 1.0


def test_train_cli_refuses_a_bad_tolerance_or_share_and_model_constraints_for_cpo(tmp_path):
    for extra, says in (
        (["--constraint-tolerance", "-1"], "constraint_tolerance"),
        (["--algo", "cpo", "--backup-check"], "--backup-check"),
        (["--slow-leaders", "1.5"], "slow_leaders"),
        (["--algo", "cpo", "--centre-line"], "--centre-line"),
        (["--algo", "cpo", "--shield"], "--shield"),
    ):
        res = subprocess.run(
            [sys.executable, "-m", "vehicle_ctrl.cli", "train", *extra, "--out", str(tmp_path / "run")],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert res.returncode == 2 and says in res.stderr, res.stderr
    assert not (tmp_path / "run").exists()


def test_cpo_improves_its_objective_on_a_small_problem():
    # One-step bandit: reward -(a0 - 0.5)^2 - a1^2, no cost: CPO must move the mean towards (0.5, 0).
    torch.manual_seed(0)
    learner = CpoLearner(CpoConfig(critic_epochs=1), TrustRegionConfig(target_kl=0.02), seed=0)
    obs = torch.zeros(512, 41)
    target = torch.tensor([0.5, 0.0])
    errors = []
    for _ in range(6):
        with torch.no_grad():
            d = learner.policy.distribution(obs)
            act = d.sample()
            logp = d.log_prob(act).sum(-1)
            errors.append(float((learner.policy.mean(obs[:1])[0] - target).pow(2).sum()))
        rew = -(act - target).pow(2).sum(-1)
        ones = torch.ones(512, 1)
        batch = Batch(
            obs=obs[:, None],
            actions=act[:, None],
            logp=logp[:, None],
            rewards=rew[:, None],
            costs=torch.zeros(512, 1),
            dones=ones,
            terminated=ones,
            model_states=torch.zeros(512, 1, 55),
            next_obs=obs[:, None],
        )
        log = learner.update(batch, 0.0, ep_cost=0.0)
        assert log["case"] in (3, 4)
    assert errors[-1] < 0.5 * errors[0]


def test_cpo_samples_safety_starter_agents_batch_and_fits_its_critics_on_the_whole_batch():
    # The CPO baseline's set-up: 4,000 interactions per update, 80 full-batch critic steps (safety-starter-agents).
    assert TrainConfig(algo="cpo").steps_per_iter == 4000 and TrainConfig(algo="gcbf").steps_per_iter == 1000
    assert TrainConfig(algo="cpo", steps_per_iter=200).steps_per_iter == 200
    learner = CpoLearner(CpoConfig(), TrustRegionConfig(), seed=0)
    steps, step = [], learner.critic_opt.step
    learner.critic_opt.step = lambda *a, **k: (steps.append(1), step(*a, **k))[1]
    obs = torch.randn(700, 41)
    before = float((learner.critic(obs).squeeze(-1) - 1.0).pow(2).mean())
    learner._fit(obs, torch.ones(700), torch.zeros(700), CpoConfig().critic_lr_start)
    assert len(steps) == 80
    assert float((learner.critic(obs).squeeze(-1) - 1.0).pow(2).mean()) < 0.1 * before


def test_backup_constraint_is_the_monitors_backup_check():
    """Training's backup constraint and the monitor's clearance agree pair by pair, so the policy learns what the
    monitor asks.
    """
    monitor = GcbfMonitor(MonitorConfig(n_vehicles=8, check_road=False, backend="eager"))
    pad = [80.0, 80.0, 0.0, 0.0]
    scenes = [  # ego (v, 0, 0, x, y, phi) driving north; one crossing vehicle (x, y, v, phi); one follower
        (
            [12.0, 0.0, 0.0, 5.625, -40.0, math.pi / 2],
            [-15.0, -16.0, 6.0, 0.0],
        ),  # too fast to stop short of the crossing car
        ([3.0, 0.0, 0.0, 5.625, -40.0, math.pi / 2], [-15.0, -16.0, 6.0, 0.0]),  # slow enough
        ([8.0, 0.0, 0.1, 1.875, -30.0, math.pi / 2], [30.0, 9.0, 9.0, math.pi]),
    ]
    worst = []
    for ego, crossing in scenes:
        ego_t = torch.tensor(ego, dtype=torch.float64)
        veh = torch.tensor([crossing, [ego[3], ego[4] - 12.0, 10.0, math.pi / 2]] + [pad] * 6, dtype=torch.float64)
        routes = torch.zeros(8, 2, dtype=torch.float64)
        action = torch.tensor([[0.05, -1.0]], dtype=torch.float64)
        egos, vehs = [ego_t[None]], [veh[None]]
        for _ in range(monitor.config.m):
            egos.append(dynamics.step(egos[-1], action))
            vehs.append(predictor_step(vehs[-1], routes[None]))
        r = model.Rollout(
            torch.zeros(1, 3), torch.stack(egos, 1), torch.stack(vehs, 1), None, torch.zeros(1), routes[None]
        )
        tail = model.backup_constraints(r, monitor.config.m)[0]
        path = model.constraint_values(r)[0, 1:, :32].amax(0)
        _, clear = monitor.margins(ego_t, action, veh, routes)
        torch.testing.assert_close(torch.maximum(path, tail), clear[0])
        assert float(tail[1]) == -1e3 and float(tail[9]) == -1e3  # the follower's pairs: braking is not to blame
        worst.append(float(tail.max()))
    assert worst[0] > 0.0 > worst[1]


def test_centre_line_constraint_is_the_monitors_and_asks_to_steer_back():
    """On the approach, heading for the centre line: training's term equals the monitor's, and its gradient asks for
    less left steer.
    """
    monitor = GcbfMonitor(MonitorConfig(n_vehicles=8, backend="eager"))
    ego = torch.tensor([6.0, 0.0, 0.0, 1.4, -60.0, math.pi / 2 + 0.2], dtype=torch.float64)
    veh, routes = (
        torch.tensor([[80.0, 80.0, 0.0, 0.0]] * 8, dtype=torch.float64),
        torch.zeros(8, 2, dtype=torch.float64),
    )
    action = torch.tensor([[0.2, 0.0]], dtype=torch.float64, requires_grad=True)
    egos = [ego[None]]
    for _ in range(monitor.config.m):
        egos.append(dynamics.step(egos[-1], action))
    r = model.Rollout(
        torch.zeros(1, 3), torch.stack(egos, 1), veh.expand(1, 4, 8, 4), None, torch.zeros(1), routes[None]
    )
    term = model.centre_line_constraints(r, monitor.config.m)[0]
    _, clear = monitor.margins(ego, action.detach(), veh, routes)
    torch.testing.assert_close(term.detach(), clear[0, -2:])
    assert float(term.max()) > 0.0  # it crosses within 0.3 s
    term.max().backward()
    assert action.grad[0, 0] > 0  # more left steer, deeper across


def test_backup_constraint_gradient_asks_to_slow_down():
    ego = torch.tensor([[12.0, 0.0, 0.0, 5.625, -40.0, math.pi / 2]], dtype=torch.float64, requires_grad=True)
    veh = torch.tensor([[[-15.0, -16.0, 6.0, 0.0]] + [[80.0, 80.0, 0.0, 0.0]] * 7], dtype=torch.float64)
    r = model.Rollout(
        torch.zeros(1, 0), ego[:, None], veh[:, None], None, torch.zeros(1), torch.zeros(1, 8, 2, dtype=torch.float64)
    )
    model.backup_constraints(r, 0).max().backward()
    assert ego.grad[0, 0] > 0  # more speed, less clearance


REQUIRED = {
    "case",
    "lam",
    "nu",
    "q",
    "r",
    "s",
    "A",
    "B",
    "kl",
    "step_fraction",
    "ep_return",
    "ep_violation",
    "ep_cost",
    "env_steps",
}


@pytest.mark.parametrize(
    "algo,ours", [("gcbf", False), ("gcbf", True), ("ada-gcbf", False), ("mbpo", False), ("cpo", False)]
)
def test_each_algorithm_runs_end_to_end_logs_and_resumes(tmp_path, algo, ours):
    # ours: the monitor's backup check and centre line as training constraints too, and sampling behind it
    cfg = TrainConfig(
        algo=algo,
        steps=400,
        steps_per_iter=200,
        env=dataclasses.replace(FAST, shield=ours),
        model_based=ModelBasedConfig(backup_check=ours, centre_line=ours),
    )
    last = train(cfg, tmp_path, progress=False)
    rows = [json.loads(l) for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and REQUIRED <= set(rows[-1]), set(REQUIRED) - set(rows[-1])
    assert (tmp_path / "config.json").exists() and list((tmp_path / "tb").iterdir())
    if algo == "ada-gcbf":
        assert "alpha" in last and last["alpha"] >= 0.1
    if ours:  # an untrained policy behind the monitor: it steps in
        assert max(row.get("ep_interventions", 0.0) for row in rows) > 0.0
    resumed = train(dataclasses.replace(cfg, steps=600), tmp_path, resume=True, progress=False)
    assert resumed["env_steps"] == 600 and resumed["iteration"] == 3


def _constant_policy(accel: float) -> GaussianPolicy:
    policy = GaussianPolicy(log_std=-8.0)
    with torch.no_grad():
        policy.net[-1].weight.zero_()
        policy.net[-1].bias.copy_(torch.tensor([0.0, float(np.arctanh(accel))]))
    return policy


def test_a_requested_segment_is_driven_by_the_policy_as_it_was_when_requested():
    # --overlap updates the policy while the workers sample: the update must not reach the batch in flight.
    workers = RolloutWorkers(2, FAST, seed=0)
    try:
        policy = _constant_policy(0.5)
        workers.request(policy, 20)
        with torch.no_grad():
            policy.load_state_dict(_constant_policy(-0.5).state_dict())
        buf, _ = workers.gather()
        assert buf["actions"].shape == (20, 2, 2) and np.allclose(buf["actions"][..., 1], 0.5, atol=1e-3)
        buf, _ = workers.collect(policy, 5)
        assert np.allclose(buf["actions"][..., 1], -0.5, atol=1e-3)
    finally:
        workers.close()


def test_overlapped_training_takes_one_batch_per_update_and_resumes(tmp_path):
    cfg = TrainConfig(algo="gcbf", steps=600, steps_per_iter=200, env=FAST, overlap=True)
    last = train(cfg, tmp_path, progress=False)
    rows = [json.loads(l) for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["env_steps"] for r in rows] == [200, 400, 600] and last["iteration"] == 3
    resumed = train(dataclasses.replace(cfg, steps=800), tmp_path, resume=True, progress=False)
    assert resumed["env_steps"] == 800


def test_the_update_takes_every_core_only_while_the_workers_wait(tmp_path, monkeypatch):
    # Sequential sampling leaves the cores idle during the update; overlapped, the workers need them.
    seen: dict[bool, int] = {}
    real_update = ModelBasedLearner.update

    def recording_update(self, batch, progress, actor=True):
        seen[overlap] = torch.get_num_threads()
        return real_update(self, batch, progress, actor=actor)

    monkeypatch.setattr(ModelBasedLearner, "update", recording_update)
    for overlap in (False, True):
        cfg = TrainConfig(algo="gcbf", steps=200, steps_per_iter=200, env=FAST, overlap=overlap)
        train(cfg, tmp_path / str(overlap), progress=False)
    assert DEFAULT_THREADS > 1 and seen == {False: DEFAULT_THREADS, True: 1}


def test_snapshots_hold_the_policy_average_which_resumes_with_the_run(tmp_path):
    cfg = TrainConfig(algo="gcbf", steps=400, steps_per_iter=200, env=FAST, snapshot_every=200, policy_average=0.5)
    train(cfg, tmp_path, progress=False)
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    first = torch.load(tmp_path / "snapshots" / "ckpt_200.pt", weights_only=False)["learner"]["policy"]
    last = torch.load(tmp_path / "snapshots" / "ckpt_400.pt", weights_only=False)["learner"]["policy"]
    policy, average = ckpt["learner"]["policy"], ckpt["policy_average"]
    for k in policy:
        torch.testing.assert_close(last[k], average[k])
    assert not torch.equal(last["net.0.weight"], policy["net.0.weight"])
    # Two updates from p0: a2 = (a1 + p2) / 2 with a1 the first snapshot.
    torch.testing.assert_close(last["net.0.weight"], 0.5 * first["net.0.weight"] + 0.5 * policy["net.0.weight"])
    train(dataclasses.replace(cfg, steps=600), tmp_path, resume=True, progress=False)
    after = torch.load(tmp_path / "snapshots" / "ckpt_600.pt", weights_only=False)["learner"]["policy"]
    now = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["learner"]["policy"]
    torch.testing.assert_close(after["net.0.weight"], 0.5 * last["net.0.weight"] + 0.5 * now["net.0.weight"])
    with pytest.raises(ValueError, match="policy_average"):
        TrainConfig(policy_average=1.0)


def test_export_then_load_in_the_runtime(tmp_path):
    train(TrainConfig(algo="gcbf", steps=200, steps_per_iter=200, env=FAST), tmp_path / "run", progress=False)
    pt = export(tmp_path / "run" / "checkpoint.pt", tmp_path / "models" / "gcbf_test")
    policy = load_policy(pt)
    assert (
        policy.metadata.algorithm == "GCBF-MBPO"
        and policy.metadata.m == 3
        and policy.metadata.alpha == pytest.approx(ModelBasedConfig().alpha)
    )
    a = policy.act(np.zeros(41, dtype=np.float32))
    assert all(-1.0 <= v <= 1.0 for v in a)
    meta = json.loads(pt.with_suffix(".json").read_text())
    assert meta["metrics"]["env_steps"] == 200 and meta["config"]["algo"] == "gcbf"


def test_a_fresh_run_starts_from_an_exported_policy_and_holds_it_while_the_critic_warms_up(tmp_path, capsys):
    # Fine-tuning the shipped policy: its mean network goes in, the critic learns alone first, then the policy moves.
    shipped = load_policy(REPO / "models" / "gcbf_mbpo")
    obs = torch.randn(64, 41, generator=torch.Generator().manual_seed(2))
    cfg = TrainConfig(
        algo="gcbf",
        steps=600,
        steps_per_iter=200,
        env=FAST,
        init_policy=str(REPO / "models" / "gcbf_mbpo"),
        critic_warmup=2,
        checkpoint_every=1,
    )
    train(dataclasses.replace(cfg, steps=400), tmp_path, progress=False)  # the two warm-up iterations
    rows = [json.loads(l) for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [row["case"] for row in rows] == [-1, -1] and all(row["critic_loss"] > 0.0 for row in rows)
    policy = GaussianPolicy()
    policy.load_state_dict(torch.load(tmp_path / "checkpoint.pt", weights_only=False)["learner"]["policy"])
    with torch.no_grad():
        torch.testing.assert_close(policy.mean(obs), shipped.module(obs))  # held: still the shipped policy
    train(cfg, tmp_path, resume=True, progress=False)  # the third iteration updates the policy
    rows = [json.loads(l) for l in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["case"] >= 0
    policy.load_state_dict(torch.load(tmp_path / "checkpoint.pt", weights_only=False)["learner"]["policy"])
    with torch.no_grad():
        assert not torch.allclose(policy.mean(obs), shipped.module(obs))
    # A file that is no policy stops the command with a message that names it.
    (tmp_path / "bad.pt").write_bytes(b"not torchscript")
    meta = json.loads((REPO / "models" / "gcbf_mbpo.json").read_text()) | {
        "weights_sha256": weights_digest(tmp_path / "bad.pt")
    }
    (tmp_path / "bad.json").write_text(json.dumps(meta))
    code = main(["train", "--steps", "200", "--init-policy", str(tmp_path / "bad"), "--out", str(tmp_path / "run2")])
    assert code == 2 and "bad.pt: not a loadable TorchScript file" in capsys.readouterr().err


def test_a_resumed_run_drops_the_rows_logged_after_its_checkpoint(tmp_path):
    # A run stopped between checkpoints (every 10 updates) logged updates the resumed run logs again.
    path = tmp_path / "metrics.jsonl"
    path.write_text("".join(json.dumps({"iteration": i, "env_steps": 1000 * i}) + "\n" for i in range(1, 14)) + '{"it')
    with open_metrics(path, resume=True, iteration=10) as f:
        f.write(json.dumps({"iteration": 11, "env_steps": 11000}) + "\n")
    assert [json.loads(line)["iteration"] for line in path.read_text().splitlines()] == [*range(1, 11), 11]
    with open_metrics(path, resume=False, iteration=0):
        pass
    assert path.read_text() == ""


def test_the_shield_tells_its_monitor_each_episodes_movement():
    # The braking tail's followers include a car behind on the ego's own movement: the training shield's
    # monitor must know which one the episode drives, as the controller's knows its [route].
    env = IntersectionEnv(dataclasses.replace(FAST, shield=True))
    try:
        for movement in ("right", "left", "straight"):
            env.reset(seed=5, options={"route": (movement, 0)})
            want = torch.tensor(route_descriptor("south", movement), dtype=torch.float64)
            assert torch.equal(env.shield.monitor.ego_route, want)
    finally:
        env.close()


def test_a_shield_share_drives_that_share_of_the_episodes_behind_the_monitor_and_the_rest_alone():
    env = IntersectionEnv(dataclasses.replace(FAST, shield=True, shield_share=0.5))
    try:
        env.reset(seed=5)
        seen = []
        for _ in range(12):
            _, _, _, _, info = env.step(np.array([0.0, 0.0], dtype=np.float32))
            seen.append(info["monitor"] != "off")
            env.reset()
    finally:
        env.close()
    assert 2 <= sum(seen) <= 10  # both kinds, as drawn at each reset
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="shield_share"):
            EnvConfig(shield=True, shield_share=bad)
    with pytest.raises(ValueError, match="need shield"):
        EnvConfig(shield_share=0.5)
