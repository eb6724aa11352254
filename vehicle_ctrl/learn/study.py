"""The paper's comparison as a study: algorithms x seeds x interactions, run locally or as Ray tasks.

Each (algorithm, seed) trains in WORK/<algo>/seed<N>/ (checkpoints; resumed when it is there) and leaves its small
results in STUDY/<algo>/seed<N>/: config.json (the run's configuration and its departures from the paper),
metrics.jsonl (one line per policy update) and test.json (the final policy on the test suite). A run whose
test.json exists is done and is not run again. A Ray task returns those files' text and the driver writes them, so
a cluster's results land in the same layout as a local run's; only WORK must be on the worker's disk.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from .evaluate import evaluate_suite
from .export import deviations_from_paper
from .train import ALGORITHMS, SUMMARY_KEYS, TrainConfig, train

# What metrics.jsonl keeps of each update: what the report reads, and the outcome rates behind it.
METRIC_KEYS = ("iteration", *SUMMARY_KEYS, "ep_length", "left_road_rate", "case")
FILES = ("config.json", "metrics.jsonl", "test.json")


@dataclass(frozen=True)
class StudyRun:
    algo: str
    seed: int
    steps: int
    work: str  # the run folder's parent (checkpoints)
    test_episodes: int | None = None  # the first N test-suite episodes only (smoke runs); None: all of them
    steps_per_iter: int = 0  # interactions per update (smoke runs); 0: the algorithm's (train.STEPS_PER_ITER)

    @property
    def name(self) -> str:
        return f"{self.algo}/seed{self.seed}"

    def config(self) -> TrainConfig:
        return TrainConfig(algo=self.algo, steps=self.steps, seed=self.seed, steps_per_iter=self.steps_per_iter)


def slim_metrics(lines: Iterable[str]) -> str:
    """metrics.jsonl of a run folder, cut to METRIC_KEYS."""
    out = []
    for line in lines:
        if line.strip():
            record = json.loads(line)
            out.append(json.dumps({k: record[k] for k in METRIC_KEYS if k in record}))
    return "\n".join(out) + "\n"


def run_one(run: StudyRun) -> dict[str, str]:
    """Train (or resume) one run and evaluate its final policy on the test suite: the study files' text by name."""
    folder = Path(run.work) / run.name
    cfg = run.config()
    train(cfg, folder, resume=(folder / "checkpoint.pt").exists(), progress=False)
    test = evaluate_suite(folder / "checkpoint.pt", "test", progress=False, limit=run.test_episodes)
    config = {**dataclasses.asdict(cfg), "deviations_from_paper": deviations_from_paper(dataclasses.asdict(cfg))}
    return {
        "config.json": json.dumps(config, indent=1) + "\n",
        "metrics.jsonl": slim_metrics((folder / "metrics.jsonl").read_text().splitlines()),
        "test.json": json.dumps(test, indent=1) + "\n",
    }


def pending(runs: list[StudyRun], study: Path) -> list[StudyRun]:
    return [r for r in runs if not (study / r.name / "test.json").exists()]


def write_results(study: Path, run: StudyRun, files: dict[str, str]) -> None:
    folder = study / run.name
    folder.mkdir(parents=True, exist_ok=True)
    for name in FILES:  # test.json last: its presence marks the run done
        (folder / name).write_text(files[name])


def run_study(
    algos: list[str],
    seeds: list[int],
    steps: int,
    study: Path,
    work: Path,
    ray_address: str | None = None,
    use_ray: bool = False,
    test_episodes: int | None = None,
    steps_per_iter: int = 0,
    log: Callable[[str], None] = print,
) -> list[StudyRun]:
    """Every (algorithm, seed) not done yet, one after the other here or as Ray tasks; the runs it ran."""
    unknown = [a for a in algos if a not in ALGORITHMS]
    if unknown:
        raise ValueError(f"unknown algorithm {', '.join(unknown)}; choose from {', '.join(ALGORITHMS)}")
    runs = [StudyRun(a, s, steps, str(work.resolve()), test_episodes, steps_per_iter) for a in algos for s in seeds]
    todo = pending(runs, study)
    for run in runs:
        if run not in todo:
            log(f"study: {run.name} is done ({study / run.name / 'test.json'})")
    if use_ray:
        _run_on_ray(todo, study, ray_address, log)
    else:
        for run in todo:
            log(f"study: {run.name}, {steps:,} interactions")
            write_results(study, run, run_one(run))
    return todo


def _run_on_ray(todo: list[StudyRun], study: Path, address: str | None, log: Callable[[str], None]) -> None:
    """One Ray task per run, each holding as many CPUs as its environment workers; results written as they finish."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs Ray: pip install 'vehicle-ctrl[cluster]'") from None
    ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=TrainConfig().envs)(run_one)
        futures = {task.remote(run): run for run in todo}
        log(f"study: {len(futures)} runs submitted to Ray ({ray.cluster_resources().get('CPU', 0):g} CPUs)")
        while futures:
            done, _ = ray.wait(list(futures), num_returns=1)
            run = futures.pop(done[0])
            write_results(study, run, ray.get(done[0]))
            log(f"study: {run.name} done")
    finally:
        ray.shutdown()
