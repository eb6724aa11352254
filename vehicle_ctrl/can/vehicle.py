"""The controller's CAN words in one place (as openpilot's carcontroller): the frames it sends, by DBC name.

Everything that builds or reads a controller frame goes through these, so a
renamed signal is one edit here and a wrong name fails in the tests.
"""

from __future__ import annotations

CONTROL_CMD = "CONTROL_CMD"
CONTROLLER_STATUS = "CONTROLLER_STATUS"
TX_MESSAGES = (CONTROL_CMD, CONTROLLER_STATUS)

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
