"""The twin link against a hostile local process: CURVE, the size cap, the off-thread receiver (real sockets, a real
twin)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from types import SimpleNamespace

import pytest
import zmq

from vehicle_ctrl.runtime.config import TwinSection as ControllerTwinSection
from vehicle_ctrl.twin_link import schema
from vehicle_ctrl.twin_link.client import TrafficReceiver, TrafficSubscriber
from vehicle_ctrl.twin_link.curve import ClientKeys, CurveKeyError, ServerKeys, make_keys


def _port(offset: int) -> int:
    return 30000 + (os.getpid() * 13 + offset) % 20000


def _traffic(seq: int) -> bytes:
    car = SimpleNamespace(
        id="ghost",
        x=1.875,
        y=-20.0,
        v=0.0,
        phi=math.pi / 2,
        length=4.8,
        width=1.9,
        approach="south",
        movement="straight",
    )
    return schema.encode_traffic(seq, 0.1 * seq, time.monotonic(), True, "", {}, [car])


def _received(receiver: TrafficReceiver, send, seconds: float) -> int:
    """Messages `receiver` takes while `send(seq)` publishes every 20 ms for `seconds`."""
    got, seq, end = 0, 0, time.monotonic() + seconds
    while time.monotonic() < end:
        seq += 1
        send(seq)
        time.sleep(0.02)
        got += receiver.take() is not None
    return got


def _start_twin(tmp_path, port: int, keys) -> subprocess.Popen:
    cfg = tmp_path / "twin.toml"
    cfg.write_text(
        f'[twin]\ntraffic_endpoint = "tcp://127.0.0.1:{port}"\nego_endpoint = "tcp://127.0.0.1:{port + 1}"\n'
        f'flow_vph = 300.0\nwarmup_s = 5.0\ncurve_keys = "{keys}"\n'
    )
    return subprocess.Popen(
        [sys.executable, "-m", "twin.service", "--config", str(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_with_curve_only_the_keyed_twin_is_heard_and_only_the_keyed_controller_sends_poses(tmp_path):
    keys, other = make_keys(tmp_path / "keys"), make_keys(tmp_path / "other")
    port = _port(0)
    twin = _start_twin(tmp_path, port, keys)
    ctx = zmq.Context()
    ours = TrafficSubscriber(f"tcp://127.0.0.1:{port}", ctx, curve=ClientKeys.load(keys))
    plain = TrafficSubscriber(f"tcp://127.0.0.1:{port}", ctx)
    stranger = TrafficSubscriber(f"tcp://127.0.0.1:{port}", ctx, curve=ClientKeys.load(other))
    poses = {}
    for name, curve in (("ours", ClientKeys.load(keys)), ("plain", None), ("stranger", ClientKeys.load(other))):
        poses[name] = ctx.socket(zmq.PUB)
        if curve is not None:
            curve.apply(poses[name])
        poses[name].connect(f"tcp://127.0.0.1:{port + 1}")
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and ours.counts["accepted"] < 20:
            ours.poll()
            plain.poll()
            stranger.poll()
            time.sleep(0.01)
        assert ours.counts["accepted"] >= 20, twin.stderr.read() if twin.poll() is not None else ours.counts
        assert plain.counts["accepted"] == stranger.counts["accepted"] == 0
        # Ghost poses from processes without the controller's key, then none: the twin takes none of them.
        for seq in range(1, 30):
            for name in ("plain", "stranger"):
                poses[name].send(
                    schema.encode_ego(schema.EgoPose(seq, time.monotonic(), 1.875, 150.0, math.pi / 2, 5.0, "left", 0))
                )
            time.sleep(0.02)
    finally:
        twin.terminate()
        _, err = twin.communicate(timeout=20)
        for sock in poses.values():
            sock.close(0)
        for sub in (ours, plain, stranger):
            sub.close()
        ctx.term()
    assert twin.returncode == 0, err
    stopping = err.strip().splitlines()[-1]
    assert "ego_" not in stopping, stopping  # not one ghost pose reached the session, not even as malformed


def test_a_process_that_binds_the_twins_port_without_its_secret_is_not_heard(tmp_path):
    keys, other = make_keys(tmp_path / "keys"), make_keys(tmp_path / "other")
    endpoint = f"tcp://127.0.0.1:{_port(2)}"
    ctx = zmq.Context()
    sub = TrafficReceiver(TrafficSubscriber(endpoint, ctx, curve=ClientKeys.load(keys)))
    try:
        for impostor_keys in (None, ServerKeys.load(other)):
            impostor = ctx.socket(zmq.PUB)
            impostor.setsockopt(zmq.LINGER, 0)
            if impostor_keys is not None:
                impostor_keys.apply(impostor)
            impostor.bind(endpoint)
            try:
                assert _received(sub, lambda seq, impostor=impostor: impostor.send(_traffic(seq)), 1.5) == 0
            finally:
                impostor.close(0)
                time.sleep(0.1)
        genuine = ctx.socket(zmq.PUB)  # and the real key pair is heard on the same socket
        genuine.setsockopt(zmq.LINGER, 0)
        ServerKeys.load(keys).apply(genuine)
        genuine.bind(endpoint)
        try:
            assert (
                _received(sub, lambda seq: genuine.send(_traffic(1000 + seq)), 2 * TrafficReceiver.REOPEN_AFTER_S + 2.0)
                > 0
            )
        finally:
            genuine.close(0)
    finally:
        sub.close()
        ctx.term()


def test_endpoints_off_this_host_need_keys_and_a_key_folder_must_be_complete(tmp_path):
    with pytest.raises(ValueError, match="needs curve_keys"):
        ControllerTwinSection(traffic_endpoint="tcp://192.0.2.10:5555")
    ControllerTwinSection(traffic_endpoint="tcp://192.0.2.10:5555", curve_keys=str(tmp_path))
    with pytest.raises(CurveKeyError, match="controller.key_secret"):
        ClientKeys.load(tmp_path)
    with pytest.raises(CurveKeyError, match="no client public keys"):
        ServerKeys.load(tmp_path)


def test_an_oversized_message_is_dropped_before_it_is_read_and_the_link_recovers(tmp_path):
    endpoint = f"tcp://127.0.0.1:{_port(4)}"
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.bind(endpoint)
    receiver = TrafficReceiver(TrafficSubscriber(endpoint, ctx))
    try:
        deadline = time.monotonic() + 10
        seq = 0
        while time.monotonic() < deadline and receiver.take() is None:  # connected
            seq += 1
            pub.send(_traffic(seq))
            time.sleep(0.02)
        big = b"\x00" * (100 * 1024 * 1024)
        pub.send(big)
        taken, t0 = [], time.monotonic()
        while time.monotonic() - t0 < 5.0 and len(taken) < 5:
            seq += 1
            pub.send(_traffic(seq))
            time.sleep(0.02)
            if (got := receiver.take()) is not None:
                taken.append(got[0].seq)
        assert receiver.counts["malformed"] == 0  # the 100 MB never reached the decoder
        assert len(taken) == 5  # ZeroMQ dropped that connection and the subscriber reconnected
    finally:
        receiver.close()
        pub.close(0)
        ctx.term()
