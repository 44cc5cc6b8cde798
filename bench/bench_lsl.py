"""The LSL bridge's cost: the latency it adds and the CPU it takes, at 200 Hz.

As ``bench/bench_qtm_rt.py`` does for the QTM RT bridge: the daemon's own messages of ``mocapd run --sim``, captured
once, are published again from this process at ``--rate-hz`` Hz; ``mocapd lsl`` pushes them into its two outlets, and
a ``pylsl`` inlet in this process pulls the markers stream (discovery on this host, in a session of the
benchmark's own). The latency is from the ``markers`` message's ``t_publish_ns`` to the sample pulled (the sample
is found by its timestamp, the frame's trigger time on LSL's clock). The bridge's CPU (cores) is read from /proc
over the run. One line per run, then the medians.

    .venv/bin/python bench/bench_lsl.py [--rate-hz 200] [--seconds 10] [--runs 3]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pylsl
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from bench_daemon import process_cpu_s  # noqa: E402
from bench_qtm_rt import Publisher, capture  # noqa: E402


def pull(seconds: float) -> list[tuple[float, int]]:
    """``(timestamp, t_receive_ns)`` of each markers sample pulled for ``seconds``."""
    (info,) = pylsl.resolve_byprop("name", "mocapd-markers", minimum=1, timeout=10.0)
    inlet = pylsl.StreamInlet(info)
    inlet.open_stream(timeout=5.0)
    got = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        _, t = inlet.pull_sample(timeout=0.1)
        if t is not None:
            got.append((t, time.monotonic_ns()))
    inlet.close_stream()
    return got


def run_once(pairs, description, rate: float, seconds: float) -> tuple[float, float, float, int, int]:
    """p50, p99 (ms) of the latency, the bridge's CPU (cores), samples pulled, frames published meanwhile."""
    with zmq.Context() as ctx:
        publisher = Publisher(ctx, pairs, description, rate).start()
        bridge = subprocess.Popen(
            [sys.executable, "-m", "mocapd.daemon.cli.main", "lsl", "--publish", publisher.endpoint,
             "--rate-hz", str(rate)],
            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )  # fmt: skip
        try:
            for line in bridge.stderr:
                if "outlets " in line:
                    break
            threading.Thread(target=lambda: [None for _ in bridge.stderr], daemon=True).start()
            cpu0, t0 = process_cpu_s(bridge.pid), time.monotonic()
            got = pull(seconds)
            cpu = (process_cpu_s(bridge.pid) - cpu0) / (time.monotonic() - t0)
        finally:
            bridge.terminate()
            bridge.wait(10)
            publisher.stop()
    frames = sorted(publisher.triggers)
    triggers = np.array([publisher.triggers[f] for f in frames])
    nearest = np.abs(np.array([t for t, _ in got])[:, None] * 1e9 - triggers[None, :]).argmin(axis=1)
    latency_ms = np.array([(r - publisher.sent[frames[i]]) / 1e6 for (_, r), i in zip(got, nearest)])
    received = [frames[i] for i in nearest]
    expected = received[-1] - received[0] + 1 if received else 0
    return float(np.percentile(latency_ms, 50)), float(np.percentile(latency_ms, 99)), cpu, len(got), expected


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rate-hz", type=float, default=200.0)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--runs", type=int, default=3)
    args = p.parse_args()
    sys.setswitchinterval(0.0005)  # the publisher thread and the inlet share this process
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "lsl_api.cfg"
        cfg.write_text(f"[multicast]\nResolveScope = machine\n[lab]\nSessionID = mocapd-bench-{os.getpid()}\n")
        os.environ["LSLAPICFG"] = str(cfg)
        pairs, description = capture(Path(tmp))
        results = []
        for i in range(args.runs):
            r = run_once(pairs, description, args.rate_hz, args.seconds)
            results.append(r)
            print(f"run {i + 1}: latency p50 {r[0]:.3f} ms, p99 {r[1]:.3f} ms; bridge CPU {r[2]:.2f} cores; "
                  f"{r[3]} of {r[4]} samples pulled")  # fmt: skip
    p50, p99, cpu = (float(np.median([r[k] for r in results])) for k in range(3))
    print(f"lsl bridge at {args.rate_hz:g} Hz ({len(pairs[0][1]['labelled'])} markers, {len(pairs[0][0]['segments'])} "
          f"segments, two outlets): t_publish → markers sample pulled p50 {p50:.3f} ms, p99 {p99:.3f} ms (medians "
          f"of {args.runs} runs of {args.seconds:g} s); bridge CPU {cpu:.2f} cores")  # fmt: skip


if __name__ == "__main__":
    main()
