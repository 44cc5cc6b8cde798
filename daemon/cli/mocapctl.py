"""``mocapctl``: the command-line client of a running mocapd (docs/protocol.md), a terminal on top of the client
library :mod:`mocapd.daemon.client`.

- ``mocapctl status`` (and one subcommand per control command: ``description``, ``calibrate subject``, ``load
  subject PATH``, ``load calibration PATH``, ``record start [NAME]``, ``record stop``, ``job ID``, ``cancel ID``,
  ``shutdown``) sends the request and prints the result as JSON. The commands that start a job in the daemon
  (``calibrate subject``, ``load subject``, ``load calibration``) wait for it, asking the daemon how it goes every
  :data:`~mocapd.daemon.client.JOB_POLL_S`, and print its result (or its error, on stderr); with ``--no-wait`` they
  print the job as started and return. Ctrl-C while waiting leaves the job running in the daemon, and says how to
  cancel it. The protocol's dashed names (``record-start``, ``calibrate-subject``, ``load-subject``...) are hidden
  aliases of the grouped spellings (``calibrate-wand``: the command, waited for as a job, without the live view).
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
from pathlib import Path
from typing import Any, TextIO

import zmq

from mocapd.daemon import client
from mocapd.daemon.client import (
    TOKEN_FILE_ENV,
    Control,
    FrameGaps,
    JobFailed,
    NoAnswer,
    Refused,
    Subscriber,
    curve_keys,
    token_paths,
)
from mocapd.daemon.core import config
from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.wire import messages, token_file
from mocapd.daemon.wire.commands import COMMANDS, JOB_COMMANDS, Command

EXIT_ERROR, EXIT_USAGE, EXIT_TIMEOUT, EXIT_INTERRUPTED = 1, 2, 3, 130
TERMINAL = ("done", "failed")
"""The phases of a live calibration that end it."""
STATUS_POLL_S = 1.0
"""``calibrate wand`` asks for the status this often, whose ``calibration`` has the outcome even if the published
message was missed (a subscriber that joined late, or a full queue)."""
PLAIN_EVERY_S = 1.0
"""``calibrate wand`` writes a plain progress line this often when its output is not a terminal."""
CLEAR = "\x1b[H\x1b[2J"
"""Cursor home and clear screen: each view of ``watch`` is drawn over the last."""
REDRAW_S = 0.1
RATE_WINDOW = 200
"""``watch`` measures the rate of poses over this many of the latest."""


@dataclasses.dataclass(frozen=True)
class Daemon:
    """How to reach the daemon: its control socket's client, and its publishing endpoint with the CURVE keys (None:
    plain) and the ZeroMQ context for the subscribers."""

    control: Control
    publish: str
    ctx: zmq.Context
    server_key: bytes | None = None
    client_keys: tuple[bytes, bytes] | None = None

    def subscriber(self, *topics: str) -> Subscriber:
        return Subscriber(
            self.publish, topics, server_key=self.server_key, client_keys=self.client_keys, context=self.ctx
        )


def refusal(e: Refused) -> str:
    """A refusal as mocapctl says it: its code and message, and for ``unauthorized`` which token file the token
    sent came from."""
    sent = f" (mocapctl sent the token of {e.token_file})" if e.token_file is not None else ""
    return f"{e.code}: {e.message}{sent}"


def wait_job(control: Control, job: dict[str, Any], *, label: str) -> dict[str, Any] | None:
    """Wait for the daemon's ``job`` (as a command answered it) to end (:meth:`Control.wait_job`: JobFailed when it
    did not end ``done``); the job as it ended. None when interrupted (Ctrl-C), having said on stderr that the job
    goes on and how to cancel it."""
    job_id = job["id"]
    try:  # (from the line that says Ctrl-C may be pressed on)
        print(
            f"mocapctl {label}: job {job_id} started; waiting for it to end (Ctrl-C leaves it running)",
            file=sys.stderr,
            flush=True,
        )
        return control.wait_job(job)
    except KeyboardInterrupt:
        print(
            f"\nmocapctl {label}: interrupted; job {job_id} goes on in the daemon (mocapctl job {job_id} shows "
            f"it, mocapctl cancel {job_id} stops it)",
            file=sys.stderr,
            flush=True,
        )
        return None


# --- the watch view -----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class WatchState:
    """What ``watch`` shows: the latest message of each topic, and what the client measured of the poses."""

    pose: client.Pose | None = None
    status: client.Status | None = None
    description: client.Description | None = None
    poses: int = 0
    arrivals_ns: deque = dataclasses.field(default_factory=lambda: deque(maxlen=RATE_WINDOW))
    latency_ns: int | None = None
    """Frames complete → received here, for the latest pose (the daemon's and the client's clocks are one)."""
    gaps: FrameGaps = dataclasses.field(default_factory=FrameGaps)
    """Poses that never arrived here (gaps in ``frame``)."""

    @property
    def missed(self) -> int:
        return self.gaps.missed

    def update(self, message: client.Message) -> None:
        """Take ``message`` (received at its ``t_receive_ns``)."""
        if isinstance(message, client.Pose):
            self.gaps.see(message.frame)
            self.pose = message
            self.poses += 1
            self.arrivals_ns.append(message.t_receive_ns)
            self.latency_ns = message.t_receive_ns - message.t_complete_ns
        elif isinstance(message, client.Status):
            self.status = message
        elif isinstance(message, client.Description):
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
        daemon_rate = status.rate_hz if status else None
        latency = None if state.latency_ns is None else state.latency_ns / 1e6
        trigger = "-" if pose.trigger_index is None else f"{pose.run}:{pose.trigger_index}"
        lines += [
            f"{pose.mode}  recording {'yes' if pose.recording else 'no'}  frame {pose.frame}  trigger {trigger}",
            f"rate {_f(rate, '.1f')} Hz here, {_f(daemon_rate, '.1f')} Hz in mocapd  latency {_f(latency, '.2f')} ms "
            f"(frames complete to here)",
            f"missed here {state.gaps.missed} poses in {state.gaps.gaps} gaps of {state.gaps.received} received"
            + (f", mocapd dropped {_daemon_dropped(status)} frame sets" if status else ""),
        ]
        if status is not None:
            lines.append(
                f"mocapd latency p50 {_f(status.latency_p50_ms, '.2f')}  p99 {_f(status.latency_p99_ms, '.2f')}  "
                f"max {_f(status.latency_max_ms, '.2f')} ms"
            )
        cams = status.raw["cameras"] if status else {}
        lines.append(
            "cameras  "
            + "  ".join(
                f"{cid} {'lost' if not cams.get(cid, {}).get('connected', True) else 'ok'} "
                f"dropped {c['dropped']} out-of-sync {c['out_of_sync']}"
                for cid, c in pose.raw["cameras"].items()
            )
        )
        lines += [
            "",
            f"{'segment':<10} {'tracked':>7} {'x mm':>8} {'y mm':>8} {'z mm':>8} {'resid mm':>8} {'markers':>7}",
        ]
        for seg in pose.segments.values():
            o = seg.origin_mm or (None,) * 3
            lines.append(
                f"{seg.name:<10} {'yes' if seg.tracked else 'no':>7} {_f(o[0])} {_f(o[1])} "
                f"{_f(o[2])} {_f(seg.residual_mm, '8.2f')} {seg.markers_used:>7}"
            )
        order = state.description.angle_order if state.description else messages.ANGLE_ORDER
        lines += ["", f"{'joint (deg)':<10} " + " ".join(f"{name:>9}" for name in order)]
        for joint, a in pose.joint_angles_deg.items():
            lines.append(f"{joint:<10} " + " ".join(_f(x, "9.1f") for x in (a.flexion, a.adduction, a.rotation)))
        if status is not None:
            stages = "  ".join(f"{name} dropped {c['dropped']}" for name, c in status.raw["stages"].items())
            lines += ["", f"stages  {stages}"]
    return "\n".join(lines) + "\n"


def _daemon_dropped(status: client.Status) -> int:
    """The frame sets the daemon dropped itself (they are gaps in ``frame`` for every subscriber)."""
    processing = status.raw["stages"].get("processing", {})
    return processing.get("dropped", 0) + processing.get("errors", 0)


def watch(daemon: Daemon, out: TextIO, *, count: int) -> int | None:
    """Redraw the view at most every ``REDRAW_S`` (``count`` views, 0: until interrupted)."""
    state = WatchState()
    drawn, next_draw = 0, 0.0
    with daemon.subscriber("pose", "status", "description") as sub:
        for message in sub:
            state.update(message)
            now = time.monotonic()
            if isinstance(message, client.Pose) and now >= next_draw:
                out.write(CLEAR + render(state, endpoint=daemon.publish))
                out.flush()
                drawn, next_draw = drawn + 1, now + REDRAW_S
                if drawn == count:
                    return 0


def tail(daemon: Daemon, out: TextIO, topic: str, *, count: int) -> int:
    """Print each message of ``topic`` as a JSON line (``count`` of them, 0: until interrupted). For ``pose`` and
    ``markers``, each gap in ``frame`` (frames that never arrived here) is a line on stderr, as is the tally at the
    end; the JSON lines on ``out`` stay as they came."""
    with daemon.subscriber(topic) as sub:
        gaps = sub.gaps.get(topic)
        try:
            missed_before = 0
            for n, message in enumerate(sub, 1):
                if gaps is not None and gaps.missed > missed_before:
                    missed, missed_before = gaps.missed - missed_before, gaps.missed
                    print(
                        f"mocapctl tail: {topic}: frames {message.frame - missed}-{message.frame - 1} "
                        f"missed here ({missed})",
                        file=sys.stderr,
                        flush=True,
                    )
                out.write(json.dumps(message.raw, separators=(",", ":")) + "\n")
                out.flush()
                if n == count:
                    break
        except KeyboardInterrupt:  # (a BrokenPipeError, ``| head``, ends quietly: main)
            pass
    if gaps is not None:
        print(f"mocapctl tail: {gaps.line(topic)}", file=sys.stderr, flush=True)
    return 0


def listen(daemon: Daemon, seconds: float) -> dict[str, int]:
    """Subscribe to ``pose`` for ``seconds`` and count what arrives (:class:`FrameGaps`)."""
    with daemon.subscriber("pose") as sub:
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            sub.receive(left + 0.001)
    return {"listened_s": seconds, **sub.gaps["pose"].summary()}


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


def calibrate_wand(daemon: Daemon, out: TextIO, args: dict[str, Any], *, tty: bool, outcome_timeout_s: float) -> int:
    """Start ``calibrate-wand`` with ``args``, show its progress until its outcome (redrawn in place when ``tty``,
    else a plain line every :data:`PLAIN_EVERY_S`), print the summary; the exit code (0 when the calibration was
    solved and loaded, 1 when it failed, 3 when the daemon stopped answering or no outcome came within
    ``outcome_timeout_s`` after the capture). Refused when the daemon refuses the command."""
    with daemon.subscriber("calibration") as sub:
        started = daemon.control.calibrate_wand(**args)
        run, seconds = started["run"], started["seconds"]
        out.write(
            f"calibrate wand run {run}: capturing for {seconds:g} s: lay the L-frame on the floor, take it "
            "away, wave the wand through the volume\n"
        )
        out.flush()
        try:
            latest = _follow(daemon, out, sub, run, tty=tty, deadline=time.monotonic() + seconds + outcome_timeout_s)
        except KeyboardInterrupt:
            job = started["job"]["id"]
            print(
                f"\nmocapctl calibrate wand: interrupted; the daemon goes on with run {run}, job {job} (its outcome "
                f"will be in mocapctl job {job}; mocapctl cancel {job} stops it)",
                file=sys.stderr,
            )
            raise
    if latest is None:
        print(f"mocapctl calibrate wand: no outcome within {outcome_timeout_s:g} s after the capture", file=sys.stderr)
        return EXIT_TIMEOUT
    if latest.phase == "failed":
        print(f"mocapctl calibrate wand: failed: {latest.error} (the daemon keeps its calibration)", file=sys.stderr)
        return EXIT_ERROR
    out.write(summary_text(latest.result))
    out.flush()
    return 0


def _follow(
    daemon: Daemon, out: TextIO, sub: Subscriber, run: int, *, tty: bool, deadline: float
) -> client.Calibration | None:
    """Show the progress of calibration ``run`` until its outcome (the last progress, ``done`` or ``failed``), from
    the ``calibration`` messages and the status; None when ``deadline`` (monotonic s) passes first."""
    latest: client.Calibration | None = None
    next_poll = next_draw = next_line = 0.0
    shown_phase = None
    while latest is None or not latest.over:
        now = time.monotonic()
        if now > deadline:
            return None
        changed = False
        message = sub.receive(0.1)
        if message is not None and message.run == run:
            latest, changed = message, True
        if now >= next_poll:  # the outcome, even if its message was missed
            progress = daemon.control.status().calibration
            if progress is not None and progress.run == run and (latest is None or progress.over):
                latest, changed = progress, True
            next_poll = now + STATUS_POLL_S
        if latest is None or not changed:
            continue
        if tty and (now >= next_draw or latest.over):
            out.write(CLEAR + render_calibration(latest.raw))
            next_draw = now + REDRAW_S
        elif not tty and (now >= next_line or latest.phase != shown_phase):
            out.write(progress_line(latest.raw))
            next_line = now + PLAIN_EVERY_S
        shown_phase = latest.phase
        out.flush()
    return latest


# --- command line -------------------------------------------------------------------------------------------------

_ARG_TYPES = {str: str, int: int, float: float}
GROUPS = {
    "calibrate": ("calibrate subject | calibrate wand: the subject's calibration, or the rig's, live", "METHOD"),
    "load": ("load subject PATH | load calibration PATH: load a subject or a camera calibration file", "WHAT"),
    "record": ("record start [NAME] | record stop: start or stop recording a session", "ACTION"),
}
"""The grouped spellings: a command named GROUP-WORD in the protocol (``record-start``) is ``mocapctl GROUP WORD``
(``record start``); its dashed name is a hidden alias."""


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
    groups: dict[str, argparse._SubParsersAction] = {}
    for command in COMMANDS.values():
        group, _, word = command.name.partition("-")
        if group not in GROUPS:
            sub = commands.add_parser(command.name, help=command.help, description=command.help)
            if command.name == "status":
                sub.add_argument(
                    "--listen-s",
                    type=float,
                    default=0.0,
                    metavar="S",
                    help="also subscribe to pose for S seconds first, and add what arrived here as "
                    '"subscriber": received, missed (gaps in frame), gaps (default 0: not)',
                )
            _command_args(sub, command, label=command.name)
            continue
        if group not in groups:
            what, metavar = GROUPS[group]
            g = commands.add_parser(group, help=what, description=what)
            groups[group] = g.add_subparsers(dest="sub", required=True, metavar=metavar)
        if command.name == "calibrate-wand":
            _live_wand(groups[group])
        else:
            leaf = groups[group].add_parser(word, help=command.help, description=command.help)
            _command_args(leaf, command, label=f"{group} {word}", name_positional=command.name == "record-start")
        # The protocol's name: a hidden alias (no help: not listed), kept for one release.
        alias = commands.add_parser(
            command.name, description=f"{command.help}; the old spelling of mocapctl {group} {word}"
        )
        _command_args(alias, command, label=command.name)
    t = commands.add_parser("tail", help="print the messages of a topic as JSON lines")
    t.add_argument("topic", choices=[topic.decode() for topic in messages.TOPICS])
    t.add_argument("--count", type=int, default=0, help="stop after this many (0: never)")
    t.set_defaults(label="tail")
    w = commands.add_parser("watch", help="a live view of segments, joint angles, rate, drops and latency")
    w.add_argument("--count", type=int, default=0, help="stop after this many views (0: never)")
    w.set_defaults(label="watch")
    return p


def _command_args(sub: argparse.ArgumentParser, command: Command, *, label: str, name_positional: bool = False) -> None:
    """The arguments of ``command`` as options of ``sub`` (a required one positional; ``name_positional``: the
    optional ``name`` too), and ``--no-wait`` for a job command."""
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
        elif name_positional and name == "name":
            sub.add_argument(name, nargs="?", help="the session's name (default: the date and time)")
        else:
            sub.add_argument(f"--{flag}", dest=name, type=_ARG_TYPES[kind])
    sub.set_defaults(cmd=command, label=label)


def _live_wand(methods: argparse._SubParsersAction) -> None:
    """``calibrate wand``: the live wand calibration, its progress shown."""
    cw = methods.add_parser(
        "wand",
        help="capture the wand live, solve the rig's calibration and load it",
        description="The daemon captures the L-frame on the floor and the wand waved through "
        "the volume for --seconds, showing each camera's samples and coverage, then "
        "solves the rig's calibration (docs/calibration.md), writes it and the report, "
        "and loads it without restarting.",
    )
    cw.set_defaults(live_wand=True, label="calibrate wand")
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


def connect(args: argparse.Namespace, ctx: zmq.Context) -> Daemon:
    """The daemon the command line names: the endpoints and the token file of the options, else of ``--config``,
    else the defaults; the CURVE keys of ``--curve-server-key`` and ``--curve-key`` (both or neither)."""
    cfg = config.load(config.DaemonConfig, args.config) if args.config else config.DaemonConfig()
    server_key = client_keys = None
    if (args.curve_server_key is None) != (args.curve_key is None):
        raise MocapError("--curve-server-key and --curve-key go together")
    if args.curve_server_key is not None:
        server_key, client_keys = curve_keys(args.curve_server_key, args.curve_key)
    control = Control(
        args.control or cfg.control.endpoint,
        timeout_s=args.timeout_s,
        token_files=token_paths(args.token_file, cfg.control.token_file),
        server_key=server_key,
        client_keys=client_keys,
        context=ctx,
    )
    return Daemon(control, args.publish or cfg.publish.endpoint, ctx, server_key, client_keys)


def main(argv: list[str] | None = None, *, out: TextIO | None = None) -> int:
    args = parser().parse_args(argv)
    out = sys.stdout if out is None else out
    label = args.label
    ctx = zmq.Context()
    try:
        daemon = connect(args, ctx)
        if args.command == "tail":
            return tail(daemon, out, args.topic, count=args.count)
        if args.command == "watch":
            return watch(daemon, out, count=args.count)
        if getattr(args, "live_wand", False):
            wanted = {
                name: getattr(args, name)
                for name in COMMANDS["calibrate-wand"].args
                if getattr(args, name, None) is not None
            }
            return calibrate_wand(
                daemon, out, wanted, tty=out.isatty() and not args.plain, outcome_timeout_s=args.outcome_timeout_s
            )
        cmd = args.cmd
        cmd_args = {name: getattr(args, name) for name in cmd.args if getattr(args, name, None) is not None}
        heard = listen(daemon, args.listen_s) if getattr(args, "listen_s", 0) > 0 else None
        result = daemon.control.call(cmd.name, cmd_args)
        if heard is not None:
            result = {**result, "subscriber": heard}
        if cmd.name in JOB_COMMANDS and not args.no_wait:
            job = wait_job(daemon.control, result["job"], label=label)
            if job is None:
                return EXIT_INTERRUPTED
            result = job["result"]
        out.write(json.dumps(result, indent=2) + "\n")
        return 0
    except Refused as e:
        print(f"mocapctl {label}: {refusal(e)}", file=sys.stderr)
        return EXIT_ERROR
    except JobFailed as e:
        print(f"mocapctl {label}: {e}", file=sys.stderr)
        return EXIT_ERROR
    except NoAnswer as e:
        print(f"mocapctl {label}: {e}", file=sys.stderr)
        return EXIT_TIMEOUT
    except MocapError as e:  # a ProtocolError included
        print(f"mocapctl {label}: error: {e}", file=sys.stderr)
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
