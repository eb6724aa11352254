"""Gymnasium environment of the paper's intersection task on the twin's SUMO world (in-process libsumo).

Observation: the core's 41-number layout. Action: [-1, 1]^2, scaled as the paper (0.4 rad steering, 3 a - 1 m/s^2),
the steering then clamped to the car's envelope at the current speed (`core.action.SteerEnvelope`, the limiter
chain's angle and lateral-acceleration limits). The ego is integrated with the core bicycle model (simulation
parameters) and placed in SUMO every step, so the random traffic reacts to it. Reward: -0.01 x the paper's tracking
cost. `info` carries the safety-gymnasium `cost` (1 on a step with any violation), the paper's `violation` distance,
the constraint values `h`, the `outcome`, and `model_state`: what the model-based learners need to roll the
differentiable model out from this state (ego, route, relevant vehicles and their predictor routes).

Episodes end on collision, leaving the road, running a red light, reaching the exit (25 m past the junction), or after
`max_steps` (200) steps. Each starts with the ego's lane cleared around its start point (`SumoWorld.clear_start`): no
episode begins in a collision it cannot avoid. The reward is negative at every step, so an episode that ends early, in
a collision too, loses less of it than one that drives on: `failure_penalty` (ours, 0 as in the paper) takes that
incentive away. With `conflicts` > 0, that share of the episodes also gets one vehicle that cuts across the ego's path
without yielding, as in the typical cases (`conflicts.py`); `info["conflict"]` at reset names its stream. With
`slow_leaders` > 0, that share gets a slow vehicle just ahead in the ego's lane, as three of the cases do;
`info["slow_leader"]` at reset is its speed. With `flow_range`, every `flow_redraw_every` episodes SUMO is loaded anew
with traffic drawn from that range (none in `empty_share` of the loads); `reset(options={"flow_vph": ...})` loads it
with the given traffic; `info["flow_vph"]` at reset is the episode's. `reset(options={"scenario": ...})` (one of
`SCENARIOS`) sets what an episode gets instead of the shares: random traffic alone, a conflict, a slow leader, or a
stopped queue ahead that moves off as the ego comes near (the fixed evaluation suites, `suites.py`); `info["queue"]`
is its length. With `shield` (ours), every action goes through the runtime GCBF monitor and limiter chain first
(`shield.py`); `info["monitor"]` is the monitor's verdict, a monitor stop ends the episode as the failure
`monitor_fallback` (or is driven and released as the controller's: `shield_release_after`), and `intervention_penalty`
is taken off each step whose action the monitor changed; with `shield_share` < 1 only that share of the episodes is
driven behind it (`info["monitor"]` is "off" in the others).
"""

from __future__ import annotations

import logging
import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from .. import compiled
from ..core import constraints, dynamics, geometry
from ..core.action import SIM_ACTION_SCALING, STEER_ENVELOPE
from ..core.example import example_ego, example_vehicles
from ..core.observation import N_RELEVANT, OBS_DIM, Observer, select_relevant
from ..core.paths import STRAIGHT_LENGTH, get_path, path_index, reference_paths
from ..core.reward import reward as tracking_reward
from ..safety.monitor import FALLBACK
from ..world.sumo_world import SumoWorld, WorldConfig, checked_flow
from .conflicts import draw_conflict, draw_slow_leader, draw_stopped_queue
from .shield import CHANGED, TrainingShield

