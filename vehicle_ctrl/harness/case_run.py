"""Closed-loop case runs: one scripted case through the real stack, faster than real time, deterministic.

Outcome, first that applies on the 10 Hz samples of the true ego state:
  collision      a centre-pair distance below D_COLLISION (2.0 m)
  left_road      an ego circle centre off the paved area
  reached        25 m past the junction along the reference path
  fallback_stop  the car has stopped in a FALLBACK that only the driver ends
                 (not a monitor stop, which ends by itself once the monitor
                 clears the policy again, unless `release_after` is 0)
  timeout        the case's duration ran out (standing in a monitor stop, too)
Behaviours (the paper's Table III), decided from the trajectory while the
controller is engaged or falling back:
  decelerating   the speed dropped by 2 m/s or more below its running maximum while still moving (> 0.5 m/s)
  pulling_up     stopped (< 0.3 m/s) for 1 s or more, then drove on (> 1 m/s): stopping and waiting
  accelerating   faster than the 8 m/s target by 1 m/s or more (clearing a conflict ahead of a vehicle)
  turning        1 m or more off the reference path laterally (deviating to bypass)
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from twin.session import TwinSession

from ..core import constraints, geometry
from ..core.paths import STRAIGHT_LENGTH, TARGET_SPEED, PathTracker, get_path, path_index
from ..policy.format import LoadedPolicy
from ..runtime.config import ControllerConfig, MonitorSection, RouteSection
from ..runtime.recorder import Fanout, Recorder
from ..runtime.state_machine import Reason, State
from ..viewer import mcap_export
from ..viewer.live import LiveView
from ..world.cases import Case
from .closed_loop import T0, ClosedLoop, LoopResult
from .ecu import DriverAction, EcuConfig

OUTCOMES = ("reached", "collision", "left_road", "timeout", "fallback_stop")
ENGAGE_AT = 0.2  # s: the scripted driver switches autonomy on
REACHED_PAST_JUNCTION = 25.0  # m along the path beyond the junction exit


def _outcome(loop: ClosedLoop, case: Case, tracker: PathTracker, reached_s: float) -> str | None:
    snap = loop.result.snapshots[-1] if loop.result.snapshots else None
    if snap is None:
        return None
    if snap.min_distance < constraints.D_COLLISION:
        return "collision"
    v, _, _, x, y, phi = snap.ego
    centres = constraints.circle_centres(torch.tensor(x), torch.tensor(y), torch.tensor(phi))
    if float(geometry.road_edge_distance(centres[:, 0], centres[:, 1]).min()) < 0.0:
        return "left_road"
    _, _, s = tracker.track(
        torch.tensor(x, dtype=torch.float64),
        torch.tensor(y, dtype=torch.float64),
        torch.tensor(phi, dtype=torch.float64),
        path_index(case.route, case.exit_lane),
    )
    if float(s) >= reached_s:
        return "reached"
    if snap.state == "FALLBACK" and v < 0.1 and _latched(loop):
        return "fallback_stop"
    return None


def _latched(loop: ClosedLoop) -> bool:
    """Still in a stop that only the driver ends (a monitor stop with release_after > 0 may end by itself)."""
    sm = loop.controller.sm
    if sm.state != State.FALLBACK or sm.reason == Reason.ROUTE_COMPLETE:
        return False
    return sm.reason != Reason.MONITOR_FALLBACK or loop.controller.config.monitor.release_after == 0


def behaviors(result: LoopResult, case: Case) -> list[str]:
    """The avoidance behaviours seen while the controller drove (rules in the module docstring)."""
    tracker = PathTracker(torch.float64)
    active = [s for s in result.snapshots if s.state in ("ENGAGED", "FALLBACK")]
    if not active:
        return []
    v = np.array([s.ego[0] for s in active])
    found = []
    running_max = np.maximum.accumulate(v)
    if np.any((running_max - v >= 2.0) & (v > 0.5)):
        found.append("decelerating")
    stopped = v < 0.3
    if stopped.any():
        first_stop = int(np.argmax(stopped))
        run = np.flatnonzero(~stopped[first_stop:])
        stop_len = (run[0] if len(run) else len(stopped) - first_stop) * 0.1
        if len(run) and stop_len >= 1.0 and np.any(v[first_stop + run[0] :] > 1.0):
            found.append("pulling_up")
    if np.any(v >= TARGET_SPEED + 1.0):
        found.append("accelerating")
    xy = torch.tensor([[s.ego[3], s.ego[4], s.ego[5]] for s in active], dtype=torch.float64)
    lat, _, _ = tracker.track(xy[:, 0], xy[:, 1], xy[:, 2], path_index(case.route, case.exit_lane))
    if float(lat.abs().max()) >= 1.0:
        found.append("turning")
    return found


def run_case(
    case: Case,
    policy: LoadedPolicy,
    monitor: bool | MonitorSection = True,
    out: Path | None = None,
    figure: bool = True,
    live: LiveView | None = None,
) -> dict:
    """Run one case; returns the summary (and writes summary.json, birdseye.png, recording/ and drive.mcap to `out`).

    `monitor`: on or off with the controller's defaults, or a [monitor] section of its own. `live`: a
    Foxglove live view that gets the drive as it happens; the run is then paced at real time.
    """
    torch.set_num_threads(1)
    monitor_cfg = monitor if isinstance(monitor, MonitorSection) else MonitorSection(enabled=monitor)
    cfg = ControllerConfig(route=RouteSection(case.route, case.exit_lane), monitor=monitor_cfg)
    ecu = EcuConfig(
        route=case.route,
        exit_lane=case.exit_lane,
        start_s=case.ego_s,
        start_v=case.ego_v,
        driver=(DriverAction(ENGAGE_AT, "mode_on"),),
        seed=case.seed,
    )
    recorder = Recorder(out / "recording", new_drive_folder=False) if out else None
    session = TwinSession(case=case)
    if live:
        live.align(T0)
    wall = time.perf_counter()
    try:
        loop = ClosedLoop(cfg, policy, ecu, session, recorder=Fanout(recorder, live) if live else recorder)
        tracker = PathTracker(torch.float64)
        path = get_path(case.route, case.exit_lane)
        reached_s = path.length - STRAIGHT_LENGTH + REACHED_PAST_JUNCTION  # the exit straight starts at the junction
        state = {"outcome": None}

        def done(lp: ClosedLoop) -> bool:
            state["outcome"] = _outcome(lp, case, tracker, reached_s)
            return state["outcome"] is not None

        result = loop.run(case.duration, until=done, paced=live is not None)
        loop.close()
    finally:
        session.close()
        if recorder:
            recorder.close()
    snaps = result.snapshots
    distances = np.array([s.min_distance for s in snaps]) if snaps else np.array([math.inf])
    violation = 0.0
    for s in snaps:
        if s.vehicles:
            veh = torch.tensor([[v[1], v[2], v[3], v[4]] for v in s.vehicles], dtype=torch.float64)
            violation += float(
                constraints.violation_distance(
                    constraints.pair_distances(torch.tensor(s.ego, dtype=torch.float64), veh)
                )
            )
    summary = {
        "case": case.name,
        "policy": policy.metadata.name,
        "monitor": "on" if monitor_cfg.enabled else "off",
        "outcome": state["outcome"] or "timeout",
        "min_distance_m": round(float(distances.min()), 4),
        "violation": round(violation, 6),
        "monitor_interventions": loop.controller.counts["interventions"],
        "fallbacks": loop.controller.counts["fallbacks"],
        "duration_s": round(snaps[-1].t if snaps else 0.0, 2),
        "behaviors": behaviors(result, case),
        "wall_s": round(time.perf_counter() - wall, 2),
    }
    if out:
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        mcap_export.convert(out / "recording", out / "drive.mcap")
        if figure:
            from .birdseye import draw

            draw(result, case, summary, out / "birdseye.png")
    return summary


def deterministic_part(summary: dict) -> dict:
    """The summary without wall-clock fields (what must be identical between two runs)."""
    return {k: v for k, v in summary.items() if k != "wall_s"}
