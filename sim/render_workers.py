"""The simulated cameras' sensors in worker processes: frames rendered off the daemon's interpreter.

A frame is rendered by about sixty small numpy calls, each of which holds the interpreter lock. Eight camera threads
rendering in the daemon's own process take that lock from the pipeline, which no real camera does: a real camera's
frame lands in a buffer that its driver (Aravis's stream thread, the kernel's V4L2 DMA, depthai's device) filled
outside Python. With ``SimSpec.render_processes = N``, camera ``i`` is rendered by worker ``i mod N`` into a pool
of ``frame_buffers`` buffers in shared memory (one block for all of a worker's cameras), which the camera lends as
a driver lends its buffers: each request names the buffers that its frames still hold (:class:`~.render.Lending`),
into which the worker renders nothing.

Each worker (the program of :mod:`~mocapd.sim.render_workers_child`) builds the same world from the same spec, and
computes the truth of an instant for its own cameras only (:meth:`~mocapd.sim.world.SimWorld.truth`), so the frames
are bit for bit those rendered in process. The messages are those of :data:`RENDER` (:mod:`mocapd.daemon.core.link`):
the worker is set up from a :class:`RenderSetup` on its control link; each camera has its own link to its worker, a
``SOCK_SEQPACKET`` socket pair, on which a frame is one message each way, a :class:`RenderAsk` and its
:class:`Rendered` or :class:`RenderFailed` (at most :data:`MAX_MESSAGE` bytes). The pixels stay in the shared memory.
A worker renders the requests waiting for it in one batch (:meth:`~mocapd.sim.world.SimWorld.render_many`), and
keeps the answers that a camera's socket has no room for until it reads, serving the other cameras meanwhile.

With ``SimSpec.centroids_only`` the workers render nothing and share no memory: a worker answers each request with
the centroids its camera sees (:meth:`~mocapd.sim.world.SimWorld.centroids`, bit for bit those computed in
process), in a :class:`Sensed` on the camera's link, so that the cameras of a rig that detects on board take no
time from the daemon's interpreter either.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import mmap
import os
import socket
from collections.abc import Callable, Mapping

import numpy as np

from mocapd.daemon.core import link, worker
from mocapd.daemon.core.errors import DeviceError

from .render import Lending
from .spec import SimSpec

log = logging.getLogger(__name__)

CHILD = "mocapd.sim.render_workers_child"
"""The module a render worker runs (``python -m``)."""
MAX_MESSAGE = 1 << 16
"""The most bytes of a message on a camera's link: a :class:`Sensed` of about 1,500 centroids (one of more is
answered with a :class:`RenderFailed`, whose reason is cut to fit)."""

RENDER = link.Protocol("the render link", b"MRND", 2)
"""The messages between the simulated cameras and their render workers."""


@RENDER.message(16, spec=link.PICKLED, cameras=link.PICKLED)
@dataclasses.dataclass(frozen=True)
class RenderSetup:
    """What a render worker sets up from: the world's ``spec`` (its ``render_processes`` 0), the inherited file
    descriptor of the shared memory of its cameras' pools (``memory``; None with ``centroids_only``), camera index →
    its pool's place in that memory and the inherited file descriptor of its link (``cameras``), and whether the frame
    path it serves is real-time (:class:`RenderWorkers`)."""

    spec: SimSpec
    memory: int | None
    cameras: Mapping[int, tuple[int, int]]
    beside_realtime: bool


@RENDER.message(17)
@dataclasses.dataclass(frozen=True)
class RenderAsk:
    """A camera's frame at session time ``t_s`` (s), exposed ``exposure_us`` at ``gain_db``, into none of the
    buffers of its pool that its frames hold (``held``: bit i for buffer i)."""

    t_s: float
    exposure_us: float
    gain_db: float
    held: int = link.field(link.UINT)


@RENDER.message(32)
@dataclasses.dataclass(frozen=True)
class Rendered:
    """The frame of a :class:`RenderAsk`: the index of the buffer of the camera's pool it is in, and when it was
    painted (host ``time.monotonic_ns``)."""

    buffer: int
    painted_ns: int


@RENDER.message(34, **dict.fromkeys(("raw_px", "area_px", "diameter_px", "roundness", "flags"), link.ARRAY))
@dataclasses.dataclass(frozen=True)
class Sensed:
    """The centroids of a :class:`RenderAsk` with ``centroids_only``, as
    :meth:`~mocapd.sim.world.SimWorld.centroids` gives them (``raw_px`` (N, 2), ``area_px``, ``diameter_px``,
    ``roundness`` (N,) float64, ``flags`` (N,) uint8), and when they were computed (host ``time.monotonic_ns``)."""

    painted_ns: int
    raw_px: np.ndarray
    area_px: np.ndarray
    diameter_px: np.ndarray
    roundness: np.ndarray
    flags: np.ndarray


@RENDER.message(33)
@dataclasses.dataclass(frozen=True)
class RenderFailed:
    """A :class:`RenderAsk` that failed, or a message that was not one: the text of the worker's error."""

    reason: str


