"""The browser display's cost (issue 25), with ``mocapd web`` at its default display rate (60 Hz).

1. Latency added by the display path, as bench_qtm_rt.py and bench_lsl.py measure their bridges': the daemon's own
   messages (``pose``, ``markers``, ``description`` of ``mocapd run --sim``) captured once, then published again
   from this process at ``--rate-hz`` (200) Hz, each with the ``t_publish_ns`` of the moment it is sent, so that
   the display sees a 200 Hz daemon without the simulator's rendering on the machine. WebSocket clients in this
   process (``--browsers``, 3) read every message, as a page does, and each pose's latency is its arrival here
   minus its ``t_publish_ns`` (both CLOCK_MONOTONIC, one host): the PUB socket, the web process's subscriber, its
   pacing and JSON, the WebSocket. Beside them, a plain ZeroMQ subscriber receives the same poses (what the hop
   alone costs here). p50 and p99 of ``--runs`` runs of ``--seconds``, and the web process's CPU over each (cores,
   from /proc): the goals are p99 at most 5 ms and at most 0.15 core with 3 browsers.
2. Frames drawn per second by the page in headless Chromium (Debian's, with SwiftShader's WebGL), at
   ``--viewport`` sizes, on the same stream as part 1: the page's own counter of animation frames drawn, over 5 s
   (the goal: the display's 60 Hz), beside the animation frames a blank page gets in the same browser (what the
   machine allows at that moment).
3. The daemon's own figures (bench_daemon.py's measure and line: ``mocapd run --sim`` at ``--rate-hz`` in its own
   process, with ``pipeline.realtime_priority`` 20 and ``cpu_latency_us`` 0, as bench_daemon.py has them by
   default) without a display, and with ``mocapd web`` and
   ``--clients`` (10) WebSocket clients, one of which never reads (a raw socket that opened the WebSocket): they
   should not change, since the daemon's PUB socket never waits for anyone.

    .venv/bin/python bench/bench_web.py [--rate-hz 200] [--seconds 10] [--runs 3] [--browsers 3] [--clients 10]
        [--viewport 800x500 1280x800] [--scenario TOML]

The machine is shared: read the ratios of the runs taken together, not one run's absolute figures.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # its browser_support

import aiohttp
import bench_daemon  # noqa: E402  (bench/ is on the path when run as a script)
import numpy as np
import zmq
from bench_daemon import Daemon, line, measure, process_cpu_s
from bench_qtm_rt import Publisher, capture
from browser_support import launch

PIPELINE = "realtime_priority = 20\ncpu_latency_us = 0\n"
"""The daemon's [pipeline] as bench_daemon.py runs it by default (and systemd/mocapd.toml has it)."""
WARM_S = 3.0
"""After the first pose, the runs wait this long (the subject calibrated, the caches warm)."""


