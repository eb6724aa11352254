"""Training loop for every algorithm: sample, update, log, checkpoint, resume.

Writes to OUT: config.json (the exact configuration), metrics.jsonl (one
record per iteration: environment interactions, episode return/cost/
violation/collision and success rates, and the update's CPO diagnostics:
case, lambda, nu, q, r, s, A, B, KL, accepted step fraction), TensorBoard
events under tb/, checkpoint.pt (latest; `--resume` continues from it) and,
with `snapshot_every`, the policy every that many interactions under
snapshots/ (the candidates a validation suite chooses among).

A fresh run may start from an exported policy (`init_policy`, a models/
folder or NAME): its mean network, with a new critic and exploration noise.
The model-based objective leans on the critic's value at s_m, so for the
first `critic_warmup` iterations only the critic learns, on what the
imported policy drives, and the policy is held.

With `policy_average` the snapshots hold an exponential moving average of the
policy's weights instead of the policy itself (ours): consecutive updates
swing the policy between more and less cautious, and a validation choice
among snapshots is a choice among those swings; the average is what the
run has converged to. Training itself goes on with the policy.

With `overlap` the workers sample the next batch while the update runs, with
the policy from before that update: one iteration of policy lag for the use
of the cores that otherwise wait (CPO's surrogate weighs the samples by
their recorded behaviour log-probabilities, so it stays correct). Without
it the workers wait during the update, which then takes every core torch
would use (`OMP_NUM_THREADS`, a Ray task's CPUs); with it, one.
"""

from __future__ import annotations

import dataclasses
import json
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from .cpo import CpoConfig, CpoLearner
from .env import EnvConfig
from .export import import_policy
from .gcbf_mbpo import ModelBasedConfig, ModelBasedLearner
from .rollout import RolloutWorkers
from .sampler import Sampler
from .update import TrustRegionConfig

ALGORITHMS = ("gcbf", "ada-gcbf", "mbpo", "cpo")
# Interactions per policy update where a run names none: CPO takes safety-starter-agents' steps_per_epoch, the
# model-based learners 1,000.
STEPS_PER_ITER = {"gcbf": 1000, "ada-gcbf": 1000, "mbpo": 1000, "cpo": 4000}
# What a run's last update record is summed up by (the train command's output, the study's metrics).
SUMMARY_KEYS = ("env_steps", "ep_return", "ep_violation", "ep_cost", "collision_rate", "success_rate", "wall_s")
# The threads an update takes while the workers wait: torch's at import (OMP_NUM_THREADS, a Ray task's CPUs).
DEFAULT_THREADS = torch.get_num_threads()


@dataclass(frozen=True)
class TrainConfig:
    algo: str = "gcbf"
    steps: int = 100_000  # environment interactions (the paper: 2 M)
    seed: int = 0
    envs: int = 2  # worker processes
    steps_per_iter: int = 0  # interactions per policy update (all workers); 0: the algorithm's STEPS_PER_ITER
    checkpoint_every: int = 10  # iterations
    snapshot_every: int = 0  # interactions between policy snapshots (OUT/snapshots/ckpt_N.pt) to select from; 0: none
    init_policy: str | None = None  # an exported policy to start a fresh run from (export.import_policy)
    critic_warmup: int = 0  # first iterations that fit the critic alone, the policy held (model-based algorithms)
    overlap: bool = False  # sample the next batch during the update, with the policy before it (one iteration's lag)
    policy_average: float = 0.0  # snapshots hold an exponential average of the policy, this weight on each update's
    env: EnvConfig = field(default_factory=EnvConfig)
    trust_region: TrustRegionConfig = field(default_factory=TrustRegionConfig)
    model_based: ModelBasedConfig = field(default_factory=ModelBasedConfig)
    cpo: CpoConfig = field(default_factory=CpoConfig)

    def __post_init__(self) -> None:
        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo must be one of {', '.join(ALGORITHMS)}, got {self.algo!r}")
        if self.steps_per_iter == 0:
            object.__setattr__(self, "steps_per_iter", STEPS_PER_ITER[self.algo])  # frozen: set once, here
        if self.steps_per_iter % self.envs:
            raise ValueError("steps_per_iter must be a multiple of envs")
        if self.snapshot_every < 0 or self.snapshot_every % self.steps_per_iter:
            raise ValueError("snapshot_every must be a non-negative multiple of steps_per_iter")
        if self.critic_warmup < 0:
            raise ValueError("critic_warmup must be >= 0")
        if not 0.0 <= self.policy_average < 1.0:
            raise ValueError("policy_average must be in [0, 1)")
        if self.critic_warmup and self.algo == "cpo":
            raise ValueError("critic_warmup needs a model-based algorithm (gcbf, ada-gcbf, mbpo)")


