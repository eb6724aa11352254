"""Fixed, versioned evaluation suites: `validation` chooses checkpoints and settings, `test` measures the result.

A suite is a list of episodes, each a seed, a route, a scenario (random
traffic alone, a conflicting vehicle that does not yield, a slow leader, a
stopped queue ahead) and a traffic density, with starts from rest to 8 m/s:
first every scenario on every route `REPEATS` times at the paper's density,
then once at each of the `LIGHT_FLOWS` (the nine typical cases have no
random traffic). The seeds of the two suites are disjoint from each other
and from any a training run draws. Changing an episode changes
`SUITE_VERSION`, which every result carries.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import product

from .env import ROUTES, SCENARIOS, EnvConfig

SUITE_VERSION = 4
SUITES = ("validation", "test")
REPEATS = 3
DENSE_FLOW = 800.0  # veh/h per O-D pair, the paper's
LIGHT_FLOWS = (0.0, 200.0)
_SEED_BASE = {"validation": 1_000_000, "test": 2_000_000}  # training seeds: run seed + 1000 x iteration + 7919 x worker
SUITE_ENV = EnvConfig(flow_vph=DENSE_FLOW, non_yielding=0.0, conflicts=0.0, slow_leaders=0.0, start_v=(0.0, 8.0))
# The episodes a car that never overtakes cannot finish in time (`reachability.py`; `python -m
# bench.suite_reachability --suite NAME --check` recomputes them).
BLOCKED: dict[str, tuple[int, ...]] = {
    "validation": (
        *(*range(0, 9), *range(27, 36), *range(54, 65), *range(66, 73), *range(74, 77), *range(78, 90)),
        *(113, *range(144, 162)),  # light traffic
    ),
    "test": (
        *(*range(0, 9), *range(27, 36), *range(54, 71), *range(72, 76), 77, *range(79, 90)),
        *(113, *range(144, 162), 163, 167),  # light traffic
    ),
}


@dataclass(frozen=True)
class SuiteEpisode:
    index: int
    seed: int
    route: tuple[str, int]
    scenario: str
    flow_vph: float
    blocked: bool  # no follower reaches the exit in time: a collision-free time limit is this episode's success

    @property
    def options(self) -> dict:
        """The env's reset options that make this episode (with its seed)."""
        return {"route": self.route, "scenario": self.scenario, "flow_vph": self.flow_vph}


def suite_episodes(name: str) -> tuple[SuiteEpisode, ...]:
    """The suite's episodes in their fixed order: dense traffic scenario-major, then route, then repeat; then light
    traffic, scenario-major, then route, then density."""
    if name not in SUITES:
        raise ValueError(f"suite must be one of {', '.join(SUITES)}, got {name!r}")
    dense = ((scenario, route, DENSE_FLOW) for scenario, route, _ in product(SCENARIOS, ROUTES, range(REPEATS)))
    light = product(SCENARIOS, ROUTES, LIGHT_FLOWS)
    return tuple(
        SuiteEpisode(i, _SEED_BASE[name] + i, route, scenario, flow, i in BLOCKED[name])
        for i, (scenario, route, flow) in enumerate((*dense, *light))
    )
