"""The shipping criterion on given validation results (the suites themselves: test_suites.py)."""

import json

import pytest

from vehicle_ctrl.cli import main
from vehicle_ctrl.learn.shipping import judge, light_reached
from vehicle_ctrl.learn.suites import SUITE_VERSION
from vehicle_ctrl.safety.monitor_stop import CONTROLLER_RELEASE_AFTER


def _result(
    policy: str, failures: int, light: tuple[int, int], reach: float, monitor: bool = False, release: int | None = None
) -> dict:
    """A validation result with `failures` collisions, `light` (reached at 0 veh/h, at 200) of 18 free episodes each."""
    out = {
        "policy": policy,
        "suite": "validation",
        "suite_version": SUITE_VERSION,
        "monitor": monitor,
        "collided": failures,
        "off_road": 0,
        "red_light": 0,
        "reached_rate_reachable": reach,
        "by_traffic": {
            "0": {"episodes": 27, "blocked": 9, "reached_rate_reachable": light[0] / 18},
            "200": {"episodes": 27, "blocked": 9, "reached_rate_reachable": light[1] / 18},
        },
    }
    if monitor:
        out["monitor_release_after"] = CONTROLLER_RELEASE_AFTER if release is None else release
    return out


DEFAULT = (_result("default", 49, (10, 9), 0.70), _result("default", 1, (9, 9), 0.68, monitor=True))


def test_light_traffic_counts_only_the_reachable_episodes():
    assert light_reached(_result("p", 0, (10, 9), 0.7)) == (19, 36)


@pytest.mark.parametrize(
    ("candidate", "failed"),
    [
        ((_result("c", 48, (10, 9), 0.5), _result("c", 1, (9, 9), 0.68, monitor=True)), []),
        ((_result("c", 49, (10, 9), 0.9), _result("c", 0, (9, 9), 0.9, monitor=True)), ["fewer_failures_alone"]),
        ((_result("c", 3, (9, 9), 0.9), _result("c", 0, (9, 9), 0.9, monitor=True)), ["light_traffic_reached_alone"]),
        (
            (_result("c", 3, (12, 12), 0.9), _result("c", 2, (9, 9), 0.67, monitor=True)),
            ["reached_rate_reachable_behind_monitor", "failures_behind_monitor"],
        ),
    ],
)
def test_each_part_of_the_criterion_can_keep_a_candidate_out(candidate, failed):
    verdict = judge(candidate, DEFAULT)
    assert [name for name, part in verdict["parts"].items() if not part["passed"]] == failed
    assert verdict["ships_on_validation"] == (not failed)


def _write(tmp_path, name: str, results: tuple[dict, dict]) -> list[str]:
    paths = []
    for kind, result in zip(("alone", "monitor"), results):
        path = tmp_path / f"{name}_{kind}.json"
        path.write_text(json.dumps(result))
        paths.append(str(path))
    return paths


def test_ship_check_exits_0_only_for_a_candidate_that_ships_and_refuses_other_measures(tmp_path, capsys):
    default = ["--default-results", *_write(tmp_path, "default", DEFAULT)]
    better = _write(tmp_path, "better", (_result("c", 10, (10, 9), 0.7), _result("c", 1, (9, 9), 0.7, monitor=True)))
    worse = _write(tmp_path, "worse", (_result("c", 10, (10, 9), 0.7), _result("c", 3, (9, 9), 0.7, monitor=True)))
    out = tmp_path / "verdict.json"
    assert main(["ship-check", "c", "--candidate-results", *better, *default, "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out) == json.loads(out.read_text())
    assert main(["ship-check", "c", "--candidate-results", *worse, *default]) == 1
    capsys.readouterr()
    latched = _write(tmp_path, "latched", (DEFAULT[0], _result("c", 0, (9, 9), 0.7, monitor=True, release=0)))
    assert main(["ship-check", "c", "--candidate-results", *latched, *default]) == 2
    assert "not driven as the controller's" in capsys.readouterr().err
    swapped = [better[1], better[0]]
    assert main(["ship-check", "c", "--candidate-results", *swapped, *default]) == 2
    assert "its result alone is behind the monitor" in capsys.readouterr().err
    assert main(["ship-check", "c", "--candidate-results", better[0], str(tmp_path / "missing.json"), *default]) == 2
    assert "--candidate-results" in capsys.readouterr().err
