"""GCBF-MBPO (the paper's Algorithm 1), adaptive-alpha GCBF-MBPO (Algorithm 2) and the MBPO baseline.

Per iteration, from the sampled states s_t:
  objective  G = sum_{j<m} gamma^j r(s_{j+1}, pi(s_j)) + gamma^m V(s_m), on an m-step
             rollout of the differentiable core model (loss = -mean G);
  constraint gcbf / ada-gcbf: J_i = h_i(s_{t+m}) - (1 - alpha)^m h_i(s_t);
             mbpo: J_i = max_{k=1..10} h_i(s_{t+k}) (pointwise on a 10-step rollout);
             one constraint per group of J_i (vehicles, road, and the optional
             backup and centre-line terms): c_k = mean_t [max_{i in k} J_i]^+ - d,
             so a state that violates any J_i of a group counts in full;
  step       the paper's dual over the K constraints (trust_region.multi_constraint_step),
             recovery when no step in the trust region meets them all, backtracking;
             a violated c_k is asked to fall by `violation_share` of what a recovery
             step would take off it (update.constrained_update), not to 0 at once;
  critic     V(s_t) regressed on the model return G of the updated policy (the paper's
             critic update; `critic_target = "returns"`: on sampled discounted returns),
             learning rate annealed 8e-5 -> 8e-6.
Exploration: the rollouts use the policy mean, so no update moves log_std; it
follows `log_std` (start, end), linear in training progress, and is logged.
Adaptive alpha: xi = mean_t sum_i [J_i]^+; if xi > xi_c: alpha <- alpha + beta xi.
`backup_check` (ours, `--backup-check`) adds the runtime monitor's backup-stop
clearance to the J_i: from s_{t+m} a straight-line stop must stay clear of
every vehicle, as the monitor asks of every action it passes.
`centre_line` (ours, `--centre-line`) adds the monitor's centre-line term:
outside the junction the car keeps to its side of the road.
`feasibility_floor` (ours, `--feasibility-floor`): a state counts only with
the violation some action could avoid. Per state and group, the floor is the
least [max_{i in k} J_i]^+ of nine constant actions held over the m steps
(steering -0.2/0/0.2 rad x -4/0/+2 m/s^2, the monitor's kind of grid), and
c_k = mean_t [[max_{i in k} J_i]^+ - floor_k]^+: a violation out of every
action's reach no longer asks every update for more braking everywhere.
`vehicle_barrier = "braking"` (ours, `--vehicle-barrier braking`): the vehicle
J_i are the GCBF condition on h_B, the deepest a straight-line braking stop
from the state comes inside d_safe (`model.braking_barrier`), instead of on
the centre distance itself.
`constraint_memory` (ours, `--constraint-memory N`): the constraints and the
trust region also cover the latest N sampled states that still violated them
after their update (`ViolationMemory`); the return stays the batch's.
`return_horizon` (ours, `--return-horizon H`): the objective (and the critic's
target) is the H-step model return plus gamma^H V(s_H) instead of the m-step
one; the constraints stay on the first m steps of the same rollout.
`thinned_share` (ours, `--thinned-share S`): a share S of the sampled states
also enters the update as a copy with a random part of its traffic removed
(`thinning.thinned`), in the return, the constraints, the trust region and
the critic alike: the light and empty roads the dense samples rarely show.
The objective is the same return for all three, so the comparison
isolates the constraint. Where and why this departs from the paper:
docs/decisions/gcbf-update.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..core.observation import OBS_DIM
from . import model, thinning
from .env import MODEL_STATE_DIM
from .networks import GaussianPolicy, mlp
from .update import TrustRegionConfig, constrained_update


@dataclass(frozen=True)
class ModelBasedConfig:
    variant: str = "gcbf"  # gcbf | ada-gcbf | mbpo
    # Paper: 0.3, which lets a car at 8 m/s close to 1.7 m on a slow leader (docs/decisions/gcbf-update.md)
    alpha: float = 0.1
    m: int = 3  # paper: relative degree used for the GCBF
    alpha_init: float = 0.1  # paper (adaptive)
    xi_tolerance: float = 0.3  # paper (adaptive)
    alpha_lr: float = 1e-3  # paper (adaptive)
    mbpo_horizon: int = 10  # paper
    gamma: float = 0.99
    constraint_tolerance: float = 0.0  # d in c_k = mean [max_{i in k} J_i]^+ - d (the paper: none)
    # A violated c_k must fall by this share of a recovery step's decrease (ours; 1: the paper)
    violation_share: float = 0.5
    critic_lr_start: float = 8e-5  # paper
    critic_lr_end: float = 8e-6  # paper
    critic_target: str = "model"  # model: the paper's G | returns: sampled discounted returns
    log_std: tuple[float, float] = (
        -1.0,
        -2.0,
    )  # exploration noise, start -> end of training (ours: the paper gives none)
    critic_epochs: int = 20
    critic_batch: int = 256
    # Ours: also J = the monitor's backup-stop clearance from s_{t+m} (model.backup_constraints)
    backup_check: bool = False
    # Ours: also J = the monitor's centre-line path term over the m steps (model.centre_line_constraints)
    centre_line: bool = False
    # Ours: count only the violation beyond the least that a constant candidate action gets
    feasibility_floor: bool = False
    # distance: the paper's h = d_safe - centre distance | braking: h_B, what a braking stop leaves (ours)
    vehicle_barrier: str = "distance"
    # Ours: the constraints also over this many of the latest sampled states that violated them (0: off)
    constraint_memory: int = 0
    # Steps of model return in the objective before the critic takes over (the paper: m, 0.3 s; ours: more)
    return_horizon: int = 3
    # Ours: this share of the sampled states also enters each update with part of its traffic removed
    thinned_share: float = 0.0

    def __post_init__(self) -> None:
        if self.variant not in ("gcbf", "ada-gcbf", "mbpo"):
            raise ValueError(f"variant must be gcbf, ada-gcbf or mbpo, got {self.variant!r}")
        if self.critic_target not in ("model", "returns"):
            raise ValueError(f"critic_target must be model or returns, got {self.critic_target!r}")
        if not all(-5.0 <= x <= 1.0 for x in self.log_std):
            raise ValueError(f"log_std must lie in [-5, 1], got {self.log_std}")
        if not 0.0 < self.violation_share <= 1.0:
            raise ValueError(f"violation_share must be in (0, 1], got {self.violation_share}")
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if self.vehicle_barrier not in ("distance", "braking"):
            raise ValueError(f"vehicle_barrier must be distance or braking, got {self.vehicle_barrier!r}")
        if self.vehicle_barrier == "braking" and self.variant == "mbpo":
            raise ValueError("vehicle_barrier braking is a GCBF barrier: it needs gcbf or ada-gcbf, not mbpo")
        if not 0 <= self.constraint_memory <= 100_000:
            raise ValueError(f"constraint_memory must be 0 to 100000 states, got {self.constraint_memory}")
        if self.constraint_memory and self.variant == "mbpo":
            raise ValueError("constraint_memory keeps GCBF violations: it needs gcbf or ada-gcbf, not mbpo")
        if not 0.0 <= self.thinned_share <= 1.0:
            raise ValueError(f"thinned_share must be in [0, 1], got {self.thinned_share}")
        if self.thinned_share and self.critic_target != "model":
            raise ValueError("thinned_share needs critic_target model: a thinned copy has no sampled return")
        if not 1 <= self.return_horizon <= 50:
            raise ValueError(f"return_horizon must be 1 to 50 steps, got {self.return_horizon}")
        if not 0.0 <= self.constraint_tolerance < 10.0:
            raise ValueError(f"constraint_tolerance must be in [0, 10), got {self.constraint_tolerance}")


def adapt_alpha(alpha: float, xi: float, xi_tolerance: float, rate: float) -> float:
    """Algorithm 2: if the predicted violation xi exceeds its tolerance, alpha <- alpha + rate * xi (kept <= 1)."""
    return min(1.0, alpha + rate * xi) if xi > xi_tolerance else alpha


def fit_critic(
    critic: torch.nn.Module,
    opt: torch.optim.Optimizer,
    obs: torch.Tensor,
    targets: torch.Tensor,
    epochs: int,
    batch: int,
    lr: float,
) -> float:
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


def returns_to_go(
    rewards: torch.Tensor, dones: torch.Tensor, terminated: torch.Tensor, bootstrap: torch.Tensor, gamma: float
) -> torch.Tensor:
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


# Constant candidate actions for the feasibility floor, normalised: steering +-0.2 rad and 0, acceleration -4, 0, +2
# m/s^2.
FLOOR_CANDIDATES = torch.tensor([[s, a] for s in (-0.5, 0.0, 0.5) for a in (-1.0, 1.0 / 3.0, 1.0)])

# The update log of an iteration that held the policy (critic warm-up): case -1, no step taken.
HELD_POLICY_LOG = {"case": -1, "accepted": False, "step_fraction": 0.0, "kl": 0.0}


def exploration_log_std(bounds: tuple[float, float], progress: float) -> float:
    """log_std at this share of training: linear from bounds[0] to bounds[1]."""
    start, end = bounds
    return start + (end - start) * min(max(progress, 0.0), 1.0)


class ViolationMemory:
    """The latest sampled states that violated a constraint after their update, first in, first out.

    One batch holds a few episodes, so a step that fixes a dangerous state
    has moved on to other states by the next batch; kept here, the states stay
    in every later step's constraints (not its return) until newer ones push
    them out.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.model_states = torch.zeros(0, MODEL_STATE_DIM)
        self.obs = torch.zeros(0, OBS_DIM)

    def __len__(self) -> int:
        return len(self.model_states)

    def add(self, model_states: torch.Tensor, obs: torch.Tensor) -> None:
        self.model_states = torch.cat([self.model_states, model_states])[-self.capacity :]
        self.obs = torch.cat([self.obs, obs])[-self.capacity :]

    def state_dict(self) -> dict:
        return {"model_states": self.model_states, "obs": self.obs}

    def load_state_dict(self, state: dict) -> None:
        self.model_states, self.obs = state["model_states"], state["obs"]


