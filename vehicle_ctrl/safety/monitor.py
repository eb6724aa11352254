"""Runtime GCBF safety monitor: check the policy's action with the model, replace it when it must.

For a candidate action u, the ego model and the surrounding-vehicle
predictor are rolled out m steps with u held constant, and the candidate
passes when, for every constraint h_i (h <= 0 safe),

    h_i(s_{t+m}) <= (1 - alpha)^m h_i(s_t)   and   h_i(s_{t+k}) <= 0, k = 1..m.

Why hold the action instead of rolling the policy out on predicted states:
the held action is exactly what the controller will send until the next
decision (0.1 s later it is checked again), it needs no policy evaluations
inside the monitor (so the monitor stays independent of the thing it
guards), and every candidate of the search means the same thing as the
policy's action.

The policy's action is checked first, alone (the common case, and the
cheap one). If it passes it is kept; else a fixed grid of candidates is
evaluated in one batched pass, the passing candidate closest to the
policy's action (in normalised action units) replaces it, and if none
passes, the braking candidate with the least violation is the fallback.
Both passes run the same `evaluate`, traced for their two batch sizes.

Backup-braking check (ours, on top of the paper's condition): a candidate
also needs a full stop to remain possible after it: from s_{t+m}, braking
at `backup_decel` in a straight line, the vehicle constraints must hold
(h <= 0) at `backup_points` instants up to `backup_horizon`, against the
closed-form predictor. The GCBF condition alone, with its 0.3 s horizon,
only limits the closing rate relative to the current distance; it cannot
see a crossing vehicle that is 2 s away, and would leave the car nothing
but a too-late fallback. Vehicles behind the ego moving its way are left
out of this check: braking cannot be blamed for a follower.

The monitor checks the `n_vehicles` nearest vehicles, not only the
policy's 8 relevant ones: the guard should have no blind spot where the
policy has one by design.
"""
from __future__ import annotations

import logging
import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from ..core import constraints, dynamics, predictor
from ..core.action import SIM_ACTION_SCALING, ActionScaling
from . import MONITOR_BACKENDS

PASSED, REPLACED, FALLBACK = "passed", "replaced", "fallback"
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
    check_road: bool = True
    backup_horizon: float = 3.0  # s; 0 disables the backup-braking check
    backup_points: int = 6
    backup_decel: float = 4.0  # m/s^2
    backup_delay: float = 0.3  # s before the braking acts (actuator lag and transport delay of the car)
    backend: str = "trace"  # trace | compile (torch.compile: ~4x faster, ~30 s first start, needs a C++ compiler) | eager

    def __post_init__(self) -> None:
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not 1 <= self.m <= 20:
            raise ValueError(f"m must be in 1..20, got {self.m}")
        if self.backend not in MONITOR_BACKENDS:
            raise ValueError(f"backend must be trace, compile or eager, got {self.backend!r}")


@dataclass(frozen=True)
class Verdict:
    """What the monitor decided and why."""

    verdict: str  # passed | replaced | fallback
    action: tuple[float, float]  # (front wheel angle rad, accel m/s^2) to use
    proposed: tuple[float, float]
    margin: float  # worst constraint value of the chosen action (<= 0: passes)
    proposed_margin: float  # the same for the policy's action (nan when not finite or out of range: not evaluated)
    worst_constraint: str  # e.g. "veh3/pair1", "road/front"
    candidates_passing: int | None  # None: the policy's action passed, the grid was not searched
    elapsed_ms: float

    def to_record(self) -> dict:
        return {
            "verdict": self.verdict, "action": list(self.action), "proposed": list(self.proposed), "margin": self.margin,
            "proposed_margin": self.proposed_margin, "worst": self.worst_constraint,
            "passing": self.candidates_passing, "elapsed_ms": self.elapsed_ms,
        }


def _constraint_names(n_vehicles: int, road: bool) -> list[str]:
    names = [f"veh{v}/pair{p}" for v in range(n_vehicles) for p in range(4)]
    return names + (["road/front", "road/rear"] if road else [])


