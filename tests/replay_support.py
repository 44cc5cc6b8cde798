"""Replaying a recorded session in the test's process, and what a replay's messages must share with the live ones."""

from __future__ import annotations

import argparse
import json
import threading
import time

import zmq
from zmq_support import probed

from mocapd.daemon.cli import replay
from mocapd.daemon.wire import messages

VARYING = ("t_publish_ns", "mode", "recording")
"""What a replay may say differently: when, and that it is a replay."""


def replayed(session_dir, config_path, *, speed: str = "max", frames: bool = False) -> tuple[list[list[bytes]], float]:
    """Replay in this process; every message published, and how long it took (s)."""
    args = argparse.Namespace(
        session=session_dir, speed=speed, config=config_path, calibration=None, subject=None, frames=frames
    )
    runtime = replay.build(args)
    ctx = zmq.Context()
    sub = probed(ctx, runtime.processor.endpoint, runtime.processor.publish, messages.POSE, messages.MARKERS, RCVHWM=0)
    got: list[list[bytes]] = []
    start = time.monotonic()
    runtime.start()
    done = threading.Event()
    threading.Thread(target=lambda: (runtime.wait(), done.set()), daemon=True).start()
    while not done.is_set() or sub.poll(200):
        if sub.poll(50):
            got.append(sub.recv_multipart())
    elapsed = time.monotonic() - start
    sub.close()
    ctx.destroy(linger=0)
    assert not runtime.failed
    return got, elapsed


def content(frames: list[bytes]) -> tuple[bytes, dict]:
    topic, body = frames[0], json.loads(frames[1])
    for key in VARYING:
        body.pop(key, None)
    if topic == messages.POSE:
        body.pop("cameras")  # the counters are the recorded ones (a test compares them apart)
    return topic, body
