"""Gymnasium environment of the paper's intersection task on the twin's SUMO world (in-process libsumo).

Observation: the core's 41-number layout. Action: [-1, 1]^2, scaled as the
paper (0.4 rad steering, 3 a - 1 m/s^2). The ego is integrated with the
core bicycle model (simulation parameters) and placed in SUMO every step, so
the random traffic reacts to it. Reward: -0.01 x the paper's tracking cost.
`info` carries the safety-gymnasium `cost` (1 on a step with any violation),
the paper's `violation` distance, the constraint values `h`, the `outcome`,
and `model_state`: what the model-based learners need to roll the
differentiable model out from this state (ego, route, relevant vehicles
and their predictor routes).

Episodes end on collision, leaving the road, running a red light, reaching
the exit (25 m past the junction), or after `max_steps` (200) steps.
"""
from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from twin.world import SumoWorld, WorldConfig

from ..core import constraints, dynamics, geometry
from ..core.action import SIM_ACTION_SCALING
from ..core.observation import N_RELEVANT, OBS_DIM, build_observation, select_relevant, speed_error
from ..core.paths import STRAIGHT_LENGTH, PathTracker, get_path, path_index, reference_paths
from ..core.reward import reward as tracking_reward

ROUTES = tuple((p.movement, p.exit_lane) for p in reference_paths())
MODEL_STATE_DIM = 6 + 1 + N_RELEVANT * 4 + N_RELEVANT * 2
OUTCOMES = ("running", "collision", "left_road", "red_light", "reached", "time_limit")


@dataclass(frozen=True)
class EnvConfig:
    flow_vph: float = 300.0  # random traffic per O-D pair (the authors use 800; lower keeps SUMO fast)
    warmup_s: float = 60.0
    light: str = "green"  # held green for the ego's approach, as in the authors' training
    max_steps: int = 200
    start_s: tuple[float, float] = (0.0, 15.0)  # m along the path, drawn uniformly
    start_v: tuple[float, float] = (2.0, 8.0)  # m/s

    def __post_init__(self) -> None:
        lo, hi = self.start_v
        if not 0.0 <= lo <= hi <= 12.0:
            raise ValueError(f"start_v must satisfy 0 <= lo <= hi <= 12 m/s, got {self.start_v}")


def split_model_state(ms: torch.Tensor):
    """(ego [..., 6], path index [...], vehicles [..., 8, 4], routes [..., 8, 2]) from a model_state batch."""
    ego = ms[..., :6]
    path = ms[..., 6].long()
    veh = ms[..., 7 : 7 + N_RELEVANT * 4].reshape(*ms.shape[:-1], N_RELEVANT, 4)
    routes = ms[..., 7 + N_RELEVANT * 4 :].reshape(*ms.shape[:-1], N_RELEVANT, 2)
    return ego, path, veh, routes


class IntersectionEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig = EnvConfig(), route: tuple[str, int] | None = None) -> None:
        self.config = config
        self.fixed_route = route
        self.observation_space = gym.spaces.Box(-1e4, 1e4, (OBS_DIM,), np.float32)  # scaled: O(1) in practice
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.world = SumoWorld(WorldConfig(flow_vph=config.flow_vph, warmup_s=config.warmup_s, light=config.light))
        self.tracker = PathTracker(torch.float64)
        self._seeded_world = False
        self.route = ROUTES[0]
        self.state = torch.zeros(6, dtype=torch.float64)

    def close(self) -> None:
        self.world.close()

    # -- helpers --------------------------------------------------------------
    def _relevant(self):
        traffic = self.world.traffic_arrays()
        s = self.state
        veh, routes, _ = select_relevant(float(s[3]), float(s[4]), self.route[0], traffic)
        return traffic, torch.from_numpy(veh), torch.from_numpy(routes)

    def _observe(self):
        traffic, veh, routes = self._relevant()
        s = self.state
        lat, head, prog = self.tracker.track(s[3], s[4], s[5], self.path_idx)
        obs = build_observation(s, torch.stack([lat, head, speed_error(s[0])]), veh).numpy().astype(np.float32)
        model_state = np.concatenate([s.numpy(), [self.path_idx], veh.numpy().ravel(), routes.numpy().ravel()]).astype(np.float32)
        return obs, traffic, veh, (lat, head, prog), model_state

    # -- gym API --------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or not self._seeded_world:
            # A seed restarts SUMO with it (same seed, same episode); later resets continue the traffic.
            self.world.reset(seed=int(self.np_random.integers(2**31 - 1)))
            self._seeded_world = True
        options = options or {}
        route = options.get("route") or self.fixed_route
        self.route = tuple(route) if route else ROUTES[int(self.np_random.integers(len(ROUTES)))]
        self.path_idx = path_index(*self.route)
        path = get_path(*self.route)
        x, y, phi = path.point_at(float(self.np_random.uniform(*self.config.start_s)))
        self.state = torch.tensor([self.np_random.uniform(*self.config.start_v), 0.0, 0.0, x, y, phi], dtype=torch.float64)
        self.reached_s = path.length - STRAIGHT_LENGTH + 25.0
        self.steps = 0
        self.world.add_ego(*self.route)
        self.world.place_ego(x, y, phi, float(self.state[0]))
        self.world.step()
        obs, _, _, _, model_state = self._observe()
        return obs, {"route": self.route, "model_state": model_state}

    def step(self, action):
        a = torch.as_tensor(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        u = SIM_ACTION_SCALING.to_physical(a)
        self.state = dynamics.step(self.state, u)
        s = self.state
        self.world.place_ego(float(s[3]), float(s[4]), float(s[5]), float(s[0]))
        self.world.step()
        self.steps += 1
        obs, traffic, veh8, (lat, head, prog), model_state = self._observe()
        r = float(tracking_reward(s[0], lat, head, s[2], u[0], u[1]))
        # Safety against every vehicle in the world (not only the 8 the policy sees).
        if len(traffic):
            veh_all = torch.from_numpy(np.stack([traffic.x, traffic.y, traffic.v, traffic.phi], axis=-1))
            dist = constraints.pair_distances(s, veh_all)
        else:
            dist = torch.full((1,), 1e3, dtype=torch.float64)
        h_road = constraints.road_constraints(s)
        h = torch.cat([constraints.vehicle_constraints(s, veh8, constraints.D_SAFE_COUNT), h_road])
        violation = float(constraints.violation_distance(dist))
        off_road = bool((h_road > constraints.ROAD_MARGIN).any())  # h = margin - signed distance: off the road past the margin
        cost = float(float(dist.min()) < constraints.D_SAFE_COUNT or bool((h_road > 0).any()))
        outcome = "running"
        if float(dist.min()) < constraints.D_COLLISION:
            outcome = "collision"
        elif off_road:
            outcome = "left_road"
        elif self._ran_red_light(s):
            outcome = "red_light"
        elif float(prog) >= self.reached_s:
            outcome = "reached"
        terminated = outcome != "running"
        truncated = not terminated and self.steps >= self.config.max_steps
        if truncated:
            outcome = "time_limit"
        info = {"cost": cost, "violation": violation, "h": h.numpy().astype(np.float32), "outcome": outcome,
                "min_distance": float(dist.min()), "model_state": model_state, "route": self.route}
        return obs, r, terminated, truncated, info

    def _ran_red_light(self, s: torch.Tensor) -> bool:
        """Entering the junction from the south while the ego's light is red."""
        y = float(s[4])
        return -geometry.JUNCTION_HALF < y < -geometry.JUNCTION_HALF + 2.0 and self.world.light().get("south") == "red"


def make_env(config: EnvConfig = EnvConfig(), route: tuple[str, int] | None = None) -> IntersectionEnv:
    return IntersectionEnv(config, route)


def make_vector_env(n: int, config: EnvConfig = EnvConfig()) -> gym.vector.VectorEnv:
    """n environments in n processes (each libsumo instance needs its own process)."""
    return gym.vector.AsyncVectorEnv([lambda: IntersectionEnv(config) for _ in range(n)], context="spawn",
                                     autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
