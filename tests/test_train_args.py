"""`vehicle-ctrl train`'s options come from one dataclass: each flag reaches the configuration it names."""

import dataclasses

import pytest

from vehicle_ctrl.cli import build_parser
from vehicle_ctrl.learn import train
from vehicle_ctrl.learn.env import EnvConfig
from vehicle_ctrl.learn.export import deviations_from_paper
from vehicle_ctrl.learn.gcbf_mbpo import ModelBasedConfig
from vehicle_ctrl.learn.train_args import ALGORITHMS, TrainArgs
from vehicle_ctrl.learn.update import TrustRegionConfig


def _config(*argv: str) -> train.TrainConfig:
    return TrainArgs.from_namespace(build_parser().parse_args(["train", *argv])).config()


def test_every_flag_reaches_its_place_in_the_training_configuration():
    cfg = _config(
        "--out",
        "r",
        "--algo",
        "ada-gcbf",
        "--steps",
        "5000",
        "--seed",
        "3",
        "--start-v",
        "0",
        "8",
        "--flow-range",
        "0",
        "800",
        "--non-yielding",
        "0.3",
        "--conflicts",
        "0.5",
        "--slow-leaders",
        "0.2",
        "--backup-check",
        "--feasibility-floor",
        "--vehicle-barrier",
        "braking",
        "--alpha",
        "0.3",
        "--constraint-tolerance",
        "0.03",
        "--violation-share",
        "0.4",
        "--constraint-memory",
        "1000",
        "--return-horizon",
        "20",
        "--thinned-share",
        "0.25",
        "--target-kl",
        "0.03",
        "--init-policy",
        "models/gcbf_mbpo",
        "--critic-warmup",
        "20",
        "--snapshot-every",
        "1000",
        "--overlap",
        "--policy-average",
        "0.05",
    )
    want = train.TrainConfig(
        algo="ada-gcbf",
        steps=5000,
        seed=3,
        init_policy="models/gcbf_mbpo",
        critic_warmup=20,
        snapshot_every=1000,
        overlap=True,
        policy_average=0.05,
        trust_region=TrustRegionConfig(target_kl=0.03),
        env=EnvConfig(
            start_v=(0.0, 8.0),
            flow_range=(0.0, 800.0),
            non_yielding=0.3,
            conflicts=0.5,
            slow_leaders=0.2,
        ),
        model_based=ModelBasedConfig(
            backup_check=True,
            feasibility_floor=True,
            vehicle_barrier="braking",
            alpha=0.3,
            constraint_tolerance=0.03,
            violation_share=0.4,
            constraint_memory=1000,
            return_horizon=20,
            thinned_share=0.25,
        ),
    )
    assert dataclasses.asdict(cfg) == dataclasses.asdict(want)
    assert dataclasses.asdict(_config("--out", "r")) == dataclasses.asdict(train.TrainConfig())  # the defaults


def test_model_based_options_are_refused_for_cpo_and_the_algorithms_are_the_trainers():
    with pytest.raises(ValueError, match="--shield needs a model-based algorithm"):
        _config("--out", "r", "--algo", "cpo", "--shield")
    with pytest.raises(ValueError, match="--feasibility-floor needs a model-based algorithm"):
        _config("--out", "r", "--algo", "cpo", "--feasibility-floor")
    assert ALGORITHMS == train.ALGORITHMS
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train"])  # --out is required


def test_reward_penalties_are_refused_where_the_update_never_sees_the_sampled_reward():
    for flags in (("--failure-penalty", "2"), ("--shield", "--intervention-penalty", "0.02")):
        with pytest.raises(ValueError, match=f"{flags[-2]} only changes the sampled reward"):
            _config("--out", "r", "--algo", "gcbf", *flags)
    cfg = _config("--out", "r", "--shield", "--intervention-penalty", "0.02", "--critic-target", "returns")
    assert (cfg.env.intervention_penalty, cfg.model_based.critic_target) == (0.02, "returns")
    named = deviations_from_paper(dataclasses.asdict(cfg))
    assert "each action the monitor changed costs 0.02 in the env reward" in named
    assert any("critic regressed on sampled returns" in d for d in named)
    assert _config("--out", "r", "--algo", "cpo", "--failure-penalty", "2").env.failure_penalty == 2.0
    with pytest.raises(ValueError, match="--critic-target needs a model-based algorithm"):
        _config("--out", "r", "--algo", "cpo", "--critic-target", "returns")


@pytest.mark.parametrize("kl", ["0", "-0.01", "0.5"])
def test_a_kl_radius_outside_its_range_is_refused(kl):
    with pytest.raises(ValueError, match="target_kl must be in"):
        _config("--out", "r", "--target-kl", kl)


def test_shielded_training_can_release_its_stops_as_the_controller():
    cfg = _config("--out", "r", "--shield", "--shield-release-after", "5")
    assert cfg.env.shield_release_after == 5
    named = deviations_from_paper(dataclasses.asdict(cfg))
    assert (
        "sampled behind the runtime monitor and limiter chain, a monitor stop released after 5 passing decisions"
        in (named)
    )
    assert any(
        d.endswith("a monitor stop ending the episode")
        for d in deviations_from_paper(dataclasses.asdict(_config("--out", "r", "--shield")))
    )
    with pytest.raises(ValueError, match="need shield"):
        _config("--out", "r", "--shield-release-after", "5")
    with pytest.raises(ValueError, match="0..100 decisions"):
        _config("--out", "r", "--shield", "--shield-release-after", "-1")


def test_a_shield_share_reaches_the_env_and_the_deviations():
    cfg = _config("--out", "r", "--shield", "--shield-share", "0.5")
    assert cfg.env.shield_share == 0.5
    assert any("limiter chain in 0.5 of the episodes" in d for d in deviations_from_paper(dataclasses.asdict(cfg)))
