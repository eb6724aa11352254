"""Training conflicts: where the ego's path meets the other streams, the timing of the drawn vehicle, its effect on
episodes.
"""

import dataclasses

import numpy as np
import pytest

from vehicle_ctrl.core.geometry import JUNCTION_HALF, LANE_OFFSETS, lane_point
from vehicle_ctrl.core.paths import get_path
from vehicle_ctrl.learn import conflicts
from vehicle_ctrl.learn.env import EnvConfig, IntersectionEnv
from vehicle_ctrl.world.cases import CaseVehicle
from vehicle_ctrl.world.sumo_world import SumoWorld, WorldConfig


def test_meeting_points_lie_where_the_lanes_cross():
    # Straight on through exit lane 1 meets the west straight-on stream where that stream's lane crosses the ego's.
    m = conflicts.meeting("straight", 1, "west", "straight")
    x, y, _ = get_path("straight", 1).point_at(m.ego_s)
    assert abs(x - LANE_OFFSETS[1]) < 1.0 and abs(y - (-LANE_OFFSETS[1])) < conflicts.MEET_DISTANCE
    assert m.other_s == pytest.approx(JUNCTION_HALF + LANE_OFFSETS[1], abs=conflicts.MEET_DISTANCE)
    # Every meeting is inside the junction; a right turn into the outer lane meets no stream.
    for route, rows in conflicts.streams_table().items():
        for row in rows:
            if row["ego_s"] is not None:
                x, y, _ = get_path(*route.rsplit("_", 1)[0:1], int(route[-1])).point_at(row["ego_s"])
                assert max(abs(x), abs(y)) <= JUNCTION_HALF + 1.0, (route, row)
    assert all(row["ego_s"] is None for row in conflicts.streams_table()["right_2"])
    assert conflicts.draw_conflict(np.random.default_rng(0), ("right", 2), 5.0, 5.0, "c") is None


def test_drawn_vehicle_arrives_about_when_the_ego_does():
    rng = np.random.default_rng(3)
    drawn = [conflicts.draw_conflict(rng, ("straight", 1), 5.0, 4.0, f"c{i}") for i in range(200)]
    drawn = [v for v in drawn if v is not None]
    assert len(drawn) > 150 and {v.approach for v in drawn} == {"north", "west", "east"}
    for v in drawn:
        assert v.aggressive and conflicts.SPEED_RANGE[0] <= v.v <= conflicts.SPEED_RANGE[1]
        meet = conflicts.meeting("straight", 1, v.approach, v.movement)
        ego_time = (meet.ego_s - 5.0) / (0.5 * (4.0 + 8.0))
        assert abs((v.s + meet.other_s) / v.v - ego_time) <= conflicts.ARRIVAL_SPREAD_S + 0.02


def test_add_conflicting_clears_its_approach_ahead_of_it():
    w = SumoWorld(WorldConfig(flow_vph=400.0, warmup_s=60.0, queue_keep_m=0.0))
    try:
        w.reset(seed=2)

        def west_before_line(lo, hi):
            tr = w.traffic_arrays()
            on = (tr.approach == 3) & (tr.x < 0) & (np.abs(tr.y) < 11.25)
            return int(((-tr.x[on] > lo) & (-tr.x[on] < hi)).sum())

        assert west_before_line(JUNCTION_HALF, JUNCTION_HALF + 40.0) > 2  # the held-red queue
        w.add_conflicting(
            CaseVehicle(id="runner", approach="west", movement="straight", s=40.0, v=10.0, aggressive=True)
        )
        w.step()
        runner = [v for v in w.vehicles() if v.id == "runner"]
        assert runner and runner[0].x == pytest.approx(
            lane_point("west", 1, JUNCTION_HALF + 40.0)[0] - 2.4, abs=1.5
        )  # front 40 m out
        assert west_before_line(JUNCTION_HALF, JUNCTION_HALF + 40.0 - 2.5) == 0
        assert west_before_line(JUNCTION_HALF + 50.0, 200.0) > 0  # the queue behind it stays
    finally:
        w.close()


