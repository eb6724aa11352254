"""The policy step (observation + policy network) compiled ahead of time against the TorchScript one."""

import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from vehicle_ctrl import compiled
from vehicle_ctrl.core.action import SIM_ACTION_SCALING
from vehicle_ctrl.core.observation import N_RELEVANT
from vehicle_ctrl.policy.format import load_policy, save_policy
from vehicle_ctrl.policy.step import build_policy_step

REPO = Path(__file__).resolve().parents[1]


def _scenes(n):
    rng = np.random.default_rng(5)
    for _ in range(n):
        state = torch.tensor(
            [
                rng.uniform(0, 12),
                rng.uniform(-0.5, 0.5),
                rng.uniform(-0.3, 0.3),
                rng.uniform(-10, 10),
                rng.uniform(-40, 20),
                rng.uniform(-math.pi, math.pi),
            ],
            dtype=torch.float64,
        )
        vehicles = torch.from_numpy(
            np.c_[
                rng.uniform(-60, 60, (N_RELEVANT, 2)),
                rng.uniform(0, 12, N_RELEVANT),
                rng.uniform(-math.pi, math.pi, N_RELEVANT),
            ]
        )
        yield state, torch.tensor(int(rng.integers(0, 9))), vehicles


def test_compiled_policy_step_agrees_with_torchscript_and_loads_from_the_cache(monkeypatch, tmp_path):
    # A real AOTInductor build (about 15 s here) of the shipped policy's network with the observer.
    monkeypatch.setenv("VEHICLE_CTRL_CACHE", str(tmp_path))
    policy = load_policy(REPO / "models" / "gcbf_mbpo")
    builds = []
    compiled, backend = build_policy_step(policy, "compile", on_build=lambda: builds.append(1))
    assert backend == "compile" and builds == [1] and len(list(tmp_path.rglob("policy_step-*.pt2"))) == 1
    reference, _ = build_policy_step(policy, "torchscript")
    actions = []
    for scene in _scenes(50):
        obs, progress, a0, a1 = compiled(*scene)
        want_obs, want_progress, w0, w1 = reference(*scene)
        assert obs.dtype == np.float32 and np.array_equal(obs, want_obs)
        assert progress == want_progress
        assert (a0, a1) == pytest.approx((w0, w1), abs=1e-5)
        actions.append((a0, a1))
    assert np.ptp(np.array(actions), axis=0).min() > 0.1  # the scenes really drive the network
    # Started again: the package is loaded and checked, not rebuilt.
    again, backend = build_policy_step(policy, "compile", on_build=lambda: builds.append(1))
    assert backend == "compile" and builds == [1]
    scene = next(_scenes(1))
    assert again(*scene)[2:] == compiled(*scene)[2:]


class CountingPolicy(torch.nn.Module):
    """A valid policy with a data-dependent loop, which TorchScript runs and the converter to export rejects."""

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        i = 0
        while i < 40 and bool(obs[0, i] > 0.0):
            i += 1
        out = torch.zeros(1, 2)
        out[0, 1] = float(i) / 41.0
        return out


def test_a_network_the_converter_cannot_take_falls_back_to_torchscript(monkeypatch, tmp_path, caplog):
    from vehicle_ctrl.runtime.service import prepare

    monkeypatch.setenv("VEHICLE_CTRL_CACHE", str(tmp_path / "cache"))
    path = save_policy(
        CountingPolicy(),
        tmp_path / "counting",
        name="counting",
        algorithm="test",
        alpha=0.3,
        m=3,
        scaling=SIM_ACTION_SCALING,
    )
    policy = load_policy(path)
    with caplog.at_level(logging.WARNING):
        step, backend = build_policy_step(policy, "compile")
    assert backend == "torchscript" and "policy backend 'compile' failed" in caplog.text
    assert not list((tmp_path / "cache").rglob("*.pt2"))
    obs, _, a0, a1 = step(*next(_scenes(1)))
    assert obs.shape == (41,) and (a0, a1) == policy.act(obs)
    # An install that asked for the compiled step learns that it did not get it.
    config = tmp_path / "ctrl.toml"
    config.write_text(f'[policy]\npath = "{tmp_path / "counting"}"\nbackend = "compile"\n[monitor]\nenabled = false\n')
    assert prepare(str(config)) == 1


def test_a_compiled_packages_key_covers_every_module_its_builder_imports(tmp_path, monkeypatch):
    closure = compiled.source_closure("vehicle_ctrl.safety.monitor")
    # the braking tail's module, which the monitor's graph contains and a hand-kept list once left off
    assert {"vehicle_ctrl.core.backup", "vehicle_ctrl.core.constraints", "vehicle_ctrl.core.predictor"} <= set(closure)
    assert not any(m.startswith(("vehicle_ctrl.runtime", "vehicle_ctrl.learn")) for m in closure)
    assert "vehicle_ctrl.policy.format" in compiled.source_closure("vehicle_ctrl.policy.step")
    example = (torch.zeros(3),)
    before = compiled.package_key("vehicle_ctrl.safety.monitor", {}, example)
    backup_file = Path(compiled.importlib.util.find_spec("vehicle_ctrl.core.backup").origin)
    changed = tmp_path / "backup.py"
    changed.write_bytes(backup_file.read_bytes() + b"\n# changed\n")
    real_find_spec = compiled.importlib.util.find_spec

    def find_spec(name, *args):
        spec = real_find_spec(name, *args)
        if name == "vehicle_ctrl.core.backup":
            spec = compiled.importlib.util.spec_from_file_location(name, changed)
        return spec

    monkeypatch.setattr(compiled.importlib.util, "find_spec", find_spec)
    assert compiled.package_key("vehicle_ctrl.safety.monitor", {}, example) != before
