"""Scripted cases: TOML files describing the ego's route and the vehicles that conflict with it.

Format (see vehicle_ctrl/world/cases/left_0.toml): top-level name, route, exit_lane,
duration, seed, light, background_flow; an [ego] table (s, v); and
[[vehicles]] tables (id, approach, movement, s, v, release_at_ego_s,
aggressive). Unknown keys and bad values are errors that name the file and
the key.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from ..core.geometry import APPROACHES, MOVEMENTS

CASES_DIR = Path(__file__).resolve().parent / "cases"


class CaseError(ValueError):
    """A case file is malformed; the message names the file and the key."""


@dataclass(frozen=True)
class CaseVehicle:
    id: str
    approach: str
    movement: str
    s: float  # metres before the stop line at the start
    v: float  # m/s
    release_at_ego_s: float = 0.0  # held still until the ego has travelled this far
    aggressive: bool = False  # ignores the ego and every rule, keeps v


@dataclass(frozen=True)
class Case:
    name: str
    route: str
    exit_lane: int
    duration: float
    seed: int
    light: str
    background_flow: float
    ego_s: float
    ego_v: float
    vehicles: tuple[CaseVehicle, ...]
    source: str = ""


_TOP = {
    "name": str,
    "route": str,
    "exit_lane": int,
    "duration": float,
    "seed": int,
    "light": str,
    "background_flow": float,
    "ego": dict,
    "vehicles": list,
}
_EGO = {"s": float, "v": float}
_VEH = {
    "id": str,
    "approach": str,
    "movement": str,
    "s": float,
    "v": float,
    "release_at_ego_s": float,
    "aggressive": bool,
}
_REQUIRED_TOP = ("name", "route", "exit_lane", "duration", "ego")
_REQUIRED_VEH = ("id", "approach", "movement", "s", "v")


def _check_table(table: dict, schema: dict, where: str, required: tuple[str, ...]) -> None:
    for key, value in table.items():
        if key not in schema:
            raise CaseError(f"{where}: unknown key {key!r} (allowed: {', '.join(schema)})")
        want = schema[key]
        ok = (
            isinstance(value, (int, float)) and not isinstance(value, bool)
            if want is float
            else isinstance(value, want)
        )
        if want is int and isinstance(value, bool):
            ok = False
        if not ok:
            raise CaseError(f"{where}: {key} must be {want.__name__}, got {value!r}")
    for key in required:
        if key not in table:
            raise CaseError(f"{where}: missing key {key!r}")


def _choice(value: str, allowed: tuple[str, ...], where: str) -> str:
    if value not in allowed:
        raise CaseError(f"{where}: {value!r} is not one of {', '.join(allowed)}")
    return value


def _range(value: float, lo: float, hi: float, where: str) -> float:
    if not lo <= value <= hi:
        raise CaseError(f"{where}: {value} outside [{lo}, {hi}]")
    return float(value)


def parse_case(data: dict, source: str) -> Case:
    _check_table(data, _TOP, source, _REQUIRED_TOP)
    _check_table(data["ego"], _EGO, f"{source} [ego]", ("s", "v"))
    vehicles = []
    ids = set()
    for i, raw in enumerate(data.get("vehicles", [])):
        where = f"{source} [[vehicles]] #{i + 1}"
        if not isinstance(raw, dict):
            raise CaseError(f"{where}: must be a table")
        _check_table(raw, _VEH, where, _REQUIRED_VEH)
        if raw["id"] in ids or raw["id"] == "ego":
            raise CaseError(f"{where}: duplicate or reserved id {raw['id']!r}")
        ids.add(raw["id"])
        vehicles.append(
            CaseVehicle(
                id=raw["id"],
                approach=_choice(raw["approach"], APPROACHES, f"{where}: approach"),
                movement=_choice(raw["movement"], MOVEMENTS, f"{where}: movement"),
                s=_range(raw["s"], 0.0, 99.0, f"{where}: s"),
                v=_range(raw["v"], 0.0, 20.0, f"{where}: v"),
                release_at_ego_s=_range(raw.get("release_at_ego_s", 0.0), 0.0, 500.0, f"{where}: release_at_ego_s"),
                aggressive=bool(raw.get("aggressive", False)),
            )
        )
    exit_lane = data["exit_lane"]
    if exit_lane not in (0, 1, 2):
        raise CaseError(f"{source}: exit_lane must be 0, 1 or 2, got {exit_lane!r}")
    return Case(
        name=data["name"],
        route=_choice(data["route"], MOVEMENTS, f"{source}: route"),
        exit_lane=exit_lane,
        duration=_range(data["duration"], 0.1, 600.0, f"{source}: duration"),
        seed=int(data.get("seed", 0)),
        light=_choice(data.get("light", "green"), ("green", "cycle"), f"{source}: light"),
        background_flow=_range(data.get("background_flow", 0.0), 0.0, 2000.0, f"{source}: background_flow"),
        ego_s=_range(data["ego"]["s"], 0.0, 39.0, f"{source} [ego]: s"),
        ego_v=_range(data["ego"]["v"], 0.0, 15.0, f"{source} [ego]: v"),
        vehicles=tuple(vehicles),
        source=source,
    )


def case_names() -> list[str]:
    return sorted(p.stem for p in CASES_DIR.glob("*.toml"))


def load_case(name_or_path: str | Path) -> Case:
    """A shipped case by name (`left_0`) or any case file by path."""
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        path = CASES_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        raise CaseError(f"no case file {path} (shipped cases: {', '.join(case_names())})")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise CaseError(f"{path}: not valid TOML: {exc}") from exc
    return parse_case(data, str(path))
