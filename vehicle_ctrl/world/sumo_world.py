"""The SUMO world through libsumo: one in-process API for the twin service and the training env.

reset (random traffic or a scripted case) -> place_ego -> step -> vehicles /
light. SUMO reports front-bumper positions and angles clockwise from north
in degrees; everything leaving this module is in the intersection frame
(vehicle centre, heading from +x counter-clockwise, radians). libsumo holds
one simulation per process, hence one SumoWorld per process.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import libsumo as traci
import numpy as np

from ..core.geometry import APPROACH_HEADING, APPROACHES, JUNCTION_HALF, MOVEMENTS, ROAD_HALF_WIDTH, rotate_xy
from ..core.observation import TrafficArrays
from .cases import Case
from .network import network_file

STEP_LENGTH = 0.1
EGO_ID = "ego"
EGO_LENGTH, EGO_WIDTH = 4.8, 2.0
VEHICLE_LENGTH, VEHICLE_WIDTH = 4.8, 2.0
MIN_GAP = 2.5  # m, SUMO's standstill gap of the random and scripted traffic
LEFT_OF = {"south": "west", "west": "north", "north": "east", "east": "south"}
RIGHT_OF = {v: k for k, v in LEFT_OF.items()}
OPPOSITE = {"south": "north", "north": "south", "east": "west", "west": "east"}
SUMO_LANE = {"left": 2, "straight": 1, "right": 0}  # SUMO lane 0 is the outer lane
_VAR_POS, _VAR_ANGLE, _VAR_SPEED = traci.constants.VAR_POSITION, traci.constants.VAR_ANGLE, traci.constants.VAR_SPEED


class SumoError(RuntimeError):
    """SUMO failed; the twin ends with a clear message and a non-zero exit code."""


def exit_arm(approach: str, movement: str) -> str:
    return {"left": LEFT_OF, "straight": OPPOSITE, "right": RIGHT_OF}[movement][approach]


def sumo_to_frame(x_front: float, y_front: float, angle_deg: float, length: float) -> tuple[float, float, float]:
    """SUMO front bumper + angle (clockwise from north, deg) -> centre + heading (from +x, CCW, rad)."""
    phi = math.pi - (math.pi - math.radians(90.0 - angle_deg)) % (2.0 * math.pi)  # wrapped to (-pi, pi]
    return x_front - 0.5 * length * math.cos(phi), y_front - 0.5 * length * math.sin(phi), phi


def frame_to_sumo(x: float, y: float, phi: float, length: float) -> tuple[float, float, float]:
    """Centre + heading -> SUMO front bumper + angle in [0, 360)."""
    return x + 0.5 * length * math.cos(phi), y + 0.5 * length * math.sin(phi), (90.0 - math.degrees(phi)) % 360.0


@dataclass(frozen=True)
class Vehicle:
    id: str
    x: float
    y: float
    v: float
    phi: float
    length: float
    width: float
    approach: str
    movement: str


@dataclass(frozen=True)
class WorldConfig:
    flow_vph: float = 800.0  # random traffic, vehicles/hour per origin-destination pair (12 pairs)
    warmup_s: float = 100.0  # random traffic runs this long before the ego enters
    light: str = "green"  # "green": held green for the ego's (south) approach; "cycle": the 4-phase program
    max_speed: float = 8.0  # random traffic's vType maxSpeed (the authors' value)
    # Share of random traffic that ignores right of way at the junction (like the cases' aggressive vehicles)
    non_yielding: float = 0.0
    # held green: stopped vehicles on the held-red approaches beyond this distance from the centre are removed (0:
    # never)
    queue_keep_m: float = 50.0

    def __post_init__(self) -> None:
        checked_flow(self.flow_vph)
        if not 0.0 <= self.non_yielding <= 1.0:
            raise ValueError(f"non_yielding must be a share in [0, 1], got {self.non_yielding}")
        if self.queue_keep_m != 0.0 and self.queue_keep_m <= JUNCTION_HALF + 2.0 * VEHICLE_LENGTH:
            raise ValueError(
                f"queue_keep_m must be 0 (off) or keep at least two vehicles behind the stop line (> "
                f"{JUNCTION_HALF + 2.0 * VEHICLE_LENGTH:g} m), "
                f"got {self.queue_keep_m}"
            )


MAX_FLOW_VPH = 3600.0  # one vehicle a second per origin-destination pair: SUMO's insertion probability 1


def checked_flow(flow_vph: float) -> float:
    """`flow_vph` as a float, or ValueError where SUMO cannot insert that much traffic."""
    if not 0.0 <= flow_vph <= MAX_FLOW_VPH:
        raise ValueError(f"flow_vph must be in [0, {MAX_FLOW_VPH:g}] vehicles/hour, got {flow_vph}")
    return float(flow_vph)


FLOW_PREFIXES = ("f_", "n_")  # SUMO's own traffic (rule-keeping, non-yielding); scripted ids are their own


def is_flow_vehicle(vid: str) -> bool:
    """Whether a vehicle is of the random flows rather than scripted (a case's, a scenario's) or the ego."""
    return vid.startswith(FLOW_PREFIXES)


def _routes_xml(flow_vph: float, max_speed: float, non_yielding: float = 0.0) -> str:
    car = (
        f'length="{VEHICLE_LENGTH}" width="{VEHICLE_WIDTH}" accel="2.6" decel="4.5" sigma="0.5" tau="1" '
        f'minGap="{MIN_GAP}" maxSpeed="{max_speed}" carFollowModel="Krauss"'
    )
    lines = [
        "<routes>",
        f'  <vType id="car" {car}/>',
        # SUMO's junction model: ignore every foe (approaching or already on the junction) at any speed.
        f'  <vType id="non_yielding" {car} jmIgnoreFoeProb="1" jmIgnoreFoeSpeed="100" jmIgnoreJunctionFoeProb="1"/>',
        f'  <vType id="scripted" length="{VEHICLE_LENGTH}" width="{VEHICLE_WIDTH}" accel="2.6" decel="4.5" '
        f'sigma="0" tau="1" minGap="{MIN_GAP}" maxSpeed="20"/>',
        f'  <vType id="ego" length="{EGO_LENGTH}" width="{EGO_WIDTH}" maxSpeed="35" color="1,0,0"/>',
    ]
    for a in APPROACHES:
        for m in MOVEMENTS:
            lines.append(f'  <route id="{a}_{m}" edges="{a}_in {exit_arm(a, m)}_out"/>')
    if flow_vph > 0:
        p = flow_vph / MAX_FLOW_VPH
        shares = (("f", "car", 1.0 - non_yielding), ("n", "non_yielding", non_yielding))  # FLOW_PREFIXES
        for a in APPROACHES:
            for m in MOVEMENTS:
                for prefix, vtype, share in shares:
                    if share > 0:
                        lines.append(
                            f'  <flow id="{prefix}_{a}_{m}" type="{vtype}" route="{a}_{m}" begin="0" end="1e7" '
                            f'probability="{p * share:.6f}" '
                            f'departLane="{SUMO_LANE[m]}" departPos="base" departSpeed="random"/>'
                        )
    lines.append("</routes>")
    return "\n".join(lines)


class SumoWorld:
    """A libsumo simulation of the intersection with the ego placed from its pose every step."""

    def __init__(self, config: WorldConfig = WorldConfig()) -> None:
        self.config = config
        self._tmp = tempfile.TemporaryDirectory(prefix="vehicle_twin_")
        self._started = False
        self._case: Case | None = None
        self._held: dict[
            str, object
        ] = {}  # scripted vehicles standing until the ego has travelled their release_at_ego_s
        self._known: set[str] = set()
        self._routes: dict[str, tuple[str, str]] = {}
        self._codes: dict[str, tuple[int, int]] = {}  # the same routes as APPROACHES / MOVEMENTS indices
        self._light_index: dict[str, int] = {}
        self._held_red: frozenset[int] = frozenset()  # approach codes whose queues can never move (held green only)
        self._steps = 0
        self.ego_travelled = 0.0
        self._last_ego: tuple[float, float] | None = None
        self.time = 0.0

    # -- life cycle -------------------------------------------------------
    def _args(self, seed: int, flow_vph: float) -> list[str]:
        routes = Path(self._tmp.name) / f"routes_{flow_vph:g}.rou.xml"
        routes.write_text(_routes_xml(flow_vph, self.config.max_speed, self.config.non_yielding))
        return [
            "sumo",
            "-n",
            str(network_file()),
            "-r",
            str(routes),
            "--step-length",
            str(STEP_LENGTH),
            "--seed",
            str(seed),
            "--no-step-log",
            "true",
            "--no-warnings",
            "true",
            "--collision.action",
            "none",  # collisions are judged by our constraint model
            "--time-to-teleport",
            "-1",
            "--default.speeddev",
            "0.1",
            "--max-depart-delay",
            "10",  # a vehicle that cannot enter a full lane in 10 s is dropped: no unbounded backlog behind a held red
        ]

    def _load(self, seed: int, flow_vph: float) -> None:
        args = self._args(seed, flow_vph)
        try:
            if self._started:
                traci.load(args[1:])
            else:
                traci.start(args)
                self._started = True
        except traci.TraCIException as exc:
            raise SumoError(f"SUMO failed to start: {exc}") from exc
        self._known.clear()
        self._routes.clear()
        self._codes.clear()
        self._held.clear()
        self._light_index = self._straight_link_index()
        self._steps = 0  # the queue trimming's once-a-second phase restarts with SUMO: a seed fixes the traffic
        self.time = 0.0
        self.ego_travelled = 0.0
        self._last_ego = None

    def close(self) -> None:
        if self._started:
            traci.close()
            self._started = False
        self._tmp.cleanup()

    def reset(self, seed: int = 0, case: Case | None = None, flow_vph: float | None = None) -> None:
        """Restart SUMO: a scripted case, or random traffic (`flow_vph`, else the config's) warmed up for `warmup_s`."""
        self._case = case
        if case:
            flow = case.background_flow
        else:
            flow = self.config.flow_vph if flow_vph is None else checked_flow(flow_vph)
        self._load(seed if case is None else case.seed, flow)
        self._apply_light(case.light if case else self.config.light)
        held = case is None and self.config.light == "green" and self.config.queue_keep_m > 0.0
        self._held_red = (
            frozenset(APPROACHES.index(a) for a, state in self.light().items() if state == "red")
            if held
            else frozenset()
        )
        if case:
            for v in case.vehicles:
                self.add_scripted(v)
            warmup = 0.0
        else:
            warmup = self.config.warmup_s
        for _ in range(int(round(warmup / STEP_LENGTH))):
            self._simulation_step()

    # -- ego --------------------------------------------------------------
    def add_ego(self, movement: str, exit_lane: int) -> None:
        """Insert the ego vehicle on its route; place_ego positions it from then on."""
        if EGO_ID in traci.vehicle.getIDList() or EGO_ID in traci.simulation.getPendingVehicles():
            traci.vehicle.remove(EGO_ID)
        traci.vehicle.add(
            EGO_ID, f"south_{movement}", typeID="ego", depart="now", departLane=str(SUMO_LANE[movement]), departPos="0"
        )
        traci.vehicle.setSpeedMode(EGO_ID, 0)
        traci.vehicle.setLaneChangeMode(EGO_ID, 0)
        self.ego_travelled = 0.0
        self._last_ego = None

    def clear_start(self, x: float, y: float, phi: float, v: float, decel: float = 4.0) -> int:
        """Remove the random vehicles that would make the ego's start a collision or an unavoidable one.

        The training env drops the ego at a random point of its lane in warmed-up
        traffic; without this, about a third of the episodes started on top of
        a queued or passing vehicle (collision at the first step, whatever the
        action). Cleared: a vehicle in the ego's lane (centre within 2 m of its
        line) ahead closer than a stop from v at `decel` plus two safety
        gaps, or behind closer than 8 m plus 1.5 s of its closing speed.
        Returns the number removed.
        """
        c, s = math.cos(phi), math.sin(phi)
        ahead = 2.0 * (VEHICLE_LENGTH + MIN_GAP) + v * v / (2.0 * decel)
        removed = 0
        for vid, res in traci.vehicle.getAllSubscriptionResults().items():
            if vid == EGO_ID or not res:
                continue
            vx, vy, _ = sumo_to_frame(*res[_VAR_POS], res[_VAR_ANGLE], VEHICLE_LENGTH)
            fwd, left = c * (vx - x) + s * (vy - y), -s * (vx - x) + c * (vy - y)
            behind = 8.0 + 1.5 * max(res[_VAR_SPEED] - v, 0.0)
            if abs(left) < 2.0 and -behind < fwd < ahead:
                self._remove(vid)
                removed += 1
        return removed

    def _remove(self, vid: str) -> None:
        traci.vehicle.unsubscribe(vid)  # libsumo fails the next step on a subscription of a removed vehicle
        traci.vehicle.remove(vid)
        self._forget(vid)

    def _forget(self, vid: str) -> None:
        self._routes.pop(vid, None)
        self._codes.pop(vid, None)
        self._known.discard(vid)

    def remove_ego(self) -> None:
        if EGO_ID in traci.vehicle.getIDList() or EGO_ID in traci.simulation.getPendingVehicles():
            traci.vehicle.remove(EGO_ID)
        self._last_ego = None

    def place_ego(self, x: float, y: float, phi: float, v: float) -> None:
        """Place the ego (centre, heading) before the next step, so SUMO vehicles react to it."""
        fx, fy, angle = frame_to_sumo(x, y, phi, EGO_LENGTH)
        try:
            traci.vehicle.moveToXY(EGO_ID, "", -1, fx, fy, angle, keepRoute=1)
        except traci.TraCIException:
            traci.vehicle.moveToXY(EGO_ID, "", -1, fx, fy, angle, keepRoute=2)  # off its route: free placement
        traci.vehicle.setPreviousSpeed(EGO_ID, max(v, 0.0))
        if self._last_ego is not None:
            self.ego_travelled += math.hypot(x - self._last_ego[0], y - self._last_ego[1])
        self._last_ego = (x, y)

    # -- stepping and reading ----------------------------------------------
    def _trim_held_queues(self) -> None:
        """Remove the stopped vehicles far back in the queues of the approaches a held green keeps red.

        Those queues never move again while the light holds, and at the
        default flows they grow to half the vehicles in SUMO and most of its
        step time. Only the queue heads can meet the ego or fill an
        observation slot (two per lane group, nearest first), so removing the
        rest (beyond `queue_keep_m` from the centre, checked once a simulated
        second) changes nothing the ego sees and makes SUMO's step 1.3-1.6x
        faster (bench/env_steps.py). Called before a step, so that step's
        subscription results no longer hold them.
        """
        keep = self.config.queue_keep_m
        for vid, res in traci.vehicle.getAllSubscriptionResults().items():
            code = self._codes.get(vid)
            if code is None or code[0] not in self._held_red or not res or res[_VAR_SPEED] > 0.1:
                continue
            x, y = res[_VAR_POS]
            if max(abs(x), abs(y)) > keep:
                self._remove(vid)

    def _simulation_step(self) -> None:
        if self._held_red and self._steps % 10 == 0:
            self._trim_held_queues()
        self._steps += 1
        try:
            traci.simulationStep()
        except traci.TraCIException as exc:
            raise SumoError(f"SUMO step failed at t={self.time:.1f}s: {exc}") from exc
        self.time += STEP_LENGTH
        for vid in traci.simulation.getArrivedIDList():
            self._forget(vid)
        for vid in traci.simulation.getDepartedIDList():
            if vid != EGO_ID:
                traci.vehicle.subscribe(vid, (_VAR_POS, _VAR_ANGLE, _VAR_SPEED))
                self._known.add(vid)
                self._routes[vid] = approach, movement = self._route_of(vid)  # routes never change: ask SUMO once
                self._codes[vid] = APPROACHES.index(approach), MOVEMENTS.index(movement)

    def step(self) -> None:
        self._release_scripted()
        self._simulation_step()

    def vehicles(self) -> list[Vehicle]:
        out = []
        for vid, res in traci.vehicle.getAllSubscriptionResults().items():
            if vid == EGO_ID or not res:
                continue
            (fx, fy), angle, speed = res[_VAR_POS], res[_VAR_ANGLE], res[_VAR_SPEED]
            x, y, phi = sumo_to_frame(fx, fy, angle, VEHICLE_LENGTH)
            approach, movement = self._routes[vid]
            out.append(Vehicle(vid, x, y, speed, phi, VEHICLE_LENGTH, VEHICLE_WIDTH, approach, movement))
        return out

    def traffic_arrays(self) -> TrafficArrays:
        """All vehicles as arrays, converted in one vectorised pass (the training env's hot path)."""
        codes = self._codes
        rows = [
            (*r[_VAR_POS], r[_VAR_ANGLE], r[_VAR_SPEED], *codes[vid])
            for vid, r in traci.vehicle.getAllSubscriptionResults().items()
            if r and vid != EGO_ID
        ]
        if not rows:
            return TrafficArrays.empty()
        a = np.array(rows, dtype=np.float64)
        phi = np.pi - (np.pi - np.radians(90.0 - a[:, 2])) % (2 * np.pi)
        code = a[:, 4:6].astype(np.int64)
        return TrafficArrays(
            x=a[:, 0] - 0.5 * VEHICLE_LENGTH * np.cos(phi),
            y=a[:, 1] - 0.5 * VEHICLE_LENGTH * np.sin(phi),
            v=a[:, 3],
            phi=phi,
            approach=code[:, 0],
            movement=code[:, 1],
        )

    def ego_sumo_pose(self) -> tuple[float, float, float]:
        """The ego as SUMO holds it, converted back to the frame (tests the round trip)."""
        (fx, fy), angle = traci.vehicle.getPosition(EGO_ID), traci.vehicle.getAngle(EGO_ID)
        return sumo_to_frame(fx, fy, angle, EGO_LENGTH)

    @staticmethod
    def _route_of(vid: str) -> tuple[str, str]:
        # Flow vehicles are "f_<approach>_<movement>.<n>"; scripted ones carry their route id.
        approach, movement = traci.vehicle.getRouteID(vid).split("_")
        return approach, movement

    # -- traffic light ----------------------------------------------------
    def _straight_link_index(self) -> dict[str, int]:
        index = {}
        for i, links in enumerate(traci.trafficlight.getControlledLinks("C")):
            for from_lane, _to, _via in links:
                edge, lane = from_lane.rsplit("_", 1)
                if int(lane) == SUMO_LANE["straight"]:
                    index.setdefault(edge.removesuffix("_in"), i)
        return index

    def _apply_light(self, mode: str) -> None:
        traci.trafficlight.setPhase("C", 0)  # phase 0: green north-south
        if mode == "green":
            traci.trafficlight.setPhaseDuration("C", 1e7)

    def light(self) -> dict[str, str]:
        """Signal per approach for its straight movement: 'green', 'yellow' or 'red'."""
        state = traci.trafficlight.getRedYellowGreenState("C")
        name = {"G": "green", "g": "green", "y": "yellow", "Y": "yellow"}
        return {a: name.get(state[i], "red") for a, i in self._light_index.items()}

    # -- scripted vehicles ------------------------------------------------
    def add_scripted(self, v) -> None:
        """Insert a case vehicle (vehicle_ctrl.world.cases.CaseVehicle) now."""
        lane_length = traci.lane.getLength(f"{v.approach}_in_{SUMO_LANE[v.movement]}")
        held = v.release_at_ego_s > 0.0
        traci.vehicle.add(
            v.id,
            f"{v.approach}_{v.movement}",
            typeID="scripted",
            depart="now",
            departLane=str(SUMO_LANE[v.movement]),
            departPos=f"{lane_length - v.s:.2f}",
            departSpeed="0" if held else f"{v.v:.2f}",
        )
        traci.vehicle.setLaneChangeMode(v.id, 0)
        if v.aggressive:
            traci.vehicle.setSpeedMode(v.id, 0)  # no yielding, no car following: keeps its speed
        traci.vehicle.setMaxSpeed(v.id, max(v.v, 0.1))
        traci.vehicle.setSpeed(v.id, 0.0 if held else v.v)
        if held:
            self._held[v.id] = v
        else:
            self._release(v)

    def add_conflicting(self, v) -> int:
        """Insert an aggressive vehicle into random traffic with its approach cleared ahead of it (the training env's
        conflicts).

        The cases' aggressive vehicles come on empty approaches. In random
        traffic a held-red queue would stand in its way, and its heads would
        fill the observation's slots of that approach, nearer to the ego than
        the vehicle itself; so the vehicles between it and the stop line
        (every lane of its approach, up to 5 m past the line) are removed
        first. Returns the number removed.
        """
        code = APPROACHES.index(v.approach)
        to_south = APPROACH_HEADING["south"] - APPROACH_HEADING[v.approach]  # turns its arm onto the south arm
        removed = 0
        for vid, res in traci.vehicle.getAllSubscriptionResults().items():
            if not res or self._codes.get(vid, (None,))[0] != code:
                continue
            x, y = rotate_xy(*res[_VAR_POS], to_south)
            before_line = -y  # on the south arm, incoming traffic drives north at y = -distance
            if (
                abs(x) < ROAD_HALF_WIDTH
                and JUNCTION_HALF - 5.0 < before_line < JUNCTION_HALF + v.s + VEHICLE_LENGTH + MIN_GAP
            ):
                self._remove(vid)
                removed += 1
        self.add_scripted(v)
        return removed

    def _release(self, v) -> None:
        traci.vehicle.setSpeed(v.id, v.v if v.aggressive else -1)

    def _release_scripted(self) -> None:
        for v in list(self._held.values()):
            if self.ego_travelled >= v.release_at_ego_s and v.id in self._known:
                del self._held[v.id]
                self._release(v)


def traffic_arrays(vehicles: list[Vehicle]) -> TrafficArrays:
    return TrafficArrays(
        x=np.array([v.x for v in vehicles], dtype=np.float64),
        y=np.array([v.y for v in vehicles], dtype=np.float64),
        v=np.array([v.v for v in vehicles], dtype=np.float64),
        phi=np.array([v.phi for v in vehicles], dtype=np.float64),
        approach=np.array([APPROACHES.index(v.approach) for v in vehicles], dtype=np.int64),
        movement=np.array([MOVEMENTS.index(v.movement) for v in vehicles], dtype=np.int64),
    )
