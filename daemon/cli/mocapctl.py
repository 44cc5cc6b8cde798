"""``mocapctl``: the command-line client of a running mocapd (docs/protocol.md).

- ``mocapctl status`` (and one subcommand per control command: ``description``, ``calibrate-subject``,
  ``load-subject PATH``, ``load-calibration PATH``, ``calibrate-wand``, ``record-start``, ``record-stop``,
  ``job ID``, ``cancel ID``, ``shutdown``) sends the request and prints the result as JSON. The commands that start
  a job in the daemon (``calibrate-subject``, ``load-subject``, ``load-calibration``, ``calibrate-wand``) wait for
  it, asking the daemon how it goes every :data:`JOB_POLL_S`, and print its result (or its error, on stderr); with
  ``--no-wait`` they print the job as started and return. Ctrl-C while waiting leaves the job running in the
  daemon, and says how to cancel it.
- ``mocapctl tail pose`` prints every message of a topic as one JSON line (and, on stderr, each gap in the frame
  numbers of ``pose`` or ``markers``: the messages this subscriber lost, which the daemon cannot count).
- ``mocapctl watch`` is a live view of segments, joint angles, rate, drops and latency, redrawn in place, with the
  poses missed here. ``mocapctl status --listen-s 2`` adds what a subscriber received and missed in 2 s.
- ``mocapctl calibrate wand --seconds 60`` calibrates the rig live: the daemon captures the wand (and the L-frame)
  while this shows each camera's samples and image coverage (redrawn in place on a terminal, a plain line a second
  otherwise), then solves, and this prints the solve's summary and that the daemon loaded the calibration.

The endpoints are the defaults of the daemon's configuration, those of ``--config FILE``, or ``--control`` /
``--publish``. For a daemon that uses CURVE, ``--curve-server-key`` names the server's public key file and
``--curve-key`` the client's secret key file.

The commands that act on the daemon (all but ``status``, ``description``, ``job``, ``tail`` and ``watch``) send
the daemon's control token (docs/protocol.md, "Authorisation"), read from the first of: ``--token-file PATH``; the
``control.token_file`` of ``--config FILE``, if it sets one; ``$MOCAPD_TOKEN_FILE``; the default, the first that
exists of ``$XDG_RUNTIME_DIR/mocapd-control.token`` (or without that variable ``/tmp/mocapd-control-<uid>.token``: a
daemon run by hand by the same user) and ``/run/mocapd/control.token`` (the systemd service's: readable by the
``mocapd`` group).

Exit codes: 0 success, 1 the daemon answered with an error, or the job failed, timed out or was cancelled (or a
message was malformed), 2 bad command-line usage, 3 no answer within ``--timeout-s``, 130 interrupted (Ctrl-C)
while waiting for a job (it goes on in the daemon).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

import zmq
import zmq.auth

from mocapd.daemon.core import config
from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.service.control import COMMANDS, JOB_COMMANDS
from mocapd.daemon.wire import messages, token_file

EXIT_ERROR, EXIT_USAGE, EXIT_TIMEOUT, EXIT_INTERRUPTED = 1, 2, 3, 130
TOKEN_FILE_ENV = "MOCAPD_TOKEN_FILE"
"""The environment variable that names the token file (after ``--token-file`` and ``--config``)."""
TERMINAL = ("done", "failed")
"""The phases of a live calibration that end it."""
STATUS_POLL_S = 1.0
"""``calibrate wand`` asks for the status this often, whose ``calibration`` has the outcome even if the published
message was missed (a subscriber that joined late, or a full queue)."""
JOB_POLL_S = 0.2
"""A command that waits for its job asks the daemon for it (``job``) this often."""
PLAIN_EVERY_S = 1.0
"""``calibrate wand`` writes a plain progress line this often when its output is not a terminal."""
CLEAR = "\x1b[H\x1b[2J"
"""Cursor home and clear screen: each view of ``watch`` is drawn over the last."""
REDRAW_S = 0.1
RATE_WINDOW = 200
"""``watch`` measures the rate of poses over this many of the latest."""


class NoAnswer(MocapError):
    """The daemon did not answer in time."""


# --- sockets ------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Connection:
    """Where the daemon is, the CURVE keys to reach it (None: plain), and where its control token may be (the
    first of ``token_files`` that exists)."""

    control: str
    publish: str
    timeout_s: float
    server_key: bytes | None = None
    client_keys: tuple[bytes, bytes] | None = None
    token_files: tuple[Path, ...] = dataclasses.field(default_factory=token_file.default_paths)

    @property
    def token_file(self) -> Path:
        """The first of :attr:`token_files` that exists (else the first)."""
        return next((p for p in self.token_files if p.exists()), self.token_files[0])

    def token(self, cmd: str) -> str:
        """The control token, which ``cmd`` needs; MocapError naming where it was looked for when it cannot be
        read."""
        try:
            return token_file.read(self.token_file)
        except MocapError as e:
            tried = f" (looked for {', '.join(map(str, self.token_files))})" if len(self.token_files) > 1 else ""
            raise MocapError(
                f"{cmd} needs the daemon's control token: {e}{tried}; is mocapd running, and may you "
                f"read it (the mocapd group)? Or give --token-file, or ${TOKEN_FILE_ENV}"
            ) from e

    def socket(self, ctx: zmq.Context, kind: int) -> zmq.Socket:
        s = ctx.socket(kind)
        s.setsockopt(zmq.LINGER, 0)
        if self.server_key is not None:
            s.curve_serverkey = self.server_key
            s.curve_publickey, s.curve_secretkey = self.client_keys
        return s


def call(conn: Connection, ctx: zmq.Context, cmd: str, args: dict[str, Any]) -> messages.Reply:
    """Send one control request (with the token, for a command that acts) and wait for its reply (NoAnswer after
    ``conn.timeout_s``)."""
    token = conn.token(cmd) if COMMANDS[cmd].act else None
    with conn.socket(ctx, zmq.REQ) as s:
        s.connect(conn.control)
        s.send(messages.request(cmd, args, token=token))
        if not s.poll(int(conn.timeout_s * 1000)):
            raise NoAnswer(f"no reply from {conn.control} within {conn.timeout_s} s (is mocapd running?)")
        return messages.parse_reply(s.recv())


def refusal(conn: Connection, reply: messages.Reply) -> str:
    """The error of ``reply`` as mocapctl says it: its code and message, and for ``unauthorized`` which token file
    the token sent came from."""
    sent = f" (mocapctl sent the token of {conn.token_file})" if reply.code == "unauthorized" else ""
    return f"{reply.code}: {reply.message}{sent}"


def wait_job(conn: Connection, ctx: zmq.Context, job: dict[str, Any], *, command: str) -> dict[str, Any] | None:
    """Wait for the daemon's ``job`` (a job object, as a command answered it) to end, asking for it every
    :data:`JOB_POLL_S` (each request waits ``conn.timeout_s`` at most: NoAnswer); the job as it ended. None when
    interrupted (Ctrl-C), having said on stderr that the job goes on and how to cancel it."""
    job_id = job["id"]
    try:  # (from the line that says Ctrl-C may be pressed on)
        print(
            f"mocapctl {command}: job {job_id} started; waiting for it to end (Ctrl-C leaves it running)",
            file=sys.stderr,
            flush=True,
        )
        while job["state"] == "running":
            time.sleep(JOB_POLL_S)
            reply = call(conn, ctx, "job", {"id": job_id})
            if not reply.ok:
                raise MocapError(f"job {job_id}: {refusal(conn, reply)}")
            job = reply.result["job"]
    except KeyboardInterrupt:
        print(
            f"\nmocapctl {command}: interrupted; job {job_id} goes on in the daemon (mocapctl job {job_id} shows "
            f"it, mocapctl cancel {job_id} stops it)",
            file=sys.stderr,
            flush=True,
        )
        return None
    return job


def subscribe(conn: Connection, ctx: zmq.Context, topics: Sequence[bytes]) -> Iterator[tuple[bytes, dict, int]]:
    """Yield ``(topic, message, t_receive_ns)`` of the given topics, forever."""
    with conn.socket(ctx, zmq.SUB) as s:
        for topic in topics:
            s.setsockopt(zmq.SUBSCRIBE, topic)
        s.connect(conn.publish)
        while True:
            frames = s.recv_multipart()
            t_receive_ns = time.monotonic_ns()
            topic, message = messages.parse(frames)
            yield topic, message, t_receive_ns


# --- gaps: what this subscriber lost -------------------------------------------------------------------------------


@dataclasses.dataclass
class FrameGaps:
    """The frame numbers of one topic (``pose`` or ``markers``) as this subscriber received them. The daemon numbers
    its frame sets from 0 without a gap, so a number further on than the next means the ones between never arrived
    here: dropped in the daemon (its ``processing`` stage's ``dropped`` and ``errors``, which it counts) or by
    ZeroMQ for this subscriber alone, when it fell ``publish.send_hwm`` messages behind (which only the subscriber
    can count: the daemon's ``publish.dropped`` does not see it, docs/protocol.md). A lower number is a new run of
    the daemon (counted in ``restarts``; not a gap)."""

    received: int = 0
    missed: int = 0
    """Frames never received between two that were."""
    gaps: int = 0
    """Runs of missed frames."""
    restarts: int = 0
    last: int | None = None

    def see(self, frame: int) -> int:
        """Count ``frame``; the frames missed just before it (0 when none)."""
        missed = frame - self.last - 1 if self.last is not None and frame > self.last + 1 else 0
        if self.last is not None and frame <= self.last:
            self.restarts += 1
        self.received += 1
        self.missed += missed
        self.gaps += missed > 0
        self.last = frame
        return missed

    def summary(self) -> dict[str, int]:
        return {"received": self.received, "missed": self.missed, "gaps": self.gaps, "restarts": self.restarts}

    def line(self, topic: str) -> str:
        return f"{topic}: {self.received} received here, {self.missed} missed in {self.gaps} gaps" + (
            f", {self.restarts} restarts of the frame numbers" if self.restarts else ""
        )


# --- the watch view -----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class WatchState:
    """What ``watch`` shows: the latest message of each topic, and what the client measured of the poses."""

    pose: dict | None = None
    status: dict | None = None
    description: dict | None = None
    poses: int = 0
    arrivals_ns: deque = dataclasses.field(default_factory=lambda: deque(maxlen=RATE_WINDOW))
    latency_ns: int | None = None
    """Frames complete → received here, for the latest pose (the daemon's and the client's clocks are one)."""
    gaps: FrameGaps = dataclasses.field(default_factory=FrameGaps)
    """Poses that never arrived here (gaps in ``frame``)."""

    @property
    def missed(self) -> int:
        return self.gaps.missed

    def update(self, topic: bytes, message: dict, *, t_receive_ns: int) -> None:
        if topic == messages.POSE:
            self.gaps.see(message["frame"])
            self.pose = message
            self.poses += 1
            self.arrivals_ns.append(t_receive_ns)
            self.latency_ns = t_receive_ns - message["t_complete_ns"]
        elif topic == messages.STATUS:
            self.status = message
        elif topic == messages.DESCRIPTION:
            self.description = message

    @property
    def rate_hz(self) -> float | None:
        a = self.arrivals_ns
        return None if len(a) < 2 or a[-1] == a[0] else (len(a) - 1) / ((a[-1] - a[0]) / 1e9)


def _f(x: float | None, fmt: str = "8.1f") -> str:
    return format(x, fmt) if x is not None else format("-", ">" + fmt.split(".")[0].lstrip("0"))


def render(state: WatchState, *, endpoint: str) -> str:
    """The ``watch`` view of ``state`` as text (a pure function of it)."""
    lines = [f"mocapd watch  {endpoint}"]
    pose, status = state.pose, state.status
    if pose is None:
        lines.append("waiting for poses ...")
    else:
        rate = state.rate_hz
        daemon_rate = status["rate_hz"] if status else None
        latency = None if state.latency_ns is None else state.latency_ns / 1e6
        trigger = "-" if pose["trigger_index"] is None else f"{pose['run']}:{pose['trigger_index']}"
        lines += [
            f"{pose['mode']}  recording {'yes' if pose['recording'] else 'no'}  frame {pose['frame']}  "
            f"trigger {trigger}",
            f"rate {_f(rate, '.1f')} Hz here, {_f(daemon_rate, '.1f')} Hz in mocapd  latency {_f(latency, '.2f')} ms "
            f"(frames complete to here)",
            f"missed here {state.gaps.missed} poses in {state.gaps.gaps} gaps of {state.gaps.received} received"
            + (f", mocapd dropped {_daemon_dropped(status)} frame sets" if status else ""),
        ]
        if status is not None:
            lat = status["latency_ms"]
            lines.append(
                f"mocapd latency p50 {_f(lat['p50'], '.2f')}  p99 {_f(lat['p99'], '.2f')}  "
                f"max {_f(lat['max'], '.2f')} ms"
            )
        cams = status["cameras"] if status else {}
        lines.append(
            "cameras  "
            + "  ".join(
                f"{cid} {'lost' if not cams.get(cid, {}).get('connected', True) else 'ok'} "
                f"dropped {c['dropped']} out-of-sync {c['out_of_sync']}"
                for cid, c in pose["cameras"].items()
            )
        )
        lines += [
            "",
            f"{'segment':<10} {'tracked':>7} {'x mm':>8} {'y mm':>8} {'z mm':>8} {'resid mm':>8} {'markers':>7}",
        ]
        for seg in pose["segments"]:
            o = seg["origin_mm"] or [None] * 3
            lines.append(
                f"{seg['name']:<10} {'yes' if seg['tracked'] else 'no':>7} {_f(o[0])} {_f(o[1])} "
                f"{_f(o[2])} {_f(seg['residual_mm'], '8.2f')} {seg['markers_used']:>7}"
            )
        order = state.description["angle_order"] if state.description else list(messages.ANGLE_ORDER)
        lines += ["", f"{'joint (deg)':<10} " + " ".join(f"{name:>9}" for name in order)]
        for joint, angles in pose["joint_angles_deg"].items():
            lines.append(f"{joint:<10} " + " ".join(_f(a, "9.1f") for a in angles))
        if status is not None:
            stages = "  ".join(f"{name} dropped {c['dropped']}" for name, c in status["stages"].items())
            lines += ["", f"stages  {stages}"]
    return "\n".join(lines) + "\n"


def _daemon_dropped(status: dict) -> int:
    """The frame sets the daemon dropped itself (they are gaps in ``frame`` for every subscriber)."""
    processing = status["stages"].get("processing", {})
    return processing.get("dropped", 0) + processing.get("errors", 0)


def watch(conn: Connection, ctx: zmq.Context, out: TextIO, *, count: int) -> int | None:
    """Redraw the view at most every ``REDRAW_S`` (``count`` views, 0: until interrupted)."""
    state = WatchState()
    drawn, next_draw = 0, 0.0
    for topic, message, t_receive_ns in subscribe(conn, ctx, (messages.POSE, messages.STATUS, messages.DESCRIPTION)):
        state.update(topic, message, t_receive_ns=t_receive_ns)
        now = time.monotonic()
        if topic == messages.POSE and now >= next_draw:
            out.write(CLEAR + render(state, endpoint=conn.publish))
            out.flush()
            drawn, next_draw = drawn + 1, now + REDRAW_S
            if drawn == count:
                return 0


def tail(conn: Connection, ctx: zmq.Context, out: TextIO, topic: str, *, count: int) -> int:
    """Print each message of ``topic`` as a JSON line (``count`` of them, 0: until interrupted). For ``pose`` and
    ``markers``, each gap in ``frame`` (frames that never arrived here) is a line on stderr, as is the tally at the
    end; the JSON lines on ``out`` stay as they came."""
    gaps = FrameGaps() if topic.encode() in (messages.POSE, messages.MARKERS) else None
    try:
        for n, (_, message, _) in enumerate(subscribe(conn, ctx, (topic.encode(),)), 1):
            if gaps is not None:
                missed = gaps.see(message["frame"])
                if missed:
                    print(
                        f"mocapctl tail: {topic}: frames {message['frame'] - missed}-{message['frame'] - 1} "
                        f"missed here ({missed})",
                        file=sys.stderr,
                        flush=True,
                    )
            out.write(json.dumps(message, separators=(",", ":")) + "\n")
            out.flush()
            if n == count:
                break
    except KeyboardInterrupt:  # (a BrokenPipeError, ``| head``, ends quietly: main)
        pass
    if gaps is not None:
        print(f"mocapctl tail: {gaps.line(topic)}", file=sys.stderr, flush=True)
    return 0


def listen(conn: Connection, ctx: zmq.Context, seconds: float) -> dict[str, int]:
    """Subscribe to ``pose`` for ``seconds`` and count what arrives (:class:`FrameGaps`)."""
    gaps = FrameGaps()
    with conn.socket(ctx, zmq.SUB) as s:
        s.setsockopt(zmq.SUBSCRIBE, messages.POSE)
        s.connect(conn.publish)
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            if s.poll(int(left * 1000) + 1):
                _, message = messages.parse(s.recv_multipart())
                gaps.see(message["frame"])
    return {"listened_s": seconds, **gaps.summary()}


# --- calibrate wand ---------------------------------------------------------------------------------------------


def _cell(count: int) -> str:
    return "." if count == 0 else "+" if count < 10 else "#"


def render_calibration(progress: dict) -> str:
    """The live view of a ``calibration`` message's ``progress`` (a pure function of it): the phase and the time
    left, per camera its wand samples, L-frame frames and coverage, and the coverage grids side by side."""
    phase = progress["phase"]
    if phase == "capturing":
        state = (
            f"capturing: {progress['elapsed_s']:.1f} of {progress['seconds']:g} s "
            f"({progress['seconds_left']:.1f} s left), {progress['frames']} frame sets"
        )
    elif phase == "solving":
        state = f"solving {progress['frames']} frame sets (the daemon goes on publishing)"
    else:
        state = f"{phase} after {progress['frames']} frame sets"
    lines = [
        f"mocapd calibrate wand  run {progress['run']}  {state}",
        "",
        f"{'camera':<10} {'samples':>7} {'L-frame':>7} {'coverage':>8}",
    ]
    cameras = progress["cameras"]
    for cid, c in cameras.items():
        lines.append(f"{cid:<10} {c['samples']:>7} {c['lframe']:>7} {100 * c['coverage']:>7.0f}%")
    columns, rows = progress["grid"]
    lines += [
        "",
        f"where each camera saw the wand ({columns}×{rows} cells of its image: . none, + fewer than 10, # 10 or more)",
    ]
    width = max(columns, max((len(cid) for cid in cameras), default=0)) + 2
    ids = list(cameras)
    for first in range(0, len(ids), 4):
        group = ids[first : first + 4]
        lines.append("".join(f"{cid:<{width}}" for cid in group).rstrip())
        for r in range(rows):
            lines.append(
                "".join(f"{''.join(_cell(n) for n in cameras[cid]['cells'][r]):<{width}}" for cid in group).rstrip()
            )
    return "\n".join(lines) + "\n"


def progress_line(progress: dict) -> str:
    """One plain line of a ``calibration`` message's ``progress`` (for an output that is not a terminal)."""
    cams = ", ".join(f"{cid} {c['samples']} ({100 * c['coverage']:.0f} %)" for cid, c in progress["cameras"].items())
    if progress["phase"] == "capturing":
        head = f"capturing {progress['elapsed_s']:.1f}/{progress['seconds']:g} s, {progress['seconds_left']:.1f} s left"
    else:
        head = progress["phase"]
    return (
        f"calibrate wand run {progress['run']}: {head}, {progress['frames']} frame sets; samples (coverage): {cams}\n"
    )


def summary_text(result: dict) -> str:
    """The summary of a solved live calibration (the ``result`` of a ``done`` outcome)."""
    lines = [f"{'camera':<12} {'samples':>7} {'rms px':>8} {'coverage':>8}"]
    for cid, c in result["cameras"].items():
        coverage = None if c["coverage"] is None else 100 * c["coverage"]
        lines.append(f"{cid:<12} {c['samples']:>7} {_f(c['rms_px'], '8.3f')} {_f(coverage, '7.0f')}%")
    lines.append(
        f"wand length {_f(result['wand_mean_mm'], '.3f')} ± {_f(result['wand_sd_mm'], '.3f')} mm (SD) over "
        f"{result['wand_frames']} frames, nominal {result['wand_length_mm']:g} mm; noise σ "
        f"{_f(result['sigma_px'], '.3f')} px; {result['outliers']} observations dropped as outliers"
    )
    gcs = result["gcs"]
    if result["lframe_rms_mm"] is not None:
        lines.append(
            f"L-frame found in {result['lframe_frames']} frame sets, fitted with an RMS of "
            f"{result['lframe_rms_mm']:.2f} mm: up {gcs['up']}, anterior {gcs['anterior']}"
        )
    else:
        lines.append(f"without an L-frame: origin: {gcs['origin']}; up: {gcs['up']}, anterior: {gcs['anterior']}")
    for cid, m in result["moved"].items():
        lines.append(
            f"camera {cid} has moved by {_f(m['mm'], '.1f')} mm and {_f(m['deg'], '.2f')}° since the "
            "running calibration"
        )
    lines.append(
        f"solved {result['frames']} frame sets in {_f(result['solve_s'], '.1f')} s (initialisation "
        f"{_f(result['init_s'], '.1f')} s, bundle adjustment {_f(result['bundle_s'], '.1f')} s)"
    )
    lines += [f"warning: {w}" for w in result["warnings"]]
    loaded = "loaded by the daemon" if result["loaded"] else "NOT loaded"
    lines.append(
        f"calibration written to {result['path']} and {loaded}; the report is in {result['report']} "
        f"({', '.join(result['files'])})"
    )
    return "\n".join(lines) + "\n"


def calibrate_wand(
    conn: Connection, ctx: zmq.Context, out: TextIO, args: dict[str, Any], *, tty: bool, outcome_timeout_s: float
) -> int:
    """Start ``calibrate-wand`` with ``args``, show its progress until its outcome (redrawn in place when ``tty``,
    else a plain line every :data:`PLAIN_EVERY_S`), print the summary; the exit code (0 when the calibration was
    solved and loaded, 1 when it failed, 3 when the daemon stopped answering or no outcome came within
    ``outcome_timeout_s`` after the capture)."""
    with conn.socket(ctx, zmq.SUB) as sub:
        sub.setsockopt(zmq.SUBSCRIBE, messages.CALIBRATION)
        sub.connect(conn.publish)
        reply = call(conn, ctx, "calibrate-wand", args)
        if not reply.ok:
            print(f"mocapctl calibrate wand: {refusal(conn, reply)}", file=sys.stderr)
            return EXIT_ERROR
        run, seconds = reply.result["run"], reply.result["seconds"]
        out.write(
            f"calibrate wand run {run}: capturing for {seconds:g} s: lay the L-frame on the floor, take it "
            "away, wave the wand through the volume\n"
        )
        out.flush()
        try:
            latest = _follow(conn, ctx, out, sub, run, tty=tty, deadline=time.monotonic() + seconds + outcome_timeout_s)
        except KeyboardInterrupt:
            job = reply.result["job"]["id"]
            print(
                f"\nmocapctl calibrate wand: interrupted; the daemon goes on with run {run}, job {job} (its outcome "
                f"will be in mocapctl job {job}; mocapctl cancel {job} stops it)",
                file=sys.stderr,
            )
            raise
    if latest is None:
        print(f"mocapctl calibrate wand: no outcome within {outcome_timeout_s:g} s after the capture", file=sys.stderr)
        return EXIT_TIMEOUT
    if latest["phase"] == "failed":
        print(f"mocapctl calibrate wand: failed: {latest['error']} (the daemon keeps its calibration)", file=sys.stderr)
        return EXIT_ERROR
    out.write(summary_text(latest["result"]))
    out.flush()
    return 0


def _follow(
    conn: Connection, ctx: zmq.Context, out: TextIO, sub: zmq.Socket, run: int, *, tty: bool, deadline: float
) -> dict | None:
    """Show the progress of calibration ``run`` until its outcome (the last progress, ``done`` or ``failed``), from
    the ``calibration`` messages and the status; None when ``deadline`` (monotonic s) passes first."""
    latest: dict | None = None
    next_poll = next_draw = next_line = 0.0
    shown_phase = None
    while latest is None or latest["phase"] not in TERMINAL:
        now = time.monotonic()
        if now > deadline:
            return None
        changed = False
        if sub.poll(100):
            _, message = messages.parse(sub.recv_multipart())
            if message["run"] == run:
                latest, changed = message, True
        if now >= next_poll:  # the outcome, even if its message was missed
            status = call(conn, ctx, "status", {})
            if not status.ok:
                raise MocapError(f"status: {status.code}: {status.message}")
            progress = status.result.get("calibration")
            if progress is not None and progress["run"] == run and (latest is None or progress["phase"] in TERMINAL):
                latest, changed = progress, True
            next_poll = now + STATUS_POLL_S
        if latest is None or not changed:
            continue
        final = latest["phase"] in TERMINAL
        if tty and (now >= next_draw or final):
            out.write(CLEAR + render_calibration(latest))
            next_draw = now + REDRAW_S
        elif not tty and (now >= next_line or latest["phase"] != shown_phase):
            out.write(progress_line(latest))
            next_line = now + PLAIN_EVERY_S
        shown_phase = latest["phase"]
        out.flush()
    return latest


# --- command line -------------------------------------------------------------------------------------------------

_ARG_TYPES = {str: str, int: int, float: float}


def parser() -> argparse.ArgumentParser:
    defaults = config.DaemonConfig()
    p = argparse.ArgumentParser(prog="mocapctl", description="Control and watch a running mocapd.")
    p.add_argument("--config", help="the daemon's config file, for its endpoints")
    p.add_argument("--control", help=f"control endpoint (default {defaults.control.endpoint})")
    p.add_argument("--publish", help=f"publishing endpoint (default {defaults.publish.endpoint})")
    p.add_argument("--timeout-s", type=float, default=5.0, help="how long to wait for a reply (s)")
    p.add_argument("--curve-server-key", help="the server's public CURVE key file")
    p.add_argument("--curve-key", help="this client's secret CURVE key file")
    p.add_argument(
        "--token-file",
        type=Path,
        help="the daemon's control token, which the commands that act need "
        f"(default: the config's control.token_file, ${TOKEN_FILE_ENV}, "
        "else the first of $XDG_RUNTIME_DIR/mocapd-control.token (or "
        "/tmp/mocapd-control-<uid>.token) and "
        f"{token_file.SERVICE_PATH} that exists)",
    )
    commands = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS.values():
        sub = commands.add_parser(command.name, help=command.help)
        if command.name == "status":
            sub.add_argument(
                "--listen-s",
                type=float,
                default=0.0,
                metavar="S",
                help="also subscribe to pose for S seconds first, and add what arrived here as "
                '"subscriber": received, missed (gaps in frame), gaps (default 0: not)',
            )
        if command.name in JOB_COMMANDS:
            sub.add_argument(
                "--no-wait",
                action="store_true",
                help="print the job as started and return, instead of waiting for it to end",
            )
        for name, arg in command.args.items():
            flag, kind = name.replace("_", "-"), arg.type
            if kind is bool:
                sub.add_argument(f"--{flag}", dest=name, action="store_true", default=None)
            elif name in command.required:
                sub.add_argument(name, type=_ARG_TYPES[kind])
            else:
                sub.add_argument(f"--{flag}", dest=name, type=_ARG_TYPES[kind])
        sub.set_defaults(cmd=command)
    r = commands.add_parser("record", help="record start [NAME] | record stop: the record-start / record-stop commands")
    r.add_argument("action", choices=("start", "stop"))
    r.add_argument("name", nargs="?", help="the session's name (start; default: the date and time)")
    t = commands.add_parser("tail", help="print the messages of a topic as JSON lines")
    t.add_argument("topic", choices=[topic.decode() for topic in messages.TOPICS])
    t.add_argument("--count", type=int, default=0, help="stop after this many (0: never)")
    w = commands.add_parser("watch", help="a live view of segments, joint angles, rate, drops and latency")
    w.add_argument("--count", type=int, default=0, help="stop after this many views (0: never)")
    c = commands.add_parser(
        "calibrate",
        help="calibrate wand: the rig's calibration, live (the calibrate-wand command, with its progress shown)",
    )
    methods = c.add_subparsers(dest="method", required=True, metavar="METHOD")
    cw = methods.add_parser(
        "wand",
        help="capture the wand live, solve the rig's calibration and load it",
        description="The daemon captures the L-frame on the floor and the wand waved through "
        "the volume for --seconds, showing each camera's samples and coverage, then "
        "solves the rig's calibration (docs/calibration.md), writes it and the report, "
        "and loads it without restarting.",
    )
    cw.add_argument("--seconds", type=float, required=True, help="how long to capture (s)")
    cw.add_argument(
        "--output",
        help="the calibration file to write, in the daemon's capture.calibrations folder "
        "(a relative path is taken there; default: calibration-wand-<date>-<time>.toml)",
    )
    cw.add_argument(
        "--report", help="the report's folder, in the same folder (default: beside --output, named after it)"
    )
    cw.add_argument(
        "--wand",
        dest="wand_mm",
        metavar="MM,MM[,MM]",
        help="the wand's 2 or 3 marker positions along it, mm (default 0,150,500)",
    )
    cw.add_argument(
        "--lframe",
        dest="lframe_mm",
        metavar="X,Y,Z;X,Y,Z;...",
        help="the L-frame's marker centres in the GCS, mm (default 0,0,7;400,0,7;0,300,7;0,750,7), or none",
    )
    cw.add_argument(
        "--refine",
        action="store_true",
        default=None,
        help="start from the running calibration (and keep its frame without an L-frame)",
    )
    cw.add_argument(
        "--warn-px", dest="warn_px", type=float, help="warn about cameras whose RMS is above this (px, default 1)"
    )
    cw.add_argument(
        "--overwrite",
        action="store_true",
        default=None,
        help="replace --output (and --report) if they exist (without it, an existing one is refused)",
    )
    cw.add_argument("--plain", action="store_true", help="plain progress lines even on a terminal")
    cw.add_argument(
        "--outcome-timeout-s",
        type=float,
        default=600.0,
        help="how long to wait for the solve after the capture (s, default 600)",
    )
    return p


def connection(args: argparse.Namespace) -> Connection:
    cfg = config.load(config.DaemonConfig, args.config) if args.config else config.DaemonConfig()
    server_key = client_keys = None
    if (args.curve_server_key is None) != (args.curve_key is None):
        raise MocapError("--curve-server-key and --curve-key go together")
    if args.curve_server_key is not None:
        try:
            server_key, _ = zmq.auth.load_certificate(args.curve_server_key)
            public, secret = zmq.auth.load_certificate(args.curve_key)
        except (OSError, ValueError) as e:
            raise MocapError(f"cannot read a CURVE key: {e}") from e
        if secret is None:
            raise MocapError(f"{args.curve_key} holds no secret key (the *.key_secret file is needed)")
        client_keys = (public, secret)
    return Connection(
        args.control or cfg.control.endpoint,
        args.publish or cfg.publish.endpoint,
        args.timeout_s,
        server_key,
        client_keys,
        token_files(args.token_file, cfg.control.token_file),
    )


def token_files(
    given: Path | None, configured: str | None, environ: Mapping[str, str] = os.environ
) -> tuple[Path, ...]:
    """Where to look for the token (the module's docstring): ``given`` (``--token-file``), else ``configured`` (the
    ``control.token_file`` of ``--config``), else ``$MOCAPD_TOKEN_FILE``, else the defaults."""
    chosen = given or configured or environ.get(TOKEN_FILE_ENV)
    return (Path(chosen),) if chosen else token_file.default_paths(environ)


def main(argv: list[str] | None = None, *, out: TextIO | None = None) -> int:
    args = parser().parse_args(argv)
    out = sys.stdout if out is None else out
    ctx = zmq.Context()
    try:
        conn = connection(args)
        if args.command == "tail":
            return tail(conn, ctx, out, args.topic, count=args.count)
        if args.command == "watch":
            return watch(conn, ctx, out, count=args.count)
        if args.command == "calibrate":
            wanted = {
                name: getattr(args, name)
                for name in COMMANDS["calibrate-wand"].args
                if getattr(args, name, None) is not None
            }
            return calibrate_wand(
                conn, ctx, out, wanted, tty=out.isatty() and not args.plain, outcome_timeout_s=args.outcome_timeout_s
            )
        if args.command == "record":
            cmd = COMMANDS[f"record-{args.action}"]
            if args.name is not None and args.action == "stop":
                raise MocapError("record stop takes no name")
        else:
            cmd = args.cmd
        cmd_args = {name: getattr(args, name) for name in cmd.args if getattr(args, name, None) is not None}
        heard = listen(conn, ctx, args.listen_s) if getattr(args, "listen_s", 0) > 0 else None
        reply = call(conn, ctx, cmd.name, cmd_args)
        if not reply.ok:
            print(f"mocapctl {args.command}: {refusal(conn, reply)}", file=sys.stderr)
            return EXIT_ERROR
        result = reply.result if heard is None else {**reply.result, "subscriber": heard}
        if cmd.name in JOB_COMMANDS and not args.no_wait:
            job = wait_job(conn, ctx, reply.result["job"], command=args.command)
            if job is None:
                return EXIT_INTERRUPTED
            if job["state"] != "done":
                print(
                    f"mocapctl {args.command}: job {job['id']} {job['state']}: {job['error']['code']}: "
                    f"{job['error']['message']}",
                    file=sys.stderr,
                )
                return EXIT_ERROR
            result = job["result"]
        out.write(json.dumps(result, indent=2) + "\n")
        return 0
    except NoAnswer as e:
        print(f"mocapctl {args.command}: {e}", file=sys.stderr)
        return EXIT_TIMEOUT
    except MocapError as e:  # a ProtocolError included
        print(f"mocapctl {args.command}: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        return 0
    except BrokenPipeError:  # `mocapctl tail pose | head`: the reader has all it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nothing more to flush at exit
        return 0
    finally:
        ctx.destroy(linger=0)


if __name__ == "__main__":
    sys.exit(main())