class Web:
    """``mocapd web`` of the daemon publishing at ``publish`` (and, for the controls, at ``control`` with its control
    token in ``token_path``), on a port the system chooses, with a fresh operator token; :attr:`url`."""

    def __init__(self, publish: str, control: str | None = None, token_path: Path | None = None):
        controls = ["--control", control, "--token-file", str(token_path)] if control else []
        self.process = subprocess.Popen(
            [sys.executable, "-m", "mocapd.daemon.cli.main", "web", "--port", "0", "--publish", publish] + controls,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        self.url = re.search(r"view at (\S+)", self.process.stdout.readline()).group(1)
        self.ws_url = self.url.replace("http://", "ws://") + "ws"

    def cpu_s(self) -> float:
        return process_cpu_s(self.process.pid)

    def stop(self) -> None:
        self.process.terminate()
        self.process.wait(10)


class Clients(threading.Thread):
    """``n`` WebSocket clients of ``web`` in a thread's event loop, each reading every message and keeping, per pose,
    its arrival minus its ``t_publish_ns`` (ns) in :attr:`latency_ns` while :attr:`measuring`; with ``stalled``, one
    more that opens the WebSocket on a raw socket and never reads."""

    def __init__(self, web: Web, n: int, *, stalled: bool = False):
        super().__init__(daemon=True)
        self.web, self.n, self.stalled = web, n, stalled
        self.latency_ns: list[tuple[int, int]] = []
        """(frame, arrival - t_publish_ns) of each pose each client received."""
        self.poses = [0] * n
        self.measuring = False
        self.ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._stopping: asyncio.Event | None = None

    def run(self) -> None:
        self._loop.run_until_complete(self._main())

    async def _main(self) -> None:
        self._stopping = asyncio.Event()
        host, port = re.match(r"http://([^:/]+):(\d+)/", self.web.url).groups()
        if self.stalled:
            _, writer = await asyncio.open_connection(host, int(port))
            writer.write(
                f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n".encode()
            )
        async with aiohttp.ClientSession() as session:
            readers = [asyncio.create_task(self._read(session, i)) for i in range(self.n)]
            self.ready.set()
            await self._stopping.wait()
            for r in readers:
                r.cancel()
            await asyncio.gather(*readers, return_exceptions=True)

    async def _read(self, session: aiohttp.ClientSession, i: int) -> None:
        async with session.ws_connect(self.web.ws_url) as ws:
            async for message in ws:
                received_ns = time.monotonic_ns()
                body = json.loads(message.data)
                if "joint_angles_deg" in body:  # a pose
                    self.poses[i] += 1
                    if self.measuring:
                        self.latency_ns.append((body["frame"], received_ns - body["t_publish_ns"]))

    def stop(self) -> None:
        self._loop.call_soon_threadsafe(self._stopping.set)
        self.join(10)


class Direct(threading.Thread):
    """A plain subscriber to the daemon's poses, beside the display: per frame, its arrival here minus its
    ``t_publish_ns`` (ns) in :attr:`latency_ns` while :attr:`measuring`."""

    def __init__(self, ctx: zmq.Context, endpoint: str):
        super().__init__(daemon=True)
        self.sub = ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.RCVHWM, 0)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"pose")
        self.sub.connect(endpoint)
        self.latency_ns: dict[int, int] = {}
        self.measuring, self.stopping = False, threading.Event()

    def run(self) -> None:
        while not self.stopping.is_set():
            if self.sub.poll(100):
                frames = self.sub.recv_multipart()
                received_ns, pose = time.monotonic_ns(), json.loads(frames[1])
                if self.measuring:
                    self.latency_ns[pose["frame"]] = received_ns - pose["t_publish_ns"]
        self.sub.close()


def first_pose(daemon: Daemon, timeout_s: float = 90.0) -> None:
    """Wait until ``daemon`` publishes a pose (its subject calibrated); SystemExit when it does not in time."""
    first = Direct(zmq.Context.instance(), daemon.endpoints["publish"])
    first.measuring = True
    first.start()
    deadline = time.monotonic() + timeout_s
    while not first.latency_ns and time.monotonic() < deadline:
        time.sleep(0.1)
    first.stopping.set()
    if not first.latency_ns:
        raise SystemExit(f"bench_web: the daemon published no pose within {timeout_s} s")


