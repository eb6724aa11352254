"""GCBF monitor and limiter chain, on scenarios built from the core model."""

import dataclasses
import math
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vehicle_ctrl import compiled as compiled_module
from vehicle_ctrl.core import backup, constraints, dynamics, predictor
from vehicle_ctrl.core.action import STEER_ENVELOPE
from vehicle_ctrl.core.paths import get_path
from vehicle_ctrl.policy.format import load_policy
from vehicle_ctrl.runtime.config import ControllerConfig, RouteSection, load_config
from vehicle_ctrl.runtime.controller import build_monitor
from vehicle_ctrl.safety.lane_keep import LaneKeepingSteer
from vehicle_ctrl.safety.limiter import LIMITER_ORDER, LimiterChain, LimiterConfig
from vehicle_ctrl.safety.monitor import FALLBACK, PASSED, REPLACED, YIELDED, GcbfMonitor, MonitorConfig

REPO = Path(__file__).resolve().parents[1]
NORTH = math.pi / 2
STRAIGHT_N = predictor.route_descriptor("south", "straight")


@pytest.fixture(scope="module")
def monitor():
    return GcbfMonitor()


def _ego(v, y=-40.0, x=5.625):
    return [v, 0.0, 0.0, x, y, NORTH]


def test_safe_action_passes_untouched(monitor):
    far_ahead = np.array([[5.625, 10.0, 8.0, NORTH]])
    verdict = monitor.check(_ego(8.0), (0.0, 0.5), far_ahead, np.array([STRAIGHT_N]))
    assert verdict.verdict == PASSED and verdict.action == (0.0, 0.5) and verdict.margin <= 0.0


def _rollout_min_distance(ego, action, vehicle, steps=30):
    s = torch.tensor(ego, dtype=torch.float64)
    v = torch.tensor([vehicle], dtype=torch.float64)
    r = torch.tensor([STRAIGHT_N], dtype=torch.float64)
    best = math.inf
    for _ in range(steps):
        s = dynamics.step(s, torch.tensor(action, dtype=torch.float64))
        v = predictor.predict_step(v, r)
        best = min(best, float(constraints.pair_distances(s, v).min()))
    return best


def test_collision_course_is_caught_and_replacement_keeps_margin(monitor):
    # A stopped vehicle 12 m ahead; the policy wants to accelerate into it.
    stopped = [5.625, -28.0, 0.0, NORTH]
    assert _rollout_min_distance(_ego(8.0), (0.0, 2.0), stopped) < constraints.D_COLLISION
    ego = _ego(8.0)
    kept = []
    for _ in range(40):  # closed loop: the monitor decides every step
        verdict = monitor.check(ego, (0.0, 2.0), np.array([stopped]), np.array([STRAIGHT_N]))
        assert verdict.verdict in (REPLACED, FALLBACK) or verdict.margin <= 0.0
        kept.append(verdict.verdict)
        s = dynamics.step(torch.tensor(ego, dtype=torch.float64), torch.tensor(verdict.action, dtype=torch.float64))
        ego = s.tolist()
        d = float(constraints.pair_distances(s, torch.tensor([stopped], dtype=torch.float64)).min())
        assert d > constraints.D_SAFE_COUNT
    assert REPLACED in kept  # it avoided the vehicle by braking or steering around it


@settings(max_examples=30, deadline=None)
@given(
    speed=st.floats(0.0, 12.0),
    gap=st.floats(6.0, 60.0),
    lead_speed=st.floats(0.0, 12.0),
    steer=st.floats(-0.4, 0.4),
    accel=st.floats(-4.0, 2.0),
)
def test_batched_pass_judges_the_policy_action_as_it_alone(monitor, speed, gap, lead_speed, steer, accel):
    # The policy's action is checked alone (its own graph) before any grid:
    # its verdict must be what the same functions say of it alone, in eager mode.
    ego = torch.tensor(_ego(speed), dtype=torch.float64)
    veh = torch.tensor([[5.625, -40.0 + gap, lead_speed, NORTH]] + [[1e4, 1e4, 0.0, 0.0]] * 15, dtype=torch.float64)
    rts = torch.tensor([STRAIGHT_N] + [[0.0, 0.0]] * 15, dtype=torch.float64)
    with torch.inference_mode():
        alone = float(monitor.margins(ego, torch.tensor([[steer, accel]], dtype=torch.float64), veh, rts)[0].max())
    verdict = monitor.check(ego.tolist(), (steer, accel), veh[:1].numpy(), rts[:1].numpy())
    assert verdict.proposed_margin == pytest.approx(alone, abs=1e-9)
    assert (verdict.verdict == PASSED) == (alone <= 0.0)
    if verdict.verdict == PASSED:
        assert verdict.candidates_passing is None  # the grid was not needed
    else:
        assert 0 <= verdict.candidates_passing <= monitor.grid.shape[0]


