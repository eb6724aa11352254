"""Choosing a run's snapshot on the validation suite, and on nothing else.

Each snapshot under RUN/snapshots/ is driven through the validation suite
once (the result is kept in RUN/validation/, so a later call during the
run evaluates only the new ones); the ranking rule below picks one and
RUN/selection.json records the rule, the ranking and the choice. The test
suite and the typical cases then measure the chosen snapshot; they never
take part in the choice.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import re
from pathlib import Path

from .evaluate import evaluate_suite, suite_failures
from .suites import SUITE_VERSION

SUITE = "validation"
RULE = "fewest collisions + off-road + red-light episodes, then most reached, then least mean episode violation"


def rank_key(result: dict) -> tuple:
    return (suite_failures(result), -result["reached"], result["ep_violation"])


def _steps(path: Path) -> int:
    match = re.fullmatch(r"ckpt_(\d+)\.pt", path.name)
    if not match:
        raise ValueError(f"{path}: not a snapshot name (ckpt_N.pt)")
    return int(match.group(1))


def _evaluate(args: tuple[str, str]) -> dict:
    snapshot, cache = args
    result = evaluate_suite(snapshot, SUITE, progress=False)
    Path(cache).write_text(json.dumps(result, indent=1) + "\n")
    return result


def select_snapshot(run: Path, jobs: int = 2, every: int = 1) -> dict:
    snaps = sorted((run / "snapshots").glob("ckpt_*.pt"), key=_steps)
    if not snaps:
        raise FileNotFoundError(f"{run / 'snapshots'}: no snapshots (train with --snapshot-every)")
    if every < 1 or jobs < 1:
        raise ValueError("--every and --jobs must be >= 1")
    chosen = snaps[::every] + ([snaps[-1]] if (len(snaps) - 1) % every else [])
    cache_dir = run / "validation"
    cache_dir.mkdir(exist_ok=True)
    results: dict[Path, dict] = {}
    todo = []
    for snap in chosen:
        cache = cache_dir / f"{snap.stem}.json"
        cached = json.loads(cache.read_text()) if cache.exists() else None
        if cached and cached.get("suite_version") == SUITE_VERSION:
            results[snap] = cached
        else:
            todo.append((snap, cache))
    args = [(str(s), str(c)) for s, c in todo]
    if jobs == 1 or len(todo) <= 1:
        done = [_evaluate(a) for a in args]
    else:
        with mp.get_context("spawn").Pool(min(jobs, len(todo))) as pool:
            done = pool.map(_evaluate, args)
    for (snap, _), result in zip(todo, done):
        results[snap] = result
    table = sorted(
        (
            {
                "snapshot": s.name,
                "steps": _steps(s),
                **{
                    k: r[k]
                    for k in ("reached", "collided", "off_road", "red_light", "timeouts", "ep_violation", "ep_return")
                },
            }
            for s, r in results.items()
        ),
        key=rank_key,
    )
    selection = {
        "suite": SUITE,
        "suite_version": SUITE_VERSION,
        "rule": RULE,
        "chosen": str(run / "snapshots" / table[0]["snapshot"]),
        "table": table,
    }
    (run / "selection.json").write_text(json.dumps(selection, indent=1) + "\n")
    return selection
