"""Runtime GCBF safety monitor: check the policy's action with the model, replace it when it must.

For a candidate action u, the ego model and the surrounding-vehicle
predictor are rolled out m steps with u held constant, and the candidate
passes when, for every constraint h_i (h <= 0 safe),

    h_i(s_{t+m}) <= (1 - alpha)^m h_i(s_t)   and   h_i(s_{t+k}) <= max(h_i(s_t), 0), k = 1..m.

The path term asks each step to be safe, or, where the car already is
inside the margin (h_i(s_t) > 0: a car 3.3 m beside it at the end of an
overtake, still clear of the 2.5 m violation distance), no deeper than now;
the GCBF term then asks the margin back at its rate. A path term of
h <= 0 there asked the impossible (no action leaves the margin in 0.1 s),
failed every candidate and latched the fallback beside a car that was
never a danger (right_2 of the typical cases; docs/decisions/monitor.md).

Why hold the action instead of rolling the policy out on predicted states:
the held action is exactly what the controller will send until the next
decision (0.1 s later it is checked again), it needs no policy evaluations
inside the monitor (so the monitor stays independent of the thing it
guards), and every candidate of the search means the same thing as the
policy's action.

The policy's action is checked first, alone: if it passes it is kept, and
that is all most decisions need. Else a fixed grid of candidates is
evaluated in one batched pass: the passing candidate closest to the
policy's action (in normalised action units) replaces it. If none passes
but some keep every hard constraint (all but the centre line, below), the
one closest to the policy within `SOFT_SLACK` of the least centre-line
violation replaces it. If none keeps the hard constraints but a braking
candidate stays clear (their path term on the m steps and the braking
tail, the GCBF rate term left out), the monitor yields: it brakes, steering
as close to the policy as it can, without the latched fallback. Only if no
braking candidate stays clear is the one with the least hard violation the
fallback, among those whose stop keeps the road while any does.

The single check and the grid pass are fixed-shape graphs, traced or compiled ahead of time
(`backend = "compile"`, see `vehicle_ctrl/compiled.py`). Compiled, the
single check costs about a quarter of the grid pass (0.06 against 0.20
ms), so a passing decision is that much cheaper and a replaced one costs
both (bench/monitor.py; the traced graphs once made the opposite choice,
when per-op overhead made every pass cost about the same whatever its
size).

Why the yield: a pair constraint's GCBF condition asks the distance to
shrink no faster than (1 - alpha)^m of its margin, but another vehicle
closes it too. A car crossing 5 m ahead of the ego at a stop line breaks
the condition for every candidate, although standing still keeps the ego
clear. Latching the fallback there ends the drive for a vehicle that was
never a danger; braking and checking again 0.1 s later lets the policy go
on once it has passed.

Backup-braking check (ours, on top of the paper's condition): a candidate
also needs a full stop to remain possible after it: from s_{t+m}, braking
at `backup_decel` in a straight line, the vehicle constraints must hold
(the path term: h <= 0, or no deeper than now) at `backup_points` instants
up to `backup_horizon`, against the closed-form predictor with every vehicle
keeping its speed and, with `backup_others_decel`, also braking at that rate
from now (a leader that stops at the junction must find the car able to stop
behind it: right_2 from 4 m/s, docs/decisions/monitor.md), and so must the
road edge (with `check_road`): a car heading for the edge at speed passed
the 0.3 s check until its stop could no longer stay on the road (left_2 with
a fine-tuned policy, bench/case_variants.py; docs/decisions/monitor.md). The GCBF
condition alone, with its 0.3 s horizon, only limits the closing rate
relative to the current distance; it cannot see a crossing vehicle that is
2 s away, and would leave the car nothing but a too-late fallback. Vehicles
behind the ego moving its way are left out of this check: braking cannot be
blamed for a follower.

Road constraints: the road edge, as in training, and (ours) outside the
junction the centre line: the car keeps to its side of the road. A trained
policy overtook a slow leader on the approach across the centre line, into
the oncoming lanes (left_1 of the typical cases). The centre line has the
path term only: it does not exist inside the junction, so its distance
jumps there and a rate condition across that jump would refuse every exit.
It is the one soft constraint: a car that will come within 1 m of the line
whatever it does is steered back as well as it can be, never stopped by
the latched fallback. The line is a rule of the road, not an obstacle (an
oncoming car is a vehicle constraint of its own), and an emergency stop in
the lane for a margin 0.1 m short is a hazard of its own: continued
policies latched there in every left turn, 0.9-1.1 s after the start, where
their first steering to the left, rate-limited on the car, came back too late
(docs/decisions/monitor.md).

The monitor checks the `n_vehicles` nearest vehicles, not only the
policy's 8 relevant ones: the guard should have no blind spot where the
policy has one by design.
"""

