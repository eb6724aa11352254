"""GCBF-MBPO (the paper's Algorithm 1), adaptive-alpha GCBF-MBPO (Algorithm 2) and the MBPO baseline.

Per iteration, from the sampled states s_t:
  objective  G = sum_{j<m} gamma^j r(s_j, pi(s_j)) + gamma^m V(s_m), on an m-step
             rollout of the differentiable core model (loss = -mean G);
  constraint gcbf / ada-gcbf: J_i = h_i(s_{t+m}) - (1 - alpha)^m h_i(s_t);
             mbpo: J_i = max_{k=1..10} h_i(s_{t+k}) (pointwise on a 10-step rollout);
             aggregated to one constraint c = mean_t [max_i J_i]^+ - tolerance
             (<= 0 feasible), so violating states drive b = grad c;
  step       the constrained trust-region step (CPO case analysis, recovery when
             infeasible, backtracking line search);
  critic     V regressed on discounted returns, learning rate annealed 8e-5 -> 8e-6.
Adaptive alpha: xi = mean_t sum_i [J_i]^+; if xi > xi_c: alpha <- alpha + beta xi.
`backup_check` (ours, `--backup-check`) adds the runtime monitor's backup-stop
clearance to the J_i: from s_{t+m} a straight-line stop must stay clear of
every vehicle, as the monitor asks of every action it passes.
`centre_line` (ours, `--centre-line`) adds the monitor's centre-line term:
outside the junction the car keeps to its side of the road.
The objective is the same m-step return for all three, so the comparison
isolates the constraint.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from . import model
from .networks import GaussianPolicy, mlp
from .update import TrustRegionConfig, constrained_update


@dataclass(frozen=True)
class ModelBasedConfig:
    variant: str = "gcbf"  # gcbf | ada-gcbf | mbpo
    alpha: float = 0.3  # paper (ada-gcbf starts at alpha_init)
    m: int = 3  # paper: relative degree used for the GCBF
    alpha_init: float = 0.1  # paper (adaptive)
    xi_tolerance: float = 0.3  # paper (adaptive)
    alpha_lr: float = 1e-3  # paper (adaptive)
    mbpo_horizon: int = 10  # paper
    gamma: float = 0.99
    constraint_tolerance: float = 0.05  # ours: d in c = mean [max_i J_i]^+ - d
    critic_lr_start: float = 8e-5  # paper
    critic_lr_end: float = 8e-6  # paper
    critic_epochs: int = 20
    critic_batch: int = 256
    backup_check: bool = False  # ours: also J = the monitor's backup-stop clearance from s_{t+m} (model.backup_constraints)
    centre_line: bool = False  # ours: also J = the monitor's centre-line path term over the m steps (model.centre_line_constraints)

    def __post_init__(self) -> None:
        if self.variant not in ("gcbf", "ada-gcbf", "mbpo"):
            raise ValueError(f"variant must be gcbf, ada-gcbf or mbpo, got {self.variant!r}")
        if not 0.0 <= self.constraint_tolerance < 10.0:
            raise ValueError(f"constraint_tolerance must be in [0, 10), got {self.constraint_tolerance}")


def adapt_alpha(alpha: float, xi: float, xi_tolerance: float, rate: float) -> float:
    """Algorithm 2: if the predicted violation xi exceeds its tolerance, alpha <- alpha + rate * xi (kept <= 1)."""
    return min(1.0, alpha + rate * xi) if xi > xi_tolerance else alpha


def fit_critic(critic: torch.nn.Module, opt: torch.optim.Optimizer, obs: torch.Tensor, targets: torch.Tensor, epochs: int, batch: int, lr: float) -> float:
    for group in opt.param_groups:
        group["lr"] = lr
    loss = torch.tensor(0.0)
    n = obs.shape[0]
    for _ in range(epochs):
        perm = torch.randperm(n)
        for i in range(0, n, batch):
            idx = perm[i : i + batch]
            loss = (critic(obs[idx]).squeeze(-1) - targets[idx]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return float(loss.detach())


def returns_to_go(rewards: torch.Tensor, dones: torch.Tensor, terminated: torch.Tensor, bootstrap: torch.Tensor, gamma: float) -> torch.Tensor:
    """Discounted returns per (T, N), bootstrapped with V(next obs) at time limits and at the batch end."""
    T = rewards.shape[0]
    out = torch.zeros_like(rewards)
    running = bootstrap[-1]
    for t in reversed(range(T)):
        cut = dones[t] > 0
        nxt = torch.where(cut, torch.where(terminated[t] > 0, torch.zeros_like(running), bootstrap[t]), running)
        running = rewards[t] + gamma * nxt
        out[t] = running
    return out


# The update log of an iteration that held the policy (critic warm-up): case -1, no step taken.
HELD_POLICY_LOG = {"case": -1, "accepted": False, "step_fraction": 0.0, "kl": 0.0}


class ModelBasedLearner:
    def __init__(self, cfg: ModelBasedConfig, tr_cfg: TrustRegionConfig, seed: int) -> None:
        torch.manual_seed(seed)
        self.cfg, self.tr_cfg = cfg, tr_cfg
        self.policy = GaussianPolicy()
        self.critic = mlp(41, 1)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr_start)
        self.alpha = cfg.alpha_init if cfg.variant == "ada-gcbf" else cfg.alpha

    @property
    def horizon(self) -> int:
        return self.cfg.mbpo_horizon if self.cfg.variant == "mbpo" else self.cfg.m

    def _rollout(self, ms: torch.Tensor) -> model.Rollout:
        return model.rollout(self.policy.mean, ms, self.horizon)

    def _constraint(self, r: model.Rollout) -> torch.Tensor:
        j = model.pointwise_constraints(r) if self.cfg.variant == "mbpo" else model.gcbf_constraints(r, self.alpha, self.cfg.m)
        if self.cfg.backup_check:
            j = torch.cat([j, model.backup_constraints(r, self.cfg.m)], dim=-1)
        if self.cfg.centre_line:
            j = torch.cat([j, model.centre_line_constraints(r, self.cfg.m)], dim=-1)
        return j

    def _objective(self, r: model.Rollout) -> torch.Tensor:
        """m-step model return plus the discounted critic value at s_m (mbpo's longer rollout is cut at m)."""
        m = self.cfg.m
        final_obs = r.final_obs if r.rewards.shape[1] == m else r.observation_at(m)
        head = model.Rollout(r.rewards[:, :m], r.egos[:, : m + 1], r.vehicles[:, : m + 1], final_obs, r.path, r.routes)
        return model.discounted_return(head, self.critic(final_obs).squeeze(-1), self.cfg.gamma)

    def update(self, batch, progress: float, actor: bool = True) -> dict:
        """One iteration: the constrained policy step (unless `actor` is False: critic warm-up), then the critic."""
        cfg = self.cfg
        ms = batch.flat("model_states")
        obs = batch.flat("obs")
        log = HELD_POLICY_LOG
        if actor:
            for p in self.critic.parameters():
                p.requires_grad_(False)

            def evaluate() -> tuple[torch.Tensor, torch.Tensor]:
                r = self._rollout(ms)
                j = self._constraint(r)
                return -self._objective(r).mean(), torch.relu(j.amax(dim=-1)).mean() - cfg.constraint_tolerance

            log = constrained_update(self.policy, obs, evaluate, self.tr_cfg)
            for p in self.critic.parameters():
                p.requires_grad_(True)
        with torch.no_grad():
            j = self._constraint(self._rollout(ms))
            xi = float(torch.relu(j).sum(-1).mean())
            violating = float((j.amax(-1) > 0).float().mean())
        if cfg.variant == "ada-gcbf":
            self.alpha = adapt_alpha(self.alpha, xi, cfg.xi_tolerance, cfg.alpha_lr)
        # Critic on discounted returns of the sampled trajectories.
        with torch.no_grad():
            T, N = batch.rewards.shape
            bootstrap = self.critic(batch.flat("next_obs")).squeeze(-1).reshape(T, N)
            targets = returns_to_go(batch.rewards, batch.dones, batch.terminated, bootstrap, cfg.gamma).reshape(-1)
        lr = cfg.critic_lr_start + (cfg.critic_lr_end - cfg.critic_lr_start) * min(max(progress, 0.0), 1.0)
        critic_loss = fit_critic(self.critic, self.critic_opt, obs, targets, cfg.critic_epochs, cfg.critic_batch, lr)
        return {**log, "alpha": self.alpha, "xi": xi, "violating_states": violating, "critic_loss": critic_loss, "critic_lr": lr}

    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "critic": self.critic.state_dict(), "critic_opt": self.critic_opt.state_dict(), "alpha": self.alpha}

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha = state["alpha"]
