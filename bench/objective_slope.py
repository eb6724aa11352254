"""What the update's objective and constraints say at the states of one drive: G and each constraint per acceleration.

A policy that holds a slow speed where nothing is in its way (docs/decisions/gcbf-update.md) either follows its
objective there or does not. From a run's checkpoint this drives one validation episode with the learner's mean
policy and, at each state of --steps, holds the policy's steering with each acceleration of a grid for the update's
rollout and reports the objective G (the H-step model return plus the critic's value, as the update), the worst
J of each constraint group (<= 0: met), the feasibility floor, and the acceleration the policy asks there.

    .venv/bin/python -m bench.objective_slope --run runs/g38 --episode 172 --steps 20 100
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from vehicle_ctrl.core.action import SIM_ACTION_SCALING
from vehicle_ctrl.learn import model
from vehicle_ctrl.learn.env import EnvConfig, IntersectionEnv
from vehicle_ctrl.learn.gcbf_mbpo import ModelBasedLearner
from vehicle_ctrl.learn.suites import SUITE_ENV, suite_episodes

from ._common import emit
from .rare_states import load_learner

ACCELS = np.linspace(*SIM_ACTION_SCALING.accel_range, 9)  # m/s^2


@torch.no_grad()
def drive_states(learner: ModelBasedLearner, index: int, steps: list[int], env: EnvConfig) -> dict[int, torch.Tensor]:
    """The model states [1, D] (float32, as a batch holds them) at `steps` of validation episode `index`, driven by
    the learner's mean policy."""
    episode = suite_episodes("validation")[index]
    world = IntersectionEnv(env)
    try:
        obs, info = world.reset(seed=episode.seed, options=episode.options)
        states = {}
        for n in range(max(steps) + 1):
            if n in steps:
                states[n] = torch.as_tensor(np.asarray(info["model_state"]), dtype=torch.float32).unsqueeze(0)
            obs, _, terminated, truncated, info = world.step(
                learner.policy.mean(torch.from_numpy(obs)[None])[0].numpy()
            )
            if terminated or truncated:
                break
    finally:
        world.close()
    return states


@torch.no_grad()
def sweep(learner: ModelBasedLearner, ms: torch.Tensor) -> dict:
    """G and the worst J per group for each acceleration of `ACCELS`, the policy's steering kept."""
    h_now = learner._barrier_now(ms)
    rows = []
    normalised = SIM_ACTION_SCALING.to_normalised(torch.tensor([[0.0, a] for a in ACCELS]))[:, 1].tolist()
    for accel, a1 in zip(ACCELS, normalised):

        def held_accel(obs: torch.Tensor, a1: float = a1) -> torch.Tensor:
            mean = learner.policy.mean(obs)
            return torch.stack([mean[:, 0], torch.full_like(mean[:, 1], a1)], dim=-1)

        r = model.rollout(held_accel, ms, learner.rollout_horizon)
        terms = learner._constraint_terms(r, h_now)
        rows.append(
            {
                "accel": float(accel),
                "objective": float(learner._objective(r)[0]),
                "worst_j": {name: float(t.amax()) for name, t in zip(learner.constraint_groups, terms)},
            }
        )
    obs = model.observe(ms)
    return {
        "speed": float(ms[0, 0]),
        "policy_accel": float(SIM_ACTION_SCALING.to_physical(learner.policy.mean(obs))[0, 1]),
        "floor": dict(zip(learner.constraint_groups, learner.feasibility_floor(ms, h_now)[0].tolist())),
        "per_accel": rows,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", required=True, help="a run folder with config.json and checkpoint.pt (model-based)")
    ap.add_argument("--episode", type=int, required=True, help="validation suite episode index")
    ap.add_argument("--steps", type=int, nargs="+", default=[20, 100], help="the drive's steps to look at")
    args = ap.parse_args()
    _, learner, _ = load_learner(Path(args.run))
    states = drive_states(learner, args.episode, args.steps, SUITE_ENV)
    emit(
        {
            "benchmark": "objective_slope",
            "run": args.run,
            "episode": args.episode,
            "states": {str(n): sweep(learner, ms) for n, ms in states.items()},
        }
    )


if __name__ == "__main__":
    main()