def test_choice_made_in_the_graph_is_the_closest_passing_the_clear_brake_or_the_least_violating_brake(monitor):
    # The traced graph also chooses; recompute the choice from the eager margins in numpy,
    # on seeded scenes (a lead vehicle at various gaps) that give all four verdicts.
    rng = np.random.default_rng(5)
    grid = monitor.grid.numpy()
    lo, hi = monitor.scaling.accel_range
    brake = np.flatnonzero(grid[:, 1] == lo)
    seen = {PASSED: 0, REPLACED: 0, YIELDED: 0, FALLBACK: 0}
    west = predictor.route_descriptor("west", "straight")
    for i in range(100):
        steer, accel = rng.uniform(-0.4, 0.4), rng.uniform(0.5, 2.0)
        if i % 2:  # a lead vehicle in the ego's lane
            speed, gap, lead_speed = rng.uniform(4.0, 12.0), rng.uniform(6.0, 30.0), rng.uniform(0.0, 6.0)
            other, route = [5.625, -40.0 + gap, lead_speed, NORTH], STRAIGHT_N
        else:  # a slow ego, a vehicle crossing a few metres ahead
            speed, other, route = (
                rng.uniform(0.0, 1.0),
                [rng.uniform(-2.0, 1.5), rng.uniform(-35.5, -34.0), rng.uniform(6.0, 12.0), 0.0],
                west,
            )
        ego = torch.tensor(_ego(speed), dtype=torch.float64)
        veh = torch.tensor([other] + [[1e4, 1e4, 0.0, 0.0]] * 15, dtype=torch.float64)
        rts = torch.tensor([route] + [[0.0, 0.0]] * 15, dtype=torch.float64)
        with torch.inference_mode():
            full, clear = monitor.margins(ego, monitor.grid, veh, rts)
        hard, road = full[:, :-2].amax(dim=-1).numpy(), clear[:, -4:-2].amax(dim=-1).numpy()
        margins, clear = full.amax(dim=-1).numpy(), clear.amax(dim=-1).numpy()
        verdict = monitor.check(ego.tolist(), (steer, accel), veh[:1].numpy(), rts[:1].numpy())
        seen[verdict.verdict] += 1
        passing = margins <= 0.0
        if verdict.verdict == PASSED:
            continue
        assert verdict.candidates_passing == int(passing.sum())
        if passing.any():
            cost = np.where(
                passing, ((grid[:, 0] - steer) / 0.4) ** 2 + ((grid[:, 1] - accel) * 2.0 / (hi - lo)) ** 2, np.inf
            )
            want, verdict_want = int(cost.argmin()), REPLACED
        elif (clear[brake] <= 0.0).any():  # no candidate meets the GCBF condition, but braking stays clear
            want, verdict_want = (
                int(brake[np.where(clear[brake] <= 0.0, np.abs(grid[brake, 0] - steer), np.inf).argmin()]),
                YIELDED,
            )
        else:
            want, verdict_want = _fallback_row(brake, hard, road), FALLBACK
        assert verdict.verdict == verdict_want
        assert verdict.action == pytest.approx(tuple(grid[want]), abs=1e-12)
        assert verdict.margin == pytest.approx(float((clear if verdict_want == YIELDED else margins)[want]), abs=1e-9)
    assert min(seen.values()) >= 5, seen


def test_a_latched_stop_steers_by_the_braking_candidate_that_stays_clear_nearest_now_else_the_least_violating(monitor):
    # `brake` chooses among the braking candidates only, recomputed here from the eager margins in numpy.
    rng = np.random.default_rng(7)
    grid = monitor.grid.numpy()
    brake = np.flatnonzero(grid[:, 1] == monitor.scaling.accel_range[0])
    seen = {YIELDED: 0, FALLBACK: 0}
    for _ in range(40):
        speed, gap, lateral = rng.uniform(2.0, 10.0), rng.uniform(4.0, 16.0), rng.uniform(-3.0, 3.0)
        steer = rng.uniform(-0.4, 0.4)
        ego = torch.tensor(_ego(speed), dtype=torch.float64)
        veh = torch.tensor(
            [[5.625 + lateral, -40.0 + gap, 2.5, NORTH]] + [[1e4, 1e4, 0.0, 0.0]] * 15, dtype=torch.float64
        )
        rts = torch.tensor([STRAIGHT_N] + [[0.0, 0.0]] * 15, dtype=torch.float64)
        with torch.inference_mode():
            full, clear = monitor.margins(ego, monitor.grid, veh, rts)
        hard = full[:, :-2].amax(dim=-1).numpy()  # the centre line (the last two columns) is soft
        road = clear[:, -4:-2].amax(dim=-1).numpy()  # the road edge: the two columns before
        clear = clear[:, :-2].amax(dim=-1).numpy()
        verdict = monitor.brake(ego.tolist(), steer, veh[:1].numpy(), rts[:1].numpy())
        seen[verdict.verdict] += 1
        if (clear[brake] <= 0.0).any():
            want, kind = (
                int(brake[np.where(clear[brake] <= 0.0, np.abs(grid[brake, 0] - steer), np.inf).argmin()]),
                YIELDED,
            )
        else:
            want, kind = _fallback_row(brake, hard, road), FALLBACK
        assert verdict.verdict == kind and verdict.action == pytest.approx(tuple(grid[want]), abs=1e-12)
    assert min(seen.values()) >= 3, seen


def test_the_worst_vehicle_of_a_verdict_is_its_row_in_the_callers_vehicles(monitor):
    # The constraint names count the monitor's nearest-first order; the caller's rows are in any order.
    vehicles = np.array([[5.625, 30.0, 8.0, NORTH], [1e3, 1e3, 0.0, 0.0], [5.625, -35.0, 0.0, NORTH]])
    rts = np.array([STRAIGHT_N] * 3)
    verdict = monitor.check(_ego(6.0), (0.0, 1.0), vehicles, rts)
    assert verdict.worst_constraint.startswith("veh0/") and monitor.worst_vehicle(verdict, _ego(6.0), vehicles) == 2
    road = dataclasses.replace(verdict, worst_constraint="road/front")
    assert monitor.worst_vehicle(road, _ego(6.0), vehicles) is None


