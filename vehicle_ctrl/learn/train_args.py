"""`vehicle-ctrl train`'s options as one dataclass, one line of help each (CleanRL's style).

The parser is made from the fields; why each option exists is in docs/decisions/, not in --help.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the parser is built for every vehicle-ctrl command: torch and SUMO load only to train
    from .train import TrainConfig

ALGORITHMS = ("gcbf", "ada-gcbf", "mbpo", "cpo")  # train.ALGORITHMS (a test keeps them equal)


def _opt(default, help: str, **extra) -> dataclasses.Field:
    return field(default=default, metadata={"help": help, **extra})


@dataclass(frozen=True)
class TrainArgs:
    out: str = field(
        default="", metadata={"help": "run folder: config.json, metrics.jsonl, tb/, checkpoint.pt", "required": True}
    )
    algo: str = _opt("gcbf", "the algorithm", choices=ALGORITHMS)
    steps: int = _opt(100_000, "environment interactions (the paper: 2,000,000)")
    seed: int = _opt(0, "seed of the networks, the noise and the episodes")
    envs: int = _opt(2, "environment worker processes")
    steps_per_iter: int = _opt(
        0, "interactions per policy update (all workers); default: 4,000 for cpo (safety-starter-agents'), else 1,000"
    )
    start_v: tuple[float, float] | None = _opt(None, "ego start speed range in m/s (default 2 8)", metavar=("LO", "HI"))
    flow_range: tuple[float, float] | None = _opt(
        None, "random traffic drawn in LO-HI veh/h per O-D pair every 10 episodes (default: 800)", metavar=("LO", "HI")
    )
    empty_share: float = _opt(
        0.0, "share of the traffic loads (each 10 episodes with --flow-range) with no random traffic", metavar="SHARE"
    )
    non_yielding: float = _opt(0.0, "share of random traffic that ignores right of way", metavar="SHARE")
    conflicts: float = _opt(
        0.0, "share of episodes with a vehicle timed to cut across without yielding", metavar="SHARE"
    )
    slow_leaders: float = _opt(
        0.0, "share of episodes with a car at 2-4 m/s just ahead in the ego's lane", metavar="SHARE"
    )
    failure_penalty: float = _opt(
        0.0,
        "reward lost by a step that ends in a failure (the paper: 0; model-based: with --critic-target returns)",
        metavar="P",
    )
    backup_check: bool = _opt(False, "constrain the monitor's backup stop too (ours; model-based)")
    centre_line: bool = _opt(False, "constrain the centre line too, as the monitor (ours; model-based)")
    feasibility_floor: bool = _opt(False, "count only the violation some constant action avoids (ours)")
    vehicle_barrier: str = _opt(
        "distance", "h of the vehicle GCBF condition (braking: ours)", choices=("distance", "braking")
    )
    alpha: float | None = _opt(None, "GCBF alpha (default 0.1; the paper: 0.3)", metavar="A")
    shield: bool = _opt(False, "sample behind the runtime monitor and limiter chain (ours; model-based)")
    intervention_penalty: float = _opt(
        0.0, "with --shield and --critic-target returns: reward lost per action the monitor changed", metavar="P"
    )
    shield_release_after: int = _opt(
        0,
        "with --shield: a monitor stop is released at standstill after N passing decisions (0: it ends the episode)",
        metavar="N",
    )
    shield_share: float = _opt(
        1.0, "with --shield: the share of episodes sampled behind it, the others alone", metavar="S"
    )
    constraint_tolerance: float | None = _opt(
        None, "mean predicted violation accepted per constraint (default 0)", metavar="D"
    )
    violation_share: float | None = _opt(
        None, "share of a recovery step a violated constraint asks for (default 0.5; the paper: 1)", metavar="K"
    )
    constraint_memory: int = _opt(
        0, "the constraints also over the latest N sampled states that violated them (ours)", metavar="N"
    )
    return_horizon: int | None = _opt(
        None, "model steps of return before the critic's value (default 3, the paper's m; ours: more)", metavar="H"
    )
    thinned_share: float | None = _opt(
        None, "share of sampled states also updated on with part of their traffic removed (ours)", metavar="S"
    )
    critic_target: str | None = _opt(
        None,
        "what the critic regresses on: model (the paper's model return, the default) or returns (sampled returns)",
        choices=("model", "returns"),
    )
    target_kl: float | None = _opt(
        None, "KL radius of each policy step (default 0.01; the paper: not given)", metavar="D"
    )
    init_policy: str | None = _opt(None, "start from an exported policy's network (models/NAME)", metavar="POLICY")
    critic_warmup: int = _opt(0, "first iterations that fit the critic alone, the policy held", metavar="N")
    snapshot_every: int = _opt(0, "keep the policy every N interactions in OUT/snapshots/", metavar="N")
    policy_average: float = _opt(
        0.0, "snapshots hold an exponential average of the policy, weight W on each update (ours)", metavar="W"
    )
    overlap: bool = _opt(False, "sample the next batch during each update, with the policy before it (ours: faster)")
    resume: bool = _opt(False, "continue from OUT/checkpoint.pt")

    def config(self) -> TrainConfig:
        """The training configuration; ValueError names what is wrong."""
        from .env import EnvConfig
        from .gcbf_mbpo import ModelBasedConfig
        from .train import TrainConfig
        from .update import TrustRegionConfig

        model_based_only = {
            "--backup-check": self.backup_check,
            "--centre-line": self.centre_line,
            "--feasibility-floor": self.feasibility_floor,
            "--shield": self.shield,
            "--constraint-memory": bool(self.constraint_memory),
            "--return-horizon": self.return_horizon is not None,
            "--thinned-share": self.thinned_share is not None,
            "--critic-target": self.critic_target is not None,
        }
        for flag, on in model_based_only.items():
            if on and self.algo == "cpo":
                why = {
                    "--shield": "CPO's likelihood ratios would be of actions the monitor did not let through",
                    "--critic-target": "CPO's critic always learns from sampled returns",
                }.get(flag, "it constrains the model rollouts")
                raise ValueError(f"{flag} needs a model-based algorithm (gcbf, ada-gcbf, mbpo): {why}")
        named = {"--failure-penalty": self.failure_penalty, "--intervention-penalty": self.intervention_penalty}
        penalties = [flag for flag, p in named.items() if p]
        if penalties and self.algo != "cpo" and self.critic_target != "returns":
            verb = "changes" if len(penalties) == 1 else "change"
            raise ValueError(
                f"{' and '.join(penalties)} only {verb} the sampled reward, and the model-based update learns from "
                "the model's return alone: add --critic-target returns for a critic on sampled returns"
            )
        given = {
            k: v
            for k in (
                "alpha",
                "constraint_tolerance",
                "violation_share",
                "return_horizon",
                "thinned_share",
                "critic_target",
            )
            if (v := getattr(self, k)) is not None
        }
        env = EnvConfig(
            flow_range=tuple(self.flow_range) if self.flow_range else None,
            empty_share=self.empty_share,
            non_yielding=self.non_yielding,
            conflicts=self.conflicts,
            slow_leaders=self.slow_leaders,
            failure_penalty=self.failure_penalty,
            shield=self.shield,
            intervention_penalty=self.intervention_penalty,
            shield_release_after=self.shield_release_after,
            shield_share=self.shield_share,
            start_v=tuple(self.start_v) if self.start_v else EnvConfig.start_v,
        )
        model_based = ModelBasedConfig(
            backup_check=self.backup_check,
            centre_line=self.centre_line,
            feasibility_floor=self.feasibility_floor,
            vehicle_barrier=self.vehicle_barrier,
            constraint_memory=self.constraint_memory,
            **given,
        )
        return TrainConfig(
            algo=self.algo,
            steps=self.steps,
            seed=self.seed,
            envs=self.envs,
            steps_per_iter=self.steps_per_iter,
            env=env,
            init_policy=self.init_policy,
            critic_warmup=self.critic_warmup,
            snapshot_every=self.snapshot_every,
            overlap=self.overlap,
            policy_average=self.policy_average,
            trust_region=TrustRegionConfig() if self.target_kl is None else TrustRegionConfig(target_kl=self.target_kl),
            model_based=model_based,
        )

    @classmethod
    def from_namespace(cls, ns: argparse.Namespace) -> TrainArgs:
        return cls(**{f.name: getattr(ns, f.name) for f in dataclasses.fields(cls)})


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One option per TrainArgs field: --name-with-dashes, its type, default and help from the field."""
    hints = typing.get_type_hints(TrainArgs)
    for f in dataclasses.fields(TrainArgs):
        flag, meta, kind = "--" + f.name.replace("_", "-"), dict(f.metadata), hints[f.name]
        options = {"help": meta.pop("help"), **meta}
        if kind is bool:
            parser.add_argument(flag, action="store_true", **options)
            continue
        args = typing.get_args(kind)
        base = next((a for a in args if a is not type(None)), kind) if args and type(None) in args else kind
        if typing.get_origin(base) is tuple:
            options |= {"type": typing.get_args(base)[0], "nargs": len(typing.get_args(base))}
        else:
            options["type"] = base
        parser.add_argument(flag, default=f.default if not options.get("required") else None, **options)
