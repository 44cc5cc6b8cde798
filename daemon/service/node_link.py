"""The link between a camera node (``mocapd node``, :mod:`.node`) and the central daemon (:mod:`.nodes`): its typed,
versioned messages (:data:`NODE`, :mod:`mocapd.daemon.core.link`), carried over ZeroMQ, a node's DEALER connected to
the central daemon's ROUTER (docs/nodes.md says why). Centroids cross it, never pixels, and nothing pickled: the two
ends are different hosts.

A node sends :class:`NodeStatus` when it starts and every :data:`STATUS_INTERVAL_S` after (who it is, its cameras,
its counters: the central daemon admits a node by it, and counts a node silent for :data:`SILENT_S` as gone), each
camera's centroids as a :class:`CentroidFrame`, its cameras' comings and goings as :class:`CameraChange`, and the
answer to each of the central daemon's :class:`Ping` (the NTP-style clock exchange, :mod:`.node_clock`) as a
:class:`Pong`. The central daemon sends :class:`Ping` to each node it has admitted, and :class:`Refusal` to a node
it will not admit (a camera it does not expect, a name it does not know), naming why.

A node's timestamps (``t_host_ns``, ``t_sent_ns``, the Pong's) are its own clock's (CLOCK_MONOTONIC of its host,
ns); the central daemon converts them to its own with the offset it estimates. ``t_device_ns`` is the camera's own
clock, which the assembler maps itself, as it does a local camera's.
"""

from __future__ import annotations

import dataclasses
import struct

import numpy as np

from mocapd.daemon.core import link
from mocapd.daemon.stages.detect import Centroids

NODE = link.Protocol("the node link", b"MNOD", 1)
"""The messages between a camera node and the central daemon. Its version changes whenever one of them does (the
centroids' codec, :data:`CENTROIDS`, included)."""

STATUS_INTERVAL_S = 0.2
"""A node sends its :class:`NodeStatus` this often."""
LOG_EVERY = 1000
"""Of the messages an end cannot read, the first and then one in this many are logged (all are counted)."""
SILENT_S = 1.0
"""A node the central daemon has heard nothing from for this long is gone: its cameras are lost, until it is heard
again (and admitted again, by its next :class:`NodeStatus`)."""

_NUMBERS = struct.Struct("<qBqqqI")
"""A frame's numbers: ``frame_id``, whether ``trigger_index`` is given (0/1), ``trigger_index`` (0 when not),
``t_device_ns``, ``t_host_ns``, and its centroids' count N."""
_FLOAT = np.dtype("<f8")
_FLAGS = np.dtype("u1")


class CentroidsCodec(link.Codec):
    """One camera's :class:`~mocapd.daemon.stages.detect.Centroids`, in a fixed layout (the node link's is the one
    message sent a thousand times a second per host): ``camera_id`` (:data:`~mocapd.daemon.core.link.TEXT`), the
    numbers (:data:`_NUMBERS`), then N × 7 float64 (``uv_px`` N×2, ``raw_px`` N×2, ``area_px``, ``diameter_px``,
    ``roundness``, one block after the other) and N uint8 ``flags``, little-endian. Read back as contiguous views
    into the message; written from arrays of any real dtype (converted)."""

    def write(self, c: Centroids, out: list) -> None:
        n = len(c.uv_px)
        shapes = [(n, 2), (n, 2), (n,), (n,), (n,), (n,)]
        arrays = (c.uv_px, c.raw_px, c.area_px, c.diameter_px, c.roundness, c.flags)
        if any(np.shape(a) != shape for a, shape in zip(arrays, shapes)):
            raise ValueError(f"{c.camera_id}: centroid arrays of shapes {[np.shape(a) for a in arrays]} for {n}")
        link.TEXT.write(c.camera_id, out)
        trigger = c.trigger_index
        out.append(_NUMBERS.pack(c.frame_id, trigger is not None, trigger or 0, c.t_device_ns, c.t_host_ns, n))
        for a in arrays[:5]:
            out.append(np.ascontiguousarray(a, _FLOAT))
        out.append(np.ascontiguousarray(c.flags, _FLAGS))

    def read(self, buf: memoryview, at: int) -> tuple[Centroids, int]:
        camera_id, at = link.TEXT.read(buf, at)
        frame_id, given, trigger, t_device_ns, t_host_ns, n = _NUMBERS.unpack_from(buf, at)
        at += _NUMBERS.size
        end = at + 57 * n
        if end > len(buf) or given > 1:
            raise ValueError(f"{n} centroids beyond the message's end" if given <= 1 else f"a flag of {given}")
        floats = np.frombuffer(buf, _FLOAT, 7 * n, at)
        flags = np.frombuffer(buf, _FLAGS, n, at + 56 * n)
        uv, raw = floats[: 2 * n].reshape(n, 2), floats[2 * n : 4 * n].reshape(n, 2)
        area, diameter, roundness = floats[4 * n : 5 * n], floats[5 * n : 6 * n], floats[6 * n :]
        c = Centroids(camera_id, frame_id, trigger if given else None, t_device_ns, t_host_ns, uv, raw, area,
                      diameter, roundness, flags)  # fmt: skip
        return c, end