ROUTES = tuple((p.movement, p.exit_lane) for p in reference_paths())
MODEL_STATE_DIM = 6 + 1 + N_RELEVANT * 4 + N_RELEVANT * 2
SCENARIOS = ("random", "conflict", "slow_leader", "stopped_queue")  # what reset(options={"scenario": ...}) can ask for
OUTCOMES = ("running", "collision", "left_road", "red_light", "monitor_fallback", "reached", "time_limit")
FAILURES = ("collision", "left_road", "red_light", "monitor_fallback")
KERNEL_BACKENDS = ("trace", "compile")
VEHICLES_COMPILED = 192  # vehicle rows of the compiled assessment (padded); a step with more runs the traced one
NOBODY = (1e3, 1e3, 0.0, 0.0)  # the padding vehicle: far away, still
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EnvConfig:
    flow_vph: float = 800.0  # random traffic per O-D pair, as the authors'
    # ours: the traffic instead drawn uniformly from this range (veh/h), anew every `flow_redraw_every` episodes
    flow_range: tuple[float, float] | None = None
    flow_redraw_every: int = 10
    # ours: share of the SUMO loads with no random traffic at all (a range's low draws still leave vehicles in view)
    empty_share: float = 0.0
    # Share of that traffic that ignores right of way (the typical cases' aggressive vehicles)
    non_yielding: float = 0.0
    conflicts: float = 0.0  # share of episodes with one vehicle timed to cut across the ego's path (learn/conflicts.py)
    slow_leaders: float = 0.0  # share of episodes with a slow vehicle just ahead in the ego's lane (learn/conflicts.py)
    # Subtracted from the reward of a step that ends in a failure (FAILURES; ours, the paper: 0)
    failure_penalty: float = 0.0
    shield: bool = False  # ours: every action through the runtime monitor and limiter chain first (shield.py)
    intervention_penalty: float = 0.0  # ours, with shield: reward lost by a step whose action the monitor changed
    # With shield: a monitor stop driven and released after N passing decisions, as the controller's; 0: it ends the
    # episode, as in distillation's guarded episodes
    shield_release_after: int = 0
    shield_share: float = 1.0  # with shield: the share of episodes behind it, the others alone (ours)
    # The held-red queues are cut behind their heads (vehicle_ctrl.world.sumo_world.WorldConfig; 0: never)
    queue_keep_m: float = 50.0
    warmup_s: float = 60.0
    light: str = "green"  # held green for the ego's approach, as in the authors' training
    max_steps: int = 200
    start_s: tuple[float, float] = (0.0, 15.0)  # m along the path, drawn uniformly
    start_v: tuple[float, float] = (2.0, 8.0)  # m/s
    kernels: str = "compile"  # the per-step graphs: compile (AOTInductor, see step_kernels) | trace

    def __post_init__(self) -> None:
        lo, hi = self.start_v
        if not 0.0 <= lo <= hi <= 12.0:
            raise ValueError(f"start_v must satisfy 0 <= lo <= hi <= 12 m/s, got {self.start_v}")
        if not 0.0 <= self.failure_penalty <= 100.0:
            raise ValueError(f"failure_penalty must be in [0, 100], got {self.failure_penalty}")
        if not 0.0 <= self.intervention_penalty <= 10.0:
            raise ValueError(f"intervention_penalty must be in [0, 10], got {self.intervention_penalty}")
        if not 0 <= self.shield_release_after <= 100:
            raise ValueError(f"shield_release_after must be in 0..100 decisions, got {self.shield_release_after}")
        if not 0.0 <= self.shield_share <= 1.0:
            raise ValueError(f"shield_share must be a share of episodes in [0, 1], got {self.shield_share}")
        if (self.intervention_penalty or self.shield_release_after or self.shield_share < 1.0) and not self.shield:
            raise ValueError("intervention_penalty, shield_release_after and shield_share need shield")
        for share in ("conflicts", "slow_leaders", "empty_share"):
            if not 0.0 <= getattr(self, share) <= 1.0:
                raise ValueError(f"{share} must be a share in [0, 1], got {getattr(self, share)}")
        if self.flow_range is not None:
            lo, hi = self.flow_range
            if not 0.0 <= lo <= hi:
                raise ValueError(f"flow_range must satisfy 0 <= lo <= hi veh/h, got {self.flow_range}")
            checked_flow(hi)
        if self.flow_redraw_every < 1:
            raise ValueError(f"flow_redraw_every must be at least 1 episode, got {self.flow_redraw_every}")
        self.world_config()  # the world's own checks (flow_vph, non_yielding, queue_keep_m)
        if self.kernels not in KERNEL_BACKENDS:
            raise ValueError(f"kernels must be trace or compile, got {self.kernels!r}")

    def world_config(self) -> WorldConfig:
        return WorldConfig(
            flow_vph=self.flow_vph,
            warmup_s=self.warmup_s,
            light=self.light,
            non_yielding=self.non_yielding,
            queue_keep_m=self.queue_keep_m,
        )


