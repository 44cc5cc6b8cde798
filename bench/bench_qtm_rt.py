"""The QTM RT bridge's cost: the latency it adds and the CPU it takes, at 200 Hz.

The daemon's own messages (``pose``, ``markers``, ``description`` of ``mocapd run --sim``: the bundled walk, about
40 labelled markers and 10 segments) are captured once, then published again from this process on a PUB socket at
``--rate-hz`` Hz, each with its frame number and ``t_publish_ns`` of the moment it is sent, so that the bridge sees a
200 Hz stream without a 200 Hz daemon on the machine. ``mocapd qtm-rt`` subscribes to it, and Qualisys's Python
SDK (``qtm-rt``) streams 3D and 6D at all frames from it, and a plain ZeroMQ subscriber in this process
receives the same messages meanwhile (what the ZeroMQ hop alone costs here, for comparison). The latency is from
the ``markers`` message's ``t_publish_ns`` (the later of a frame's two) to the data packet's arrival in the SDK's
callback: the ZeroMQ hop to the bridge, the bridge's parse, encode and send, and the SDK's own parse. The bridge's
CPU (cores: 1.00 is one core busy) is read from /proc over the run. One line per run, then the medians.

    .venv/bin/python bench/bench_qtm_rt.py [--rate-hz 200] [--seconds 10] [--runs 3]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import orjson
import qtm_rt
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_daemon import process_cpu_s  # noqa: E402
from daemon_support import SMALL, SYNC, DaemonProcess  # noqa: E402

CAPTURE_FRAMES = 40
BOUND = re.compile(r"qtm-rt bound to (\S+):(\d+)")


def capture(tmp: Path) -> tuple[list[tuple[dict, dict]], dict]:
    """``CAPTURE_FRAMES`` frames' ``(pose, markers)`` objects and a ``description`` of ``mocapd run --sim``."""
    frames: dict[int, dict] = {}
    description = None
    with DaemonProcess(tmp, scenario=SMALL, extra=SYNC) as daemon, zmq.Context() as ctx:
        sub = ctx.socket(zmq.SUB)
        for topic in (b"pose", b"markers", b"description"):
            sub.setsockopt(zmq.SUBSCRIBE, topic)
        sub.connect(daemon.endpoints["publish"])
        while description is None or sum(len(f) == 2 for f in frames.values()) < CAPTURE_FRAMES:
            topic, body = sub.recv_multipart()
            message = orjson.loads(body)
            if topic == b"description":
                description = message
            elif message["segments" if topic == b"pose" else "labelled"]:
                frames.setdefault(message["frame"], {})[topic] = message
        sub.close(0)
    pairs = [(f[b"pose"], f[b"markers"]) for f in frames.values() if len(f) == 2]
    return pairs[:CAPTURE_FRAMES], description


class Publisher:
    """Publishes the captured frames again, round and round, at ``rate`` Hz, renumbered; :attr:`sent` has each
    frame's ``t_publish_ns`` (of its ``markers`` message), :attr:`triggers` each frame's ``t_trigger_ns``."""

    def __init__(self, ctx: zmq.Context, pairs, description, rate: float):
        self.socket = ctx.socket(zmq.PUB)
        self.socket.bind("tcp://127.0.0.1:*")
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.pairs, self.description, self.period_ns = pairs, orjson.dumps(description), int(1e9 / rate)
        self.sent: dict[int, int] = {}
        self.triggers: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Publisher:
        self._thread.start()
        return self

    def _run(self) -> None:
        n, next_ns, next_description = 0, time.monotonic_ns(), 0
        while not self._stop.is_set():
            now = time.monotonic_ns()
            if now < next_ns:
                time.sleep((next_ns - now) / 1e9)
                continue
            if now >= next_description:
                self.socket.send_multipart([b"description", self.description])
                next_description = now + 1_000_000_000
            pose, markers = self.pairs[n % len(self.pairs)]
            for topic, message in ((b"pose", pose), (b"markers", markers)):
                message = {**message, "frame": n, "t_trigger_ns": next_ns, "t_publish_ns": time.monotonic_ns()}
                self.socket.send_multipart([topic, orjson.dumps(message)])
            self.sent[n], self.triggers[n] = message["t_publish_ns"], next_ns
            n += 1
            next_ns += self.period_ns

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.socket.close(0)


