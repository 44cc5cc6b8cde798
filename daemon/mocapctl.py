"""``mocapctl``: the command-line client of a running mocapd (docs/protocol.md).

- ``mocapctl status`` (and one subcommand per control command: ``description``, ``calibrate-subject``,
  ``load-subject PATH``, ``load-calibration PATH``, ``record-start``, ``record-stop``, ``shutdown``) sends the
  request and prints the result as JSON.
- ``mocapctl tail pose`` prints every message of a topic as one JSON line.
- ``mocapctl watch`` is a live view of segments, joint angles, rate, drops and latency, redrawn in place.

The endpoints are the defaults of the daemon's configuration, those of ``--config FILE``, or ``--control`` /
``--publish``. For a daemon that uses CURVE, ``--curve-server-key`` names the server's public key file and
``--curve-key`` the client's secret key file.

Exit codes: 0 success, 1 the daemon answered with an error (or a message was malformed), 2 bad command-line usage,
3 no answer within ``--timeout-s``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections import deque
from collections.abc import Iterator, Sequence
from typing import Any, TextIO

import zmq
import zmq.auth

from . import config, messages
from .control import COMMANDS
from .errors import MocapError

EXIT_ERROR, EXIT_USAGE, EXIT_TIMEOUT = 1, 2, 3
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
    """Where the daemon is, and the CURVE keys to reach it (None: plain)."""
    control: str
    publish: str
    timeout_s: float
    server_key: bytes | None = None
    client_keys: tuple[bytes, bytes] | None = None

    def socket(self, ctx: zmq.Context, kind: int) -> zmq.Socket:
        s = ctx.socket(kind)
        s.setsockopt(zmq.LINGER, 0)
        if self.server_key is not None:
            s.curve_serverkey = self.server_key
            s.curve_publickey, s.curve_secretkey = self.client_keys
        return s


def call(conn: Connection, ctx: zmq.Context, cmd: str, args: dict[str, Any]) -> messages.Reply:
    """Send one control request and wait for its reply (NoAnswer after ``conn.timeout_s``)."""
    with conn.socket(ctx, zmq.REQ) as s:
        s.connect(conn.control)
        s.send(messages.request(cmd, args))
        if not s.poll(int(conn.timeout_s * 1000)):
            raise NoAnswer(f"no reply from {conn.control} within {conn.timeout_s} s (is mocapd running?)")
        return messages.parse_reply(s.recv())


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
    missed: int = 0
    """Poses that never arrived here (gaps in ``frame``)."""

    def update(self, topic: bytes, message: dict, *, t_receive_ns: int) -> None:
        if topic == messages.POSE:
            if self.pose is not None and message["frame"] > self.pose["frame"] + 1:
                self.missed += message["frame"] - self.pose["frame"] - 1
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
            f"(frames complete to here)  missed here {state.missed}",
        ]
        if status is not None:
            lat = status["latency_ms"]
            lines.append(f"mocapd latency p50 {_f(lat['p50'], '.2f')}  p99 {_f(lat['p99'], '.2f')}  "
                         f"max {_f(lat['max'], '.2f')} ms")
        cams = status["cameras"] if status else {}
        lines.append("cameras  " + "  ".join(
            f"{cid} {'lost' if not cams.get(cid, {}).get('connected', True) else 'ok'} "
            f"dropped {c['dropped']} out-of-sync {c['out_of_sync']}" for cid, c in pose["cameras"].items()))
        lines += ["", f"{'segment':<10} {'tracked':>7} {'x mm':>8} {'y mm':>8} {'z mm':>8} {'resid mm':>8} "
                      f"{'markers':>7}"]
        for seg in pose["segments"]:
            o = seg["origin_mm"] or [None] * 3
            lines.append(f"{seg['name']:<10} {'yes' if seg['tracked'] else 'no':>7} {_f(o[0])} {_f(o[1])} "
                         f"{_f(o[2])} {_f(seg['residual_mm'], '8.2f')} {seg['markers_used']:>7}")
        order = state.description["angle_order"] if state.description else list(messages.ANGLE_ORDER)
        lines += ["", f"{'joint (deg)':<10} " + " ".join(f"{name:>9}" for name in order)]
        for joint, angles in pose["joint_angles_deg"].items():
            lines.append(f"{joint:<10} " + " ".join(_f(a, "9.1f") for a in angles))
        if status is not None:
            stages = "  ".join(f"{name} dropped {c['dropped']}" for name, c in status["stages"].items())
            lines += ["", f"stages  {stages}"]
    return "\n".join(lines) + "\n"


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


def tail(conn: Connection, ctx: zmq.Context, out: TextIO, topic: str, *, count: int) -> int | None:
    """Print each message of ``topic`` as a JSON line (``count`` of them, 0: until interrupted)."""
    for n, (_, message, _) in enumerate(subscribe(conn, ctx, (topic.encode(),)), 1):
        out.write(json.dumps(message, separators=(",", ":")) + "\n")
        out.flush()
        if n == count:
            return 0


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
    commands = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS.values():
        sub = commands.add_parser(command.name, help=command.help)
        for name, kind in command.args.items():
            flag = name.replace("_", "-")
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
    return Connection(args.control or cfg.control.endpoint, args.publish or cfg.publish.endpoint, args.timeout_s,
                      server_key, client_keys)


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
        if args.command == "record":
            cmd = COMMANDS[f"record-{args.action}"]
            if args.name is not None and args.action == "stop":
                raise MocapError("record stop takes no name")
        else:
            cmd = args.cmd
        cmd_args = {name: getattr(args, name) for name in cmd.args if getattr(args, name, None) is not None}
        reply = call(conn, ctx, cmd.name, cmd_args)
        if not reply.ok:
            print(f"mocapctl {args.command}: {reply.code}: {reply.message}", file=sys.stderr)
            return EXIT_ERROR
        out.write(json.dumps(reply.result, indent=2) + "\n")
        return 0
    except NoAnswer as e:
        print(f"mocapctl {args.command}: {e}", file=sys.stderr)
        return EXIT_TIMEOUT
    except MocapError as e:                          # a ProtocolError included
        print(f"mocapctl {args.command}: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        return 0
    finally:
        ctx.destroy(linger=0)


if __name__ == "__main__":
    sys.exit(main())
