"""systemd notification (sd_notify(3)): READY, WATCHDOG, STATUS, EXTEND_TIMEOUT_USEC, STOPPING over the AF_UNIX datagram
socket.

A dozen lines of socket code rather than a dependency: `sdnotify` (0.3.2,
unmaintained since 2017) swallows every error, and systemd-python needs
libsystemd headers at install time. Abstract-namespace sockets ('@...') are
supported. Without NOTIFY_SOCKET (not under systemd) every call is a no-op.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "")
        self.address = "\0" + addr[1:] if addr.startswith("@") else addr
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        enabled = usec.isdigit() and (not pid or pid == str(os.getpid()))
        # Ping at half the timeout (sd_watchdog_enabled(3))
        self.watchdog_interval = int(usec) / 2e6 if enabled else None
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) if self.address else None
        self.errors = 0

    def notify(self, message: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto(message.encode(), self.address)
            return True
        except OSError:
            self.errors += 1
            return False

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def extend_timeout(self, seconds: float, status: str) -> bool:
        """Ask for more start-up time (EXTEND_TIMEOUT_USEC): for a one-time build the start timeout does not cover."""
        return self.notify(f"EXTEND_TIMEOUT_USEC={int(seconds * 1e6)}\nSTATUS={status}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
