"""Evaluation of a policy (an exported TorchScript file or a training checkpoint) on the environment.

`evaluate` drives random episodes; `evaluate_suite` drives a fixed suite
(`suites.py`), optionally behind the runtime monitor (the training shield:
monitor and limiter chain; a monitor fallback ends the episode there).
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..policy.format import load_policy
from ..safety.monitor import FALLBACK
from ..safety.monitor_stop import CONTROLLER_RELEASE_AFTER
from .env import ROUTES, EnvConfig, IntersectionEnv
from .networks import GaussianPolicy
from .shield import INTERVENTIONS, STOPPING
from .suites import SUITE_ENV, SUITE_VERSION, suite_episodes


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
def run_episode(env: IntersectionEnv, act, seed: int | None, options: dict) -> dict:
    """One episode with the deterministic policy: its sums, length, closest approach and outcome."""
    obs, _ = env.reset(seed=seed, options=options)
    ret = cost = viol = changed = stops = 0.0
    closest = float("inf")
    for n in range(1, env.config.max_steps + 1):  # noqa: B007 (n is the episode's length after the loop)
        a = act(torch.from_numpy(obs).unsqueeze(0))[0].numpy()
        obs, r, term, trunc, info = env.step(a)
        ret, cost, viol = ret + r, cost + info["cost"], viol + info["violation"]
        changed += info["monitor"] in (*INTERVENTIONS, STOPPING)
        stops += info["monitor"] == FALLBACK
        closest = min(closest, info["min_distance"])
        if term or trunc:
            break
    return {
        "return": ret,
        "cost": cost,
        "violation": viol,
        "length": n,
        "interventions": changed,
        "stops": stops,
        "min_distance": closest,
        "outcome": info["outcome"],
    }


def evaluate(path: str | Path, episodes: int = 18, seed: int = 1000, config: EnvConfig = EnvConfig()) -> dict:
    act, name = policy_from(path)
    env = IntersectionEnv(config)
    try:
        runs = [
            run_episode(env, act, seed if ep == 0 else None, {"route": ROUTES[ep % len(ROUTES)]})
            for ep in range(episodes)
        ]
    finally:
        env.close()
    outcomes = Counter(r["outcome"] for r in runs)
    mean = {k: float(np.mean([r[k] for r in runs])) for k in ("return", "violation", "cost", "length", "interventions")}
    return {
        "policy": name,
        "episodes": episodes,
        "ep_return": mean["return"],
        "ep_violation": mean["violation"],
        "ep_cost": mean["cost"],
        "ep_length": mean["length"],
        "collision_rate": outcomes["collision"] / episodes,
        "success_rate": outcomes["reached"] / episodes,
        "conflicts": config.conflicts,
        "slow_leaders": config.slow_leaders,
        "left_road_rate": outcomes["left_road"] / episodes,
        "shield": config.shield,
        "monitor_fallback_rate": outcomes["monitor_fallback"] / episodes,
        "ep_interventions": mean["interventions"],
        "outcomes": dict(outcomes),
    }


def suite_failures(result: dict) -> int:
    """The episodes of an `evaluate_suite` result that ended in a failure: a collision, off road or a red light."""
    return result["collided"] + result["off_road"] + result["red_light"]


def _counts(runs: list[dict]) -> dict:
    """Outcome counts and means; `reached_rate_reachable` over the episodes a follower can finish (`suites.BLOCKED`)."""
    outcomes = Counter(r["outcome"] for r in runs)
    n = len(runs)
    free = [r for r in runs if not r["episode"].blocked]
    return {
        "episodes": n,
        "reached": outcomes["reached"],
        "collided": outcomes["collision"],
        "off_road": outcomes["left_road"],
        "red_light": outcomes["red_light"],
        "timeouts": outcomes["time_limit"],
        "monitor_stops": int(sum(r["stops"] for r in runs)),
        "collision_rate": outcomes["collision"] / n,
        "reached_rate": outcomes["reached"] / n,
        "blocked": n - len(free),
        "waited": sum(r["episode"].blocked and r["outcome"] == "time_limit" for r in runs),
        "reached_rate_reachable": sum(r["outcome"] == "reached" for r in free) / len(free) if free else None,
        "ep_violation": float(np.mean([r["violation"] for r in runs])),
        "ep_return": float(np.mean([r["return"] for r in runs])),
    }


def evaluate_suite(
    path: str | Path,
    suite: str,
    monitor: bool = False,
    progress: bool = True,
    limit: int | None = None,
    release_after: int = CONTROLLER_RELEASE_AFTER,
) -> dict:
    """The policy on every episode of the named suite, alone or behind the monitor: counts, means, and each failure.

    `limit`: the first that many episodes only (smoke runs; the result's `episodes` says how many ran).
    Behind the monitor a stop is driven as the controller drives it, released at standstill after `release_after`
    passing decisions (`EnvConfig.shield_release_after`); `release_after` 0: the stop ends the episode.
    """
    act, name = policy_from(path)
    episodes = suite_episodes(suite)[:limit]
    env = IntersectionEnv(
        dataclasses.replace(SUITE_ENV, shield=monitor, shield_release_after=release_after if monitor else 0)
    )
    runs = []
    try:
        for ep in tqdm(episodes, desc=f"{suite} suite", unit="episode", disable=not progress):
            runs.append({**run_episode(env, act, ep.seed, ep.options), "episode": ep})
    finally:
        env.close()
    out = {
        "policy": name,
        "suite": suite,
        "suite_version": SUITE_VERSION,
        "monitor": monitor,
        **_counts(runs),
        "by_scenario": {
            s: _counts([r for r in runs if r["episode"].scenario == s])
            for s in dict.fromkeys(e.scenario for e in episodes)
        },
        "by_traffic": {
            f"{f:g}": _counts([r for r in runs if r["episode"].flow_vph == f])
            for f in dict.fromkeys(e.flow_vph for e in episodes)
        },
    }
    if monitor:
        out["monitor_release_after"] = release_after
        out["interventions_per_decision"] = sum(r["interventions"] for r in runs) / sum(r["length"] for r in runs)
    out["failures"] = [
        {
            "index": r["episode"].index,
            "scenario": r["episode"].scenario,
            "route": "_".join(map(str, r["episode"].route)),
            "flow_vph": r["episode"].flow_vph,
            "outcome": r["outcome"],
            "blocked": r["episode"].blocked,
            "min_distance": round(r["min_distance"], 2),
        }
        for r in runs
        if r["outcome"] != "reached"
    ]
    return out