def split_model_state(ms: torch.Tensor):
    """(ego [..., 6], path index [...], vehicles [..., 8, 4], routes [..., 8, 2]) from a model_state batch."""
    ego = ms[..., :6]
    path = ms[..., 6].long()
    veh = ms[..., 7 : 7 + N_RELEVANT * 4].reshape(*ms.shape[:-1], N_RELEVANT, 4)
    routes = ms[..., 7 + N_RELEVANT * 4 :].reshape(*ms.shape[:-1], N_RELEVANT, 2)
    return ego, path, veh, routes


def _advance(state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """The ego's next state under a normalised action, steering within the car's envelope; the physical action rides
    along as [6:8].
    """
    u = STEER_ENVELOPE.apply(SIM_ACTION_SCALING.to_physical(action), state[0])
    return torch.cat([dynamics.step(state, u), u])


class _Assess(torch.nn.Module):
    """Everything the env computes from the ego after a SUMO step, in one graph.

    Returns (observation [41], h [8 * 4 + 2], scalars [5] = reward, the
    nearest centre-pair distance to any vehicle, the paper's violation, arc
    length along the path, the worst road h).
    """

    def __init__(self) -> None:
        super().__init__()
        self.observer = Observer()

    def forward(self, state, u, path, veh8, veh_all):
        obs, tracking = self.observer(state, path, veh8)
        lat, head, prog = tracking.unbind()
        r = tracking_reward(state[0], lat, head, state[2], u[0], u[1])
        dist = constraints.pair_distances(state, veh_all)
        h_road = constraints.road_constraints(state)
        h = torch.cat([constraints.vehicle_constraints(state, veh8, constraints.D_SAFE_COUNT), h_road])
        scalars = torch.stack([r, dist.min(), constraints.violation_distance(dist), prog, h_road.max()])
        return obs, h, scalars


class _Advance(torch.nn.Module):
    """`_advance` as a module, for export."""

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return _advance(state, action)


@dataclass(frozen=True)
class StepKernels:
    """The env's two graphs per step: `advance(state, action)` and `assess(state, u, path, veh8, veh_all)`."""

    advance: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    assess: Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
    backend: str


def step_kernels(backend: str = "compile", on_build: Callable[[], None] | None = None) -> StepKernels:
    """The per-step graphs, compiled ahead of time or traced.

    The env is dominated by per-op overhead on tiny tensors (about 180 ops a
    step). Traced graphs run the same core functions in less than half of
    eager mode's time; compiled ones (`vehicle_ctrl/compiled.py`, cached like
    the controller's) in about a tenth of the traced time (bench/env_steps.py).
    Compiled graphs have fixed shapes, so the vehicles are padded to
    `VEHICLES_COMPILED` far-away ones. Without a compiler: traced, with a warning.
    `on_build` is called before a package is built rather than loaded.
    """
    traced = _traced_kernels()
    if backend == "compile":
        return compiled.compiled_or(
            "env kernels", lambda: _compiled_kernels(traced, on_build), "trace", lambda: traced, log
        )[0]
    return traced


def _example() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A typical (state, action, relevant vehicles) to trace or export the kernels with."""
    return example_ego(), torch.zeros(2, dtype=torch.float64), example_vehicles(N_RELEVANT)


def _compiled_kernels(traced: StepKernels, on_build: Callable[[], None] | None) -> StepKernels:
    state, u, veh8 = _example()
    padded = torch.tensor([NOBODY] * VEHICLES_COMPILED, dtype=torch.float64)
    advance_example = (state, u)
    assess_example = (state, u, torch.tensor(0), veh8, torch.cat([veh8, padded[N_RELEVANT:]]))
    advance = compiled.graph_runner(
        "env_advance", _Advance(), advance_example, __name__, {"graph": "advance"}, on_build
    )
    assess = compiled.graph_runner("env_assess", _Assess(), assess_example, __name__, {"graph": "assess"}, on_build)

    def run_assess(state, u, path, veh8, veh_all):
        n = len(veh_all)
        if n > VEHICLES_COMPILED:
            return traced.assess(state, u, path, veh8, veh_all)
        veh = padded.clone()
        veh[:n] = veh_all
        return tuple(assess(state, u, path, veh8, veh))

    return StepKernels(lambda state, action: advance(state, action)[0], run_assess, "compile")


def _traced_kernels() -> StepKernels:
    """`_advance` and `_Assess` traced (tests/test_learn.py checks they agree with eager mode).

    The number of vehicles varies per step: every op in the graph is shape-generic.
    """
    state, u, veh = _example()
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch 2.13 flags TorchScript as deprecated
        advance = torch.jit.trace(_advance, (state, u), check_trace=False)
        assess = torch.jit.trace(_Assess(), (state, u, torch.tensor(0), veh, veh[:3]), check_trace=False)
    return StepKernels(advance, assess, "trace")


class IntersectionEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig = EnvConfig(), route: tuple[str, int] | None = None) -> None:
        self.config = config
        self.fixed_route = route
        self.observation_space = gym.spaces.Box(-1e4, 1e4, (OBS_DIM,), np.float32)  # scaled: O(1) in practice
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.world = SumoWorld(config.world_config())
        kernels = step_kernels(config.kernels)
        self._advance, self._assess, self.kernels = kernels.advance, kernels.assess, kernels.backend
        self._seeded_world = False
        self._episodes_in_traffic = 0  # episodes since SUMO was last loaded
        self.flow_vph = config.flow_vph
        self._scripted_added = 0
        self.conflict: str | None = None
        self.slow_leader: float | None = None
        self.queue = 0
        self.route = ROUTES[0]
        self.state = torch.zeros(6, dtype=torch.float64)
        self.shield = TrainingShield(config.kernels, config.shield_release_after) if config.shield else None

    def close(self) -> None:
        self.world.close()

    # -- helpers --------------------------------------------------------------
    def _observe(self, u: torch.Tensor):
        """Observation, constraint values, scalars (see `_Assess`) and model state after a SUMO step."""
        traffic = self.traffic = self.world.traffic_arrays()
        s = self.state
        veh, routes, _ = select_relevant(float(s[3]), float(s[4]), self.route[0], traffic)
        veh8 = torch.from_numpy(veh)
        if len(traffic):
            veh_all = torch.from_numpy(np.stack([traffic.x, traffic.y, traffic.v, traffic.phi], axis=-1))
        else:
            veh_all = torch.tensor([NOBODY], dtype=torch.float64)
        with torch.inference_mode():
            obs, h, scalars = self._assess(s, u, self._path_tensor, veh8, veh_all)
        model_state = np.concatenate([s.numpy(), [self.path_idx], veh.ravel(), routes.ravel()]).astype(np.float32)
        return obs.numpy().astype(np.float32), h.numpy().astype(np.float32), scalars.tolist(), model_state

    # -- gym API --------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        redraw = self.config.flow_range is not None and self._episodes_in_traffic >= self.config.flow_redraw_every
        if seed is not None or not self._seeded_world or redraw or "flow_vph" in options:
            # A seed restarts SUMO with it (same seed, same episode); later resets continue the traffic.
            world_seed = int(self.np_random.integers(2**31 - 1))
            self.flow_vph = float(options["flow_vph"]) if "flow_vph" in options else self._draw_flow()
            self.world.reset(seed=world_seed, flow_vph=self.flow_vph)
            self._seeded_world = True
            self._episodes_in_traffic = 0
        self._episodes_in_traffic += 1
        route = options.get("route") or self.fixed_route
        self.route = tuple(route) if route else ROUTES[int(self.np_random.integers(len(ROUTES)))]
        self.path_idx = path_index(*self.route)
        self._path_tensor = torch.tensor(self.path_idx)
        path = get_path(*self.route)
        start_s = float(self.np_random.uniform(*self.config.start_s))
        x, y, phi = path.point_at(start_s)
        self.state = torch.tensor(
            [self.np_random.uniform(*self.config.start_v), 0.0, 0.0, x, y, phi], dtype=torch.float64
        )
        self.reached_s = path.length - STRAIGHT_LENGTH + 25.0
        self.steps = 0
        self.world.add_ego(*self.route)
        share = self.config.shield_share  # drawn only below 1: the suites' episodes keep their draws
        self.shielded = self.shield is not None and (share >= 1.0 or self._wanted(share, None))
        if self.shielded:
            self.shield.reset(self.route[0])
        self.world.clear_start(x, y, phi, float(self.state[0]))
        scenario = options.get("scenario")
        if scenario is not None and scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {', '.join(SCENARIOS)}, got {scenario!r}")
        v0 = float(self.state[0])
        self.conflict = self._add_conflict(start_s, v0, None if scenario is None else scenario == "conflict")
        self.slow_leader = self._add_slow_leader(y, v0, None if scenario is None else scenario == "slow_leader")
        self.queue = self._add_stopped_queue(y, v0) if scenario == "stopped_queue" else 0
        self.world.place_ego(x, y, phi, float(self.state[0]))
        self.world.step()
        obs, _, _, model_state = self._observe(torch.zeros(2, dtype=torch.float64))
        return obs, {
            "route": self.route,
            "model_state": model_state,
            "conflict": self.conflict,
            "slow_leader": self.slow_leader,
            "queue": self.queue,
            "flow_vph": self.flow_vph,
        }

    def _draw_flow(self) -> float:
        """The random traffic of a new SUMO load: none in `empty_share` of them, else the config's or a range's draw."""
        if self.config.empty_share > 0.0 and self.np_random.random() < self.config.empty_share:
            return 0.0
        if self.config.flow_range is None:
            return self.config.flow_vph
        return float(self.np_random.uniform(*self.config.flow_range))

    def _wanted(self, share: float, forced: bool | None) -> bool:
        """Whether this episode gets a scripted vehicle: as the reset's scenario says, else with probability `share`."""
        if forced is not None:
            return forced
        return share > 0.0 and self.np_random.uniform() < share

    def _add_conflict(self, start_s: float, start_v: float, forced: bool | None) -> str | None:
        """One aggressive vehicle on a stream that meets the ego's path (with probability `config.conflicts`); the
        stream it comes on.
        """
        if not self._wanted(self.config.conflicts, forced):
            return None
        self._scripted_added += 1
        vehicle = draw_conflict(self.np_random, self.route, start_s, start_v, f"conflict.{self._scripted_added}")
        if vehicle is None:
            return None
        self.world.add_conflicting(vehicle)
        return f"{vehicle.approach}_{vehicle.movement}"

    def _add_slow_leader(self, ego_y: float, ego_v: float, forced: bool | None) -> float | None:
        """A slow vehicle ahead in the ego's lane (with probability `config.slow_leaders`); its speed."""
        if not self._wanted(self.config.slow_leaders, forced):
            return None
        self._scripted_added += 1
        vehicle = draw_slow_leader(self.np_random, self.route[0], ego_y, ego_v, f"leader.{self._scripted_added}")
        if vehicle is None:
            return None
        self.world.add_scripted(vehicle)
        return vehicle.v

    def _add_stopped_queue(self, ego_y: float, ego_v: float) -> int:
        """A queue standing ahead in the ego's lane that moves off as the ego comes near; how many vehicles."""
        self._scripted_added += 1
        queue = draw_stopped_queue(self.np_random, self.route[0], ego_y, ego_v, f"queue.{self._scripted_added}")
        for vehicle in queue:
            self.world.add_scripted(vehicle)
        return len(queue)

    def step(self, action):
        a = torch.from_numpy(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        verdict = "off"
        if self.shielded:
            a, verdict = self.shield.guard(self.state, a, self.traffic)
            if verdict == FALLBACK and not self.shield.releases:
                return self._monitor_stop()
        with torch.inference_mode():
            advanced = self._advance(self.state, a)
        self.state, u = advanced[:6].clone(), advanced[6:]
        x, y, phi, v = self.state[[3, 4, 5, 0]].tolist()
        self.world.place_ego(x, y, phi, v)
        self.world.step()
        self.steps += 1
        obs, h, (r, min_distance, violation, prog, h_road_max), model_state = self._observe(u)
        cost = _step_cost(min_distance, h_road_max)
        outcome = "running"
        if min_distance < constraints.D_COLLISION:
            outcome = "collision"
        elif h_road_max > constraints.ROAD_MARGIN:  # h = margin - signed distance: off the road past the margin
            outcome = "left_road"
        elif self._ran_red_light(y):
            outcome = "red_light"
        elif prog >= self.reached_s:
            outcome = "reached"
        terminated = outcome != "running"
        if outcome in FAILURES:
            r -= self.config.failure_penalty
        if verdict in CHANGED:
            r -= self.config.intervention_penalty
        truncated = not terminated and self.steps >= self.config.max_steps
        if truncated:
            outcome = "time_limit"
        info = {
            "cost": cost,
            "violation": violation,
            "h": h,
            "outcome": outcome,
            "min_distance": min_distance,
            "model_state": model_state,
            "route": self.route,
            "monitor": verdict,
        }
        return obs, r, terminated, truncated, info

    def _monitor_stop(self):
        """The step that ends an episode on a monitor fallback: the controller's latched stop ends the drive there.

        Nothing moves (the stop itself is not simulated); the step costs the failure penalty alone.
        """
        self.steps += 1
        obs, h, (_, min_distance, violation, _, h_road_max), model_state = self._observe(
            torch.zeros(2, dtype=torch.float64)
        )
        info = {
            "cost": _step_cost(min_distance, h_road_max),
            "violation": violation,
            "h": h,
            "outcome": "monitor_fallback",
            "min_distance": min_distance,
            "model_state": model_state,
            "route": self.route,
            "monitor": FALLBACK,
        }
        return obs, -self.config.failure_penalty, True, False, info

    def _ran_red_light(self, y: float) -> bool:
        """Entering the junction from the south while the ego's light is red."""
        return -geometry.JUNCTION_HALF < y < -geometry.JUNCTION_HALF + 2.0 and self.world.light().get("south") == "red"


def _step_cost(min_distance: float, h_road_max: float) -> float:
    """The safety-gymnasium cost: 1 on a step with any violation, against every vehicle in the world (not only the 8 the
    policy sees).
    """
    return float(min_distance < constraints.D_SAFE_COUNT or h_road_max > 0.0)


def make_env(config: EnvConfig = EnvConfig(), route: tuple[str, int] | None = None) -> IntersectionEnv:
    return IntersectionEnv(config, route)


def prepare_kernels(config: EnvConfig) -> None:
    """Build the compiled kernels (and the shield's monitor) once here, before worker processes start and would each
    build them.
    """
    if config.kernels == "compile":
        step_kernels(
            "compile",
            on_build=lambda: print(
                "env: building a compiled step kernel (once per code version, 10-30 s)", file=sys.stderr, flush=True
            ),
        )
        if config.shield:
            TrainingShield(
                "compile",
                on_build=lambda: print(
                    "env: building the compiled training shield (once per code version, 30-50 s)",
                    file=sys.stderr,
                    flush=True,
                ),
            )


def make_vector_env(n: int, config: EnvConfig = EnvConfig()) -> gym.vector.VectorEnv:
    """n environments in n processes (each libsumo instance needs its own process)."""
    prepare_kernels(config)
    return gym.vector.AsyncVectorEnv(
        [lambda: IntersectionEnv(config) for _ in range(n)],
        context="spawn",
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )


ENV_ID = "vehicle_ctrl/Intersection-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="vehicle_ctrl.learn.env:IntersectionEnv")
