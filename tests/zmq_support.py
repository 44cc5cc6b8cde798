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


PROBE = b"probe"
"""A topic of the tests' own, published until a subscription has reached the publisher (:func:`probed`)."""


def probed(
    ctx: zmq.Context, endpoint: str, publish, *topics: bytes, timeout_s: float = 30.0, **options: int
) -> zmq.Socket:
    """A :func:`subscriber` to ``topics`` whose subscription has reached the publisher at ``endpoint``: probe
    messages go out through ``publish(message)`` until one arrives, then the probe topic is dropped and the probes
    still on their way are read, so that what comes next is the publisher's own (a publisher that starts at once, as
    a replay as fast as it goes, would otherwise send its first messages before the subscriber is connected)."""
    sub = subscriber(ctx, endpoint, *topics, PROBE, **options)
    until_subscribed(lambda: publish([PROBE, b"{}"]), sub, timeout_s=timeout_s)
    sub.setsockopt(zmq.UNSUBSCRIBE, PROBE)
    while sub.poll(100):
        assert sub.recv_multipart()[0] == PROBE
    return sub
