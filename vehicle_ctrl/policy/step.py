"""The policy step of a decision: ego state and relevant vehicles -> observation, path progress, action.

`torchscript` runs the traced observer and the policy file's TorchScript
module one after the other, each through its interpreter. `compile` puts
both in one graph compiled ahead of time (`vehicle_ctrl/compiled.py`): the
TorchScript module is converted to an exported program first, which works
for the networks the training pipeline exports; a module it cannot convert,
compile or reproduce falls back to `torchscript` with a warning.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable

import numpy as np
import torch

from .. import compiled
from ..core.example import example_ego, example_vehicles
from ..core.observation import N_RELEVANT, OBS_DIM, Observer, traced_observer
from .format import LoadedPolicy

log = logging.getLogger(__name__)
# The modules whose code the compiled step contains (with the policy file's digest: the package's cache key).


class PolicyStep(torch.nn.Module):
    """(state [6], path index 0-d, vehicles [8, 4]) float64 -> (observation [41] float32, tracking [3], action [2]
    float32).
    """

    def __init__(self, network: torch.nn.Module) -> None:
        super().__init__()
        self.observer = Observer()
        self.network = network

    def forward(
        self, state: torch.Tensor, path: torch.Tensor, vehicles: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        obs, tracking = self.observer(state, path, vehicles)
        obs32 = obs.to(torch.float32)
        return obs32, tracking, self.network(obs32.unsqueeze(0))[0]


StepFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[np.ndarray, float, float, float]]


def build_policy_step(
    policy: LoadedPolicy, backend: str, on_build: Callable[[], None] | None = None
) -> tuple[StepFn, str]:
    """The step function for `backend` and the backend it really uses (`torchscript` after a failed compile)."""
    if backend == "compile":
        return compiled.compiled_or(
            "policy backend",
            lambda: _compiled_step(policy, on_build),
            "torchscript",
            lambda: _torchscript_step(policy),
            log,
        )
    return _torchscript_step(policy), "torchscript"


def _example() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return example_ego(), torch.tensor(0), example_vehicles(N_RELEVANT)


def _torchscript_step(policy: LoadedPolicy) -> StepFn:
    observer = traced_observer()
    with torch.inference_mode():
        for _ in range(3):  # the JIT profiles the first calls, then optimises (10-20 ms): at start-up, not in the loop
            observer(*_example())

    def step(state: torch.Tensor, path: torch.Tensor, vehicles: torch.Tensor) -> tuple[np.ndarray, float, float, float]:
        with torch.inference_mode():
            obs, tracking = observer(state, path, vehicles)
        obs32 = obs.numpy().astype(np.float32)
        a0, a1 = policy.act(obs32)
        return obs32, float(tracking[2]), a0, a1

    return step


def _compiled_step(policy: LoadedPolicy, on_build: Callable[[], None] | None) -> StepFn:
    from torch._export.converter import TS2EPConverter

    exporter_log = logging.getLogger("torch._export.non_strict_utils")  # notes that the batch of 1 is specialised
    level = exporter_log.level
    exporter_log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            network = TS2EPConverter(policy.module, (torch.zeros(1, OBS_DIM),)).convert().module()
    finally:
        exporter_log.setLevel(level)
    module = PolicyStep(network)  # no .eval(): the converted network refuses train(); nothing here depends on the mode
    example = _example()
    numbers = {"policy": policy.metadata.raw["weights_sha256"]}  # checked at load
    run = compiled.graph_runner("policy_step", module, example, __name__, numbers, on_build)

    def step(state: torch.Tensor, path: torch.Tensor, vehicles: torch.Tensor) -> tuple[np.ndarray, float, float, float]:
        obs, tracking, action = run(state, path, vehicles)
        return obs.numpy(), float(tracking[2]), float(action[0]), float(action[1])

    return step
