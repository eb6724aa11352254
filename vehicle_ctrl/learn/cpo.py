"""CPO (Achiam et al. 2017), the model-free baseline: GAE for return and cost, value and cost critics.

Surrogates: loss = -E[ratio A], cost = E[ratio A_c] (A normalised, A_c
mean-centred, as the reference implementations). Constraint value
c = (mean episode cost - cost_limit) / episode length (safety-starter's
rescale, so c and the per-step surrogate share units).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .networks import GaussianPolicy, mlp
from .update import TrustRegionConfig, constrained_update


@dataclass(frozen=True)
class CpoConfig:
    """The paper gives CPO no settings of its own: these are safety-starter-agents' (its CPO baseline's repository)
    where they exist; the batch per update is `train.STEPS_PER_ITER`."""

    cost_limit: float = 2.0  # violating steps per episode (ours: the paper gives none)
    gamma: float = 0.99
    lam: float = 0.97  # GAE of return and cost (safety-starter-agents' lam and cost_lam)
    critic_lr_start: float = 1e-3  # safety-starter-agents' vf_lr, held over the run
    critic_lr_end: float = 1e-3
    critic_epochs: int = 80  # critic steps per update (safety-starter-agents' vf_iters)
    critic_batch: int = 0  # states per critic step; 0: the whole batch, as safety-starter-agents
    episode_length: float = 200.0


def gae(rewards, values, next_values, dones, terminated, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns over (T, N); bootstraps through time limits, not through terminations."""
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in reversed(range(T)):
        nonterminal = 1.0 - terminated[t]
        delta = rewards[t] + gamma * next_values[t] * nonterminal - values[t]
        running = delta + gamma * lam * (1.0 - dones[t]) * running
        adv[t] = running
    return adv, adv + values


class CpoLearner:
    def __init__(self, cfg: CpoConfig, tr_cfg: TrustRegionConfig, seed: int) -> None:
        torch.manual_seed(seed)
        self.cfg, self.tr_cfg = cfg, tr_cfg
        self.policy = GaussianPolicy()
        self.critic = mlp(41, 1)
        self.cost_critic = mlp(41, 1)
        params = list(self.critic.parameters()) + list(self.cost_critic.parameters())
        self.critic_opt = torch.optim.Adam(params, lr=cfg.critic_lr_start)
        self.last_ep_cost = 0.0

    def update(self, batch, progress: float, ep_cost: float | None = None) -> dict:
        cfg = self.cfg
        T, N = batch.rewards.shape
        obs, act, logp_old = batch.flat("obs"), batch.flat("actions"), batch.flat("logp")
        with torch.no_grad():
            v = self.critic(obs).squeeze(-1).reshape(T, N)
            vn = self.critic(batch.flat("next_obs")).squeeze(-1).reshape(T, N)
            vc = self.cost_critic(obs).squeeze(-1).reshape(T, N)
            vcn = self.cost_critic(batch.flat("next_obs")).squeeze(-1).reshape(T, N)
        adv, ret = gae(batch.rewards, v, vn, batch.dones, batch.terminated, cfg.gamma, cfg.lam)
        cadv, cret = gae(batch.costs, vc, vcn, batch.dones, batch.terminated, cfg.gamma, cfg.lam)
        adv = adv.reshape(-1)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        cadv = cadv.reshape(-1) - cadv.mean()
        if ep_cost is not None:
            self.last_ep_cost = ep_cost
        c = (self.last_ep_cost - cfg.cost_limit) / cfg.episode_length
        with torch.no_grad():
            surr_cost_old = float((torch.exp(self.policy.log_prob(obs, act) - logp_old) * cadv).mean())

        def evaluate() -> tuple[torch.Tensor, torch.Tensor]:
            ratio = torch.exp(self.policy.log_prob(obs, act) - logp_old)
            return -(ratio * adv).mean(), c + (ratio * cadv).mean() - surr_cost_old

        log = constrained_update(self.policy, obs, evaluate, self.tr_cfg)
        lr = cfg.critic_lr_start + (cfg.critic_lr_end - cfg.critic_lr_start) * min(max(progress, 0.0), 1.0)
        critic_loss = self._fit(obs, ret.reshape(-1), cret.reshape(-1), lr)
        return {**log, "cost_limit": cfg.cost_limit, "critic_loss": critic_loss, "critic_lr": lr}

    def _fit(self, obs: torch.Tensor, ret: torch.Tensor, cret: torch.Tensor, lr: float) -> float:
        for group in self.critic_opt.param_groups:
            group["lr"] = lr
        n, loss = obs.shape[0], torch.tensor(0.0)
        size = self.cfg.critic_batch or n
        for _ in range(self.cfg.critic_epochs):
            perm = torch.randperm(n)
            for i in range(0, n, size):
                idx = perm[i : i + size]
                loss = (self.critic(obs[idx]).squeeze(-1) - ret[idx]).pow(2).mean() + (
                    self.cost_critic(obs[idx]).squeeze(-1) - cret[idx]
                ).pow(2).mean()
                self.critic_opt.zero_grad()
                loss.backward()
                self.critic_opt.step()
        return float(loss.detach())

    def state_dict(self) -> dict:
        return {
            "policy": self.policy.state_dict(),
            "critic": self.critic.state_dict(),
            "cost_critic": self.cost_critic.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "last_ep_cost": self.last_ep_cost,
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.cost_critic.load_state_dict(state["cost_critic"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.last_ep_cost = state["last_ep_cost"]