class RenderWorkers:
    """``spec.render_processes`` worker processes rendering the frames of a world of ``spec`` (a
    :class:`~mocapd.sim.spec.SimSpec` with ``frame_buffers`` ≥ 2, or ``centroids_only``), for ``cameras`` cameras.
    Each camera has its own link to its worker, so a worker that gets its turn on a core renders every camera
    waiting on it in one batch, and no camera waits for another's reply. :meth:`expose` (or, ``centroids_only``,
    :meth:`sense`) is for one thread per camera; :meth:`close` stops the workers and frees the shared memory.
    Whatever the scheduling of the thread that starts them, workers that render run under ``SCHED_IDLE``
    ``beside_realtime`` (a daemon whose frame path is real-time: they take only the CPU it leaves) and at nice 10
    otherwise (:func:`mocapd.daemon.core.realtime.background`: beside a daemon at normal priority, whose threads would
    starve them under ``SCHED_IDLE``); workers that compute centroids, standing in for cameras' own processors, run
    at normal priority either way: under ``SCHED_IDLE`` or at nice 10 they lost the CPU for tens of milliseconds at
    a time at 200 Hz on two cores, and their cameras delivered frames late in bursts, and under ``SCHED_FIFO`` (at 1,
    below the frame path) they kept a normal subscriber from its poses as long (docs/simulator.md)."""

    def __init__(self, spec: SimSpec, cameras: int, *, beside_realtime: bool = False):
        w, h = spec.rig.resolution
        n = spec.render_processes
        shape = (spec.frame_buffers, h, w)
        self._files = (
            [] if spec.centroids_only else [os.memfd_create(f"mocapd-sim-render-worker-{k}") for k in range(n)]
        )
        for k, fd in enumerate(self._files):  # the pools of worker k's cameras, in one block
            os.ftruncate(fd, max(len(range(k, cameras, n)), 1) * int(np.prod(shape)))
        blocks = [np.frombuffer(mmap.mmap(fd, 0), np.uint8).reshape(-1, *shape) for fd in self._files]
        self._buffers = [blocks[i % n][i // n] for i in range(cameras)] if blocks else []
        self.lending = [Lending(spec.frame_buffers) for _ in range(cameras)]
        """Camera index → how its pool is lent (``latest``: the buffer of the frame it was given last)."""
        self.painted_ns = [0] * cameras
        """Camera index → when the frame it was given last was painted (host ``time.monotonic_ns``)."""
        serial = dataclasses.replace(spec, render_processes=0)
        self._links: list[socket.socket | None] = [None] * cameras
        self._replies = [bytearray(MAX_MESSAGE) for _ in range(cameras)]
        self._control: list[link.Link] = []
        self._processes = []
        try:
            for k in range(n):
                mine, theirs = {}, {}
                for i in range(k, cameras, n):
                    mine[i], theirs[i] = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
                cameras_of_k = {i: (i // n, end.fileno()) for i, end in theirs.items()}
                links_of_k = [end.fileno() for end in theirs.values()]
                memory = self._files[k] if self._files else None
                process, control = worker.spawn(CHILD, RENDER, inherit=[*self._files[k : k + 1], *links_of_k])
                for end in theirs.values():
                    end.close()
                self._processes.append(process)
                self._control.append(control)
                for i, end in mine.items():
                    self._links[i] = end
                control.send(RenderSetup(serial, memory, cameras_of_k, beside_realtime))
            for k, control in enumerate(self._control):
                worker.started(control, f"sim: render worker {k}")
        except BaseException:
            self.close()
            raise
        log.info("sim: %d cameras rendered by %d worker processes", cameras, n)

    def expose(self, camera: int, t_s: float, *, exposure_us: float, gain_db: float) -> Callable[[], np.ndarray]:
        """Ask for camera ``camera``'s ``(h, w)`` uint8 frame at ``t_s``; calling what this returns waits for it: a
        read-only view of its buffer in shared memory (the interpreter lock is free while the worker renders). Each
        camera's frames come in the order asked. DeviceError when its worker has gone."""
        try:
            held = sum(1 << i for i in tuple(self.lending[camera].held))  # tuple(): in one step, whatever is released
            self._links[camera].send(RENDER.encode(RenderAsk(t_s, exposure_us, gain_db, held)))
        except OSError as e:
            raise DeviceError(f"sim: render worker {camera % len(self._control)} has gone ({e})") from e
        return functools.partial(self._frame, camera)

    def sense(self, camera: int, t_s: float) -> Callable[[], tuple[np.ndarray, ...]]:
        """Ask for camera ``camera``'s centroids at ``t_s`` (``centroids_only``); calling what this returns waits for
        them: ``raw_px`` (N, 2), ``area_px``, ``diameter_px``, ``roundness`` (N,) float64 and ``flags`` (N,) uint8,
        read-only, as :meth:`~mocapd.sim.world.SimWorld.centroids` gives them. In the order asked; DeviceError when
        its worker has gone."""
        try:
            self._links[camera].send(RENDER.encode(RenderAsk(t_s, 0.0, 0.0, 0)))
        except OSError as e:
            raise DeviceError(f"sim: render worker {camera % len(self._control)} has gone ({e})") from e
        return functools.partial(self._centroids, camera)

    def _frame(self, camera: int) -> np.ndarray:
        message = self._reply(camera, copy=False)
        if not isinstance(message, Rendered) or not 0 <= message.buffer < len(self._buffers[camera]):
            raise DeviceError(f"sim: {self._worker(camera)} answered with {message}, not a frame of camera {camera}")
        self.lending[camera].latest, self.painted_ns[camera] = message.buffer, message.painted_ns
        frame = self._buffers[camera][message.buffer].view()
        frame.flags.writeable = False
        return frame

    def _centroids(self, camera: int) -> tuple[np.ndarray, ...]:
        message = self._reply(camera, copy=True)  # (its arrays outlive the next reply)
        if not isinstance(message, Sensed):
            raise DeviceError(f"sim: {self._worker(camera)} answered with {message}, not centroids of camera {camera}")
        self.painted_ns[camera] = message.painted_ns
        return message.raw_px, message.area_px, message.diameter_px, message.roundness, message.flags

    def _worker(self, camera: int) -> str:
        return f"render worker {camera % len(self._control)}"

    def _reply(self, camera: int, *, copy: bool) -> Rendered | Sensed:
        """The next answer on camera ``camera``'s link (decoded from a copy of its bytes with ``copy``, its arrays
        then its own; otherwise from the link's buffer, which the next answer overwrites). DeviceError for a
        :class:`RenderFailed`, a message that does not decode, or a worker that has gone."""
        if not self._control:
            raise DeviceError("sim: the render workers are closed")
        end, reply = self._links[camera], self._replies[camera]
        try:
            size = end.recv_into(reply)
        except OSError as e:
            raise DeviceError(f"sim: {self._worker(camera)} has gone ({e})") from e
        if size == 0:
            raise DeviceError(f"sim: {self._worker(camera)} has gone (its end of the link closed)")
        try:
            message = RENDER.decode(bytes(reply[:size]) if copy else memoryview(reply)[:size])
        except link.LinkError as e:
            raise DeviceError(f"sim: {self._worker(camera)}: {e}") from e
        if isinstance(message, RenderFailed):
            raise DeviceError(f"sim: {self._worker(camera)}: {message.reason}")
        return message

    def close(self) -> None:
        for end in self._links:
            if end is not None:
                end.close()
        for process, control in zip(self._processes, self._control):
            worker.stop(process, control)
        self._control, self._links, self._processes = [], [], []
        self._buffers = []  # the mappings go with the last frame a consumer holds
        for fd in self._files:
            os.close(fd)
        self._files = []


def failed(error: BaseException | str) -> bytes:
    """The :class:`RenderFailed` of ``error`` (its type and text), encoded, cut to :data:`MAX_MESSAGE` bytes."""
    reason = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
    room = MAX_MESSAGE - len(RENDER.encode(RenderFailed("")))
    return RENDER.encode(RenderFailed(reason.encode()[:room].decode(errors="ignore")))