def test_during_a_stop_a_refused_action_gets_the_stops_choice_not_a_grid_search(monitor):
    # In a monitor stop only the braking choice is sent: the policy's action is checked alone, and
    # when it fails it is answered by the stop's verdict (one grid pass per decision, not two).
    too_close, rts = np.array([[5.625, -35.0, 0.0, NORTH]]), np.array([STRAIGHT_N])
    stop = monitor.brake(_ego(6.0), 0.1, too_close, rts)
    refused = monitor.check(_ego(6.0), (0.0, 1.0), too_close, rts, otherwise=stop)
    assert (refused.verdict, refused.action, refused.margin) == (stop.verdict, stop.action, stop.margin)
    assert refused.proposed == (0.0, 1.0) and refused.proposed_margin > 0.0
    assert refused.candidates_passing == stop.candidates_passing
    clear = np.array([[5.625, 20.0, 8.0, NORTH]])
    passed = monitor.check(_ego(6.0), (0.0, 0.5), clear, rts, otherwise=monitor.brake(_ego(6.0), 0.0, clear, rts))
    assert passed.verdict == PASSED and passed.action == (0.0, 0.5)


def test_yields_without_latching_when_only_the_other_vehicle_closes_the_gap(monitor):
    # The ego stands at the stop line; a vehicle crosses 5 m ahead at 8-12 m/s. The distance
    # shrinks faster than the GCBF condition allows whatever the ego does, so no candidate
    # passes; yet standing still keeps it clear. The monitor brakes (a yield) instead of the
    # latched fallback, and the vehicle goes by with the ego clear of it.
    route = np.array([predictor.route_descriptor("west", "straight")])
    for speed in (8.0, 10.0, 12.0):
        crossing = [0.0, -35.0, speed, 0.0]
        verdict = monitor.check(_ego(0.0), (0.0, 1.0), np.array([crossing]), route)
        assert verdict.verdict == YIELDED and verdict.candidates_passing == 0
        assert verdict.action == (0.0, monitor.scaling.accel_range[0]) and verdict.margin <= 0.0
        ego, veh = torch.tensor(_ego(0.0), dtype=torch.float64), torch.tensor([crossing], dtype=torch.float64)
        for _ in range(20):  # 2 s of braking at standstill while the vehicle crosses
            ego = dynamics.step(ego, torch.tensor(verdict.action, dtype=torch.float64))
            veh = predictor.predict_step(veh, torch.tensor(route, dtype=torch.float64))
            assert float(constraints.pair_distances(ego, veh).min()) > constraints.D_SAFE_TRAIN


def test_fallback_brakes_when_nothing_passes(monitor):
    # Already inside the safe distance: no candidate can satisfy h <= 0 on the way.
    too_close = np.array([[5.625, -35.0, 0.0, NORTH]])
    verdict = monitor.check(_ego(6.0), (0.0, 1.0), too_close, np.array([STRAIGHT_N]))
    assert verdict.verdict == FALLBACK
    assert verdict.action[1] == pytest.approx(monitor.scaling.accel_range[0])  # full braking
    assert verdict.margin > 0.0 and verdict.candidates_passing == 0
    assert verdict.worst_constraint.startswith("veh0/")


@pytest.mark.parametrize("lateral", [3.3, 3.45])
def test_just_inside_the_margin_a_car_beside_is_steered_away_from_not_a_latched_stop(monitor, lateral):
    # A car in the next lane, level with the ego, 3.3-3.45 m centre to centre: inside the 3.5 m
    # training margin, clear of the 2.5 m violation distance (an overtake ends here). No action
    # reaches h <= 0 within 0.1 s, so a path check of h <= 0 would fail every candidate and
    # latch the fallback. Held to "no deeper than now", steering away passes or yields.
    beside = np.array([[5.625 + lateral, -40.0, 5.0, NORTH]])
    toward = monitor.check(_ego(5.0), (-0.1, 0.0), beside, np.array([STRAIGHT_N]))
    assert toward.verdict in (REPLACED, YIELDED) and toward.proposed_margin > 0.0
    assert toward.action[0] > 0.0 and toward.margin <= 0.0  # away from the car beside, not a latched stop
    ego, veh = torch.tensor(_ego(5.0), dtype=torch.float64), torch.tensor(beside, dtype=torch.float64)
    for _ in range(monitor.config.m):
        ego = dynamics.step(ego, torch.tensor(toward.action, dtype=torch.float64))
        veh = predictor.predict_step(veh, torch.tensor([STRAIGHT_N], dtype=torch.float64))
    assert float(constraints.pair_distances(ego, veh).min()) > lateral  # the distance grew


