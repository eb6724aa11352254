"""The code passes the project's linter and formatter (ruff, configured in pyproject.toml).

The linter finds unused and undefined names, import order, bug patterns and lines over 120 characters; the
formatter keeps one layout, so a diff shows what changed and not how someone lays out code.
"""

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
