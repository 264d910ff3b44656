"""sd_notify without libsystemd: datagrams to ``$NOTIFY_SOCKET`` (READY, STATUS, WATCHDOG, …).

Outside systemd (no ``$NOTIFY_SOCKET``) every call is a no-op that returns False. A send
never raises and never blocks (a full socket queue is a failed send): the notifications
are advisory and must not disturb the cycle.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


def _address(value: str) -> str | None:
    """The socket address of a ``$NOTIFY_SOCKET`` value: a path, or '@name' (abstract)."""
    if value.startswith("/"):
        return value
    if value.startswith("@") and len(value) > 1:
        return "\0" + value[1:]
    return None  # e.g. systemd's "vsock:" form: not supported here


def watchdog_interval_s(environ: Mapping[str, str] | None = None) -> float | None:
    """systemd's watchdog interval in s (``$WATCHDOG_USEC``), or ``None`` if not for us.

    ``None`` when unset, invalid, or when ``$WATCHDOG_PID`` names another process. Send
    ``WATCHDOG=1`` at least every half of it.
    """
    env = os.environ if environ is None else environ
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 1e6 if value > 0 else None


class Notifier:
    """One datagram socket to systemd's notify socket, made once, non-blocking.

    ``enabled`` is False (and every send a no-op returning False) when ``$NOTIFY_SOCKET``
    is unset or not a supported form. ``watchdog_interval_s`` is read at construction.
    """

    __slots__ = ("_sock", "address", "enabled", "watchdog_interval_s")

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        value = env.get("NOTIFY_SOCKET", "")
        self.address = _address(value) if value else None
        self.watchdog_interval_s = watchdog_interval_s(env)
        self._sock: socket.socket | None = None
        if self.address is not None:
            try:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                sock.setblocking(False)
                self._sock = sock
            except OSError:
                self._sock = None
        self.enabled = self._sock is not None

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram; True if it was sent."""
        sock = self._sock
        if sock is None or self.address is None or not assignments:
            return False
        try:
            sock.sendto("\n".join(assignments).encode(), self.address)
        except OSError:  # no listener, queue full, socket gone: advisory, so not fatal
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """READY=1 (with a STATUS= line if given): the service is up."""
        if status is None:
            return self.notify("READY=1")
        return self.notify("READY=1", "STATUS=" + _one_line(status))

    def status(self, text: str) -> bool:
        """STATUS=text: the one-line state ``systemctl status`` shows."""
        return self.notify("STATUS=" + _one_line(text))

    def watchdog(self) -> bool:
        """WATCHDOG=1: the service is healthy (send only while it is)."""
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """STOPPING=1: the service is shutting down."""
        if status is None:
            return self.notify("STOPPING=1")
        return self.notify("STOPPING=1", "STATUS=" + _one_line(status))

    def close(self) -> None:
        sock, self._sock = self._sock, None
        self.enabled = False
        if sock is not None:
            sock.close()

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _one_line(text: str) -> str:
    return " ".join(text.splitlines())
