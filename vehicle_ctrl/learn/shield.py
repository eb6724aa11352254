"""The runtime guard in the training loop: sample behind the monitor and the limiter chain the policy will drive behind.

The shipped policy is only ever driven behind the GCBF monitor and the
limiter chain, but it was trained without either, so the states they lead
it into (standing mid-turn after a yield, level with a slow car it was kept
from cutting in on, a steering step it asked for and got a tenth of) are
states it has hardly seen, and there it drives on badly (the typical cases'
timeouts and fallback stops, docs/shipped-policy.md). With `EnvConfig.shield`,
every sampled action goes through the same two stages before the env applies
it, as in the controller: the monitor passes, replaces or yields, then the
limiter chain limits the result against the last applied command (steering
rate and jerk, which the env's envelope alone does not have; one decision
period, 0.1 s, apart). A monitor fallback ends the episode (outcome
`monitor_fallback`, a failure: `failure_penalty` applies), as the
controller's latched stop ends the drive, so the critic learns what leads
there.

Behind a shield a policy need never learn what the shield does for it: it
meets no collision in training, and on the car, where the monitor judges
the action before the limiter chain and the actuators lag, it leans on a
guard that is not perfect (`runs/r19`, docs/shipped-policy.md).
`EnvConfig.intervention_penalty` makes each changed action cost, as in
shielded RL with punishment (Alshiekh et al., 2018).

The model-based learners need nothing else: their policy gradient comes
from model rollouts of the policy's own actions from the sampled states, and
the critic learns the returns of what was driven (the guarded policy, the
system that ships). CPO's likelihood ratios would be of actions that were
not applied, so the shield is refused for it (`vehicle_ctrl/cli.py`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..core.action import SIM_ACTION_SCALING
from ..core.observation import all_vehicles
from ..safety.limiter import LimiterChain
from ..safety.monitor import FALLBACK, REPLACED, YIELDED, GcbfMonitor, MonitorConfig
from ..world.sumo_world import TrafficArrays

DECISION_PERIOD = 0.1  # s: the env's step, the controller's decision period
INTERVENTIONS = (REPLACED, YIELDED)  # the verdicts that change the policy's action


class TrainingShield:
    """`guard(state, action, traffic)`: the normalised action to apply and the monitor's verdict; `reset()` per
    episode."""

    def __init__(self, backend: str = "trace", on_build: Callable[[], None] | None = None) -> None:
        """`backend` as the env's kernels: compile (built once, before the workers start: `env.prepare_kernels`) or
        trace."""
        self.monitor = GcbfMonitor(MonitorConfig(backend=backend), scaling=SIM_ACTION_SCALING, on_build=on_build)
        self.limiter = LimiterChain()
        self.scaling = SIM_ACTION_SCALING
        self.reset()

    def reset(self, steer: float = 0.0, accel: float = 0.0) -> None:
        """The last applied command: at an episode's start the car's own (straight wheels, no acceleration)."""
        self.last = (steer, accel)

    def guard(self, state: torch.Tensor, action: torch.Tensor, traffic: TrafficArrays) -> tuple[torch.Tensor, str]:
        """`state` the env's ego [6], `action` normalised [2]; `traffic` every vehicle in the world."""
        ego = state.tolist()
        verdict = self.monitor.check(ego, self.scaling.to_physical(action).tolist(), *all_vehicles(traffic))
        if verdict.verdict == FALLBACK:  # it ends the episode; its action is never applied
            return action, verdict.verdict
        limited = self.limiter.apply(*verdict.action, *self.last, ego[0], DECISION_PERIOD)
        self.last = (limited.steer, limited.accel)
        applied = torch.tensor(self.last, dtype=torch.float64)
        return self.scaling.to_normalised(applied).clamp(-1.0, 1.0), verdict.verdict
