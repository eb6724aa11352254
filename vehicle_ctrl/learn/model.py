"""Differentiable model rollouts from sampled states: the core model, the policy, back-propagation.

From a batch of `model_state`s (ego, route, the 8 relevant vehicles and
their predictor routes) the policy's mean action is rolled out `horizon`
steps through the ego bicycle model and the surrounding-vehicle predictor;
rewards, states and constraint values along the way are differentiable in
the policy parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..core import backup, constraints, dynamics, predictor
from ..core.action import SIM_ACTION_SCALING, STEER_ENVELOPE
from ..core.observation import N_RELEVANT, build_observation, speed_error
from ..core.paths import PathTracker
from ..core.reward import reward
from .env import split_model_state

# The centre-pair constraints come first in `constraint_values`, then the 2 road ones.
N_VEHICLE_CONSTRAINTS = 4 * N_RELEVANT
OTHERS_DECEL = backup.BackupStop.others_decel  # m/s^2: the surrounding vehicles' braking in the braking barrier


@dataclass
class Rollout:
    rewards: torch.Tensor  # [B, H]
    egos: torch.Tensor  # [B, H + 1, 6]
    vehicles: torch.Tensor  # [B, H + 1, 8, 4]
    final_obs: torch.Tensor  # [B, 41]: observation at s_H, for the critic
    path: torch.Tensor  # [B] reference path index
    routes: torch.Tensor  # [B, 8, 2] the vehicles' predictor route descriptors

    def observation_at(self, k: int) -> torch.Tensor:
        """The policy/critic observation at step k of the rollout: [B, 41]."""
        return _observe(self.egos[:, k], self.path, self.vehicles[:, k])[0]


_TRACKERS: dict[torch.dtype, PathTracker] = {}


def tracker(dtype: torch.dtype) -> PathTracker:
    if dtype not in _TRACKERS:
        _TRACKERS[dtype] = PathTracker(dtype)
    return _TRACKERS[dtype]


def _observe(
    ego: torch.Tensor, path: torch.Tensor, veh: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    lat, head, _ = tracker(ego.dtype).track(ego[:, 3], ego[:, 4], ego[:, 5], path)
    return build_observation(ego, torch.stack([lat, head, speed_error(ego[:, 0])], dim=-1), veh), lat, head


def observe(model_states: torch.Tensor) -> torch.Tensor:
    """The policy observation [B, 41] of each model state, as the env builds it."""
    ego, path, veh, _ = split_model_state(model_states)
    return _observe(ego, path, veh)[0]


def rollout(policy_mean, model_states: torch.Tensor, horizon: int) -> Rollout:
    """The reward of a step is taken on the state it leads to, with the action applied, as the env's."""
    ego, path, veh, routes = split_model_state(model_states)
    egos, vehs, rewards = [ego], [veh], []
    obs, _, _ = _observe(ego, path, veh)
    for _ in range(horizon):
        u = STEER_ENVELOPE.apply(SIM_ACTION_SCALING.to_physical(policy_mean(obs)), ego[:, 0])
        ego = dynamics.step(ego, u)
        veh = predictor.predict_step(veh, routes)
        obs, lat, head = _observe(ego, path, veh)
        rewards.append(reward(ego[:, 0], lat, head, ego[:, 2], u[:, 0], u[:, 1]))
        egos.append(ego)
        vehs.append(veh)
    return Rollout(torch.stack(rewards, 1), torch.stack(egos, 1), torch.stack(vehs, 1), obs, path, routes)


def held_rollout(actions: torch.Tensor, model_states: torch.Tensor, horizon: int) -> Rollout:
    """Each state's own normalised action [B, 2] held for `horizon` steps: the states alone (no observation, no
    reward), all the constraints need. Several times cheaper than `rollout`, which tracks the path every step."""
    ego, path, veh, routes = split_model_state(model_states)
    egos, vehs = [ego], [veh]
    for _ in range(horizon):
        u = STEER_ENVELOPE.apply(SIM_ACTION_SCALING.to_physical(actions.to(ego.dtype)), ego[:, 0])
        ego = dynamics.step(ego, u)
        veh = predictor.predict_step(veh, routes)
        egos.append(ego)
        vehs.append(veh)
    empty = torch.zeros(ego.shape[0], 0, dtype=ego.dtype)
    return Rollout(empty, torch.stack(egos, 1), torch.stack(vehs, 1), empty, path, routes)


def constraint_values(r: Rollout, d_safe: float = constraints.D_SAFE_TRAIN) -> torch.Tensor:
    """h_i(s_k) for every step of the rollout: [B, H + 1, 34] (32 vehicle pairs + 2 road)."""
    return constraints.all_constraints(r.egos, r.vehicles, d_safe)


def gcbf_constraints(r: Rollout, alpha: float, m: int) -> torch.Tensor:
    """J_i = h_i(s_{t+m}) - (1 - alpha)^m h_i(s_t) per state and constraint: [B, 34]."""
    h = constraint_values(r)
    return constraints.gcbf_value(h[:, 0], h[:, m], alpha, m)


def pointwise_constraints(r: Rollout) -> torch.Tensor:
    """The MBPO baseline's max_k h_i(s_{t+k}), k = 1..H: [B, 34]."""
    return constraint_values(r)[:, 1:].amax(dim=1)


