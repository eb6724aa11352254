"""The shipping criterion (docs/evaluation.md, "Shipping a new default"): may a candidate replace the default policy?

Decided on the validation suite alone, against the default measured with the same code; the veto (the tests behind
the monitor) is measured afterwards and never chooses.
"""

from __future__ import annotations

from pathlib import Path

from ..safety.monitor_stop import CONTROLLER_RELEASE_AFTER
from .evaluate import evaluate_suite, suite_failures
from .suites import LIGHT_FLOWS, SUITE_VERSION

SUITE = "validation"
VETO = (
    "measured afterwards behind the monitor on the test suite, the nine cases and their 81 starts, a candidate that "
    "collides where the default does not is not shipped"
)


def light_reached(result: dict) -> tuple[int, int]:
    """(reached, reachable) episodes in light traffic."""
    reached = reachable = 0
    for flow in LIGHT_FLOWS:
        counts = result["by_traffic"].get(f"{flow:g}", {"episodes": 0, "blocked": 0})  # a cut-down suite may lack it
        free = counts["episodes"] - counts["blocked"]
        reachable += free
        reached += round(counts["reached_rate_reachable"] * free) if free else 0
    return reached, reachable


def check_result(result: dict, monitor: bool, where: str) -> None:
    """ValueError unless `result` is a validation result of today's suite, alone or behind the car's monitor."""
    if result.get("suite") != SUITE or result.get("suite_version") != SUITE_VERSION:
        raise ValueError(f"{where}: not a {SUITE} suite result of version {SUITE_VERSION}")
    if bool(result.get("monitor")) != monitor:
        raise ValueError(f"{where} is {'alone' if monitor else 'behind the monitor'}")
    if monitor and result.get("monitor_release_after") != CONTROLLER_RELEASE_AFTER:
        raise ValueError(
            f"{where}: its monitor stops were not driven as the controller's (release after "
            f"{CONTROLLER_RELEASE_AFTER}, got {result.get('monitor_release_after')})"
        )


def judge(candidate: tuple[dict, dict], default: tuple[dict, dict]) -> dict:
    """Each part of the criterion for (alone, behind the monitor) results of the candidate and the default."""
    (c_alone, c_mon), (d_alone, d_mon) = candidate, default
    c_light, d_light = light_reached(c_alone), light_reached(d_alone)
    parts = {
        "fewer_failures_alone": {
            "candidate": suite_failures(c_alone),
            "default": suite_failures(d_alone),
            "passed": suite_failures(c_alone) < suite_failures(d_alone),
        },
        "light_traffic_reached_alone": {
            "candidate": list(c_light),
            "default": list(d_light),
            "passed": c_light[0] * d_light[1] >= d_light[0] * c_light[1],
        },
        "reached_rate_reachable_behind_monitor": {
            "candidate": c_mon["reached_rate_reachable"],
            "default": d_mon["reached_rate_reachable"],
            "passed": c_mon["reached_rate_reachable"] >= d_mon["reached_rate_reachable"],
        },
        "failures_behind_monitor": {
            "candidate": suite_failures(c_mon),
            "default": suite_failures(d_mon),
            "passed": suite_failures(c_mon) <= suite_failures(d_mon),
        },
    }
    return {
        "suite": SUITE,
        "suite_version": SUITE_VERSION,
        "candidate": c_alone["policy"],
        "default": d_alone["policy"],
        "parts": parts,
        "ships_on_validation": all(p["passed"] for p in parts.values()),
        "then": VETO,
    }


def measured(policy: str | Path, given: tuple[dict, dict] | None, progress: bool) -> tuple[dict, dict]:
    """The policy's (alone, behind the monitor) validation results: `given`, checked, or evaluated now."""
    if given is None:
        return (
            evaluate_suite(policy, SUITE, progress=progress),
            evaluate_suite(policy, SUITE, monitor=True, progress=progress),
        )
    check_result(given[0], monitor=False, where=f"{policy}, its result alone")
    check_result(given[1], monitor=True, where=f"{policy}, its result behind the monitor")
    return given
