"""Export a training checkpoint as a controller policy (TorchScript + metadata in models/), and read one back to train on."""
from __future__ import annotations

from pathlib import Path

import torch

from ..core.action import SIM_ACTION_SCALING
from ..runtime.policy import PolicyError, load_policy, save_policy
from .networks import DeployedPolicy, GaussianPolicy

ALGORITHM_NAMES = {"gcbf": "GCBF-MBPO", "ada-gcbf": "Adaptive-alpha GCBF-MBPO", "mbpo": "MBPO (10-step pointwise constraints)", "cpo": "CPO"}


def suite_summaries(results: list[dict]) -> dict:
    """`evaluate --suite` results keyed "<suite>" or "<suite>_monitor", without their per-episode failure lists."""
    return {f"{r['suite']}{'_monitor' if r['monitor'] else ''}": {k: v for k, v in r.items() if k not in ("failures", "policy")}
            for r in results}


def export(checkpoint: str | Path, out: str | Path, evaluation: dict | None = None, suites: dict | None = None) -> Path:
    """`suites` (from `suite_summaries`) go into the metadata beside the training metrics."""
    state = torch.load(checkpoint, weights_only=False)
    cfg = state["config"]
    pol = GaussianPolicy()
    pol.load_state_dict(state["learner"]["policy"])
    alpha = float(state["learner"].get("alpha", cfg["model_based"]["alpha"]))
    metrics = {"training": state["metrics"], "env_steps": state["steps"], "iterations": state["iteration"]}
    if evaluation:
        metrics["evaluation"] = evaluation
    if suites:
        metrics["suites"] = suites
    return save_policy(DeployedPolicy(pol), out, name=Path(out).name, algorithm=ALGORITHM_NAMES[cfg["algo"]], alpha=min(max(alpha, 0.01), 1.0),
                       m=int(cfg["model_based"]["m"]), scaling=SIM_ACTION_SCALING, model_step=0.1, config=cfg, metrics=metrics)


def import_policy(path: str | Path, policy: GaussianPolicy) -> None:
    """Load an exported policy's mean network into `policy` (`train --init-policy`), or raise PolicyError.

    An exported file holds the mean alone: the exploration noise (log_std)
    and the critic start afresh, which is why `train --critic-warmup` exists.
    """
    loaded = load_policy(path)
    meta = loaded.metadata
    if meta.scaling != SIM_ACTION_SCALING or abs(meta.model_step - 0.1) > 1e-9:
        raise PolicyError(f"{loaded.path}: trained for action scaling {meta.scaling.to_dict()} and step {meta.model_step} s; "
                          f"training uses {SIM_ACTION_SCALING.to_dict()} and 0.1 s")
    state = {k.removeprefix("net."): v for k, v in loaded.module.state_dict().items() if k.startswith("net.")}
    try:
        policy.net.load_state_dict(state)
    except RuntimeError as exc:
        raise PolicyError(f"{loaded.path}: not this project's policy network: {exc}") from None
