"""Where derived files (the SUMO network, the compiled monitor) are cached between runs."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """VEHICLE_CTRL_CACHE if set (the systemd units set it to their CacheDirectory), else the XDG cache."""
    base = os.environ.get("VEHICLE_CTRL_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", str(Path.home() / ".cache")), "vehicle_ctrl"
    )
    return Path(base)