def test_centre_line_keeps_the_car_on_its_side_outside_the_junction_only(monitor):
    # In the inner lane of the approach, heading left at 6 m/s: steering on to the left takes the
    # car across the centre line into the oncoming lanes; the monitor turns it back. The same
    # heading inside the junction (a left turn crosses x = 0 there) passes: no centre line there.
    left = 0.15
    approach = monitor.check(
        [6.0, 0.0, 0.0, 1.875, -60.0, NORTH + left], (0.4, 0.0), np.zeros((0, 4)), np.zeros((0, 2))
    )
    assert approach.verdict == REPLACED and approach.worst_constraint.startswith("centre_line")
    assert approach.proposed_margin > 0.0 and approach.action[0] < 0.4
    junction = monitor.check(
        [6.0, 0.0, 0.0, 1.875, -10.0, NORTH + left], (0.4, 0.0), np.zeros((0, 4)), np.zeros((0, 2))
    )
    assert junction.verdict == PASSED
    # On the west exit arm after a left turn, the car's side is north of the centre line (y > 0).
    west = monitor.check([6.0, 0.0, 0.0, -40.0, 1.875, math.pi + left], (0.4, 0.0), np.zeros((0, 4)), np.zeros((0, 2)))
    assert west.verdict == REPLACED and west.worst_constraint.startswith("centre_line")
    assert (
        monitor.check([6.0, 0.0, 0.0, -40.0, 5.625, math.pi], (0.0, 0.0), np.zeros((0, 4)), np.zeros((0, 2))).verdict
        == PASSED
    )


def test_a_car_that_will_touch_the_centre_line_margin_whatever_it_does_is_steered_back_not_stopped(monitor):
    # 1.2 m from the line on the approach, heading 0.25 rad towards it at 6 m/s: no candidate keeps
    # the 1 m margin. The centre line is soft: the car is steered away (right) at the policy's
    # acceleration, no latched fallback. A stopped car just ahead as well makes the hard constraints
    # fail, and then it is the fallback, braking.
    ego = [6.0, 0.0, 0.0, 1.2, -60.0, NORTH + 0.25]
    verdict = monitor.check(ego, (0.4, 0.0), np.zeros((0, 4)), np.zeros((0, 2)))
    assert verdict.verdict == REPLACED and verdict.candidates_passing == 0
    assert verdict.worst_constraint.startswith("centre_line") and verdict.margin > 0.0
    assert verdict.action[0] <= -0.2 and verdict.action[1] == pytest.approx(0.0)
    blocked = monitor.check(ego, (0.4, 0.0), np.array([[0.0, -57.0, 0.0, NORTH]]), np.array([[0.0, NORTH]]))
    assert blocked.verdict == FALLBACK and blocked.worst_constraint.startswith("veh") and blocked.action[1] == -4.0


@pytest.mark.parametrize("bad", [(math.nan, 0.0), (0.0, math.inf), (0.9, 0.0), (0.0, -9.0)])
def test_nan_or_out_of_range_actions_never_pass(monitor, bad):
    verdict = monitor.check(_ego(5.0), bad, np.zeros((0, 4)), np.zeros((0, 2)))
    assert verdict.verdict != PASSED
    assert all(math.isfinite(v) for v in verdict.action)
    assert abs(verdict.action[0]) <= 0.4 and -4.0 <= verdict.action[1] <= 2.0


def test_the_braking_stop_must_stay_on_the_road_too(monitor):
    # 8 m/s, 2.75 m from the right road edge, heading 0.15 rad towards it: the 0.3 s GCBF check alone
    # passes holding on, but a straight braking stop from there would end 0.6 m from the edge (1 m asked).
    ego = [8.0, 0.0, 0.0, 8.5, -60.0, NORTH - 0.15]
    gcbf_only = GcbfMonitor(MonitorConfig(backend="eager", backup_horizon=0.0))
    assert gcbf_only.check(ego, (0.0, 0.0), np.zeros((0, 4)), np.zeros((0, 2))).verdict == PASSED
    verdict = monitor.check(ego, (0.0, 0.0), np.zeros((0, 4)), np.zeros((0, 2)))
    assert (
        verdict.verdict == REPLACED and verdict.worst_constraint == "road/front" and verdict.action[0] > 0.0
    )  # steered back left
    # Heading along the lane there, it passes.
    assert (
        monitor.check([8.0, 0.0, 0.0, 8.5, -60.0, NORTH], (0.0, 0.0), np.zeros((0, 4)), np.zeros((0, 2))).verdict
        == PASSED
    )


def _fallback_row(brake, hard, road):
    """The fallback's braking candidate: the least hard violation among those whose stop keeps the road (all when none
    does)."""
    keeps = road[brake] <= 0.0
    return int(brake[np.where(keeps | ~keeps.any(), hard[brake], np.inf).argmin()])


def test_a_fallback_keeps_the_road_while_a_braking_candidate_can(monitor):
    # 6 m/s near the right road edge, heading 0.1 rad towards it; a car closes from behind-left at 9 m/s across the
    # lane. No braking candidate stays clear of it; the least violating one steers right, and its stop would cross the
    # road edge's margin. The fallback takes the least violating of those whose stop keeps the road.
    ego = [6.0, 0.0, 0.0, 9.0, -60.0, NORTH - 0.1]
    closing = np.array([[4.0, -64.0, 9.0, NORTH - 1.3]])
    route = np.array([[0.0, NORTH - 1.3]])
    grid = monitor.grid.numpy()
    brake = np.flatnonzero(grid[:, 1] == monitor.scaling.accel_range[0])
    veh = torch.tensor(np.vstack([closing, [[1e4, 1e4, 0.0, 0.0]] * 15]), dtype=torch.float64)
    rts = torch.tensor(np.vstack([route, [[0.0, 0.0]] * 15]), dtype=torch.float64)
    with torch.inference_mode():
        full, clear = monitor.margins(torch.tensor(ego, dtype=torch.float64), monitor.grid, veh, rts)
    hard, road = full[:, :-2].amax(dim=-1).numpy(), clear[:, -4:-2].amax(dim=-1).numpy()
    assert road[brake[hard[brake].argmin()]] > 0.0  # the least violating candidate leaves the road's margin
    verdict = monitor.check(ego, (0.0, 1.0), closing, route)
    want = _fallback_row(brake, hard, road)
    assert verdict.verdict == FALLBACK and verdict.action == pytest.approx(tuple(grid[want]), abs=1e-12)
    assert road[want] <= 0.0 and verdict.worst_constraint.startswith("veh0/")
    assert monitor.brake(ego, 0.0, closing, route).action == verdict.action  # a latched stop chooses the same


