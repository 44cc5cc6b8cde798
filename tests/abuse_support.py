"""Abuse of the control socket, for the fuzz test (tests/wire/test_control_fuzz.py) and the soak benchmark
(bench/bench_soak.py): every command of protocol.md with wrong types, numbers out of range, huge and deeply nested
JSON, garbage bytes and multipart junk, wrong tokens and writes outside the daemon's folders, sent from REQ and
DEALER clients (and DEALERs that leave out the delimiter), and raw TCP clients that do not speak ZMTP; and the memory
of the daemon's processes."""

from __future__ import annotations

import json
import os
import random
import socket
from urllib.parse import urlsplit

import zmq

from mocapd.daemon.service.control import COMMANDS
from mocapd.daemon.wire import messages

MAX_REQUEST_BYTES = 65536
"""``control.max_request_bytes`` (its default)."""


def _bad_values(rng: random.Random) -> list:
    return [
        None,
        True,
        -1,
        0,
        -5,
        10**9,
        99999999999999999999999,
        10**300,
        1e308,
        -1e-300,
        "",
        "x" * 5000,
        [],
        {},
        [[[[1]]]],
        rng.random() * 1e6,
    ]


def broken_requests(rng: random.Random, token: str) -> list[list[bytes]]:
    """Multipart bodies (what follows the delimiter), each of which must get an error reply, in ``rng``'s order; the
    act commands' carry ``token`` (the daemon's: they get as far as their arguments), and some a wrong one or none."""
    out: list[list[bytes]] = []

    def body(cmd: str, args: dict | None = None) -> list[bytes]:
        signed = {"token": token} if COMMANDS[cmd].act else {}
        return [json.dumps({"cmd": cmd, **({} if args is None else {"args": args}), **signed}).encode()]

    for command in COMMANDS.values():
        if not command.act:
            out.append(body(command.name, {"verbose": 1}))
            continue
        if not command.args:  # record-stop (not recording: failed), shutdown: skipped
            if command.name == "record-stop":
                out.append(body(command.name, {}))
            out.append(body(command.name, {"x": 1}))
            continue
        for name, arg in command.args.items():
            for value in _bad_values(rng):
                if arg.of_type(value) and arg.within(value):
                    continue  # a valid value would start the command
                args = {"seconds": 5.0} if command.name == "calibrate-wand" and name != "seconds" else {}
                out.append(body(command.name, {**args, name: value}))
        out.append(body(command.name, {"nope": 1}))
        if command.required:
            out.append(body(command.name))
    signed = token.encode()
    deep = b'{"cmd": "status", "args": {"a": ' + b"[" * 2000 + b"]" * 2000 + b"}}"
    out += [
        [deep],
        [b"[" * 50000],
        [b'{"cmd": "calibrate-subject", "args": {"frames": NaN}}'],
        [b'{"cmd": "record-start", "args": {"name": ' + b"9" * 5000 + b"}}"],
        [b'{"cmd": "status", "pad": "' + b"x" * (MAX_REQUEST_BYTES + 1) + b'"}'],
        [b'{"cmd": "status", "pad": "' + b"x" * (3 << 20) + b'"}'],
        [b""],
        [b"\xff\xfe\x00garbage"],
        [bytes(rng.getrandbits(8) for _ in range(300))],
        [b"null"],
        [b'"status"'],
        [b'{"cmd": 7}'],
        [b'{"cmd": "status", "args": []}'],
        [b'{"cmd": "status", "schema_version": "9.0"}'],
        [b'{"cmd": "reboot"}'],
        [messages.request("status"), b"junk"],
        [b"a", b"b", b"c"],
        [b'{"cmd": "load-subject", "args": {"path": "\\udbff"}, "token": "%s"}' % signed],  # a lone surrogate
        [b'{"cmd": "load-calibration", "args": {"path": "a\\u0000b"}, "token": "%s"}' % signed],  # a NUL in a path
        [
            b'{"cmd": "calibrate-wand", "args": {"seconds": 5, "output": "\\udbff/c.toml"}, "token": "%s"}' % signed
        ],  # echoed back
        [messages.request("load-subject", {"path": "/dev/zero"}, token=token)],
        [messages.request("load-calibration", {"path": "/nonexistent/c.toml"}, token=token)],
        [messages.request("shutdown")],
        [messages.request("shutdown", token=token[::-1])],  # unauthorized
        [messages.request("record-start", {"name": "fuzz"}, token="")],
        [messages.request("calibrate-wand", {"seconds": 5, "output": "../up.toml"}, token=token)],
        [messages.request("calibrate-wand", {"seconds": 5, "output": "/etc/mocapd-fuzz.toml"}, token=token)],
        [messages.request("record-start", {"name": ".."}, token=token)],
    ]
    rng.shuffle(out)
    return out


