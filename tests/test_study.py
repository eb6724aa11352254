"""The comparison study: a tiny matrix as Ray tasks on a local Ray instance, results in the study layout, a report
that the same files reproduce byte for byte, and finished runs that are not run again."""

import json

import pytest

from vehicle_ctrl.learn import compare
from vehicle_ctrl.learn.study import FILES, run_study


@pytest.mark.slow
def test_a_tiny_study_on_local_ray_lands_in_the_study_layout_and_reports_reproducibly(tmp_path):
    study, work = tmp_path / "study", tmp_path / "work"
    ran = run_study(
        ["gcbf", "cpo"],
        [0, 1],
        2000,
        study,
        work,
        use_ray=True,
        test_episodes=2,
        steps_per_iter=1000,
        log=lambda _: None,
    )
    assert sorted(r.name for r in ran) == ["cpo/seed0", "cpo/seed1", "gcbf/seed0", "gcbf/seed1"]
    for name in ("cpo/seed0", "cpo/seed1", "gcbf/seed0", "gcbf/seed1"):
        assert all((study / name / f).is_file() for f in FILES)
        metrics = [json.loads(x) for x in (study / name / "metrics.jsonl").read_text().splitlines()]
        assert [m["env_steps"] for m in metrics] == [1000, 2000]
        assert {"ep_violation", "ep_return"} <= set(metrics[-1])
        test = json.loads((study / name / "test.json").read_text())
        assert test["suite"] == "test" and test["episodes"] == 2
        assert json.loads((study / name / "config.json").read_text())["seed"] == int(name[-1])
        assert (work / name / "checkpoint.pt").is_file()  # the checkpoints stay in the work folder
    report = tmp_path / "docs" / "results.md"
    compare.write_report(study, report)
    first = {p.name: p.read_bytes() for p in [report, *sorted((report.parent / "figures").glob("*.png"))]}
    text = report.read_text()
    assert "| GCBF-MBPO | 2 |" in text and "| CPO | 2 |" in text and "MBPO (10-step" not in text
    compare.write_report(study, report)
    assert {p.name: p.read_bytes() for p in [report, *sorted((report.parent / "figures").glob("*.png"))]} == first
    stamps = {p: p.stat().st_mtime_ns for p in study.rglob("*") if p.is_file()}
    assert run_study(["gcbf", "cpo"], [0, 1], 2000, study, work, use_ray=True, log=lambda _: None) == []
    assert {p: p.stat().st_mtime_ns for p in study.rglob("*") if p.is_file()} == stamps


def test_an_unknown_algorithm_is_refused_before_anything_runs(tmp_path):
    with pytest.raises(ValueError, match="unknown algorithm sac"):
        run_study(["gcbf", "sac"], [0], 1000, tmp_path / "s", tmp_path / "w")
    assert not (tmp_path / "s").exists()


def _write_run(study, algo: str, seed: int, config: dict) -> None:
    folder = study / algo / f"seed{seed}"
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"seed": seed, **config}))
    (folder / "metrics.jsonl").write_text(json.dumps({"env_steps": 1000, "ep_return": -1.0}) + "\n")
    (folder / "test.json").write_text("{}")


def test_an_algorithms_seeds_of_different_set_ups_are_refused_and_a_setting_added_later_is_not_a_difference(
    tmp_path,
):
    # The report averages seeds update by update: 1,000 and 4,000 interactions per update do not line up.
    _write_run(tmp_path, "cpo", 0, {"steps_per_iter": 4000, "cpo": {"lam": 0.97}, "env": {"empty_share": 0.0}})
    _write_run(tmp_path, "cpo", 1, {"steps_per_iter": 4000, "cpo": {"lam": 0.97}})
    assert [run["seed"] for run in compare.read_study(tmp_path)["cpo"]] == [0, 1]
    _write_run(tmp_path, "cpo", 2, {"steps_per_iter": 1000, "cpo": {"lam": 0.95}})
    with pytest.raises(ValueError, match=r"cpo: its seeds' config.json differ in cpo.lam, steps_per_iter"):
        compare.read_study(tmp_path)


def test_each_algorithms_curve_is_smoothed_over_a_fortieth_of_its_updates_and_never_fewer_than_5():
    def run(updates: int) -> dict:
        return {"metrics": [{"env_steps": 1000 * (i + 1), "ep_return": -1.0} for i in range(updates)]}

    assert compare.plot_window([run(2000), run(2000)]) == 50
    assert compare.plot_window([run(500), run(600)]) == 12  # CPO's 4,000 per update: the same 50,000 interactions
    assert compare.plot_window([run(100)]) == 5


def _finished_run(seed: int, metrics: list[dict], test: dict) -> dict:
    return {"seed": seed, "config": {"steps": 2000}, "metrics": metrics, "test": test}


def test_the_report_shows_how_episodes_end_and_skips_updates_in_which_none_ended():
    test = {"episodes": 4, "collided": 1, "off_road": 2, "timeouts": 1, "reached": 0, "ep_violation": 1.0}
    update = {"ep_violation": 2.0, "ep_length": 40, "collision_rate": 0.5, "left_road_rate": 0.25, "success_rate": 0.0}
    metrics = [{"env_steps": 1000, "case": 1, **update}, {"env_steps": 2000, "case": 3}]  # no episode ended in the 2nd
    lines = compare.episode_end_lines({"cpo": [_finished_run(0, metrics, test)]})
    assert "| CPO | 50.0% | 40 | 0.0500 | 50.0% | 25.0% | 0.0% | 25.0% | 50.0% | 25.0% | 0.0% |" in lines


def test_the_report_says_whether_each_of_the_papers_figures_is_met():
    rates = {"collision_rate": 0.0, "left_road_rate": 0.0, "success_rate": 1.0}

    def run(violation: float, returns: list[float]) -> dict:
        metrics = [
            {"env_steps": 1000 * (i + 1), "ep_return": r, "ep_violation": violation, "ep_length": 100, **rates}
            for i, r in enumerate(returns)
        ]
        test = {"episodes": 1, "collided": 0, "off_road": 0, "timeouts": 0, "reached": 1, "ep_violation": 0.0}
        return _finished_run(0, metrics, test)

    slow, fast = [-6.0] * 20 + [-1.0] * 30, [-6.0] * 10 + [-1.0] * 40  # MBPO about twice as many interactions
    text = "\n".join(compare.report_lines({"gcbf": [run(0.5, fast)], "mbpo": [run(1.0, slow)]}, "figures"))
    assert "50.0 % lower (the paper: 24.1 % lower; met)" in text
    assert "(the paper: 3.36; not met)" in text
    assert f"({compare.WHY_NOTE})" in text
    assert "| GCBF-MBPO | - | 100 | 0.0050 |" in text  # metrics without the step's case
