"""The control socket of a running ``mocapd run --sim`` under abuse, over real loopback sockets: every command of
protocol.md with wrong types, numbers out of range, huge and deeply nested JSON, garbage bytes and multipart junk,
from REQ and DEALER clients, and raw TCP clients that do not speak ZMTP. Every request is answered (none with
``internal``), ``status`` keeps answering meanwhile, and the daemon stays up and stops cleanly. Bounded in time:
every reply within :data:`REPLY_S`, the whole within two minutes. An independent subscriber checks that the poses
keep coming, with no gap in their frame numbers, and no process of the daemon grows by more than 10 %."""

from __future__ import annotations

import json
import random
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from abuse_support import Abuser, broken_requests, rss_kb
from daemon_support import SMALL, SYNC, DaemonProcess
from zmq_support import subscriber

from mocapd.daemon.wire import messages, token_file

pytestmark = pytest.mark.slow

FUZZ_S = 10.0
"""How long the requests are sent for, about (each round sends every broken request once, in another order)."""
REPLY_S = 5.0
"""The longest a reply may take (none of these requests starts any work)."""
STATUS_MS = 50.0
"""``status`` answers within this while the fuzz runs (issue 23), for all but one in a hundred requests: the test
process is not scheduled in real time, and on a shared machine one wait in a hundred may be its own."""


def test_every_broken_request_is_answered_and_the_daemon_stays_up(tmp_path):
    rng = random.Random(23)
    daemon = DaemonProcess(tmp_path, scenario=SMALL, extra=SYNC)
    ctx = zmq.Context()
    status_s: list[float] = []
    start = time.monotonic()
    with daemon:
        poses = _Poses(ctx, daemon.endpoints["publish"])
        assert poses.first.wait(60), "no pose within 60 s:\n" + daemon.log()
        time.sleep(2.0)  # past the first allocations
        rss_before = rss_kb(daemon.process.pid)
        start = time.monotonic()
        abuser = Abuser(ctx, daemon.endpoints["control"], reply_s=REPLY_S)
        host, port = abuser.host, abuser.port
        token = token_file.read(daemon.token_path)
        while time.monotonic() - start < FUZZ_S:
            for body in broken_requests(rng, token):
                abuser.send(body)
                if abuser.sent % 10 == 0:
                    abuser.raw_garbage(rng)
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
                pass  # ZeroMQ may close it mid-way
        t = time.monotonic()
        assert daemon.request(ctx, "status", timeout_s=REPLY_S).ok
        status_s.append(time.monotonic() - t)
        # within its limits, but 100 s of frame sets at 20 Hz: refused before it starts, not waited for
        t = time.monotonic()
        reply = daemon.request(ctx, "calibrate-subject", {"frames": 2000}, timeout_s=REPLY_S)
        assert time.monotonic() - t < 1.0 and (reply.ok, reply.code) == (False, "bad-args"), reply
        assert (
            reply.message.startswith("calibrate-subject: frames: 2000 frame sets take ")
            and "at most 30 s of them" in reply.message
        ), reply.message
        job = daemon.job(ctx, "calibrate-subject", {"frames": 20})
        assert job["state"] in ("done", "failed"), job  # one second of a walk: labelled, or said why
        print(f"\ncalibrate-subject frames=20: {job['result'] or job['error']}")
        after = daemon.request(ctx, "status", timeout_s=REPLY_S).result
        assert after["stages"]["control"]["unauthorized"] == abuser.codes["unauthorized"] > 0 and not after["recording"]
        assert not Path("/etc/mocapd-fuzz.toml").exists() and not (tmp_path.parent / "up.toml").exists()
        stalled.close()
        abuser.close()
        frames = poses.stop()
        elapsed = time.monotonic() - start
        rss_after = rss_kb(daemon.process.pid)
        assert daemon.process.poll() is None, daemon.log()
        assert daemon.stop() == 0, daemon.log()
    ctx.destroy(linger=0)
    assert "Traceback" not in "".join(daemon.log_lines), daemon.log()
    status_ms = 1e3 * np.array(status_s)
    print(
        f"\n{abuser.sent} broken requests answered in {elapsed:.1f} s: {dict(sorted(abuser.codes.items()))}; "
        f"status during: median {np.median(status_ms):.1f} ms, p99 {np.percentile(status_ms, 99):.1f} ms, "
        f"max {status_ms.max():.1f} ms ({len(status_ms)} asked)"
    )
    assert elapsed < 120
    assert np.percentile(status_ms, 99) <= STATUS_MS, "status was slow to answer under the fuzz"
    assert len(frames) > 20 * elapsed / 4, "poses stopped coming"
    gaps = [(a, b) for a, b in zip(frames, frames[1:]) if b != a + 1]
    assert not gaps, f"the subscriber saw gaps in the frame numbers: {gaps[:5]}"
    print(f"an independent subscriber saw {len(frames)} poses, frames {frames[0]}-{frames[-1]}, no gap")
    print(
        "RSS before → after the fuzz, MB: "
        + ", ".join(
            f"{name}[{pid}] {kb / 1024:.0f} → {rss_after.get(pid, ('', 0))[1] / 1024:.0f}"
            for pid, (name, kb) in rss_before.items()
        )
    )
    grown = {pid: rss_after[pid][1] / kb for pid, (_, kb) in rss_before.items() if pid in rss_after}
    assert len(grown) == len(rss_before) and max(grown.values()) <= 1.10, grown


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
