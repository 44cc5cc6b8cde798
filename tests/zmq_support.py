"""Helpers for tests over real ZeroMQ sockets on loopback (ports chosen by the system, never hard-coded)."""

from __future__ import annotations

import time

import zmq

LOOPBACK_ANY = "tcp://127.0.0.1:*"


def subscriber(ctx: zmq.Context, endpoint: str, *topics: bytes, **options: int) -> zmq.Socket:
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    for option, value in options.items():
        sub.setsockopt(getattr(zmq, option), value)
    for topic in topics or (b"",):
        sub.setsockopt(zmq.SUBSCRIBE, topic)
    sub.connect(endpoint)
    return sub


def until_subscribed(publish, sub: zmq.Socket, *, timeout_s: float) -> list[bytes]:
    """Publish (``publish()``) until ``sub`` receives a message (the subscription has reached the publisher),
    and return that message."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        publish()
        if sub.poll(20):
            return sub.recv_multipart()
    raise TimeoutError(f"no message within {timeout_s} s")
