"""The control socket of a running ``mocapd run --sim`` under abuse, over real loopback sockets: every command of
protocol.md with wrong types, numbers out of range, huge and deeply nested JSON, garbage bytes and multipart junk,
from REQ and DEALER clients, and raw TCP clients that do not speak ZMTP. Every request is answered (none with
``internal``), ``status`` keeps answering meanwhile, and the daemon stays up and stops cleanly. Bounded in time:
every reply within :data:`REPLY_S`, the whole within two minutes. An independent subscriber checks that the poses
keep coming, with no gap in their frame numbers, and no process of the daemon grows by more than 10 %."""

from __future__ import annotations

import json
import os
import random
import socket
import statistics
import threading
import time
from urllib.parse import urlsplit

import pytest
import zmq

from daemon_support import SMALL, SYNC, DaemonProcess
from mocapd.daemon import messages
from mocapd.daemon.control import COMMANDS
from zmq_support import subscriber

pytestmark = pytest.mark.slow

FUZZ_S = 10.0
"""How long the requests are sent for, about (each round sends every broken request once, in another order)."""
REPLY_S = 5.0
"""The longest a reply may take (none of these requests starts any work)."""
MAX_REQUEST_BYTES = 65536
"""``control.max_request_bytes`` (its default)."""


def _bad_values(rng: random.Random) -> list:
    return [None, True, -1, 0, -5, 10 ** 9, 99999999999999999999999, 10 ** 300, 1e308, -1e-300, "", "x" * 5000,
            [], {}, [[[[1]]]], rng.random() * 1e6]


def _requests(rng: random.Random) -> list[list[bytes]]:
    """Multipart bodies (what follows the delimiter), each of which must get an error reply."""
    out: list[list[bytes]] = []
    for command in COMMANDS.values():
        if command.name in ("status", "description"):
            out.append([json.dumps({"cmd": command.name, "args": {"verbose": 1}}).encode()])
            continue
        if not command.args:                           # record-stop (not recording: failed), shutdown: skipped
            if command.name == "record-stop":
                out.append([messages.request(command.name)])
            out.append([json.dumps({"cmd": command.name, "args": {"x": 1}}).encode()])
            continue
        for name, arg in command.args.items():
            for value in _bad_values(rng):
                if arg.of_type(value) and arg.within(value):
                    continue                           # a valid value would start the command
                args = {"seconds": 5.0} if command.name == "calibrate-wand" and name != "seconds" else {}
                out.append([json.dumps({"cmd": command.name, "args": {**args, name: value}}).encode()])
        out.append([json.dumps({"cmd": command.name, "args": {"nope": 1}}).encode()])
        if command.required:
            out.append([json.dumps({"cmd": command.name}).encode()])
    deep = b'{"cmd": "status", "args": {"a": ' + b"[" * 2000 + b"]" * 2000 + b"}}"
    out += [
        [deep], [b"[" * 50000], [b'{"cmd": "calibrate-subject", "args": {"frames": NaN}}'],
        [b'{"cmd": "record-start", "args": {"name": ' + b"9" * 5000 + b"}}"],
        [b'{"cmd": "status", "pad": "' + b"x" * (MAX_REQUEST_BYTES + 1) + b'"}'],
        [b'{"cmd": "status", "pad": "' + b"x" * (3 << 20) + b'"}'],
        [b""], [b"\xff\xfe\x00garbage"], [bytes(rng.getrandbits(8) for _ in range(300))], [b"null"], [b'"status"'],
        [b'{"cmd": 7}'], [b'{"cmd": "status", "args": []}'], [b'{"cmd": "status", "schema_version": "9.0"}'],
        [b'{"cmd": "reboot"}'], [messages.request("status"), b"junk"], [b"a", b"b", b"c"],
        [b'{"cmd": "load-subject", "args": {"path": "\\udbff"}}'],      # a lone surrogate: no file name
        [b'{"cmd": "load-calibration", "args": {"path": "a\\u0000b"}}'],  # a NUL in a path
        [b'{"cmd": "calibrate-wand", "args": {"seconds": 5, "output": "\\udbff/c.toml"}}'],   # echoed back
        [messages.request("load-subject", {"path": "/dev/zero"})],
        [messages.request("load-calibration", {"path": "/nonexistent/c.toml"})],
    ]
    rng.shuffle(out)
    return out


