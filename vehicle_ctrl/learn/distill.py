"""Distil a policy driven behind the runtime monitor into one that drives alone (DAgger on the monitor's choices).

What a policy lacks alone is what the monitor changes, so the teacher is the
system that ships, the teacher policy behind the monitor: the student drives
(alone, in its own states, as DAgger asks, and in a share of its episodes
behind the monitor, in the states of the system that ships) and each state is
labelled with the monitor's verdict on the teacher's action there. Each round
refits the student on all states so far. Method and figures:
docs/decisions/distillation.md.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..core import backup, constraints
from ..core.action import SIM_ACTION_SCALING
from ..core.geometry import in_junction
from ..core.observation import all_vehicles
from ..policy.format import load_policy
from ..safety.monitor import FALLBACK, PASSED, GcbfMonitor, MonitorConfig, Verdict
from .env import EnvConfig, IntersectionEnv
from .export import import_policy
from .networks import GaussianPolicy
from .shield import TrainingShield
from .train import train_config, write_snapshot

JUNCTION_LABELS = ("monitor", "teacher", "teacher-but-leaders")


@dataclass(frozen=True)
class DistillConfig:
    teacher: str  # an exported policy (models/NAME): the teacher, and the student's start
    rounds: int = 4
    steps_per_round: int = 15_000  # the student's environment interactions per round
    epochs: int = 60  # passes over all the data so far after each round: fewer blur the gap response
    intervention_weight: float = 1.0  # weight of a label the monitor changed (a passed one weighs 1)
    # share of the student's episodes driven behind the labelling monitor (its choice applied as is, no limiter chain;
    # its stop ends the episode): the states of the system that ships, beside the student's own
    guarded_share: float = 0.5
    # > 0: the guarded episodes drive behind the training shield as `evaluate --monitor` does (the limiter chain, a
    # stop driven and released after that many passing decisions), so the student meets the states after a stop too
    guarded_release_after: int = 0
    lr: float = 3e-4
    # the lr of each round's fit falls to 0 over its epochs (cosine): a closer fit than a constant lr leaves
    lr_decay: bool = False
    batch: int = 256
    seed: int = 0
    # The labelling monitor's margins (the runtime monitor's by default): a gentler assumed stop or a wider distance
    # makes the labels brake earlier than the runtime monitor would, a margin for the student's fit.
    label_backup_decel: float = backup.BackupStop.decel  # m/s^2
    label_d_safe: float = constraints.D_SAFE_TRAIN  # m
    # Inside the junction square the label is the monitor's verdict on the teacher's action ("monitor") or the
    # teacher's own action ("teacher"): the student then learns the monitor's braking on the approach only; or the
    # teacher's own action but where the monitor changes it for a car ahead on the ego's way ("teacher-but-leaders").
    junction_labels: str = "monitor"
    env: EnvConfig = field(default_factory=EnvConfig)

    def __post_init__(self) -> None:
        if self.rounds < 1 or self.steps_per_round < 1 or self.epochs < 1 or self.batch < 1:
            raise ValueError("rounds, steps_per_round, epochs and batch must be >= 1")
        if self.intervention_weight <= 0.0 or self.lr <= 0.0:
            raise ValueError("intervention_weight and lr must be > 0")
        if not 0.0 <= self.guarded_share <= 1.0:
            raise ValueError(f"guarded_share must be in [0, 1], got {self.guarded_share}")
        if not 0 <= self.guarded_release_after <= 100:
            raise ValueError(f"guarded_release_after must be in 0..100 decisions, got {self.guarded_release_after}")
        if not 0.5 <= self.label_backup_decel <= 10.0 or not 2.0 <= self.label_d_safe <= 10.0:
            raise ValueError("label_backup_decel must be in [0.5, 10] m/s^2 and label_d_safe in [2, 10] m")
        if self.junction_labels not in JUNCTION_LABELS:
            raise ValueError(f"junction_labels must be one of {JUNCTION_LABELS}, got {self.junction_labels!r}")
        if self.env.shield:
            raise ValueError("the env must not have shield: guarded_share puts the student behind the monitor")


@dataclass
class Labelled:
    """States the student drove, with the teacher-behind-the-monitor's action for each (normalised)."""

    obs: np.ndarray  # [N, 41] float32
    labels: np.ndarray  # [N, 2] float32
    changed: np.ndarray  # [N] bool: the monitor did not pass the teacher's action

    @staticmethod
    def join(parts: list[Labelled]) -> Labelled:
        return Labelled(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(Labelled)))


