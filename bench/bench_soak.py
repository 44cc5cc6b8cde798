"""The control plane under a long abuse (issue 23): ``mocapd run --sim`` at 200 Hz for ``--seconds`` (10 minutes)
while a fuzzer sends it broken requests of every kind (tests/abuse_support.py: wrong types, numbers out of range,
huge and deeply nested JSON, garbage, multipart junk, raw TCP clients), ``--subscribers`` subscribers read every
pose, and a prober asks ``status`` ten times a second.

It reports the frame sets lost (frame numbers missing at a subscriber that reads everything, and pulses dropped
before the assembler), the latency from frames-complete to the pose received at that subscriber (p99), the gaps any
of the other subscribers saw, how long ``status`` took to answer (the issue's bound is 50 ms), the fuzzer's replies
by code, and the resident memory of each of the daemon's processes: after the warm-up, after three minutes, and at
the end (the growth from the three-minute mark on is what a leak would show). The daemon runs with real-time
scheduling as the example configuration has it (bench_daemon.py); the subscribers, the fuzzer and the prober share
this one normal process, as clients on the daemon's host would.

    .venv/bin/python bench/bench_soak.py [--seconds 600] [--rate-hz 200] [--subscribers 20] [--fuzz-rate-hz 100]
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zmq
from bench_daemon import Daemon, processes  # noqa: E402  (bench/ is on the path when run as a script)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from abuse_support import Abuser, broken_requests, rss_kb  # noqa: E402

from mocapd.daemon.cli.options import renamed  # noqa: E402
from mocapd.daemon.wire import messages, token_file  # noqa: E402

REPLY_S = 5.0
"""The longest the fuzzer waits for a reply (a longer wait is a hang: the run stops with it)."""
SETTLE_S = 180.0
"""Memory is compared from this far into the run on (the allocators and caches have settled)."""


class _Readers(threading.Thread):
    """``n`` subscribers to ``pose`` polled in one thread: the frame numbers each missed (gaps in what it received)."""

    def __init__(self, ctx: zmq.Context, endpoint: str, n: int):
        super().__init__(daemon=True)
        self.subs = []
        for _ in range(n):
            sub = ctx.socket(zmq.SUB)
            sub.setsockopt(zmq.RCVHWM, 0)
            sub.setsockopt(zmq.SUBSCRIBE, messages.POSE)
            sub.connect(endpoint)
            self.subs.append(sub)
        self.last = [None] * n
        self.missed = [0] * n
        self.received = [0] * n
        self.stopping = threading.Event()

    def run(self) -> None:
        poller = zmq.Poller()
        index = {}
        for i, sub in enumerate(self.subs):
            poller.register(sub, zmq.POLLIN)
            index[sub] = i
        while not self.stopping.is_set():
            for sub, _ in poller.poll(100):
                i = index[sub]
                while True:
                    try:
                        frame = json.loads(sub.recv_multipart(zmq.NOBLOCK)[1])["frame"]
                    except zmq.Again:
                        break
                    if self.last[i] is not None:
                        self.missed[i] += frame - self.last[i] - 1
                    self.last[i], self.received[i] = frame, self.received[i] + 1
        for sub in self.subs:
            sub.close()


class _Measured(threading.Thread):
    """The subscriber that measures: every pose's frame number and its latency from frames-complete (ns)."""

    def __init__(self, ctx: zmq.Context, endpoint: str):
        super().__init__(daemon=True)
        self.sub = ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.RCVHWM, 0)
        self.sub.setsockopt(zmq.SUBSCRIBE, messages.POSE)
        self.sub.connect(endpoint)
        self.frames: list[int] = []
        self.latency_ns: list[int] = []
        self.first = threading.Event()
        self.measuring = threading.Event()
        self.stopping = threading.Event()

    def run(self) -> None:
        while not self.stopping.is_set():
            if not self.sub.poll(100):
                continue
            parts = self.sub.recv_multipart()
            received_ns = time.monotonic_ns()
            self.first.set()
            if self.measuring.is_set():
                pose = json.loads(parts[1])
                self.frames.append(pose["frame"])
                self.latency_ns.append(received_ns - pose["t_complete_ns"])
        self.sub.close()


def _fuzz(abuser: Abuser, token: str, rate: float, stop: threading.Event, failure: list[BaseException]) -> None:
    """Broken requests (the act commands' with the daemon's ``token``, and some with a wrong one) at about ``rate`` a
    second until ``stop``; the first assertion that fails (a reply missing, wrong or ``internal``) goes into
    ``failure`` and ends the fuzz."""
    rng = random.Random(23)
    period, due = 1.0 / rate, time.monotonic()
    try:
        while not stop.is_set():
            for body in broken_requests(rng, token):
                if stop.is_set():
                    break
                abuser.send(body)
                if abuser.sent % 10 == 0:
                    abuser.raw_garbage(rng)
                due += period
                stop.wait(max(0.0, due - time.monotonic()))
    except (AssertionError, OSError, zmq.ZMQError) as e:
        failure.append(e)


