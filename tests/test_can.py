"""CAN matrix, codec, rx validation, tx guard and the can CLI tools."""

import json
import subprocess
import sys

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vehicle_ctrl.can.codec import CanCodec, DbcError, FrameError, crc8
from vehicle_ctrl.can.parser import BAD_FRAME_BUDGET, CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, CanParser, EgoStateReader
from vehicle_ctrl.can.tools import check_log, encode_frame, log_writer
from vehicle_ctrl.can.tx import GuardedSender, Packer, TxGuard, TxRefused


@pytest.fixture(scope="module")
def codec():
    return CanCodec()


def _crc8_bitwise(data: bytes) -> int:
    """Reference CRC-8/SAE-J1850, bit by bit, independent of the library used by the codec."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_crc_vectors():
    assert crc8(b"123456789") == 0x4B  # the catalogued check value of CRC-8/SAE-J1850
    assert crc8(b"\x00\x00\x00\x00") == 0x59  # AUTOSAR SWS CRC library example
    for data in (b"", b"\xff", bytes(range(7)), b"\xe8\x03\x38\x1f\x00\x00\x30"):
        assert crc8(data) == _crc8_bitwise(data)


def test_dbc_has_the_required_matrix(codec):
    cycles = {n: round(s.cycle_time_s * 1000) for n, s in codec.by_name.items()}
    assert cycles == {
        "EGO_MOTION": 10,
        "EGO_POSE": 10,
        "VEHICLE_STATUS": 20,
        "CONTROL_CMD": 20,
        "CONTROLLER_STATUS": 100,
    }
    pose = codec.spec("EGO_POSE").message
    assert pose.get_signal_by_name("POS_X").scale == 0.01 and pose.get_signal_by_name("HEADING").scale <= 1e-4
    assert codec.spec("CONTROL_CMD").message.get_signal_by_name("STEER_ANGLE_CMD").scale <= 1e-4


def test_golden_control_frame(codec):
    # Hand-checked: steer 0.1 rad = 1000 = E8 03; accel -1 = -200 -> 12-bit 0xF38 at bit 16;
    # ENABLE at bit 28; COUNTER 3 in the high nibble of byte 6; CRC over bytes 0..6.
    frame_id, data = codec.pack("CONTROL_CMD", {"STEER_ANGLE_CMD": 0.1, "ACCEL_CMD": -1.0, "ENABLE": 1}, counter=3)
    assert frame_id == 0x200
    assert data[:7] == bytes.fromhex("E803381F000030")
    assert data[7] == _crc8_bitwise(data[:7]) == 0x5D


def test_golden_pose_frame(codec):
    _, data = codec.pack("EGO_POSE", {"POS_X": 1.0, "POS_Y": -1.0, "HEADING": 0.0}, counter=0)
    # X = 100 (18 bits from bit 0); Y = -100 -> 0x3FF9C from bit 18.
    raw = int.from_bytes(data[:7], "little")
    assert raw & 0x3FFFF == 100 and (raw >> 18) & 0x3FFFF == 0x3FF9C and (raw >> 36) & 0xFFFF == 0


@settings(max_examples=100, deadline=None)
@given(x=st.floats(-1000, 1000), y=st.floats(-1000, 1000), h=st.floats(-3.14159, 3.14159), counter=st.integers(0, 100))
def test_round_trip_pose(codec, x, y, h, counter):
    frame_id, data = codec.pack("EGO_POSE", {"POS_X": x, "POS_Y": y, "HEADING": h}, counter)
    _, values = codec.unpack(frame_id, data)
    assert values["POS_X"] == pytest.approx(x, abs=0.005 + 1e-9)
    assert values["HEADING"] == pytest.approx(h, abs=5e-5 + 1e-9)
    assert values["COUNTER"] == counter % 16


def test_pack_clamps_to_dbc_range(codec):
    frame_id, data = codec.pack("CONTROL_CMD", {"STEER_ANGLE_CMD": 3.0, "ACCEL_CMD": -99.0, "ENABLE": 1}, 0)
    _, v = codec.unpack(frame_id, data)
    assert v["STEER_ANGLE_CMD"] == pytest.approx(0.5) and v["ACCEL_CMD"] == pytest.approx(-5.0)
    with pytest.raises(KeyError):
        codec.pack("CONTROL_CMD", {"NOT_A_SIGNAL": 1.0}, 0)


def test_checksum_flip_detected(codec):
    frame_id, data = codec.pack("EGO_MOTION", {"VX": 5.0}, 0)
    for bit in range(64):
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(FrameError):
            codec.unpack(frame_id, bytes(bad))


def test_bad_dbc_is_refused_with_location(tmp_path):
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\nBU_: A\nBO_ 1 M: 8 A\n SG_ X : 0|8@1+ (1,0) [0|255] "" A\n')
    with pytest.raises(DbcError, match="bad.dbc: message M"):
        CanCodec(bad)
    with pytest.raises(DbcError, match="cannot load"):
        CanCodec(tmp_path / "missing.dbc")


def _feed_valid(reader, codec, t0, n, period=0.01):
    packers = Packer(codec)
    for k in range(n):
        t = t0 + k * period
        for name, values in (
            ("EGO_MOTION", {"VX": 5.0}),
            ("EGO_POSE", {"POS_X": 1.875, "POS_Y": -60.0, "HEADING": 1.5708}),
            ("VEHICLE_STATUS", {"AUTO_MODE": 1, "GEAR": 3}),
        ):
            fid, data = packers.pack(name, values)
            reader.update(t, fid, data)
    return packers


def test_ego_state_valid_then_times_out(codec):
    reader = EgoStateReader(codec)
    assert not reader.ego_state(0.0).valid
    _feed_valid(reader, codec, 0.0, 10)
    ego = reader.ego_state(0.095)
    assert ego.valid and ego.v_x == pytest.approx(5.0) and ego.auto_mode and ego.gear == 3
    assert ego.y == pytest.approx(-60.0)
    # Injected time only: 5 periods of silence for the 100 Hz messages is the limit.
    assert reader.ego_state(0.09 + 0.049).valid
    late = reader.ego_state(0.09 + 0.051)
    assert not late.valid and late.reason == "EGO_MOTION:timeout"


def test_counter_skips_leak_then_fail(codec):
    parser = CanParser(codec, ["EGO_MOTION"])
    t = 0.0
    counter = 0
    for _ in range(3):
        fid, data = codec.pack("EGO_MOTION", {"VX": 1.0}, counter)
        parser.update(t, fid, data)
        counter += 1
        t += 0.01
    assert parser.invalid_reason("EGO_MOTION", t) is None
    # Skip two counts every frame: no frame is good, the message fails (its timeout comes first at 100 Hz).
    for _ in range(BAD_FRAME_BUDGET):
        counter += 3
        fid, data = codec.pack("EGO_MOTION", {"VX": 9.0}, counter)
        parser.update(t, fid, data)
        t += 0.01
    assert parser.invalid_reason("EGO_MOTION", t - 0.01) in ("bad_frames", "timeout")
    assert parser.values("EGO_MOTION")["VX"] == pytest.approx(1.0)  # bad frames never updated values
    assert parser.errors["bad_counter"] == BAD_FRAME_BUDGET
    # One skip among good frames leaks back to valid.
    parser2 = CanParser(codec, ["EGO_MOTION"])
    for k, c in enumerate([0, 1, 2, 4, 5, 6, 7]):
        fid, data = codec.pack("EGO_MOTION", {"VX": float(c)}, c)
        parser2.update(k * 0.01, fid, data)
    assert parser2.invalid_reason("EGO_MOTION", 0.06) is None
    assert parser2.errors["bad_counter"] == 1


def _stream(parser, codec, t0: float, n: int, counter0: int = 0, vx: float = 1.0) -> float:
    """n good EGO_MOTION frames at 100 Hz from t0; returns the time after the last."""
    for k in range(n):
        fid, data = codec.pack("EGO_MOTION", {"VX": vx}, (counter0 + k) % 16)
        parser.update(t0 + 0.01 * k, fid, data)
    return t0 + 0.01 * n


@pytest.mark.parametrize("kind", ["bad_checksum", "foreign_counter"])
def test_a_burst_of_bad_frames_between_two_good_ones_is_counted_and_survived(codec, kind):
    parser = CanParser(codec, ["EGO_MOTION"])
    t = _stream(parser, codec, 0.0, 5)
    for k in range(5):  # another node on the same id, within one period
        fid, data = codec.pack("EGO_MOTION", {"VX": 9.0}, (11 + 3 * k) % 16)
        if kind == "bad_checksum":
            data = data[:7] + bytes([data[7] ^ 0xFF])
        parser.update(t - 0.005 + 0.0005 * k, fid, data)
        assert parser.invalid_reason("EGO_MOTION", t) is None
    t = _stream(parser, codec, t, 20, counter0=5, vx=2.0)
    assert parser.invalid_reason("EGO_MOTION", t - 0.01) is None and parser.values("EGO_MOTION")["VX"] == 2.0
    assert parser.errors[kind if kind == "bad_checksum" else "bad_counter"] == 5
    assert parser.states[fid][1].owed == 0  # paid back


def test_sustained_bad_frames_spend_the_budget_and_a_real_loss_still_times_out(codec):
    parser = CanParser(codec, ["EGO_MOTION"])
    t = _stream(parser, codec, 0.0, 3)
    fid, data = codec.pack("EGO_MOTION", {"VX": 9.0}, 0)
    bad = data[:7] + bytes([data[7] ^ 0xFF])
    for k in range(BAD_FRAME_BUDGET):  # two bad frames per good one: the budget runs out
        t = _stream(parser, codec, t, 1, counter0=3 + k)
        parser.update(t - 0.006, fid, bad)
        parser.update(t - 0.003, fid, bad)
    assert parser.invalid_reason("EGO_MOTION", t - 0.001) == "bad_frames"
    # Only bad frames, no good one: a real loss fails within 5 periods whatever the budget says.
    parser2 = CanParser(codec, ["EGO_MOTION"])
    last_good = _stream(parser2, codec, 0.0, 3) - 0.01
    for k in range(1, 6):
        parser2.update(last_good + 0.01 * k, fid, bad)
    assert parser2.invalid_reason("EGO_MOTION", last_good + 0.049) is None
    assert parser2.invalid_reason("EGO_MOTION", last_good + 0.051) == "timeout"


def test_bad_checksum_never_updates(codec):
    parser = CanParser(codec, ["EGO_MOTION"])
    fid, data = codec.pack("EGO_MOTION", {"VX": 2.0}, 0)
    parser.update(0.0, fid, data)
    fid, data = codec.pack("EGO_MOTION", {"VX": 7.0}, 1)
    parser.update(0.01, fid, data[:7] + bytes([data[7] ^ 0xFF]))
    assert parser.values("EGO_MOTION")["VX"] == pytest.approx(2.0)
    assert parser.errors["bad_checksum"] == 1
    # The corrupt frame does not refresh the timeout either.
    assert parser.last_good_t("EGO_MOTION") == 0.0


def test_unknown_ids_counted_and_error_frames_surface_bus_off(codec):
    reader = EgoStateReader(codec)
    reader.update(0.0, 0x7FF, b"\x00" * 8)
    assert reader.parser.errors["unknown_id"] == 1
    _feed_valid(reader, codec, 0.0, 5)
    reader.update(0.045, CAN_ERR_BUSOFF, b"\x00" * 8, is_error_frame=True)
    ego = reader.ego_state(0.045)
    assert not ego.valid and ego.reason == "bus_off"
    reader.update(0.046, CAN_ERR_RESTARTED, b"\x00" * 8, is_error_frame=True)
    assert reader.parser.health.bus_off is False


def test_extended_id_and_can_fd_frames_on_the_ego_ids_are_not_ego_data(codec):
    parser = CanParser(codec, ["EGO_MOTION"])
    fid, data = codec.pack("EGO_MOTION", {"VX": 2.0}, 0)
    parser.update(0.0, fid, data)
    for counter, flags in ((1, {"is_extended_id": True}), (2, {"is_fd": True})):
        fid, data = codec.pack("EGO_MOTION", {"VX": 9.0}, counter)  # a well-formed frame of the right number
        parser.update(0.01 * counter, fid, data, **flags)
    assert parser.values("EGO_MOTION")["VX"] == pytest.approx(2.0) and parser.last_good_t("EGO_MOTION") == 0.0
    assert parser.errors["extended_id"] == 1 and parser.errors["can_fd"] == 1
    fid, data = codec.pack("EGO_MOTION", {"VX": 3.0}, 1)  # the real stream goes on unharmed
    parser.update(0.03, fid, data)
    assert parser.values("EGO_MOTION")["VX"] == pytest.approx(3.0) and parser.errors["bad_counter"] == 0


@settings(max_examples=300, deadline=None)
@given(frames=st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8)), max_size=60))
def test_fuzzed_rx_never_raises_and_never_validates_garbage(codec, frames):
    reader = EgoStateReader(codec)
    for k, (fid, data) in enumerate(frames):
        reader.update(k * 0.001, fid, data)
    # Random bytes pass an 8-bit CRC by chance 1 in 256 times and would then also need
    # consistent counters on all three messages: a valid state from garbage is impossible here.
    assert not reader.ego_state(len(frames) * 0.001).valid


def test_tx_guard_refuses_out_of_range_and_foreign_frames(codec):
    guard = TxGuard(codec)
    ok_id, ok = codec.pack("CONTROL_CMD", {"STEER_ANGLE_CMD": 0.2, "ACCEL_CMD": -2.0, "ENABLE": 1}, 0)
    guard.check(ok_id, ok)
    _, too_far = codec.pack("CONTROL_CMD", {"STEER_ANGLE_CMD": 0.49, "ACCEL_CMD": 0.0, "ENABLE": 1}, 0)
    with pytest.raises(TxRefused, match="steer"):
        guard.check(ok_id, too_far)
    _, too_hard = codec.pack("CONTROL_CMD", {"STEER_ANGLE_CMD": 0.0, "ACCEL_CMD": -4.9, "ENABLE": 1}, 0)
    with pytest.raises(TxRefused, match="accel"):
        guard.check(ok_id, too_hard)
    _, inactive_accel = codec.pack("CONTROL_CMD", {"ACCEL_CMD": 1.0, "ENABLE": 0}, 0)
    with pytest.raises(TxRefused, match="inactive"):
        guard.check(ok_id, inactive_accel)
    pose_id, pose = codec.pack("EGO_POSE", {"POS_X": 0.0}, 0)
    with pytest.raises(TxRefused, match="whitelist"):
        guard.check(pose_id, pose)
    with pytest.raises(TxRefused, match="decode"):
        guard.check(ok_id, ok[:7] + bytes([ok[7] ^ 1]))


def test_tx_guard_refuses_a_steering_angle_the_measured_speed_makes_dangerous(codec):
    guard = TxGuard(codec)
    cmd = lambda steer: codec.pack("CONTROL_CMD", {"STEER_ANGLE_CMD": steer, "ACCEL_CMD": 0.0, "ENABLE": 1}, 0)
    guard.check(*cmd(0.4))  # no speed seen yet: the static bounds only
    for speed, steer, ok in ((2.0, 0.4, True), (19.0, 0.02, True), (19.0, 0.4, False), (10.0, 0.15, False)):
        guard.observe(*codec.pack("EGO_MOTION", {"VX": speed}, 0))
        if ok:
            guard.check(*cmd(steer))
        else:
            with pytest.raises(TxRefused, match="lateral"):
                guard.check(*cmd(steer))
    fid, bad = codec.pack("EGO_MOTION", {"VX": 1.0}, 1)
    guard.observe(fid, bad[:7] + bytes([bad[7] ^ 1]))  # a corrupt frame does not change the speed it knows
    assert guard.speed == pytest.approx(10.0)
    _, inactive = codec.pack("CONTROL_CMD", {"STEER_ANGLE_CMD": 0.4, "ACCEL_CMD": 0.0, "ENABLE": 0}, 0)
    guard.check(codec.spec("CONTROL_CMD").frame_id, inactive)  # an inactive frame holds any angle


def test_guarded_sender_on_virtual_bus(codec):
    with can.Bus(interface="virtual", channel="tx_test") as tx, can.Bus(interface="virtual", channel="tx_test") as rx:
        sender = GuardedSender(tx, codec)
        assert sender.send("CONTROL_CMD", {"STEER_ANGLE_CMD": 0.1, "ACCEL_CMD": 0.5, "ENABLE": 1}) is not None
        assert sender.send("CONTROL_CMD", {"STEER_ANGLE_CMD": 0.48, "ENABLE": 1}) is None
        for bad in (float("nan"), float("inf")):  # raised in the packer before; now refused like any bad frame
            assert sender.send("CONTROL_CMD", {"STEER_ANGLE_CMD": bad, "ACCEL_CMD": 0.5, "ENABLE": 1}) is None
            assert "not a number" in sender.last_error
        got = rx.recv(1.0)
        assert got.arbitration_id == 0x200 and rx.recv(0.05) is None
        assert sender.stats["sent"] == 1 and sender.stats["refused"] == 3


def _write_log(path, frames):
    with can.Logger(str(path)) as log:
        for t, fid, data in frames:
            log.on_message_received(
                can.Message(timestamp=t, arbitration_id=fid, data=data, is_extended_id=False, channel="vcan0")
            )


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_check_log_clean_and_with_errors(codec, tmp_path, suffix):
    packer = Packer(codec)
    frames = [
        (1000.0 + k * 0.02, *packer.pack("CONTROL_CMD", {"STEER_ANGLE_CMD": 0.01 * k, "ENABLE": 1})) for k in range(50)
    ]
    clean = tmp_path / f"clean{suffix}"
    _write_log(clean, frames)
    report = check_log(codec, clean)
    assert report["ok"], report
    cmd = report["messages"]["CONTROL_CMD"]
    assert cmd["frames"] == 50 and cmd["cycle_mean_ms"] == pytest.approx(20.0, abs=0.01)
    bad_frames = list(frames)
    t, fid, data = bad_frames[10]
    bad_frames[10] = (t, fid, data[:7] + bytes([data[7] ^ 0x55]))
    del bad_frames[20]  # a counter gap
    bad_frames.append((1002.0, 0x123, b"\x00" * 8))
    bad = tmp_path / f"bad{suffix}"
    _write_log(bad, bad_frames)
    report = check_log(codec, bad)
    cmd = report["messages"]["CONTROL_CMD"]
    assert not report["ok"] and cmd["checksum_errors"] == 1 and cmd["counter_errors"] >= 1
    assert report["unknown_ids"] == {"0x123": 1}


def test_cli_encode_and_check(tmp_path, codec):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "vehicle_ctrl.cli",
            "can",
            "encode",
            "CONTROL_CMD",
            "STEER_ANGLE_CMD=0.1",
            "ACCEL_CMD=-1",
            "ENABLE=1",
            "--counter",
            "3",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == "200#E803381F0000305D"
    assert encode_frame(codec, "CONTROL_CMD", ["ENABLE=1"]).startswith("200#")
    bad = subprocess.run(
        [sys.executable, "-m", "vehicle_ctrl.cli", "can", "encode", "CONTROL_CMD", "NOPE=1"],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "NOPE" in bad.stderr
    log = tmp_path / "drive.log"
    packer = Packer(codec)
    _write_log(log, [(k * 0.01, *packer.pack("EGO_MOTION", {"VX": 3.0})) for k in range(20)])
    res = subprocess.run(
        [sys.executable, "-m", "vehicle_ctrl.cli", "can", "check", str(log), "--json"], capture_output=True, text=True
    )
    assert res.returncode == 0 and json.loads(res.stdout)["messages"]["EGO_MOTION"]["frames"] == 20
    with open(log, "a") as f:
        f.write("(1.000000) vcan0 100#0000000000000000\n")
    res = subprocess.run(
        [sys.executable, "-m", "vehicle_ctrl.cli", "can", "check", str(log)], capture_output=True, text=True
    )
    assert res.returncode == 1 and "ERRORS" in res.stdout


def test_the_controllers_frames_are_built_from_the_matrixs_own_names(codec):
    from vehicle_ctrl.can import vehicle

    status = vehicle.controller_status(2, True, 1, 19, 99.0)
    for name, values in (vehicle.control_cmd(0.1, -1.5, True), vehicle.inactive(0.05), status):
        _, decoded = codec.unpack(*codec.pack(name, values, 0))  # every signal name exists in the DBC
        assert set(values) <= set(decoded)
    assert vehicle.command_values(codec.unpack(*codec.pack(*vehicle.inactive(0.05), 0))[1]) == (
        pytest.approx(0.05, abs=1e-3),
        0.0,
        False,
    )
    assert status[1]["LOOP_LAG"] == 25.5 and vehicle.is_enabled_command(vehicle.control_cmd(0.0, 0.0, True))


@pytest.mark.parametrize("millisecond", [0, 28, 280])
def test_an_asc_log_reads_back_on_the_wall_clock_it_was_written_on(tmp_path, millisecond):
    # python-can's own writer puts 28 ms as ".28" in the start time: read back 252 ms late
    stamp = 1797599235.0 + millisecond / 1000.0 + 0.0003
    out = tmp_path / "drive.asc"
    with log_writer(out) as writer:
        for k in range(3):
            writer.on_message_received(can.Message(timestamp=stamp + 0.01 * k, arbitration_id=0x100, data=bytes(8)))
    frames = list(can.LogReader(str(out), relative_timestamp=False))
    assert [round(f.timestamp - stamp, 3) for f in frames] == [-0.0, 0.01, 0.02]