async def stream(port: int, seconds: float) -> list[tuple[int, int]]:
    """``(frame, t_receive_ns)`` of each packet the SDK receives streaming 3D and 6D for ``seconds``."""
    connection = await qtm_rt.connect("127.0.0.1", port=port)
    got = []
    await connection.stream_frames(
        components=["3d", "6d"], on_packet=lambda p: got.append((p.framenumber, time.monotonic_ns()))
    )
    await asyncio.sleep(seconds)
    await connection.stream_frames_stop()
    connection.disconnect()
    return got


def direct(ctx: zmq.Context, endpoint: str, stop: threading.Event, out: list[tuple[int, int]]) -> None:
    """``(frame, t_receive_ns)`` of each ``markers`` message a plain subscriber receives, until ``stop``."""
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"markers")
    sub.connect(endpoint)
    while not stop.is_set():
        if sub.poll(100):
            _, body = sub.recv_multipart()
            out.append((orjson.loads(body)["frame"], time.monotonic_ns()))
    sub.close(0)


def percentiles_ms(got: list[tuple[int, int]], sent: dict[int, int]) -> tuple[float, float]:
    latency_ms = np.array([(t - sent[f]) / 1e6 for f, t in got])
    return float(np.percentile(latency_ms, 50)), float(np.percentile(latency_ms, 99))


def run_once(pairs, description, rate: float, seconds: float) -> tuple[float, ...]:
    """p50, p99 (ms) of the latency through the bridge, the bridge's CPU (cores), frames received, frames sent
    meanwhile, and p50, p99 (ms) of a plain subscriber's latency at the same time."""
    with zmq.Context() as ctx:
        publisher = Publisher(ctx, pairs, description, rate).start()
        stop, plain = threading.Event(), []
        bridge = subprocess.Popen(
            [sys.executable, "-m", "mocapd.daemon.cli.main", "qtm-rt", "--publish", publisher.endpoint,
             "--port", "0", "--rate-hz", str(rate)],
            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )  # fmt: skip
        try:
            port = None
            for line in bridge.stderr:
                if m := BOUND.search(line):
                    port = int(m.group(2))
                if "description: " in line:
                    break
            threading.Thread(target=lambda: [None for _ in bridge.stderr], daemon=True).start()
            watcher = threading.Thread(target=direct, args=(ctx, publisher.endpoint, stop, plain), daemon=True)
            watcher.start()
            cpu0, t0 = process_cpu_s(bridge.pid), time.monotonic()
            got = asyncio.run(stream(port, seconds))
            cpu = (process_cpu_s(bridge.pid) - cpu0) / (time.monotonic() - t0)
            stop.set()
            watcher.join()
        finally:
            bridge.terminate()
            bridge.wait(10)
            publisher.stop()
    frames = [f for f, _ in got]
    expected = frames[-1] - frames[0] + 1 if frames else 0
    return (*percentiles_ms(got, publisher.sent), cpu, len(got), expected, *percentiles_ms(plain, publisher.sent))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rate-hz", type=float, default=200.0)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--runs", type=int, default=3)
    args = p.parse_args()
    sys.setswitchinterval(0.0005)  # the publisher thread and the SDK's loop share this process
    with tempfile.TemporaryDirectory() as tmp:
        pairs, description = capture(Path(tmp))
    results = []
    for i in range(args.runs):
        r = run_once(pairs, description, args.rate_hz, args.seconds)
        results.append(r)
        print(f"run {i + 1}: latency p50 {r[0]:.3f} ms, p99 {r[1]:.3f} ms (a plain subscriber's meanwhile: "
              f"p50 {r[5]:.3f} ms, p99 {r[6]:.3f} ms); bridge CPU {r[2]:.2f} cores; "
              f"{r[3]} of {r[4]} frames received")  # fmt: skip
    p50, p99, cpu, _, _, d50, d99 = (float(np.median([r[k] for r in results])) for k in range(7))
    print(f"qtm-rt bridge at {args.rate_hz:g} Hz (3D + 6D, {len(pairs[0][1]['labelled'])} markers, "
          f"{len(pairs[0][0]['segments'])} segments): t_publish → SDK callback p50 {p50:.3f} ms, p99 {p99:.3f} ms "
          f"(a plain ZeroMQ subscriber's p50 {d50:.3f} ms, p99 {d99:.3f} ms; medians of {args.runs} runs of "
          f"{args.seconds:g} s); bridge CPU {cpu:.2f} cores")  # fmt: skip


if __name__ == "__main__":
    main()
