"""Build the SUMO network from the sources in vehicle_ctrl/world/net/ with netconvert, reproducibly.

The built file is cached under a name derived from the sources' digest, so
any change to a source file rebuilds it, and the same sources always give
the same network. `python -m vehicle_ctrl.world.network` builds it by hand.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

from ..cache import cache_dir

NET_DIR = Path(__file__).resolve().parent / "net"
SOURCES = ("intersection.nod.xml", "intersection.edg.xml", "intersection.con.xml", "intersection.tll.xml")
NETCONVERT_OPTIONS = (
    "--no-turnarounds",
    "true",
    "--offset.disable-normalization",
    "true",  # keep the intersection frame: origin at the junction centre
    "--junctions.corner-detail",
    "0",  # straight corner cuts from (11.25, 25) to (25, 11.25)
    "--no-warnings",
    "true",
)


class NetworkBuildError(RuntimeError):
    pass


def _netconvert() -> str:
    found = shutil.which(
        "netconvert", path=os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    )
    if found:
        return found
    try:
        import sumo  # eclipse-sumo ships the binaries

        candidate = Path(sumo.SUMO_HOME) / "bin" / "netconvert"
        if candidate.exists():
            return str(candidate)
    except ImportError:
        pass
    raise NetworkBuildError("netconvert not found: install eclipse-sumo (pip install eclipse-sumo)")


def sources_digest() -> str:
    h = hashlib.sha256()
    for name in SOURCES:
        h.update((NET_DIR / name).read_bytes())
    h.update(" ".join(NETCONVERT_OPTIONS).encode())
    return h.hexdigest()[:12]


def build_network(out: Path | None = None) -> Path:
    """Run netconvert on the sources; returns the .net.xml path."""
    out = out or cache_dir() / f"intersection-{sources_digest()}.net.xml"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".tmp{os.getpid()}.xml")
    cmd = [
        _netconvert(),
        "--node-files",
        str(NET_DIR / SOURCES[0]),
        "--edge-files",
        str(NET_DIR / SOURCES[1]),
        "--connection-files",
        str(NET_DIR / SOURCES[2]),
        "--tllogic-files",
        str(NET_DIR / SOURCES[3]),
        *NETCONVERT_OPTIONS,
        "--output-file",
        str(tmp),
    ]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        raise NetworkBuildError(f"netconvert failed ({result.returncode}): {result.stderr.strip()}")
    tmp.replace(out)  # atomic: parallel workers never read a half-written network
    return out


def network_file() -> Path:
    """The built network for the current sources, building it on first use."""
    path = cache_dir() / f"intersection-{sources_digest()}.net.xml"
    return path if path.exists() else build_network(path)


if __name__ == "__main__":
    print(build_network())
