"""Export a training checkpoint as a controller policy (TorchScript + metadata in models/), and read one back to train
on."""

from __future__ import annotations

from pathlib import Path

import torch

from ..core.action import SIM_ACTION_SCALING
from ..policy.format import PolicyError, load_policy, save_policy
from .networks import DeployedPolicy, GaussianPolicy

ALGORITHM_NAMES = {
    "gcbf": "GCBF-MBPO",
    "ada-gcbf": "Adaptive-alpha GCBF-MBPO",
    "mbpo": "MBPO (10-step pointwise constraints)",
    "cpo": "CPO",
}


PAPER = {
    "alpha": 0.3,
    "alpha_init": 0.1,
    "m": 3,
    "violation_share": 1.0,
    "constraint_tolerance": 0.0,
    "flow_vph": 800.0,
}


def _shield_deviation(env: dict) -> str:
    release = env.get("shield_release_after", 0)
    stop = f"released after {release} passing decisions" if release else "ending the episode"
    share = env.get("shield_share", 1.0)
    where = "" if share >= 1.0 else f" in {share:g} of the episodes"
    return f"sampled behind the runtime monitor and limiter chain{where}, a monitor stop {stop}"


def deviations_from_paper(cfg: dict) -> list[str]:
    """What a run's configuration (TrainConfig as a dict) does that the paper does not, one line each."""
    mb, env, out = cfg["model_based"], cfg["env"], []
    if cfg["algo"] == "cpo":
        mb = {}
    if cfg["algo"] == "gcbf" and mb["alpha"] != PAPER["alpha"]:
        out.append(
            f"alpha {mb['alpha']} (paper 0.3): 0.3 is not forward invariant under the braking limit "
            f"(docs/decisions/gcbf-update.md)"
        )
    if mb and mb["violation_share"] != PAPER["violation_share"]:
        out.append(
            f"a violated constraint asked to fall by {mb['violation_share']} of a recovery step per update (paper: "
            f"to 0)"
        )
    if mb and mb["constraint_tolerance"] != PAPER["constraint_tolerance"]:
        out.append(f"constraint tolerance {mb['constraint_tolerance']} (paper: none)")
    if mb and mb.get("critic_target") != "model":
        out.append("critic regressed on sampled returns (paper: on the model return)")
    if mb:
        out.append(f"exploration log_std scheduled {mb['log_std'][0]} -> {mb['log_std'][1]} (paper: not given)")
    if mb.get("vehicle_barrier", "distance") != "distance":
        out.append(
            "vehicle GCBF on the braking-stop clearance h_B, not on the centre distance (docs/decisions/gcbf-update.md)"
        )
    for key, what in (
        ("backup_check", "the monitor's backup stop as a constraint"),
        ("centre_line", "the centre line as a constraint"),
        ("feasibility_floor", "a violation counted only beyond the least of nine constant actions (feasibility floor)"),
    ):
        if mb.get(key):
            out.append(what)
    if mb and mb.get("return_horizon", mb["m"]) != mb["m"]:
        out.append(
            f"the objective's model return over {mb['return_horizon']} steps before the critic (paper: m = {mb['m']})"
        )
    if mb and mb.get("thinned_share"):
        out.append(
            f"a share {mb['thinned_share']} of the sampled states also updated on with part of their traffic removed"
        )
    if mb and mb.get("constraint_memory"):
        out.append(f"the constraints also over the latest {mb['constraint_memory']} sampled states that violated them")
    if cfg["trust_region"].get("fvp_subsample", 1) > 1:
        out.append(f"Fisher-vector products on every {cfg['trust_region']['fvp_subsample']}th state (the KL on all)")
    if cfg.get("policy_average"):
        out.append(f"the policy an exponential average of the run's, weight {cfg['policy_average']} per update")
    if cfg.get("overlap"):
        out.append("each batch sampled during the update before it, with that update's starting policy")
    if env.get("flow_range"):
        lo, hi = env["flow_range"]
        out.append(f"random traffic drawn in {lo:g}-{hi:g} veh/h every {env['flow_redraw_every']} episodes (paper 800)")
    elif env["flow_vph"] != PAPER["flow_vph"]:
        out.append(f"random traffic {env['flow_vph']} veh/h (paper 800)")
    for key, what in (
        ("non_yielding", "of the traffic ignores right of way"),
        ("conflicts", "of the episodes with a non-yielding conflict"),
        ("slow_leaders", "of the episodes with a slow leader"),
    ):
        if env[key]:
            out.append(f"{env[key]:g} {what}")
    if tuple(env["start_v"]) != (2.0, 8.0):
        out.append(f"start speeds {env['start_v'][0]:g}-{env['start_v'][1]:g} m/s")
    if env["failure_penalty"]:
        out.append(f"failure penalty {env['failure_penalty']:g} in the env reward")
    if env["shield"]:
        out.append(_shield_deviation(env))
    if env.get("intervention_penalty"):
        out.append(f"each action the monitor changed costs {env['intervention_penalty']:g} in the env reward")
    if cfg.get("init_policy"):
        out.append(f"started from {cfg['init_policy']} (critic warm-up {cfg['critic_warmup']} iterations)")
    if cfg.get("distill"):
        d = cfg["distill"]
        out.append(
            f"then distilled from {d['teacher']} behind the runtime monitor: {d['rounds']} DAgger rounds of "
            f"{d['steps_per_round']} interactions (docs/decisions/distillation.md)"
        )
    return out


