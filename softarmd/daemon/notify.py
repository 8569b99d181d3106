"""systemd notifications (READY, WATCHDOG, STATUS, STOPPING) through sdnotify.

A no-op unless systemd started us with a NOTIFY_SOCKET, so the daemon runs the same anywhere.
"""

from __future__ import annotations

import os

import sdnotify


class Notifier:
    def __init__(self) -> None:
        self.enabled = bool(os.environ.get("NOTIFY_SOCKET"))
        self._n = sdnotify.SystemdNotifier() if self.enabled else None
        self.sent: list[str] = []  # the last few messages, for tests and status

    def _send(self, msg: str) -> None:
        if self._n is not None:
            self._n.notify(msg)
        if len(self.sent) > 32:
            del self.sent[:16]
        self.sent.append(msg)

    def ready(self) -> None:
        self._send("READY=1")

    def watchdog(self) -> None:
        # Sent from the loop thread itself: a stalled loop stops the pings.
        self._send("WATCHDOG=1")

    def status(self, text: str) -> None:
        self._send(f"STATUS={text}")

    def stopping(self) -> None:
        self._send("STOPPING=1")
