"""The dependency rules of docs/architecture.md, read from the imports themselves: no arrow runs back up."""

import ast
from pathlib import Path

import cantools
import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "vehicle_ctrl"

ABOVE_CORE = {"can", "twin_link", "policy", "safety", "world", "runtime", "viewer", "harness", "learn", "twin"}
# package -> the packages it must not import (docs/architecture.md, "Packages"); "twin" is the top-level twin service
FORBIDDEN = {
    "core": ABOVE_CORE,
    "can": ABOVE_CORE | {"core"},
    "policy": ABOVE_CORE - {"policy"},
    "safety": ABOVE_CORE - {"safety"},
    "world": ABOVE_CORE - {"world"},
    "learn": {"runtime", "viewer", "harness", "twin"},
    "runtime": {"viewer", "harness", "learn", "twin", "world"},
}

# The service is where the program is put together: it wires in the live view, which reads the recording format.
ALLOWED = {"runtime/service.py": {"viewer"}}


def imported_packages(path: Path) -> set[str]:
    """The vehicle_ctrl subpackages a module imports, absolute or relative."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module and node.module.startswith("vehicle_ctrl."):
                out.add(node.module.split(".")[1])
            elif node.level == 0 and node.module and node.module.split(".")[0] == "twin":
                out.add("twin")
            elif node.level == 2 and node.module:  # from ..pkg.mod import x, inside a subpackage
                out.add(node.module.split(".")[0])
            elif node.level == 2:  # from .. import pkg
                out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name.split(".")[1] for a in node.names if a.name.startswith("vehicle_ctrl."))
            out.update("twin" for a in node.names if a.name.split(".")[0] == "twin")
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_package_imports_nothing_above_it(package):
    wrong = {}
    for path in (PACKAGE / package).glob("*.py"):
        name = str(path.relative_to(PACKAGE))
        if bad := imported_packages(path) & FORBIDDEN[package] - ALLOWED.get(name, set()):
            wrong[name] = sorted(bad)
    assert not wrong


def test_the_reader_sees_relative_absolute_and_twin_imports():
    assert {"policy", "core"} <= imported_packages(PACKAGE / "learn" / "export.py")
    assert {"world", "twin"} <= imported_packages(PACKAGE / "harness" / "case_run.py")


def test_only_the_can_package_names_a_dbc_message_or_signal():
    """can/vehicle.py holds the car's CAN words; a name spelled out elsewhere would miss a rename there."""
    db = cantools.database.load_file(str(PACKAGE.parent / "dbc" / "vehicle.dbc"))
    names = {m.name for m in db.messages} | {s.name for m in db.messages for s in m.signals} - {"COUNTER", "CHECKSUM"}
    wrong = {}
    for path in [*PACKAGE.rglob("*.py"), *(PACKAGE.parent / "bench").glob("*.py")]:
        if path.is_relative_to(PACKAGE / "can"):
            continue
        found = {
            node.value
            for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in names
        }
        if found:
            wrong[str(path.relative_to(PACKAGE.parent))] = sorted(found)
    assert not wrong