def _probe(daemon: Daemon, ctx: zmq.Context, stop: threading.Event, out: list[float]) -> None:
    """``status`` every 0.1 s until ``stop``: how long each took to answer (s)."""
    while not stop.wait(0.1):
        t = time.monotonic()
        daemon.status(ctx)
        out.append(time.monotonic() - t)


def _mb(rss: dict[int, tuple[str, int]], pid: int) -> float:
    return rss.get(pid, ("", 0))[1] / 1024


def soak(args: argparse.Namespace) -> str:
    ctx = zmq.Context()
    with tempfile.TemporaryDirectory() as tmp:
        daemon = Daemon(args.rate_hz, Path(tmp), pipeline="realtime_priority = 20\ncpu_latency_us = 0\n")
        measured = _Measured(ctx, daemon.endpoints["publish"])
        readers = _Readers(ctx, daemon.endpoints["publish"], args.subscribers - 1)
        stop, failure, status_s = threading.Event(), [], []
        try:
            measured.start()
            readers.start()
            if not measured.first.wait(60):
                raise SystemExit("bench_soak: no pose within 60 s")
            time.sleep(3.0)  # the warm-up: first allocations, the subject identified
            before, rss_start, t0 = daemon.status(ctx), rss_kb(daemon.process.pid), time.monotonic()
            kinds = {pid: kind for kind, pid in processes(daemon.process.pid)}
            measured.measuring.set()
            abuser = Abuser(ctx, daemon.endpoints["control"], reply_s=REPLY_S)
            token = token_file.read(daemon.token_path)
            threads = [
                threading.Thread(target=_fuzz, args=(abuser, token, args.fuzz_rate_hz, stop, failure), daemon=True),
                threading.Thread(target=_probe, args=(daemon, ctx, stop, status_s), daemon=True),
            ]
            for t in threads:
                t.start()
            rss_settled = rss_start
            while time.monotonic() < t0 + args.seconds and not failure and daemon.process.poll() is None:
                time.sleep(1.0)
                if rss_settled is rss_start and time.monotonic() - t0 >= min(SETTLE_S, args.seconds / 2):
                    rss_settled = rss_kb(daemon.process.pid)
            stop.set()
            for t in threads:
                t.join(REPLY_S + 1)
            alive = daemon.process.poll() is None
            after, rss_end, elapsed = daemon.status(ctx), rss_kb(daemon.process.pid), time.monotonic() - t0
            abuser.close()
        finally:
            stop.set()
            measured.stopping.set()
            readers.stopping.set()
            measured.join(2)
            readers.join(2)
            daemon.stop()
    ctx.destroy(linger=0)
    if failure:
        raise SystemExit(f"bench_soak: the fuzz failed after {elapsed:.0f} s: {failure[0]}")
    frames = np.array(measured.frames)
    pulses = after["trigger"]["pulses"] - before["trigger"]["pulses"]
    dropped = sum(after["stages"]["trigger"][k] - before["stages"]["trigger"][k] for k in ("dropped", "stream_dropped"))
    lost = int(np.sum(np.diff(frames) - 1)) + dropped if frames.size else pulses
    lat = np.array(measured.latency_ns or [np.nan]) / 1e6
    status_ms = 1e3 * np.array(status_s or [np.nan])
    settled_s = min(SETTLE_S, args.seconds / 2)
    memory = ", ".join(
        f"{kinds.get(pid, name)} {_mb(rss_start, pid):.0f} → {_mb(rss_settled, pid):.0f} → {_mb(rss_end, pid):.0f} MB "
        f"({(_mb(rss_end, pid) / max(_mb(rss_settled, pid), 1e-9) - 1):+.1%} after {settled_s:.0f} s)"
        for pid, (name, _) in rss_start.items()
    )
    return (
        f"soak {elapsed:.0f} s at {args.rate_hz:.0f} Hz, 8 simulated cameras, daemon {'up' if alive else 'DEAD'}: "
        f"{lost} frame sets lost of {pulses} pulses; latency complete->pose received p50 "
        f"{np.percentile(lat, 50):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms; {args.subscribers} subscribers "
        f"(the other {args.subscribers - 1}: {sum(readers.received)} poses, at most {max(readers.missed, default=0)}"
        f" missed by one); status answered {status_ms.size} times: p50 {np.median(status_ms):.1f} ms, p99 "
        f"{np.percentile(status_ms, 99):.1f} ms, max {status_ms.max():.1f} ms (bound 50 ms); fuzzer: "
        f"{abuser.sent} broken requests all answered {dict(sorted(abuser.codes.items()))}; memory at warm-up → "
        f"{settled_s:.0f} s → end: {memory}"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=600.0, help="length of the soak (s)")
    renamed(p, "--rate-hz", "--rate", type=float, default=200.0, help="the trigger rate (Hz)")
    p.add_argument("--subscribers", type=int, default=20, help="subscribers to pose, the measuring one included")
    renamed(p, "--fuzz-rate-hz", "--fuzz-rate", type=float, default=100.0, help="broken requests a second, about")
    print(soak(p.parse_args()), flush=True)


if __name__ == "__main__":
    main()
