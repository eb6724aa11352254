"""The code passes the project's linter (ruff, configured in pyproject.toml): unused names, undefined names, import order, bug patterns."""
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_ruff_finds_nothing():
    # ruff is a test dependency (pyproject.toml): run the one installed with this interpreter.
    res = subprocess.run([sys.executable, "-m", "ruff", "check", "vehicle_ctrl", "twin", "tests", "bench"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
