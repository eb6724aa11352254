"""The GCBF-MBPO update's design choices, each on a case that fails without it (docs/decisions/gcbf-update.md)."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from vehicle_ctrl.core import backup, constraints, dynamics, predictor
from vehicle_ctrl.learn import model
from vehicle_ctrl.learn.env import EnvConfig, IntersectionEnv
from vehicle_ctrl.learn.export import deviations_from_paper
from vehicle_ctrl.learn.gcbf_mbpo import FLOOR_CANDIDATES, ModelBasedConfig, ModelBasedLearner, exploration_log_std
from vehicle_ctrl.learn.sampler import Batch
from vehicle_ctrl.learn.thinning import padding_of
from vehicle_ctrl.learn.train import TrainConfig
from vehicle_ctrl.learn.update import TrustRegionConfig, step_targets

ACCELS = torch.linspace(-4.0, 2.0, 61, dtype=torch.float64)  # the car's braking limit to its largest acceleration


NO_VEHICLE = [1e3, 1e3, 0.0, 0.0]  # the observation's padding: a vehicle far away


def _scene(vehicles: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Vehicles [K, 4] on straight routes, padded to the observation's 8, for n candidates: ([n, 8, 4], [n, 8, 2])."""
    veh = torch.cat([vehicles, torch.tensor([NO_VEHICLE] * (8 - len(vehicles)), dtype=torch.float64)])
    route = torch.stack([torch.zeros(8, dtype=torch.float64), veh[:, 3]], -1)
    return veh.expand(n, 8, 4), route.expand(n, 8, 2)