from __future__ import annotations

import logging
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from .. import compiled
from ..core import backup, constraints, dynamics, predictor
from ..core.action import SIM_ACTION_SCALING, ActionScaling
from ..core.example import example_ego, example_vehicles
from ..core.paths import EGO_APPROACH
from . import MONITOR_BACKENDS
from .monitor_graphs import ActionCheck, GridChoice, GridEvaluation

PASSED, REPLACED, YIELDED, FALLBACK = "passed", "replaced", "yielded", "fallback"
NO_ROUTE = torch.full((2,), math.nan, dtype=torch.float64)  # no ego route known: no vehicle is on the ego's movement
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MonitorConfig:
    alpha: float = 0.3
    m: int = 3
    dt: float = 0.1
    d_safe: float = constraints.D_SAFE_TRAIN
    steer_candidates: int = 9
    accel_candidates: int = 7
    n_vehicles: int = 16
    check_road: bool = True  # the road edge, and outside the junction the centre line
    backup_horizon: float = backup.BackupStop.horizon  # s; 0 disables the backup-braking check
    backup_points: int = backup.BackupStop.points
    backup_decel: float = backup.BackupStop.decel  # m/s^2
    # s before the braking acts (actuator lag and transport delay of the car)
    backup_delay: float = backup.BackupStop.delay
    # m/s^2: the stop must also stay clear of vehicles braking this hard from now (0: keeping their speed only)
    backup_others_decel: float = backup.BackupStop.others_decel
    # trace | compile (AOTInductor package, see vehicle_ctrl/compiled.py: about 5x faster, needs g++) | eager
    backend: str = "trace"

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not 1 <= self.m <= 20:
            raise ValueError(f"m must be in 1..20, got {self.m}")
        if not 0.0 <= self.backup_others_decel <= 10.0:
            raise ValueError(f"backup_others_decel must be in [0, 10] m/s^2, got {self.backup_others_decel}")
        if self.backend not in MONITOR_BACKENDS:
            raise ValueError(f"backend must be trace, compile or eager, got {self.backend!r}")


@dataclass(frozen=True)
class Verdict:
    """What the monitor decided and why."""

    verdict: str  # passed | replaced | yielded | fallback
    action: tuple[float, float]  # (front wheel angle rad, accel m/s^2) to use
    proposed: tuple[float, float]
    margin: float  # worst constraint value of the chosen action (<= 0: passes; for a yield, its clearance alone)
    proposed_margin: float  # the same for the policy's action (nan when not finite or out of range: not evaluated)
    worst_constraint: str  # e.g. "veh3/pair1", "road/front"
    candidates_passing: (
        int | None
    )  # grid candidates that pass; None when the policy's action passed (the grid is not evaluated then)
    elapsed_ms: float

    def to_record(self) -> dict:
        return {
            "verdict": self.verdict,
            "action": list(self.action),
            "proposed": list(self.proposed),
            "margin": self.margin,
            "proposed_margin": self.proposed_margin,
            "worst": self.worst_constraint,
            "passing": self.candidates_passing,
            "elapsed_ms": self.elapsed_ms,
        }


def _constraint_names(n_vehicles: int, road: bool) -> list[str]:
    names = [f"veh{v}/pair{p}" for p in range(4) for v in range(n_vehicles)]  # pair-major, as core.constraints
    return names + (["road/front", "road/rear", "centre_line/front", "centre_line/rear"] if road else [])


