"""systemd readiness and watchdog notifications (``sd_notify``), without a dependency.

Under systemd with ``Type=notify`` the service manager passes a datagram socket in
``$NOTIFY_SOCKET``; the service sends ``READY=1`` once it serves, ``WATCHDOG=1`` at least every
``WatchdogSec`` (``$WATCHDOG_USEC``), ``STATUS=...`` for ``systemctl status`` and ``STOPPING=1``
on shutdown. Outside systemd every call is a no-op.
"""

from __future__ import annotations

import os
import socket

__all__ = ["Notifier"]


class Notifier:
    """Sends sd_notify messages when ``$NOTIFY_SOCKET`` is set (else does nothing)."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "")
        self._addr = ("\0" + addr[1:]) if addr.startswith("@") else addr
        usec = env.get("WATCHDOG_USEC", "")
        self.watchdog_s: float | None = int(usec) / 1e6 if usec.isdigit() and int(usec) > 0 else None
        self._sock: socket.socket | None = None
        if self._addr:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)

    @property
    def enabled(self) -> bool:
        """True when running under a service manager that listens."""
        return self._sock is not None

    def send(self, *fields: str) -> None:
        """Send ``fields`` (e.g. ``"READY=1"``); errors are swallowed only when the manager went away."""
        if self._sock is None:
            return
        try:
            self._sock.sendto("\n".join(fields).encode(), self._addr)
        except (ConnectionRefusedError, FileNotFoundError):
            pass  # the manager is gone (shutdown); nothing to tell

    def ready(self, status: str = "") -> None:
        self.send("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> None:
        self.send("WATCHDOG=1")

    def status(self, text: str) -> None:
        self.send(f"STATUS={text}")

    def stopping(self) -> None:
        self.send("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