def _tuples(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def train_config(raw: dict) -> TrainConfig:
    """A run's config.json (or an exported policy's training configuration) as the TrainConfig it was written from,
    or ValueError naming the keys this build does not know."""
    nested = {"env": EnvConfig, "model_based": ModelBasedConfig, "trust_region": TrustRegionConfig, "cpo": CpoConfig}
    try:
        top = {k: v for k, v in raw.items() if k not in nested}
        return TrainConfig(**_tuples(top), **{k: cls(**_tuples(raw[k])) for k, cls in nested.items() if k in raw})
    except TypeError as exc:
        raise ValueError(f"not a training configuration of this build: {exc}") from None


def make_learner(cfg: TrainConfig):
    if cfg.algo == "cpo":
        return CpoLearner(cfg.cpo, cfg.trust_region, cfg.seed)
    return ModelBasedLearner(dataclasses.replace(cfg.model_based, variant=cfg.algo), cfg.trust_region, cfg.seed)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def average_into(average: dict[str, torch.Tensor], policy: torch.nn.Module, rate: float) -> None:
    """average <- (1 - rate) average + rate policy, tensor by tensor."""
    with torch.no_grad():
        for k, v in policy.state_dict().items():
            average[k].mul_(1.0 - rate).add_(v, alpha=rate)


def save_snapshot(
    path: Path,
    learner,
    cfg: TrainConfig,
    iteration: int,
    steps: int,
    metrics: dict,
    policy_state: dict[str, torch.Tensor] | None = None,
) -> None:
    """The policy alone at this point of the run (or `policy_state`: its average), loadable wherever a checkpoint is
    (evaluate, export)."""
    weights = learner.policy.state_dict() if policy_state is None else policy_state
    alpha = learner.alpha if hasattr(learner, "alpha") else None
    write_snapshot(path, weights, dataclasses.asdict(cfg), iteration, steps, metrics, alpha)


def write_snapshot(
    path: Path,
    policy_weights: dict[str, torch.Tensor],
    config: dict,
    iteration: int,
    steps: int,
    metrics: dict,
    alpha: float | None = None,
) -> None:
    """A snapshot file from its parts: what evaluate, select and export read (also `distill`'s)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    policy = {"policy": policy_weights, **({"alpha": alpha} if alpha is not None else {})}
    torch.save({"learner": policy, "config": config, "iteration": iteration, "steps": steps, "metrics": metrics}, path)


def save_checkpoint(
    path: Path,
    learner,
    cfg: TrainConfig,
    iteration: int,
    steps: int,
    metrics: dict,
    average: dict[str, torch.Tensor] | None = None,
) -> None:
    """Everything `--resume` needs: the learner, the policy average, the counters, the random states."""
    torch.save(
        {
            "learner": learner.state_dict(),
            "policy_average": average,
            "iteration": iteration,
            "steps": steps,
            "config": dataclasses.asdict(cfg),
            "torch_rng": torch.get_rng_state(),
            "numpy_rng": np.random.get_state(),
            "metrics": metrics,
            "wall_s": metrics["wall_s"],
        },
        path,
    )


def log_scalars(writer: SummaryWriter, record: dict) -> None:
    """One update's numbers to TensorBoard: episode figures under charts/, the step's under update/."""
    for k, v in record.items():
        if isinstance(v, (int, float)) and k != "iteration":
            group = "charts" if k.startswith(("ep_", "collision", "success", "left", "step_cost")) else "update"
            writer.add_scalar(f"{group}/{k}", v, record["env_steps"])


def _starting_point(cfg: TrainConfig, learner, ckpt: Path | None) -> tuple[int, int, float, dict | None]:
    """(iteration, interactions, wall s, policy average) to go on from: the checkpoint's, else a fresh start."""
    state = torch.load(ckpt, weights_only=False) if ckpt is not None and ckpt.exists() else None
    if state is not None:
        learner.load_state_dict(state["learner"])
        torch.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])
    elif cfg.init_policy:
        import_policy(cfg.init_policy, learner.policy)
    average = (state or {}).get("policy_average")
    if cfg.policy_average and average is None:
        average = {k: v.detach().clone() for k, v in learner.policy.state_dict().items()}
    if state is None:
        return 0, 0, 0.0, average
    return state["iteration"], state["steps"], state.get("wall_s", 0.0), average if cfg.policy_average else None


