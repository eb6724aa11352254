"""Trajectory sampling from the vectorised environment with the Gaussian policy.

Fills preallocated (steps, envs) buffers (CleanRL style) and keeps episode
statistics: return, cost (violating steps), violation distance, outcome.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import torch

from .env import MODEL_STATE_DIM
from .networks import GaussianPolicy


@dataclass
class Batch:
    obs: torch.Tensor  # [T, N, 41]
    actions: torch.Tensor  # [T, N, 2]
    logp: torch.Tensor  # [T, N]
    rewards: torch.Tensor  # [T, N]
    costs: torch.Tensor  # [T, N]
    dones: torch.Tensor  # [T, N]: the episode ended after this step (terminated or truncated)
    terminated: torch.Tensor  # [T, N]: ended for a reason other than the time limit
    model_states: torch.Tensor  # [T, N, 55]
    next_obs: torch.Tensor  # [T, N, 41]: the observation after each step (before an auto-reset)

    def flat(self, name: str) -> torch.Tensor:
        t = getattr(self, name)
        return t.reshape(-1, *t.shape[2:])


@dataclass
class EpisodeStats:
    returns: list[float] = field(default_factory=list)
    costs: list[float] = field(default_factory=list)
    violations: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    outcomes: Counter = field(default_factory=Counter)

    def summary(self) -> dict:
        n = len(self.returns)
        if n == 0:
            return {"episodes": 0}
        return {
            "episodes": n, "ep_return": float(np.mean(self.returns)), "ep_cost": float(np.mean(self.costs)),
            "ep_violation": float(np.mean(self.violations)), "ep_length": float(np.mean(self.lengths)),
            "collision_rate": self.outcomes["collision"] / n, "success_rate": self.outcomes["reached"] / n,
            "left_road_rate": self.outcomes["left_road"] / n,
        }


class Sampler:
    def __init__(self, envs, seed: int) -> None:
        self.envs = envs
        self.n = envs.num_envs
        obs, info = envs.reset(seed=seed)
        self.obs = obs
        self.model_state = np.stack(info["model_state"]).astype(np.float32)
        self.ep_ret = np.zeros(self.n)
        self.ep_cost = np.zeros(self.n)
        self.ep_viol = np.zeros(self.n)
        self.ep_len = np.zeros(self.n, dtype=int)
        self.total_steps = 0

    @torch.no_grad()
    def collect(self, policy: GaussianPolicy, steps: int) -> tuple[Batch, EpisodeStats]:
        T, N = steps, self.n
        buf = {k: np.zeros((T, N) + shape, dtype=np.float32) for k, shape in
               (("obs", (41,)), ("actions", (2,)), ("logp", ()), ("rewards", ()), ("costs", ()), ("dones", ()),
                ("terminated", ()), ("model_states", (MODEL_STATE_DIM,)), ("next_obs", (41,)))}
        stats = EpisodeStats()
        for t in range(T):
            obs_t = torch.from_numpy(self.obs)
            dist = policy.distribution(obs_t)
            act = dist.sample()
            buf["obs"][t], buf["actions"][t] = self.obs, act.numpy()
            buf["logp"][t] = dist.log_prob(act).sum(-1).numpy()
            buf["model_states"][t] = self.model_state
            obs, reward, term, trunc, info = self.envs.step(act.clamp(-1, 1).numpy())
            done = term | trunc
            # Same-step autoreset: for finished envs, obs/info already belong to the next episode
            # and the last step's observation and info are under final_obs / final_info.
            final = info.get("final_info", {})
            cost = np.where(done, final.get("cost", np.zeros(N)), info.get("cost", np.zeros(N))).astype(np.float64)
            viol = np.where(done, final.get("violation", np.zeros(N)), info.get("violation", np.zeros(N))).astype(np.float64)
            buf["rewards"][t], buf["costs"][t] = reward, cost
            buf["dones"][t], buf["terminated"][t] = done, term
            buf["next_obs"][t] = obs
            for i in np.flatnonzero(done):
                buf["next_obs"][t, i] = info["final_obs"][i]
            self.ep_ret += reward
            self.ep_cost += cost
            self.ep_viol += viol
            self.ep_len += 1
            for i in np.flatnonzero(done):
                stats.returns.append(float(self.ep_ret[i]))
                stats.costs.append(float(self.ep_cost[i]))
                stats.violations.append(float(self.ep_viol[i]))
                stats.lengths.append(int(self.ep_len[i]))
                stats.outcomes[final["outcome"][i]] += 1
                self.ep_ret[i] = self.ep_cost[i] = self.ep_viol[i] = 0.0
                self.ep_len[i] = 0
            self.obs = obs
            self.model_state = np.stack(info["model_state"]).astype(np.float32)
        self.total_steps += T * N
        return Batch(**{k: torch.from_numpy(v) for k, v in buf.items()}), stats