def _next_episode(
    env: IntersectionEnv, monitor: GcbfMonitor, rng: np.random.Generator, shield: TrainingShield | None = None
) -> np.ndarray:
    """A new episode's observation, the labelling monitor (and the shield) told the ego's movement (as the
    controller's is)."""
    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    monitor.drive_route(env.route[0])
    if shield is not None:
        shield.reset(env.route[0])
    return obs


def monitor_label(
    monitor: GcbfMonitor, state: torch.Tensor, action: torch.Tensor, vehicles, routes
) -> tuple[torch.Tensor, str]:
    """The normalised action the monitor lets through for a (normalised) action, and its verdict."""
    label, verdict = _monitor_choice(monitor, state, action, vehicles, routes)
    return label, verdict.verdict


def _monitor_choice(
    monitor: GcbfMonitor, state: torch.Tensor, action: torch.Tensor, vehicles, routes
) -> tuple[torch.Tensor, Verdict]:
    scaling = SIM_ACTION_SCALING
    verdict = monitor.check(state.tolist(), scaling.to_physical(action).tolist(), vehicles, routes)
    chosen = scaling.to_normalised(torch.tensor(verdict.action, dtype=torch.float64)).clamp(-1.0, 1.0)
    return chosen, verdict


def _bound_by_leader(monitor: GcbfMonitor, state: torch.Tensor, verdict: Verdict, vehicles, routes) -> bool:
    """Whether the vehicle whose constraint bounds `verdict` is ahead of the ego on its way."""
    row = monitor.worst_vehicle(verdict, state.tolist(), vehicles)
    if row is None:
        return False
    other = torch.as_tensor(np.asarray(vehicles, dtype=np.float64)[row : row + 1])
    route = torch.as_tensor(np.asarray(routes, dtype=np.float64)[row : row + 1])
    return bool(backup.leaders(state.double(), other, route, monitor.ego_route)[0])


def state_label(
    monitor: GcbfMonitor, state: torch.Tensor, taught: torch.Tensor, vehicles, routes, junction_labels: str = "monitor"
) -> tuple[torch.Tensor, str]:
    """One state's label and verdict: the monitor's on the teacher's action, or in the junction with
    `junction_labels` "teacher" the teacher's own action (counted as passed); with "teacher-but-leaders" the monitor's
    there too where the vehicle that bounds its verdict is a leader (`backup.leaders`): a teacher that drives into a
    slow car ahead in the junction must not teach it."""
    if junction_labels == "monitor" or not bool(in_junction(state[3], state[4])):
        return monitor_label(monitor, state, taught, vehicles, routes)
    if junction_labels == "teacher-but-leaders":
        label, verdict = _monitor_choice(monitor, state, taught, vehicles, routes)
        if verdict.verdict != PASSED and _bound_by_leader(monitor, state, verdict, vehicles, routes):
            return label, verdict.verdict
    return taught.clamp(-1.0, 1.0), PASSED


@torch.no_grad()
def collect(
    student: GaussianPolicy,
    teacher: GaussianPolicy,
    env: IntersectionEnv,
    monitor: GcbfMonitor,
    steps: int,
    rng: np.random.Generator,
    guarded_share: float = 0.0,
    junction_labels: str = "monitor",
    shield: TrainingShield | None = None,
) -> tuple[Labelled, dict[str, int]]:
    """`steps` states of the student's mean policy driving (alone, or in a share of the episodes behind the
    monitor, or with `shield` behind it), labelled (in the junction by `junction_labels`); the outcomes of its
    episodes."""
    obs_rows, labels, changed, outcomes = [], [], [], {}
    obs = _next_episode(env, monitor, rng, shield)
    guarded = rng.random() < guarded_share
    for _ in range(steps):
        o = torch.from_numpy(obs).unsqueeze(0)
        scene = all_vehicles(env.traffic)
        label, verdict = state_label(monitor, env.state, teacher.mean(o)[0].double(), *scene, junction_labels)
        obs_rows.append(obs)
        labels.append(label.numpy())
        changed.append(verdict != PASSED)
        action = student.mean(o)[0].double()
        if guarded and shield is not None:
            action, verdict = shield.guard(env.state, action, env.traffic)
        elif guarded:
            action, verdict = monitor_label(monitor, env.state, action, *scene)
        if guarded and verdict == FALLBACK and shield is None:
            terminated, truncated, info = True, False, {"outcome": "monitor_fallback"}
        else:
            obs, _, terminated, truncated, info = env.step(action.numpy())
        if terminated or truncated:
            outcome = ("guarded " if guarded else "") + info["outcome"]
            outcomes[outcome] = outcomes.get(outcome, 0) + 1
            obs = _next_episode(env, monitor, rng, shield)
            guarded = rng.random() < guarded_share
    data = Labelled(
        np.asarray(obs_rows, dtype=np.float32), np.asarray(labels, dtype=np.float32), np.asarray(changed, dtype=bool)
    )
    return data, outcomes


