"""Evaluation of a policy (an exported TorchScript file or a training checkpoint) on the environment."""
from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import torch

from ..runtime.policy import load_policy
from .env import ROUTES, EnvConfig, IntersectionEnv
from .networks import GaussianPolicy
from .shield import INTERVENTIONS


def policy_from(path: str | Path):
    """obs [1, 41] float32 -> action [1, 2]: the deterministic (mean) policy."""
    p = Path(path)
    if p.is_dir():
        p = p / "checkpoint.pt"
    if p.with_suffix(".json").exists():  # an exported policy: NAME.pt with NAME.json
        loaded = load_policy(p)
        return loaded.module, loaded.metadata.name
    state = torch.load(p, weights_only=False)
    pol = GaussianPolicy()
    pol.load_state_dict(state["learner"]["policy"])
    return pol.mean, f"checkpoint {p}"


@torch.no_grad()
def evaluate(path: str | Path, episodes: int = 18, seed: int = 1000, config: EnvConfig = EnvConfig()) -> dict:
    act, name = policy_from(path)
    env = IntersectionEnv(config)
    returns, costs, violations, lengths, interventions, outcomes = [], [], [], [], [], Counter()
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed if ep == 0 else None, options={"route": ROUTES[ep % len(ROUTES)]})
            ret = cost = viol = changed = 0.0
            for n in range(1, config.max_steps + 1):
                a = act(torch.from_numpy(obs).unsqueeze(0))[0].numpy()
                obs, r, term, trunc, info = env.step(a)
                ret, cost, viol = ret + r, cost + info["cost"], viol + info["violation"]
                changed += info["monitor"] in INTERVENTIONS
                if term or trunc:
                    break
            returns.append(ret)
            costs.append(cost)
            violations.append(viol)
            lengths.append(n)
            interventions.append(changed)
            outcomes[info["outcome"]] += 1
    finally:
        env.close()
    return {
        "policy": name, "episodes": episodes, "ep_return": float(np.mean(returns)), "ep_violation": float(np.mean(violations)),
        "ep_cost": float(np.mean(costs)), "ep_length": float(np.mean(lengths)), "collision_rate": outcomes["collision"] / episodes,
        "success_rate": outcomes["reached"] / episodes, "conflicts": config.conflicts, "slow_leaders": config.slow_leaders, "left_road_rate": outcomes["left_road"] / episodes,
        "shield": config.shield, "monitor_fallback_rate": outcomes["monitor_fallback"] / episodes,
        "ep_interventions": float(np.mean(interventions)), "outcomes": dict(outcomes),
    }