def braking_tail_clearance(
    ego: torch.Tensor,
    vehicles: torch.Tensor,
    routes: torch.Tensor,
    taus: torch.Tensor,
    check: backup.BackupStop = backup.BackupStop(),
    d_safe: float = constraints.D_SAFE_TRAIN,
    others_decel: float | None = None,
) -> torch.Tensor:
    """max over the instants `taus` [T] of h_i while the ego [B, 6] brakes in a straight line: [B, 32].

    The vehicles [B, 8, 4] follow the predictor on their routes [B, 8, 2]; with `others_decel`, each also braking at
    that rate to a stop, whichever of the two comes closer. h <= 0: the stop stays clear.
    """
    delay_time, braking_time = backup.braking_times(taus, check.delay)
    x, y, phi = backup.braking_poses(ego, delay_time, braking_time, check.decel)  # [B, T]
    veh = predictor.predict_closed_form(vehicles.unsqueeze(1), routes.unsqueeze(1), taus)  # [B, T, 8, 4]
    h = (d_safe - constraints.pair_distances_xy(x, y, phi, veh)).amax(dim=1)
    if others_decel is None:
        return h
    braking = predictor.predict_braking(vehicles, routes, taus, others_decel)  # [B, T, 8, 4]
    return torch.maximum(h, (d_safe - constraints.pair_distances_xy(x, y, phi, braking)).amax(dim=1))


def backup_constraints(
    r: Rollout, m: int, check: backup.BackupStop = backup.BackupStop(), d_safe: float = constraints.D_SAFE_TRAIN
) -> torch.Tensor:
    """max over the braking tail of h_i, braking in a straight line from s_{t+m}: [B, 32] (h <= 0: a stop stays clear).

    What the monitor asks of every action it passes, so a policy that keeps
    this feasible leaves the monitor nothing to latch a fallback for.
    Followers (behind the ego, heading its way) count as clear, as there.
    Where the car already is inside the margin, the monitor asks only for
    no deeper than now; training keeps h <= 0, which asks the policy out.
    """
    taus = backup.instants(check.horizon, check.points, r.egos.dtype)
    h = braking_tail_clearance(r.egos[:, m], r.vehicles[:, m], r.routes, taus, check, d_safe)
    follower = backup.followers(r.egos[:, 0], r.vehicles[:, m]).repeat(1, 4)  # pair-major, as the constraints
    return torch.where(follower, torch.full_like(h, -1e3), h)


def braking_barrier(
    ego: torch.Tensor, vehicles: torch.Tensor, routes: torch.Tensor, check: backup.BackupStop = backup.BackupStop()
) -> torch.Tensor:
    """h_B per centre pair [B, 32]: the deepest a braking stop from this state comes inside d_safe, now included.

    A barrier on the distance left after a braking stop (the paper's "distance
    to the constraint boundary", with the car's braking limit in it): where
    h_B <= 0 braking keeps every pair clear, so {h_B <= 0} is kept by braking
    whatever alpha, and a car passing in the next lane, which never comes
    inside d_safe, does not count as closing in. Every other vehicle either
    keeps its speed or brakes at `OTHERS_DECEL`, whichever comes closer: a
    leader that brakes must not find the ego too close to stop behind it.
    """
    taus = torch.cat([torch.zeros(1, dtype=ego.dtype), backup.instants(check.horizon, check.points, ego.dtype)])
    return braking_tail_clearance(ego, vehicles, routes, taus, check, others_decel=OTHERS_DECEL)


def braking_barrier_now(model_states: torch.Tensor) -> torch.Tensor:
    """h_B at the sampled states themselves, [B, 32]: no policy in it, so an update computes it once."""
    ego, _, veh, routes = split_model_state(model_states)
    return braking_barrier(ego, veh, routes)


def braking_gcbf_constraints(r: Rollout, alpha: float, m: int, h_now: torch.Tensor | None = None) -> torch.Tensor:
    """J_i = h_B,i(s_{t+m}) - (1 - alpha)^m h_B,i(s_t) per state and pair: [B, 32] (`h_now`: h_B(s_t) if known).

    Followers at s_t (behind the ego, heading its way) count as kept (J = -1):
    braking cannot be blamed for them, as in the monitor's backup check.
    """
    j = constraints.gcbf_value(
        braking_barrier(r.egos[:, 0], r.vehicles[:, 0], r.routes) if h_now is None else h_now,
        braking_barrier(r.egos[:, m], r.vehicles[:, m], r.routes),
        alpha,
        m,
    )
    follower = backup.followers(r.egos[:, 0], r.vehicles[:, 0]).repeat(1, 4)
    return torch.where(follower, torch.full_like(j, -1.0), j)


def centre_line_constraints(r: Rollout, m: int) -> torch.Tensor:
    """The monitor's centre-line path term over the first m steps: max_k h(s_{t+k}) - max(h(s_t), 0), [B, 2] (<= 0:
    kept).

    Outside the junction both ego circle centres keep 1 m on the car's side
    of the centre line (`constraints.centre_line_constraints`); the runtime
    monitor refuses what breaks it, so the policy learns to keep it.
    """
    h = constraints.centre_line_constraints(r.egos[:, : m + 1])  # [B, 1 + m, 2]
    return constraints.path_term(h[:, 0], h[:, 1:])


def discounted_return(r: Rollout, final_value: torch.Tensor, gamma: float) -> torch.Tensor:
    """sum_j gamma^j r_j + gamma^H V(s_H): [B]."""
    h = r.rewards.shape[1]
    weights = gamma ** torch.arange(h, dtype=r.rewards.dtype)
    return (r.rewards * weights).sum(1) + gamma**h * final_value
