"""``mocapd run`` in a subprocess for the end-to-end tests: its sockets on ports the system chooses (read back from
its log), a subscriber that checks every message against the JSON Schemas, and the simulated world it runs, for
the ground truth."""

from __future__ import annotations

import dataclasses
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zmq
from message_support import job_outcome, validate
from zmq_support import LOOPBACK_ANY, subscriber

from mocapd.daemon.stages.model.pose import SegmentModel
from mocapd.daemon.stages.model.subject import calibrate
from mocapd.daemon.wire import messages, token_file
from mocapd.daemon.wire.commands import COMMANDS
from mocapd.sim.world import SimWorld, load_spec

SCENARIO = "walk_speed = 0.4\nframe_buffers = 4\nrender_processes = 2\n"
"""The default simulated world (8 cameras, 1280×1024), its cameras rendering into buffer pools in two worker
processes as ``--sim`` has them, with the walk at 0.4 of its pace: at :data:`RATE_HZ` it moves between frames as
much as at 50 Hz."""
SMALL = SCENARIO + "[rig]\nresolution = [640, 512]\nfocal_px = 600.0\n"
"""The same view at half the resolution: a quarter of the pixels, for the tests that are not about accuracy."""
RATE_HZ = 20.0
"""The trigger rate of the end-to-end tests: well below what this 2-core machine keeps up with when it does nothing
else (bench/bench_daemon.py), so that the tests, which check that no frame is dropped, hold while the test process
(and CI's other work) share the cores."""
SYNC = "[sync]\ndeadline_ms = 500.0\n"
"""The cameras' frames of a pulse come one after another (detection takes one camera at a time), the last about
8 × 3 ms after the pulse on this machine: the deadline leaves room for that."""
_BOUND = re.compile(r"(publish|control) bound to (\S+)")


TOKEN_NAME = "lab-control.secret"
"""The daemons of the tests write their control token into ``tmp/TOKEN_NAME`` (not the default place)."""


def spawn(args: list[str]) -> subprocess.Popen:
    """A mocapd command in a session of its own (this environment, unbuffered), its log on a pipe (text)."""
    return subprocess.Popen(
        args,
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        start_new_session=True,
    )


class DaemonProcess:
    """``mocapd run --sim`` with ``scenario`` (TOML text) and ``extra`` config (TOML text), in ``tmp``, which is
    also the folder its control token (:attr:`token_path`) and the calibrations it is asked for go into; its
    ``publish`` and ``control`` sockets bound there (by default on loopback ports the system chooses). The log
    goes to :attr:`log_lines`; :attr:`endpoints` has the bound sockets once :meth:`start` returns."""

    def __init__(
        self,
        tmp: Path,
        *,
        scenario: str = SCENARIO,
        extra: str = SYNC,
        rate_hz: float = RATE_HZ,
        trigger: str | None = None,
        publish: str = LOOPBACK_ANY,
        control: str = LOOPBACK_ANY,
    ):
        self.scenario_path = tmp / "scenario.toml"
        self.scenario_path.write_text(scenario)
        self.config_path = tmp / "mocapd.toml"
        self.token_path = tmp / TOKEN_NAME
        self.config_path.write_text(
            f'[publish]\nendpoint = "{publish}"\n[control]\nendpoint = "{control}"\n'
            f'token_file = "{self.token_path}"\n'
            f'[capture]\nsim = "{self.scenario_path}"\ncalibrations = "{tmp}"\n'
            + (f'trigger = "{trigger}"\n' if trigger else "")
            + extra
        )
        self.args = [
            sys.executable,
            "-m",
            "mocapd.daemon.cli.main",
            "run",
            "--sim",
            "--config",
            str(self.config_path),
            "--rate-hz",
            str(rate_hz),
        ]
        self.endpoints: dict[str, str] = {}
        self.log_lines: list[str] = []
        self._lines: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.process: subprocess.Popen | None = None

    def world(self) -> SimWorld:
        """The world the daemon simulates (same spec, same seed: the same truth; it renders nothing here)."""
        return SimWorld(dataclasses.replace(load_spec(self.scenario_path), render_processes=0))

    def start(self, *, timeout_s: float = 60.0) -> DaemonProcess:
        self.process = spawn(self.args)
        threading.Thread(target=self._read, daemon=True).start()
        deadline = time.monotonic() + timeout_s
        token = False  # written once the sockets are bound
        while len(self.endpoints) < 2 or not token:
            try:
                line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise TimeoutError(
                    f"mocapd did not bind its sockets and write its token within {timeout_s} s:\n" + self.log()
                ) from None
            if self.process.poll() is not None:
                raise RuntimeError(f"mocapd exited with {self.process.returncode}:\n" + self.log())
            if m := _BOUND.search(line):
                self.endpoints[m.group(1)] = m.group(2)
            token = token or "control token in " in line
        return self

    def _read(self) -> None:
        for line in self.process.stderr:
            self.log_lines.append(line)
            self._lines.put(line)

    def log(self) -> str:
        return "".join(self.log_lines[-60:])

    def request(
        self,
        ctx: zmq.Context,
        cmd: str,
        args: dict | None = None,
        *,
        token: str | bool | None = True,
        timeout_s: float = 30.0,
    ) -> messages.Reply:
        """One control request, and its reply. It carries ``token``: by default (True) the daemon's when ``cmd``
        acts, read from its token file as mocapctl does; None: no token."""
        if token is True:
            token = token_file.read(self.token_path) if COMMANDS[cmd].act else None
        with ctx.socket(zmq.REQ) as req:
            req.setsockopt(zmq.LINGER, 0)
            req.connect(self.endpoints["control"])
            req.send(messages.request(cmd, args, token=token))
            if not req.poll(int(timeout_s * 1000)):
                raise TimeoutError(f"no reply to {cmd} within {timeout_s} s:\n" + self.log())
            return messages.parse_reply(req.recv())

    def job(self, ctx: zmq.Context, cmd: str, args: dict | None = None, *, timeout_s: float = 60.0) -> dict:
        """Start the job of command ``cmd`` and wait for it to end (:func:`~message_support.job_outcome`): the job
        as it ended."""
        return job_outcome(lambda c, a: self.request(ctx, c, a), self.request(ctx, cmd, args), timeout_s=timeout_s)

    def stop(self, sig: int = signal.SIGTERM, *, group: bool = False, timeout_s: float = 30.0) -> int:
        """Send ``sig`` to the daemon (``group``: to all its processes, as Ctrl-C at a terminal does; the daemon
        runs in a session of its own) and wait for its exit code."""
        if self.process.poll() is None:
            if group:
                os.killpg(self.process.pid, sig)
            else:
                self.process.send_signal(sig)
        try:
            return self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            raise AssertionError(f"mocapd did not stop within {timeout_s} s on signal {sig}:\n" + self.log())

    def __enter__(self) -> DaemonProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait()


