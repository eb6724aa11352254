"""The code passes the project's linter and formatter (ruff, configured in pyproject.toml).

The linter finds unused and undefined names, import order, bug patterns and lines over 120 characters; the
formatter keeps one layout, so a diff shows what changed and not how someone lays out code.
"""

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


LINTED = ["vehicle_ctrl", "twin", "tests", "bench", "setup.py"]


def ruff(*args: str) -> subprocess.CompletedProcess:
    # ruff is a test dependency (pyproject.toml): run the one installed with this interpreter.
    return subprocess.run(
        [sys.executable, "-m", "ruff", *args, *LINTED], cwd=REPO, capture_output=True, text=True, timeout=120
    )


def test_ruff_finds_nothing():
    res = ruff("check")
    assert res.returncode == 0, res.stdout + res.stderr


def test_the_code_is_laid_out_by_ruff_format():
    res = ruff("format", "--check")
    assert res.returncode == 0, res.stdout + res.stderr + "\nrun: python -m ruff format " + " ".join(LINTED)


def test_no_module_over_500_lines_and_no_function_over_80():
    too_long = []
    for path in [p for root in ("vehicle_ctrl", "twin", "bench") for p in (REPO / root).rglob("*.py")]:
        source = path.read_text()
        if (n := len(source.splitlines())) > 500:
            too_long.append(f"{path.relative_to(REPO)}: {n} lines")
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > 80:
                too_long.append(
                    f"{path.relative_to(REPO)}:{node.lineno} {node.name}: {node.end_lineno - node.lineno + 1}"
                )
    assert not too_long
