"""Export a training checkpoint as a controller policy: TorchScript + metadata in models/."""
from __future__ import annotations

from pathlib import Path

import torch

from ..core.action import SIM_ACTION_SCALING
from ..runtime.policy import save_policy
from .networks import DeployedPolicy, GaussianPolicy

ALGORITHM_NAMES = {"gcbf": "GCBF-MBPO", "ada-gcbf": "Adaptive-alpha GCBF-MBPO", "mbpo": "MBPO (10-step pointwise constraints)", "cpo": "CPO"}


def export(checkpoint: str | Path, out: str | Path, evaluation: dict | None = None) -> Path:
    state = torch.load(checkpoint, weights_only=False)
    cfg = state["config"]
    pol = GaussianPolicy()
    pol.load_state_dict(state["learner"]["policy"])
    alpha = float(state["learner"].get("alpha", cfg["model_based"]["alpha"]))
    metrics = {"training": state["metrics"], "env_steps": state["steps"], "iterations": state["iteration"]}
    if evaluation:
        metrics["evaluation"] = evaluation
    return save_policy(DeployedPolicy(pol), out, name=Path(out).name, algorithm=ALGORITHM_NAMES[cfg["algo"]], alpha=min(max(alpha, 0.01), 1.0),
                       m=int(cfg["model_based"]["m"]), scaling=SIM_ACTION_SCALING, model_step=0.1, config=cfg, metrics=metrics)