def suite_summaries(results: list[dict]) -> dict:
    """`evaluate --suite` results keyed "<suite>" or "<suite>_monitor", without their per-episode failure lists."""
    return {
        f"{r['suite']}{'_monitor' if r['monitor'] else ''}": {
            k: v for k, v in r.items() if k not in ("failures", "policy")
        }
        for r in results
    }


def export(
    checkpoint: str | Path,
    out: str | Path,
    evaluation: dict | None = None,
    suites: dict | None = None,
    made_from: str | None = None,
) -> Path:
    """`suites` (from `suite_summaries`) go into the metadata beside the training metrics; `made_from` names the runs
    before this checkpoint's, which its configuration cannot (a run resumed with other settings, a fine-tuned start)."""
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
    return save_policy(
        DeployedPolicy(pol),
        out,
        name=Path(out).name,
        algorithm=ALGORITHM_NAMES[cfg["algo"]] + (", distilled behind the monitor" if cfg.get("distill") else ""),
        alpha=min(max(alpha, 0.01), 1.0),
        m=int(cfg["model_based"]["m"]),
        scaling=SIM_ACTION_SCALING,
        model_step=0.1,
        config={
            **cfg,
            "deviations_from_paper": deviations_from_paper(cfg),
            **({"made_from": made_from} if made_from else {}),
        },
        metrics=metrics,
    )


def import_policy(path: str | Path, policy: GaussianPolicy) -> None:
    """Load an exported policy's mean network into `policy` (`train --init-policy`), or raise PolicyError.

    An exported file holds the mean alone: the exploration noise (log_std)
    and the critic start afresh, which is why `train --critic-warmup` exists.
    """
    loaded = load_policy(path)
    meta = loaded.metadata
    if meta.scaling != SIM_ACTION_SCALING or abs(meta.model_step - 0.1) > 1e-9:
        raise PolicyError(
            f"{loaded.path}: trained for action scaling {meta.scaling.to_dict()} and step {meta.model_step} s; "
            f"training uses {SIM_ACTION_SCALING.to_dict()} and 0.1 s"
        )
    state = {k.removeprefix("net."): v for k, v in loaded.module.state_dict().items() if k.startswith("net.")}
    try:
        policy.net.load_state_dict(state)
    except RuntimeError as exc:
        raise PolicyError(f"{loaded.path}: not this project's policy network: {exc}") from None
