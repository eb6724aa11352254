"""Environment steps per second, 1 and 2 worker processes (Gymnasium AsyncVectorEnv), random actions.

Prints JSON: steps_per_s per worker count (median of runs with spread) for
Gymnasium's AsyncVectorEnv (one pipe round trip per step) and for the
training sampler's rollout workers (policy in each worker, one message per
segment; `rollout_steps_per_s`), and
SUMO alone in one process (step + reading the vehicles, no env work): the
ceiling of one worker. The env's per-step graphs run compiled (the default);
the rollout workers are measured again with them traced, side by side, and
SUMO alone and the 2 rollout workers again with the held-red queues kept
whole (`queue_keep_m = 0`), and the 2 rollout workers behind the training
shield (`shield = True`: the runtime monitor and limiter chain on every step).
Target: 2,000 steps/s with 2 workers.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from vehicle_ctrl.learn.env import EnvConfig, IntersectionEnv, make_vector_env
from vehicle_ctrl.learn.networks import GaussianPolicy
from vehicle_ctrl.learn.rollout import RolloutWorkers

from ._common import emit, median_spread


def measure(workers: int, steps: int, runs: int, config: EnvConfig) -> dict:
    envs = make_vector_env(workers, config)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    rates = []
    try:
        for _ in range(runs):
            t0 = time.perf_counter()
            for _ in range(steps // workers):
                envs.step(rng.uniform(-0.2, 1.0, (workers, 2)).astype(np.float32))
            rates.append(steps / (time.perf_counter() - t0))
    finally:
        envs.close()
    return median_spread(rates)


def measure_rollout(workers: int, steps: int, runs: int, config: EnvConfig) -> dict:
    """Steps/s of the training sampler: rollout workers sampling from an (untrained) policy in-process."""
    pool = RolloutWorkers(workers, config, seed=0)
    policy = GaussianPolicy()
    rates = []
    try:
        pool.collect(policy, 50)  # warm-up
        for _ in range(runs):
            t0 = time.perf_counter()
            pool.collect(policy, steps // workers)
            rates.append(steps / (time.perf_counter() - t0))
    finally:
        pool.close()
    return median_spread(rates)


def sumo_ceiling(steps: int, runs: int, config: EnvConfig) -> dict:
    """Steps/s of SUMO alone in one process (step + reading every vehicle), the env's floor cost.

    The same world as the env's (flow, warm-up, held light), with the ego
    parked at its start: the rate no env worker can exceed, measured in the
    same run as the env figures.
    """
    env = IntersectionEnv(config)
    env.reset(seed=0)
    rates = []
    try:
        for _ in range(runs):
            t0 = time.perf_counter()
            for _ in range(steps):
                env.world.step()
                env.world.traffic_arrays()
            rates.append(steps / (time.perf_counter() - t0))
    finally:
        env.close()
    return median_spread(rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--flow", type=float, default=EnvConfig().flow_vph)
    args = ap.parse_args()
    config = EnvConfig(flow_vph=args.flow)
    out = {"benchmark": "env_steps", "flow_vph": args.flow, "steps_per_s": {}, "target_2_workers": 2000}
    for workers in (1, 2):
        r = measure(workers, args.steps, args.runs, config)
        out["steps_per_s"][str(workers)] = r["median"]
        out[f"runs_{workers}"] = r
    out["speedup_2_vs_1"] = out["steps_per_s"]["2"] / out["steps_per_s"]["1"]
    out["rollout_steps_per_s"] = {}
    for workers in (1, 2):
        r = measure_rollout(workers, args.steps, args.runs, config)
        out["rollout_steps_per_s"][str(workers)] = r["median"]
        out[f"runs_rollout_{workers}"] = r
    out["rollout_vs_vector_2_workers"] = out["rollout_steps_per_s"]["2"] / out["steps_per_s"]["2"]
    traced = measure_rollout(2, args.steps, args.runs, dataclasses.replace(config, kernels="trace"))
    out["rollout_traced_kernels_2"] = traced
    out["rollout_compiled_vs_traced_kernels_2_workers"] = out["rollout_steps_per_s"]["2"] / traced["median"]
    ceiling = sumo_ceiling(args.steps, args.runs, config)
    out["sumo_alone_steps_per_s"] = ceiling["median"]
    out["runs_sumo_alone"] = ceiling
    # The held-red queues kept whole (queue_keep_m = 0, as before they were cut behind their heads), side by side.
    whole = sumo_ceiling(args.steps, args.runs, dataclasses.replace(config, queue_keep_m=0.0))
    out["sumo_alone_queues_whole_steps_per_s"] = whole["median"]
    out["runs_sumo_alone_queues_whole"] = whole
    out["sumo_alone_trimmed_vs_whole_queues"] = ceiling["median"] / whole["median"]
    whole_rollout = measure_rollout(2, args.steps, args.runs, dataclasses.replace(config, queue_keep_m=0.0))
    out["rollout_queues_whole_2"] = whole_rollout
    out["rollout_trimmed_vs_whole_queues_2_workers"] = out["rollout_steps_per_s"]["2"] / whole_rollout["median"]
    shielded = measure_rollout(2, args.steps, args.runs, dataclasses.replace(config, shield=True))
    out["rollout_shield_2"] = shielded
    out["rollout_shield_vs_plain_2_workers"] = shielded["median"] / out["rollout_steps_per_s"]["2"]
    out["env_1_worker_share_of_sumo_alone"] = out["steps_per_s"]["1"] / ceiling["median"]
    emit(out)


if __name__ == "__main__":
    main()
