"""Where the shipped data files (dbc/, models/) are: in the installed package, else in the source checkout.

A wheel carries them as vehicle_ctrl/data/ (setup.py copies them there at build time);
an editable install or a plain checkout reads the top-level folders themselves.
"""

from __future__ import annotations

from pathlib import Path

PACKAGE_DATA = Path(__file__).resolve().parent / "data"
CHECKOUT = Path(__file__).resolve().parents[1]


def data_root() -> Path:
    """The folder holding dbc/ and models/."""
    return PACKAGE_DATA if PACKAGE_DATA.is_dir() else CHECKOUT


def shipped(relative: str | Path) -> Path:
    """A path inside the shipped data: dbc/vehicle.dbc, models/gcbf_mbpo."""
    return data_root() / relative


def resolve(path: str | Path) -> Path:
    """A path as given where it exists (or names NAME.pt), else the shipped file of that name."""
    p = Path(path)
    return p if p.is_absolute() or p.exists() or p.with_suffix(".pt").exists() else shipped(p)
