"""The runtime GCBF monitor in the training loop: sample with the guard the policy will drive behind.

The shipped policy is only ever driven behind the monitor, but it was
trained without it, so the states the monitor leads it into (standing
mid-turn after a yield, level with a slow car it was kept from cutting in
on) are states it has hardly seen, and there it drives on badly (the
typical cases' timeouts and fallback stops, docs/shipped-policy.md). With
`EnvConfig.shield`, every sampled action goes through the same monitor
before the env applies it, as in the controller: passed, replaced or
yielded. A monitor fallback ends the episode (outcome `monitor_fallback`,
a failure: `failure_penalty` applies), as the controller's latched stop
ends the drive, so the critic learns what leads there.

The model-based learners need nothing else: their policy gradient comes
from model rollouts of the policy's own actions from the sampled states, and
the critic learns the returns of what was driven (the guarded policy, the
system that ships). CPO's likelihood ratios would be of actions that were
not applied, so the shield is refused for it (`vehicle_ctrl/cli.py`).

Not the runtime's limiter chain: the env applies the car's steering envelope
to whatever action it gets, the monitor's included.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from twin.world import TrafficArrays

from ..core.action import SIM_ACTION_SCALING
from ..core.observation import ROUTE_TABLE
from ..safety.monitor import FALLBACK, PASSED, GcbfMonitor, MonitorConfig


class TrainingShield:
    """`guard(state, action)`: the normalised action to apply and the monitor's verdict."""

    def __init__(self, backend: str = "trace", on_build: Callable[[], None] | None = None) -> None:
        """`backend` as the env's kernels: compile (built once, before the workers start: `env.prepare_kernels`) or trace."""
        self.monitor = GcbfMonitor(MonitorConfig(backend=backend), scaling=SIM_ACTION_SCALING, on_build=on_build)
        self.scaling = SIM_ACTION_SCALING

    def guard(self, state: torch.Tensor, action: torch.Tensor, traffic: TrafficArrays) -> tuple[torch.Tensor, str]:
        """`state` the env's ego [6], `action` normalised [2]; `traffic` every vehicle in the world."""
        if len(traffic):
            vehicles = np.stack([traffic.x, traffic.y, traffic.v, traffic.phi], axis=-1)
            routes = ROUTE_TABLE[traffic.approach, traffic.movement]
        else:
            vehicles, routes = np.zeros((0, 4)), np.zeros((0, 2))
        proposed = self.scaling.to_physical(action).tolist()
        verdict = self.monitor.check(state.tolist(), proposed, vehicles, routes)
        if verdict.verdict in (PASSED, FALLBACK):  # a fallback ends the episode; its action is never applied
            return action, verdict.verdict
        chosen = torch.tensor(verdict.action, dtype=torch.float64)
        return self.scaling.to_normalised(chosen).clamp(-1.0, 1.0), verdict.verdict
