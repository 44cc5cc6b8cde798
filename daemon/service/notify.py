"""systemd's service notification protocol (``sd_notify``): datagrams of ``KEY=value`` lines on the Unix socket
named by ``NOTIFY_SOCKET``. Without that variable (not started by systemd) every call does nothing.

The daemon sends ``READY=1`` once the cameras are open and the first complete frame set has arrived,
``WATCHDOG=1`` from the processing loop while it makes progress (:meth:`Notifier.alive`, at most twice per
``WatchdogSec``), ``STATUS=...`` with the rate and the drops, and ``STOPPING=1`` when it begins to stop
(DESIGN.md; STYLE.md, "Services").
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)


class Notifier:
    """Notifications to the service manager. ``socket_path`` and ``watchdog_usec`` default to the environment's
    ``NOTIFY_SOCKET`` and ``WATCHDOG_USEC`` (the latter only when ``WATCHDOG_PID`` is unset or this process);
    a path starting with ``@`` is in the abstract namespace."""

    def __init__(self, *, socket_path: str | None = None, watchdog_usec: int | None = None):
        env = os.environ
        self.socket_path = (env.get("NOTIFY_SOCKET") or None) if socket_path is None else socket_path
        if (
            watchdog_usec is None
            and env.get("WATCHDOG_USEC", "").isdigit()
            and env.get("WATCHDOG_PID", str(os.getpid())) == str(os.getpid())
        ):
            watchdog_usec = int(env["WATCHDOG_USEC"])
        self.watchdog_interval_s = watchdog_usec / 1e6 if watchdog_usec else None
        """``WatchdogSec`` of the service, None when the watchdog is off."""
        self._last_alive_s: float | None = None
        self._socket: socket.socket | None = None
        self._warned = False

    @property
    def enabled(self) -> bool:
        return self.socket_path is not None

    def notify(self, **fields: str | int) -> bool:
        """Send ``KEY=value`` lines (``notify(READY=1, STATUS="...")``); False when there is no socket or the
        send failed (logged once: the daemon goes on)."""
        if self.socket_path is None:
            return False
        text = "".join(f"{key}={str(value).replace(chr(10), ' ')}\n" for key, value in fields.items())
        address = "\0" + self.socket_path[1:] if self.socket_path.startswith("@") else self.socket_path
        try:
            if self._socket is None:
                self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._socket.sendto(text.encode(), address)
        except OSError as e:
            if not self._warned:
                log.warning("sd_notify to %s failed: %s", self.socket_path, e)
                self._warned = True
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (and a status line)."""
        return self.notify(READY=1, **({"STATUS": status} if status is not None else {}))

    def status(self, text: str) -> bool:
        """``STATUS=text``: what ``systemctl status`` shows (rate, drops)."""
        return self.notify(STATUS=text)

    def alive(self, *, now_s: float) -> bool:
        """``WATCHDOG=1``, when half the watchdog interval has passed since the last one (``now_s``:
        ``time.monotonic()``). Call it from the loop that makes progress, each time it does; never from a timer."""
        if self.watchdog_interval_s is None:
            return False
        if self._last_alive_s is not None and now_s - self._last_alive_s < self.watchdog_interval_s / 2:
            return False
        self._last_alive_s = now_s
        return self.notify(WATCHDOG=1)

    def stopping(self) -> bool:
        """``STOPPING=1``."""
        return self.notify(STOPPING=1)

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None


def status_line(*, rate_hz: float, dropped_sets: int, lost_cameras: int) -> str:
    """The ``STATUS=`` text: ``200.0 Hz, 3 frame sets dropped, 1 camera lost``."""
    lost = f", {lost_cameras} camera{'s' if lost_cameras != 1 else ''} lost" if lost_cameras else ""
    return f"{rate_hz:.1f} Hz, {dropped_sets} frame set{'s' if dropped_sets != 1 else ''} dropped{lost}"
