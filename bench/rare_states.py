"""Does the policy step fix a rare scenario's states? Their violation after steps with and without them (JSON).

A scenario that is rare in a run's batches (a slow leader on an empty road, docs/decisions/gcbf-update.md) can keep
its violation while the policy trains. From a run's checkpoint this samples one batch of the scenario alone
(--flow, --slow-leaders, --conflicts) and --updates batches of the run's own traffic, then takes --updates policy
steps twice from the same learner: on the run's batches alone, and with the scenario's batch beside each. After each
step it measures the scenario's states: the mean vehicle-group violation beyond the feasibility floor, the share of
them that violate, and the mean acceleration the policy asks there.

    .venv/bin/python -m bench.rare_states --run runs/g21 --updates 8
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
from pathlib import Path

import torch

from vehicle_ctrl.core.action import SIM_ACTION_SCALING
from vehicle_ctrl.learn.env import EnvConfig
from vehicle_ctrl.learn.gcbf_mbpo import ModelBasedLearner
from vehicle_ctrl.learn.rollout import RolloutWorkers
from vehicle_ctrl.learn.sampler import Batch, Sampler
from vehicle_ctrl.learn.train import TrainConfig, make_learner, train_config

from ._common import emit


def sample(learner: ModelBasedLearner, env: EnvConfig, seed: int, steps: int) -> tuple[Batch, dict]:
    workers = RolloutWorkers(2, env, seed)
    try:
        batch, stats = Sampler(workers).collect(learner.policy, steps // 2)
    finally:
        workers.close()
    return batch, stats.summary()


def side_by_side(a: Batch, b: Batch) -> Batch:
    """One batch of both, b's workers after a's (the same number of steps per worker)."""
    return Batch(**{f.name: torch.cat([getattr(a, f.name), getattr(b, f.name)], dim=1) for f in dataclasses.fields(a)})


def scenario_measures(learner: ModelBasedLearner, batch: Batch) -> dict:
    ms = batch.flat("model_states")
    with torch.no_grad():
        h_now = learner._barrier_now(ms)
        worst = learner._worst(learner._rollout(ms), h_now)
        excess = torch.relu(worst - learner.feasibility_floor(ms, h_now))[:, 0]
        accel = SIM_ACTION_SCALING.to_physical(learner.policy.mean(batch.flat("obs")))[:, 1]
    return {
        "excess": float(excess.mean()),
        "violating_share": float((excess > 0).float().mean()),
        "accel": float(accel.mean()),
    }


def load_learner(run: Path) -> tuple[TrainConfig, ModelBasedLearner, int]:
    """A run's config, its learner as checkpoint.pt holds it, and the interactions it had then."""
    cfg = train_config(json.loads((run / "config.json").read_text()))
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    learner = make_learner(cfg)
    learner.load_state_dict(state["learner"])
    return cfg, learner, state["steps"]


def compare_steps(run: Path, updates: int, scenario: EnvConfig, steps: int = 1000) -> dict:
    torch.set_num_threads(1)
    cfg, base, done = load_learner(run)
    progress = done / cfg.steps
    rare, rare_stats = sample(base, scenario, 4242, steps)
    own = [sample(base, cfg.env, 5000 + 17 * k, steps)[0] for k in range(updates)]
    arms = {}
    for name, with_rare in (("own_batches", False), ("with_scenario", True)):
        learner = copy.deepcopy(base)
        rows = [scenario_measures(learner, rare)]
        for batch in own:
            learner.update(side_by_side(batch, rare) if with_rare else batch, progress)
            rows.append(scenario_measures(learner, rare))
        arms[name] = rows
    return {"run": str(run), "steps": done, "scenario_episodes": rare_stats, "after_each_step": arms}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", required=True, help="a run folder with config.json and checkpoint.pt (model-based)")
    ap.add_argument("--updates", type=int, default=8)
    ap.add_argument("--flow", type=float, default=0.0, help="the scenario's traffic, veh/h")
    ap.add_argument("--slow-leaders", type=float, default=1.0, help="the scenario's share of slow-leader episodes")
    ap.add_argument("--conflicts", type=float, default=0.0, help="the scenario's share of conflict episodes")
    args = ap.parse_args()
    run = Path(args.run)
    env = train_config(json.loads((run / "config.json").read_text())).env
    scenario = dataclasses.replace(
        env, flow_vph=args.flow, flow_range=None, slow_leaders=args.slow_leaders, conflicts=args.conflicts
    )
    emit({"benchmark": "rare_states", **compare_steps(run, args.updates, scenario)})


if __name__ == "__main__":
    main()