def fit(
    student: GaussianPolicy,
    data: Labelled,
    epochs: int,
    weight: float,
    lr: float,
    batch: int,
    gen: torch.Generator,
    lr_decay: bool = False,
) -> float:
    """Regress the student's mean on the labels (squared error, changed labels weighted); the last epoch's loss."""
    opt = torch.optim.Adam(student.net.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs) if lr_decay else None
    obs, labels = torch.from_numpy(data.obs), torch.from_numpy(data.labels)
    w = torch.where(torch.from_numpy(data.changed), weight, 1.0)
    loss_sum = 0.0
    for _ in range(epochs):
        loss_sum = 0.0
        for idx in torch.randperm(len(obs), generator=gen).split(batch):
            err = (student.mean(obs[idx]) - labels[idx]).pow(2).sum(-1)
            loss = (w[idx] * err).sum() / w[idx].sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            loss_sum += float(loss.detach()) * len(idx)
        if schedule is not None:
            schedule.step()
    return loss_sum / len(obs)


def teacher_training_config(teacher: str) -> dict:
    """The teacher's training configuration from its metadata (what export wrote), without export's own keys."""
    config = dict(load_policy(teacher).metadata.raw.get("config", {}))
    for key in ("deviations_from_paper", "made_from"):
        config.pop(key, None)
    if "algo" not in config or "model_based" not in config:
        raise ValueError(f"{teacher}: its metadata holds no training configuration to distil under")
    return config


def env_config_of(training_config: dict) -> EnvConfig:
    """The teacher's training env, with the traced kernels (one process needs no compiled build) and without a shield
    the teacher trained behind: `guarded_share` decides where the student meets the monitor."""
    known = {k: v for k, v in training_config.items() if k != "distill"}  # a distilled teacher's own settings
    unshielded = {"shield": False, "intervention_penalty": 0.0, "shield_release_after": 0, "shield_share": 1.0}
    return dataclasses.replace(train_config(known).env, kernels="trace", **unshielded)


def distill(cfg: DistillConfig, out: Path, progress: bool = True) -> list[dict]:
    """The rounds; writes OUT/config.json, OUT/rounds.jsonl and OUT/snapshots/ckpt_N.pt (N: student interactions),
    each loadable by evaluate, select and export."""
    torch.set_num_threads(1)  # one env loop of single-state calls: more threads only contend
    torch.manual_seed(cfg.seed)
    rng, gen = np.random.default_rng(cfg.seed), torch.Generator().manual_seed(cfg.seed)
    teacher, student = GaussianPolicy(), GaussianPolicy()
    import_policy(cfg.teacher, teacher)
    import_policy(cfg.teacher, student)
    saved_config = {**teacher_training_config(cfg.teacher), "distill": dataclasses.asdict(cfg)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(saved_config, indent=2) + "\n")
    (out / "rounds.jsonl").write_text("")  # a second run into OUT starts its record afresh
    monitor = GcbfMonitor(
        MonitorConfig(backend="trace", backup_decel=cfg.label_backup_decel, d_safe=cfg.label_d_safe),
        scaling=SIM_ACTION_SCALING,
    )
    shield = TrainingShield("trace", cfg.guarded_release_after) if cfg.guarded_release_after else None
    env = IntersectionEnv(cfg.env)
    parts: list[Labelled] = []
    records: list[dict] = []
    try:
        for r in tqdm(range(cfg.rounds), desc="distil", unit="round", disable=not progress):
            t0 = time.perf_counter()
            part, outcomes = collect(
                student, teacher, env, monitor, cfg.steps_per_round, rng, cfg.guarded_share, cfg.junction_labels, shield
            )
            parts.append(part)
            data = Labelled.join(parts)
            loss = fit(student, data, cfg.epochs, cfg.intervention_weight, cfg.lr, cfg.batch, gen, cfg.lr_decay)
            steps = (r + 1) * cfg.steps_per_round
            record = {
                "round": r,
                "env_steps": steps,
                "changed_share": float(part.changed.mean()),
                "outcomes": outcomes,
                "loss": loss,
                "wall_s": time.perf_counter() - t0,
            }
            records.append(record)
            with (out / "rounds.jsonl").open("a") as f:
                f.write(json.dumps(record) + "\n")
            write_snapshot(
                out / "snapshots" / f"ckpt_{steps}.pt", student.state_dict(), saved_config, r + 1, steps, record
            )
    finally:
        env.close()
    return records