def _reply(sock: zmq.Socket, frames: list[bytes]) -> list[bytes]:
    assert sock.poll(int(REPLY_S * 1000)), f"no reply within {REPLY_S} s to {[f[:80] for f in frames]}"
    return sock.recv_multipart()


def _answered(reply: bytes, what) -> messages.Reply:
    r = messages.parse_reply(reply)
    assert not r.ok and r.code in messages.ERROR_CODES and r.code != "internal", (what, r)
    return r


def test_every_broken_request_is_answered_and_the_daemon_stays_up(tmp_path):
    rng = random.Random(23)
    daemon = DaemonProcess(tmp_path, scenario=SMALL, extra=SYNC)
    ctx = zmq.Context()
    status_s: list[float] = []
    codes: dict[str, int] = {}
    start = time.monotonic()
    with daemon:
        endpoint = daemon.endpoints["control"]
        poses = _Poses(ctx, daemon.endpoints["publish"])
        assert poses.first.wait(60), "no pose within 60 s:\n" + daemon.log()
        time.sleep(2.0)                                # past the first allocations
        rss_before = _rss_kb(daemon.process.pid)
        start = time.monotonic()
        dealer = ctx.socket(zmq.DEALER)
        dealer.setsockopt(zmq.LINGER, 0)
        dealer.connect(endpoint)
        host, port = urlsplit(endpoint).hostname, urlsplit(endpoint).port
        n = 0
        while time.monotonic() - start < FUZZ_S:
            for body in _requests(rng):
                n += 1
                bare = b"" not in body                   # an empty frame would be the delimiter
                kind = ("req", "dealer", "dealer-bare")[n % 3] if bare else ("req", "dealer")[n % 2]
                if kind == "req":
                    with ctx.socket(zmq.REQ) as req:
                        req.setsockopt(zmq.LINGER, 0)
                        req.connect(endpoint)
                        req.send_multipart(body)
                        reply = _reply(req, body)
                        assert len(reply) == 1
                elif kind == "dealer":
                    dealer.send_multipart([b"", *body])
                    empty, *reply = _reply(dealer, body)
                    assert empty == b"" and len(reply) == 1
                else:                                      # no delimiter: answered as one frame
                    dealer.send_multipart(body)
                    reply = _reply(dealer, body)
                    assert len(reply) == 1
                    assert "no empty delimiter frame" in messages.parse_reply(reply[0]).message
                code = _answered(reply[0], body[0][:80]).code
                codes[code] = codes.get(code, 0) + 1
                if n % 10 == 0:
                    with socket.create_connection((host, port), timeout=2) as raw:   # not ZMTP: ZeroMQ drops it
                        raw.sendall(bytes(rng.getrandbits(8) for _ in range(rng.choice((1, 10, 64, 4096)))))
                    t = time.monotonic()
                    assert daemon.request(ctx, "status", timeout_s=REPLY_S).ok
                    status_s.append(time.monotonic() - t)
        # a raw client that sends half a ZMTP greeting and stalls, and one that floods garbage
        stalled = socket.create_connection((host, port), timeout=2)
        stalled.sendall(b"\xff\x00\x00\x00\x00\x00\x00\x00\x01\x7f")
        with socket.create_connection((host, port), timeout=2) as flood:
            try:
                flood.sendall(b"\x00" * (1 << 20))
            except OSError:
                pass                                   # ZeroMQ may close it mid-way
        t = time.monotonic()
        assert daemon.request(ctx, "status", timeout_s=REPLY_S).ok
        status_s.append(time.monotonic() - t)
        # within its limits, but 100 s of frame sets at 20 Hz: refused before it starts, not waited for
        t = time.monotonic()
        reply = daemon.request(ctx, "calibrate-subject", {"frames": 2000}, timeout_s=REPLY_S)
        assert time.monotonic() - t < 1.0 and (reply.ok, reply.code) == (False, "bad-args"), reply
        assert reply.message.startswith("calibrate-subject: frames: 2000 frame sets take ") and \
            "at most 30 s of them" in reply.message, reply.message
        job = daemon.job(ctx, "calibrate-subject", {"frames": 20})
        assert job["state"] in ("done", "failed"), job          # one second of a walk: labelled, or said why
        print(f"\ncalibrate-subject frames=20: {job['result'] or job['error']}")
        stalled.close()
        dealer.close()
        frames = poses.stop()
        elapsed = time.monotonic() - start
        rss_after = _rss_kb(daemon.process.pid)
        assert daemon.process.poll() is None, daemon.log()
        assert daemon.stop() == 0, daemon.log()
    ctx.destroy(linger=0)
    assert "Traceback" not in "".join(daemon.log_lines), daemon.log()
    print(f"\n{n} broken requests answered in {elapsed:.1f} s: {dict(sorted(codes.items()))}; status "
          f"during: median {1e3 * statistics.median(status_s):.1f} ms, max {1e3 * max(status_s):.1f} ms "
          f"({len(status_s)} asked)")
    assert elapsed < 120
    assert len(frames) > 20 * elapsed / 4, "poses stopped coming"
    gaps = [(a, b) for a, b in zip(frames, frames[1:]) if b != a + 1]
    assert not gaps, f"the subscriber saw gaps in the frame numbers: {gaps[:5]}"
    print(f"an independent subscriber saw {len(frames)} poses, frames {frames[0]}-{frames[-1]}, no gap")
    print("RSS before → after the fuzz, MB: " + ", ".join(
        f"{name}[{pid}] {kb / 1024:.0f} → {rss_after.get(pid, ('', 0))[1] / 1024:.0f}"
        for pid, (name, kb) in rss_before.items()))
    grown = {pid: rss_after[pid][1] / kb for pid, (_, kb) in rss_before.items() if pid in rss_after}
    assert len(grown) == len(rss_before) and max(grown.values()) <= 1.10, grown


