"""The car's CAN words in one place (as openpilot's carstate and carcontroller): every frame by its DBC names.

The controller's frames (CONTROL_CMD, CONTROLLER_STATUS) and the car's (EGO_MOTION, EGO_POSE, VEHICLE_STATUS), as
the controller, the simulated ECU and the benches build and read them, so a renamed signal is one edit here and a
wrong name fails in the tests. (The rx parser, `parser.py`, reads the car's frames into an EgoState.)
"""

from __future__ import annotations

CONTROL_CMD = "CONTROL_CMD"
CONTROLLER_STATUS = "CONTROLLER_STATUS"
TX_MESSAGES = (CONTROL_CMD, CONTROLLER_STATUS)
EGO_MOTION = "EGO_MOTION"
EGO_POSE = "EGO_POSE"
VEHICLE_STATUS = "VEHICLE_STATUS"
CAR_MESSAGES = (EGO_MOTION, EGO_POSE, VEHICLE_STATUS)  # what the car (or the simulated ECU) sends

Frame = tuple[str, dict[str, float]]


def control_cmd(steer: float, accel: float, enable: bool) -> Frame:
    """A command: front wheel angle (rad), acceleration (m/s^2), and whether the gateway is to actuate it."""
    return CONTROL_CMD, {"STEER_ANGLE_CMD": steer, "ACCEL_CMD": accel, "ENABLE": int(enable)}


def inactive(steer_meas: float = 0.0) -> Frame:
    """An explicit inactive command: ENABLE=0 and no acceleration, the steering where the wheel is (no jump)."""
    return control_cmd(steer_meas, 0.0, False)


def is_enabled_command(frame: Frame) -> bool:
    name, values = frame
    return name == CONTROL_CMD and bool(values.get("ENABLE"))


def command_values(values: dict[str, float]) -> tuple[float, float, bool]:
    """(steer, accel, enable) of a decoded CONTROL_CMD."""
    return values["STEER_ANGLE_CMD"], values["ACCEL_CMD"], bool(values["ENABLE"])


def accel_command_range(codec) -> tuple[float, float]:
    """The DBC's range of the commanded acceleration (m/s^2)."""
    return codec.spec(CONTROL_CMD).limits["ACCEL_CMD"]


def ego_motion(v_x: float, v_y: float, yaw_rate: float, a_x: float) -> Frame:
    return EGO_MOTION, {"VX": v_x, "VY": v_y, "YAW_RATE": yaw_rate, "AX": a_x}


def ego_pose(x: float, y: float, heading: float) -> Frame:
    return EGO_POSE, {"POS_X": x, "POS_Y": y, "HEADING": heading}


def vehicle_status(
    steer_meas: float, auto_mode: bool, brake: bool, steer_override: bool, auto_active: bool, gear: int
) -> Frame:
    return VEHICLE_STATUS, {
        "STEER_ANGLE_MEAS": steer_meas,
        "AUTO_MODE": int(auto_mode),
        "BRAKE_PRESSED": int(brake),
        "STEER_OVERRIDE": int(steer_override),
        "AUTO_ACTIVE": int(auto_active),
        "GEAR": gear,
    }


def measured_steer(status: dict[str, float]) -> float:
    """The wheel's measured angle from a decoded VEHICLE_STATUS; 0 before the first one."""
    return status.get("STEER_ANGLE_MEAS", 0.0)


def controller_status(
    state: int, monitor_active: bool, verdict_code: int, fault_code: int, loop_lag_ms: float
) -> Frame:
    """The 10 Hz status and heartbeat; the loop's lag is clamped to the signal's range (0-25.5 ms)."""
    return CONTROLLER_STATUS, {
        "CTRL_STATE": state,
        "MONITOR_ACTIVE": int(monitor_active),
        "MONITOR_VERDICT": verdict_code,
        "FAULT_CODE": fault_code,
        "LOOP_LAG": min(max(loop_lag_ms, 0.0), 25.5),
    }