class ModelBasedLearner:
    def __init__(self, cfg: ModelBasedConfig, tr_cfg: TrustRegionConfig, seed: int) -> None:
        torch.manual_seed(seed)
        self.cfg, self.tr_cfg = cfg, tr_cfg
        self.policy = GaussianPolicy(log_std=cfg.log_std[0])
        self.policy.log_std.requires_grad_(False)  # scheduled, not learned: no model gradient reaches it
        self.critic = mlp(41, 1)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr_start)
        self.alpha = cfg.alpha_init if cfg.variant == "ada-gcbf" else cfg.alpha
        self.memory = ViolationMemory(cfg.constraint_memory)
        self.generator = torch.Generator().manual_seed(seed)  # which states are thinned, and how

    @property
    def horizon(self) -> int:
        """Steps the constraints need."""
        return self.cfg.mbpo_horizon if self.cfg.variant == "mbpo" else self.cfg.m

    @property
    def rollout_horizon(self) -> int:
        """Steps a policy rollout takes: enough for the constraints and for the return."""
        return max(self.horizon, self.cfg.return_horizon)

    @property
    def constraint_groups(self) -> tuple[str, ...]:
        """The names of the K constraints of the step, in order."""
        return ("vehicles", "road") + ("backup",) * self.cfg.backup_check + ("centre_line",) * self.cfg.centre_line

    def _rollout(self, ms: torch.Tensor) -> model.Rollout:
        return model.rollout(self.policy.mean, ms, self.rollout_horizon)

    def _constraint_terms(self, r: model.Rollout, h_now: torch.Tensor | None = None) -> list[torch.Tensor]:
        """J per state for each group of `constraint_groups`: [B, n_k] each (`h_now`: the braking barrier at s_t)."""
        j = (
            model.pointwise_constraints(r)
            if self.cfg.variant == "mbpo"
            else model.gcbf_constraints(r, self.alpha, self.cfg.m)
        )
        vehicles = (
            model.braking_gcbf_constraints(r, self.alpha, self.cfg.m, h_now)
            if self.cfg.vehicle_barrier == "braking"
            else j[:, : model.N_VEHICLE_CONSTRAINTS]
        )
        terms = [vehicles, j[:, model.N_VEHICLE_CONSTRAINTS :]]
        if self.cfg.backup_check:
            terms.append(model.backup_constraints(r, self.cfg.m))
        if self.cfg.centre_line:
            terms.append(model.centre_line_constraints(r, self.cfg.m))
        return terms

    def _worst(self, r: model.Rollout, h_now: torch.Tensor | None = None) -> torch.Tensor:
        """[max_{i in k} J_i]^+ per state and group: [B, K]."""
        return torch.stack([torch.relu(t.amax(dim=-1)) for t in self._constraint_terms(r, h_now)], dim=-1)

    def _barrier_now(self, ms: torch.Tensor) -> torch.Tensor | None:
        with torch.no_grad():
            return model.braking_barrier_now(ms) if self.cfg.vehicle_barrier == "braking" else None

    @torch.no_grad()
    def feasibility_floor(self, ms: torch.Tensor, h_now: torch.Tensor | None = None) -> torch.Tensor:
        """The least [max_{i in k} J_i]^+ any constant candidate action reaches, per state and group: [B, K]."""
        n, b = len(FLOOR_CANDIDATES), ms.shape[0]
        held = model.held_rollout(FLOOR_CANDIDATES.repeat_interleave(b, dim=0), ms.repeat(n, 1), self.horizon)
        h_held = None if h_now is None else h_now.repeat(n, 1)
        return self._worst(held, h_held).reshape(n, b, -1).amin(dim=0)  # candidate-major rows: [n, B, K] -> [B, K]

    def _constraints(
        self, r: model.Rollout, floor: torch.Tensor | None = None, h_now: torch.Tensor | None = None
    ) -> torch.Tensor:
        """c_k = mean over states of [max_{i in k} J_i]^+ (less the floor, with one) - d: [K]."""
        worst = self._worst(r, h_now)
        excess = worst if floor is None else torch.relu(worst - floor)
        return excess.mean(dim=0) - self.cfg.constraint_tolerance

    def _objective(self, r: model.Rollout) -> torch.Tensor:
        """H-step model return plus the discounted critic value at s_H (a longer rollout is cut at H)."""
        h = self.cfg.return_horizon
        final_obs = r.final_obs if r.rewards.shape[1] == h else r.observation_at(h)
        head = model.Rollout(r.rewards[:, :h], r.egos[:, : h + 1], r.vehicles[:, : h + 1], final_obs, r.path, r.routes)
        return model.discounted_return(head, self.critic(final_obs).squeeze(-1), self.cfg.gamma)

    def update(self, batch, progress: float, actor: bool = True) -> dict:
        """One iteration: the constrained policy step (unless `actor` is False: critic warm-up), then the critic."""
        cfg = self.cfg
        ms, obs = self._states(batch)
        n = len(ms)
        # The constraints (and the trust region) also over the remembered states; the return over the first n only
        ms_all, obs_all = torch.cat([ms, self.memory.model_states]), torch.cat([obs, self.memory.obs])
        log = HELD_POLICY_LOG
        h_now_all = self._barrier_now(ms_all)
        floor_all = self.feasibility_floor(ms_all, h_now_all) if cfg.feasibility_floor else None
        h_now = None if h_now_all is None else h_now_all[:n]
        floor = None if floor_all is None else floor_all[:n]
        if actor:
            for p in self.critic.parameters():
                p.requires_grad_(False)

            def evaluate() -> tuple[torch.Tensor, torch.Tensor]:
                r = self._rollout(ms_all)
                return -self._objective(r)[:n].mean(), self._constraints(r, floor_all, h_now_all)

            log = constrained_update(self.policy, obs_all, evaluate, self.tr_cfg, cfg.violation_share)
            for p in self.critic.parameters():
                p.requires_grad_(True)
        with torch.no_grad():
            r = self._rollout(ms)
            terms = self._constraint_terms(r, h_now)
            worst = torch.stack([t.amax(-1) for t in terms], dim=-1)  # [B, K]
            xi = float(torch.relu(torch.cat(terms, dim=-1)).sum(-1).mean())
            violating = {
                f"violating_{name}": float((worst[:, k] > 0).float().mean())
                for k, name in enumerate(self.constraint_groups)
            }
            if floor is not None:  # the share of states no candidate action keeps within the condition
                violating |= {
                    f"unavoidable_{name}": float((floor[:, k] > 0).float().mean())
                    for k, name in enumerate(self.constraint_groups)
                }
            targets = self._objective(r) if cfg.critic_target == "model" else self._sampled_returns(batch)
            if cfg.constraint_memory:
                excess = torch.relu(worst) if floor is None else torch.relu(torch.relu(worst) - floor)
                still = (excess > 0).any(-1)
                self.memory.add(ms[still], obs[still])
        if cfg.variant == "ada-gcbf":
            self.alpha = adapt_alpha(self.alpha, xi, cfg.xi_tolerance, cfg.alpha_lr)
        lr = cfg.critic_lr_start + (cfg.critic_lr_end - cfg.critic_lr_start) * min(max(progress, 0.0), 1.0)
        critic_loss = fit_critic(self.critic, self.critic_opt, obs, targets, cfg.critic_epochs, cfg.critic_batch, lr)
        with torch.no_grad():
            self.policy.log_std.fill_(exploration_log_std(cfg.log_std, progress))
        return {
            **log,
            "alpha": self.alpha,
            "xi": xi,
            "violating_states": float((worst > 0).any(-1).float().mean()),
            **violating,
            "critic_loss": critic_loss,
            "critic_lr": lr,
            "log_std": float(self.policy.log_std[0]),
            **({"memory_states": len(self.memory)} if cfg.constraint_memory else {}),
        }

    def _states(self, batch) -> tuple[torch.Tensor, torch.Tensor]:
        """The update's states and observations: the sampled ones, then their thinned copies (with a share)."""
        ms, obs = batch.flat("model_states"), batch.flat("obs")
        k = round(self.cfg.thinned_share * len(ms))
        if not k:
            return ms, obs
        pick = torch.randperm(len(ms), generator=self.generator)[:k]
        copies = thinning.thinned(ms[pick], self.generator)
        return torch.cat([ms, copies]), torch.cat([obs, model.observe(copies).to(obs.dtype)])

    def _sampled_returns(self, batch) -> torch.Tensor:
        """Discounted returns of the sampled trajectories, bootstrapped with V at cuts: [T * N]."""
        T, N = batch.rewards.shape
        bootstrap = self.critic(batch.flat("next_obs")).squeeze(-1).reshape(T, N)
        return returns_to_go(batch.rewards, batch.dones, batch.terminated, bootstrap, self.cfg.gamma).reshape(-1)

    def state_dict(self) -> dict:
        return {
            "policy": self.policy.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "alpha": self.alpha,
            "memory": self.memory.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha = state["alpha"]
        if "memory" in state:  # checkpoints from before the memory have none
            self.memory.load_state_dict(state["memory"])
        if "generator" in state:
            self.generator.set_state(state["generator"])