def keep_frame_sets(runtime) -> list:
    """The frame sets ``runtime`` (a :class:`~mocapd.daemon.service.runtime.Runtime`) submits to its processing worker
    from now on: the list grows as they go."""
    kept = []
    submit = runtime.processor.submit

    def keep(frame_set, *args, **kwargs):
        kept.append(frame_set)
        return submit(frame_set, *args, **kwargs)

    runtime.processor.submit = keep
    return kept


def collect(ctx: zmq.Context, endpoint: str, *, until, timeout_s: float) -> dict[bytes, list[dict]]:
    """Subscribe to every topic and keep each message (checked against its schema) until ``until(got)`` is true."""
    got: dict[bytes, list[dict]] = {t: [] for t in messages.TOPICS}
    sub = subscriber(ctx, endpoint, RCVHWM=0)  # the checks are slower than the stream: queue it all
    deadline = time.monotonic() + timeout_s
    try:
        while not until(got):
            if time.monotonic() > deadline:
                counts = {t.decode(): len(v) for t, v in got.items()}
                raise TimeoutError(f"not done within {timeout_s} s: {counts}")
            if not sub.poll(200):
                continue
            topic, message = messages.parse(sub.recv_multipart())
            validate(topic.decode(), message)
            got[topic].append(message)
    finally:
        sub.close()
    return got


def model_truth(world: SimWorld) -> SegmentModel:
    """The segment model a perfect measurement would give: the subject calibrated from the true markers of the
    static pose, to be applied to the true markers the subject wears. (The world's own :attr:`Truth.poses` are the
    anatomical frames of the real trial's landmarks, frame by frame; the pelvis and feet landmarks of a real trial
    are not rigid, so that no rigid model follows them to better than about 0.7° and 1.2–1.7°.)"""
    static_s = world.spec.static_s
    static = np.stack([world.truth(t).markers_mm for t in np.linspace(0.2 * static_s, 0.8 * static_s, 20)])
    return SegmentModel(world.markerset, calibrate(world.markerset, static))


def pose_errors(world: SimWorld, poses: list[dict], *, exposure_us: float) -> tuple[np.ndarray, np.ndarray]:
    """Per tracked segment in every pose message after the blend from standing into walking: the orientation error
    (deg) and origin error (mm) against :func:`model_truth` at mid-exposure of the frame's pulse."""
    model = model_truth(world)
    worn = np.array([name not in world.spec.remove_after_static for name in world.markerset.names])
    angles, origins = [], []
    for message in poses:
        t_s = message["t_board_us"] / 1e6 + exposure_us / 2e6
        if t_s < world.spec.static_s + world.spec.blend_s:
            continue
        true = model.process(np.where(worn[:, None], world.truth(t_s).markers_mm, np.nan)[None]).segments
        for seg in message["segments"]:
            if not seg["tracked"]:
                continue
            fit = true[seg["name"]].pose
            dR = np.array(seg["R"]) @ fit.R[0].T
            angles.append(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
            origins.append(np.linalg.norm(np.array(seg["origin_mm"]) - fit.O[0]))
    return np.array(angles), np.array(origins)