def open_metrics(path: Path, resume: bool, iteration: int):
    """metrics.jsonl to log to. On resume, without the rows of updates after the checkpoint: a run stopped between
    checkpoints logged them, and the resumed run logs those updates again."""
    if resume and path.exists():
        kept = []
        for line in path.read_text().splitlines():
            try:
                if json.loads(line)["iteration"] <= iteration:
                    kept.append(line + "\n")
            except (ValueError, KeyError):  # a line cut short by the stop
                continue
        path.write_text("".join(kept))
    return open(path, "a" if resume else "w")


def train(cfg: TrainConfig, out: Path, resume: bool = False, progress: bool = True) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1 if cfg.overlap else DEFAULT_THREADS)
    seed_everything(cfg.seed)
    (out / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2) + "\n")
    learner = make_learner(cfg)
    ckpt = out / "checkpoint.pt"
    iteration, steps_done, wall_before, average = _starting_point(cfg, learner, ckpt if resume else None)
    workers = RolloutWorkers(cfg.envs, cfg.env, cfg.seed + iteration * 1000)
    writer = SummaryWriter(str(out / "tb"))
    metrics = open_metrics(out / "metrics.jsonl", resume, iteration)
    start = time.perf_counter()
    last: dict = {}
    try:
        sampler = Sampler(workers)
        per_env = cfg.steps_per_iter // cfg.envs
        bar = tqdm(total=cfg.steps, initial=steps_done, unit="step", desc=cfg.algo, disable=not progress)
        if steps_done < cfg.steps:
            sampler.start(learner.policy, per_env)
        while steps_done < cfg.steps:
            t0 = time.perf_counter()
            batch, stats = sampler.finish()
            t_sample = time.perf_counter() - t0  # with overlap: the wait for a batch sampled during the last update
            more = steps_done + cfg.steps_per_iter < cfg.steps
            if more and cfg.overlap:
                sampler.start(learner.policy, per_env)
            summary = stats.summary()
            frac = steps_done / cfg.steps
            t1 = time.perf_counter()
            if cfg.algo == "cpo":
                upd = learner.update(batch, frac, summary.get("ep_cost"))
            else:
                upd = learner.update(batch, frac, actor=iteration >= cfg.critic_warmup)
            t_update = time.perf_counter() - t1
            if average is not None:
                average_into(average, learner.policy, cfg.policy_average)
            if more and not cfg.overlap:
                sampler.start(learner.policy, per_env)
            steps_done += cfg.steps_per_iter
            iteration += 1
            step_cost = float(batch.costs.mean())
            last = {
                "iteration": iteration,
                "env_steps": steps_done,
                "step_cost_rate": step_cost,
                **summary,
                **{k: (float(v) if isinstance(v, (int, float, bool)) else v) for k, v in upd.items()},
                "sample_s": t_sample,
                "update_s": t_update,
                "wall_s": wall_before + time.perf_counter() - start,
            }
            metrics.write(json.dumps(last) + "\n")
            metrics.flush()
            log_scalars(writer, last)
            bar.update(cfg.steps_per_iter)
            bar.set_postfix(
                ret=f"{summary.get('ep_return', float('nan')):.2f}",
                viol=f"{summary.get('ep_violation', float('nan')):.2f}",
                case=int(upd["case"]),
            )
            if iteration % cfg.checkpoint_every == 0 or steps_done >= cfg.steps:
                save_checkpoint(ckpt, learner, cfg, iteration, steps_done, last, average)
            if cfg.snapshot_every and steps_done % cfg.snapshot_every == 0:
                snapshot = out / "snapshots" / f"ckpt_{steps_done}.pt"
                save_snapshot(snapshot, learner, cfg, iteration, steps_done, last, average)
        bar.close()
    finally:
        metrics.close()
        writer.close()
        workers.close()
    return last