CENTROIDS = CentroidsCodec()


@dataclasses.dataclass(frozen=True)
class CameraCounters:
    """One of a node's cameras' counters (those of :class:`~mocapd.daemon.service.capture.CaptureCounters` that
    the central daemon shows)."""

    camera_id: str
    frames: int
    """Frames detected and handed to the link."""
    incomplete: int
    """Frames the camera delivered incomplete, discarded."""
    dropped: int
    """Centroid frames the link's queue had no room for."""
    errors: int
    """Times the camera failed and was opened again."""
    stalls: int
    """Times it delivered nothing for ``capture.frame_timeout_s``."""
    lost: bool
    """Whether it is closed now, to be opened again."""


CAMERA_COUNTERS = link.Many(link.Record(CameraCounters))


@NODE.message(16)
@dataclasses.dataclass(frozen=True)
class NodeStatus:
    """Node ``node`` (its name in the central daemon's config), run ``session`` (random at each start, so that a
    restarted node is told from one that went on), with ``cameras``; what its link queue holds (``queued``) and has
    held at most, what it has sent and dropped (queue full, or no link), since it started."""

    node: str
    session: int
    camera_ids: tuple[str, ...]
    queued: int
    capacity: int
    sent: int
    dropped: int
    cameras: tuple[CameraCounters, ...] = link.field(CAMERA_COUNTERS)


@NODE.message(17)
@dataclasses.dataclass(frozen=True)
class CentroidFrame:
    """A frame's centroids, sent at ``t_sent_ns`` (the node's clock); ``t_host_ns`` in them is the node's clock."""

    t_sent_ns: int
    centroids: Centroids = link.field(CENTROIDS)


@NODE.message(18)
@dataclasses.dataclass(frozen=True)
class CameraChange:
    """A node's camera came (``opened``) or went (``ended``: a recording's end, for good)."""

    camera_id: str
    opened: bool
    ended: bool


@NODE.message(19)
@dataclasses.dataclass(frozen=True)
class Ping:
    """The central daemon's clock exchange ``seq``, sent at ``t_sent_ns`` (the central daemon's clock)."""

    seq: int
    t_sent_ns: int


@NODE.message(20)
@dataclasses.dataclass(frozen=True)
class Pong:
    """A node's answer to Ping ``seq`` (its ``t_ping_ns``): received at ``t_received_ns`` and answered at
    ``t_sent_ns``, both the node's clock."""

    seq: int
    t_ping_ns: int
    t_received_ns: int
    t_sent_ns: int


@NODE.message(21)
@dataclasses.dataclass(frozen=True)
class Refusal:
    """The central daemon does not admit the node, for ``reason``."""

    reason: str