def test_a_car_turning_after_the_ego_on_its_movement_is_a_follower_for_the_braking_tail():
    # Validation 26's scene: the ego has turned right (east, 6 m/s); a car 15 m behind, still in its own right turn
    # from the south at 7.3 m/s (heading 70 degrees off the ego's), would run into a car that stops. It follows the
    # ego's movement: its distance to keep, so the stop need not stay clear of it. Told another movement, or none,
    # the monitor still counts it.
    mon = GcbfMonitor()
    ego = [6.03, 0.0, 0.0, 21.3, -9.2, 0.16]
    turner, route = np.array([[10.2, -20.0, 7.3, 1.4]]), np.array([predictor.route_descriptor("south", "right")])
    assert mon.check(ego, (0.0, 0.0), turner, route).verdict == FALLBACK  # no ego route known
    mon.drive_route("straight")
    assert mon.check(ego, (0.0, 0.0), turner, route).verdict == FALLBACK
    mon.drive_route("right")
    assert mon.check(ego, (0.0, 0.0), turner, route).verdict == PASSED
    # Not a follower: ahead of the ego on its movement, or behind on another one.
    ahead = torch.tensor([[30.0, -9.0, 7.3, 0.0]], dtype=torch.float64)
    e = torch.tensor(ego, dtype=torch.float64)
    rts = torch.tensor(route, dtype=torch.float64)
    assert not backup.followers(e, ahead, rts, mon.ego_route).any()
    left_turner = torch.tensor([predictor.route_descriptor("west", "left")], dtype=torch.float64)
    assert not backup.followers(e, torch.tensor(turner, dtype=torch.float64), left_turner, mon.ego_route).any()
    assert backup.followers(e, torch.tensor(turner, dtype=torch.float64), rts, mon.ego_route).all()


def test_the_controllers_monitor_knows_the_configured_movement():
    for movement in ("right", "straight"):
        cfg = ControllerConfig(route=RouteSection(movement, 0))
        built = build_monitor(cfg, load_policy(REPO / "models" / "gcbf_mbpo"))
        assert torch.equal(
            built.ego_route, torch.tensor(predictor.route_descriptor("south", movement), dtype=torch.float64)
        )


def test_road_constraint_replaces_steering_off_the_road(monitor):
    # At the right road edge lane, steering hard right heads off the road.
    ego = [8.0, 0.0, -0.6, 9.4, -60.0, NORTH - 0.3]
    verdict = monitor.check(ego, (-0.4, 0.0), np.zeros((0, 4)), np.zeros((0, 2)))
    assert verdict.verdict in (REPLACED, YIELDED, FALLBACK)
    assert verdict.worst_constraint.startswith("road") or verdict.verdict == REPLACED
    assert verdict.action[0] > -0.4


def test_alpha_limits_behave_as_the_condition_says():
    # A vehicle approaching in an oncoming lane, still far: h_now is well negative.
    ego = _ego(8.0, y=-40.0)
    oncoming = np.array([[-1.875, -12.0, 8.0, -NORTH]])
    route = np.array([predictor.route_descriptor("north", "straight")])
    strict = GcbfMonitor(MonitorConfig(alpha=1e-3, backup_horizon=0.0))  # (1 - alpha)^m -> 1: h must not grow at all
    loose = GcbfMonitor(MonitorConfig(alpha=1.0, backup_horizon=0.0))  # (1 - alpha)^m = 0: only h(s_{t+m}) <= 0
    assert strict.check(ego, (0.0, 0.0), oncoming, route).verdict != PASSED
    assert loose.check(ego, (0.0, 0.0), oncoming, route).verdict == PASSED
    # Receding vehicles pass even the strictest setting: h decreases.
    receding = np.array([[5.625, -20.0, 10.0, NORTH]])
    assert strict.check(_ego(5.0), (0.0, 0.0), receding, np.array([STRAIGHT_N])).verdict == PASSED


def test_backup_check_sees_a_crossing_vehicle_the_short_horizon_misses():
    # A vehicle crossing 14 m ahead from the west, 1.8 s from the ego's lane at 10 m/s.
    ego = _ego(8.0, y=-30.0)
    crossing = np.array([[-12.0, -16.0, 10.0, 0.0]])
    route = np.array([predictor.route_descriptor("west", "straight")])
    gcbf_only = GcbfMonitor(MonitorConfig(backup_horizon=0.0))
    assert gcbf_only.check(ego, (0.0, 2.0), crossing, route).verdict == PASSED
    with_backup = GcbfMonitor()
    verdict = with_backup.check(ego, (0.0, 2.0), crossing, route)
    assert verdict.verdict in (REPLACED, FALLBACK) and verdict.action[1] < 0.0  # it brakes now