def _children(pid: int) -> list[int]:
    kids = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            kids += [int(k) for k in open(f"/proc/{pid}/task/{task}/children").read().split()]
        except OSError:
            continue
    return kids + [g for k in kids for g in _children(k)]


def _rss_kb(pid: int) -> dict[int, tuple[str, int]]:
    """Name and VmRSS (kB) of ``pid`` and of every process below it."""
    out = {}
    for p in [pid] + _children(pid):
        try:
            status = open(f"/proc/{p}/status").read()
        except OSError:
            continue
        out[p] = (status.split("Name:")[1].split()[0], int(status.split("VmRSS:")[1].split()[0]))
    return out


class _Poses(threading.Thread):
    """An independent subscriber to ``pose``: the frame numbers it receives, while the fuzzer runs."""

    def __init__(self, ctx: zmq.Context, endpoint: str):
        super().__init__(daemon=True)
        self.sub = subscriber(ctx, endpoint, messages.POSE, RCVHWM=0)
        self.frames: list[int] = []
        self.stopping = threading.Event()
        self.first = threading.Event()
        self.start()

    def run(self) -> None:
        while not self.stopping.is_set():
            if self.sub.poll(50):
                self.frames.append(json.loads(self.sub.recv_multipart()[1])["frame"])
                self.first.set()

    def stop(self) -> list[int]:
        self.stopping.set()
        self.join(2)
        self.sub.close()
        return self.frames