def wait_for_poses(clients: Clients, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(clients.poses) and time.monotonic() < deadline:
        time.sleep(0.1)
    if not all(clients.poses):
        raise SystemExit(f"bench_web: no pose reached the clients within {timeout_s} s")
    time.sleep(WARM_S)


def display_path(web: Web, clients: Clients, direct: Direct, seconds: float) -> dict:
    """One run of part 1: the latency of the poses the clients received over ``seconds``, that of the same poses at
    the plain subscriber, the difference (what the display path adds), the rates, and the web process's CPU."""
    clients.latency_ns.clear()
    direct.latency_ns.clear()
    cpu0, t0 = web.cpu_s(), time.monotonic()
    clients.measuring = direct.measuring = True
    time.sleep(seconds)
    clients.measuring = direct.measuring = False
    cpu, elapsed = web.cpu_s() - cpu0, time.monotonic() - t0
    shown = [(ns, direct.latency_ns[frame]) for frame, ns in clients.latency_ns if frame in direct.latency_ns]
    ws, plain = (np.array(column) / 1e6 for column in zip(*shown))
    return {
        "p50": float(np.percentile(ws, 50)),
        "p99": float(np.percentile(ws, 99)),
        "max": float(ws.max()),
        "direct_p50": float(np.percentile(plain, 50)),
        "direct_p99": float(np.percentile(plain, 99)),
        "added_p50": float(np.percentile(ws - plain, 50)),
        "added_p99": float(np.percentile(ws - plain, 99)),
        "rate": len(clients.latency_ns) / clients.n / elapsed,
        "daemon_rate": len(direct.latency_ns) / elapsed,
        "cpu": cpu / elapsed,
    }


def per_second(page, counter: str, seconds: float) -> float:
    """How fast the page's ``counter`` (a JavaScript expression) grows, per second over ``seconds``."""
    d0, t0 = page.evaluate(counter), time.monotonic()
    page.wait_for_timeout(seconds * 1000)
    return (page.evaluate(counter) - d0) / (time.monotonic() - t0)


def frames_drawn(url: str, viewport: str, seconds: float = 5.0) -> tuple[float, float]:
    """Frames drawn per second by the page at ``viewport`` (``WxH``), by its own counter, and the animation frames
    a blank page of the same size gets in the same browser just after (what the machine gives now: 60 a second in
    headless chromium on free processors)."""
    from playwright.sync_api import sync_playwright

    width, height = map(int, viewport.split("x"))
    with sync_playwright() as p:
        browser = launch(p)
        page = browser.new_page(viewport={"width": width, "height": height})
        page.goto(url)
        page.wait_for_function("window.mocapdDisplay && mocapdDisplay.state.pose", timeout=30_000)
        page.wait_for_timeout(1000)
        drawn = per_second(page, "mocapdDisplay.state.drawn", seconds)
        page.close()
        blank = browser.new_page(viewport={"width": width, "height": height})
        blank.set_content("<script>window.n = 0; (function f() { n++; requestAnimationFrame(f); })();</script>")
        baseline = per_second(blank, "n", seconds)
        browser.close()
    return drawn, baseline


class DaemonWithDisplay(Daemon):
    """bench_daemon's daemon, with ``mocapd web`` beside it and :data:`CLIENTS` WebSocket clients, one of which
    never reads, from its first pose (the subject calibrated standing at start, undisturbed) until it stops."""

    CLIENTS = 10

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        first_pose(self)
        self.web = Web(self.endpoints["publish"], self.endpoints["control"], self.token_path)
        self.clients = Clients(self.web, self.CLIENTS - 1, stalled=True)
        self.clients.start()
        wait_for_poses(self.clients)

    def stop(self) -> None:
        self.clients.stop()
        self.web.stop()
        super().stop()


@contextlib.contextmanager
def replayed(rate_hz: float) -> Iterator[tuple[Web, str]]:
    """``mocapd web`` on the daemon's captured frames published again at ``rate_hz``, and their endpoint."""
    with tempfile.TemporaryDirectory() as tmp:
        pairs, description = capture(Path(tmp))
    publisher = Publisher(zmq.Context.instance(), pairs, description, rate_hz).start()
    web = Web(publisher.endpoint)
    try:
        yield web, publisher.endpoint
    finally:
        web.stop()
        publisher.stop()


def display_path_runs(web: Web, endpoint: str, args: argparse.Namespace) -> None:
    """Part 1: ``args.browsers`` clients of ``web`` and a plain subscriber of ``endpoint``, ``args.runs`` runs."""
    direct = Direct(zmq.Context.instance(), endpoint)
    direct.start()
    clients = Clients(web, args.browsers)
    try:
        clients.start()
        wait_for_poses(clients)
        runs = [display_path(web, clients, direct, args.seconds) for _ in range(args.runs)]
    finally:
        clients.stop()
        direct.stopping.set()
    for r in runs:
        print(
            f"display path at {args.rate_hz:.0f} Hz ({r['daemon_rate']:.0f} poses/s published), "
            f"{args.browsers} browsers: t_publish_ns -> WebSocket message received p50 {r['p50']:.2f} ms, "
            f"p99 {r['p99']:.2f} ms, max {r['max']:.1f} ms; the same poses at a plain subscriber p50 "
            f"{r['direct_p50']:.2f} ms, p99 {r['direct_p99']:.2f} ms; added by the display path p50 "
            f"{r['added_p50']:.2f} ms, p99 {r['added_p99']:.2f} ms; {r['rate']:.1f} poses/s to each "
            f"browser; web process CPU {r['cpu']:.3f} cores",
            flush=True,
        )
    print(
        f"display path, {len(runs)} runs: p99 median {np.median([r['p99'] for r in runs]):.2f} ms (goal "
        f"<= 5; added by the display p99 median {np.median([r['added_p99'] for r in runs]):.2f} ms), web "
        f"CPU median {np.median([r['cpu'] for r in runs]):.3f} cores (goal <= 0.15)",
        flush=True,
    )


def page_runs(web: Web, args: argparse.Namespace) -> None:
    """Part 2: the page's frames drawn per second at each of ``args.viewport``, ``args.runs`` runs, beside a blank
    page's."""
    for viewport in args.viewport:
        drawn, blank = zip(*(frames_drawn(web.url, viewport) for _ in range(args.runs)))
        print(
            f"chromium (SwiftShader) at {viewport}: frames drawn per second median {np.median(drawn):.1f} "
            f"(each: {', '.join(f'{d:.1f}' for d in drawn)}; goal: the display's 60), a blank page's "
            f"{np.median(blank):.1f} in the same browsers; the page's ratio to it, median "
            f"{np.median(np.divide(drawn, blank)):.2f}",
            flush=True,
        )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rate-hz", type=float, default=200.0, help="the daemon's trigger rate (default 200)")
    p.add_argument("--seconds", type=float, default=10.0, help="each run's measurement (s)")
    p.add_argument("--runs", type=int, default=3, help="runs of each part (default 3)")
    p.add_argument("--browsers", type=int, default=3, help="WebSocket clients of part 1 (default 3)")
    p.add_argument("--clients", type=int, default=10, help="WebSocket clients of part 3, one never reading")
    p.add_argument("--viewport", nargs="+", default=["800x500", "1280x800"], help="page sizes of part 2 (WxH)")
    p.add_argument("--scenario", type=Path, metavar="TOML", help="part 3's simulated world (docs/simulator.md)")
    p.add_argument("--parts", type=int, nargs="+", default=[1, 2, 3], help="which parts to run (default all)")
    args = p.parse_args()
    sys.setswitchinterval(0.0005)  # the publisher, the clients and the plain subscriber share this process
    if {1, 2} & set(args.parts):
        with replayed(args.rate_hz) as (web, endpoint):
            if 1 in args.parts:
                display_path_runs(web, endpoint, args)
            if 2 in args.parts:
                page_runs(web, args)
    if 3 in args.parts:
        DaemonWithDisplay.CLIENTS = args.clients
        ctx, figures = zmq.Context(), {}
        for label, cls in (
            ("without a display", Daemon),
            (f"with mocapd web and {args.clients} clients", DaemonWithDisplay),
        ):
            bench_daemon.Daemon = cls  # measure() starts the daemon it names
            figures[label] = []
            for _ in range(args.runs):
                r = measure(args.rate_hz, args.seconds, ctx, args.scenario, PIPELINE)
                figures[label].append(r)
                print(f"{label}: {line(r)}", flush=True)
        bench_daemon.Daemon = Daemon
        (a, without), (b, with_) = figures.items()
        med = {
            k: {f: float(np.median([r[f] for r in v])) for f in ("p50", "p99", "cpu_daemon")}
            for k, v in figures.items()
        }
        print(
            f"bench_daemon at {args.rate_hz:.0f} Hz, {args.runs} runs each, median: complete->pose received p50 "
            f"{med[a]['p50']:.2f} / {med[b]['p50']:.2f} ms, p99 {med[a]['p99']:.2f} / {med[b]['p99']:.2f} ms, daemon "
            f"CPU {med[a]['cpu_daemon']:.2f} / {med[b]['cpu_daemon']:.2f} cores, frame sets lost "
            f"{sum(r['lost'] for r in without)} / {sum(r['lost'] for r in with_)} ({a} / {b})",
            flush=True,
        )


if __name__ == "__main__":
    main()