def _follow_a_leader_that_brakes(mon, speed, gap, lead_speed, brake_at, delay_steps=3, steps=80):
    """Closest pair distance: a policy that always asks +1.7 m/s^2 behind a leader that brakes at 4.5 m/s^2 to a
    stop at `brake_at` s; the monitor's action through the limiter chain and `delay_steps` decisions of lag."""
    ego, lead = _ego(speed, y=-60.0), [5.625, -60.0 + gap, lead_speed, NORTH]
    limiter, last, queue, closest = LimiterChain(), (0.0, 0.0), [(0.0, 0.0)] * delay_steps, math.inf
    for k in range(steps):
        verdict = mon.check(ego, (0.0, 1.7), np.array([lead]), np.array([STRAIGHT_N]))
        limited = limiter.apply(*verdict.action, *last, ego[0], 0.1)
        last = (limited.steer, limited.accel)
        queue.append(last)
        s = dynamics.step(torch.tensor(ego, dtype=torch.float64), torch.tensor(queue.pop(0), dtype=torch.float64))
        ego = s.tolist()
        if (k + 1) * 0.1 > brake_at:
            lead[2] = max(0.0, lead[2] - 4.5 * 0.1)
        lead[1] += lead[2] * 0.1
        closest = min(closest, float(constraints.pair_distances(s, torch.tensor([lead], dtype=torch.float64)).min()))
    return closest


@pytest.mark.parametrize("speed, gap, lead_speed", [(3.5, 12.0, 2.5), (8.0, 25.0, 8.0), (10.0, 30.0, 10.0)])
def test_the_backup_stop_leaves_room_behind_a_leader_that_brakes(speed, gap, lead_speed):
    # right_2 from 4 m/s (bench/case_variants.py), a policy that follows the slow leader closely: the leader
    # stopped at the junction at 4.5 m/s^2, the monitor's stop, checked against a leader keeping its speed, came
    # too late (1.91 m). Checked against it braking too, the car keeps the room to stop behind it.
    keeping_speed = GcbfMonitor(MonitorConfig(backup_others_decel=0.0))
    assert _follow_a_leader_that_brakes(keeping_speed, speed, gap, lead_speed, 2.0) < constraints.D_COLLISION
    assert _follow_a_leader_that_brakes(GcbfMonitor(), speed, gap, lead_speed, 2.0) > constraints.D_SAFE_COUNT


def test_monitor_checks_vehicles_beyond_the_policy_eight(monitor):
    # Twenty far vehicles and one close one: the close one is what must count.
    far = np.array([[200.0 + i, 200.0, 0.0, 0.0] for i in range(20)])
    close = np.array([[5.625, -35.0, 0.0, NORTH]])
    vehicles = np.concatenate([far, close])
    routes = np.zeros((21, 2))
    assert monitor.check(_ego(6.0), (0.0, 1.0), vehicles, routes).verdict == FALLBACK


def test_compile_backend_falls_back_to_trace_when_it_cannot_compile(monkeypatch, tmp_path, caplog):
    # A car PC without a working C++ compiler: a real build attempt with a compiler that does not exist.
    import torch._inductor.config as inductor

    monkeypatch.setenv("VEHICLE_CTRL_CACHE", str(tmp_path / "cache"))  # no package from earlier builds
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    builds = []
    # inductor's own config patching: monkeypatch's undo deletes these config entries.
    with inductor.patch({"fx_graph_cache": False, "cpp.cxx": (str(tmp_path / "no-such-c++"),)}):
        mon = GcbfMonitor(MonitorConfig(backend="compile"), on_build=lambda: builds.append(1))
    assert builds == [1]
    assert mon.backend == "trace"
    assert "backend 'compile' failed" in caplog.text
    assert not list((tmp_path / "cache").rglob("*.pt2"))  # a failed build leaves nothing half-written
    assert mon.check(_ego(5.0), (0.0, 0.0), np.zeros((0, 4)), np.zeros((0, 2))).verdict == PASSED


