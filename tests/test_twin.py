"""The SUMO twin for real: network, world, cases, the ZeroMQ service in both modes."""

import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import zmq

from twin.session import SessionConfig, TwinSession
from vehicle_ctrl.core import constraints
from vehicle_ctrl.core.geometry import APPROACHES
from vehicle_ctrl.core.paths import get_path
from vehicle_ctrl.twin_link import schema
from vehicle_ctrl.twin_link.client import TrafficSubscriber
from vehicle_ctrl.twin_link.sequence import ACCEPTED, OUT_OF_ORDER, RESYNC, SequenceGate
from vehicle_ctrl.world import cases as case_mod
from vehicle_ctrl.world.network import build_network
from vehicle_ctrl.world.sumo_world import SumoWorld, WorldConfig, frame_to_sumo, is_flow_vehicle, sumo_to_frame

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def world():
    w = SumoWorld(WorldConfig(flow_vph=400.0, warmup_s=30.0))
    yield w
    w.close()


def test_network_builds_reproducibly(tmp_path):
    a = build_network(tmp_path / "a.net.xml").read_text()
    b = build_network(tmp_path / "b.net.xml").read_text()
    strip = lambda s: re.sub(r"<!--.*?-->", "", s, flags=re.S)  # the header names the output file
    assert strip(a) == strip(b)
    assert (
        'shape="-11.25,25.00 11.25,25.00 25.00,11.25 25.00,-11.25 11.25,-25.00 -11.25,-25.00 -25.00,-11.25 '
        '-25.00,11.25"' in a
    )
    assert (
        '<lane id="south_in_2" index="2" speed="12.00" length="100.00" width="3.75" shape="1.88,-125.00 1.88,-25.00"/>'
        in a
    )


@pytest.mark.parametrize(
    "x,y,phi", [(1.875, -40.0, math.pi / 2), (-30.0, 5.625, math.pi), (10.0, -10.0, -0.3), (0.0, 0.0, -math.pi / 2)]
)
def test_sumo_frame_conversion_round_trip(x, y, phi):
    fx, fy, angle = frame_to_sumo(x, y, phi, 4.8)
    assert 0.0 <= angle < 360.0
    assert sumo_to_frame(fx, fy, angle, 4.8) == pytest.approx((x, y, phi))


def test_sumo_conventions_known_values():
    # Heading north (phi = 90 deg) is SUMO angle 0; the front bumper is 2.4 m ahead of the centre.
    assert frame_to_sumo(0.0, 0.0, math.pi / 2, 4.8) == pytest.approx((0.0, 2.4, 0.0))
    assert frame_to_sumo(0.0, 0.0, 0.0, 4.8) == pytest.approx((2.4, 0.0, 90.0))  # east = 90 clockwise from north


def test_random_traffic_moves_and_is_seeded(world):
    world.reset(seed=3)
    first = {v.id: (v.x, v.y) for v in world.vehicles()}
    assert len(first) > 5
    for _ in range(20):
        world.step()
    later = {v.id: (v.x, v.y) for v in world.vehicles()}
    moved = [vid for vid in first if vid in later and math.dist(first[vid], later[vid]) > 1.0]
    assert moved
    for v in world.vehicles():
        assert v.approach in ("south", "east", "north", "west") and v.movement in ("left", "straight", "right")
        assert is_flow_vehicle(v.id)
    assert not is_flow_vehicle("queue.3") and not is_flow_vehicle("leader.1")
    world.reset(seed=3)
    again = {v.id: (v.x, v.y) for v in world.vehicles()}
    assert again == first
    assert set(world.light()) == {"south", "east", "north", "west"}


def test_ego_placement_round_trips_and_vehicles_react(world):
    world.reset(seed=1)
    world.add_ego("straight", 1)
    path = get_path("straight", 1)
    for s in range(5, 30):
        x, y, h = path.point_at(float(s))
        world.place_ego(x, y, h, 8.0)
        world.step()
        assert world.ego_sumo_pose() == pytest.approx((x, y, h), abs=0.02)
    assert "ego" not in {v.id for v in world.vehicles()}
    assert world.ego_travelled == pytest.approx(24.0, abs=0.1)


