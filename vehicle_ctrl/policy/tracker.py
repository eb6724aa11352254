"""The rule-based baseline policy: pure pursuit on the tracking errors plus speed keeping.

A TorchScript module over the same 41-number observation as the learned
policies, so the runtime treats both alike. It is a labelled baseline, not a
learned policy: it ignores other vehicles and relies on the GCBF monitor for
every avoidance. `python -m vehicle_ctrl.policy.tracker` rewrites
models/tracker_baseline.pt and its metadata.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..core.action import SIM_ACTION_SCALING
from ..core.dynamics import SIM_PARAMS
from ..core.observation import OBS_LAYOUT
from ..core.paths import TARGET_SPEED
from ..resources import CHECKOUT
from .format import save_policy

MODELS_DIR = CHECKOUT / "models"  # rewritten in the source checkout, from which wheels ship it


class TrackerBaseline(torch.nn.Module):
    """Pure pursuit toward a point `lookahead` ahead on the (locally straight) path."""

    def __init__(self) -> None:
        super().__init__()
        scale = [f.scale for f in OBS_LAYOUT]
        self.v_scale = scale[0]
        self.lat_scale = scale[6]
        self.head_scale = scale[7]
        self.dv_scale = scale[8]
        self.wheelbase = SIM_PARAMS.wheelbase
        self.steer_scale = SIM_ACTION_SCALING.steer_scale
        self.accel_scale = SIM_ACTION_SCALING.accel_scale
        self.accel_offset = SIM_ACTION_SCALING.accel_offset
        self.speed_gain = 0.8
        self.min_lookahead = 4.0
        self.lookahead_time = 0.8

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        v = obs[:, 0] / self.v_scale
        lateral = obs[:, 6] / self.lat_scale
        heading = obs[:, 7] / self.head_scale
        speed_error = obs[:, 8] / self.dv_scale
        lookahead = torch.clamp(v * self.lookahead_time, min=self.min_lookahead)
        alpha = torch.atan2(-lateral, lookahead) - heading
        delta = torch.atan(2.0 * self.wheelbase * torch.sin(alpha) / lookahead)
        accel = -self.speed_gain * speed_error
        a0 = torch.clamp(delta / self.steer_scale, -1.0, 1.0)
        a1 = torch.clamp((accel - self.accel_offset) / self.accel_scale, -1.0, 1.0)
        return torch.stack([a0, a1], dim=-1)


def export(out: Path = MODELS_DIR / "tracker_baseline") -> Path:
    return save_policy(
        TrackerBaseline(),
        out,
        name="tracker_baseline",
        algorithm="rule-based pure pursuit + speed keeping (baseline, not learned)",
        alpha=0.3,
        m=3,
        scaling=SIM_ACTION_SCALING,
        model_step=0.1,
        config={"target_speed": TARGET_SPEED, "speed_gain": 0.8, "min_lookahead_m": 4.0, "lookahead_time_s": 0.8},
    )


if __name__ == "__main__":
    print(export())
