"""A plain (not editable) install works away from the checkout: the shipped DBC, policies, network and cases travel in
the wheel.
"""

import json
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """Built from a copy of the sources: an in-tree build/ folder from an earlier build would leak into the wheel."""
    out, src = tmp_path_factory.mktemp("wheel"), tmp_path_factory.mktemp("src") / "vehicle-ctrl"
    shutil.copytree(
        REPO, src, ignore=shutil.ignore_patterns(".venv", "build", "runs", "out", ".git", "*.egg-info", "__pycache__")
    )
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(src)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (whl,) = out.glob("vehicle_ctrl-*.whl")
    return whl


def test_the_wheel_carries_the_shipped_data(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for shipped in (
        "vehicle_ctrl/data/dbc/vehicle.dbc",
        "vehicle_ctrl/data/models/gcbf_mbpo.pt",
        "vehicle_ctrl/data/models/gcbf_mbpo.json",
        "vehicle_ctrl/data/models/tracker_baseline.pt",
        "vehicle_ctrl/world/net/intersection.edg.xml",
        "vehicle_ctrl/world/cases/left_0.toml",
    ):
        assert shipped in names, shipped


@pytest.mark.slow
def test_a_case_runs_from_another_folder_with_a_plain_install_in_a_fresh_venv(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "-q", str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    # The dependencies (torch, libsumo, ...) come from this interpreter's site-packages; vehicle_ctrl does not:
    # the editable install's hook there is a .pth file, which a path added this way does not run.
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    )
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    where = subprocess.run(
        [str(python), "-c", "import vehicle_ctrl; print(vehicle_ctrl.__file__)"],
        cwd=tmp_path,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    assert Path(where.strip()).is_relative_to(venv)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    res = subprocess.run(
        [str(venv / "bin" / "vehicle-ctrl"), "case", "run", "left_0", "--json", "--out", "run"],
        cwd=elsewhere,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(res.stdout)
    assert summary["case"] == "left_0" and summary["policy"] == "gcbf_mbpo" and summary["outcome"] == "reached"
    assert (elsewhere / "run" / "summary.json").is_file()