def test_compiled_monitor_prepared_by_the_cli_agrees_with_eager(monkeypatch, tmp_path, caplog):
    # A real AOTInductor build (30-50 s on the 2-core VM) by `vehicle-ctrl run --prepare` in its own
    # process, as at an install; the controller's monitor for the same config then loads it, unbuilt.
    config_file = tmp_path / "ctrl.toml"
    config_file.write_text('[monitor]\nn_vehicles = 4\nbackend = "compile"\n')
    # Two OpenMP threads in the building process: the package must still be single-threaded (checked below).
    env = {**os.environ, "VEHICLE_CTRL_CACHE": str(tmp_path / "cache"), "OMP_NUM_THREADS": "2"}
    done = subprocess.run(
        [sys.executable, "-m", "vehicle_ctrl.cli", "run", "--prepare", "--config", str(config_file)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert '"monitor_backend": "compile"' in done.stdout + done.stderr
    packages = {p.parent.name: p for p in (tmp_path / "cache").rglob("*.pt2")}
    assert set(packages) == {"monitor_one", "monitor"}  # the policy's action alone; the grid and the choice
    kernels = []
    for path in packages.values():
        with zipfile.ZipFile(path) as archive:
            kernels += [archive.read(n).decode() for n in archive.namelist() if n.endswith(".kernel.cpp")]
    assert kernels and not any("#pragma omp parallel" in k for k in kernels)  # no thread pool woken in the control loop
    package = packages["monitor"]
    monkeypatch.setenv("VEHICLE_CTRL_CACHE", str(tmp_path / "cache"))
    cfg, builds = load_config(str(config_file)), []
    compiled = build_monitor(cfg, load_policy(REPO / "models" / "gcbf_mbpo"), on_build=lambda: builds.append(1))
    assert compiled.backend == "compile" and builds == []
    eager = GcbfMonitor(dataclasses.replace(compiled.config, backend="eager"), scaling=compiled.scaling)
    rng = np.random.default_rng(3)
    verdicts = set()
    for _ in range(60):
        ego = [rng.uniform(0, 12), 0.0, 0.0, rng.uniform(-10, 10), rng.uniform(-40, 10), rng.uniform(-math.pi, math.pi)]
        k = int(rng.integers(0, 8))
        veh = np.c_[rng.uniform(-40, 40, (k, 2)), rng.uniform(0, 12, k), rng.uniform(-math.pi, math.pi, k)]
        rts = np.c_[rng.choice([0.0, 1 / 26.875, -1 / 15.625], k), rng.uniform(-math.pi, math.pi, k)]
        action = (rng.uniform(-0.4, 0.4), rng.uniform(-4.0, 2.0))
        a, b = compiled.check(ego, action, veh, rts), eager.check(ego, action, veh, rts)
        assert (a.verdict, a.action, a.worst_constraint, a.candidates_passing) == (
            b.verdict,
            b.action,
            b.worst_constraint,
            b.candidates_passing,
        )
        assert a.margin == pytest.approx(b.margin, abs=1e-9)
        verdicts.add(a.verdict)
    assert verdicts == {PASSED, REPLACED, YIELDED, FALLBACK}
    # A damaged package is never run: it is removed and rebuilt (here the rebuild fails: trace).
    package.write_bytes(package.read_bytes()[:1000])

    def no_build(*args):
        raise compiled_module.CompiledGraphError("no build in this test")

    monkeypatch.setattr(compiled_module, "_build", no_build)
    damaged = GcbfMonitor(compiled.config, scaling=compiled.scaling, on_build=lambda: builds.append(1))
    assert damaged.backend == "trace" and builds == [1]
    assert "cannot load compiled package" in caplog.text and not package.exists()


def test_bad_monitor_config_refused():
    with pytest.raises(ValueError, match="alpha"):
        MonitorConfig(alpha=0.0)
    with pytest.raises(ValueError, match="m must"):
        MonitorConfig(m=0)
    with pytest.raises(ValueError, match="backup_others_decel"):
        MonitorConfig(backup_others_decel=-1.0)


# -- limiter chain -------------------------------------------------------------

finite = st.floats(-10, 10, allow_nan=False)


@settings(max_examples=400, deadline=None)
@given(
    steer=finite,
    accel=finite,
    prev_steer=st.floats(-0.4, 0.4),
    prev_accel=st.floats(-4, 2),
    speed=st.floats(0, 30),
    dt=st.floats(0.01, 0.2),
)
def test_limits_hold_for_any_input(steer, accel, prev_steer, prev_accel, speed, dt):
    chain = LimiterChain()
    c = chain.config
    out = chain.apply(steer, accel, prev_steer, prev_accel, speed, dt)
    assert abs(out.steer) <= float(np.interp(speed, c.speed_points, c.max_steer)) + 1e-12
    assert c.accel_min - 1e-12 <= out.accel <= c.accel_max + 1e-12
    assert -c.max_jerk_down * dt - 1e-9 <= out.accel - prev_accel <= c.max_jerk_up * dt + 1e-9
    lat = speed**2 * abs(math.tan(out.steer)) / c.wheelbase
    assert lat <= float(np.interp(speed, c.speed_points, c.max_lat_accel)) + 1e-9
    if not out.acted["lateral_accel"] and abs(prev_steer) <= float(np.interp(speed, c.speed_points, c.max_steer)):
        assert abs(out.steer - prev_steer) <= float(np.interp(speed, c.speed_points, c.max_steer_rate)) * dt + 1e-12
    assert list(out.acted) == list(LIMITER_ORDER)


@settings(max_examples=300, deadline=None)
@given(steer=st.floats(-0.4, 0.4), speed=st.floats(0, 30))
def test_training_steer_envelope_is_what_the_limiter_chain_lets_through(steer, speed):
    # The policy is trained inside the envelope the car's limiter chain applies (angle by
    # speed, lateral acceleration); held steering (no rate limit acting) passes the chain as the envelope says.
    envelope = float(
        STEER_ENVELOPE.apply(torch.tensor([steer, 0.0], dtype=torch.float64), torch.tensor(speed, dtype=torch.float64))[
            0
        ]
    )
    out = LimiterChain().apply(steer, 0.0, envelope, 0.0, speed, 0.1)
    assert out.steer == pytest.approx(envelope, abs=1e-12)
    assert abs(envelope) <= abs(steer) + 1e-15


def test_each_limiter_reports_when_it_acts_in_order():
    chain = LimiterChain()
    quiet = chain.apply(0.01, 0.1, 0.0, 0.0, 5.0, 0.1)
    assert not quiet.any_acted and (quiet.steer, quiet.accel) == (0.01, 0.1)
    r = chain.apply(1.0, 0.0, 0.0, 0.0, 5.0, 0.1)
    assert r.acted["steer_angle"] and r.acted["steer_rate"] and r.steer == pytest.approx(0.05)
    r = chain.apply(0.0, 9.0, 0.0, 1.9, 0.0, 0.1)
    assert r.acted["accel_range"] and not r.acted["jerk"] and r.accel == 2.0
    r = chain.apply(0.0, 2.0, 0.0, 0.0, 0.0, 0.1)
    assert r.acted["jerk"] and not r.acted["accel_range"] and r.accel == pytest.approx(0.5)
    # Braking builds up four times faster than accelerating.
    assert chain.apply(0.0, -4.0, 0.0, 0.0, 0.0, 0.1).accel == pytest.approx(-2.0)
    # At 20 m/s a 0.15 rad angle would mean 20.9 m/s^2 lateral: cut to 2.5 m/s^2.
    r = chain.apply(0.15, 0.0, 0.15, 0.0, 20.0, 0.1)
    assert r.acted["lateral_accel"] and not r.acted["steer_angle"]
    assert 400 * math.tan(r.steer) / 2.91 == pytest.approx(2.5)


def test_limiter_order_matters_and_is_fixed():
    # Rate before lateral accel: a rate-limited step is then cut by the lateral limit.
    chain = LimiterChain()
    r = chain.apply(0.3, 0.0, 0.1, 0.0, 8.0, 0.1)
    assert r.acted["steer_rate"] and r.acted["lateral_accel"]


def test_limiter_config_validated():
    with pytest.raises(ValueError, match="max_steer needs"):
        LimiterConfig(max_steer=(0.4,))
    with pytest.raises(ValueError, match="increasing"):
        LimiterConfig(speed_points=(5.0, 0.0, 10.0, 20.0))
    with pytest.raises(ValueError, match="finite"):
        LimiterChain().apply(math.nan, 0.0, 0.0, 0.0, 1.0, 0.1)


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("max_steer", (5.0, 0.4, 0.3, 0.15), r"max_steer values must be in \(0, 0.6\]"),
        ("max_lat_accel", (100.0, 3.0, 3.0, 2.5), r"max_lat_accel values must be in \(0, 5\]"),
        ("accel_min", -50.0, r"accel_min must be in \[-6, 0\)"),
        ("accel_max", 50.0, r"accel_max must be in \(0, 3\]"),
        ("max_jerk_down", 1e9, r"max_jerk_down must be in \(0, 50\]"),
        ("speed_points", (0.0, 5.0, 10.0, 1e6), r"speed_points must lie in \[0, 50\]"),
        ("wheelbase", 0.1, r"wheelbase must be in \[1.5, 5\]"),
    ],
)
def test_limits_wider_than_a_car_are_refused(key, value, message):
    with pytest.raises(ValueError, match=message):
        LimiterConfig(**{key: value})


