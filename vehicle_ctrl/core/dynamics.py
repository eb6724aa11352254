"""Ego dynamics: the numerically stable dynamic bicycle model.

Ge, Li, Sun, Zheng, "Numerically stable dynamic bicycle model for
discrete-time control" (arXiv 2011.09612). Its backward-Euler treatment of
the lateral dynamics keeps both denominators away from zero for every
v_x >= 0, so the model stays finite through stops and restarts, which the
forward-Euler bicycle model does not.

State [..., 6] = (v_x, v_y, r, x, y, phi); action [..., 2] = (front wheel
angle rad, longitudinal acceleration m/s^2). Pure torch, batched,
differentiable, works in float32 and float64.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

STATE_DIM = 6
ACTION_DIM = 2
V_MAX = 35.0  # the model's speed range is [0, 35] m/s


@dataclass(frozen=True)
class VehicleParams:
    """Tyre cornering stiffness (negative convention), axle distances, mass, yaw inertia."""

    c_f: float  # N/rad
    c_r: float  # N/rad
    a: float  # m, CG to front axle
    b: float  # m, CG to rear axle
    mass: float  # kg
    i_z: float  # kg m^2

    @property
    def wheelbase(self) -> float:
        return self.a + self.b

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


SIM_PARAMS = VehicleParams(c_f=-128915.5, c_r=-85943.6, a=1.06, b=1.85, mass=1412.0, i_z=1536.7)
REAL_CAR_PARAMS = VehicleParams(c_f=-155495.0, c_r=-155495.0, a=1.19, b=1.46, mass=1520.0, i_z=2642.0)
PARAMETER_SETS = {"sim": SIM_PARAMS, "real": REAL_CAR_PARAMS}


def step(
    state: torch.Tensor, action: torch.Tensor, params: VehicleParams | None = None, dt: float = 0.1
) -> torch.Tensor:
    """One step of length dt; returns the next state with v_x kept in [0, V_MAX]."""
    p = SIM_PARAMS if params is None else params
    v_x, v_y, r, x, y, phi = state.unbind(-1)
    delta, a_x = action.unbind(-1)
    m, cf, cr, a, b, iz = p.mass, p.c_f, p.c_r, p.a, p.b, p.i_z
    lf_cf_minus = a * cf - b * cr

    v_x_next = (v_x + dt * (a_x + v_y * r)).clamp(0.0, V_MAX)
    v_y_next = (m * v_y * v_x + dt * lf_cf_minus * r - dt * cf * delta * v_x - dt * m * v_x * v_x * r) / (
        m * v_x - dt * (cf + cr)
    )
    r_next = (-iz * r * v_x - dt * lf_cf_minus * v_y + dt * a * cf * delta * v_x) / (
        dt * (a * a * cf + b * b * cr) - iz * v_x
    )
    cos_phi, sin_phi = torch.cos(phi), torch.sin(phi)
    x_next = x + dt * (v_x * cos_phi - v_y * sin_phi)
    y_next = y + dt * (v_x * sin_phi + v_y * cos_phi)
    phi_next = phi + dt * r
    return torch.stack([v_x_next, v_y_next, r_next, x_next, y_next, phi_next], dim=-1)


def rollout(
    state: torch.Tensor, actions: torch.Tensor, params: VehicleParams | None = None, dt: float = 0.1
) -> torch.Tensor:
    """States after each action of `actions` [..., T, 2]; returns [..., T, 6] (s_1 .. s_T)."""
    states = []
    s = state
    for k in range(actions.shape[-2]):
        s = step(s, actions[..., k, :], params, dt)
        states.append(s)
    return torch.stack(states, dim=-2)
