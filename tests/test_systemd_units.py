"""The shipped systemd units: their exposure as `systemd-analyze security` scores it, and the settings the service
relies on.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

UNITS = Path(__file__).resolve().parents[1] / "systemd"
EXPOSURE_TARGETS = {"vehicle-ctrl.service": 2.5, "vehicle-twin.service": 3.5, "can0-setup.service": 6.0}


def _service_section(unit: str) -> dict[str, list[str]]:
    """Key -> every value it is given in [Service] (systemd keys repeat)."""
    values: dict[str, list[str]] = {}
    section = None
    for line in (UNITS / unit).read_text().splitlines():
        line = line.strip()
        if line.startswith("["):
            section = line
        elif section == "[Service]" and "=" in line and not line.startswith("#"):
            key, value = line.split("=", 1)
            values.setdefault(key, []).append(value)
    return values


@pytest.mark.parametrize("unit, target", EXPOSURE_TARGETS.items())
def test_exposure_is_within_target(unit, target):
    out = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", str(UNITS / unit)], capture_output=True, text=True, timeout=60
    )
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", out.stdout)
    assert match, out.stdout + out.stderr
    assert float(match.group(1)) <= target


def test_the_controller_gets_real_time_by_its_limit_not_a_capability():
    service = _service_section("vehicle-ctrl.service")
    assert service["CapabilityBoundingSet"] == [""] and service.get("AmbientCapabilities", [""]) == [""]
    assert service["LimitRTPRIO"] == ["60"] and service["LimitRTTIME"] and "LimitMEMLOCK" not in service
    assert service["RestrictRealtime"] == ["no"]


def test_the_watchdog_ends_the_controller_through_its_clean_exit():
    service = _service_section("vehicle-ctrl.service")
    assert service["WatchdogSignal"] == ["SIGTERM"] and service["KillSignal"] == ["SIGTERM"]
    assert service["StateDirectory"] == ["vehicle-ctrl"]


def test_can_setup_holds_only_cap_net_admin_and_no_root():
    service = _service_section("can0-setup.service")
    assert service["CapabilityBoundingSet"] == ["CAP_NET_ADMIN"] == service["AmbientCapabilities"]
    assert service["DynamicUser"] == ["yes"] and "User" not in service
