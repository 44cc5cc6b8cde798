"""``mocapd node`` in a subprocess for the end-to-end tests of camera nodes, and the central daemon's config that
names its cameras (docs/nodes.md)."""

from __future__ import annotations

import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from daemon_support import SMALL, spawn

from mocapd.daemon.io.record.session import SessionReader

NODE_SCENARIO = SMALL.replace("render_processes = 2", "render_processes = 1")
"""The tests' small world (daemon_support.SMALL) rendered by one worker process per node and the central daemon:
three nodes and a daemon are already four processes rendering on two cores."""
_CLOCK = re.compile(
    r"the node's clock is CLOCK_MONOTONIC ([+-]\d+) ns and ([+-][\d.e+-]+) ppm from CLOCK_MONOTONIC (\d+)"
)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now (the system's choice)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def central_extra(
    nodes: Mapping[str, Sequence[tuple[str, str]]], *, endpoint: str, cable: str, secure: str = ""
) -> str:
    """The central daemon's config, after ``[capture]``'s own keys (daemon_support.DaemonProcess's ``extra``): the
    simulated cable ``cable``, each node's cameras (``nodes``: node name → (the central id, the node's id)) as
    ``node://`` cameras, the nodes' socket at ``endpoint`` with the keys ``secure`` gives (TOML text: CURVE...), and a
    deadline for the simulator."""
    text = f'sim_cable = "{cable}"\n'
    for name, cameras in nodes.items():
        for central_id, node_id in cameras:
            text += f'[[capture.cameras]]\nid = "{central_id}"\nurl = "node://{name}/{node_id}"\n'
    return text + f'[nodes]\nendpoint = "{endpoint}"\n{secure}[sync]\ndeadline_ms = 500.0\n'


class NodeProcess:
    """``mocapd node`` named ``name`` serving ``cameras`` ((the node's id, the sim camera's id)) of the world in
    ``scenario`` (a file), wired by ``cable``, sending to ``endpoint``; ``args`` added to its command line
    (``--clock-offset-ms``...). Its log is in :attr:`log_lines`."""

    def __init__(
        self,
        tmp: Path,
        name: str,
        cameras: Sequence[tuple[str, str]],
        *,
        endpoint: str,
        cable: str,
        scenario: Path,
        rate_hz: float,
        extra: str = "",
        args: Sequence[str] = (),
    ):
        self.name = name
        self.config_path = tmp / f"node-{name}.toml"
        text = f'name = "{name}"\n[central]\nendpoint = "{endpoint}"\n{extra}'
        text += f'[capture]\nsim = "{scenario}"\nsim_cable = "{cable}"\nrate_hz = {rate_hz}\n'
        for node_id, sim_id in cameras:
            text += f'[[capture.cameras]]\nid = "{node_id}"\nurl = "sim://{sim_id}"\n'
        self.config_path.write_text(text)
        self.args = [sys.executable, "-m", "mocapd.daemon.cli.main", "node", "--config", str(self.config_path), *args]
        self.log_lines: list[str] = []
        self._lines: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.process: subprocess.Popen | None = None

    def start(self) -> NodeProcess:
        self.log_lines, self._lines = [], queue.SimpleQueue()  # (a restarted node's log is its own)
        self.process = spawn(self.args)
        threading.Thread(target=self._read, args=(self.process,), daemon=True).start()
        return self

    def _read(self, process: subprocess.Popen) -> None:
        for line in process.stderr:
            self.log_lines.append(line)
            self._lines.put(line)

    def wait_for(self, text: str, *, timeout_s: float) -> float:
        """Wait for a log line holding ``text``; the time (``time.monotonic``) it was read."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise TimeoutError(f"node {self.name}: no {text!r} within {timeout_s} s:\n{self.log()}") from None
            if text in line:
                return time.monotonic()

    def clock(self) -> tuple[int, float, int]:
        """The node's clock as it logged it: its offset (ns) and drift (ppm) from CLOCK_MONOTONIC at its origin
        (ns)."""
        for line in self.log_lines:
            if m := _CLOCK.search(line):
                return int(m.group(1)), float(m.group(2)), int(m.group(3))
        raise AssertionError(f"node {self.name} logged no clock:\n{self.log()}")

    def log(self) -> str:
        return "".join(self.log_lines[-40:])

    def stop(self, *, timeout_s: float = 20.0) -> int:
        if self.process.poll() is None:
            self.process.terminate()
        try:
            return self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            raise AssertionError(f"node {self.name} did not stop within {timeout_s} s:\n{self.log()}") from None

    def kill(self) -> None:
        """SIGKILL to the node and its render workers (its process group)."""
        os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait(10)

    def __enter__(self) -> NodeProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        if self.process is not None and self.process.poll() is None:
            self.kill()


def pulses_kept(reader: SessionReader) -> dict[str, int]:
    """Check that no recorded frame set mixes pulses: each camera's frames keep their distance to the pulses'
    index (anew where its node started again); each camera's last frame id."""
    distance: dict[str, int] = {}
    last_frame: dict[str, int] = {}
    for fs, _ in reader.frame_sets():
        for c in fs.centroids:
            if c is None:
                continue
            if c.frame_id < last_frame.get(c.camera_id, -1):  # its node started again: its frames count anew
                distance.pop(c.camera_id)
            last_frame[c.camera_id] = c.frame_id
            assert distance.setdefault(c.camera_id, fs.index - c.frame_id) == fs.index - c.frame_id, (fs.index, c)
    return last_frame