def test_a_config_with_an_unbounded_limit_stops_start_up_naming_the_key(tmp_path):
    from vehicle_ctrl.runtime.config import load_config
    from vehicle_ctrl.tomlconfig import ConfigError

    f = tmp_path / "wide.toml"
    f.write_text("[limits]\naccel_max = 50.0\n")
    with pytest.raises(ConfigError, match=r"wide.toml.limits: accel_max must be in"):
        load_config(str(f))


def test_warm_up_runs_both_graphs_past_the_jits_profiling_calls():
    # The traced graphs are optimised after their first profiled calls (100-250 ms for the grid):
    # the warm-up must reach the grid graph too, or the first intervention in the loop pays for it.
    calls = {"one": 0, "grid": 0}

    def counted(name, graph):
        def call(*inputs):
            calls[name] += 1
            return graph(*inputs)

        return call

    class Counting(GcbfMonitor):
        def _build(self):
            super()._build()
            self._evaluate_one, self._evaluate = counted("one", self._evaluate_one), counted("grid", self._evaluate)

    Counting(MonitorConfig(backend="trace"))
    assert calls["one"] >= 3 and calls["grid"] >= 3


def test_lane_keeping_steer_points_back_to_the_path_and_along_its_turns():
    straight = LaneKeepingSteer(get_path("straight", 1), wheelbase=2.91)
    x0 = float(get_path("straight", 1).points[0, 0])  # the lane centre, heading north (pi/2)
    assert straight.steer(x0, -50.0, math.pi / 2, 8.0) == pytest.approx(0.0, abs=1e-9)
    assert straight.steer(x0 - 1.0, -50.0, math.pi / 2, 8.0) < -0.02  # left of the lane: steer right
    assert straight.steer(x0 + 1.0, -50.0, math.pi / 2, 8.0) > 0.02
    assert straight.steer(x0, -50.0, math.pi / 2 + 0.2, 8.0) < -0.02  # heading left of it: steer right
    # Past the path's end the pursuit point runs on along the last tangent: straight on.
    assert straight.steer(x0, 70.0, math.pi / 2, 8.0) == pytest.approx(0.0, abs=1e-9)
    # Where a turn begins within the lookahead, a car on the lane centre steers into it.
    left, right = (LaneKeepingSteer(get_path(m, lane), wheelbase=2.91) for m, lane in (("left", 0), ("right", 2)))
    assert left.steer(float(get_path("left", 0).points[0, 0]), -25.0, math.pi / 2, 6.0) > 0.05
    assert right.steer(float(get_path("right", 2).points[0, 0]), -25.0, math.pi / 2, 6.0) < -0.05
    with pytest.raises(ValueError):
        LaneKeepingSteer(get_path("left", 0), wheelbase=0.0)
