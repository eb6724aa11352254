"""Trajectory batches for the learners: (steps, envs) arrays from the rollout workers, and episode statistics.

Statistics per ended episode: return, cost (violating steps), the paper's
violation distance, outcome.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import torch

from .networks import GaussianPolicy
from .rollout import RolloutWorkers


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
    interventions: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    outcomes: Counter = field(default_factory=Counter)

    def summary(self) -> dict:
        n = len(self.returns)
        if n == 0:
            return {"episodes": 0}
        return {
            "episodes": n,
            "ep_return": float(np.mean(self.returns)),
            "ep_cost": float(np.mean(self.costs)),
            "ep_violation": float(np.mean(self.violations)),
            "ep_length": float(np.mean(self.lengths)),
            "collision_rate": self.outcomes["collision"] / n,
            "success_rate": self.outcomes["reached"] / n,
            "left_road_rate": self.outcomes["left_road"] / n,
            "monitor_fallback_rate": self.outcomes["monitor_fallback"] / n,
            "ep_interventions": float(np.mean(self.interventions)),
        }


class Sampler:
    """Segments from the rollout workers as one Batch, with the statistics of the episodes that ended in them."""

    def __init__(self, workers: RolloutWorkers) -> None:
        self.workers = workers

    def collect(self, policy: GaussianPolicy, steps: int) -> tuple[Batch, EpisodeStats]:
        self.start(policy, steps)
        return self.finish()

    def start(self, policy: GaussianPolicy, steps: int) -> None:
        """Set the workers sampling with the policy as it is now; `finish` waits for the batch."""
        self.workers.request(policy, steps)

    def finish(self) -> tuple[Batch, EpisodeStats]:
        buf, episodes = self.workers.gather()
        stats = EpisodeStats()
        for e in episodes:
            stats.returns.append(e.ret)
            stats.costs.append(e.cost)
            stats.violations.append(e.violation)
            stats.interventions.append(e.interventions)
            stats.lengths.append(e.length)
            stats.outcomes[e.outcome] += 1
        return Batch(**{k: torch.from_numpy(v) for k, v in buf.items()}), stats