class GcbfMonitor:
    def __init__(self, config: MonitorConfig = MonitorConfig(), scaling: ActionScaling = SIM_ACTION_SCALING,
                 params: dynamics.VehicleParams | None = None) -> None:
        self.config = config
        self.scaling = scaling
        self.params = params
        lo, hi = scaling.accel_range
        steer = torch.linspace(-scaling.steer_scale, scaling.steer_scale, config.steer_candidates, dtype=torch.float64)
        accel = torch.linspace(lo, hi, config.accel_candidates, dtype=torch.float64)
        grid = torch.cartesian_prod(steer, accel)
        self.grid = grid  # [G, 2]
        self.brake_rows = torch.nonzero(grid[:, 1] == lo).squeeze(-1)
        self.decay = (1.0 - config.alpha) ** config.m
        self.taus = torch.linspace(config.backup_horizon / max(config.backup_points, 1), config.backup_horizon, max(config.backup_points, 1), dtype=torch.float64)
        self.names = _constraint_names(config.n_vehicles, config.check_road)
        self._norm = torch.tensor([1.0 / scaling.steer_scale, 1.0 / (hi - lo) * 2.0], dtype=torch.float64)
        self.backend = config.backend
        self._build()
        try:
            self.warm_up()
        except Exception as exc:  # torch.compile fails at its first call (no C++ compiler, unsupported platform)
            if self.backend != "compile":
                raise
            first_line = (str(exc).strip().splitlines() or [""])[0]
            log.warning("monitor backend 'compile' failed (%s: %s); using 'trace'", type(exc).__name__, first_line)
            self.backend = "trace"
            self._build()
            self.warm_up()

    def _build(self) -> None:
        self._evaluate_one = self._trace(1)
        self._evaluate_grid = self._trace(self.grid.shape[0])

    def _trace(self, candidates: int):
        """The batched evaluation for `candidates` actions, traced (or compiled) once for its fixed shapes.

        The monitor is dominated by per-op overhead on small tensors: the
        traced graph runs the same core functions with less overhead than
        eager mode; torch.compile fuses them (bench/monitor.py measures all three).
        """
        if self.backend == "eager":
            return self.evaluate
        if self.backend == "compile":
            return torch.compile(self.evaluate, dynamic=False, fullgraph=True)
        n = self.config.n_vehicles
        example = (
            torch.tensor([5.0, 0.0, 0.0, 0.0, -40.0, math.pi / 2], dtype=torch.float64),
            torch.zeros(candidates, 2, dtype=torch.float64),
            torch.full((n, 4), 100.0, dtype=torch.float64),
            torch.zeros(n, 2, dtype=torch.float64),
        )
        with torch.inference_mode(), warnings.catch_warnings():
            # torch 2.13 flags TorchScript as deprecated; the policy files are TorchScript
            # too, and trace is still the fastest CPU path for this small graph.
            warnings.simplefilter("ignore", DeprecationWarning)
            return torch.jit.trace(self.evaluate, example, check_trace=False)

    def warm_up(self) -> None:
        """Run `check` a few times on a typical scene through the same input path as the loop.

        The JIT profiles its first calls and then optimises for the inputs it
        saw (over 100 ms here): that must happen at start-up, not in the loop.
        """
        ego = [6.0, 0.0, 0.0, 1.875, -40.0, math.pi / 2]
        vehicles = np.array([[1.875, -20.0, 5.0, math.pi / 2], [-5.625, 30.0, 8.0, -math.pi / 2]])
        routes = np.array([[0.0, math.pi / 2], [0.0, -math.pi / 2]])
        for _ in range(4):
            self.check(ego, (0.0, 0.0), vehicles, routes)  # passes: the single-action pass
            self.check(ego, (0.3, 2.0), vehicles[:1], routes[:1])  # replaced: both passes

    def _nearest(self, ego: torch.Tensor, vehicles: np.ndarray, routes: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The n nearest vehicles, padded with far stationary ones to a fixed count."""
        n = self.config.n_vehicles
        veh = np.zeros((n, 4))
        veh[:, 0] = float(ego[3]) + 1e4  # far away, stationary
        veh[:, 1] = float(ego[4]) + 1e4
        rts = np.zeros((n, 2))
        if len(vehicles):
            d = np.hypot(vehicles[:, 0] - float(ego[3]), vehicles[:, 1] - float(ego[4]))
            idx = np.argsort(d, kind="stable")[:n]
            veh[: len(idx)] = vehicles[idx]
            rts[: len(idx)] = routes[idx]
        return torch.from_numpy(veh), torch.from_numpy(rts)

    def _constraints(self, ego: torch.Tensor, vehicles: torch.Tensor) -> torch.Tensor:
        h = constraints.vehicle_constraints(ego, vehicles, self.config.d_safe)
        if self.config.check_road:
            h = torch.cat([h, constraints.road_constraints(ego)], dim=-1)
        return h

    def evaluate(self, ego: torch.Tensor, actions: torch.Tensor, vehicles: torch.Tensor, routes: torch.Tensor) -> torch.Tensor:
        """Worst margin per candidate [K] for ego [6], actions [K, 2], vehicles [N, 4], routes [N, 2]."""
        c = self.config
        future_veh = predictor.predict(vehicles, routes, c.m, c.dt)  # [m, N, 4]
        k = actions.shape[0]
        states, s = [ego.expand(k, 6)], ego.expand(k, 6)
        for _ in range(c.m):
            s = dynamics.step(s, actions, self.params, c.dt)
            states.append(s)
        traj = torch.stack(states, dim=1)  # [K, 1 + m, 6]: now, then the m predicted steps
        # Now and the path in one evaluation (the per-op cost dominates, not the size).
        h_all = self._constraints(traj, torch.cat([vehicles.unsqueeze(0), future_veh]))  # [K, 1 + m, C]
        h_now, h_path = h_all[:, 0], h_all[:, 1:]
        traj = traj[:, 1:]
        gcbf = h_path[:, -1] - self.decay * h_now  # [K, C]
        worst = torch.maximum(gcbf, h_path.amax(dim=1))  # [K, C]
        if c.backup_horizon > 0:
            tail = self._backup(ego, traj[:, -1], future_veh[-1], routes)  # [K, N * 4]
            worst = torch.cat([torch.maximum(worst[:, : tail.shape[1]], tail), worst[:, tail.shape[1]:]], dim=-1)
        return worst

    def _backup(self, ego: torch.Tensor, s_m: torch.Tensor, veh_m: torch.Tensor, routes: torch.Tensor) -> torch.Tensor:
        """Worst vehicle-constraint value while braking to a stop from s_{t+m}: [K, N * 4]."""
        c = self.config
        taus = self.taus.to(s_m.dtype)  # [T]
        v0 = s_m[:, 0:1].clamp(min=0.0)
        t_stop = v0 / c.backup_decel
        tt = torch.minimum((taus[None, :] - c.backup_delay).clamp(min=0.0), t_stop)  # [K, T] braking time
        travel = v0 * torch.minimum(taus[None, :], torch.full_like(taus[None, :], c.backup_delay)) + v0 * tt - 0.5 * c.backup_decel * tt * tt
        phi = s_m[:, 5:6]
        x = s_m[:, 3:4] + torch.cos(phi) * travel
        y = s_m[:, 4:5] + torch.sin(phi) * travel
        ego_tail = torch.stack([torch.zeros_like(x), torch.zeros_like(x), torch.zeros_like(x), x, y, phi.expand_as(x)], dim=-1)
        veh_tail = predictor.predict_closed_form(veh_m, routes, taus)  # [T, N, 4]
        h = constraints.vehicle_constraints(ego_tail, veh_tail, c.d_safe).amax(dim=1)  # [K, N * 4]
        # Followers: behind the ego and heading within 60 degrees of it.
        rel_x, rel_y = veh_m[:, 0] - ego[3], veh_m[:, 1] - ego[4]
        behind = rel_x * torch.cos(ego[5]) + rel_y * torch.sin(ego[5]) < 0
        same_way = torch.cos(veh_m[:, 3] - ego[5]) > 0.5
        follower = (behind & same_way).repeat_interleave(4)
        return torch.where(follower, torch.full_like(h, -1e3), h)

    def check(self, ego_state, proposed: tuple[float, float], vehicles: np.ndarray, routes: np.ndarray) -> Verdict:
        """Decide on the policy's physical action (front wheel angle, accel) for the current state.

        `vehicles` [N, 4] (x, y, v, phi) and `routes` [N, 2] (predictor route
        descriptors) describe every known surrounding vehicle.
        """
        t0 = time.perf_counter()
        with torch.inference_mode():
            return self._check(ego_state, proposed, vehicles, routes, t0)

    def _check(self, ego_state, proposed, vehicles, routes, t0: float) -> Verdict:
        ego = torch.as_tensor(ego_state, dtype=torch.float64)
        veh, rts = self._nearest(ego, np.asarray(vehicles, dtype=np.float64).reshape(-1, 4), np.asarray(routes, dtype=np.float64).reshape(-1, 2))
        finite = all(math.isfinite(v) for v in proposed)
        p = torch.tensor(proposed if finite else (0.0, 0.0), dtype=torch.float64)
        lo, hi = self.scaling.accel_range
        in_range = abs(p[0]) <= self.scaling.steer_scale + 1e-9 and lo - 1e-9 <= p[1] <= hi + 1e-9
        proposed_margin = math.nan
        if finite and in_range:
            margin, which = self._evaluate_one(ego, p.unsqueeze(0), veh, rts).max(dim=-1)
            proposed_margin = float(margin[0])
            if proposed_margin <= 0.0:
                return self._verdict(PASSED, p, proposed, proposed_margin, proposed_margin, int(which[0]), None, t0)
        margin, which = self._evaluate_grid(ego, self.grid, veh, rts).max(dim=-1)  # [G]
        passing = margin <= 0.0
        n_pass = int(passing.sum())
        if n_pass:
            dist = ((self.grid - p.clamp(torch.tensor([-self.scaling.steer_scale, lo]), torch.tensor([self.scaling.steer_scale, hi]))) * self._norm).pow(2).sum(-1)
            dist = torch.where(passing, dist, torch.full_like(dist, math.inf))
            k, verdict = int(dist.argmin()), REPLACED
        else:
            k = int(self.brake_rows[margin[self.brake_rows].argmin()])
            verdict = FALLBACK
        return self._verdict(verdict, self.grid[k], proposed, float(margin[k]), proposed_margin, int(which[k]), n_pass, t0)

    def _verdict(self, verdict: str, chosen: torch.Tensor, proposed, margin: float, proposed_margin: float,
                 worst: int, n_pass: int | None, t0: float) -> Verdict:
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