def test_clear_start_removes_only_the_vehicles_in_the_egos_way():
    w = SumoWorld(WorldConfig(flow_vph=0.0, warmup_s=0.0))
    try:
        w.reset(seed=1)
        x, y, h = get_path("straight", 1).point_at(10.0)
        stop_line = lambda ahead: abs(y + ahead) - 25.0  # noqa: E731  (case s: metres before the stop line)
        for vid, movement, ahead in (
            ("in_lane", "straight", 12.0),
            ("next_lane", "left", 12.0),
            ("far", "straight", 30.0),
            ("behind", "straight", -3.0),
        ):
            w.add_scripted(case_mod.CaseVehicle(vid, "south", movement, s=stop_line(ahead), v=0.0))
        w.step()
        assert w.clear_start(x, y, h, 6.0) == 2  # about 10 m ahead at 6 m/s (19 m needed) and 5 m behind
        w.step()
        assert {v.id for v in w.vehicles()} == {"next_lane", "far"}
    finally:
        w.close()


def test_a_seeded_reset_gives_the_same_traffic_whatever_ran_before():
    # The trimming of held queues runs once a simulated second; its phase must restart with SUMO.
    def traffic(w: SumoWorld) -> list:
        return sorted((v.id, round(v.x, 3), round(v.y, 3)) for v in w.vehicles())

    w = SumoWorld(WorldConfig(warmup_s=60.0))  # one libsumo per process
    try:
        w.reset(seed=5)
        first = traffic(w)
        w.reset(seed=4)
        for _ in range(23):  # an episode whose length is not a whole number of seconds
            w.step()
        w.reset(seed=5)
        assert traffic(w) == first
    finally:
        w.close()


def _queues_after(keep_m: float, steps: int = 1500) -> tuple[int, dict[tuple[int, int], list[float]], float]:
    """(vehicles, the two queue-head distances from the centre per red (approach, movement), farthest stopped red
    one)."""
    w = SumoWorld(WorldConfig(flow_vph=400.0, warmup_s=0.0, queue_keep_m=keep_m))
    try:
        w.reset(seed=3)
        for _ in range(steps):
            w.step()
        tr = w.traffic_arrays()
        red = [k for k, a in enumerate(APPROACHES) if w.light()[a] == "red"]
        stopped = np.isin(tr.approach, red) & (tr.v < 0.1)
        dist = np.maximum(np.abs(tr.x), np.abs(tr.y))
        heads = {}
        for a, m in {(int(a), int(m)) for a, m in zip(tr.approach[stopped], tr.movement[stopped])}:
            d = np.sort(dist[stopped & (tr.approach == a) & (tr.movement == m)])
            if len(d) >= 2:
                heads[(a, m)] = d[:2].tolist()
        return len(tr), heads, float(dist[stopped].max())
    finally:
        w.close()


def test_held_red_queues_are_trimmed_behind_their_heads():
    n_full, heads_full, far_full = _queues_after(0.0)
    n_trim, heads_trim, far_trim = _queues_after(50.0)
    assert far_full > 80.0 and far_trim < 50.0 + 8.0 * 1.0 + 2.4  # at most 1 s of arrivals past the limit
    assert n_trim < 0.7 * n_full, (n_trim, n_full)
    # What the ego can meet or observe (the two nearest per lane group) is the same queue head.
    assert heads_full and set(heads_full) == set(heads_trim)
    for lane, d in heads_full.items():
        assert heads_trim[lane] == pytest.approx(d, abs=1.0), lane
    with pytest.raises(ValueError, match="queue_keep_m"):
        WorldConfig(queue_keep_m=30.0)


def _close_pairs_in_junction(share: float, steps: int = 1500) -> int:
    """Step-pairs of SUMO vehicles closer than 3 m inside the junction (vehicles that yield never get there)."""
    w = SumoWorld(WorldConfig(flow_vph=400.0, warmup_s=0.0, non_yielding=share))
    try:
        w.reset(seed=1)
        close = 0
        for _ in range(steps):
            w.step()
            tr = w.traffic_arrays()
            inside = (np.abs(tr.x) < 25.0) & (np.abs(tr.y) < 25.0)
            x, y = tr.x[inside], tr.y[inside]
            d = np.hypot(x[:, None] - x[None], y[:, None] - y[None]) + np.eye(len(x)) * 1e9
            close += int((d < 3.0).sum()) // 2
        return close
    finally:
        w.close()