def _outcomes(share: float, accel: float, episodes: int = 12) -> tuple[list[str], list]:
    e = IntersectionEnv(
        EnvConfig(flow_vph=200.0, warmup_s=20.0, kernels="trace", conflicts=share, start_v=(6.0, 8.0)),
        route=("straight", 1),
    )
    try:
        outcomes, streams = [], []
        for ep in range(episodes):
            _, info = e.reset(seed=50 + ep)
            streams.append(info["conflict"])
            for _ in range(200):
                _, _, term, trunc, info = e.step(np.array([0.0, (accel + 1.0) / 3.0], dtype=np.float32))
                if term or trunc:
                    break
            outcomes.append(info["outcome"])
        return outcomes, streams
    finally:
        e.close()


def test_conflicts_hit_a_car_that_drives_on_and_never_a_braking_one():
    # Cruising at its start speed (6-8 m/s) on the straight route: the drawn vehicles hit it in some episodes (5 of 12).
    cruise, streams = _outcomes(1.0, 0.0)
    assert all(streams) and cruise.count("collision") >= 3, cruise
    quiet, none = _outcomes(0.0, 0.0)
    assert not any(none) and quiet.count("collision") == 0, quiet
    braking, _ = _outcomes(1.0, -3.0)
    assert "collision" not in braking, braking
    with pytest.raises(ValueError, match="conflicts"):
        dataclasses.replace(EnvConfig(), conflicts=1.5)


def test_failure_penalty_lands_on_the_failing_step_only():
    e = IntersectionEnv(
        EnvConfig(
            flow_vph=200.0, warmup_s=20.0, kernels="trace", conflicts=1.0, start_v=(6.0, 8.0), failure_penalty=5.0
        ),
        route=("straight", 1),
    )
    try:
        for ep in range(6):
            e.reset(seed=50 + ep)
            rewards = []
            for _ in range(200):
                _, r, term, trunc, info = e.step(np.array([0.0, 1.0 / 3.0], dtype=np.float32))
                rewards.append(r)
                if term or trunc:
                    break
            if info["outcome"] == "collision":
                break
        assert info["outcome"] == "collision"
        assert rewards[-1] < -5.0 and max(abs(r) for r in rewards[:-1]) < 1.0
    finally:
        e.close()
    with pytest.raises(ValueError, match="failure_penalty"):
        EnvConfig(failure_penalty=-1.0)


def test_slow_leader_is_hit_by_a_car_that_drives_on_and_never_by_one_that_follows():
    # A slow vehicle just ahead in the ego's lane (three of the typical cases): cruising at the start
    # speed (6-8 m/s) runs into it, braking to its speed at 3 m/s^2 and following never does.
    e = IntersectionEnv(
        EnvConfig(flow_vph=200.0, warmup_s=20.0, kernels="trace", slow_leaders=1.0, start_v=(6.0, 8.0)),
        route=("left", 1),
    )
    try:
        runs = {}
        for mode in ("cruise", "follow"):
            outcomes, speeds = [], []
            for ep in range(8):
                _, info = e.reset(seed=70 + ep)
                speeds.append(info["slow_leader"])
                for _ in range(60):
                    brake = mode == "follow" and float(e.state[0]) > (speeds[-1] or 0.0)
                    _, _, term, trunc, info = e.step(
                        np.array([0.0, (-3.0 + 1.0) / 3.0 if brake else 1.0 / 3.0], dtype=np.float32)
                    )
                    if term or trunc:
                        break
                outcomes.append(info["outcome"])
            runs[mode] = outcomes
            drawn = [v for v in speeds if v is not None]
            assert len(drawn) >= 6 and all(
                conflicts.LEADER_SPEED_RANGE[0] <= v <= conflicts.LEADER_SPEED_RANGE[1] for v in drawn
            )
        assert runs["cruise"].count("collision") >= 5, runs
        assert "collision" not in runs["follow"], runs
    finally:
        e.close()
    with pytest.raises(ValueError, match="slow_leaders"):
        EnvConfig(slow_leaders=-0.1)