class GcbfMonitor:
    def __init__(
        self,
        config: MonitorConfig = MonitorConfig(),
        scaling: ActionScaling = SIM_ACTION_SCALING,
        params: dynamics.VehicleParams | None = None,
        on_build: Callable[[], None] | None = None,
    ) -> None:
        """`on_build` is called before a compiled package is built (30-50 s here): the service extends its start
        timeout."""
        self.config = config
        self.scaling = scaling
        self.params = params
        self.on_build = on_build
        lo, hi = scaling.accel_range
        steer = torch.linspace(-scaling.steer_scale, scaling.steer_scale, config.steer_candidates, dtype=torch.float64)
        accel = torch.linspace(lo, hi, config.accel_candidates, dtype=torch.float64)
        self.grid = torch.cartesian_prod(steer, accel)  # [G, 2]
        self._grid_list = self.grid.tolist()
        self.brake_rows = torch.nonzero(self.grid[:, 1] == lo).flatten()
        self.norm = torch.tensor([1.0 / scaling.steer_scale, 2.0 / (hi - lo)], dtype=torch.float64)
        self.decay = (1.0 - config.alpha) ** config.m
        self.taus = backup.instants(config.backup_horizon, config.backup_points)
        # The braking tail's time split, fixed per monitor: before the brakes act, and braking [1, T].
        self._delay_time, self._braking_time = backup.braking_times(self.taus, config.backup_delay)
        self._taus_from_now = config.m * config.dt + self.taus  # the tail's instants counted from the check's start
        self.names = _constraint_names(config.n_vehicles, config.check_road)
        self.soft_columns = 2 if config.check_road else 0  # the centre line: the last two constraint columns
        self.ego_route = NO_ROUTE  # the ego's route descriptor, a graph input (`drive_route`)
        if config.backend == "compile":
            _, self.backend = compiled.compiled_or(
                "monitor backend", lambda: self._ready("compile"), "trace", lambda: self._ready("trace"), log
            )
        else:
            self._ready(config.backend)

    def drive_route(self, movement: str) -> None:
        """The ego's movement for this drive: a vehicle behind the ego on the same one is a follower for the
        braking tail (its distance to keep), aligned with it yet or not."""
        self.ego_route = torch.tensor(predictor.route_descriptor(EGO_APPROACH, movement), dtype=torch.float64)

    def _ready(self, backend: str) -> None:
        """The graphs for `backend`, built and warmed up."""
        self.backend = backend
        self._build()
        self.warm_up()

    def _build(self) -> None:
        """Two fixed-shape graphs for the chosen backend: the policy's action alone; the whole grid and the choice."""
        n = self.config.n_vehicles
        ego, veh, rts = example_ego(), example_vehicles(n), torch.zeros(n, 2, dtype=torch.float64)
        route = torch.tensor(predictor.route_descriptor(EGO_APPROACH, "right"), dtype=torch.float64)
        action = torch.tensor([[0.1, 1.0]], dtype=torch.float64)
        self._evaluate_one = self._graph("monitor_one", ActionCheck(self), (ego, action, veh, rts, route))
        self._evaluate = self._graph("monitor", GridEvaluation(self), (ego, action, veh, rts, route))

    def _graph(
        self, name: str, module: torch.nn.Module, example: tuple[torch.Tensor, ...]
    ) -> Callable[..., torch.Tensor]:
        if self.backend == "eager":
            return module
        if self.backend == "compile":
            numbers = {
                "config": repr(self.config),
                "scaling": repr(self.scaling),
                "params": repr(self.params),
                "graph": name,
            }
            runner = compiled.graph_runner(name, module, example, __name__, numbers, self.on_build)
            return lambda *inputs: runner(*inputs)[0]  # the runner returns its outputs as a list
        with torch.inference_mode(), warnings.catch_warnings():
            # torch 2.13 flags TorchScript as deprecated; the policy files are TorchScript too.
            warnings.simplefilter("ignore", DeprecationWarning)
            return torch.jit.trace(module, example, check_trace=False)

    def warm_up(self) -> None:
        """Run `check` a few times through the same input path as the loop, on both graphs.

        The JIT profiles its first calls and then optimises for the inputs it
        saw (100-250 ms each of the grid's first two calls here): that must
        happen at start-up, not at the loop's first intervention, where it
        once held two decisions back by 0.1-0.2 s each, just when they matter.
        The second scene (a car stopped 2 m ahead, overlapping the ego) passes
        under no setting, so the grid runs; a warm-up that did not reach it raises.
        """
        ego = [6.0, 0.0, 0.0, 1.875, -40.0, math.pi / 2]
        vehicles = np.array([[1.875, -20.0, 5.0, math.pi / 2], [-5.625, 30.0, 8.0, -math.pi / 2]])
        routes = np.array([[0.0, math.pi / 2], [0.0, -math.pi / 2]])
        stopped_ahead = np.array([[1.875, -38.0, 0.0, math.pi / 2]])
        for _ in range(4):
            self.check(ego, (0.0, 0.0), vehicles, routes)  # the policy's action alone
            if (
                self.check(ego, (0.0, self.scaling.accel_range[1]), stopped_ahead, routes[:1]).candidates_passing
                is None
            ):
                raise RuntimeError("monitor warm-up: the grid was not evaluated (the scene passed)")

    def _nearest(
        self, ego_x: float, ego_y: float, vehicles: np.ndarray, routes: np.ndarray
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The n nearest vehicles, nearest first, padded with far stationary ones to a fixed count."""
        n = self.config.n_vehicles
        veh = np.empty((n, 4))
        veh[:, :2] = ego_x + 1e4, ego_y + 1e4  # far away, stationary
        veh[:, 2:] = 0.0
        rts = np.zeros((n, 2))
        idx = self._nearest_rows(ego_x, ego_y, vehicles)
        veh[: len(idx)] = vehicles[idx]
        rts[: len(idx)] = routes[idx]
        return torch.from_numpy(veh), torch.from_numpy(rts)

    def _nearest_rows(self, ego_x: float, ego_y: float, vehicles: np.ndarray) -> np.ndarray:
        """The rows of the n nearest vehicles [N, 4], nearest first: the order of the constraint names' vehicles."""
        distance = np.hypot(vehicles[:, 0] - ego_x, vehicles[:, 1] - ego_y)
        return np.argsort(distance, kind="stable")[: self.config.n_vehicles]

    def worst_vehicle(self, verdict: Verdict, ego_state, vehicles: np.ndarray) -> int | None:
        """The row of `vehicles` [N, 4] whose constraint bounds `verdict` (None: the road, or no real vehicle)."""
        if not verdict.worst_constraint.startswith("veh"):
            return None
        slot = int(verdict.worst_constraint[3:].split("/")[0])
        rows = self._nearest_rows(float(ego_state[3]), float(ego_state[4]), np.asarray(vehicles).reshape(-1, 4))
        return int(rows[slot]) if slot < len(rows) else None

    def margins(
        self,
        ego: torch.Tensor,
        actions: torch.Tensor,
        vehicles: torch.Tensor,
        routes: torch.Tensor,
        ego_route: torch.Tensor = NO_ROUTE,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(The full check's worst margin, the clearance's alone) per constraint, each [K, 4 N (+ 4 road)], for ego
        [6], actions [K, 2], vehicles [N, 4], their routes [N, 2] and the ego's route descriptor [2] (NaN: none).

        The full check is the GCBF condition and the path term (h <= max(h
        now, 0)) on the m steps and the braking tail; the clearance drops the
        GCBF rate term (the path term only): whether the car stays clear (or
        no deeper in the margin than now), not whether the distance shrinks
        slowly enough.

        Every instant the check looks at (now, the m predicted steps, the
        braking tail) goes through one vehicle-constraint evaluation: the
        per-op cost dominates on CPU, not the size.
        """
        c = self.config
        k = actions.shape[0]
        states, s = [ego.expand(k, 6)], ego.expand(k, 6)
        for _ in range(c.m):
            s = dynamics.step(s, actions, self.params, c.dt)
            states.append(s)
        traj = torch.stack(states, dim=1)  # [K, 1 + m, 6]: now, then the m predicted steps
        future_veh = predictor.predict(vehicles, routes, c.m, c.dt)  # [m, N, 4]
        poses, veh = [traj[..., 3], traj[..., 4], traj[..., 5]], torch.cat([vehicles.unsqueeze(0), future_veh])
        if c.backup_horizon > 0:
            tail = backup.braking_poses(traj[:, -1], self._delay_time, self._braking_time, c.backup_decel)  # 3 x [K, T]
            tails = [predictor.predict_closed_form(future_veh[-1], routes, self.taus)]
            if c.backup_others_decel > 0:  # and stopping behind a leader that brakes: from now, the m steps included
                tails.append(predictor.predict_braking(vehicles, routes, self._taus_from_now, c.backup_others_decel))
            poses = [torch.cat([p, *[q] * len(tails)], dim=1) for p, q in zip(poses, tail)]
            veh = torch.cat([veh, *tails])
        h_veh = c.d_safe - constraints.pair_distances_xy(*poses, veh)  # [K, 1 + m (+ T), 4 N]
        worst, clear = self._gcbf_worst(h_veh[:, : c.m + 1])
        if c.backup_horizon > 0:
            follower = backup.followers(ego, future_veh[-1], routes, ego_route).repeat(4)  # pair-major
            tail_h = torch.where(
                follower, torch.full_like(worst, -1e3), constraints.path_term(h_veh[:, 0], h_veh[:, c.m + 1 :])
            )
            worst, clear = torch.maximum(worst, tail_h), torch.maximum(clear, tail_h)
        if c.check_road:
            road = constraints.road_constraints(traj)
            road_worst, road_clear = self._gcbf_worst(road)
            if c.backup_horizon > 0:  # the braking stop must stay on the road too
                road_tail = constraints.path_term(road[:, 0], constraints.road_constraints_xy(*tail))
                road_worst, road_clear = torch.maximum(road_worst, road_tail), torch.maximum(road_clear, road_tail)
            line = constraints.centre_line_constraints(traj)  # the path term alone: no rate to keep across the junction
            line_path = constraints.path_term(line[:, 0], line[:, 1:])
            worst, clear = (
                torch.cat([worst, road_worst, line_path], dim=-1),
                torch.cat([clear, road_clear, line_path], dim=-1),
            )
        return worst, clear

    def _gcbf_worst(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[K, 1 + m, C] (now, then the path) -> ([K, C] the GCBF value or the path term, whichever
        is larger; [K, C] the path term alone: the worst path value over max(h now, 0))."""
        path = constraints.path_term(h[:, 0], h[:, 1:])
        return torch.maximum(h[:, -1] - self.decay * h[:, 0], path), path

    def check(
        self,
        ego_state,
        proposed: tuple[float, float],
        vehicles: np.ndarray,
        routes: np.ndarray,
        otherwise: Verdict | None = None,
    ) -> Verdict:
        """Decide on the policy's physical action (front wheel angle, accel) for the current state.

        `vehicles` [N, 4] (x, y, v, phi) and `routes` [N, 2] (predictor route
        descriptors) describe every known surrounding vehicle. With
        `otherwise` (the stop's choice, `brake`), an action that does not pass
        gets that verdict instead of a grid search for a replacement: during a
        monitor stop only the braking choice is sent, and one grid pass per
        decision is enough.
        """
        t0 = time.perf_counter()
        with torch.inference_mode():
            return self._check(ego_state, proposed, vehicles, routes, t0, otherwise)

    def scene_inputs(self, ego_state, vehicles, routes) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The graphs' scene inputs: ego [6], the n nearest vehicles [n, 4] and their routes [n, 2]."""
        veh, rts = self._nearest(
            float(ego_state[3]),
            float(ego_state[4]),
            np.asarray(vehicles, dtype=np.float64).reshape(-1, 4),
            np.asarray(routes, dtype=np.float64).reshape(-1, 2),
        )
        return torch.as_tensor(ego_state, dtype=torch.float64), veh, rts

    def _clamped_steer(self, steer: float) -> float:
        """A steering angle inside the grid's range (0 when not finite): what a replacement is chosen nearest to."""
        scale = self.scaling.steer_scale
        return min(max(steer, -scale), scale) if math.isfinite(steer) else 0.0

    def _check(self, ego_state, proposed, vehicles, routes, t0: float, otherwise: Verdict | None) -> Verdict:
        ego, veh, rts = self.scene_inputs(ego_state, vehicles, routes)
        steer, accel = (float(v) for v in proposed)
        lo, hi = self.scaling.accel_range
        valid = (
            math.isfinite(steer)
            and math.isfinite(accel)
            and abs(steer) <= self.scaling.steer_scale + 1e-9
            and lo - 1e-9 <= accel <= hi + 1e-9
        )
        target = (self._clamped_steer(steer), min(max(accel, lo), hi) if math.isfinite(accel) else 0.0)
        proposed_margin = math.nan
        if valid:  # the policy's action alone first: most decisions pass and need no grid
            proposed_margin, w0 = self._evaluate_one(
                ego, torch.tensor([[steer, accel]], dtype=torch.float64), veh, rts, self.ego_route
            ).tolist()
            if proposed_margin <= 0.0:
                return self._verdict(
                    PASSED, (steer, accel), proposed, proposed_margin, proposed_margin, int(w0), None, t0
                )
        if otherwise is not None:
            return replace(
                otherwise,
                proposed=(float(proposed[0]), float(proposed[1])),
                proposed_margin=proposed_margin,
                elapsed_ms=(time.perf_counter() - t0) * 1000.0,
            )
        g = GridChoice.of(self._evaluate(ego, torch.tensor([target], dtype=torch.float64), veh, rts, self.ego_route))
        if g.n_pass:
            verdict, (k, margin, worst) = REPLACED, g.replacement
        elif g.n_hard:
            verdict, (k, margin, worst) = REPLACED, g.soft
        elif g.yield_margin <= 0.0:
            verdict, (k, margin, worst) = YIELDED, g.yielding
        else:
            verdict, (k, margin, worst) = FALLBACK, g.fallback
        return self._verdict(
            verdict, self._grid_list[int(k)], proposed, margin, proposed_margin, int(worst), int(g.n_pass), t0
        )

    def brake(self, ego_state, steer: float, vehicles: np.ndarray, routes: np.ndarray) -> Verdict:
        """The steering of a stop the monitor's fallback latched, chosen again at each decision.

        Among the braking candidates: of those that stay clear, the one
        steering closest to `steer` (the steering now; YIELDED), else the one
        with the least hard violation that keeps the road (FALLBACK), from the same grid pass as
        `check`: the scene moves on during a stop, so a steering chosen once
        goes stale (the drives that showed it: docs/decisions/stops-and-links.md).
        """
        t0 = time.perf_counter()
        lo = self.scaling.accel_range[0]
        with torch.inference_mode():
            ego, veh, rts = self.scene_inputs(ego_state, vehicles, routes)
            target = torch.tensor([[self._clamped_steer(float(steer)), lo]], dtype=torch.float64)
            g = GridChoice.of(self._evaluate(ego, target, veh, rts, self.ego_route))
        verdict, (k, margin, worst) = (YIELDED, g.yielding) if g.yield_margin <= 0.0 else (FALLBACK, g.fallback)
        return self._verdict(
            verdict, self._grid_list[int(k)], (steer, lo), margin, math.nan, int(worst), int(g.n_pass), t0
        )

    def _verdict(
        self,
        verdict: str,
        chosen,
        proposed,
        margin: float,
        proposed_margin: float,
        worst: int,
        n_pass: int | None,
        t0: float,
    ) -> Verdict:
        return Verdict(
            verdict=verdict,
            action=(float(chosen[0]), float(chosen[1])),
            proposed=(float(proposed[0]), float(proposed[1])),
            margin=margin,
            proposed_margin=proposed_margin,
            worst_constraint=self.names[worst],
            candidates_passing=n_pass,
            elapsed_ms=(time.perf_counter() - t0) * 1000.0,
        )