def test_non_yielding_traffic_ignores_right_of_way():
    yielding, non_yielding = _close_pairs_in_junction(0.0), _close_pairs_in_junction(1.0)
    assert non_yielding > 10 and yielding * 5 < non_yielding, (yielding, non_yielding)
    with pytest.raises(ValueError, match="non_yielding"):
        WorldConfig(non_yielding=1.5)


def test_light_cycles_in_cycle_mode():
    w = SumoWorld(WorldConfig(flow_vph=0.0, warmup_s=0.0, light="cycle"))
    try:
        w.reset(seed=0)
        seen = set()
        for _ in range(400):
            w.step()
            seen.add(w.light()["south"])
        assert seen == {"green", "yellow", "red"}
    finally:
        w.close()


def test_shipped_cases_load():
    names = case_mod.case_names()
    assert names == [f"{r}_{i}" for r in ("left", "right", "straight") for i in range(3)]
    for name in names:
        c = case_mod.load_case(name)
        assert c.name == name and c.route == name.split("_")[0] and c.vehicles


@pytest.mark.parametrize(
    "text,match",
    [
        (
            'name = "x"\nroute = "left"\nexit_lane = 0\nduration = 5.0\nbogus = 1\n[ego]\ns = 1.0\nv = 1.0\n',
            "unknown key 'bogus'",
        ),
        ('name = "x"\nroute = "up"\nexit_lane = 0\nduration = 5.0\n[ego]\ns = 1.0\nv = 1.0\n', "route"),
        ('name = "x"\nroute = "left"\nexit_lane = 4\nduration = 5.0\n[ego]\ns = 1.0\nv = 1.0\n', "exit_lane"),
        ('name = "x"\nroute = "left"\nexit_lane = 0\nduration = 5.0\n[ego]\ns = 1.0\n', "missing key 'v'"),
        (
            'name = "x"\nroute = "left"\nexit_lane = 0\nduration = 5.0\n[ego]\ns = 1.0\nv = 1.0\n[[vehicles]]\nid '
            '= "a"\napproach = "up"\nmovement = "left"\ns = 1.0\nv = 1.0\n',
            "approach",
        ),
        (
            'name = "x"\nroute = "left"\nexit_lane = 0\nduration = "long"\n[ego]\ns = 1.0\nv = 1.0\n',
            "duration must be float",
        ),
        ("name = [", "not valid TOML"),
    ],
)
def test_malformed_cases_rejected_with_clear_error(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(case_mod.CaseError, match=match) as info:
        case_mod.load_case(f)
    assert "bad.toml" in str(info.value)


def _naive_follower_min_distance(world, case):
    """An ego that ignores everyone and follows its path at up to 8 m/s."""
    world.reset(case=case)
    world.add_ego(case.route, case.exit_lane)
    path = get_path(case.route, case.exit_lane)
    s, v, closest = case.ego_s, case.ego_v, math.inf
    for _ in range(int(case.duration / 0.1)):
        x, y, h = path.point_at(s)
        world.place_ego(x, y, h, v)
        world.step()
        ego = torch.tensor([v, 0.0, 0.0, x, y, h], dtype=torch.float64)
        for veh in world.vehicles():
            d = constraints.pair_distances(ego, torch.tensor([[veh.x, veh.y, veh.v, veh.phi]], dtype=torch.float64))
            closest = min(closest, float(d.min()))
        v = min(8.0, v + 0.2)
        s += v * 0.1
        if s > path.length - 1.0:
            break
    return closest


@pytest.mark.parametrize("name", [f"{r}_{i}" for r in ("left", "straight", "right") for i in range(3)])
def test_each_case_creates_a_real_conflict(world, name):
    closest = _naive_follower_min_distance(world, case_mod.load_case(name))
    assert closest < constraints.D_SAFE_TRAIN, f"{name}: a naive follower keeps {closest:.2f} m"


def _start_twin(tmp_path, mode, extra=()):
    cfg = tmp_path / "twin.toml"
    port = 20000 + os.getpid() % 20000
    cfg.write_text(
        f'[twin]\nmode = "{mode}"\ntraffic_endpoint = "tcp://127.0.0.1:{port}"\nego_endpoint = '
        f'"tcp://127.0.0.1:{port + 1}"\n'
        f'lockstep_endpoint = "tcp://127.0.0.1:{port + 2}"\nflow_vph = 300.0\nwarmup_s = 10.0\n'
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "twin.service", "--config", str(cfg), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return proc, port


def test_service_realtime_publishes_and_survives_bad_ego_messages(tmp_path):
    proc, port = _start_twin(tmp_path, "realtime")
    ctx = zmq.Context()
    sub = TrafficSubscriber(f"tcp://127.0.0.1:{port}", ctx)
    pub = ctx.socket(zmq.PUB)
    pub.connect(f"tcp://127.0.0.1:{port + 1}")
    try:
        got = []
        deadline = time.monotonic() + 30
        seq = 0
        while time.monotonic() < deadline and len(got) < 15:
            # Garbage, a wrong schema, then a good pose: the twin must survive all of them.
            pub.send(b"\x00garbage")
            pub.send(msgpack.packb({"schema": "twin.ego", "version": 99}))
            seq += 1
            pub.send(
                schema.encode_ego(
                    schema.EgoPose(seq, time.monotonic(), 1.875, -50.0 + seq * 0.5, math.pi / 2, 5.0, "left", 0)
                )
            )
            t = sub.poll()
            if t is not None:
                got.append(t)
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read()
        assert len(got) >= 10
        assert all(b.seq > a.seq for a, b in zip(got, got[1:]))
        assert got[-1].valid and got[-1].reason == ""
        assert len(got[-1].ids) > 0 and "ego" not in got[-1].ids
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=20)
        sub.close()
        pub.close(0)
        ctx.term()
    assert proc.returncode == 0, err
    assert "ego_malformed" in err


def test_service_lockstep_advances_one_step_per_request(tmp_path):
    proc, port = _start_twin(tmp_path, "lockstep", ("--case", "left_0"))
    ctx = zmq.Context()
    req = ctx.socket(zmq.REQ)
    req.setsockopt(zmq.RCVTIMEO, 20000)
    req.connect(f"tcp://127.0.0.1:{port + 2}")
    try:
        req.send(schema.encode_step(1, None))
        first = schema.decode_traffic(req.recv())
        assert not first.valid and first.reason == "no_ego_pose"
        assert set(first.ids) == {"oncoming_1", "oncoming_2"}
        times = [first.sim_time]
        for k in range(2, 12):
            pose = schema.EgoPose(k, float(k), 1.875, -55.0 + k * 0.6, math.pi / 2, 6.0, "left", 0)
            req.send(schema.encode_step(k, pose))
            t = schema.decode_traffic(req.recv())
            times.append(t.sim_time)
        assert t.valid
        assert [round(b - a, 6) for a, b in zip(times, times[1:])] == [0.1] * 10
        req.send(b"not msgpack")
        assert schema.decode_traffic(req.recv()).seq == 12  # a bad request still gets an answer
    finally:
        proc.terminate()
        proc.communicate(timeout=20)
        req.close(0)
        ctx.term()
    assert proc.returncode == 0


def test_service_bad_config_and_case_exit_with_message(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[twin]\nmode = "fast"\n')
    res = subprocess.run(
        [sys.executable, "-m", "twin.service", "--config", str(bad)], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 2 and "mode must be" in res.stderr and "bad.toml" in res.stderr
    bad.write_text("[twin]\nnon_yielding = 2.0\n")
    res = subprocess.run(
        [sys.executable, "-m", "twin.service", "--config", str(bad)], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 2 and "non_yielding must be a share" in res.stderr and "bad.toml" in res.stderr
    res = subprocess.run(
        [sys.executable, "-m", "twin.service", "--case", "nope_9"], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 2 and "no case file" in res.stderr


VEHICLE_COLUMNS = {
    "id": ["a"],
    "x": [0.0],
    "y": [0.0],
    "v": [5.0],
    "phi": [0.0],
    "length": [4.8],
    "width": [2.0],
    "approach": [0],
    "movement": [0],
}


def _traffic(version=1, **vehicle):
    """A traffic message with one plausible vehicle, its columns replaced by `vehicle`."""
    return msgpack.packb(
        {
            "schema": "twin.traffic",
            "version": version,
            "seq": 1,
            "sim_time": 0.0,
            "stamp": 0.0,
            "valid": True,
            "reason": "",
            "light": {},
            "vehicles": VEHICLE_COLUMNS | vehicle,
        }
    )


@pytest.mark.parametrize(
    "payload",
    [
        msgpack.packb({"schema": "twin.traffic", "version": 1, "seq": 1}),
        msgpack.packb([1, 2, 3]),
        b"\xc1",
        _traffic(x=[float("nan")]),
        _traffic(id=["a", "b"]),  # two ids, one of everything else
    ],
)
def test_traffic_decoder_rejects_malformed(payload):
    with pytest.raises(schema.SchemaError):
        schema.decode_traffic(payload)


@pytest.mark.parametrize(
    "version,vehicle,match",
    [
        (1, {"x": [1e308]}, "x outside"),
        (1, {"v": [-50.0]}, "v outside"),
        (1, {"v": [1e300]}, "v outside"),
        (1, {"length": [0.0]}, "length outside"),
        (1, {"width": [-1.0]}, "width outside"),
        (1, {c: v * 2 for c, v in VEHICLE_COLUMNS.items()}, "duplicates"),  # the same vehicle twice
        (True, {}, "unsupported version"),
    ],
)
def test_traffic_decoder_refuses_implausible_values_a_test_engineer_injected(version, vehicle, match):
    schema.decode_traffic(_traffic())  # the message they were made from is fine
    with pytest.raises(schema.SchemaError, match=match):
        schema.decode_traffic(_traffic(version, **vehicle))


def test_sequence_gate_takes_a_new_stream_after_a_silence_and_survives_a_huge_jump():
    gate = SequenceGate(resync_after=0.5)
    assert [gate.check(s, t) for s, t in ((1, 0.0), (2, 0.1), (2, 0.2), (1, 0.3))] == [
        ACCEPTED,
        ACCEPTED,
        OUT_OF_ORDER,
        OUT_OF_ORDER,
    ]
    assert gate.check(2**64 - 1, 0.4) == ACCEPTED  # a stray message with a huge number
    assert gate.check(3, 0.5) == OUT_OF_ORDER and gate.check(4, 0.9) == OUT_OF_ORDER
    assert gate.check(5, 0.95) == RESYNC and gate.check(6, 1.0) == ACCEPTED  # blocked for at most resync_after
    assert gate.check(7, 1.1, newer=False) == OUT_OF_ORDER  # the caller's own test (a stamp) counts too


def test_a_restarted_controllers_poses_are_taken_by_the_twin_within_the_resync_time():
    session = TwinSession(SessionConfig(world=WorldConfig(flow_vph=100.0, warmup_s=5.0)))
    try:
        pose = lambda seq, stamp: schema.EgoPose(seq, stamp, 1.875, -50.0, math.pi / 2, 5.0, "left", 0)
        assert all(session.on_ego_pose(pose(seq, 100.0 + 0.02 * seq), 100.0 + 0.02 * seq) for seq in range(1, 500))
        # The controller restarts: its sequence starts at 1 again, 0.3 s after its last pose.
        accepted = [session.on_ego_pose(pose(seq, 110.3 + 0.02 * seq), 110.3 + 0.02 * seq) for seq in range(1, 40)]
        first = accepted.index(True)
        assert 0.02 * first <= session.config.resync_after + 0.05 and all(accepted[first:])
        assert session.counts["ego_resync"] == 1
    finally:
        session.close()


def test_a_restarted_twin_is_taken_by_the_controller_within_a_second_of_its_first_message(tmp_path):
    ctx = zmq.Context()
    proc, port = _start_twin(tmp_path, "realtime")
    sub = TrafficSubscriber(f"tcp://127.0.0.1:{port}", ctx)
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and sub.counts["accepted"] < 40:  # about 4 s of traffic: seq ~40
            sub.poll()
            time.sleep(0.01)
        assert sub.counts["accepted"] >= 40, proc.stderr.read()
        proc.terminate()
        proc.communicate(timeout=20)
        while sub.poll() is not None or sub.sock.poll(100):  # the old twin's last message, still queued
            pass
        proc, _ = _start_twin(tmp_path, "realtime")  # the same endpoints: the new twin counts from 1 again
        first_received = first_taken = None
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and first_taken is None:
            try:
                data = sub.sock.recv(zmq.NOBLOCK)
            except zmq.Again:
                time.sleep(0.005)
                continue
            now = time.monotonic()
            first_received = first_received or now
            if sub.accept(data, now) is not None:
                first_taken = now
        assert first_taken is not None and first_taken - first_received <= 1.0, (sub.counts, sub.gate)
        assert sub.counts["resync"] == 1, (sub.counts, sub.gate)
    finally:
        proc.terminate()
        proc.communicate(timeout=20)
        sub.close()
        ctx.term()