class Abuser:
    """Sends broken requests to the control socket at ``endpoint``, in turn from a new REQ socket, from one DEALER
    with the delimiter, and (where the body has no empty frame) from that DEALER without it; and garbage from raw TCP
    clients. Every reply must come within ``reply_s`` (AssertionError naming the request otherwise)."""

    def __init__(self, ctx: zmq.Context, endpoint: str, *, reply_s: float):
        self.ctx, self.endpoint, self.reply_s = ctx, endpoint, reply_s
        self.host, self.port = urlsplit(endpoint).hostname, urlsplit(endpoint).port
        self.dealer = ctx.socket(zmq.DEALER)
        self.dealer.setsockopt(zmq.LINGER, 0)
        self.dealer.connect(endpoint)
        self.sent = 0
        self.codes: dict[str, int] = {}
        """Replies by error code."""

    def send(self, body: list[bytes]) -> messages.Reply:
        """Send ``body`` the next way round; its reply, which must be an error other than ``internal``."""
        self.sent += 1
        bare = b"" not in body  # an empty frame would be the delimiter
        kind = ("req", "dealer", "dealer-bare")[self.sent % 3] if bare else ("req", "dealer")[self.sent % 2]
        if kind == "req":
            with self.ctx.socket(zmq.REQ) as req:
                req.setsockopt(zmq.LINGER, 0)
                req.connect(self.endpoint)
                req.send_multipart(body)
                reply = self._reply(req, body)
                assert len(reply) == 1
        elif kind == "dealer":
            self.dealer.send_multipart([b"", *body])
            empty, *reply = self._reply(self.dealer, body)
            assert empty == b"" and len(reply) == 1
        else:  # no delimiter: answered as one frame
            self.dealer.send_multipart(body)
            reply = self._reply(self.dealer, body)
            assert len(reply) == 1
            assert "no empty delimiter frame" in messages.parse_reply(reply[0]).message
        answer = messages.parse_reply(reply[0])
        assert not answer.ok and answer.code in messages.ERROR_CODES and answer.code != "internal", (
            body[0][:80],
            answer,
        )
        self.codes[answer.code] = self.codes.get(answer.code, 0) + 1
        return answer

    def _reply(self, sock: zmq.Socket, body: list[bytes]) -> list[bytes]:
        assert sock.poll(int(self.reply_s * 1000)), f"no reply within {self.reply_s} s to {[f[:80] for f in body]}"
        return sock.recv_multipart()

    def raw_garbage(self, rng: random.Random) -> None:
        """A raw TCP client that sends random bytes (not ZMTP: ZeroMQ drops it) and goes."""
        with socket.create_connection((self.host, self.port), timeout=2) as raw:
            raw.sendall(bytes(rng.getrandbits(8) for _ in range(rng.choice((1, 10, 64, 4096)))))

    def close(self) -> None:
        self.dealer.close()


def _children(pid: int) -> list[int]:
    kids = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            kids += [int(k) for k in open(f"/proc/{pid}/task/{task}/children").read().split()]
        except OSError:
            continue
    return kids + [g for k in kids for g in _children(k)]


def rss_kb(pid: int) -> dict[int, tuple[str, int]]:
    """Name and VmRSS (kB) of ``pid`` and of every process below it."""
    out = {}
    for p in [pid] + _children(pid):
        try:
            status = open(f"/proc/{p}/status").read()
        except OSError:
            continue
        out[p] = (status.split("Name:")[1].split()[0], int(status.split("VmRSS:")[1].split()[0]))
    return out
