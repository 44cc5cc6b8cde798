"""A bridge (``mocapd qtm-rt``, ``mocapd lsl``) in a subprocess beside a :class:`~daemon_support.DaemonProcess`,
reading the daemon's config and publishing endpoint, ready once its log says so, and a record of the daemon's own
``pose`` and ``markers`` messages by frame, to compare what a bridge's clients receive with."""

from __future__ import annotations

import os
import queue
import re
import subprocess
import sys
import threading
import time

from daemon_support import RATE_HZ, DaemonProcess

from mocapd.daemon.client import Markers, Pose, Subscriber


class BridgeProcess:
    """``mocapd COMMAND`` for ``daemon``, with ``args``; :meth:`start` waits for a log line matching ``ready``
    (its match in :attr:`ready`)."""

    def __init__(self, command: str, daemon: DaemonProcess, *args: str, ready: str, env: dict | None = None):
        self.args = [
            sys.executable, "-m", "mocapd.daemon.cli.main", command, "--config", str(daemon.config_path),
            "--publish", daemon.endpoints["publish"], "--rate-hz", str(RATE_HZ), *args,
        ]  # fmt: skip
        self.pattern = re.compile(ready)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.log_lines: list[str] = []
        self._lines: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.process: subprocess.Popen | None = None
        self.ready: re.Match | None = None

    def start(self, *, timeout_s: float = 30.0) -> BridgeProcess:
        self.process = subprocess.Popen(
            self.args, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=self.env
        )
        threading.Thread(target=self._read, daemon=True).start()
        self.ready = self.wait_for(self.pattern, timeout_s=timeout_s)
        return self

    def wait_for(self, pattern: str | re.Pattern, *, timeout_s: float = 30.0) -> re.Match:
        """The match of ``pattern`` in the next log line that has it (lines already read by an earlier wait are
        not looked at again)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._lines.get(timeout=min(0.5, max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                if self.process.poll() is not None or time.monotonic() > deadline:
                    raise TimeoutError(f"{self.args[3]}: no {pattern} within {timeout_s} s:\n{self.log()}") from None
                continue
            if m := re.search(pattern, line):
                return m

    def _read(self) -> None:
        for line in self.process.stderr:
            self.log_lines.append(line)
            self._lines.put(line)

    def log(self) -> str:
        return "".join(self.log_lines[-40:])

    def stop(self, *, timeout_s: float = 10.0) -> int:
        self.process.terminate()
        return self.process.wait(timeout_s)

    def __enter__(self) -> BridgeProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait()


class Recorder:
    """The daemon's ``pose`` and ``markers`` messages by frame (:attr:`poses`, :attr:`markers`), and the latest
    ``description``, received in a thread from :meth:`start` to :meth:`stop`."""

    def __init__(self, endpoint: str):
        self.endpoint = endpoint
        self.poses: dict[int, Pose] = {}
        self.markers: dict[int, Markers] = {}
        self.description = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Recorder:
        self._thread.start()
        return self

    def _run(self) -> None:
        with Subscriber(self.endpoint, ("pose", "markers", "description"), rcvhwm=0) as sub:
            while not self._stop.is_set():
                m = sub.receive(0.1)
                if isinstance(m, Pose):
                    self.poses[m.frame] = m
                elif isinstance(m, Markers):
                    self.markers[m.frame] = m
                elif m is not None:
                    self.description = m

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
