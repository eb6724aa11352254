"""The shared core model: dynamics, geometry, paths, predictor, observation, constraints, reward."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from vehicle_ctrl.core import constraints, dynamics, geometry, observation, paths, predictor, reward
from vehicle_ctrl.core.dynamics import REAL_CAR_PARAMS, SIM_PARAMS


def test_step_matches_hand_computed_values():
    # v_x = 5, v_y = 0.1, r = 0.05, at the origin heading east; delta = 0.1, a = 1.
    s = torch.tensor([5.0, 0.1, 0.05, 0.0, 0.0, 0.0], dtype=torch.float64)
    u = torch.tensor([0.1, 1.0], dtype=torch.float64)
    p, t = SIM_PARAMS, 0.1
    k = p.a * p.c_f - p.b * p.c_r
    v_y = (p.mass * 0.1 * 5 + t * k * 0.05 - t * p.c_f * 0.1 * 5 - t * p.mass * 25 * 0.05) / (
        p.mass * 5 - t * (p.c_f + p.c_r)
    )
    r = (-p.i_z * 0.05 * 5 - t * k * 0.1 + t * p.a * p.c_f * 0.1 * 5) / (
        t * (p.a**2 * p.c_f + p.b**2 * p.c_r) - p.i_z * 5
    )
    expected = [5 + t * (1 + 0.1 * 0.05), v_y, r, t * 5.0, t * 0.1, t * 0.05]
    assert dynamics.step(s, u).tolist() == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_step_batched_and_dtype(dtype):
    s = torch.zeros(4, 3, 6, dtype=dtype)
    s[..., 0] = 5.0
    u = torch.zeros(4, 3, 2, dtype=dtype)
    out = dynamics.step(s, u)
    assert out.shape == (4, 3, 6) and out.dtype == dtype
    assert torch.allclose(out[..., 3], torch.full((4, 3), 0.5, dtype=dtype))


@settings(max_examples=200, deadline=None)
@given(
    v_y=st.floats(-2, 2),
    r=st.floats(-1, 1),
    delta=st.floats(-0.4, 0.4),
    a=st.floats(-4, 2),
    params=st.sampled_from([SIM_PARAMS, REAL_CAR_PARAMS]),
)
def test_standstill_is_finite_and_does_not_move_forward(v_y, r, delta, a, params):
    s = torch.tensor([0.0, v_y, r, 1.0, 2.0, 0.3], dtype=torch.float64)
    out = dynamics.step(s, torch.tensor([delta, a], dtype=torch.float64), params)
    assert torch.isfinite(out).all()
    assert out[0] >= 0.0
    # Lateral states decay at standstill (no energy from nowhere).
    assert abs(out[1]) <= abs(v_y) + abs(r) and abs(out[2]) <= abs(r) + abs(v_y)


def test_stop_and_restart_stays_finite():
    s = torch.tensor([8.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    speeds = []
    for k in range(200):
        a = -4.0 if k < 60 else 2.0
        s = dynamics.step(s, torch.tensor([0.05, a], dtype=torch.float64))
        assert torch.isfinite(s).all()
        speeds.append(float(s[0]))
    assert min(speeds) == 0.0 and speeds[-1] > 5.0


def test_straight_line_keeps_heading():
    s = torch.tensor([10.0, 0.0, 0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    for _ in range(30):
        s = dynamics.step(s, torch.zeros(2, dtype=torch.float64))
    assert float(s[5]) == pytest.approx(1.0)
    assert float(s[3]) == pytest.approx(30 * math.cos(1.0)) and float(s[4]) == pytest.approx(30 * math.sin(1.0))


def test_steady_turn_converges_to_understeer_yaw_rate():
    # Steady state of the linear bicycle model: r = v delta / (L + K v^2) with the
    # understeer gradient K = m (b C_r - a C_f) / (L C_f C_r) for positive stiffnesses;
    # the model stores them negative, hence the minus sign.
    p, v, delta = SIM_PARAMS, 8.0, 0.05
    s = torch.tensor([v, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    for _ in range(300):
        s = dynamics.step(s, torch.tensor([delta, 0.0], dtype=torch.float64))
        s[0] = v
    k_us = -p.mass * (p.b * p.c_r - p.a * p.c_f) / (p.wheelbase * p.c_f * p.c_r)
    r_ss = v * delta / (p.wheelbase + k_us * v**2)
    assert k_us > 0  # this car understeers
    assert float(s[2]) == pytest.approx(r_ss, rel=1e-3)


def test_gradient_flows_through_rollout():
    s0 = torch.tensor([6.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    actions = torch.zeros(5, 2, dtype=torch.float64, requires_grad=True)
    traj = dynamics.rollout(s0, actions)
    traj[-1, 4].backward()
    assert actions.grad[0, 0] != 0.0 and torch.isfinite(actions.grad).all()


def _constraint_grad_wrt_first_action(k_steps: int) -> torch.Tensor:
    ego = torch.tensor([6.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    other = torch.tensor([[8.0, 2.0, 0.0, math.pi]], dtype=torch.float64)
    a0 = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    actions = torch.cat([a0[None], torch.zeros(k_steps - 1, 2, dtype=torch.float64)])
    s = dynamics.rollout(ego, actions)[-1]
    h = constraints.all_constraints(s, other).sum()
    (grad,) = torch.autograd.grad(h, a0, allow_unused=True)
    return torch.zeros(2, dtype=torch.float64) if grad is None else grad


def test_proposition_1_short_rollout_has_zero_constraint_gradient():
    # Positions respond to the action two steps later in this discrete model
    # (action -> velocity/yaw rate -> position), so a 1-step rollout, shorter
    # than the relative degree, gives exactly zero gradient; 2 and 3 steps do not.
    assert torch.count_nonzero(_constraint_grad_wrt_first_action(1)) == 0
    assert torch.count_nonzero(_constraint_grad_wrt_first_action(2)) > 0
    assert torch.count_nonzero(_constraint_grad_wrt_first_action(3)) > 0


def test_nine_paths_connect_lanes_and_are_continuous():
    ps = paths.reference_paths()
    assert len(ps) == 9
    for p in ps:
        assert p.points.shape[1] == 2
        steps = np.linalg.norm(np.diff(p.points, axis=0), axis=1)
        assert steps.max() < paths.SPACING * 1.01
        assert np.abs(np.diff(np.unwrap(p.heading))).max() < 0.01  # no kinks
        assert p.points[0, 1] == pytest.approx(-65.0)
        assert p.points[0, 0] == pytest.approx(geometry.LANE_OFFSETS[geometry.MOVEMENT_LANE[p.movement]])
        x_end, y_end = p.points[-1]
        off = geometry.LANE_OFFSETS[p.exit_lane]
        if p.movement == "left":
            assert (x_end, y_end) == pytest.approx((-65.0, off))
        elif p.movement == "straight":
            assert (x_end, y_end) == pytest.approx((off, 65.0))
        else:
            assert (x_end, y_end) == pytest.approx((65.0, -off))
        # Every path stays on the road with the margin.
        d = geometry.road_edge_distance(torch.tensor(p.points[:, 0]), torch.tensor(p.points[:, 1]))
        assert float(d.min()) > constraints.ROAD_MARGIN


def test_tracker_errors_batched_across_routes():
    tracker = paths.PathTracker(torch.float64)
    # Half a metre left of the straight path (west of x = 5.625), heading 0.1 rad left of it.
    x = torch.tensor([5.125, 1.875])
    y = torch.tensor([-50.0, -50.0])
    phi = torch.tensor([math.pi / 2 + 0.1, math.pi / 2])
    lat, head, s = tracker.track(x.double(), y.double(), phi.double(), torch.tensor([4, 0]))
    assert lat.tolist() == pytest.approx([0.5, 0.0], abs=1e-9)
    assert head.tolist() == pytest.approx([0.1, 0.0], abs=1e-3)
    assert s.tolist() == pytest.approx([15.0, 15.0], abs=1e-6)


def test_the_coarse_to_fine_search_finds_the_nearest_path_sample_of_every_point_on_the_road():
    tracker = paths.PathTracker(torch.float64)
    g = torch.Generator().manual_seed(0)
    route = torch.randint(0, 9, (20000,), generator=g)
    along = torch.randint(0, tracker.n, (20000,), generator=g)
    on_path = tracker.points[route, along]
    x, y = (on_path + (torch.rand(20000, 2, generator=g, dtype=torch.float64) - 0.5) * 24.0).unbind(-1)  # +-12 m
    d2 = (x[:, None] - tracker.points[route][..., 0]) ** 2 + (y[:, None] - tracker.points[route][..., 1]) ** 2
    nearest = tracker.nearest_index(x, y, route)
    # The same distance as the search over every sample (the padded end repeats one point, so indices may differ).
    torch.testing.assert_close(d2.gather(-1, nearest), d2.min(dim=-1, keepdim=True).values, rtol=0.0, atol=1e-9)


def test_geometry_road_edges():
    d = geometry.road_edge_distance(torch.tensor([0.0, 11.25, 12.0, 0.0]), torch.tensor([-60.0, -60.0, -60.0, 0.0]))
    assert d.tolist() == pytest.approx([11.25, 0.0, -0.75, 36.25 / math.sqrt(2)])


def test_predictor_straight_and_turning():
    veh = torch.tensor([[0.0, -40.0, 10.0, math.pi / 2], [1.875, -25.0, 8.0, math.pi / 2]], dtype=torch.float64)
    route = torch.tensor(
        [predictor.route_descriptor("south", "straight"), predictor.route_descriptor("south", "left")],
        dtype=torch.float64,
    )
    out = predictor.predict(veh, route, steps=10)
    assert out.shape == (10, 2, 4)
    assert float(out[-1, 0, 1]) == pytest.approx(-30.0)
    assert float(out[-1, 0, 3]) == pytest.approx(math.pi / 2)
    # It starts on the junction border, so it turns on every one of the 10 steps.
    assert float(out[-1, 1, 3]) == pytest.approx(math.pi / 2 + 8.0 / predictor.R_LEFT * 0.1 * 10)
    # Long prediction: the heading stops at the exit heading.
    long = predictor.predict(veh, route, steps=100)
    assert float(long[-1, 1, 3]) == pytest.approx(math.pi)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_predictor_closed_form_straight_arc_and_exit(dtype):
    """The monitor's long-horizon form: straight motion exact in either dtype, the arc on its circle, then straight on.

    Before it moved straight-going vehicles with a 1e-9 curvature arc, which cancels
    to no motion at all in float32.
    """
    veh = torch.tensor(
        [
            [5.625, -60.0, 10.0, math.pi / 2],  # straight route
            [1.875, -60.0, 8.0, math.pi / 2],  # left-turn route, still outside the junction
            [1.875, -25.0, 8.0, math.pi / 2],
        ],  # left-turn route, on the junction border
        dtype=dtype,
    )
    route = torch.tensor([predictor.route_descriptor("south", m) for m in ("straight", "left", "left")], dtype=dtype)
    taus = torch.tensor([0.5, 1.0, 2.0, 8.0], dtype=dtype)
    out = predictor.predict_closed_form(veh, route, taus).double()
    for i in (0, 1):  # straight on at constant speed
        assert out[:, i, 1].tolist() == pytest.approx((-60.0 + veh[i, 2].item() * taus.double()).tolist(), abs=1e-4)
        assert out[:, i, 0].tolist() == pytest.approx([veh[i, 0].item()] * 4, abs=1e-4)
    # The turner: on its circle (centre R_LEFT to its left) while turning, at the exit heading after a quarter turn.
    centre = (1.875 - predictor.R_LEFT, -25.0)
    quarter = (math.pi / 2) * predictor.R_LEFT / 8.0  # s to turn 90 degrees
    for t, (x, y, _, h) in zip(taus.tolist(), out[:, 2].tolist()):
        if t <= quarter:
            assert math.hypot(x - centre[0], y - centre[1]) == pytest.approx(predictor.R_LEFT, abs=1e-3)
            assert h == pytest.approx(math.pi / 2 + 8.0 * t / predictor.R_LEFT, abs=1e-5)
        else:
            assert h == pytest.approx(math.pi, abs=1e-5)
            assert y == pytest.approx(centre[1] + predictor.R_LEFT, abs=1e-3)
            assert x == pytest.approx(centre[0] - 8.0 * (t - quarter), abs=1e-3)


def test_observation_layout_and_padding():
    assert observation.OBS_DIM == 41
    traffic = observation.TrafficArrays(
        x=np.array([-5.625, -1.875, -5.625]),
        y=np.array([30.0, 30.0, 60.0]),
        v=np.array([8.0, 8.0, 8.0]),
        phi=np.full(3, -math.pi / 2),
        approach=np.array([2, 2, 2]),
        movement=np.array([1, 0, 1]),  # north straight, north left (not relevant to a left turn), north straight
    )
    veh, routes, real = observation.select_relevant(1.875, -40.0, "left", traffic)
    assert real.tolist() == [False, False, False, False, True, True, False, False]
    assert veh[4].tolist() == [-5.625, 30.0, 8.0, -math.pi / 2]  # nearest first
    assert veh[5, 1] == 60.0
    pad = veh[0]
    assert pad[2] == 0.0 and math.hypot(pad[0] - 1.875, pad[1] + 40.0) > 30.0
    ego = torch.tensor([5.0, 0.0, 0.0, 1.875, -40.0, math.pi / 2], dtype=torch.float64)
    obs = observation.build_observation(ego, torch.tensor([0.0, 0.0, -3.0], dtype=torch.float64), torch.tensor(veh))
    assert obs.shape == (41,)
    assert float(obs[9 + 16]) == pytest.approx((-5.625 - 1.875) / 30)
    assert float(obs[8]) == pytest.approx(-0.6)


def test_layout_digest_changes_with_layout(monkeypatch):
    d1 = observation.layout_description()["digest"]
    monkeypatch.setattr(observation, "OBS_VERSION", "other")
    assert observation.layout_description()["digest"] != d1


def test_constraint_values_at_known_distances():
    ego = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    # A vehicle 10 m ahead on the same heading: the closest pair is ego-front to other-rear, 10 - 2.8.
    other = torch.tensor([[10.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    d = constraints.pair_distances(ego, other)
    assert sorted(d.tolist()) == pytest.approx([7.2, 10.0, 10.0, 12.8])
    h = constraints.vehicle_constraints(ego, other, d_safe=3.5)
    assert float(h.max()) == pytest.approx(3.5 - 7.2)
    assert float(constraints.violation_distance(d, d_safe=8.0)) == pytest.approx(64 - 7.2**2)
    # Road: ego heading north at x = 9.375: front and rear centres 1.875 m from the edge.
    ego_n = torch.tensor([0.0, 0.0, 0.0, 9.375, -60.0, math.pi / 2], dtype=torch.float64)
    assert constraints.road_constraints(ego_n).tolist() == pytest.approx([1 - 1.875, 1 - 1.875])


def test_gcbf_condition_scaling():
    h_now = torch.tensor([-4.0])
    assert float(constraints.gcbf_value(h_now, torch.tensor([-1.0]), 0.3, 3)) == pytest.approx(-1.0 + 0.343 * 4)
    # alpha -> 1 reduces the condition to h(s_{t+m}) <= 0.
    assert float(constraints.gcbf_value(h_now, torch.tensor([-0.1]), 1.0, 3)) == pytest.approx(-0.1)


def test_reward_is_zero_on_perfect_tracking_and_negative_otherwise():
    z = torch.tensor(0.0)
    assert float(reward.reward(torch.tensor(8.0), z, z, z, z, z)) == 0.0
    r = reward.reward(torch.tensor(6.0), torch.tensor(1.0), z, z, z, z)
    assert float(r) == pytest.approx(-0.01 * (0.05 * 4 + 0.8))


def test_a_braking_prediction_follows_the_same_path_and_stops_after_v2_over_2d():
    vehicles = torch.tensor([[0.0, -40.0, 8.0, math.pi / 2], [10.0, 5.0, 5.0, math.pi]], dtype=torch.float64)
    routes = torch.tensor([[0.0, math.pi / 2], [predictor.turn_curvature("left"), -math.pi / 2]], dtype=torch.float64)
    taus = torch.tensor([0.0, 0.5, 1.0, 2.0, 3.0], dtype=torch.float64)
    braking = predictor.predict_braking(vehicles, routes, taus, 4.0)
    travelled = braking[:, 0, 1] + 40.0  # the straight one
    assert travelled.tolist() == pytest.approx([0.0, 3.5, 6.0, 8.0, 8.0])  # 8 t - 2 t^2, then stopped at 64 / 8
    # The turning one, 3 m along its arc after 1 s (5 - 2), is where it would be after 0.6 s at 5 m/s.
    same_distance = predictor.predict_closed_form(vehicles[1:], routes[1:], torch.tensor([0.6], dtype=torch.float64))
    assert braking[2, 1, :2].tolist() == pytest.approx(same_distance[0, 0, :2].tolist())