def distance_barrier(ego: torch.Tensor, veh: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
    return constraints.vehicle_constraints(ego, veh)


def _condition(
    barrier, ego: torch.Tensor, vehicles: torch.Tensor, accels: torch.Tensor, alpha: float, m: int
) -> torch.Tensor:
    """J of every pair [n, 32] for each acceleration of `accels` [n] held m steps, steering straight."""
    e, (veh, route) = ego.expand(len(accels), 6), _scene(vehicles, len(accels))
    h_now = barrier(e, veh, route)
    for _ in range(m):
        e = dynamics.step(e, torch.stack([torch.zeros_like(accels), accels], -1))
        veh = predictor.predict_step(veh, route)
    return constraints.gcbf_value(h_now, barrier(e, veh, route), alpha, m)


def _follow_slow_leader(
    alpha: float,
    m: int,
    v0: float,
    barrier=distance_barrier,
    v_leader: float = 2.5,
    gap: float = 30.0,
    steps: int = 150,
    leader_brakes_at: float = math.inf,
) -> float:
    """An ego keeping 8 m/s behind a slow leader, the GCBF condition enforced at every step; its closest centre-pair
    distance.

    At each step the acceleration nearest the speed keeper's is taken among those
    that, held for m steps, meet h(s_{t+m}) <= (1 - alpha)^m h(s_t) for every
    pair; where none does, full braking. From `leader_brakes_at` (s) the leader
    brakes to a stop at 4.5 m/s^2, which the prediction does not know.
    """
    ego = torch.tensor([v0, 0.0, 0.0, 5.625, -60.0, math.pi / 2], dtype=torch.float64)
    leader = torch.tensor([[5.625, -60.0 + gap, v_leader, math.pi / 2]], dtype=torch.float64)
    route = torch.tensor([[0.0, math.pi / 2]], dtype=torch.float64)
    closest = math.inf
    for k in range(steps):
        wanted = min(max(8.0 - float(ego[0]), -4.0), 2.0)
        ok = (_condition(barrier, ego, leader, ACCELS, alpha, m) <= 0).all(-1)
        a = ACCELS[ok][(ACCELS[ok] - wanted).abs().argmin()] if ok.any() else ACCELS[0]
        ego = dynamics.step(ego, torch.stack([torch.tensor(0.0, dtype=torch.float64), a]))
        leader = predictor.predict_step(leader, route)
        if k * 0.1 >= leader_brakes_at:
            leader[0, 2] = max(0.0, float(leader[0, 2]) - model.OTHERS_DECEL * 0.1)
        closest = min(closest, float(constraints.pair_distances(ego, leader).min()))
    return closest


@pytest.mark.parametrize("v0", [8.0, 10.0])
def test_the_default_gcbf_condition_keeps_a_car_clear_of_a_slow_leader_under_its_braking_limit(v0):
    cfg = ModelBasedConfig()
    assert _follow_slow_leader(cfg.alpha, cfg.m, v0) >= constraints.D_SAFE_TRAIN - 0.02
    # The paper's alpha = 0.3 binds too late for -4 m/s^2: the same drive ends in a collision.
    assert _follow_slow_leader(0.3, cfg.m, v0) < constraints.D_COLLISION


@pytest.mark.parametrize("alpha", [0.1, 0.3, 0.5])
@pytest.mark.parametrize("v0", [8.0, 10.0])
def test_the_braking_barrier_keeps_a_car_clear_of_a_slow_leader_at_any_alpha(v0, alpha):
    assert _follow_slow_leader(alpha, 3, v0, barrier=model.braking_barrier) >= constraints.D_SAFE_TRAIN - 0.02


def constant_speed_braking_barrier(ego: torch.Tensor, veh: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
    """The braking barrier with the other vehicles only ever keeping their speed."""
    taus = torch.cat([torch.zeros(1, dtype=ego.dtype), backup.instants(3.0, 6, ego.dtype)])
    return model.braking_tail_clearance(ego, veh, route, taus)


@pytest.mark.parametrize("gap", [16.0, 20.0, 25.0])
def test_the_braking_barrier_keeps_a_car_clear_of_a_leader_that_brakes_hard(gap):
    follow = dict(v_leader=4.0, gap=gap, leader_brakes_at=1.0)
    assert _follow_slow_leader(0.3, 3, 8.0, barrier=model.braking_barrier, **follow) >= constraints.D_SAFE_TRAIN - 0.05
    if gap == 16.0:  # a barrier that takes the leader to keep its speed leaves too little room to stop behind it
        assert (
            _follow_slow_leader(0.3, 3, 8.0, barrier=constant_speed_braking_barrier, **follow) < constraints.D_COLLISION
        )


@pytest.mark.parametrize("ahead", [0.0, 2.0, 4.0, 8.0])
def test_overtaking_in_the_next_lane_breaks_only_the_distance_barrier_and_whatever_the_car_does(ahead):
    """A car at 3 m/s in the lane 3.75 m to the left, an ego at 8 m/s passing it: never inside d_safe.

    The distance condition asks every circle pair to close no faster than alpha of its margin per
    step, so no acceleration meets it; the braking barrier sees that no stop comes inside d_safe.
    """
    ego = torch.tensor([8.0, 0.0, 0.0, 5.625, -60.0, math.pi / 2], dtype=torch.float64)
    neighbour = torch.tensor([[1.875, -60.0 + ahead, 3.0, math.pi / 2]], dtype=torch.float64)
    assert float(_condition(distance_barrier, ego, neighbour, ACCELS, 0.1, 3).amax(-1).min()) > 0.2
    keep_speed = torch.zeros(1, dtype=torch.float64)
    assert float(_condition(model.braking_barrier, ego, neighbour, keep_speed, 0.3, 3).amax()) < 0.0


@pytest.fixture(scope="module")
def scene_batch():
    """States of an ego at 8 m/s closing on a car that stands 9-13 m ahead, many of them violating the GCBF
    condition."""
    env = IntersectionEnv(EnvConfig(flow_vph=0.0, warmup_s=0.0, kernels="trace"))
    try:
        _, info = env.reset(seed=3, options={"route": ("straight", 1)})
        base = torch.tensor(info["model_state"], dtype=torch.float64)
    finally:
        env.close()
    n = 64
    ms = base.repeat(n, 1)
    ego_y = ms[:, 4]
    gaps = torch.linspace(9.0, 13.0, n, dtype=torch.float64)
    ms[:, 0] = 8.0
    ms[:, 7:11] = torch.stack([ms[:, 3], ego_y + gaps, torch.zeros(n, dtype=torch.float64), ms[:, 5]], -1)  # vehicle 0
    ego, path, veh, _ = model.split_model_state(ms)
    obs = model._observe(ego, path, veh)[0].float()
    T = 1
    return Batch(
        obs=obs[None],
        actions=torch.zeros(T, n, 2),
        logp=torch.zeros(T, n),
        rewards=torch.zeros(T, n),
        costs=torch.zeros(T, n),
        dones=torch.zeros(T, n),
        terminated=torch.zeros(T, n),
        model_states=ms.float()[None],
        next_obs=obs[None],
    )


def _vehicle_constraint(learner, batch) -> float:
    with torch.no_grad():
        return float(learner._constraints(learner._rollout(batch.flat("model_states")))[0])


@pytest.mark.parametrize("barrier, alpha", [("distance", 0.1), ("braking", 0.3)])
def test_a_gcbf_update_lowers_the_predicted_violation_on_a_batch_of_violating_states(scene_batch, barrier, alpha):
    torch.manual_seed(0)
    learner = ModelBasedLearner(
        ModelBasedConfig(critic_epochs=1, vehicle_barrier=barrier, alpha=alpha), TrustRegionConfig(), seed=0
    )
    with torch.no_grad():  # a policy that keeps accelerating: it drives into the standing car
        learner.policy.net[-1].bias.copy_(torch.tensor([0.0, 2.0]))
    before = _vehicle_constraint(learner, scene_batch)
    assert before > 0.0
    log = learner.update(scene_batch, progress=0.0)
    assert log["accepted"] and log["case"] in (0, 1)
    after = _vehicle_constraint(learner, scene_batch)
    assert after < before
    assert log["c"][0] == pytest.approx(before, rel=1e-5) and log["c_after"][0] == pytest.approx(after, rel=1e-5)


def _without_vehicles(batch: Batch) -> Batch:
    """The same ego states with nobody near: no state violates anything."""
    ms = batch.flat("model_states").double().clone()
    ms[:, 7:39] = torch.tensor(NO_VEHICLE, dtype=torch.float64).repeat(8)
    ego, path, veh, _ = model.split_model_state(ms)
    obs = model._observe(ego, path, veh)[0].float()[None]
    return dataclasses.replace(batch, obs=obs, next_obs=obs, model_states=ms.float()[None])


def test_remembered_violating_states_stay_in_the_next_steps_constraints(scene_batch):
    safe = _without_vehicles(scene_batch)
    logs = {}
    for memory in (0, 200):
        torch.manual_seed(0)
        learner = ModelBasedLearner(ModelBasedConfig(critic_epochs=1, constraint_memory=memory), TrustRegionConfig(), 0)
        with torch.no_grad():  # a policy that keeps accelerating into the standing car
            learner.policy.net[-1].bias.copy_(torch.tensor([0.0, 2.0]))
        learner.update(scene_batch, progress=0.0)
        between = _vehicle_constraint(learner, scene_batch)
        logs[memory] = learner.update(safe, progress=0.0)
        logs[memory]["scene_after"] = _vehicle_constraint(learner, scene_batch) - between
    assert logs[0]["c"][0] == 0.0 and "memory_states" not in logs[0]
    assert 0 < logs[200]["memory_states"] <= len(scene_batch.flat("obs")) and logs[200]["c"][0] > 0.0
    assert logs[200]["scene_after"] < 0.0  # the second step, on safe states, still lowered the scene's violation
    with pytest.raises(ValueError, match="constraint_memory"):
        ModelBasedConfig(variant="mbpo", constraint_memory=10)


def test_the_braking_barrier_is_the_vehicle_constraint_it_names(scene_batch):
    learner = ModelBasedLearner(ModelBasedConfig(vehicle_barrier="braking", alpha=0.3), TrustRegionConfig(), seed=0)
    r = learner._rollout(scene_batch.flat("model_states"))
    assert learner.constraint_groups == ("vehicles", "road")
    assert torch.equal(learner._constraint_terms(r)[0], model.braking_gcbf_constraints(r, 0.3, 3))
    # h_B at the sampled states, computed once per update, is the one each rollout would compute.
    ms = scene_batch.flat("model_states")
    h_now = model.braking_barrier_now(ms)
    assert torch.equal(model.braking_gcbf_constraints(r, 0.3, 3, h_now), model.braking_gcbf_constraints(r, 0.3, 3))
    learner.cfg = dataclasses.replace(learner.cfg, feasibility_floor=True)
    assert torch.equal(learner.feasibility_floor(ms, h_now), learner.feasibility_floor(ms))
    with pytest.raises(ValueError, match="gcbf or ada-gcbf"):
        ModelBasedConfig(variant="mbpo", vehicle_barrier="braking")
    with pytest.raises(ValueError, match="alpha"):
        ModelBasedConfig(alpha=0.0)


def test_exploration_noise_follows_its_schedule_and_is_outside_the_trust_region(scene_batch):
    cfg = ModelBasedConfig(critic_epochs=1, log_std=(-1.0, -2.0))
    learner = ModelBasedLearner(cfg, TrustRegionConfig(), seed=0)
    assert not learner.policy.log_std.requires_grad
    log = learner.update(scene_batch, progress=0.5)
    assert log["log_std"] == pytest.approx(-1.5)
    assert torch.allclose(learner.policy.log_std, torch.full((2,), -1.5))
    assert exploration_log_std((-1.0, -2.0), 2.0) == -2.0


def test_the_critic_regresses_on_the_model_return_not_on_the_sampled_rewards(scene_batch):
    batch = Batch(
        **{**scene_batch.__dict__, "rewards": torch.full_like(scene_batch.rewards, 5.0)}
    )  # sampled rewards far off
    learner = ModelBasedLearner(
        ModelBasedConfig(critic_epochs=300, critic_lr_start=3e-3, critic_lr_end=3e-3), TrustRegionConfig(), 0
    )
    obs = batch.flat("obs")
    with torch.no_grad():
        target = learner._objective(learner._rollout(batch.flat("model_states")))
    learner.update(batch, progress=0.0, actor=False)
    with torch.no_grad():
        fitted = learner.critic(obs).squeeze(-1)
    assert float((fitted - target).abs().mean()) < 0.05 * float((5.0 - target).abs().mean())


def test_the_model_reward_is_the_envs_reward_of_the_same_step():
    env = IntersectionEnv(EnvConfig(flow_vph=200.0, warmup_s=20.0, kernels="trace"))
    try:
        _, info = env.reset(seed=11, options={"route": ("left", 0)})
        rewards = []
        for a in ([0.3, 0.5], [-0.2, -0.4], [0.0, 1.0]):
            ms = torch.tensor(info["model_state"], dtype=torch.float64)[None]
            action = torch.tensor([a], dtype=torch.float64)
            r = model.rollout(lambda obs, action=action: action, ms, 1).rewards[0, 0]
            _, env_reward, _, _, info = env.step(np.array(a, dtype=np.float32))
            rewards.append((float(r), env_reward))
    finally:
        env.close()
    for model_reward, env_reward in rewards:
        assert model_reward == pytest.approx(env_reward, rel=1e-4, abs=1e-6)


def test_asking_violations_for_a_share_of_recovery_trades_return_where_asking_for_zero_only_recovers(scene_batch):
    logs, after = {}, {}
    for share in (1.0, 0.5):
        torch.manual_seed(0)
        learner = ModelBasedLearner(
            ModelBasedConfig(critic_epochs=1, violation_share=share), TrustRegionConfig(), seed=0
        )
        with torch.no_grad():
            learner.policy.net[-1].bias.copy_(torch.tensor([0.0, 2.0]))
        before = _vehicle_constraint(learner, scene_batch)
        logs[share] = learner.update(scene_batch, progress=0.0)
        after[share] = _vehicle_constraint(learner, scene_batch)
        assert logs[share]["accepted"] and after[share] < before
    assert logs[1.0]["case"] == 0 and logs[0.5]["case"] == 1  # recovery only / the dual trades
    assert logs[0.5]["loss_after"] < logs[1.0]["loss_after"]  # more return for it


def test_step_targets_ask_a_violated_constraint_for_its_share_of_a_recovery_step():
    c, s = np.array([2.0, 0.001, -0.5]), np.array([0.5, 0.5, 0.5])
    targets = step_targets(c, s, delta=0.01, share=0.5)
    assert targets[0] == pytest.approx(0.5 * math.sqrt(2 * 0.01 * 0.5)) and targets[1] == 0.001 and targets[2] == -0.5
    assert np.array_equal(step_targets(c, s, 0.01, 1.0), c)


def test_with_the_feasibility_floor_only_the_violation_some_action_avoids_counts(scene_batch):
    learner = ModelBasedLearner(ModelBasedConfig(critic_epochs=1, feasibility_floor=True), TrustRegionConfig(), seed=0)
    ms = scene_batch.flat("model_states")
    floor = learner.feasibility_floor(ms)
    vehicles = floor[:, 0]
    assert vehicles[0] > 0.0  # 9 m behind a standing car at 8 m/s: no action keeps the condition over 0.3 s
    assert bool((vehicles[1:] <= vehicles[:-1] + 1e-9).all())  # a longer gap never needs more
    with (
        torch.no_grad()
    ):  # full braking, straight: a candidate (swerving while braking does a little better at some gaps)
        learner.policy.net[-1].weight.zero_()
        learner.policy.net[-1].bias.copy_(torch.tensor([0.0, -20.0]))
    with torch.no_grad():
        r = learner._rollout(ms)
        raw, floored = learner._constraints(r), learner._constraints(r, floor)
    assert float(raw[0]) > 0.5 and 0.0 <= float(floored[0]) < 0.02 * float(raw[0])


def test_a_gcbf_update_with_the_floor_still_lowers_the_avoidable_violation(scene_batch):
    torch.manual_seed(0)
    learner = ModelBasedLearner(ModelBasedConfig(critic_epochs=1, feasibility_floor=True), TrustRegionConfig(), seed=0)
    with torch.no_grad():
        learner.policy.net[-1].bias.copy_(torch.tensor([0.0, 2.0]))
    ms = scene_batch.flat("model_states")
    floor = learner.feasibility_floor(ms)
    before = float(learner._constraints(learner._rollout(ms), floor)[0])
    assert before > 0.0
    log = learner.update(scene_batch, progress=0.0)
    assert log["accepted"] and log["unavoidable_vehicles"] > 0.0
    assert float(learner._constraints(learner._rollout(ms), floor)[0]) < before


def test_the_metadata_names_the_braking_barrier_and_the_floor_as_departures_and_not_the_papers_alpha():
    cfg = TrainConfig(model_based=ModelBasedConfig(vehicle_barrier="braking", alpha=0.3, feasibility_floor=True))
    deviations = deviations_from_paper(dataclasses.asdict(cfg))
    assert any("braking-stop clearance" in d for d in deviations) and any("feasibility floor" in d for d in deviations)
    assert not any(d.startswith("alpha") for d in deviations)
    assert not any(
        "braking-stop" in d or "floor" in d for d in deviations_from_paper(dataclasses.asdict(TrainConfig()))
    )


def test_the_floor_from_held_states_alone_equals_the_floor_from_full_rollouts(scene_batch):
    cfg = ModelBasedConfig(feasibility_floor=True, backup_check=True, centre_line=True, vehicle_barrier="braking")
    learner = ModelBasedLearner(cfg, TrustRegionConfig(), seed=0)
    ms = scene_batch.flat("model_states").double()
    full = []
    for action in FLOOR_CANDIDATES:
        hold = lambda obs, a=action: a.to(obs.dtype).expand(obs.shape[0], 2)
        full.append(learner._worst(model.rollout(hold, ms, learner.horizon)))
    floor = learner.feasibility_floor(ms)
    assert floor.shape == (ms.shape[0], 4) and bool((floor > 0).any())
    assert torch.equal(floor, torch.stack(full).amin(dim=0))


def _slow_on_an_empty_road(batch: Batch, speed: float) -> Batch:
    empty = _without_vehicles(batch)
    ms = empty.flat("model_states").double().clone()
    ms[:, 0] = speed
    ego, path, veh, _ = model.split_model_state(ms)
    obs = model._observe(ego, path, veh)[0].float()[None]
    return dataclasses.replace(empty, obs=obs, next_obs=obs, model_states=ms.float()[None])


def test_a_longer_return_horizon_sees_more_of_the_speed_error_and_keeps_the_constraints(scene_batch):
    ms = scene_batch.flat("model_states")
    paper = ModelBasedLearner(ModelBasedConfig(), TrustRegionConfig(), seed=0)
    longer = ModelBasedLearner(ModelBasedConfig(return_horizon=20), TrustRegionConfig(), seed=0)
    r = longer._rollout(ms)
    assert r.rewards.shape[1] == longer.rollout_horizon == 20 and longer.horizon == 3
    with torch.no_grad():
        by_hand = model.discounted_return(r, longer.critic(r.final_obs).squeeze(-1), 0.99)
        assert torch.allclose(longer._objective(r), by_hand)
        assert torch.allclose(longer._constraints(r), paper._constraints(paper._rollout(ms)))

    def pull_to_accelerate(learner: ModelBasedLearner, batch: Batch) -> float:
        """d mean G / d (the acceleration output's bias): how hard the return asks for speed."""
        bias = learner.policy.net[-1].bias
        learner.policy.zero_grad()
        learner._objective(learner._rollout(batch.flat("model_states"))).mean().backward()
        return float(bias.grad[1])

    slow = _slow_on_an_empty_road(scene_batch, speed=3.0)
    for learner in (paper, longer):  # V = 0: the pull is the model return's alone; the policy holds its speed
        torch.nn.init.zeros_(learner.critic[-1].weight)
        torch.nn.init.zeros_(learner.critic[-1].bias)
        with torch.no_grad():
            learner.policy.net[-1].weight.zero_()
            learner.policy.net[-1].bias.copy_(torch.atanh(FLOOR_CANDIDATES[4]))  # straight on, 0 m/s^2
    assert pull_to_accelerate(longer, slow) > 10 * pull_to_accelerate(paper, slow) > 0.0
    assert any(
        "over 20 steps" in d for d in deviations_from_paper(dataclasses.asdict(TrainConfig(model_based=longer.cfg)))
    )
    assert not any("over 3 steps" in d for d in deviations_from_paper(dataclasses.asdict(TrainConfig())))
    with pytest.raises(ValueError, match="return_horizon"):
        ModelBasedConfig(return_horizon=0)


def test_thinned_copies_keep_the_policy_driving_where_the_traffic_is_gone(scene_batch):
    ms = scene_batch.flat("model_states").double().clone()
    pad_veh, pad_routes = padding_of(ms)
    ms[:, 7:] = torch.cat([pad_veh.reshape(len(ms), -1), pad_routes.reshape(len(ms), -1)], -1)
    empty_obs = model.observe(ms).float()  # the same egos on an empty road, as the env pads it
    accel = {}
    for share in (0.0, 1.0):
        learner = ModelBasedLearner(ModelBasedConfig(critic_epochs=1, thinned_share=share), TrustRegionConfig(), 0)
        for _ in range(6):  # every step asks for braking: the standing car ahead of most states is too close
            learner.update(scene_batch, progress=0.0)
        with torch.no_grad():
            accel[share] = float(learner.policy.mean(empty_obs)[:, 1].mean())
    assert accel[1.0] > accel[0.0]
    deviations = deviations_from_paper(dataclasses.asdict(TrainConfig(model_based=learner.cfg)))
    assert any("traffic removed" in d for d in deviations)
    with pytest.raises(ValueError, match="thinned_share needs critic_target model"):
        ModelBasedConfig(thinned_share=0.5, critic_target="returns")
