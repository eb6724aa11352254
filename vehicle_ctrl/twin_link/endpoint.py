"""ZeroMQ endpoint strings, checked when a config is read rather than when a socket first uses one."""

from __future__ import annotations

import re

_TCP = re.compile(r"^tcp://(\*|\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):(\d{1,5})$")
_PATH = re.compile(r"^(ipc|inproc)://\S+$")


def check_endpoint(endpoint: str, key: str) -> None:
    """Raise ValueError naming `key` unless `endpoint` is tcp://HOST:PORT (1-65535), ipc://PATH or inproc://NAME."""
    match = _TCP.match(endpoint)
    if match and 1 <= int(match.group(2)) <= 65535:
        return
    if not match and _PATH.match(endpoint):
        return
    raise ValueError(
        f"{key}: {endpoint!r} is not a ZeroMQ endpoint: tcp://HOST:PORT (port 1-65535), ipc://PATH or inproc://NAME"
    )


def is_loopback(endpoint: str) -> bool:
    """Whether the endpoint stays on this host: ipc, inproc, or tcp on 127.0.0.0/8, ::1 or localhost."""
    match = _TCP.match(endpoint)
    if not match:
        return True
    host = match.group(1)
    return host in ("localhost", "[::1]") or host.startswith("127.")
