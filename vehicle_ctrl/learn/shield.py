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
from ..safety.monitor import FALLBACK, REPLACED, YIELDED, GcbfMonitor, MonitorConfig, Verdict
from ..safety.monitor_stop import STOPPED_SPEED, StopRelease
from ..world.sumo_world import TrafficArrays

DECISION_PERIOD = 0.1  # s: the env's step, the controller's decision period
INTERVENTIONS = (REPLACED, YIELDED)  # the verdicts that change the policy's action
STOPPING = "stopping"  # a latched monitor stop drives the car (release_after > 0)
CHANGED = (*INTERVENTIONS, FALLBACK, STOPPING)  # the verdicts whose applied action is not the policy's


class TrainingShield:
    """`guard(state, action, traffic)`: the normalised action to apply and the monitor's verdict; `reset()` per
    episode.

    With `release_after` > 0 a monitor fallback latches a stop instead of ending the episode, as in the controller
    (`runtime.stops`): at each decision the monitor's braking choice (`GcbfMonitor.brake`) drives the car, its
    steering held once the car stands, and the stop ends once the policy's own action has passed at that many
    decisions in a row (`StopRelease`, the controller's `[monitor] release_after`). Standing, it holds with the
    monitor's full braking where the controller eases to its `stop_hold`: the car stands either way.
    """

    def __init__(self, backend: str = "trace", release_after: int = 0, on_build: Callable[[], None] | None = None):
        """`backend` as the env's kernels: compile (built once, before the workers start: `env.prepare_kernels`) or
        trace."""
        self.monitor = GcbfMonitor(MonitorConfig(backend=backend), scaling=SIM_ACTION_SCALING, on_build=on_build)
        self.limiter = LimiterChain()
        self.scaling = SIM_ACTION_SCALING
        self.release = StopRelease(release_after)
        self.reset()

    @property
    def releases(self) -> bool:
        return self.release.release_after > 0

    def reset(self, movement: str | None = None, steer: float = 0.0, accel: float = 0.0) -> None:
        """The episode's ego movement, and the last applied command: at an episode's start the car's own (straight
        wheels, no acceleration)."""
        if movement is not None:
            self.monitor.drive_route(movement)
        self.last = (steer, accel)
        self.stopping = False
        self.release.passes = 0

    def guard(self, state: torch.Tensor, action: torch.Tensor, traffic: TrafficArrays) -> tuple[torch.Tensor, str]:
        """`state` the env's ego [6], `action` normalised [2]; `traffic` every vehicle in the world."""
        ego, (vehicles, routes) = state.tolist(), all_vehicles(traffic)
        proposed = self.scaling.to_physical(action).tolist()
        if self.stopping:
            stop = self.monitor.brake(ego, self.last[0], vehicles, routes)
            verdict = self.monitor.check(ego, proposed, vehicles, routes, otherwise=stop)
            if not self.release.release_due(ego[0], verdict.verdict):
                return self._stop_step(ego, stop), STOPPING
            self.stopping = False
        else:
            verdict = self.monitor.check(ego, proposed, vehicles, routes)
            if verdict.verdict == FALLBACK:
                if not self.releases:  # it ends the episode; its action is never applied
                    return action, verdict.verdict
                self.stopping, self.release.passes = True, 0
                return self._stop_step(ego, verdict), FALLBACK
        return self._apply(*verdict.action, ego[0]), verdict.verdict

    def _stop_step(self, ego: list[float], choice: Verdict) -> torch.Tensor:
        """The stop's command: the monitor's braking choice, the steering held once the car stands."""
        steer = self.last[0] if ego[0] < STOPPED_SPEED else choice.action[0]
        return self._apply(steer, choice.action[1], ego[0])

    def _apply(self, steer: float, accel: float, speed: float) -> torch.Tensor:
        """Through the limiter chain against the last applied command; remembered, and returned normalised."""
        limited = self.limiter.apply(steer, accel, *self.last, speed, DECISION_PERIOD)
        self.last = (limited.steer, limited.accel)
        return self.scaling.to_normalised(torch.tensor(self.last, dtype=torch.float64)).clamp(-1.0, 1.0)
